"""experiments/bench/hlo.py counts every loop trip, where XLA's cost analysis does not."""

import jax
import jax.numpy as jnp

from experiments.bench.hlo import census, matmul_flops


def test_counts_loop_trips_and_the_costliest_branch_only():
    x = jnp.ones((64, 64))
    w = jnp.ones((64, 24))
    one = 2 * 64**3

    def f(x, w, flag):
        y = jax.lax.fori_loop(0, 10, lambda i, y: jnp.tanh(y @ x), x)        # 10 trips
        y = jax.lax.cond(flag, lambda y: y @ x @ x, lambda y: y, y)           # 2 or 0 dots
        return jnp.sum(y @ w)                                                 # 24 columns

    compiled = jax.jit(f).lower(x, w, True).compile()
    counted = matmul_flops(compiled.as_text(), by_width={"24 wide": 24})
    assert counted["total"] == 12 * one + 2 * 64 * 64 * 24
    assert counted["24 wide"] == 2 * 64 * 64 * 24
    assert counted["total_cheapest_branches"] == 10 * one + 2 * 64 * 64 * 24
    xla = compiled.cost_analysis()
    xla = xla[0] if isinstance(xla, list) else xla
    assert xla["flops"] < 0.5 * counted["total"]  # why this module exists


def test_census_counts_each_scope_per_loop_trip():
    x = jnp.ones((64, 64))

    def f(x):
        with jax.named_scope("outside"):
            y = jnp.tanh(x @ x)
        with jax.named_scope("looped"):
            y = jax.lax.fori_loop(0, 7, lambda i, y: jnp.tanh(y @ x) + 1.0, y)
        return y

    counts = census(jax.jit(f).lower(x).compile().as_text(), ["outside", "looped"])
    assert counts["outside"] >= 1
    assert counts["looped"] >= 7 and counts["looped"] % 7 == 0  # the body's per trip
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
