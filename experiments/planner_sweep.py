"""A trained team under planner variants: the KL early stop and lost messages (SPEC §5, §6).

Loads run ``K`` of a training job (its ``config.json`` and latest checkpoint, as
``experiments.rollout`` does) and evaluates it, with the planner's mean actions in the fixed
agent order, once per variant of the planner config:

* ``kl``: the KL threshold eta of the early stop (paper App. C.2: time saved and return lost);
  reported with the MPPI iterations actually used per agent and control step, and the
  median wall time of one batched evaluation control step;
* ``drop``: the per-link probability ``exec_drop_prob`` that a predecessor's message is lost
  at execution, with the communication cache (the predecessor's cached trajectory shifted by
  one step) and without it (an empty slot); ``--drop 1`` without the cache plans with no
  messages at all (DecWM's input at test time, with the SeqWM-trained models);
* ``order``: the fixed agent order against the reversed one (who gives way to whom);
* ``idle``: agent ``j``'s executed actions replaced by zeros (a quadruped's zero velocity
  command: its robot stands still; it still plans and broadcasts): can the others do the
  task without it?
* ``variants``: any PlannerConfig fields, e.g. ``--variants num_samples=512,iterations=6``
  (more search than the team was trained with: does a better plan exist in its own model?),
  timed like the thresholds (``iterations=6,kl_threshold=2``: the early stop at the paper's
  K = 6 on a team trained with fewer iterations).

Every variant uses the same episodes (same reset and planner keys). Writes a JSON record and
prints markdown tables.

    python -m experiments.planner_sweep RUN_DIR [--seed-index K] [--episodes 32]
        [--kl none 0 0.1 0.5 1 2 5] [--drop 0 0.1 0.3 0.5] [--order fixed reversed] [--idle J ...]
        [--variants FIELD=VALUE[,FIELD=VALUE...] ...]
        [--out RUN_DIR/planner_sweep.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import statistics
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

from experiments.rollout import team_params
from seqwm_jax.config import PlannerConfig
from seqwm_jax.evaluation import Override, episode_success, episode_sums, planner_episode
from seqwm_jax.train import Trainer, load_config


def idle_override(agent: int) -> Override:
    """The executed actions with agent ``agent``'s replaced by zeros (its plan is kept)."""
    return lambda state, acts: acts.at[agent].set(0.0)


def make_evaluation(trainer: Trainer, pcfg: PlannerConfig, episodes: int,
                    order: Sequence[int] | None = None, idle: int | None = None):
    """Jitted ``(params, key) -> per-episode metrics`` of one planner config, the agents
    planning in ``order`` (default: by index), agent ``idle`` (if any) executing zeros.

    Metrics: success (any step), return, length, and the MPPI iterations used, summed over
    alive agent-steps (divide by ``agent_steps`` for the mean).
    """
    n = trainer.spec.num_agents
    order = None if order is None else jnp.asarray(order)
    override = None if idle is None else idle_override(idle)

    def emit(state, acts, info):
        return {"success": state.info["success"],
                "summed": {"return": state.reward, "iterations": jnp.sum(info.iterations)}}

    def episode(params, key):
        _, steps = planner_episode(trainer.eval_env, trainer.wm, pcfg, params, key,
                                   length=trainer.spec.episode_length,
                                   discount=trainer.discount, emit=emit, order=order,
                                   override=override)
        alive = steps["alive"]
        length = jnp.sum(alive)
        return dict(episode_sums(steps["summed"], alive), length=length,
                    success=episode_success(steps["success"], alive), agent_steps=length * n)

    return jax.jit(lambda params, key: jax.vmap(episode, in_axes=(None, 0))(
        params, jax.random.split(key, episodes)))


def same_plans(pcfg: PlannerConfig, order: Sequence[int] | None,
               n: int) -> tuple[PlannerConfig, tuple[int, ...] | None]:
    """The canonical form of a variant: two variants of one form plan identically. Agents
    keep their keys by id, so the order by index is the default order, and the cache is read
    only for a dropped message, so without drops ``use_cache`` changes nothing."""
    if pcfg.exec_drop_prob == 0.0:
        pcfg = dataclasses.replace(pcfg, use_cache=True)
    if order is not None and list(order) == list(range(n)):
        order = None
    return pcfg, None if order is None else tuple(order)


def evaluate_variant(trainer: Trainer, params: Any, over: dict, key: jax.Array,
                     episodes: int, reps: int, order: Sequence[int] | None = None,
                     memo: dict | None = None, idle: int | None = None) -> dict:
    """Success/return/iterations of one variant (``over``: PlannerConfig fields; ``order``
    and ``idle`` as in :func:`make_evaluation`), and the median wall time per control step.

    ``memo`` (a dict kept across calls) holds each canonical variant's compiled evaluation
    and results (:func:`same_plans`): the default sweep names the baseline four times (no
    early stop, no drops with and without the cache, the fixed order), and it compiles once.
    """
    pcfg = dataclasses.replace(trainer.cfg.planner, **over)
    memo = {} if memo is None else memo
    form = (*same_plans(pcfg, order, trainer.spec.num_agents), idle)
    if form not in memo:
        fn = make_evaluation(trainer, form[0], episodes, form[1], idle)
        start = time.perf_counter()
        out = jax.block_until_ready(fn(params, key))  # compiles
        memo[form] = {"fn": fn, "out": out, "first": time.perf_counter() - start, "times": []}
    entry = memo[form]
    while len(entry["times"]) < reps:
        start = time.perf_counter()
        jax.block_until_ready(entry["fn"](params, key))
        entry["times"].append(time.perf_counter() - start)
    out, times = entry["out"], entry["times"][:reps]
    steps = trainer.spec.episode_length
    return {**over, "success": float(out["success"].mean()),
            "return": float(out["return"].mean()), "length": float(out["length"].mean()),
            "iterations_per_agent_step": float(out["iterations"].sum() /
                                               out["agent_steps"].sum()),
            "ms_per_control_step": 1e3 * statistics.median(times) / steps if times else None,
            "first_call_s": entry["first"]}


def parse_variant(text: str, base: PlannerConfig) -> dict[str, Any]:
    """``"num_samples=512,iterations=6"`` -> PlannerConfig overrides, typed like ``base``'s
    fields; an unknown field or a bad value raises ``ValueError`` naming it."""
    fields = {f.name for f in dataclasses.fields(PlannerConfig)}
    over: dict[str, Any] = {}
    for item in filter(None, text.split(",")):
        name, sep, value = item.partition("=")
        if not sep or name not in fields:
            raise ValueError(f"--variants: {item!r} is not FIELD=VALUE with FIELD one of "
                             f"{sorted(fields)}")
        current = getattr(base, name)
        kind = float if current is None else type(current)
        over[name] = value.lower() == "true" if kind is bool else kind(value)
    dataclasses.replace(base, **over)  # validates
    return over


def markdown(rows: list[dict], cols: list[str]) -> str:
    fmt = lambda v: "–" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--seed-index", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--kl", nargs="*", default=["none", "0", "0.1", "0.5", "1", "2", "5"],
                        help="KL thresholds eta ('none' = all K iterations)")
    parser.add_argument("--drop", type=float, nargs="*", default=[0.0, 0.1, 0.3, 0.5],
                        help="exec_drop_prob values, each with and without the cache")
    parser.add_argument("--order", nargs="*", default=["fixed", "reversed"],
                        choices=["fixed", "reversed"], help="agent orders to compare")
    parser.add_argument("--idle", type=int, nargs="*", default=[],
                        help="agents that execute zero actions (a quadruped stands still), one "
                             "at a time")
    parser.add_argument("--variants", nargs="*", default=[],
                        help="PlannerConfig overrides, one comma-separated set per variant")
    parser.add_argument("--reps", type=int, default=3, help="timed repeats per variant")
    parser.add_argument("--out", help="JSON path (default RUN_DIR/planner_sweep.json)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)

    cfg = load_config(args.run_dir)
    trainer = Trainer(cfg)
    params, env_steps = team_params(trainer, args.run_dir, args.seed_index, False)
    key = jax.random.key(12345)
    record = {"run_dir": args.run_dir, "task": cfg.task, "seed_index": args.seed_index,
              "env_steps": env_steps, "episodes": args.episodes,
              "device": jax.devices()[0].device_kind, "kl": [], "drop": [], "order": [],
              "idle": [], "variants": []}
    out = args.out or os.path.join(args.run_dir, "planner_sweep.json")

    def save(section: str, row: dict) -> None:
        record[section].append(row)
        with open(out, "w") as f:  # after every row: a run cut short keeps what it measured
            json.dump(record, f, indent=1)
        print(section, row, flush=True)

    memo: dict = {}
    run = functools.partial(evaluate_variant, trainer, params, key=key,
                            episodes=args.episodes, memo=memo)
    for k in args.kl:
        save("kl", run({"kl_threshold": None if k == "none" else float(k)}, reps=args.reps))
    for p in args.drop:
        for cache in (True, False):
            save("drop", run({"exec_drop_prob": p, "use_cache": cache}, reps=0))
    n = trainer.spec.num_agents
    for name in args.order:
        order = list(range(n)) if name == "fixed" else list(range(n))[::-1]
        save("order", {"order": name, **run({}, reps=0, order=order)})
    for agent in args.idle:
        if not 0 <= agent < n:
            raise ValueError(f"--idle: agent {agent} is not one of the team's {n}")
        save("idle", {"idle": agent, **run({}, reps=0, idle=agent)})
    for text in args.variants:
        save("variants", {"variant": text, **run(parse_variant(text, cfg.planner),
                                                 reps=args.reps)})
    print(f"\n{cfg.task}, run {args.seed_index}, {env_steps} env steps, {args.episodes} "
          f"episodes, {record['device']}\n")
    print(markdown(record["kl"], ["kl_threshold", "iterations_per_agent_step",
                                  "ms_per_control_step", "success", "return"]))
    print()
    print(markdown(record["drop"], ["exec_drop_prob", "use_cache", "success", "return"]))
    print()
    print(markdown(record["order"], ["order", "success", "return", "length"]))
    if record["idle"]:
        print()
        print(markdown(record["idle"], ["idle", "success", "return", "length"]))
    if record["variants"]:
        print()
        print(markdown(record["variants"], ["variant", "iterations_per_agent_step",
                                            "ms_per_control_step", "success", "return"]))


if __name__ == "__main__":
    main()
