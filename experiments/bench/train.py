"""Training throughput: gradient updates/s and planner-collected env steps/s (SPEC §5).

Both are timed on the real jitted iteration of :class:`seqwm_jax.train.Trainer`:
updates/s from the pretraining phase (a ``lax.scan`` of sequential updates on replay batches,
no collection); env steps/s from the training phase with a single update per iteration (so it
is almost all planner + MJX collection). Medians of repeated calls after warm-up. Each figure
is measured for every ``--seeds`` count (runs vmapped in one program; rates are per program and
per seed-run) and every ``--precisions`` matmul algorithm, with the losses of the last timed
update call beside it so a faster precision that learns worse shows.

    python -m experiments.bench.train --preset default --task gate --seeds 1 3
    python -m experiments.bench.train --preset smoke        # CPU check
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import time

import jax

from seqwm_jax.config import preset
from seqwm_jax.train import PRETRAIN, SEED, TRAIN, Trainer


def _time(fn, state, phase, repeats: int):
    state, out = fn(state, phase)  # warm-up (compiles)
    jax.block_until_ready(out)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state, out = fn(state, phase)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - start)
    return state, statistics.median(times)


def _seeded(trainer: Trainer, seed: int):
    ts = trainer.init(jax.random.key(seed))
    tc = trainer.cfg.train
    for _ in range(max(1, tc.seed_steps // (tc.num_envs * tc.steps_per_iter))):
        ts, _ = trainer.iteration(ts, jax.numpy.int32(SEED))
    return ts


def _variant(cfg, seeds: int, precision: str) -> dict:
    return {"num_seeds": seeds, "precision": precision}


def bench_updates(cfg, updates_per_call: int, repeats: int) -> dict:
    tc = cfg.train
    utd = updates_per_call / (tc.num_envs * tc.steps_per_iter)
    trainer = Trainer(cfg.with_(**{"train.utd_ratio": utd}))
    ts = _seeded(trainer, cfg.seed)
    ts, t = _time(trainer.iteration, ts, jax.numpy.int32(PRETRAIN), repeats)
    _, metrics = trainer.iteration(ts, jax.numpy.int32(PRETRAIN))
    losses = {k: float(jax.numpy.mean(v)) for k, v in metrics.items() if "loss" in k}
    return {**_variant(cfg, tc.num_seeds, tc.matmul_precision),
            "updates_per_call": trainer.num_updates, "seconds_per_call": t,
            "updates_per_s": trainer.num_updates / t,
            "seed_updates_per_s": tc.num_seeds * trainer.num_updates / t,
            "batch_size": cfg.update.batch_size, "horizon": cfg.update.horizon,
            "losses_after": losses}


def bench_collection(cfg, repeats: int) -> dict:
    tc = cfg.train
    trainer = Trainer(cfg.with_(**{"train.utd_ratio": 1.0 / (tc.num_envs * tc.steps_per_iter)}))
    ts = _seeded(trainer, cfg.seed)
    _, t = _time(trainer.iteration, ts, jax.numpy.int32(TRAIN), repeats)
    steps = tc.num_envs * tc.steps_per_iter * tc.num_seeds
    return {**_variant(cfg, tc.num_seeds, tc.matmul_precision),
            "num_envs": tc.num_envs, "steps_per_iter": tc.steps_per_iter,
            "seconds_per_call": t, "env_steps_per_s": steps / t,
            "agent_steps_per_s": steps * trainer.spec.num_agents / t}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="gate")
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--num-envs", type=int, nargs="*", default=None,
                        help="collection batch sizes (default: the preset's)")
    parser.add_argument("--updates-per-call", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1],
                        help="seed-runs vmapped in one program")
    parser.add_argument("--precisions", nargs="+", default=["default"],
                        help="TrainConfig.matmul_precision values")
    parser.add_argument("--skip", nargs="*", default=[], choices=["updates", "collection"])
    parser.add_argument("--out", default="experiments/results/bench_train.json")
    args = parser.parse_args()
    base = preset(args.preset, task=args.task)
    result = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
              "date": datetime.date.today().isoformat(), "task": args.task,
              "preset": args.preset, "updates": [], "collection": []}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    print(f"device {result['device']}  task {args.task}  preset {args.preset}", flush=True)
    for seeds in args.seeds:
        for precision in args.precisions:
            cfg = base.with_(**{"train.num_seeds": seeds, "train.matmul_precision": precision})
            if "updates" not in args.skip:
                u = bench_updates(cfg, args.updates_per_call, args.repeats)
                result["updates"].append(u)
                print(f"seeds {seeds} {precision}: {u['updates_per_s']:.1f} updates/s "
                      f"({u['seed_updates_per_s']:.1f} seed-updates/s; batch "
                      f"{u['batch_size']}, H {u['horizon']}, {u['updates_per_call']} per call) "
                      f"losses {u['losses_after']}", flush=True)
            for n in [] if "collection" in args.skip else args.num_envs or [cfg.train.num_envs]:
                c = bench_collection(cfg.with_(**{"train.num_envs": n, "train.seed_steps":
                                                  n * cfg.train.steps_per_iter}), args.repeats)
                result["collection"].append(c)
                print(f"seeds {seeds} {precision}: {n} envs {c['env_steps_per_s']:.0f} env "
                      f"steps/s ({c['seconds_per_call'] * 1e3:.1f} ms/iter)", flush=True)
            with open(args.out, "w") as f:  # after every variant: a cut-short run keeps rows
                json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
