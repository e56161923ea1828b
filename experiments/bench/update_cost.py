"""Matmul FLOPs of one compiled sequential update, per target variant.

The count behind the floors of docs/PERFORMANCE.md ("count before optimising"): the update is
traced from shapes only (``jax.eval_shape``; nothing is allocated at the preset's sizes),
compiled for the local backend, and its optimised HLO walked with every loop trip counted
(``experiments.bench.hlo``). The agents and the horizon are ``lax.scan`` loops, and
XLA's ``cost_analysis`` counts a loop body once, so its figures (kept as ``xla_*``, with its
"bytes accessed") are those of one agent and one horizon step of each loop; ``kernel_gbytes``
is the traffic of the compiled program with every trip counted (``hlo.kernel_bytes``, the
costliest branches: on the CPU a proxy of the GPU's, whose fusions differ; the GPU's own is
``experiments.bench.train --dump-hlo``'s). The broadcast to
the successors is a conditional skipped for the last agent, so the count is its cheapest
branches plus ``(n - 1) / n`` of the broadcast. Each ``--variants`` entry is
``n_step:td_lambda``, so the cost of the targets' bootstraps shows beside the default:

    python -m experiments.bench.update_cost --preset default --task gate \
        --variants 1:1 20:1 20:0.8 --out experiments/results/bench/update_cost_cpu.json
    python -m experiments.bench.update_cost --variants 20:1 --models '' split_first_layer=True
    python -m experiments.bench.update_cost --variants 20:1 --models '' activation_dtype=bfloat16

Run it on the CPU backend (a GPU compile turns the dots into cuBLAS calls the walk does not
read); the FLOPs are those of the traced program on either. The ``unaligned_gflop`` column is
the part in matmuls with an operand as wide as the first layers' unpadded input
``d_z + A + n (d_z + A + 1)`` (``WorldModelConfig.input_pad_multiple``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time

import jax
import jax.numpy as jnp

import envs_mjx
from experiments.bench import model_overrides, model_variant, provenance, variant_label
from experiments.bench.attribute import UPDATE_SCOPES
from experiments.bench.hlo import kernel_bytes, matmul_flops
from seqwm_jax import agent
from seqwm_jax.config import preset
from seqwm_jax.types import Batch
from seqwm_jax.world_model import EnvSpec, WorldModel


def batch_spec(spec: EnvSpec, ucfg) -> Batch:
    """The update's :class:`Batch` as ``jax.ShapeDtypeStruct`` leaves (float32)."""
    shapes = agent.batch_shapes(spec, ucfg, ucfg.batch_size)
    return Batch(**{k: jax.ShapeDtypeStruct(v, jnp.float32) for k, v in shapes.items()})


def update_cost(cfg, spec: EnvSpec) -> dict:
    """XLA's cost analysis of ``agent.update`` compiled for ``cfg`` and ``spec``."""
    wm = WorldModel(cfg.model, spec)
    state = jax.eval_shape(lambda k: agent.make_agent(cfg, spec, k)[1], jax.random.key(0))
    ucfg = cfg.update
    batch = batch_spec(spec, ucfg)
    key = jax.eval_shape(lambda: jax.random.key(0))
    start = time.perf_counter()
    compiled = agent.update.lower(wm, ucfg, state, batch, key).compile()
    compile_s = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    input_width = spec.action_size + cfg.model.latent_dim + wm.msg_size
    hlo = compiled.as_text()
    walked = matmul_flops(hlo, by_width={"unaligned": input_width}, by_scope=UPDATE_SCOPES)
    moved = kernel_bytes(hlo, UPDATE_SCOPES)
    n = spec.num_agents
    broadcast = walked["total"] - walked["total_cheapest_branches"]  # n broadcasts' worth
    return {"n_step": ucfg.n_step, "td_lambda": ucfg.td_lambda,
            "policy_times": agent.num_policy_times(ucfg.horizon, ucfg.n_step, ucfg.td_lambda),
            "gflop": (walked["total_cheapest_branches"] + broadcast * (n - 1) / n) / 1e9,
            "unaligned_gflop": walked["unaligned"] / 1e9,
            # per phase, every agent's broadcast counted (the total above counts n - 1)
            "gflop_by_phase": {k.removeprefix("scope/"): v / 1e9 for k, v in walked.items()
                               if k.startswith("scope/")},
            "input_width": input_width,
            "kernel_gbytes": moved["total"] / 1e9,
            "kernel_gbytes_by_phase": {k.removeprefix("scope/"): v / 1e9
                                       for k, v in moved.items() if k.startswith("scope/")},
            "xla_gflop_loop_bodies_once": cost.get("flops", float("nan")) / 1e9,
            "xla_gbytes_accessed_loop_bodies_once": cost.get("bytes accessed",
                                                             float("nan")) / 1e9,
            "compile_s": compile_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="gate")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--variants", nargs="+", default=["1:1", "20:1", "20:0.8"],
                        help="n_step:td_lambda pairs")
    parser.add_argument("--models", type=model_variant, nargs="+", default=[()],
                        help="WorldModelConfig variants, each NAME=VALUE[,NAME=VALUE] ('' = the "
                             "defaults), e.g. split_first_layer=True")
    parser.add_argument("--out", default=None, help="JSON record (optional)")
    args = parser.parse_args()
    base = preset(args.preset, task=args.task)
    spec = EnvSpec.from_env(envs_mjx.make(args.task))
    rows = []
    for variant, model in itertools.product(args.variants, args.models):
        n_step, td_lambda = variant.split(":")
        cfg = base.with_(**{"update.n_step": int(n_step), "update.td_lambda": float(td_lambda)},
                         **model_overrides(model))
        rows.append({**update_cost(cfg, spec), "model": variant_label(model)})
        r = rows[-1]
        print(f"[{r['model']}] n_step {r['n_step']:>3}  td_lambda {r['td_lambda']:<4}  "
              f"policy times {r['policy_times']:>3}  {r['gflop']:8.1f} GFLOP, "
              f"{r['unaligned_gflop']:6.1f} "
              f"of them {r['input_width']} wide  (XLA's cost analysis, loop bodies once: "
              f"{r['xla_gflop_loop_bodies_once']:.1f}; compiled in {r['compile_s']:.0f} s); "
              f"kernels move {r['kernel_gbytes']:.1f} GB\n"
              f"    by phase: " + ", ".join(f"{k} {v:.1f}" for k, v in
                                           r["gflop_by_phase"].items()), flush=True)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump({**provenance(), "task": args.task,
                       "preset": args.preset, "batch_size": base.update.batch_size,
                       "variants": rows}, f, indent=2)


if __name__ == "__main__":
    main()
