"""The acoustic perturbation (issue 14, part 1): the kicks, the protocol's pure functions,
its energy bookkeeping, and a perturbed run that resumes with the same random stream."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.config import Config, ConfigError
from jaxgran.config_memory import PerturbationSection
from jaxgran.protocol import CyclicTraining, LoadingProtocol
from jaxgran.protocol.perturbation import AcousticPerturbation
from jaxgran.protocol.seam import Observation
from jaxgran.results import Results
from jaxgran.runner import run

from conftest import interrupted_run


def _one(tree):
    return jax.tree_util.tree_map(lambda a: a[0], tree)


def _protocol(section=PerturbationSection(from_cycle=3, amplitude=0.2, duration=0.05),
              members=1, dt=0.01):
    loading = LoadingProtocol(p_max=2.0, strain_step=1e-3, n_cycles=5)
    base = CyclicTraining.from_loading(loading)
    base_params = CyclicTraining.params(loading, [20.0] * members)
    proto = AcousticPerturbation(base, rotation=section.rotation)
    return proto, AcousticPerturbation.params(section, base_params, p_max=2.0, dt=dt)


# --- the protocol's pure functions -------------------------------------------------------

def test_params_from_the_section():
    proto, params = _protocol(members=3, dt=0.01)
    assert params.steps.tolist() == [5, 5, 5]  # duration 0.05 / dt 0.01
    assert params.from_cycle.tolist() == [2, 2, 2]  # 1-based cycle 3 is 0-based 2
    assert np.allclose(params.force, 0.2 * 2.0)
    assert len({tuple(k) for k in np.asarray(params.key).tolist()}) == 3  # one stream each
    never = AcousticPerturbation.params(PerturbationSection(), params.base, p_max=2.0, dt=0.01)
    assert int(never.from_cycle[0]) > 10**6
    assert proto.pressure == "pairs"


def test_only_the_perturbed_cycles_are_shaken():
    proto, params = _protocol()
    params = _one(params)
    pstate, _ = proto.init(params, 0)
    for cycle, expected in ((0, 0), (1, 0), (2, 5), (4, 5)):
        s = pstate.__class__(**{**vars(pstate), "cycle": jnp.asarray(cycle, jnp.int32)})
        assert int(proto.shake_steps(params, s)) == expected
    # the moves themselves are the wrapped training's
    obs = Observation(pressure=jnp.asarray(1e-6), phi=jnp.asarray(0.8),
                      status=jnp.asarray(0, jnp.int32),
                      iterations=jnp.asarray(3))
    ours = proto.next_move(params, pstate, obs)
    theirs = proto.base.next_move(params.base, pstate, obs)
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs)):
        np.testing.assert_array_equal(a, b)


def _particles(n, seed=0):
    return jg.random_packing(n, phi=0.8, seed=seed).particles()


def test_kicks_are_white_centred_and_their_energy_is_booked():
    proto, params = _protocol(PerturbationSection(from_cycle=1, amplitude=0.5, duration=1.0))
    params = _one(params)
    particles = _particles(4000)
    n = particles.mass.shape[0]
    rng = np.random.default_rng(0)
    v0 = jnp.asarray(rng.normal(size=(n, 2)) * 1e-2)
    w0 = jnp.asarray(rng.normal(size=n) * 1e-2)
    v1, w1, energy = proto.kick(params, 0, particles, v0, w0)
    dv = np.asarray(v1 - v0)
    force = dv * np.asarray(particles.mass)[:, None] / float(params.dt)
    # the net force is removed: the centre of mass does not move
    assert np.abs(force.sum(axis=0)).max() < 1e-9 * np.abs(force).sum()
    # Gaussian per component with the stated scale (amplitude x p_max = 1.0)
    assert np.std(force) == pytest.approx(float(params.force), rel=0.03)
    torque = np.asarray(w1 - w0) * np.asarray(particles.inertia) / float(params.dt)
    assert np.std(torque / np.asarray(particles.radius)) == pytest.approx(
        float(params.force), rel=0.05)
    kinetic = lambda v, w: 0.5 * float(jnp.sum(particles.mass[:, None] * v**2)  # noqa: E731
                                       + jnp.sum(particles.inertia * w**2))
    assert float(energy) == pytest.approx(kinetic(v1, w1) - kinetic(v0, w0), rel=1e-12)
    # the same kick number draws the same kick; the next one an independent one
    again = proto.kick(params, 0, particles, v0, w0)[0]
    np.testing.assert_array_equal(np.asarray(again), np.asarray(v1))
    nxt = np.asarray(proto.kick(params, 1, particles, v0, w0)[0] - v0).ravel()
    assert abs(np.corrcoef(dv.ravel(), nxt)[0, 1]) < 0.05


def test_rotation_can_be_switched_off():
    proto, params = _protocol(PerturbationSection(from_cycle=1, rotation=False))
    particles = _particles(64)
    w0 = jnp.zeros(64)
    _, w1, _ = proto.kick(_one(params), 0, particles, jnp.zeros((64, 2)), w0)
    np.testing.assert_array_equal(np.asarray(w1), np.asarray(w0))


def test_the_section_is_validated():
    with pytest.raises(ConfigError, match=r"\[perturbation\]\.amplitude"):
        Config().replace(perturbation={"amplitude": -1.0})
    with pytest.raises(ConfigError, match=r"\[perturbation\]\.from_cycle"):
        Config().replace(perturbation={"from_cycle": 1.5})
    assert not Config().perturbation.enabled


# --- perturbed runs ----------------------------------------------------------------------

SMALL = Config.from_dict({
    "run": {"name": "perturbed", "members": 2, "seed": 3},
    "packing": {"n": 40, "phi": 0.70},
    "protocol": {"p_max": 2.0, "strain_step": 1e-3, "n_cycles": 2},
    "perturbation": {"from_cycle": 2, "amplitude": 0.1, "duration": 0.3},
    "output": {"figures": False, "snapshots": False},
})


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    out = tmp_path_factory.mktemp("perturbed")
    return out, run(SMALL, out, progress=False)


@pytest.mark.integration  # two small training runs, ~1 min each
def test_kicks_only_in_the_perturbed_cycles(perturbed):
    _, res = perturbed
    rows = res.rows
    for m in range(2):
        mine = rows["member"] == m
        kicks = rows["kick_energy"][mine]
        cycle = rows["cycle"][mine]
        assert np.all(kicks[cycle == 1] == 0.0)  # cycle 1: regular
        step = np.diff(np.concatenate([[0.0], kicks]))
        assert np.all(step[cycle == 2] > 0)  # cycle 2: every step kicked
    assert res.header["config"]["perturbation"]["seed"] == 0


@pytest.mark.integration  # two small training runs, ~1 min each
def test_a_perturbed_run_resumes_with_the_same_kicks(perturbed, tmp_path, monkeypatch):
    _, whole = perturbed
    interrupted_run(monkeypatch, SMALL, tmp_path,  # inside the perturbed cycle
                    lambda results, saves: results.cycles_done == 1 and saves >= 3,
                    chunk_iterations=400)
    saved = Results.load(tmp_path)
    assert saved.cycles_done == 1 and np.any(saved.rows["kick_energy"] > 0)
    resumed = run(SMALL, tmp_path, progress=False, chunk_iterations=400)
    for key, value in whole.rows.items():
        np.testing.assert_array_equal(resumed.rows[key], value, err_msg=key)


def _balance(dt_fraction):
    """Energy residual of a perturbed, frictionless run relaxed by damped MD, from a jammed
    start: per step, (elastic energy after the relaxation) - (after the move) - (kicks'
    work) + (dissipation), summed in absolute value over the steps, relative to the energy
    that went through them (|kicks' work| + dissipation). The kicks' work may be negative
    on a step where fast disks are kicked against their motion."""
    config = SMALL.replace(
        run={"members": 1}, contact={"friction": False}, packing={"phi": 0.755},
        protocol={"n_cycles": 1, "loose_max_factor": 1.0},
        perturbation={"from_cycle": 1, "amplitude": 0.2, "duration": 0.3},
        relax={"method": "damped", "dt": dt_fraction, "global_damping": 5.0})
    rows = run(config, None, progress=False).rows
    assert np.all(rows["status"] == 0)
    elastic = rows["normal_energy"] + rows["tangential_energy"]
    lost = np.diff(rows["slip"] + rows["contact_damping"] + rows["global_damping"])
    kicks = np.diff(rows["kick_energy"])
    residual = elastic[1:] - rows["moved_energy"][1:] - kicks + lost
    return np.abs(residual).sum() / (np.abs(kicks).sum() + lost.sum()), np.abs(kicks).sum()


@pytest.mark.integration
def test_the_kicks_energy_balance_closes_at_second_order_in_dt():
    # Without friction the kicks' work is the elastic energy gained plus what the dashpots
    # and the global damping took, step by step. Measured (2026-12-22, 40 disks, 36 steps):
    # 9.6e-4 of the energy through the steps at dt = 0.2 of the bound, 3.8e-4 at 0.1,
    # 1.3e-4 at 0.05; without contact dashpots 1.7e-3, 5.8e-4, 1.7e-4 (second order).
    # Tightening the relaxation (force 1e-4 -> 1e-7, kinetic 1e-6 -> 1e-12) changes the
    # residual by under 1 %: the time step sets it, not the tolerance. Booking the global
    # damping as gamma m u^2 dt (before 2026-12-22) left a first-order residual, 4.1e-3 at
    # 0.2 and 1.7e-3 at 0.1, which both bounds below refuse.
    coarse, kicked = _balance(0.2)
    fine, _ = _balance(0.1)
    assert kicked > 0
    assert coarse < 2e-3 and fine < 6e-4 and fine < 0.5 * coarse, (coarse, fine)
