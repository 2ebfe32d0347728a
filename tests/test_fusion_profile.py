"""Per-kernel times from the JAX profiler (jaxgran.fusion_profile)."""

import jax
import jax.numpy as jnp

from jaxgran.compiler import jit
from jaxgran.fusion_profile import fusion_times


def test_kernels_of_a_loop_are_counted_per_call_and_loops_left_out():
    trips = 7

    def f(x):
        return jax.lax.fori_loop(0, trips, lambda i, y: jnp.sin(y) * 2 + y[::-1], x)

    g = jit(f)
    x = jnp.ones(50_000)
    jax.block_until_ready(g(x))
    times = fusion_times(g, x, calls=2)
    text = g.lower(x).compile().as_text()
    assert times and all(f"%{t.name} = " in text for t in times)
    assert not any(t.name.startswith(("while", "cond")) for t in times)
    body = max(times, key=lambda t: t.seconds)  # the loop body's fused sin-reverse-add
    assert body.count == trips and body.seconds > 0
    assert times == sorted(times, key=lambda t: -t.seconds)
