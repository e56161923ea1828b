"""A scripted Gate team: what the task pays a team that solves it, for any number of robots.

Gate-5's trained teams stay at 0.00 success (docs/RESULTS.md). Before blaming the learner,
this asks whether the environment and its reward admit the solution at all: a hand-written
controller queues the robots through the opening and parks each beyond the gate in its own
lane, and the script reports, over randomised episodes, its success rate, the step at which
all robots are through, the return and every reward term. Those are the yardstick the
trained teams' numbers are read against.

The queue (:func:`gate_goals`, stateless: it reads the poses only): robots go in order of
their spawn lane's distance to the opening. The first robot not yet clear of the gate lines
up in front of the opening and drives straight through; the next one waits at a staging
point 0.8 m behind the line-up point (beyond the crowding radius) once the first is in line;
the rest hold their spawn positions. A robot 0.5 m past the pass line is clear and drives to
its parking spot, 0.5 m before the end wall in its own lane.

Three reference policies run beside it: ``random`` (uniform commands, as the trainer's
seeding phase), ``forward`` (every robot drives straight ahead) and ``still``.

    python -m experiments.scripted_gate --task gate5 [--n-agents N]
        [--policy scripted random forward still] [--episodes 32] [--seed 0] [--out F.json]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import quad_common as qc
from envs_mjx import registry
from envs_mjx.gate import GateConfig
from envs_mjx.robots import MAX_VEL

STAGING_GAP = 0.8
"""Distance between the line-up point and the staging point, m (> the crowding radius)."""
CLEAR_MARGIN = 0.5
"""A robot this far past ``pass_x`` is clear of the gate and heads to its parking spot, m."""


def queue_ranks(lanes: jax.Array, gate_y: jax.Array) -> jax.Array:
    """Each robot's place in the queue ``(N,)``: 0 for the lane nearest the opening."""
    return jnp.argsort(jnp.argsort(jnp.abs(lanes - gate_y)))


def body_command(pose: jax.Array, goal: jax.Array, speed: float = 0.8,
                 gain: float = 2.0) -> jax.Array:
    """Commands ``(N, 3)`` in [-1, 1] that drive poses ``(N, 3)`` toward ``goal`` ``(N, 2)``
    (proportional, capped at ``speed`` m/s, in the robot's frame) and turn them to face +x."""
    v = gain * (goal - pose[:, :2])
    v = v * jnp.minimum(1.0, speed / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True),
                                                 1e-6))
    body = qc.rotate(v, -pose[:, 2])  # world to robot frame
    yaw_rate = -2.0 * pose[:, 2:]
    return jnp.clip(jnp.concatenate([body, yaw_rate], -1) / jnp.asarray(MAX_VEL), -1.0, 1.0)


def gate_goals(pose: jax.Array, lanes: jax.Array, gate_y: jax.Array,
               cfg: GateConfig) -> jax.Array:
    """The queue's way-point per robot ``(N, 2)`` from the poses ``(N, 3)``, the spawn lanes
    ``(N,)`` and the opening's centre ``gate_y`` (see the module docstring)."""
    xy = pose[:, :2]
    rank = queue_ranks(lanes, gate_y)
    clear = xy[:, 0] > cfg.pass_x + CLEAR_MARGIN
    in_line = (jnp.abs(xy[:, 1] - gate_y) < 0.1) | (xy[:, 0] > cfg.gate_x - 0.4)
    ahead = (rank[None, :] < rank[:, None]) & ~clear[None, :]  # [i, j]: j queues before i
    waiting = ahead.sum(1)
    line_up = jnp.stack([cfg.gate_x - 0.6, gate_y])
    through = jnp.stack([cfg.pass_x + 1.0, gate_y])
    staging = line_up - jnp.array([STAGING_GAP, 0.0])
    front = jnp.where(in_line[:, None], through, line_up)
    may_stage = jnp.all(~ahead | in_line[None, :], axis=1)[:, None]
    second = jnp.where(may_stage, staging, xy)
    park = jnp.stack([jnp.full_like(lanes, cfg.corridor_length - 0.5), lanes], -1)
    goal = jnp.where((waiting == 0)[:, None], front,
                     jnp.where((waiting == 1)[:, None], second, xy))
    return jnp.where(clear[:, None], park, goal)


def scripted(env, state, key: jax.Array | None = None) -> jax.Array:
    """The queue's commands ``(N, 3)`` in ``state``."""
    pose = env.robots.pose(state.data)
    goal = gate_goals(pose, state.info["targets"][:, 1], state.info["gate_y"], env.config)
    return body_command(pose, goal)


POLICIES = {
    "scripted": scripted,
    # References for a learned team's return: uniform random commands (what the trainer's
    # seeding phase plays), every robot driving straight ahead (into the gate wall unless
    # its lane meets the opening), and every robot standing still.
    "random": lambda env, state, key: jax.random.uniform(key, (env.num_agents, 3),
                                                          minval=-1.0, maxval=1.0),
    "forward": lambda env, state, key: jnp.tile(jnp.array([1.0, 0.0, 0.0]),
                                                (env.num_agents, 1)),
    "still": lambda env, state, key: jnp.zeros((env.num_agents, 3)),
}


def play(env, policy, key: jax.Array) -> dict[str, jax.Array]:
    """One episode of ``policy(env, state, key) -> (N, 3)``; per-step reward, success, terms
    and counters ``(T,)``."""
    k_reset, k_act = jax.random.split(key)

    def step(state, k):
        state = env.step(state, policy(env, state, k))
        return state, {"reward": state.reward, "success": state.info["success"],
                       **state.metrics}

    _, trace = jax.lax.scan(step, env.reset(k_reset),
                            jax.random.split(k_act, env.episode_length))
    return trace


def summarise(trace: dict[str, np.ndarray], terms: Sequence[str]) -> dict[str, float]:
    """Means over episodes (``(E, T)`` traces) of the return, each term's episode sum, the
    success rate, the first step with all robots through, and the contact counters."""
    success = trace["success"].max(1) > 0
    first = np.where(success, np.argmax(trace["success"] > 0, axis=1) + 1, np.nan)
    out = {"episodes": int(success.size), "success": float(success.mean()),
           "return": float(trace["reward"].sum(1).mean()),
           "first_success_step": float(np.nanmean(first)) if success.any() else None,
           "last_success_step": float(np.nanmax(first)) if success.any() else None}
    out.update({f"terms/{t}": float(trace[t].sum(1).mean()) for t in terms})
    for counter in ("wall_contacts", "robot_contacts"):
        out[counter] = float(trace[counter].sum(1).mean())
    out["n_passed_at_end"] = float(trace["n_passed"][:, -1].mean())
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="gate5", choices=("gate", "gate5"))
    parser.add_argument("--n-agents", type=int, default=None,
                        help="robots (2-5) in place of the task's (GateConfig.n_agents)")
    parser.add_argument("--policy", nargs="+", default=list(POLICIES), choices=list(POLICIES))
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the summary here as JSON")
    args = parser.parse_args(argv)
    overrides = {} if args.n_agents is None else {"n_agents": args.n_agents}
    env = registry.make(args.task, auto_reset=False, **overrides)
    keys = jax.random.split(jax.random.key(args.seed), args.episodes)
    result = {"task": args.task, "n_agents": env.num_agents, "seed": args.seed,
              "episode_length": env.episode_length}
    for name in args.policy:
        policy = POLICIES[name]
        trace = jax.device_get(jax.jit(jax.vmap(lambda k, p=policy: play(env, p, k)))(keys))
        result[name] = summarise(trace, env.reward_terms)
    print(json.dumps(result, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
