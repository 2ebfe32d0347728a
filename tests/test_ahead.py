"""Compiling the in-flight chunk ahead for the batch sizes a run shrinks to."""

import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import jit
from jaxgran.protocol.ahead import SHRINK_MIN_DISKS, ChunkPrograms, batch_sizes


def test_batch_sizes_are_the_powers_of_two_below_the_ensemble():
    assert batch_sizes(10) == [8, 4, 2, 1]
    assert batch_sizes(8) == [4, 2, 1]
    assert batch_sizes(2) == [1]
    assert batch_sizes(1) == []
    # ten members on two devices: two times the powers of two below five
    assert batch_sizes(10, 2) == [8, 4, 2]
    assert batch_sizes(4, 2) == [2]
    assert batch_sizes(2, 2) == []
    # members of fewer than SHRINK_MIN_DISKS disks: the batch stays whole
    assert batch_sizes(10, 2, disks=SHRINK_MIN_DISKS) == [8, 4, 2]
    assert batch_sizes(10, 2, disks=SHRINK_MIN_DISKS - 1) == []


def _chunk(params, members, steps):
    """A stand-in chunk: some arithmetic per member, a leading member axis in and out."""
    x = members["x"]
    for _ in range(3):
        x = jnp.sin(x) * params["k"][:, None] + steps
    return {"x": x, "n": members["n"] + 1}


def _on_rows(params, members, keep, steps):
    """The stand-in chunk on rows ``keep``; the other rows carried through."""
    sub = _chunk({"k": params["k"][keep]}, {k: v[keep] for k, v in members.items()}, steps)
    return {k: members[k].at[keep].set(sub[k]) for k in members}


def test_a_smaller_batch_runs_the_program_compiled_ahead_with_the_same_bits():
    fn, on_rows = jit(_chunk), jit(_on_rows)
    programs = ChunkPrograms(fn, on_rows)
    rng = np.random.default_rng(0)
    params = {"k": jnp.asarray(rng.uniform(0.5, 1.5, 4))}
    members = {"x": jnp.asarray(rng.normal(size=(4, 7))), "n": jnp.zeros(4, jnp.int32)}
    steps = jnp.asarray(3, jnp.int32)
    full = programs(params, members, None, steps)  # schedules sizes 2 and 1
    assert programs.ahead_calls == 0
    np.testing.assert_array_equal(np.asarray(full["x"]), np.asarray(fn(params, members, steps)["x"]))
    for keep in ([3, 1], [2]):
        got = programs(params, members, np.array(keep), steps)
        want = on_rows(params, members, jnp.asarray(keep, jnp.int32), steps)
        np.testing.assert_array_equal(np.asarray(got["x"]), np.asarray(want["x"]))
        # the rows kept ran, the others came back as they went in
        np.testing.assert_array_equal(np.asarray(got["n"]), np.isin(np.arange(4), keep))
        np.testing.assert_array_equal(np.asarray(got["x"])[keep],
                                      np.asarray(fn({"k": params["k"][np.array(keep)]},
                                                    {k: v[np.array(keep)] for k, v in members.items()},
                                                    steps)["x"]))
    assert programs.ahead_calls == 2
    # another shape (a regrown buffer) is not one compiled ahead: the jit path runs it
    wider = {"x": jnp.zeros((4, 9)), "n": jnp.zeros(4, jnp.int32)}
    programs(params, wider, np.array([0, 1]), steps)
    assert programs.ahead_calls == 2
    programs.cancel_pending()


def test_a_sharded_run_compiles_the_smaller_batches_only_when_asked():
    # One device per core leaves no core to a compiler running beside the chunks: the
    # driver asks for the smaller batches when its first member finishes.
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:1]), ("ensemble",))
    programs = ChunkPrograms(jit(_chunk), jit(_on_rows),
                             NamedSharding(mesh, PartitionSpec("ensemble")))
    params = {"k": jnp.linspace(0.5, 1.5, 4)}
    members = {"x": jnp.ones((4, 3)), "n": jnp.zeros(4, jnp.int32)}
    steps = jnp.asarray(2, jnp.int32)
    programs(params, members, None, steps)
    assert programs.scheduled == 0  # nothing scheduled by a whole-batch chunk
    programs.compile_ahead(params, members, steps)
    assert programs.scheduled == 2  # batches of 2 and 1
    got = programs(params, members, np.array([1, 2]), steps)
    assert programs.ahead_calls == 1
    np.testing.assert_array_equal(np.asarray(got["n"]), [0, 1, 1, 0])
    programs.cancel_pending()
