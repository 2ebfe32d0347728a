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
