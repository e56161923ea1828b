"""One evaluation episode of the planner in an environment, as a ``lax.scan`` (no host loop).

The trainer's evaluation, ``experiments/planner_sweep.py`` and ``experiments/rollout.py`` all
play the same episode: reset, then ``length`` steps of the planner's mean action
(``train=False``: no exploration noise) and one env step each. They differ only in what they
keep of every step, so each passes an ``emit`` function; this module owns the loop and the
``alive`` mask that ends an episode at its first ``done`` or ``truncated`` step (the env
auto-resets after it, and the steps after it belong to the next episode).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from seqwm_jax.config import PlannerConfig
from seqwm_jax.planner import PlanInfo, init_planner_state, plan
from seqwm_jax.world_model import WorldModel

Emit = Callable[[Any, jax.Array, PlanInfo], dict[str, Any]]
"""``(env state after the step, actions (N, A), planner info) -> what to keep of the step``."""


def planner_episode(env: Any, wm: WorldModel, pcfg: PlannerConfig, params: Any, key: jax.Array,
                    *, length: int, discount: float, emit: Emit,
                    order: jax.Array | None = None) -> tuple[Any, dict[str, Any]]:
    """Plays one episode of ``length`` steps from a reset drawn with ``key``.

    Returns the env state after the reset and ``emit``'s dict stacked over the steps (leading
    axis ``length``), plus ``"alive"``, ``(length,)``: 1 for the steps of this episode (the
    one that ends it included), 0 after it. ``order`` is the agents' planning order (default
    by index); ``params`` are one team's (no seed axis).
    """
    k_reset, k_plan = jax.random.split(key)
    first = env.reset(jax.random.key_data(k_reset))

    def step(carry, k):
        state, planner, alive = carry
        acts, planner, info = plan(wm, pcfg, params, planner, state.obs, k, discount=discount,
                                   train=False, order=order)
        state = env.step(state, acts)
        out = dict(emit(state, acts, info), alive=alive)
        alive = alive * (1.0 - jnp.maximum(state.done, state.truncated))
        return (state, planner, alive), out

    carry = (first, init_planner_state(wm, pcfg), jnp.ones(()))
    _, steps = jax.lax.scan(step, carry, jax.random.split(k_plan, length))
    return first, steps


def episode_sums(values: dict[str, jax.Array], alive: jax.Array) -> dict[str, jax.Array]:
    """Per-episode sums over the alive steps of every value (time on the last axis)."""
    return {k: jnp.sum(alive * v, axis=-1) for k, v in values.items()}


def episode_success(success: jax.Array, alive: jax.Array) -> jax.Array:
    """1 where the episode succeeded at any of its alive steps (time on the last axis)."""
    return jnp.max(alive * success, axis=-1)
