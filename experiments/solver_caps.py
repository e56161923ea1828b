"""How far a capped MJX constraint solver moves a task's physics from the converged solution.

    python -m experiments.solver_caps --task hands_over --envs 64 --steps 100 --caps 4:6 4:3 4:2 2:3
    python -m experiments.solver_caps --task hands_over --caps 4:6 cg:8:6 cg:16:6   # CG for Newton
    python -m experiments.solver_caps --task gate --reference 4:8 --caps 4:3 --action-mean 1 0 0 \
        --action-noise 0.5       # robots driven into the wall and each other: contacts at stake

Rolls ``--envs`` auto-reset environments out for ``--steps`` control steps with random actions
(uniform in [-1, 1], or ``--action-mean`` plus uniform ``±--action-noise``, clipped) under the
reference solver (``--reference``, ``[solver:]iterations:ls_iterations``; the
default 50:20, Newton, is converged), and at every step also steps each capped solver
(``--caps``, the same form; ``cg:`` for conjugate gradients) from the
*same* state with the same action. The one-step errors against the reference, over all
(step, env) pairs, are what a cap costs, free of the chaos that separates two free rollouts:

- ``dqvel_rel``: ‖v_cap − v_ref‖ / ‖v_ref − v_0‖, the velocity error relative to the step's own
  velocity change (the solver's output is the constraint force, so the velocity carries it);
- ``qpos_max``: the largest coordinate error of the next ``qpos`` (m or rad);
- ``reward_abs``: |r_cap − r_ref| of the team reward.

Why it matters on a GPU: under ``vmap`` MJX's line search (a ``scan`` over ``ls_iterations`` with
a ``cond`` inside) becomes a ``select`` and always runs every iteration, and the Newton
``while_loop`` runs until the slowest env of the batch has converged, so the caps set the
solver's kernel count whatever the envs need (docs/PERFORMANCE.md, "Forty-seventh session").
Writes a JSON with the provenance to ``--out``.
"""

from __future__ import annotations

import argparse
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from experiments.bench import provenance

QUANTILES = (0.5, 0.9, 0.99, 1.0)
"""Summary quantiles of each error over the (step, env) pairs; 1.0 is the maximum."""


class Cap(NamedTuple):
    """A solver and its caps: MJX's ``opt.solver``, ``opt.iterations``, ``opt.ls_iterations``."""

    solver: str
    iterations: int
    ls_iterations: int

    def __str__(self) -> str:
        prefix = "" if self.solver == "newton" else f"{self.solver}:"
        return f"{prefix}{self.iterations}:{self.ls_iterations}"


def parse_cap(text: str) -> Cap:
    """``"4:6"`` -> Newton, 4 iterations of at most 6 line-search iterations each;
    ``"cg:16:6"`` -> conjugate gradients, 16 iterations."""
    parts = text.split(":")
    if len(parts) == 2:
        parts = ["newton", *parts]
    if len(parts) != 3 or not (parts[1].isdigit() and parts[2].isdigit()):
        raise ValueError(f"a cap is [SOLVER:]ITERATIONS:LS_ITERATIONS, got {text!r}")
    return Cap(parts[0], int(parts[1]), int(parts[2]))


def one_step_errors(before, ref, cap) -> dict[str, jax.Array]:
    """Per-env errors of ``cap`` (a batched ``EnvState`` after one step) against ``ref``
    (the reference's step from the same ``before``); each ``(envs,)``."""
    v0, v_ref, v_cap = before.data.qvel, ref.data.qvel, cap.data.qvel
    change = jnp.linalg.norm(v_ref - v0, axis=-1)
    return {
        "dqvel_rel": jnp.linalg.norm(v_cap - v_ref, axis=-1) / jnp.maximum(change, 1e-6),
        "qpos_max": jnp.max(jnp.abs(cap.data.qpos - ref.data.qpos), axis=-1),
        "reward_abs": jnp.abs(cap.reward - ref.reward),
    }


def make_compare(task: str, envs: int, steps: int, reference: Cap, caps: list[Cap],
                 action_mean: tuple[float, ...] = (0.0,), action_noise: float = 1.0):
    """A jitted ``key -> {cap: {error: (steps, envs)}}`` over one reference rollout whose
    actions are ``clip(action_mean + U(-action_noise, action_noise))`` (``action_mean``
    broadcast over the action's last axis: one value per action component, or one for all)."""
    def build(cap: Cap):
        return envs_mjx.make(task, solver=cap.solver, solver_iterations=cap.iterations,
                             ls_iterations=cap.ls_iterations)

    ref_env = build(reference)
    cap_steps = {cap: jax.vmap(build(cap).step) for cap in caps}
    ref_step = jax.vmap(ref_env.step)
    shape = (envs, ref_env.num_agents, ref_env.action_size)
    mean = jnp.broadcast_to(jnp.asarray(action_mean, jnp.float32), shape[-1:])

    def body(state, key):
        noise = jax.random.uniform(key, shape, minval=-action_noise, maxval=action_noise)
        action = jnp.clip(mean + noise, -1.0, 1.0)
        ref = ref_step(state, action)
        errors = {cap: one_step_errors(state, ref, step(state, action))
                  for cap, step in cap_steps.items()}
        return ref, errors

    @jax.jit
    def compare(key):
        k_reset, k_steps = jax.random.split(key)
        state = jax.vmap(ref_env.reset)(jax.random.split(k_reset, envs))
        return jax.lax.scan(body, state, jax.random.split(k_steps, steps))[1]

    return compare


def summarise(errors: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Each error's quantiles (``QUANTILES``) over every (step, env) pair, and for the velocity
    error the share of pairs it changes at all (where a cap can matter: contacts) and the
    shares above 1% and 10%."""
    out = {name: {f"q{q:g}": float(np.quantile(v, q)) for q in QUANTILES}
           for name, v in errors.items()}
    rel = errors["dqvel_rel"]
    out["dqvel_rel"].update(changed=float(np.mean(rel > 0)),
                            above_1pct=float(np.mean(rel > 0.01)),
                            above_10pct=float(np.mean(rel > 0.1)))
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="hands_over", choices=list(envs_mjx.TASKS))
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=100, help="control steps of the reference rollout")
    p.add_argument("--reference", default="50:20",
                   help="[SOLVER:]ITERATIONS:LS_ITERATIONS, converged")
    p.add_argument("--caps", nargs="+", default=["4:6", "4:3", "4:2", "2:3"])
    p.add_argument("--action-mean", type=float, nargs="+", default=[0.0],
                   help="per action component (or one for all); e.g. 1 0 0 drives a "
                        "quadruped forward")
    p.add_argument("--action-noise", type=float, default=1.0,
                   help="half-width of the uniform noise around --action-mean")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="experiments/results/solver_caps.json")
    args = p.parse_args(argv)
    reference, caps = parse_cap(args.reference), [parse_cap(c) for c in args.caps]

    compare = make_compare(args.task, args.envs, args.steps, reference, caps,
                           tuple(args.action_mean), args.action_noise)
    errors = jax.device_get(compare(jax.random.PRNGKey(args.seed)))
    report = {"experiment": "one-step error of capped MJX solvers against a converged one",
              **provenance(), "task": args.task, "envs": args.envs, "steps": args.steps,
              "reference": args.reference, "action_mean": args.action_mean,
              "action_noise": args.action_noise, "caps": {}}
    print(f"{args.task}: {args.envs} envs x {args.steps} steps against {args.reference}")
    print(f"{'cap':>7s} {'dv/dv median':>13s} {'p99':>9s} {'max':>9s} {'>0':>7s} {'>1%':>7s}"
          f" {'>10%':>7s} {'qpos max':>9s} {'reward p99':>11s}")
    for cap in caps:
        s = summarise({k: np.asarray(v) for k, v in errors[cap].items()})
        name = str(cap)
        report["caps"][name] = s
        rel = s["dqvel_rel"]
        print(f"{name:>7s} {rel['q0.5']:13.2e} {rel['q0.99']:9.2e} {rel['q1']:9.2e}"
              f" {rel['changed']:7.4f} {rel['above_1pct']:7.3f} {rel['above_10pct']:7.3f}"
              f" {s['qpos_max']['q1']:9.2e} {s['reward_abs']['q0.99']:11.2e}")
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
