"""Per robot, where a trained Gate team's evaluation episodes go: who passes when, who touches
walls, where everyone ends.

A team at 0.00 success can fail by ramming the walls or by standing still; its logged means
do not tell which robot does what. This records ``--episodes`` evaluation episodes
(:func:`experiments.rollout.record`: mean actions, fixed agent order 0, 1, ..., so robot 0
plans first with an empty message) and reports per episode and robot:

- the first step at which the robot is through (x > pass_x; -1: never),
- its wall-contact steps: contacts at the end of each control step, recomputed from the
  recorded state (``mjx.forward``), so a touch within a step that is over by its end is
  missed; the trainer's ``wall_contacts`` counter sees every substep,
- its final pose (x, y).

    python -m experiments.gate_episodes RUN_DIR [--seed-index K] [--episodes 8] [--seed 0]
        [--out PATH.json]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from mujoco import mjx

from experiments.rollout import record, team_params
from seqwm_jax.train import Trainer, load_config


def wall_contacts(env: Any, qpos: np.ndarray, mocap_pos: np.ndarray) -> np.ndarray:
    """Per step and robot, whether it touches a wall at the end of the step: ``(E, T, N)``
    from the recorded ``qpos`` ``(E, T, nq)`` and ``mocap_pos`` ``(E, T, nmocap, 3)``."""
    blank = mjx.make_data(env.mjx_model)
    wall = env.contact_kinds.index("robot_wall")

    def touching(q, m):
        data = mjx.forward(env.mjx_model, blank.replace(qpos=q, mocap_pos=m))
        return env.contact_hits(data)[wall]

    return np.asarray(jax.jit(jax.vmap(jax.vmap(touching)))(qpos, mocap_pos))


def summarise(env: Any, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The per-episode, per-robot report (module docstring) of :func:`record`'s arrays."""
    alive = arrays["alive"] > 0  # (E, T)
    pose = arrays["qpos"][:, :, np.asarray(env.robots.qadr)]  # (E, T+1, N, 3)
    through = (pose[:, 1:, :, 0] > env.config.pass_x) & alive[..., None]
    walls = wall_contacts(env, arrays["qpos"][:, 1:], arrays["mocap_pos"][:, 1:])
    walls = walls & alive[..., None]
    first = np.where(through.any(1), through.argmax(1) + 1, -1)  # (E, N)
    return {
        "success": float((arrays["success"] * alive).max(1).mean()),
        "return": float((arrays["reward"] * alive).sum(1).mean()),
        "wall_steps_per_robot": walls.sum(1).mean(0).astype(np.float64).round(2).tolist(),
        "episodes_with_wall_contact_per_robot": walls.any(1).sum(0).tolist(),
        "first_through_step": first.tolist(),
        "wall_steps": walls.sum(1).tolist(),
        "final_xy": pose[:, -1, :, :2].astype(np.float64).round(2).tolist(),
    }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--seed-index", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes")
    parser.add_argument("--out", help="JSON report (default: print only)")
    args = parser.parse_args(argv)

    cfg = load_config(args.run_dir)
    trainer = Trainer(cfg)
    if "robot_wall" not in trainer.eval_env.contact_kinds or not hasattr(
            trainer.eval_env.config, "pass_x"):
        parser.error(f"{cfg.task!r} is not a Gate task")
    params, env_steps = team_params(trainer, args.run_dir, args.seed_index, False)
    arrays = record(trainer, params, jax.random.key(args.seed), args.episodes)
    report = {"run_dir": args.run_dir, "seed_index": args.seed_index, "env_steps": env_steps,
              "episodes": args.episodes, "seed": args.seed,
              **summarise(trainer.eval_env, jax.tree.map(np.asarray, arrays))}
    text = json.dumps(report, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    print(text)


if __name__ == "__main__":
    main()
