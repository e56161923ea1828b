"""What a trained Gate team's models predict for a move it does not make, against the env.

A stuck Gate team (docs/results_log.md, fourth session) ends with one robot in line with the
opening and a free path, and stays there. Is the move through the gate one its models score
badly (the reward model or critic is wrong there), or one they score well that the planner
never finds?
This script answers it for one evaluation episode of a trained team:

1. it replays the episode (``Trainer._evaluate``'s key layout: episode ``E`` of ``--seed S``
   is the one ``experiments.rollout --seed S`` records at index ``E``) up to step ``--at``;
2. from that state it plays two branches of ``--steps`` steps: ``planner`` (the team as it
   is) and ``go``: agent ``--agent`` (default: the robot not yet through that is nearest to
   the line through the opening) drives straight at the point 0.25 m behind the gate centre
   until it is through, then straight at its own target beyond the gate; the other agents
   plan throughout;
3. for each branch it reports the env's reward terms and successes, the discounted return
   ``G = Σ_k γ^k r_k`` of the branch, and every agent's predictions along the branch's first
   ``H`` executed actions (H = the planner horizon): rewards ``R̂_h`` against the true ``r_h``
   and the critic's ``Q(z_0, a_0, e_0)`` against ``G``;
4. the planner's own objective (Eq. 6, :func:`seqwm_jax.planner.sequence_values`) of both
   branches' first H actions and of a grid of constant commands, for an agent whose message
   is empty (the first in the order, or DecWM): does the planner's objective prefer the move
   the env rewards?

    python -m experiments.probe_actions RUN_DIR [--seed-index K] [--seed 0] [--episode 0]
        [--at 50] [--steps 100] [--agent -1] [--out PATH.json]

Gate only (it reads the Gate observation layout: ``envs_mjx/gate.py``).
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments.rollout import team_params
from experiments.wm_error import open_loop_predictions
from seqwm_jax import message
from seqwm_jax.evaluation import play, start
from seqwm_jax.planner import sequence_values
from seqwm_jax.train import Trainer, load_config
from seqwm_jax.types import Batch
from seqwm_jax.world_model import agent_params


def _point(obs: jax.Array, n: int, index: int) -> jax.Array:
    """Ego-frame (x, y) of Gate's observed point ``index`` (0 gate centre, 1 upper post,
    2 lower post, 3 own target, 4 the point 0.25 m behind the gate centre): (n, 2), from the
    ego-centric layout ids n | others 6 (n-1) | 5 points x, y, d | passed n."""
    first = n + 6 * (n - 1) + 3 * index
    return obs[:, first:first + 2]


def gate_line_offset(obs: jax.Array, n: int) -> jax.Array:
    """Each agent's ego-frame lateral offset from the gate centre, |y| (n,)."""
    return jnp.abs(_point(obs, n, 0)[:, 1])


def go_command(target: jax.Array) -> jax.Array:
    """Body-frame command (vx, vy, 0) in [-1, 1]^3 that moves straight at the ego-frame
    ``target`` (2,) at full speed (vy's scale is half vx's: envs_mjx/robots.py)."""
    c = jnp.stack([target[0], 2.0 * target[1]]) / jnp.maximum(jnp.linalg.norm(target), 1e-6)
    c = c / jnp.maximum(1.0, jnp.max(jnp.abs(c)))
    return jnp.concatenate([c, jnp.zeros((1,))])


def pick_agent(obs: jax.Array, n: int) -> jax.Array:
    """The robot not yet through that is nearest to the line through the opening."""
    passed = obs[0, -n:]
    return jnp.argmin(jnp.where(passed > 0, jnp.inf, gate_line_offset(obs, n)))


def branches(trainer: Trainer, params: Any, key: jax.Array, at: int, steps: int,
             agent: int) -> dict[str, Any]:
    """Replays the episode to ``at`` and plays the ``planner`` and ``go`` branches."""
    env, wm, pcfg, n = trainer.eval_env, trainer.wm, trainer.cfg.planner, trainer.spec.num_agents
    carry, keys = start(env, wm, pcfg, key, at + steps)

    def emit(state, acts, info):
        return {"obs": state.obs, "action": acts, "reward": state.reward,
                "success": state.info["success"], "terms": state.metrics,
                "pose": env.robots.pose(state.data)}

    carry, _ = play(env, wm, pcfg, params, carry, keys[:at], discount=trainer.discount,
                    emit=lambda s, a, i: {})
    obs_at = carry[0].obs
    who = pick_agent(obs_at, n) if agent < 0 else jnp.int32(agent)

    def go(state, acts):
        through = state.obs[who, -n + who] > 0
        target = jnp.where(through, _point(state.obs, n, 3)[who], _point(state.obs, n, 4)[who])
        return acts.at[who].set(go_command(target))

    out = {"agent": who, "obs_at": obs_at}
    for name, override in (("planner", None), ("go", go)):
        _, traj = play(env, wm, pcfg, params, carry, keys[at:], discount=trainer.discount,
                       emit=emit, override=override)
        out[name] = traj
    return out


def predictions(trainer: Trainer, params: Any, obs_at: jax.Array, traj: dict[str, Any],
                key: jax.Array) -> dict[str, jax.Array]:
    """Every agent's R̂_h (n, H) and Q (n,) along the branch's first H executed actions."""
    horizon = trainer.cfg.planner.horizon
    obs = jnp.concatenate([obs_at[None], traj["obs"][:horizon]])[:, None]  # (H+1, 1, n, O)
    batch = Batch(obs=obs, action=traj["action"][:horizon, None],
                  reward=traj["reward"][:horizon, None], terminated=jnp.zeros((horizon, 1)),
                  truncated=jnp.zeros((horizon, 1)))
    order = jnp.arange(trainer.spec.num_agents)
    pred = open_loop_predictions(trainer.wm, trainer.cfg.update, params, batch, order, key)
    return {"reward": pred["reward"][:, :, 0], "q": pred["q"][:, 0]}


def objective(trainer: Trainer, params: Any, out: dict[str, Any], key: jax.Array,
              keys: int = 32, grid: int = 9) -> dict | None:
    """The probed agent's planning objective (Eq. 6, mean over ``keys`` critic-head draws) of
    each branch's first H executed actions, and over a ``grid × grid`` of constant commands
    (vx, vy, 0). Exact only where the agent's message is empty: it plans first (sequential
    order by index) or messages are off (``dec``); else None."""
    wm, n, who = trainer.wm, trainer.spec.num_agents, int(out["agent"])
    if wm.cfg.message_mode != "dec" and who != 0:
        return None
    horizon, a_dim = trainer.cfg.planner.horizon, trainer.spec.action_size
    msg = message.empty(n, wm.cfg.latent_dim, a_dim, (horizon + 1,))
    p, obs = agent_params(params, who), out["obs_at"][who]

    @jax.jit
    def value(actions, k):
        return jax.vmap(lambda kk: sequence_values(wm, p, obs, msg, actions, trainer.discount,
                                                   kk))(jax.random.split(k, keys)).mean(0)

    firsts = jnp.stack([out[b]["action"][:horizon, who] for b in ("planner", "go")])
    g = np.linspace(-1.0, 1.0, grid)
    cmds = jnp.array([[[vx, vy, 0.0]] * horizon for vx in g for vy in g])
    v = np.asarray(value(jnp.concatenate([firsts, cmds]), key))  # one compile, same draws
    vals = v[2:].reshape(grid, grid)
    i, j = np.unravel_index(np.argmax(vals), vals.shape)
    return {"planner": float(v[0]), "go": float(v[1]),
            "constant_commands": {"vx": g.tolist(), "vy": g.tolist(),
                                  "values": np.round(vals, 3).tolist(),
                                  "min": float(vals.min()), "max": float(vals.max()),
                                  "best": [float(g[i]), float(g[j])]}}


def summarize(trainer: Trainer, params: Any, out: dict[str, Any], key: jax.Array) -> dict:
    gamma, horizon = trainer.discount, trainer.cfg.planner.horizon
    report = {"agent": int(out["agent"]), "discount": float(gamma), "branches": {},
              "objective": objective(trainer, params, out, key)}
    predict = jax.jit(predictions, static_argnums=0)  # both branches share one compile
    for name in ("planner", "go"):
        traj = out[name]
        alive = np.asarray(traj["alive"])
        r = np.asarray(traj["reward"]) * alive
        pred = jax.device_get(predict(trainer, params, out["obs_at"], traj, key))
        report["branches"][name] = {
            "return": float(r.sum()),
            "discounted_return": float(np.sum(gamma ** np.arange(len(r)) * r)),
            "success": float(np.max(np.asarray(traj["success"]) * alive)),
            "terms": {k: float(np.sum(np.asarray(v) * alive)) for k, v in traj["terms"].items()},
            "reward_first_h": [float(x) for x in r[:horizon]],
            "reward_per_step": np.round(r, 3).tolist(),
            "agents_through_per_step": np.asarray(traj["terms"]["n_passed"]).tolist()
            if "n_passed" in traj["terms"] else None,
            "predicted_reward_first_h": np.round(pred["reward"], 4).tolist(),
            "predicted_q": np.round(pred["q"], 3).tolist(),
            "first_action": np.round(np.asarray(traj["action"][0]), 3).tolist(),
            "poses_every_10_steps": np.round(np.asarray(traj["pose"][::10]), 2).tolist(),
        }
    return report


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--seed-index", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes")
    parser.add_argument("--episode", type=int, default=0,
                        help="index among experiments.rollout's episodes of --seed")
    parser.add_argument("--episodes", type=int, default=2,
                        help="how many episodes that rollout recorded (its key split)")
    parser.add_argument("--at", type=int, default=50, help="control step of the branch point")
    parser.add_argument("--steps", type=int, default=100, help="length of each branch")
    parser.add_argument("--agent", type=int, default=-1, help="the robot that goes (-1: auto)")
    parser.add_argument("--out", help="JSON report (default: print only)")
    args = parser.parse_args(argv)
    cfg = load_config(args.run_dir)
    trainer = Trainer(cfg)
    if cfg.task not in ("gate", "gate5") or not trainer.eval_env.config.ego_centric:
        parser.error("probe_actions reads Gate's ego-centric observation layout")
    if args.at + args.steps > trainer.spec.episode_length:
        parser.error(f"--at + --steps must be at most the episode length "
                     f"{trainer.spec.episode_length}")
    params, env_steps = team_params(trainer, args.run_dir, args.seed_index, False)
    key = jax.random.split(jax.random.key(args.seed), args.episodes)[args.episode]
    run = jax.jit(branches, static_argnums=(0, 3, 4, 5))
    out = run(trainer, params, key, args.at, args.steps, args.agent)
    report = summarize(trainer, params, out, jax.random.key(1))
    report.update(run_dir=args.run_dir, seed_index=args.seed_index, env_steps=env_steps,
                  seed=args.seed, episode=args.episode, at=args.at, steps=args.steps)
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
