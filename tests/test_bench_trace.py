"""The trace summary of experiments/bench/trace.py on a hand-made trace (no GPU needed)."""

from types import SimpleNamespace as NS

import jax.numpy as jnp
import pytest

from experiments.bench.trace import describe, summarise_planes, trace_calls


def kernel(name, start, duration):
    return NS(name=name, start_ns=start, duration_ns=duration)


def test_counts_kernels_and_merges_overlapping_streams():
    gpu = NS(name="/device:GPU:0", lines=[
        NS(name="Stream #13(compute)", events=[kernel("sm90_gemm_a", 0, 40),
                                             kernel("loop_fusion", 100, 10)]),
        NS(name="Stream #14(compute)", events=[kernel("sm90_gemm_a", 20, 40)]),  # overlaps
        NS(name="XLA Ops", events=[kernel("dot.1", 0, 1000)]),  # an aggregate, not a kernel
    ])
    host = NS(name="/host:CPU", lines=[NS(name="Stream", events=[kernel("python", 0, 9)])])
    s = summarise_planes([host, gpu], calls=2)
    assert s["kernels_per_call"] == 1.5
    assert s["kernel_ms_per_call"] == pytest.approx(90 / 2 / 1e6)
    assert s["busy_ms_per_call"] == pytest.approx(70 / 2 / 1e6)  # [0, 60] and [100, 110]
    assert s["span_ms_per_call"] == pytest.approx(110 / 2 / 1e6)
    assert s["gemm_share"] == pytest.approx(80 / 90)
    assert s["top"][0] == {"name": "sm90_gemm_a", "count_per_call": 1.0,
                           "ms_per_call": pytest.approx(40 / 1e6)}
    assert summarise_planes([host]) == {"kernels": 0}


def test_trace_calls_runs_the_steps_and_reads_its_own_trace(tmp_path):
    carry, summary = trace_calls(lambda x: x + 1, jnp.zeros(()), 3, str(tmp_path))
    assert float(carry) == 3.0
    assert summary == {"kernels": 0}  # the CPU backend has no GPU stream lines


def test_describe_prints_the_figures_then_the_phases():
    lines = describe({"kernels_per_call": 3.0, "top": [], "phases": {
        "noise": {"kernels": 2.0, "ms": 0.5}}}, "train")
    assert lines[0] == '  profile train: {"kernels_per_call": 3.0}'
    assert lines[1].split() == ["noise:", "2.0", "kernels,", "0.500", "ms", "per", "call"]
