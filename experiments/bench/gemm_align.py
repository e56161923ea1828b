"""Float32 matmuls at the model's unaligned widths against the same matmuls zero-padded.

The trainer's costliest GPU kernels (H200 profile, 2026-12-20, docs/PERFORMANCE.md) are
CUTLASS ``align1`` GEMMs: cuBLAS falls back to them when a float32 operand's width is not a
multiple of 4 (no 16-byte vector loads), and the world model's first layers read inputs
``d_z + A + n (d_z + A + 1)`` wide (1,547 for Gate at paper sizes), the planner's folded
per-sample layers ``d_z + A`` (515). This times each such product in its three forms (the
forward ``x W``, the input gradient ``g Wᵀ`` and the weight gradient ``xᵀ g``) at the width
it has and padded to a multiple of ``--multiple`` (the pad inside the timed function, as
``networks.MLP`` pads), so the premise of ``WorldModelConfig.input_pad_multiple`` is measured
alone before the trainer and planner benchmarks measure what it buys end to end.

    python -m experiments.bench.gemm_align --out $OUT/gemm_align.json
    python -m experiments.bench.gemm_align --smoke          # CPU check
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp

from experiments.bench import median_ms, provenance
from seqwm_jax.networks import pad_features, padding, zero_pad

# (name, rows M, input width K, output width N) at paper sizes, 2 agents, obs 25, A = 3.
SHAPES = [
    ("update: dynamics/reward/critic first layer, batch 1000 x 3 steps", 3000, 1547, 512),
    ("update: encoder first layer, batch 1000 x 4 steps", 4000, 25, 512),
    ("planner, 128 teams x 536 samples: folded [z, a] first layer", 68608, 515, 512),
    ("planner, 128 teams x 536 samples: h = 0, a alone", 68608, 3, 512),
]
FORMS = ("forward", "input_grad", "weight_grad")


def _product(form: str, multiple: int):
    """``(x (M, K), w (K, N), g (M, N)) -> product``, the K axis zero-padded to ``multiple``."""
    def run(x, w, g):
        xp, wp = pad_features(x, multiple), zero_pad(w, padding(w.shape[0], multiple), axis=0)
        if form == "forward":
            return xp @ wp                 # (M, N)
        if form == "input_grad":
            return g @ wp.T                # (M, K_padded)
        return xp.T @ g                    # (K_padded, N)

    return jax.jit(run)


def bench_shape(m: int, k: int, n: int, multiples: list[int], reps: int) -> list[dict]:
    """One row per (form, multiple): median ms and TFLOP/s of the unpadded product's FLOPs."""
    keys = jax.random.split(jax.random.key(m + k + n), 3)
    x = jax.random.normal(keys[0], (m, k))
    w = jax.random.normal(keys[1], (k, n)) / k**0.5
    g = jax.random.normal(keys[2], (m, n))
    rows = []
    for form in FORMS:
        reference = None
        for multiple in multiples:
            fn = _product(form, multiple)
            out = fn(x, w, g)
            # The padded product's real part is the unpadded one (its extra rows/cols are 0).
            real = out[:, :k] if form == "input_grad" else out[:k] if form == "weight_grad" \
                else out
            reference = real if reference is None else reference
            error = float(jnp.linalg.norm(real - reference) / jnp.linalg.norm(reference))
            ms, _ = median_ms(lambda _, fn=fn: fn(x, w, g), None, reps)
            rows.append({"m": m, "k": k, "n": n, "form": form, "multiple": multiple,
                         "k_padded": k + padding(k, multiple), "ms": ms,
                         "tflops": 2 * m * k * n / (ms * 1e-3) / 1e12,
                         "rel_diff_vs_first": error})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--multiples", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--reps", type=int, default=50)
    parser.add_argument("--smoke", action="store_true", help="small sizes, few reps (CPU)")
    parser.add_argument("--out", default="experiments/results/bench_gemm_align.json")
    args = parser.parse_args()
    shapes = SHAPES
    if args.smoke:
        shapes = [(name, m // 64 or 1, k, n // 8) for name, m, k, n in SHAPES]
        args.reps = min(args.reps, 3)
    record = {**provenance(), "reps": args.reps, "rows": []}
    print(f"device {record['device']}")
    print(f"{'shape (M x K x N)':>20} {'form':>11} {'mult':>4} {'K':>5} {'ms':>8} "
          f"{'TFLOP/s':>8} {'rel diff':>8}")
    for name, m, k, n in shapes:
        for r in bench_shape(m, k, n, args.multiples, args.reps):
            record["rows"].append({"name": name, **r})
            print(f"{f'{m}x{k}x{n}':>20} {r['form']:>11} {r['multiple']:>4} "
                  f"{r['k_padded']:>5} {r['ms']:8.4f} {r['tflops']:8.2f} "
                  f"{r['rel_diff_vs_first']:8.1e}", flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
