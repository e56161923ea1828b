"""Training throughput: gradient updates/s and planner-collected env steps/s (SPEC §5).

Both are timed on the real jitted iteration of :class:`seqwm_jax.train.Trainer`:
updates/s from the pretraining phase (a ``lax.scan`` of sequential updates on replay batches,
no collection); env steps/s from the training phase with a single update per iteration (so it
is almost all planner + MJX collection). Medians of repeated calls after warm-up.

    python -m experiments.bench.train --preset default --task gate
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


def bench_updates(cfg, updates_per_call: int, repeats: int) -> dict:
    tc = cfg.train
    utd = updates_per_call / (tc.num_envs * tc.steps_per_iter)
    trainer = Trainer(cfg.with_(**{"train.utd_ratio": utd}))
    ts = _seeded(trainer, cfg.seed)
    _, t = _time(trainer.iteration, ts, jax.numpy.int32(PRETRAIN), repeats)
    return {"updates_per_call": trainer.num_updates, "seconds_per_call": t,
            "updates_per_s": trainer.num_updates / t,
            "batch_size": cfg.update.batch_size, "horizon": cfg.update.horizon}


def bench_collection(cfg, repeats: int) -> dict:
    tc = cfg.train
    trainer = Trainer(cfg.with_(**{"train.utd_ratio": 1.0 / (tc.num_envs * tc.steps_per_iter)}))
    ts = _seeded(trainer, cfg.seed)
    _, t = _time(trainer.iteration, ts, jax.numpy.int32(TRAIN), repeats)
    steps = tc.num_envs * tc.steps_per_iter
    return {"num_envs": tc.num_envs, "steps_per_iter": tc.steps_per_iter,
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
    parser.add_argument("--out", default="experiments/results/bench_train.json")
    args = parser.parse_args()
    cfg = preset(args.preset, task=args.task)
    rows = {"updates": bench_updates(cfg, args.updates_per_call, args.repeats), "collection": []}
    for n in args.num_envs or [cfg.train.num_envs]:
        c = cfg.with_(**{"train.num_envs": n, "train.seed_steps": n * cfg.train.steps_per_iter})
        rows["collection"].append(bench_collection(c, args.repeats))
    result = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
              "date": datetime.date.today().isoformat(), "task": args.task,
              "preset": args.preset, **rows}
    u = rows["updates"]
    print(f"device {result['device']}  task {args.task}  preset {args.preset}")
    print(f"updates/s: {u['updates_per_s']:.1f}  (batch {u['batch_size']}, H {u['horizon']}, "
          f"{u['updates_per_call']} per call, {u['seconds_per_call'] * 1e3:.1f} ms)")
    print(f"{'num_envs':>9} {'env steps/s':>12} {'agent steps/s':>14} {'ms/iter':>9}")
    for c in rows["collection"]:
        print(f"{c['num_envs']:>9} {c['env_steps_per_s']:>12.0f} {c['agent_steps_per_s']:>14.0f} "
              f"{c['seconds_per_call'] * 1e3:>9.1f}")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
