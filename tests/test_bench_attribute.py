"""experiments/bench/attribute.py on a hand-made GPU trace and a real CPU-compiled HLO."""

from types import SimpleNamespace as NS

import jax
import jax.numpy as jnp

from experiments.bench.attribute import attribute_planes
from experiments.bench.hlo import instruction_scopes


def event(name, start, duration, **stats):
    return NS(name=name, start_ns=start, duration_ns=duration, stats=list(stats.items()))


def test_kernels_are_found_by_stat_name_or_enclosing_op():
    scopes = {"fusion.3": "noise", "gemm_fusion_dot.39": "mppi_iterations",
              "custom-call.7": "broadcast"}
    gpu = NS(name="/device:GPU:0", lines=[
        NS(name="Stream #13(compute)", events=[
            event("loop_fusion", 0, 10, hlo_op="fusion.3"),        # by its hlo_op stat
            event("gemm_fusion_dot_39", 20, 30),                    # by its name
            event("gemm_fusion_dot_39", 60, 30),
            event("sm90_xmma_gemm_f32", 100, 40),                   # inside an XLA Ops event
            event("memcpy32_post", 200, 5),                         # nowhere
        ]),
        NS(name="XLA Ops", events=[event("custom-call.7", 95, 50)]),
    ])
    out = attribute_planes([gpu], scopes, calls=2)
    assert out["noise"] == {"kernels": 0.5, "ms": 5 / 1e6}
    assert out["mppi_iterations"] == {"kernels": 1.0, "ms": 30 / 1e6}
    assert out["broadcast"]["kernels"] == 0.5
    assert out["unattributed"]["names"] == {"memcpy32_post": 1}


def test_instruction_scopes_read_the_named_scopes_of_a_compiled_program():
    def f(x):
        with jax.named_scope("noise"):
            y = jnp.sin(x) * 2.0
        with jax.named_scope("broadcast"):
            return jnp.cos(y) @ y

    hlo = jax.jit(f).lower(jnp.ones((8, 8))).compile().as_text()
    scopes = instruction_scopes(hlo, ["noise", "broadcast"])
    assert {"noise", "broadcast"} <= set(scopes.values())


def test_attribute_dir_reads_a_trace_and_the_hlo_beside_it(tmp_path):
    from experiments.bench.attribute import attribute_dir
    from experiments.bench.trace import trace_calls

    def f(x):
        with jax.named_scope("noise"):
            return jnp.sin(x) @ x

    step = jax.jit(f)
    x = jnp.ones((8, 8))
    trace_calls(lambda c: step(x), step(x), 2, str(tmp_path))
    (tmp_path / "step.hlo.txt").write_text(step.lower(x).compile().as_text())
    found = attribute_dir(str(tmp_path), calls=2)
    assert found["kernels"] == {}  # the CPU backend has no GPU stream lines
    assert found["census"]["noise"] >= 1
