"""Records evaluation episodes of a trained team for rendering (issue #6).

Runs ``N`` planner episodes as ``Trainer._evaluate`` does (mean actions, fixed agent order, no
auto-reset) in one jitted ``lax.scan`` vmapped over episodes, and saves the MuJoCo state of
every step to a compressed ``.npz`` that ``experiments.render`` turns into frame strips, videos
and the PushBox trajectory plot. Arrays (``E`` episodes, ``T`` control steps, ``n`` agents):

  qpos (E, T+1, nq), qvel (E, T+1, nv), mocap_pos (E, T+1, nmocap, 3), mocap_quat (..., 4),
  obs (E, T+1, n, O): index 0 is the reset state, index t the state after step t;
  actions (E, T, n, A), reward, done, truncated, success (E, T): step t+1's transition;
  alive (E, T): 1 where that transition belongs to the episode (before done/truncated);
  task, env_options, dt (control period, s), seed_index, env_steps (-1: random params).

Usage:
  python -m experiments.rollout RUN_DIR [--seed-index K] [--episodes N] [--out PATH]
  python -m experiments.rollout RUN_DIR --random-params   # fresh agent, no checkpoint needed
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from seqwm_jax import checkpoint
from seqwm_jax.evaluation import planner_episode
from seqwm_jax.train import Trainer, load_config


def restore(run_dir: str, state: Any) -> Any:
    """``state`` with its agent and env-step counters from the latest checkpoint of
    ``run_dir`` (only those are read, so the checkpoints of runs whose other state parts have
    since changed layout stay readable); a checkpoint written before multi-seed training (no
    seed axis) is restored as one run."""
    fields = ("agent", "env_steps")
    try:
        return checkpoint.restore(run_dir, state, only=fields)[0]
    except checkpoint.CheckpointError:
        if np.ndim(state.env_steps) == 0:
            raise
        return checkpoint.restore(run_dir, jax.tree.map(lambda x: x[0], state), only=fields)[0]


def team_params(trainer: Trainer, run_dir: str, seed_index: int,
                random_params: bool) -> tuple[Any, int]:
    """The parameters of run ``seed_index`` and the env steps they were trained for."""
    state = trainer.init(jax.random.key(trainer.cfg.seed))
    if not random_params:
        state = restore(run_dir, state)
    params, env_steps = state.agent.params, np.asarray(state.env_steps)
    if env_steps.ndim == 1:  # multi-seed state: every leaf has a leading seed axis
        params = jax.tree.map(lambda x: x[seed_index], params)
        env_steps = env_steps[seed_index]
    return params, -1 if random_params else int(env_steps)


def record(trainer: Trainer, params: Any, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """Runs ``episodes`` evaluation episodes; returns the per-step arrays (module docstring)."""
    cfg = trainer.cfg

    def snapshot(state) -> dict[str, jax.Array]:
        d = state.data
        return {"qpos": d.qpos, "qvel": d.qvel, "mocap_pos": d.mocap_pos,
                "mocap_quat": d.mocap_quat, "obs": state.obs}

    def emit(state, acts, info) -> dict[str, jax.Array]:
        return {**snapshot(state), "actions": acts, "reward": state.reward, "done": state.done,
                "truncated": state.truncated, "success": state.info["success"]}

    def episode(params: Any, k: jax.Array) -> dict[str, jax.Array]:
        first, steps = planner_episode(trainer.eval_env, trainer.wm, cfg.planner, params, k,
                                       length=trainer.spec.episode_length,
                                       discount=trainer.discount, emit=emit)
        first = snapshot(first)
        return {**steps, **{k: jnp.concatenate([first[k][None], steps[k]]) for k in first}}

    precision = getattr(cfg.train, "matmul_precision", "default")
    with jax.default_matmul_precision(None if precision == "default" else precision):
        # params are an argument, not closed over: constants would bloat the compiled program.
        run = jax.jit(jax.vmap(episode, in_axes=(None, 0)))
        return run(params, jax.random.split(key, episodes))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--seed-index", type=int, default=0,
                        help="run of a multi-seed job (default 0)")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes")
    parser.add_argument("--random-params", action="store_true",
                        help="a freshly initialised agent instead of the latest checkpoint")
    parser.add_argument("--out", help="output .npz (default RUN_DIR/rollout.npz)")
    args = parser.parse_args(argv)

    cfg = load_config(args.run_dir)
    num_seeds = getattr(cfg.train, "num_seeds", 1)
    if not 0 <= args.seed_index < num_seeds:
        parser.error(f"--seed-index must be in [0, {num_seeds}), got {args.seed_index}")
    trainer = Trainer(cfg)
    params, env_steps = team_params(trainer, args.run_dir, args.seed_index, args.random_params)
    arrays = record(trainer, params, jax.random.key(args.seed), args.episodes)
    arrays = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
    out = args.out or os.path.join(args.run_dir, "rollout.npz")
    np.savez_compressed(out, **arrays, task=cfg.task, env_options=np.array(cfg.env_options, str),
                        dt=trainer.eval_env.dt, seed_index=args.seed_index, env_steps=env_steps)
    success = (arrays["alive"] * arrays["success"]).max(1).mean()
    ret = (arrays["alive"] * arrays["reward"]).sum(1).mean()
    print(f"{out}: {args.episodes} episodes of {cfg.task} ({env_steps} env steps), "
          f"success {success:.2f}, return {ret:.1f}")


if __name__ == "__main__":
    main()
