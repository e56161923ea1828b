"""One evaluation episode of the planner in an environment, as a ``lax.scan`` (no host loop).

The trainer's evaluation, ``experiments/planner_sweep.py`` and ``experiments/rollout.py`` all
play the same episode: reset, then ``length`` steps of the planner's mean action
(``train=False``: no exploration noise) and one env step each. They differ only in what they
keep of every step, so each passes an ``emit`` function; this module owns the loop and the
``alive`` mask that ends an episode at its first ``done`` or ``truncated`` step (the steps
after it are not the episode's: an auto-resetting env has begun the next one, and one without
auto-reset steps on past the end).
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
Override = Callable[[Any, jax.Array], jax.Array]
"""``(env state before the step, planned actions (N, A)) -> the actions to execute``."""


def play(env: Any, wm: WorldModel, pcfg: PlannerConfig, params: Any, carry: tuple,
         keys: jax.Array, *, discount: float, emit: Emit, order: jax.Array | None = None,
         override: Override | None = None) -> tuple[tuple, dict[str, Any]]:
    """``len(keys)`` steps of the planner from ``carry = (env state, planner state, alive)``.

    Returns the final carry and ``emit``'s dict stacked over the steps, plus ``"alive"`` (1
    for the steps up to and including the one that ends the episode, 0 after it).
    ``override`` replaces the planned actions before the env step (counterfactual branches,
    ``experiments/probe_actions.py``); the planner state still follows its own plan.
    """
    def step(carry, k):
        state, planner, alive = carry
        acts, planner, info = plan(wm, pcfg, params, planner, state.obs, k, discount=discount,
                                   train=False, order=order)
        if override is not None:
            acts = override(state, acts)
        state = env.step(state, acts)
        out = dict(emit(state, acts, info), alive=alive)
        alive = alive * (1.0 - jnp.maximum(state.done, state.truncated))
        return (state, planner, alive), out

    return jax.lax.scan(step, carry, keys)


def start(env: Any, wm: WorldModel, pcfg: PlannerConfig, key: jax.Array,
          length: int) -> tuple[tuple, jax.Array]:
    """The carry after the reset drawn from ``key`` and the ``(length,)`` planner keys of the
    episode: the key layout every evaluation shares, so a ``key`` names one episode."""
    k_reset, k_plan = jax.random.split(key)
    state = env.reset(jax.random.key_data(k_reset))
    return (state, init_planner_state(wm, pcfg), jnp.ones(())), jax.random.split(k_plan, length)


def planner_episode(env: Any, wm: WorldModel, pcfg: PlannerConfig, params: Any, key: jax.Array,
                    *, length: int, discount: float, emit: Emit,
                    order: jax.Array | None = None,
                    override: Override | None = None) -> tuple[Any, dict[str, Any]]:
    """Plays one episode of ``length`` steps from a reset drawn with ``key``.

    Returns the env state after the reset and :func:`play`'s stacked steps (leading axis
    ``length``, ``"alive"`` among them). ``order`` is the agents' planning order (default by
    index), ``override`` as in :func:`play`; ``params`` are one team's (no seed axis).
    """
    carry, keys = start(env, wm, pcfg, key, length)
    _, steps = play(env, wm, pcfg, params, carry, keys, discount=discount, emit=emit,
                    order=order, override=override)
    return carry[0], steps


def episode_sums(values: dict[str, jax.Array], alive: jax.Array) -> dict[str, jax.Array]:
    """Per-episode sums over the alive steps of every value (time on the last axis)."""
    return {k: jnp.sum(alive * v, axis=-1) for k, v in values.items()}


def episode_success(success: jax.Array, alive: jax.Array) -> jax.Array:
    """1 where the episode succeeded at any of its alive steps (time on the last axis)."""
    return jnp.max(alive * success, axis=-1)
