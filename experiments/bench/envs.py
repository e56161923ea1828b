"""Benchmark of the MJX environments: env steps/s and agent-steps/s per task and batch size.

    python -m experiments.bench.envs                       # defaults: CPU-sized or GPU-sized
    python -m experiments.bench.envs --tasks gate --sizes 1024,4096 --set solver_iterations=2
    python -m experiments.bench.envs --tasks hands_over --sizes 4096 --variant ls_iterations=6 \
        --variant ls_iterations=3      # an A/B: the variants' rows alternate in one process

Each measurement jits ``lax.scan`` over ``--steps`` control steps of ``vmap(env.step)`` (the
auto-reset env, random actions drawn inside the scan, so nothing leaves the device), runs it
once to compile and warm up, then reports the median of ``--repeats`` timed runs (each ended by
``block_until_ready``). The floor beside each row: every physics substep reads and writes each
env's ``mjx.Data`` once, at the copy bandwidth measured at the start. Writes a JSON with the
device, versions, date and commit to ``--out``.

``--profile DIR`` also traces each row (after the timed runs) and splits its kernels and kernel
time by the stages mujoco.mjx names with ``jax.named_scope`` (``MJX_STAGES``), beside the
optimised HLO's census of the same stages (``experiments.bench.attribute``): which part of a
physics step a slow task waits on. On a CPU only the census is filled (no device trace).

    python -m experiments.bench.envs --tasks hands_over --sizes 4096 --steps 20 --repeats 3 \
        --profile $OUT/etrace
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import statistics
import time
from typing import Any

import jax
import jax.numpy as jnp
import mujoco

import envs_mjx
from experiments.bench import copy_bandwidth, provenance
from experiments.bench.attribute import attribute_dir
from experiments.bench.hlo import census
from experiments.bench.trace import trace_calls

MJX_STAGES = ("fwd_position", "fwd_velocity", "fwd_actuation", "fwd_acceleration", "solve",
              "euler", "implicit", "rungekutta4")
"""The stages of a physics step that ``mujoco.mjx._src.forward`` traces in ``jax.named_scope``s
(collision and the constraint rows are inside ``fwd_position``); the env's own code around
them (actions, rewards, observations, auto-reset) counts as ``other``."""

PROFILED_RUNS = 3
"""Rollouts traced per row under ``--profile``; the figures are per rollout (``--steps``)."""


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _split_top_level(text: str) -> list[str]:
    """``"a=1,b=(2, 3)"`` -> ``["a=1", "b=(2, 3)"]``: commas inside brackets stay."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += (ch in "([{") - (ch in ")]}")
        if ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    return [*parts, text[start:]]


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["a=1", "b=x,c=(2.5, 3)"]`` -> ``{"a": 1, "b": "x", "c": (2.5, 3)}`` (values as Python
    literals where they parse, else strings)."""
    overrides = {}
    for item in (part for text in items for part in _split_top_level(text) if part):
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"an override is NAME=VALUE, got {item!r}")
        overrides[name] = _parse_value(value)
    return overrides


def make_rollout(env, batch: int, steps: int):
    """A jitted ``(state, key) -> (state, reward_sum)`` running ``steps`` batched steps."""
    vstep = jax.vmap(env.step)
    shape = (batch, env.num_agents, env.action_size)

    def body(carry, key):
        state, total = carry
        action = jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)
        state = vstep(state, action)
        return (state, total + state.reward.sum()), None

    @jax.jit
    def rollout(state, key):
        (state, total), _ = jax.lax.scan(body, (state, jnp.zeros(())), jax.random.split(key, steps))
        return state, total

    return rollout


def data_bytes_per_env(data, batch: int) -> int:
    """Bytes of one env's ``mjx.Data`` (every array leaf of the batched data over ``batch``):
    what a substep must at least read and write once, the memory floor's unit."""
    leaves = [x for x in jax.tree_util.tree_leaves(data) if hasattr(x, "nbytes")]
    return sum(int(x.nbytes) for x in leaves) // batch


def profile_rollout(rollout, state, key, directory: str) -> dict:
    """Kernels and kernel time per rollout by MJX stage (a trace of ``PROFILED_RUNS``
    rollouts), the top kernels, and the optimised HLO's instruction census by stage."""
    hlo = rollout.lower(state, key).compile().as_text()
    os.makedirs(directory, exist_ok=True)
    with open(os.path.join(directory, "rollout.hlo.txt"), "w") as f:
        f.write(hlo)
    _, summary = trace_calls(lambda carry: (rollout(*carry)[0], carry[1]), (state, key),
                             PROFILED_RUNS, directory, top=25)
    stages = attribute_dir(directory, PROFILED_RUNS, MJX_STAGES)["kernels"]
    return {"summary": summary, "stages": stages, "census": census(hlo, MJX_STAGES)}


def bench_one(task: str, batch: int, steps: int, repeats: int, overrides: dict,
              bandwidth: float, profile_dir: str | None = None) -> dict:
    env = envs_mjx.make(task, **overrides)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    rollout = make_rollout(env, batch, steps)
    t0 = time.perf_counter()
    state, total = jax.block_until_ready(rollout(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        state, total = jax.block_until_ready(rollout(state, jax.random.PRNGKey(2 + r)))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    env_steps = batch * steps / med
    data_bytes = data_bytes_per_env(state.data, batch)
    # Floor: every substep reads and writes each env's mjx.Data once at the measured rate.
    floor_s = 2 * env.n_substeps * batch * data_bytes / bandwidth
    profile = ({"profile": profile_rollout(rollout, state, jax.random.PRNGKey(2),
                                           os.path.join(profile_dir, f"{task}_{batch}"))}
               if profile_dir else {})
    return {
        **profile,
        "task": task,
        "batch": batch,
        "num_agents": env.num_agents,
        "steps_per_run": steps,
        "repeats": repeats,
        "median_s": med,
        "min_s": min(times),
        "env_steps_per_s": env_steps,
        "agent_steps_per_s": env_steps * env.num_agents,
        "ms_per_batched_step": 1e3 * med / steps,
        "first_call_s": compile_s,
        "substeps": env.n_substeps,
        "data_bytes_per_env": data_bytes,
        "memory_floor_ms_per_batched_step": 1e3 * floor_s,
        "measured_over_floor": med / steps / floor_s,
        "overrides": {k: repr(v) for k, v in overrides.items()},
    }


DEFAULT_TASKS = "gate,gate5,pushbox,shepherd"


def _use_tasks_xla_flags(argv: list[str] | None) -> None:
    """The ``--tasks``' CPU flags (``envs_mjx.use_task_xla_flags``), set before anything
    starts JAX: XLA reads ``XLA_FLAGS`` then."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--tasks", default=DEFAULT_TASKS)
    for task in pre.parse_known_args(argv)[0].tasks.split(","):
        if task in envs_mjx.TASKS:
            envs_mjx.use_task_xla_flags(task)


def main(argv: list[str] | None = None) -> dict:
    _use_tasks_xla_flags(argv)
    on_gpu = jax.default_backend() == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default=DEFAULT_TASKS,
                   help=f"comma-separated, from {list(envs_mjx.TASKS)}")
    p.add_argument("--sizes", default="256,1024,4096" if on_gpu else "1,32",
                   help="comma-separated batch sizes (number of parallel envs)")
    p.add_argument("--steps", type=int, default=100 if on_gpu else 20,
                   help="control steps per timed run")
    p.add_argument("--repeats", type=int, default=5, help="timed runs (median reported)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="config override for every task, e.g. solver_iterations=2")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=VALUE[,...]",
                   help="a variant's overrides on top of --set; with several, each task and "
                        "size runs every variant in turn (an A/B in one process)")
    p.add_argument("--out", default="experiments/results/bench_envs.json")
    p.add_argument("--profile", metavar="DIR", default=None,
                   help="also trace each row into DIR/<task>_<batch> and split its kernels "
                        "by MJX stage (MJX_STAGES)")
    args = p.parse_args(argv)

    tasks = [t for t in args.tasks.split(",") if t]
    for t in tasks:
        if t not in envs_mjx.TASKS:
            raise SystemExit(f"unknown task {t!r}; valid: {list(envs_mjx.TASKS)}")
    sizes = [int(s) for s in args.sizes.split(",") if s]
    common = parse_overrides(args.set)
    variants = [{**common, **parse_overrides([v])} for v in args.variant] or [common]

    dev = jax.devices()[0]
    header = f"{'task':10s} {'batch':>6s} {'env steps/s':>12s} {'agent steps/s':>14s} " \
             f"{'ms/step':>9s} {'floor ms':>9s} {'compile s':>9s}"
    print(f"device: {dev.device_kind} ({jax.default_backend()}, {os.cpu_count()} CPUs)")
    bandwidth = copy_bandwidth()
    print(f"copy bandwidth {bandwidth / 1e9:.0f} GB/s")
    print(header)
    report = {
        "benchmark": "envs_mjx env step throughput (auto-reset, random actions, lax.scan)",
        **provenance(),
        "cpu_count": os.cpu_count(),
        "mujoco_version": mujoco.__version__,
        "copy_bandwidth_bytes_per_s": bandwidth,
        "results": [],
    }
    rows = [(task, batch, i) for task in tasks for batch in sizes for i in range(len(variants))]
    for task, batch, i in rows:
        overrides = variants[i]
        profile_dir = (os.path.join(args.profile, f"v{i}") if args.profile and len(variants) > 1
                       else args.profile)
        r = bench_one(task, batch, args.steps, args.repeats, overrides, bandwidth, profile_dir)
        report["results"].append(r)
        label = ",".join(f"{k}={v}" for k, v in overrides.items()
                         if k not in common or common[k] != v)
        print(f"{task:10s} {batch:6d} {r['env_steps_per_s']:12.0f} "
              f"{r['agent_steps_per_s']:14.0f} {r['ms_per_batched_step']:9.2f} "
              f"{r['memory_floor_ms_per_batched_step']:9.3f} "
              f"{r['first_call_s']:9.1f} {label}", flush=True)
        if "profile" in r:
            print(f"  by stage per rollout: {json.dumps(r['profile']['stages'])}\n"
                  f"  HLO census per rollout: {json.dumps(r['profile']['census'])}",
                  flush=True)
        if args.out:  # after every row: a run cut by its call's time limit keeps rows
            os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2)
    if args.out:
        print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
