"""The planner and training benchmarks under XLA flag variants, each in its own process.

``XLA_FLAGS`` is read once, when the backend starts, so every variant is a fresh
``python -m experiments.bench.{planner,train}`` with the variant's flags appended to the
caller's. The question behind the default variants (docs/PERFORMANCE.md): the update runs at
~19× its compute floor and looks launch-bound; XLA's GPU command buffers (CUDA graphs) cover
fusions and library calls by default but not ``while`` loops and conditionals, and the
64-update scan of a training iteration is one loop of loops. ``loops`` puts those in the
graphs too, ``none`` turns command buffers off (what the default ones already buy). For one
planning team ``loops`` was measured slower (6.7-8.3 ms against 6.1, H100, 2026-12-13); the
update has not been measured with it. ``autotune0`` skips XLA's GEMM/fusion autotuning: the
first training iteration of the default preset compiles for ~111 s on an H200, an eighth of
Gate's 15-minute target, and the question is how much of that autotuning is and what it
costs at run time (each row gives both: the timed figure and the first call); it was 13 s of
the 73 and cost 4-7x at run time (H200, 2026-12-20). ``parallel_compile`` asks the other way
round: whether compiling with 16 threads (the lent host's cores) shortens the first call
without changing the program (the run-time figures and losses should match ``default``'s).
It gave 69 against 72 s for the trainer's first call (H100, 2026-12-22), noise-sized. The
XLA of jax 0.11.2 no longer knows ``--xla_gpu_enable_llvm_module_compilation_parallelism``
(it aborts at start-up: "Unknown flag in XLA_FLAGS"), so the variant sets only
``--xla_gpu_force_compilation_parallelism``.

    python -m experiments.bench.xla_flags --out $OUT/xla_flags \\
        --planner "--sizes paper --teams 1 128 --skip agents kl matmul" \\
        --train "--preset default --task gate --seeds 1 --repeats 3"
    python -m experiments.bench.xla_flags --smoke            # CPU check (the flags are no-ops)

Prints one table: per variant the planner's latency/throughput rows (ms) and the training
figures, with the training losses of the timed updates (same state and keys in every
variant, so a variant that computes something else shows there).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys

_GRAPHED = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN"
VARIANTS = {
    "default": "",
    "loops": f"--xla_gpu_enable_command_buffer={_GRAPHED},WHILE,CONDITIONAL",
    "none": "--xla_gpu_enable_command_buffer=",
    "autotune0": "--xla_gpu_autotune_level=0",
    "parallel_compile": "--xla_gpu_force_compilation_parallelism=16",
}
"""Variant name -> flags appended to ``XLA_FLAGS`` (``default``: XLA's own)."""


def run_variant(bench: str, bench_args: str, flags: str, out: str) -> int:
    """Runs ``experiments.bench.<bench>`` with ``flags`` added to ``XLA_FLAGS``; its exit code."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in (env.get("XLA_FLAGS", ""), flags) if f)
    cmd = [sys.executable, "-m", f"experiments.bench.{bench}", *shlex.split(bench_args),
           "--out", out]
    print(f"\n$ XLA_FLAGS={env['XLA_FLAGS']!r} {' '.join(cmd[1:])}", flush=True)
    return subprocess.run(cmd, env=env).returncode


def summary_rows(variant: str, planner: dict | None, train: dict | None) -> list[str]:
    """Markdown rows of one variant's records (either may be missing: a cut or failed run)."""
    rows = []
    for section in ("latency", "throughput"):
        for r in (planner or {}).get(section, []):
            rows.append(f"| {variant} | planner {section}, {r['teams'] or 1} team(s), "
                        f"{r['precision']} | {r['ms']:.2f} ms, first call "
                        f"{r['first_call_s']:.1f} s | iterations {r['mean_iterations']:.2f} |")
    for r in (train or {}).get("variants", []):
        losses = ", ".join(f"{k} {v:.4f}" for k, v in sorted(r["losses"].items()))
        rows.append(f"| {variant} | training, {r['num_seeds']} seed(s) | "
                    f"{r['updates_per_s']:.1f} updates/s, {r['collected_env_steps_per_s']:.0f} "
                    f"env steps/s collected, first call {r['first_call_s']:.0f} s | {losses} |")
    return rows


def _load(path: str) -> dict | None:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=["default", "loops"],
                        choices=sorted(VARIANTS))
    parser.add_argument("--planner", default="--sizes paper --teams 1 128 --skip agents kl matmul",
                        help="arguments of experiments.bench.planner ('' skips it)")
    parser.add_argument("--train", default="--preset default --task gate --seeds 1 --repeats 3",
                        help="arguments of experiments.bench.train ('' skips it)")
    parser.add_argument("--out", default="experiments/results/bench/xla_flags")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check)")
    args = parser.parse_args()
    if args.smoke:
        args.planner = "--smoke --skip throughput agents kl matmul --reps 2 --warmup 1"
        args.train = "--preset smoke --task gate --repeats 1"
    os.makedirs(args.out, exist_ok=True)
    failed, table = [], ["| variant | figure | value | check |", "| --- | --- | --- | --- |"]
    for variant in args.variants:
        records = {}
        for bench, bench_args in (("planner", args.planner), ("train", args.train)):
            if not bench_args:
                continue
            path = os.path.join(args.out, f"{bench}_{variant}.json")
            if os.path.exists(path):  # never report an earlier run's record as this one's
                os.remove(path)
            if run_variant(bench, bench_args, VARIANTS[variant], path) != 0:
                failed.append(f"{bench}/{variant}")
            records[bench] = _load(path)
        table += summary_rows(variant, records.get("planner"), records.get("train"))
    print("\n" + "\n".join(table))
    if failed:
        print("failed:", ", ".join(failed))
        sys.exit(1)


if __name__ == "__main__":
    main()
