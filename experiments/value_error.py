"""Critic calibration of a trained team: its Q against the returns its planner then realises.

MPPI scores a plan by its H model rewards plus ``γ^H Q`` at the horizon's end (paper Eq. 4),
so a biased critic biases every plan; an n-step target (``UpdateConfig.n_step``) trades the
critic's bias for variance. This plays evaluation episodes of run ``K`` of a training job
(the trainer's evaluation: the planner's mean actions, agents in index order) and compares,
at every step t of an episode, each agent's critic at the executed actions

    Q_i(E_i(o_t), a_t^i, e_t^i)    (the mean of 2 random heads, as the planner reads it; e:
                                    agent i's predecessors' messages along the executed
                                    actions, built as in training)

with the discounted return the team realised from t on, ``G_t = Σ_k γ^k r_{t+k}`` up to the
episode's end. The planner, not the actor, acts after t, so this is the error of the value
the planner adds at its horizon's end. Beyond a time-out the return is unknown: a step counts
only when the unknown tail weighs ``γ^(T_end + 1 − t) <= --max-tail`` or its episode
terminated. Reported per position in the order and per episode outcome: mean Q, mean G, bias
Q − G, mean |Q − G| and the Q–G correlation; beside them the reward model's error on the
same steps, ``R̂_i(E_i(o_t), a_t, e_t^i) − r_t`` (bias and mean absolute error, with the mean
|r_t| for scale), which tells a failing critic from a failing model.

    python -m experiments.value_error RUN_DIR [--seed-index K] [--episodes 32]
        [--max-tail 0.05] [--split-term collision] [--read-space value]
        [--out RUN_DIR/value_error_seedK.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments.planner_sweep import markdown
from experiments.rollout import team_params
from experiments.wm_error import open_loop_predictions
from seqwm_jax.config import UpdateConfig
from seqwm_jax.evaluation import planner_episode
from seqwm_jax.train import Trainer, load_config
from seqwm_jax.types import Batch
from seqwm_jax.world_model import WorldModel


def realised_returns(reward: jax.Array, ended: jax.Array, gamma: float) -> jax.Array:
    """``G_t = r_t + γ (1 − end_t) G_{t+1}``, (T,) -> (T,): the discounted return to the
    first episode end at or after t (nothing is added beyond an end)."""
    def back(g_next, x):
        r, end = x
        g = r + gamma * (1.0 - end) * g_next
        return g, g

    _, g = jax.lax.scan(back, jnp.zeros(()), (reward, ended), reverse=True)
    return g


def unknown_tail(terminated: jax.Array, alive: jax.Array, gamma: float) -> jax.Array:
    """(T,) weight ``γ^(T_end + 1 − t)`` of the return beyond the episode's last alive step
    ``T_end``, for the alive steps of one episode: 0 if the episode terminated there (nothing
    follows a termination), else the discount of the missing time-out tail."""
    t = jnp.arange(alive.shape[0])
    last = jnp.sum(alive) - 1  # alive is 1 up to and including the ending step
    ends_by_termination = jnp.sum(alive * terminated) > 0
    weight = gamma ** (last + 1 - t).astype(jnp.float32)
    return jnp.where(ends_by_termination, 0.0, weight) * alive


def play(trainer: Trainer, params: Any, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """``episodes`` evaluation episodes: obs (E, T+1, n, O) (reset, then each step's next
    observation: the evaluation env does not auto-reset), action (E, T, n, A),
    reward/terminated/truncated/success/alive (E, T) and the env's metrics, its scaled reward
    terms among them, under ``terms`` (each (E, T))."""
    def emit(state, acts, info):
        return {"next_obs": state.obs, "action": acts, "reward": state.reward,
                "terminated": state.done, "truncated": state.truncated,
                "success": state.info["success"], "terms": state.metrics}

    def episode(p, k):
        first, steps = planner_episode(trainer.eval_env, trainer.wm, trainer.cfg.planner, p, k,
                                       length=trainer.spec.episode_length,
                                       discount=trainer.discount, emit=emit)
        obs = jnp.concatenate([first.obs[None], steps.pop("next_obs")])
        return {**steps, "obs": obs}

    return jax.jit(jax.vmap(episode, in_axes=(None, 0)))(params, jax.random.split(key, episodes))


def step_predictions(wm: WorldModel, ucfg: UpdateConfig, params: Any,
                     steps: dict[str, jax.Array], key: jax.Array) -> dict[str, jax.Array]:
    """Every agent's Q and reward prediction R̂ at every executed step, each (n, E, T) by
    position in the index order (with several reward heads also their spread): one
    horizon-1 window per step, its messages built as the update builds them."""
    e, t = steps["reward"].shape
    flat = lambda x: x.reshape(e * t, *x.shape[2:])  # noqa: E731
    batch = Batch(obs=jnp.stack([flat(steps["obs"][:, :-1]), flat(steps["obs"][:, 1:])]),
                  action=flat(steps["action"])[None], reward=flat(steps["reward"])[None],
                  terminated=flat(steps["terminated"])[None],
                  truncated=flat(steps["truncated"])[None])
    pred = window_predictions(wm, ucfg, params, batch, key)
    return {"q": pred["q"].reshape(-1, e, t),
            **{name: pred[name][:, 0].reshape(-1, e, t)
               for name in ("reward", "reward_spread") if name in pred}}


def window_predictions(wm: WorldModel, ucfg: UpdateConfig, params: Any, batch: Batch,
                       key: jax.Array) -> dict[str, jax.Array]:
    """:func:`~experiments.wm_error.open_loop_predictions` in the index order for a batch of
    any size (its ``B`` replaces ``ucfg.batch_size``), jitted."""
    ucfg = dataclasses.replace(ucfg, batch_size=batch.reward.shape[1])
    order = jnp.arange(wm.spec.num_agents)
    return jax.jit(open_loop_predictions, static_argnums=(0, 1))(wm, ucfg, params, batch, order,
                                                                 key)


def calibration(q: np.ndarray, g: np.ndarray, keep: np.ndarray) -> dict[str, float]:
    """Q against G over the ``keep`` steps: means, bias, mean absolute error, correlation."""
    q, g = q[keep], g[keep]
    corr = float(np.corrcoef(q, g)[0, 1]) if q.size > 1 and q.std() > 0 and g.std() > 0 else None
    return {"steps": int(q.size), "mean_q": float(q.mean()), "mean_g": float(g.mean()),
            "bias": float((q - g).mean()), "mae": float(np.abs(q - g).mean()), "corr": corr}


def reward_error(r_hat: np.ndarray, r: np.ndarray, keep: np.ndarray,
                 spread: np.ndarray | None = None) -> dict[str, float]:
    """The reward model against the rewards over the ``keep`` steps: its bias and mean
    absolute error, beside the mean absolute reward that sets their scale (and the reward
    heads' mean ``spread``, where there are several)."""
    out = {"reward_bias": float((r_hat[keep] - r[keep]).mean()),
           "reward_mae": float(np.abs(r_hat[keep] - r[keep]).mean()),
           "mean_abs_r": float(np.abs(r[keep]).mean())}
    if spread is not None:
        out["reward_spread"] = float(spread[keep].mean())
    return out


def measure(trainer: Trainer, params: Any, key: jax.Array, episodes: int,
            max_tail: float, split_term: str | None = None,
            read_space: str | None = None) -> dict[str, Any]:
    """The calibration rows of one team (module docstring); with ``split_term`` (a reward
    term of the task) each row again for the steps where that term is nonzero and where it
    is zero (column ``term``). ``read_space`` reads the reward and critic heads' logits in
    that ``WorldModelConfig.two_hot_space`` instead of the run's own (the planner still
    plays with its own): how much of an error is the decode's."""
    terms = trainer.eval_env.unwrapped.reward_terms
    if split_term is not None and split_term not in terms:  # before minutes of play
        raise ValueError(f"--split-term: {split_term!r} is not a reward term of "
                         f"{trainer.cfg.task!r} {terms}")
    k_play, k_q = jax.random.split(key)
    steps = play(trainer, params, k_play, episodes)
    ended = jnp.maximum(steps["terminated"], steps["truncated"])
    g = jax.vmap(realised_returns, in_axes=(0, 0, None))(steps["reward"], ended,
                                                         trainer.discount)
    tail = jax.vmap(unknown_tail, in_axes=(0, 0, None))(steps["terminated"], steps["alive"],
                                                        trainer.discount)
    wm = trainer.wm
    if read_space is not None:
        wm = dataclasses.replace(wm, cfg=dataclasses.replace(wm.cfg, two_hot_space=read_space))
    pred = step_predictions(wm, trainer.cfg.update, params, steps, k_q)
    q, r_hat = np.asarray(pred["q"]), np.asarray(pred["reward"])
    spread = np.asarray(pred["reward_spread"]) if "reward_spread" in pred else None
    r = np.asarray(steps["reward"])
    g, alive = np.asarray(g), np.asarray(steps["alive"]) > 0
    exact = alive & (np.asarray(tail) <= max_tail)
    succeeded = (np.asarray(steps["success"]) * alive).max(axis=1, keepdims=True) > 0
    splits = {"any": np.ones_like(alive)}
    if split_term is not None:
        on = np.asarray(steps["terms"][split_term]) != 0
        splits.update({f"{split_term} != 0": on, f"{split_term} = 0": ~on})
    return {"success": float(succeeded.mean()), "gamma": trainer.discount,
            "alive_steps": int(alive.sum()), "exact_steps": int(exact.sum()),
            "rows": calibration_rows(q, r_hat, r, g, exact, succeeded, splits, spread)}


def calibration_rows(q: np.ndarray, r_hat: np.ndarray, r: np.ndarray, g: np.ndarray,
                     exact: np.ndarray, succeeded: np.ndarray, splits: dict[str, np.ndarray],
                     spread: np.ndarray | None = None) -> list[dict[str, Any]]:
    """One row per position in the order (``q``, ``r_hat``, ``spread``: (n, E, T)), step
    subset of ``splits`` (name -> (E, T) bool) and episode outcome (``succeeded``: (E, 1)),
    over the ``exact`` steps (known return); empty subsets are left out."""
    rows = []
    for pos in range(q.shape[0]):
        for term, where in splits.items():
            for outcome, episodes in (("all", exact), ("success", exact & succeeded),
                                      ("failure", exact & ~succeeded)):
                mask = episodes & where
                if mask.any():
                    rows.append({"position": pos, "episodes": outcome, "term": term,
                                 **calibration(q[pos], g, mask),
                                 **reward_error(r_hat[pos], r, mask,
                                                None if spread is None else spread[pos])})
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--seed-index", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--max-tail", type=float, default=0.05,
                        help="largest weight of an unknown time-out tail for a step to count")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes")
    parser.add_argument("--split-term", help="also report the steps where this reward term "
                                             "is nonzero and zero apart (e.g. collision)")
    parser.add_argument("--read-space", choices=["symlog", "value"],
                        help="read the heads in this two-hot space (default: the run's own)")
    parser.add_argument("--out", help="JSON path (default RUN_DIR/value_error_seed<K>.json)")
    args = parser.parse_args(argv)
    if not 0.0 <= args.max_tail <= 1.0:
        parser.error(f"--max-tail must be in [0, 1], got {args.max_tail}")
    cfg = load_config(args.run_dir)
    trainer = Trainer(cfg)
    params, env_steps = team_params(trainer, args.run_dir, args.seed_index, False)
    precision = cfg.train.matmul_precision  # the run's, as its own evaluation used
    with jax.default_matmul_precision(None if precision == "default" else precision):
        record = measure(trainer, params, jax.random.key(args.seed), args.episodes,
                         args.max_tail, args.split_term, args.read_space)
    record.update(task=cfg.task, n_step=cfg.update.n_step, td_lambda=cfg.update.td_lambda,
                  read_space=args.read_space or cfg.model.two_hot_space,
                  env_steps=env_steps,
                  seed_index=args.seed_index, episodes=args.episodes, max_tail=args.max_tail)
    out = args.out or os.path.join(args.run_dir, f"value_error_seed{args.seed_index}.json")
    with open(out, "w") as f:
        json.dump(record, f, indent=1)
    print(f"{cfg.task}, n_step {cfg.update.n_step}, td_lambda {cfg.update.td_lambda}, seed "
          f"{args.seed_index}, {env_steps} env "
          f"steps: success {record['success']:.2f}, {record['exact_steps']} of "
          f"{record['alive_steps']} steps with a known return (γ = {trainer.discount:.3f})")
    cols = ["position", "episodes", "term", "steps", "mean_q", "mean_g", "bias", "mae", "corr",
            "mean_abs_r", "reward_bias", "reward_mae"]
    if "reward_spread" in record["rows"][0]:  # an ensemble of reward heads
        cols.append("reward_spread")
    print(markdown(record["rows"], cols))
    print(out)


if __name__ == "__main__":
    main()
