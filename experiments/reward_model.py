"""The reward model on the training data: a trained team's, and fresh ones trained offline.

``experiments/value_error.py --split-term collision`` measures the reward model on the
planner's own evaluation episodes. Whether its errors are the planner's doing (plans steer to
where the model is wrong) or the model's (it cannot fit the reward at all) needs the same
measurement on the data it was trained on. This reads the replay buffers of a training job's
last checkpoint and reports, per position in the index order, the reward model's bias
``R̂_i(E_i(o_t), a_t, e_t^i) − r_t`` and mean absolute error over every stored transition,
split by ``r_t < --threshold`` (on Gate, the steps with a contact: the collision term is −2):

* ``team``: the team's own reward models on their own seed's buffer;
* ``--fresh VARIANT ...``: fresh models (the run's config with the variant's overrides, e.g.
  ``update.reward_coef=1.0`` or ``model.latent_dim=64,model.mlp_dim=128``; ``control`` for
  none) trained with the trainer's own update for ``--updates`` updates on seed 0's buffer
  and measured on seed 1's (the record's split keys) and on the buffer they were trained on
  (``fit``), the same data for every variant: can the model fit the reward at these sizes,
  does the fit carry to another team's data, and what helps? A model with several reward
  heads (``model.num_reward_heads=5``) also reports their spread (``std``, and its
  correlation with the error, ``std_error_corr``), as the team's rows of such a run do;
* ``--probe WIDTH ...``: plain MLPs regressing ``r_t`` on each agent's own ``(o_t, a_t)``
  (no latent, no message, mean squared error), fitted and measured on the same buffers as
  ``--fresh``: what the data lets a model of that width fit, the world model's reference;
  with ``--probe-ensemble K``, also K of them per agent, differently initialised: does their
  disagreement rise where their error does (what a pessimistic planner would need)?

    python -m experiments.reward_model RUN_DIR [--threshold -1] [--fresh control ...]
        [--updates 3000] [--probe 64 256 [--probe-steps 4000] [--probe-ensemble 5]]
        [--out RUN_DIR/reward_model.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments.value_error import window_predictions
from seqwm_jax import checkpoint, replay
from seqwm_jax.agent import make_agent
from seqwm_jax.config import Config, parse_assignments, replace
from seqwm_jax.networks import MLP
from seqwm_jax.train import Trainer, load_config, replay_updates
from seqwm_jax.types import Batch
from seqwm_jax.world_model import WorldModel

_CHUNK = 100  # updates per jitted call


def as_batch(buffer: replay.ReplayBuffer) -> Batch:
    """Every stored transition as one horizon-1 window: obs (2, F E, n, O), the rest (1, F E),
    for the ``F`` filled rows (the ring fills from row 0, so they are the first F)."""
    d = buffer.data
    filled = int(buffer.filled)
    flat = lambda x: x[:filled].reshape(-1, *x.shape[2:])  # noqa: E731
    return Batch(obs=jnp.stack([flat(d.obs), flat(d.next_obs)]), action=flat(d.action)[None],
                 reward=flat(d.reward)[None], terminated=flat(d.terminated)[None],
                 truncated=(flat(d.end) * (1.0 - flat(d.terminated)))[None])


def split_means(values: np.ndarray, r: np.ndarray, threshold: float) -> dict[str, Any]:
    """Per position, the mean of ``values`` (n, N) over the transitions with ``r`` (N) below
    ``threshold`` and over the others (``None`` where a side has none)."""
    return {name: values[:, mask].mean(axis=1).tolist() if mask.any() else None
            for name, mask in ((f"r < {threshold:g}", r < threshold),
                               (f"r >= {threshold:g}", r >= threshold))}


def split_errors(r_hat: np.ndarray, r: np.ndarray, threshold: float) -> dict[str, dict[str, Any]]:
    """Per position: bias and mean absolute error of ``r_hat`` (n, N) against ``r`` (N) over
    the transitions with ``r < threshold`` and the others (``None`` where a side has none)."""
    err = r_hat - r
    bias, mae = split_means(err, r, threshold), split_means(np.abs(err), r, threshold)
    out = {}
    for name in bias:
        mask = r < threshold if name.startswith("r <") else r >= threshold
        out[name] = {"steps": int(mask.sum()),
                     "mean_r": float(r[mask].mean()) if mask.any() else None,
                     "bias": bias[name], "mae": mae[name]}
    return out


def spread_summary(mean: np.ndarray, std: np.ndarray, r: np.ndarray,
                   threshold: float) -> dict[str, Any]:
    """An ensemble's mean (n, N) and spread (n, N) against ``r`` (N): :func:`split_errors` of
    the mean, the spread split the same way (``std``), and per position the correlation over
    transitions between the spread and the mean's absolute error (``std_error_corr``; a
    pessimistic planner, ``mean - beta std``, needs it high)."""
    corr = [float(np.corrcoef(s, np.abs(m - r))[0, 1]) for s, m in zip(std, mean, strict=True)]
    return {**split_errors(mean, r, threshold), "std": split_means(std, r, threshold),
            "std_error_corr": corr}


def reward_errors(wm: WorldModel, cfg: Config, params: Any, batch: Batch,
                  threshold: float) -> dict[str, dict[str, Any]]:
    """:func:`split_errors` of the world model's R̂ over the batch's transitions (with several
    reward heads, :func:`spread_summary` of their mixture and spread)."""
    pred = window_predictions(wm, cfg.update, params, batch, jax.random.key(0))
    r_hat, r = np.asarray(pred["reward"][:, 0]), np.asarray(batch.reward[0])
    if "reward_spread" in pred:
        return spread_summary(r_hat, np.asarray(pred["reward_spread"][:, 0]), r, threshold)
    return split_errors(r_hat, r, threshold)


def probe_inputs(batch: Batch) -> jax.Array:
    """Each agent's own observation and action, (n, N, O + A): what the first agent's reward
    model sees, without the latent bottleneck (it gets no message)."""
    return jnp.concatenate([batch.obs[0], batch.action[0]], axis=-1).swapaxes(0, 1)


def train_probe(inputs: jax.Array, reward: jax.Array, width: int, steps: int,
                key: jax.Array) -> Callable[[jax.Array], jax.Array]:
    """A plain MLP (two ``width`` layers) regressing ``reward`` (N) on standardised
    ``inputs`` (N, D) by mean squared error with Adam, batches of 512; returns the fitted
    predictor of (M, D) inputs. The reference of what the data lets a model fit."""
    net = MLP((width, width), 1)
    mean, std = inputs.mean(axis=0), inputs.std(axis=0) + 1e-6
    x = (inputs - mean) / std
    k_init, k_steps = jax.random.split(key)
    optimizer = optax.adam(1e-3)

    def step(carry: tuple[Any, Any], k: jax.Array) -> tuple[tuple[Any, Any], None]:
        params, opt_state = carry
        idx = jax.random.randint(k, (512,), 0, x.shape[0])
        loss = lambda p: jnp.mean((net.apply(p, x[idx])[:, 0] - reward[idx]) ** 2)  # noqa: E731
        updates, opt_state = optimizer.update(jax.grad(loss)(params), opt_state)
        return (optax.apply_updates(params, updates), opt_state), None

    params = net.init(k_init, x[:1])
    (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)),
                                  jax.random.split(k_steps, steps))
    return lambda inp: net.apply(params, (inp - mean) / std)[:, 0]


def fit_probes(train: Batch, test: Batch, width: int, steps: int,
               members: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``members`` probes per agent, each from its own initialisation and minibatches (vmapped
    over agents and members), fitted on ``train``; their predictions on ``train`` and on
    ``test``, (members, n, N) each."""
    def fit_and_predict(x: jax.Array, y: jax.Array, k: jax.Array) -> tuple[jax.Array, ...]:
        predict = train_probe(x, train.reward[0], width, steps, k)
        return predict(x), predict(y)

    n = train.obs.shape[2]
    keys = jax.random.split(jax.random.key(2), members * n).reshape(members, n)
    per_agent = jax.vmap(fit_and_predict)
    on_train, on_test = jax.jit(jax.vmap(per_agent, in_axes=(None, None, 0)))(
        probe_inputs(train), probe_inputs(test), keys)
    return np.asarray(on_train), np.asarray(on_test)


def probe_errors(train: Batch, test: Batch, width: int, steps: int,
                 threshold: float) -> dict[str, Any]:
    """One probe per agent, fitted on ``train``: :func:`split_errors` on ``test`` (the split
    keys) and on ``train`` (``fit``)."""
    on_train, on_test = (p[0] for p in fit_probes(train, test, width, steps))
    return {"width": width, "steps": steps,
            **split_errors(on_test, np.asarray(test.reward[0]), threshold),
            "fit": split_errors(on_train, np.asarray(train.reward[0]), threshold)}


def ensemble_errors(train: Batch, test: Batch, width: int, steps: int, members: int,
                    threshold: float) -> dict[str, Any]:
    """An ensemble of ``members`` probes per agent: would their disagreement flag the reward
    model's blind spots? :func:`spread_summary` on ``test`` and on ``train`` (``fit``)."""
    def summary(pred: np.ndarray, batch: Batch) -> dict[str, Any]:
        return spread_summary(pred.mean(axis=0), pred.std(axis=0), np.asarray(batch.reward[0]),
                              threshold)

    on_train, on_test = fit_probes(train, test, width, steps, members)
    return {"width": width, "steps": steps, "members": members,
            **summary(on_test, test), "fit": summary(on_train, train)}


def parse_variant(text: str) -> dict[str, Any]:
    """``"update.reward_coef=1.0,model.mlp_dim=128"`` -> overrides (``control``: none)."""
    return {} if text == "control" else parse_assignments(text.split(","), "--fresh")


def train_fresh(cfg: Config, spec: Any, buffer: replay.ReplayBuffer, updates: int,
                key: jax.Array) -> tuple[WorldModel, Any, float]:
    """A fresh team trained with the trainer's update on a fixed buffer; returns its world
    model, parameters and training seconds (compilation included)."""
    k_init, k_train = jax.random.split(key)
    wm, agent = make_agent(cfg, spec, k_init)
    window = cfg.update.horizon + cfg.update.n_step - 1
    step = jax.jit(lambda agent, k: replay_updates(wm, cfg.update, agent, buffer, k, _CHUNK,
                                                   window))
    start = time.perf_counter()
    for k in jax.random.split(k_train, -(-updates // _CHUNK)):
        agent, _ = step(agent, k)
    jax.block_until_ready(agent)
    return wm, agent.params, time.perf_counter() - start


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--threshold", type=float, default=-1.0,
                        help="split the transitions at this reward")
    parser.add_argument("--fresh", nargs="*", default=[],
                        help="config overrides of fresh models, one comma-separated set each")
    parser.add_argument("--updates", type=int, default=3000)
    parser.add_argument("--probe", nargs="*", type=int, default=[],
                        help="widths of plain-MLP probes (own observation and action -> r)")
    parser.add_argument("--probe-steps", type=int, default=4000,
                        help="Adam steps of each probe (batches of 512)")
    parser.add_argument("--probe-ensemble", type=int, default=0, metavar="K",
                        help="also fit K probes per width and agent and report their "
                             "disagreement against their error (record key 'ensemble')")
    parser.add_argument("--out", help="JSON path (default RUN_DIR/reward_model.json)")
    args = parser.parse_args(argv)
    cfg = load_config(args.run_dir)
    trainer = Trainer(cfg)
    state = checkpoint.restore(args.run_dir, trainer.init(jax.random.key(cfg.seed)),
                               only=("agent", "buffer", "env_steps"))[0]
    seeds = int(np.size(state.env_steps))
    at = lambda tree, k: jax.tree.map(lambda x: x[k], tree)  # noqa: E731
    record: dict[str, Any] = {"run_dir": args.run_dir, "task": cfg.task,
                              "env_steps": np.asarray(state.env_steps).tolist(),
                              "threshold": args.threshold, "team": [], "fresh": {},
                              "probe": {}, "ensemble": {}}
    out = args.out or os.path.join(args.run_dir, "reward_model.json")

    def save() -> None:
        with open(out, "w") as f:
            json.dump(record, f, indent=1)

    batches = [as_batch(at(state.buffer, k)) for k in range(seeds)]
    for k, batch in enumerate(batches):
        record["team"].append(reward_errors(trainer.wm, cfg, at(state.agent.params, k), batch,
                                            args.threshold))
        print("team", k, record["team"][-1], flush=True)
        save()
    if args.fresh or args.probe:
        if seeds < 2:
            parser.error("--fresh and --probe train on seed 0's buffer and test on seed 1's: "
                         "the run needs two seeds")
        train_batch, test_batch = batches[0], batches[1]
    for text in args.fresh:
        variant = replace(cfg, **parse_variant(text))
        wm, params, seconds = train_fresh(variant, trainer.spec, at(state.buffer, 0),
                                          args.updates, jax.random.key(1))
        record["fresh"][text] = {
            "updates": args.updates, "train_s": seconds,
            **reward_errors(wm, variant, params, test_batch, args.threshold),
            "fit": reward_errors(wm, variant, params, train_batch, args.threshold)}
        print("fresh", text, record["fresh"][text], flush=True)
        save()
    for width in args.probe:
        record["probe"][str(width)] = probe_errors(train_batch, test_batch, width,
                                                   args.probe_steps, args.threshold)
        print("probe", width, record["probe"][str(width)], flush=True)
        save()
        if args.probe_ensemble:
            record["ensemble"][str(width)] = ensemble_errors(
                train_batch, test_batch, width, args.probe_steps, args.probe_ensemble,
                args.threshold)
            print("ensemble", width, record["ensemble"][str(width)], flush=True)
            save()
    print(out)


if __name__ == "__main__":
    main()
