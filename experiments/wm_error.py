"""World-model prediction error of the message modes on random-action data (paper §5.3).

The paper's "Sequential Sample Generation" ablation: collect random-action transitions, train
the world model of each message mode (``seq``: predecessors' predicted trajectories; ``cen``:
every other agent's current latents; ``dec``: no message) on the same data with the same
updates, then measure its open-loop prediction errors on fresh random-action data, per
horizon step and per position in the agent order:

* reward error: ``|R̂(ẑ_h, a_h, e_h) − r_h|`` in reward units (comparable across modes);
* dynamics error: ``mean_d (ẑ_h − E(o_h))²`` in each model's own latent space (the
  consistency loss of Eq. 3 without its weights; comparable in trend, not in absolute value,
  since the latent spaces differ).

The first agent of the order receives nothing in ``seq`` and ``dec`` alike, so the ``seq``
effect shows at the later positions. The training uses the trainer's own update (actor and
critic included) on batches from the same buffer, so this is the world model as planning
sees it; ``cen`` trains (the update supports it) although the planner does not plan with it.

    python -m experiments.wm_error --task gate --preset smoke --modes seq cen dec \\
        [--random-steps 50000] [--updates 2500] [--eval-horizon 8] [--out PATH.json]
    python -m experiments.wm_error --summarize experiments/results/wm_error/*.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from seqwm_jax import losses, message, replay
from seqwm_jax.agent import build_messages, make_agent, rollout, visible_slots
from seqwm_jax.config import preset
from seqwm_jax.train import SEED, Trainer, replay_updates
from seqwm_jax.types import Batch
from seqwm_jax.world_model import WorldModel, agent_params


def collect(trainer: Trainer, key: jax.Array, steps: int) -> replay.ReplayBuffer:
    """The (one-seed) replay buffer after ``steps`` random-action team transitions: the
    trainer's seeding phase, which also handles resets and true final observations."""
    ts = trainer.init(key)
    tc = trainer.cfg.train
    for _ in range(-(-steps // (tc.num_envs * tc.steps_per_iter))):
        ts, _ = trainer.iteration(ts, jnp.int32(SEED))
    return jax.tree.map(lambda x: x[0], ts.buffer)  # the only seed


def open_loop_predictions(wm: WorldModel, ucfg, params, batch: Batch, order: jax.Array,
                          key: jax.Array) -> dict[str, jax.Array]:
    """Every agent's open-loop predictions along the batch's executed actions, with the
    messages its predecessors would broadcast (``order``), indexed by position in ``order``:
    ``latent`` ẑ (n, H+1, B, d_z), ``reward`` R̂ (n, H, B) and ``q`` Q(ẑ_0, a_0, e_0) (n, B);
    with several reward heads also ``reward_spread``, their standard deviation (n, H, B)."""
    horizon = batch.action.shape[0]
    # Only the rollout messages are used: one-step policy times keep every index in range.
    ucfg = dataclasses.replace(ucfg, horizon=horizon, n_step=1, comm_drop_prob=0.0)
    msgs = build_messages(wm, ucfg, params, batch, order, key)

    def agent_predictions(agent):
        p = agent_params(params, agent)
        visible = visible_slots(wm, order, agent)
        e = message.as_input(message.keep(msgs.rollout,
                                          jnp.broadcast_to(visible, msgs.rollout.mask.shape)))
        act = batch.action[:, :, agent]
        zs = rollout(wm, p, batch.obs[0, :, agent], act, e)  # (H+1, B, d)
        heads = wm.reward_heads(p, zs[:-1], act, e)  # once, for the mixture and the spread
        out = {"latent": zs, "reward": wm.to_scalar(wm.mix_reward_heads(heads)),
               "q": wm.q_value(p["critic"], zs[0], act[0], e[0], key)}
        if wm.cfg.num_reward_heads > 1:
            out["reward_spread"] = jnp.std(wm.to_scalar(heads), axis=0)
        return out

    return jax.vmap(agent_predictions)(order)  # row k: the agent at position k


def prediction_errors(wm: WorldModel, ucfg, params, batch: Batch, order: jax.Array,
                      key: jax.Array) -> dict[str, jax.Array]:
    """Open-loop errors of every agent over the batch's horizon, indexed by its position in
    ``order``: ``reward`` and ``dynamics``, each (n, H) means over the samples still in their
    first episode at each step (a window may run past an episode's end: ``losses.live_mask``)."""
    pred = open_loop_predictions(wm, ucfg, params, batch, order, key)
    live = losses.live_mask(batch.ended, batch.length)  # (H, B)

    def dynamics_error(agent, zs):
        encoded = wm.encode(agent_params(params, agent), batch.obs[1:, :, agent])
        return losses.masked_mean(jnp.mean((zs[1:] - encoded) ** 2, axis=2), live, -1)

    return {"reward": losses.masked_mean(jnp.abs(pred["reward"] - batch.reward), live, -1),
            "dynamics": jax.vmap(dynamics_error)(order, pred["latent"])}


def train_and_measure(cfg, spec, train_buffer, test_buffer, updates: int, eval_horizon: int,
                      eval_batches: int, key: jax.Array) -> dict:
    """Trains one mode's agents on ``train_buffer`` and measures them on ``test_buffer``."""
    k_init, k_train, k_eval = jax.random.split(key, 3)
    wm, agent = make_agent(cfg, spec, k_init)
    chunk, window = 100, cfg.update.horizon + cfg.update.n_step - 1
    step = jax.jit(lambda agent, buffer, k: replay_updates(wm, cfg.update, agent, buffer, k,
                                                           chunk, window))
    chunks = -(-updates // chunk)
    start = time.perf_counter()
    for k in jax.random.split(k_train, chunks):
        agent, metrics = step(agent, train_buffer, k)
    jax.block_until_ready(agent)
    train_s = time.perf_counter() - start
    final_losses = {n: float(v) for n, v in metrics.items() if n.endswith("_loss")}
    order = jnp.arange(spec.num_agents)

    @jax.jit
    def measure(params, buffer, k):
        batch = replay.sample(buffer, k, cfg.update.batch_size, eval_horizon)
        return prediction_errors(wm, cfg.update, params, batch, order, k)

    errs = [measure(agent.params, test_buffer, k)
            for k in jax.random.split(k_eval, eval_batches)]
    mean = jax.tree.map(lambda *xs: np.mean(np.stack(xs), axis=0).tolist(), *errs)
    return {"mode": cfg.model.message_mode, "updates": chunks * chunk,
            "train_s": train_s, "final_losses": final_losses, **mean}


def markdown(rows: list[dict], key: str) -> str:
    horizon = len(rows[0][key][0])
    lines = ["| mode | position | " + " | ".join(f"h={h + 1}" for h in range(horizon)) + " |",
             "| --- | --- |" + " --- |" * horizon]
    for r in rows:
        for pos, errs in enumerate(r[key]):
            lines.append(f"| {r['mode']} | {pos} | " + " | ".join(f"{e:.3g}" for e in errs) + " |")
    return "\n".join(lines)


def summary(records: dict[str, dict]) -> str:
    """One row per file and mode: reward errors of both positions at the first and last
    horizon step, and the second position's dynamics error over the first's."""
    lines = ["| run | mode | reward err, pos 0: h=1 / last | pos 1: h=1 / last | "
             "dynamics pos 1 / pos 0: h=1 / last |", "| --- | --- | --- | --- | --- |"]
    for name, rec in records.items():
        for r in rec["rows"]:
            rew, dyn = np.asarray(r["reward"]), np.asarray(r["dynamics"])
            ratio = dyn[1] / dyn[0]
            lines.append(f"| {name} | {r['mode']} | {rew[0, 0]:.3f} / {rew[0, -1]:.3f} | "
                         f"{rew[1, 0]:.3f} / {rew[1, -1]:.3f} | {ratio[0]:.2f} / {ratio[-1]:.2f} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="gate")
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--modes", nargs="+", default=["seq", "cen", "dec"],
                        choices=["seq", "cen", "dec"])
    parser.add_argument("--random-steps", type=int, default=50_000)
    parser.add_argument("--test-steps", type=int, default=5_000)
    parser.add_argument("--updates", type=int, default=2_500)
    parser.add_argument("--eval-horizon", type=int, default=8)
    parser.add_argument("--eval-batches", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    parser.add_argument("--summarize", nargs="+", metavar="JSON",
                        help="print the compact table of earlier records instead of running")
    args = parser.parse_args(argv)
    if args.summarize:
        records = {}
        for path in args.summarize:
            with open(path) as f:
                records[os.path.splitext(os.path.basename(path))[0]] = json.load(f)
        print(summary(records))
        return

    base = preset(args.preset, task=args.task).with_(**{
        "train.buffer_size": args.random_steps + args.test_steps, "train.num_seeds": 1})
    key = jax.random.key(args.seed)
    k_data, k_test, k_run = jax.random.split(key, 3)
    collector = Trainer(base)
    start = time.perf_counter()
    train_buffer = collect(collector, k_data, args.random_steps)
    test_buffer = collect(collector, k_test, args.test_steps)
    print(f"collected {args.random_steps} + {args.test_steps} random steps in "
          f"{time.perf_counter() - start:.0f} s", flush=True)
    rows = []
    for mode in args.modes:  # the same data, update keys and measurement keys in every mode
        cfg = base.with_(**{"model.message_mode": mode})
        rows.append(train_and_measure(cfg, collector.spec, train_buffer, test_buffer, args.updates,
                                      args.eval_horizon, args.eval_batches, k_run))
        print(f"{mode}: {rows[-1]['updates']} updates in {rows[-1]['train_s']:.0f} s, "
              f"final losses {rows[-1]['final_losses']}", flush=True)
    record = {"task": args.task, "preset": args.preset, "random_steps": args.random_steps,
              "test_steps": args.test_steps, "eval_horizon": args.eval_horizon,
              "eval_batch": base.update.batch_size * args.eval_batches,
              "device": str(jax.devices()[0].device_kind), "rows": rows}
    out = args.out or os.path.join("experiments", "results", "wm_error",
                                   f"{args.task}_{args.preset}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(record, f, indent=1)
    print(f"\nreward error |r̂ − r| by horizon step\n{markdown(rows, 'reward')}")
    print(f"\ndynamics error (own latent space) by horizon step\n{markdown(rows, 'dynamics')}")
    print(f"\n{out}")


if __name__ == "__main__":
    main()
