"""Cross-check against LAMMPS GRANULAR (hertz + mindlin + viscoelastic, limit_damping).

The mapping (docs/lammps.md): jaxgran's ``contact_point="lammps"`` lever arms and
``reset_ratio=1``; LAMMPS ``pair_coeff * * hertz k_n gamma_n tangential mindlin k_t
(gamma_t/gamma_n) mu damping viscoelastic limit_damping``, ``fix wall/gran`` with the same
model for the four walls, ``fix nve/sphere disc``. Skipped only when ``lammps`` cannot be
imported.
"""

import numpy as np
import pytest

lammps = pytest.importorskip("lammps")
from jaxgran.io.lammps import run_granular  # noqa: E402
from jaxgran.reference import LAMMPS_DT, LAMMPS_PARAMS, lammps_case, run_like_lammps  # noqa

pytestmark = [pytest.mark.lammps, pytest.mark.integration]



@pytest.fixture(scope="module")
def configuration():
    """~200 bidisperse disks squeezed by 1% so that nearly every disk has contacts."""
    return lammps_case(200, seed=7)


def _jaxgran(cfg, n_steps):
    final, setup = run_like_lammps(cfg, n_steps)
    return final, setup


def _lammps(cfg, n_steps):
    return run_granular(cfg["position"], cfg["radius"], cfg["velocity"], cfg["omega"],
                        cfg["lo"], cfg["hi"], **LAMMPS_PARAMS, dt=LAMMPS_DT, n_steps=n_steps,
                        walls=True)


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def test_forces_and_torques_after_one_step_agree_to_1e10(configuration):
    ours, first = _jaxgran(configuration, 1)
    ref = _lammps(configuration, 1)
    assert int(first.num_contacts) > 350 and int(first.num_wall_contacts) > 20
    assert _rel(ours.force, ref["force"]) < 1e-10
    assert _rel(ours.torque, ref["torque"]) < 1e-10
    assert _rel(ours.position, ref["position"]) < 1e-14


def test_setup_forces_agree_to_1e10(configuration):
    # LAMMPS `run 0`: no history yet, full-step velocities. LAMMPS zeroes a tangential
    # force whose history is exactly zero when the dashpot alone exceeds mu F_n; these
    # slow velocities keep every contact below that, so the comparison is exact.
    _, first = _jaxgran(configuration, 0)
    ref = _lammps(configuration, 0)
    assert _rel(first.force, ref["force0"]) < 1e-10
    assert _rel(first.torque, ref["torque0"]) < 1e-10
    # LAMMPS reports the walls' force on each disk; jaxgran the disks' force on each wall.
    on_disks = np.asarray(ref["wall_force0"]).reshape(-1, 2).sum(axis=0)
    np.testing.assert_allclose(-np.asarray(first.wall_force).sum(axis=0), on_disks,
                               rtol=1e-10, atol=1e-10 * np.max(np.abs(on_disks)))


def test_thousand_step_trajectory_agrees(configuration):
    ours, _ = _jaxgran(configuration, 1000)
    ref = _lammps(configuration, 1000)
    span = np.max(configuration["hi"] - configuration["lo"])
    assert float(np.max(np.abs(np.asarray(ours.position) - ref["position"]))) < 1e-10 * span
    assert _rel(ours.velocity, ref["velocity"]) < 1e-9
    assert _rel(ours.angular_velocity, ref["angular_velocity"]) < 1e-9
    assert _rel(ours.force, ref["force"]) < 1e-9
    assert _rel(ours.torque, ref["torque"]) < 1e-9
