"""Cross-check against LAMMPS GRANULAR (hertz + mindlin + viscoelastic, limit_damping).

The mapping (docs/lammps.md): jaxgran's ``contact_point="lammps"`` lever arms and
``reset_ratio=1``; LAMMPS ``pair_coeff * * hertz k_n gamma_n tangential mindlin k_t
(gamma_t/gamma_n) mu damping viscoelastic limit_damping``, ``fix wall/gran`` with the same
model for the four walls, ``fix nve/sphere disc``. Skipped only when ``lammps`` cannot be
imported.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg

lammps = pytest.importorskip("lammps")
from jaxgran.io.lammps import run_granular  # noqa: E402

pytestmark = pytest.mark.lammps

PARAMS = dict(k_n=1e5, k_t=8e4, gamma_n=50.0, gamma_t=25.0, mu=0.3)
DT = 1e-4


@pytest.fixture(scope="module")
def configuration():
    """~200 bidisperse disks squeezed by 1% so that nearly every disk has contacts."""
    packing = jg.random_packing(200, phi=0.84, seed=7)
    centre = 0.5 * (packing.lo + packing.hi)
    squeeze = 0.99
    position = centre + squeeze * (packing.position - centre)
    lo = centre + squeeze * (packing.lo - centre)
    hi = centre + squeeze * (packing.hi - centre)
    rng = np.random.default_rng(11)
    velocity = 1e-3 * rng.normal(size=position.shape)
    omega = 1e-3 * rng.normal(size=len(position))
    return dict(position=position, radius=packing.radius, lo=lo, hi=hi, velocity=velocity,
                omega=omega)


def _jaxgran(cfg, n_steps):
    model = jg.ContactModel(contact_point="lammps", history_update="endpoint")
    params = jg.contact_params(**PARAMS, reset_ratio=1.0)
    particles = jg.make_particles(cfg["radius"])
    walls = jg.make_walls(cfg["lo"], cfg["hi"])
    pair_fns = jg.pair_list_fns(cfg["hi"] - cfg["lo"], cfg["radius"], skin=0.25)
    pair_fns = jg.PairListFns(box=pair_fns.box, max_diameter=pair_fns.max_diameter,
                              offset=tuple(np.asarray(pair_fns.offset) - cfg["lo"]),
                              skin=0.25)
    system = jg.System(params, particles, walls)
    x = jnp.asarray(cfg["position"])
    state = jg.initial_state(model, system, x, pair_fns.allocate(x),
                             velocity=cfg["velocity"], angular_velocity=cfg["omega"])
    first = jg.compute_forces(model, params, particles, walls, state.position, state.velocity,
                              state.angular_velocity, state.pairs.idx, state.pairs.history,
                              state.wall_history, 0.0)
    if n_steps == 0:
        return state, first
    final, _ = jg.simulate(model, pair_fns, system, state, n_steps, dt=DT, overlap=0.05)
    return final, first


def _lammps(cfg, n_steps):
    return run_granular(cfg["position"], cfg["radius"], cfg["velocity"], cfg["omega"],
                        cfg["lo"], cfg["hi"], **PARAMS, dt=DT, n_steps=n_steps, walls=True)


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
    assert _rel(ours.velocity, ref["velocity"]) < 1e-7
    assert _rel(ours.angular_velocity, ref["angular_velocity"]) < 1e-7
    assert _rel(ours.force, ref["force"]) < 1e-7
    assert _rel(ours.torque, ref["torque"]) < 1e-7
