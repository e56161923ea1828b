"""Gate training whose seeding phase is played partly by the scripted queue: an exploration test.

From three robots on, the smoke learner's Gate teams stall in front of the gate, and their
critics' values stay below zero, as if the team had never been seen through
(docs/results_log.md, twelfth and thirteenth sessions). Is that the whole failure? Here the
seeding phase's first ``--scripted-fraction`` of the envs play
:func:`experiments.scripted_gate.scripted` (the queue, which solves every Gate size), the
others uniform random commands as usual, and training then goes on unchanged. If the teams
now learn, the failure was exploration: the critics had never seen the ``all_passed``
stream. If they still fail with successes in the buffer, the learner cannot use them.

    python -m experiments.scripted_seeding [--scripted-fraction 0.5] -- TRAINING OPTIONS
    # e.g. -- --preset smoke --task gate --env-options n_agents=3 --train.seed-steps 1600

The training options are those of ``python -m seqwm_jax.train`` (``--resume`` included);
``--train.seed-steps`` should cover an episode per env, or no scripted episode ends in the
buffer. The fraction is saved beside the run's config as ``scripted_seeding.json``.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

import envs_mjx
from envs_mjx.gate import Gate
from experiments.scripted_gate import scripted
from seqwm_jax.config import env_overrides
from seqwm_jax.train import SeedPolicy, Trainer, parse_cli, train


def mixed_seed_policy(env: Any, fraction: float) -> SeedPolicy:
    """A seed policy for the trainer: the queue's commands in the first ``round(fraction *
    E)`` of the ``E`` envs, uniform random commands in the rest."""
    def policy(states: Any, key: jax.Array) -> jax.Array:
        queue = jax.vmap(lambda s: scripted(env, s))(states)  # (E, n, 3)
        uniform = jax.random.uniform(key, queue.shape, minval=-1.0, maxval=1.0)
        n_scripted = round(fraction * queue.shape[0])
        return jnp.where((jnp.arange(queue.shape[0]) < n_scripted)[:, None, None], queue,
                         uniform)
    return policy


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scripted-fraction", type=float, default=0.5,
                        help="share of the envs the queue plays while seeding, in [0, 1]")
    args, rest = parser.parse_known_args(argv)
    if not 0.0 <= args.scripted_fraction <= 1.0:
        parser.error(f"--scripted-fraction must be in [0, 1], got {args.scripted_fraction}")
    cfg, resume = parse_cli([a for a in rest if a != "--"],
                            description="SeqWM training, seeded partly by the Gate queue")
    env = envs_mjx.make(cfg.task, auto_reset=True, **env_overrides(cfg))
    if not isinstance(env.unwrapped, Gate):
        parser.error(f"the scripted queue plays Gate only, not {cfg.task!r}")
    trainer = Trainer(cfg, seed_policy=mixed_seed_policy(env, args.scripted_fraction))
    result = train(cfg, resume=resume, trainer=trainer)
    with open(os.path.join(result["run_dir"], "scripted_seeding.json"), "w") as f:
        json.dump({"scripted_fraction": args.scripted_fraction}, f)
    result.pop("state")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
