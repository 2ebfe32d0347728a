"""Random packings: reproducible from their seed, whatever is made alongside them."""

import logging

import jax
import numpy as np

import jaxgran as jg


def test_a_packing_made_among_others_is_bit_identical_to_it_made_alone():
    # packings made together share grown pair-list buffers: the buffer sizes must not
    # change a single bit of any packing, or a member's start would depend on its
    # companions
    together = jg.random_packings(96, [7, 3, 11], phi=0.8)
    for packing in together:
        alone = jg.random_packing(96, phi=0.8, seed=packing.seed)
        np.testing.assert_array_equal(packing.position, alone.position)
        np.testing.assert_array_equal(packing.hi, alone.hi)
    assert not np.array_equal(together[0].position, together[1].position)


def test_packings_made_together_compile_their_relaxation_once_or_twice(caplog):
    jg.clear_caches()
    with caplog.at_level(logging.DEBUG, logger="jax"), jax.log_compiles(True):
        jg.random_packings(96, range(6), phi=0.8)
    compiled = [r for r in caplog.records
                if r.getMessage().startswith("Finished XLA compilation of jit(relax_one)")]
    # one shape, and at most one regrowth past the shared head-room (made one at a time,
    # the six packings compiled it up to six times)
    assert 1 <= len(compiled) <= 2, len(compiled)


def test_a_shifted_packing_gets_a_cell_box_around_its_walls_and_the_same_forces():
    import dataclasses

    from jaxgran.protocol.ensemble import prepare_ensemble

    p = jg.random_packing(96, phi=0.86, seed=1)
    q = dataclasses.replace(p, position=p.position - 30.0, lo=p.lo - 30.0, hi=p.hi - 30.0)
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e5, k_t=1e4, mu=0.3)
    results = []
    for packing in (p, q):
        fns, _, state = prepare_ensemble(model, params, [packing])
        inside = packing.position + np.asarray(fns.offset)
        assert np.all(inside > 0) and np.all(inside < np.asarray(fns.box))
        results.append(np.asarray(state.force))
    np.testing.assert_allclose(results[1], results[0], rtol=1e-9, atol=1e-9)


def _two_disks():
    """Two disks about to collide obliquely, walls far away: (model, fns, system, state)."""
    import dataclasses

    import jax.numpy as jnp

    x = np.array([[0.0, 0.0], [1.3, 0.2]])
    radius = np.array([0.5, 0.7])
    walls = jg.far_walls(x, radius, gap=5.0)
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=3e3, gamma_n=5.0, gamma_t=2.0, mu=0.3)
    system = jg.System(params, jg.make_particles(radius), walls)
    fns = jg.pair_list_fns(walls.hi - walls.lo, radius, lo=walls.lo)
    pos = jnp.asarray(x)
    state = jg.initial_state(model, system, pos, fns.allocate(pos, radius=radius))
    state = dataclasses.replace(state, velocity=jnp.asarray([[1.0, 0.0], [-1.0, 0.0]]))
    return model, fns, system, state


def test_two_disks_collide_between_far_walls_that_nothing_touches():
    model, fns, system, state = _two_disks()
    final, _ = jg.simulate(model, fns, system, state, 2000, dt=1e-4)
    v = np.asarray(final.velocity)
    assert np.linalg.norm(v.sum(axis=0)) < 1e-12          # no wall pushed: momentum kept
    assert v[0, 0] < 0 < v[1, 0]                          # they bounced
    assert abs(v[0, 1]) > 1e-3                            # obliquely, with a y component


def test_simulate_records_force_fields_at_every_step_and_changes_nothing():
    import pytest

    model, fns, system, state = _two_disks()
    final, snaps, rec = jg.simulate(model, fns, system, state, 2000, dt=1e-4,
                                    record_every=500, record=("num_contacts", "wall_force",
                                                              "normal_energy"))
    assert rec["num_contacts"].shape == (2000,) and rec["wall_force"].shape == (2000, 4, 2)
    assert rec["num_contacts"].max() == 1 and rec["num_contacts"][-1] == 0  # touched, left
    assert np.all(rec["wall_force"] == 0)
    assert rec["normal_energy"].max() > 0
    plain, plain_snaps = jg.simulate(model, fns, system, state, 2000, dt=1e-4,
                                     record_every=500)
    np.testing.assert_array_equal(np.asarray(plain.position), np.asarray(final.position))
    with pytest.raises(ValueError, match="pair_force"):
        jg.simulate(model, fns, system, state, 10, dt=1e-4, record=("pair_force",))
