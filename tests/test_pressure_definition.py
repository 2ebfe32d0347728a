"""``[protocol].pressure``: the seed's disk–disk stress (default) or the whole Love–Weber
stress with the disk–wall contacts; the run turns on the one it is given and records it."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxgran as jg
from jaxgran.config import Config, ConfigError
from jaxgran.protocol import LoadingProtocol, run_cycles
from jaxgran.protocol.ensemble import prepare_ensemble
from jaxgran.results import recorded_config
from jaxgran.stress import observed_pressure, pressure


def _setup(n=48, phi=0.80):
    packing = jg.random_packing(n, phi=phi, seed=2)
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.1)
    pair_fns, system, state = prepare_ensemble(model, params, [packing])
    bound = jg.critical_time_step(model, params, packing.particles(), 0.01)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound, tolerance=jg.Tolerance(
        force_tolerance=1e-6, kinetic_tolerance=1e-12, absolute_force=1e-5,
        energy_floor=1e-14))
    return model, pair_fns, config, system, state


@pytest.fixture(scope="module")
def runs():
    out = {}
    for definition in ("pairs", "pairs+walls"):
        loading = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=1,
                                  pressure=definition)
        model, pair_fns, config, system, state = _setup()
        out[definition] = run_cycles(model, pair_fns, config, loading, system, state)[2]
    return out


def _pair_p(rows):
    return 0.5 * (rows["pair_stress"][:, 0, 0] + rows["pair_stress"][:, 1, 1])


def _total_p(rows):
    return 0.5 * (rows["stress"][:, 0, 0] + rows["stress"][:, 1, 1])


def test_the_default_is_the_seeds_disk_disk_stress():
    assert Config().protocol.pressure == "pairs"
    assert LoadingProtocol().pressure == "pairs"
    with pytest.raises(ConfigError, match=r"\[protocol\]\.pressure"):
        Config().replace(protocol={"pressure": "walls"})


@pytest.mark.integration  # two 48-disk training cycles
def test_each_definition_turns_on_its_own_pressure(runs):
    for definition, rows in runs.items():
        own = _pair_p(rows) if definition == "pairs" else _total_p(rows)
        np.testing.assert_allclose(rows["pressure"], own, rtol=1e-12, atol=1e-14)
        landed = rows["landed"]
        assert landed.sum() == 1
        assert 10.0 <= rows["pressure"][landed][0] <= 10.0 * 1.02
    # the disks next to a wall carry part of the load to it: the pair-only stress is lower
    rows = runs["pairs"]
    loaded = rows["pressure"] > 1.0
    share = _pair_p(rows)[loaded] / _total_p(rows)[loaded]
    assert np.all(share < 1.0) and np.all(share > 0.7), share
    # so the seed's definition turns later, at a denser state
    phi_max = {d: r["phi"][r["landed"]][0] for d, r in runs.items()}
    assert phi_max["pairs"] > phi_max["pairs+walls"]


@pytest.mark.integration  # two 48-disk training cycles
def test_the_whole_stress_equals_the_wall_loads_at_equilibrium(runs):
    rows = runs["pairs+walls"]
    landed = rows["landed"]
    model, pair_fns, config, system, state = _setup()
    # the wall loads at the landing (force the disks exert on the walls, per wall length)
    force = rows["wall_force"][landed][0]
    phi = rows["phi"][landed][0]
    area = float(np.pi * np.sum(np.asarray(system.particles.radius) ** 2)) / phi
    ly = float(np.asarray(system.walls.lengths)[0, 1])
    lengths = np.array([area / ly, ly])
    sxx = 0.5 * (force[1, 0] - force[0, 0]) / lengths[1]
    syy = 0.5 * (force[3, 1] - force[2, 1]) / lengths[0]
    assert 0.5 * (sxx + syy) == pytest.approx(rows["pressure"][landed][0], rel=1e-4)


def test_observed_pressure_picks_the_stress():
    class F:
        stress = jnp.array([[2.0, 0.0], [0.0, 4.0]])
        pair_stress = jnp.array([[1.0, 0.0], [0.0, 3.0]])
    assert float(observed_pressure(F, "pairs")) == 2.0
    assert float(observed_pressure(F, "pairs+walls")) == float(pressure(F.stress)) == 3.0
    with pytest.raises(ValueError, match="pairs"):
        observed_pressure(F, "walls")


def test_a_header_without_the_key_recorded_the_old_definition():
    old = {"config": {"protocol": {"p_max": 2.0}}}
    assert Config.from_dict(recorded_config(old)).protocol.pressure == "pairs+walls"
    new = {"config": {"protocol": {"p_max": 2.0, "pressure": "pairs"}}}
    assert Config.from_dict(recorded_config(new)).protocol.pressure == "pairs"
