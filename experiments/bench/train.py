"""Training throughput: gradient updates/s and planner-collected env steps/s (SPEC §5).

Both come from one compiled :class:`seqwm_jax.train.Trainer` iteration per variant, at the
config's own schedule: updates/s from the pretraining phase (the ``lax.scan`` of sequential
updates on replay batches, no collection), collection from the training phase minus that
(the same updates plus ``num_envs × steps_per_iter`` planner + MJX steps). Medians of repeated
calls after warm-up. Each figure is measured for every ``--seeds`` count (runs vmapped in one
program; rates per program and per seed-run), ``--precisions`` matmul algorithm, ``--models``
WorldModelConfig variant (e.g. ``input_pad_multiple=1``, ``layer_norm=two_pass``) and
``--num-envs``, with the mean
losses of the timed pretraining calls (same state and keys in every variant) beside it, so a
faster precision that learns worse shows (padding and the LayerNorm form compute the same
function: their losses must agree to rounding).

    python -m experiments.bench.train --preset default --task gate --seeds 1 3 \
        --precisions default BF16_BF16_F32
    python -m experiments.bench.train --preset default --task gate \
        --models input_pad_multiple=1 '' layer_norm=two_pass
    python -m experiments.bench.train --preset smoke        # CPU check
    python -m experiments.bench.train --preset default --profile /tmp/trace   # + kernel profile
    python -m experiments.bench.train --preset default --profile $OUT/ttrace --dump-hlo
    python -m experiments.bench.train --preset default --dump-hlo --out $OUT/train.json
    python -m experiments.bench.attribute $OUT/ttrace/pretrain $OUT/ttrace/train --calls 3

``--profile DIR`` also traces ``--repeats`` pretraining and training iterations of the first
variant and adds their kernel statistics (``experiments.bench.trace``: kernels, busy time and
span per iteration and per update, the costliest kernels) to its row.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp

from experiments.bench import (
    copy_bandwidth,
    model_overrides,
    model_variant,
    provenance,
    variant_label,
)
from experiments.bench.attribute import TRAINER_SCOPES, UPDATE_SCOPES, attribute_dir
from experiments.bench.hlo import kernel_bytes
from experiments.bench.trace import describe, trace_calls
from seqwm_jax.config import preset
from seqwm_jax.train import PRETRAIN, SEED, TRAIN, Trainer


def _median_s(trainer: Trainer, ts, phase: int, repeats: int):
    """(state, median seconds, last metrics) of ``repeats`` iterations after one warm-up."""
    ts, metrics = trainer.iteration(ts, jnp.int32(phase))  # compiles on the first call
    jax.block_until_ready(metrics)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        ts, metrics = trainer.iteration(ts, jnp.int32(phase))
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    return ts, statistics.median(times), metrics


def _profile(trainer: Trainer, ts, phase: int, repeats: int, directory: str):
    """(state, kernel statistics) of ``repeats`` traced iterations of ``phase`` (after
    warm-up; the state is donated to each iteration, so the newest one is returned)."""
    def step(ts):
        return trainer.iteration(ts, jnp.int32(phase))[0]

    ts, summary = trace_calls(step, jax.block_until_ready(step(ts)), repeats, directory)
    if summary.get("kernels_per_call"):
        summary["kernels_per_update"] = summary["kernels_per_call"] / trainer.num_updates
    return ts, summary


def _dump_hlo(trainer: Trainer, ts, directory: str, compress: bool = False) -> dict:
    """Writes the training iteration's optimised HLO (``iteration.hlo.txt``, gzipped as
    ``iteration.hlo.txt.gz`` with ``compress``; the timed calls compiled it, so this is a cache
    hit), for ``experiments.bench.attribute`` to name the phase of each traced kernel (or its
    bytes to be recounted later); returns the bytes its kernels move
    (``experiments.bench.hlo.kernel_bytes``): per iteration of the training phase by phase,
    and per update (what runs inside ``agent.update``, its optimiser steps and per-agent
    parameter slices included, over the iteration's updates)."""
    hlo = trainer.iteration.lower(ts, jnp.int32(TRAIN)).compile().as_text()
    os.makedirs(directory, exist_ok=True)
    path = os.path.join(directory, "iteration.hlo.txt" + (".gz" if compress else ""))
    with (gzip.open if compress else open)(path, "wt") as f:
        f.write(hlo)
    update = kernel_bytes(hlo, ("_update",))["scope/_update"] / trainer.num_updates
    bandwidth = copy_bandwidth()
    return {"per_iteration": kernel_bytes(hlo, UPDATE_SCOPES + TRAINER_SCOPES),
            "per_update": update, "copy_bandwidth_gbps": bandwidth / 1e9,
            "per_update_ms": 1e3 * update / bandwidth}


def bench_variant(cfg, repeats: int, profile_dir: str | None = None,
                  hlo_dir: str | None = None, compress_hlo: bool = False) -> dict:
    """One variant's rates; with ``profile_dir`` its traced iterations, with ``hlo_dir`` its
    optimised HLO and the bytes its kernels move (and, traced too, each kernel's phase)."""
    tc = cfg.train
    trainer = Trainer(cfg)
    start = time.perf_counter()
    ts = trainer.init(jax.random.key(cfg.seed))
    for _ in range(trainer.seed_iters):  # the trainer's own seeding schedule
        ts, _ = trainer.iteration(ts, jnp.int32(SEED))
    jax.block_until_ready(ts.env_steps)
    first_s = time.perf_counter() - start  # init + compile + seeding
    ts, t_updates, metrics = _median_s(trainer, ts, PRETRAIN, repeats)
    ts, t_train, _ = _median_s(trainer, ts, TRAIN, repeats)
    steps = tc.num_envs * tc.steps_per_iter * tc.num_seeds
    t_collect = max(t_train - t_updates, 1e-9)
    profile = {}
    if profile_dir is not None:
        for name, phase in (("pretrain", PRETRAIN), ("train", TRAIN)):
            ts, profile[name] = _profile(trainer, ts, phase, repeats,
                                         os.path.join(profile_dir, name))
    if hlo_dir is not None:  # one program serves both phases (the phase is an argument)
        profile["kernel_bytes"] = _dump_hlo(trainer, ts, hlo_dir, compress_hlo)
        for name in ("pretrain", "train") if profile_dir is not None else ():
            found = attribute_dir(os.path.join(profile_dir, name), repeats)  # traces are large
            profile[name]["phases"] = found["kernels"]
    profile = {"profile": profile} if profile else {}
    return {**profile, "num_seeds": tc.num_seeds, "precision": tc.matmul_precision,
            "num_envs": tc.num_envs, "steps_per_iter": tc.steps_per_iter,
            "batch_size": cfg.update.batch_size, "horizon": cfg.update.horizon,
            "updates_per_iteration": trainer.num_updates, "first_call_s": first_s,
            "updates_s": t_updates, "updates_per_s": trainer.num_updates / t_updates,
            "seed_updates_per_s": tc.num_seeds * trainer.num_updates / t_updates,
            "train_iteration_s": t_train, "collection_s": t_collect,
            "collected_env_steps_per_s": steps / t_collect,
            "end_to_end_env_steps_per_s": steps / t_train,
            "agent_steps_per_s": steps * trainer.spec.num_agents / t_collect,
            "losses": {k: float(jnp.mean(v)) for k, v in metrics.items() if k.endswith("loss")}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="gate")
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--num-envs", type=int, nargs="*", default=None,
                        help="collection batch sizes (default: the preset's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1],
                        help="seed-runs vmapped in one program")
    parser.add_argument("--precisions", nargs="+", default=["default"],
                        help="TrainConfig.matmul_precision values")
    parser.add_argument("--models", type=model_variant, nargs="+", default=[()],
                        help="WorldModelConfig variants, each NAME=VALUE[,NAME=VALUE] ('' = the "
                             "defaults), e.g. input_pad_multiple=1 layer_norm=two_pass")
    parser.add_argument("--out", default="experiments/results/bench_train.json")
    parser.add_argument("--profile", metavar="DIR",
                        help="trace the first variant's iterations into DIR and summarise them")
    parser.add_argument("--dump-hlo", action="store_true",
                        help="record every variant's kernel bytes and write its iteration's "
                             "optimised HLO: with --profile beside each trace "
                             "(DIR/iteration.hlo.txt, the later variants' in DIR/variant<k>), "
                             "else gzipped beside --out (<out>_hlo/variant<k>/)")
    args = parser.parse_args()
    base = preset(args.preset, task=args.task)
    result = {**provenance(), "task": args.task,
              "preset": args.preset, "variants": []}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    print(f"device {result['device']}  task {args.task}  preset {args.preset}", flush=True)
    grid = [(s, p, m, n) for s in args.seeds for p in args.precisions for m in args.models
            for n in args.num_envs or [base.train.num_envs]]
    for seeds, precision, model, n in grid:
        cfg = base.with_(**{"train.num_seeds": seeds, "train.matmul_precision": precision,
                            "train.num_envs": n,
                            "train.seed_steps": max(base.train.seed_steps,
                                                    n * base.train.steps_per_iter)},
                         **model_overrides(model))
        first, k = not result["variants"], len(result["variants"])
        hlo_dir = None
        if args.dump_hlo and args.profile:
            hlo_dir = args.profile if first else os.path.join(args.profile, f"variant{k}")
        elif args.dump_hlo:  # small enough to come back from a lent machine's $OUT
            hlo_dir = os.path.join(os.path.splitext(args.out)[0] + "_hlo", f"variant{k}")
        r = {**bench_variant(cfg, args.repeats, args.profile if first else None, hlo_dir,
                             compress_hlo=not args.profile),
             "model": variant_label(model),
             "pad": cfg.model.input_pad_multiple, "layer_norm": cfg.model.layer_norm}
        result["variants"].append(r)
        print(f"seeds {seeds} {precision} model {variant_label(model)} envs {n}: "
              f"{r['updates_per_s']:.1f} updates/s "
              f"({r['seed_updates_per_s']:.1f} per seed-run), collection "
              f"{r['collected_env_steps_per_s']:.0f} env steps/s, end to end "
              f"{r['end_to_end_env_steps_per_s']:.0f}; first call "
              f"{r['first_call_s']:.0f} s; losses {r['losses']}", flush=True)
        for phase, prof in r.get("profile", {}).items():
            if phase == "kernel_bytes":
                print(f"kernels move {prof['per_update'] / 1e9:.2f} GB per update: "
                      f"{prof['per_update_ms']:.2f} ms at the measured "
                      f"{prof['copy_bandwidth_gbps']:.0f} GB/s", flush=True)
            else:
                print("\n".join(describe(prof, phase)), flush=True)
        with open(args.out, "w") as f:  # after every variant: a cut run keeps rows
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
