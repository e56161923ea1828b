"""Sequential MPPI planner (paper §4.2, App. A) as one jitted library function.

:func:`plan` is a pure function of (world model, planner config, team parameters, planner state,
one team's observations ``(n, O)``, key, discount) returning ``(actions (n, A), new state,
info)``. It jits (``world_model``, ``cfg`` and ``train`` are static) and works under
``jax.vmap`` over teams.

Per agent (TD-MPC2-style MPPI, App. A.1 S2-S5):

* ``N_p`` sequences ``clip(μ + σ · LP(ε), -1, 1)``, ``ε ~ N(0, I)`` filtered in time by the
  first-order Butterworth low-pass of App. A.2 (Eq. 10), plus ``N_a`` actor rollouts computed
  once per agent and control step;
* each rolled out through the agent's own model conditioned on its predecessors' message at
  every horizon step, valued by Eq. 6: ``Σ_h γ^h R̂_h + γ^H Q̂(ẑ_H, π(ẑ_H, e_H), e_H)``;
* top-``M`` elites, weights ``exp(τ (V − max V))``, μ and σ from the weighted elites (Eq. 8),
  σ clipped to ``[min_std, max_std]``; ``K`` iterations in a ``lax.while_loop`` with the KL
  early stop ``KL(N^{k+1} ‖ N^k) < η`` (a converged plan is frozen explicitly, so batched and
  single-team calls agree).

Across agents (§4.2, App. A.1 S1, A.3): in ``'sequential'`` mode a ``lax.scan`` over the agent
order; each agent reads its predecessors' fresh broadcasts (or, for a link dropped at
execution, the predecessor's cached trajectory shifted one step) and then broadcasts its own
final mean rolled through its model. In ``'blocking_free'`` mode every agent plans at once
(``vmap`` over the stacked parameters) from the predecessors' shifted caches.

Efficiency: inside one agent's plan the message ``e_h`` (and at ``h = 0`` the latent ``z_0``)
is the same for every sample, so for a :class:`~seqwm_jax.world_model.WorldModel` its
contribution to each module's first layer is computed once per control step and folded into
that layer's bias ("shared-input folding", :mod:`seqwm_jax.folding`); the per-sample matmuls
then only see ``(z, a)`` (``a`` alone at ``h = 0``) and only the two sampled Q heads are
evaluated. Any other object with WorldModel's public methods (``encode``, ``next``,
``reward``, ``to_scalar``, ``pi``, ``q_value``, and ``cfg.latent_dim`` / ``spec``) is planned
through those methods directly.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from seqwm_jax import math as sm
from seqwm_jax.config import PlannerConfig
from seqwm_jax.folding import AgentModel, agent_model
from seqwm_jax.message import Message, as_input
from seqwm_jax.world_model import WorldModel

Params = Any
# The horizon scans are unrolled (H is small): 6-7% lower latency on H100/H200, no slower
# compile. Unrolling the agent scan or the MPPI loop made it slower (docs/DECISIONS.md).
_UNROLL_H = True


# --------------------------------------------------------------------------- state and info
@struct.dataclass
class PlannerState:
    """What the planner carries between control steps of one team (index = agent id).

    mean:         (n, H, A)      each agent's last final plan mean μ^i (warm start, shifted).
    cache_latent: (n, H+1, d_z)  last broadcast predicted latents ẑ^j_{t+h+1}, h = 0..H.
    cache_action: (n, H+1, A)    last broadcast actions a^j_{t+h}, h = 0..H.
    cache_valid:  (n,)           1 once agent j has broadcast since the last reset.
    """

    mean: jax.Array
    cache_latent: jax.Array
    cache_action: jax.Array
    cache_valid: jax.Array


@struct.dataclass
class PlanInfo:
    """Diagnostics of one planning step (index = agent id; links are ``[receiver, sender]``).

    broadcast_latent: (n, H+1, d_z) each agent's broadcast ẑ^i_{h+1} (final mean rolled
                      through its model; step H from the actor's mean action).
    broadcast_action: (n, H+1, A)   each agent's broadcast a^i_h (μ^i_h, then π mean at H).
    iterations:       (n,) int32    MPPI iterations used (≤ K; fewer after a KL early stop).
    kl:               (n,)          KL(N^{k+1} ‖ N^k) of the last iteration performed.
    elite_value_mean: (n,)          mean value of the last iteration's M elites.
    elite_value_max:  (n,)          best value of the last iteration's M elites.
    std:              (n, H, A)     final sampling standard deviation σ.
    received:         (n, n)        1 where slot j of agent i's message was filled.
    used_cache:       (n, n) bool   slot j of agent i came from j's cache.
    dropped:          (n, n) bool   the link j → i was dropped at execution (predecessors).
    """

    broadcast_latent: jax.Array
    broadcast_action: jax.Array
    iterations: jax.Array
    kl: jax.Array
    elite_value_mean: jax.Array
    elite_value_max: jax.Array
    std: jax.Array
    received: jax.Array
    used_cache: jax.Array
    dropped: jax.Array


def init_planner_state(world_model: Any, cfg: PlannerConfig,
                       batch_shape: tuple[int, ...] = ()) -> PlannerState:
    """A fresh state (zero warm start, empty caches); ``batch_shape`` prepends team axes."""
    n, a_dim = world_model.spec.num_agents, world_model.spec.action_size
    d_z, h = world_model.cfg.latent_dim, cfg.horizon
    b = tuple(batch_shape)
    return PlannerState(
        mean=jnp.zeros((*b, n, h, a_dim)),
        cache_latent=jnp.zeros((*b, n, h + 1, d_z)),
        cache_action=jnp.zeros((*b, n, h + 1, a_dim)),
        cache_valid=jnp.zeros((*b, n)),
    )


def reset_planner_state(state: PlannerState, done: jax.Array) -> PlannerState:
    """Resets the teams where ``done`` (shape = the state's batch shape, e.g. ``(B,)``) is true:
    a new episode starts with no warm start and empty caches."""
    done = jnp.asarray(done, bool)

    def reset(x: jax.Array) -> jax.Array:
        d = done.reshape(done.shape + (1,) * (x.ndim - done.ndim))
        return jnp.where(d, jnp.zeros_like(x), x)

    return jax.tree.map(reset, state)


# --------------------------------------------------------------------------- small pieces
def _shift(x: jax.Array, axis: int = 0) -> jax.Array:
    """Shifts a trajectory one step earlier along ``axis``, repeating its last step (warm start
    of μ; a cached message read one control step later)."""
    x = jnp.moveaxis(x, axis, 0)
    return jnp.moveaxis(jnp.concatenate([x[1:], x[-1:]], axis=0), 0, axis)


@functools.cache
def _lowpass_matrix(length: int, cutoff_ratio: float) -> np.ndarray:
    """:func:`seqwm_jax.math.lowpass_filter` on ``length`` samples as a matrix: ``y = F @ x``.

    The first-order Butterworth low-pass of App. A.2, ``y[h] = (1-β)/2 (x[h] + x[h-1]) +
    β y[h-1]`` started at rest on ``x[0]`` (sign and initial state: docs/DECISIONS.md), is
    linear, its initial state included, so filtering the identity gives its operator exactly.
    One tiny matmul then replaces a sequential scan over the horizon in every iteration.
    """
    beta = sm.butterworth_beta(cutoff_ratio)
    with jax.ensure_compile_time_eval():  # a constant, also when first built inside a trace
        return np.asarray(sm.lowpass_filter(jnp.eye(length), beta, axis=0), np.float32)


def filter_noise(noise: jax.Array, cutoff_ratio: float | None, axis: int = -2) -> jax.Array:
    """Low-pass filters sampling noise along its time ``axis`` (App. A.2); the same result as
    ``math.lowpass_filter(noise, butterworth_beta(cutoff_ratio), axis)``, as one matmul.
    ``cutoff_ratio=None`` returns the noise unchanged."""
    if cutoff_ratio is None:
        return noise
    f = jnp.asarray(_lowpass_matrix(noise.shape[axis], float(cutoff_ratio)))
    x = jnp.moveaxis(noise, axis, -1)
    return jnp.moveaxis(jnp.einsum("...k,hk->...h", x, f), -1, axis)


def gaussian_kl(mean_new: jax.Array, std_new: jax.Array, mean_old: jax.Array,
                std_old: jax.Array) -> jax.Array:
    """KL(N(μ₁, σ₁²) ‖ N(μ₀, σ₀²)) of diagonal Gaussians, summed over all of ``(H, A)``."""
    var_ratio = jnp.square(std_new / std_old)
    return 0.5 * jnp.sum(var_ratio + jnp.square((mean_new - mean_old) / std_old) - 1.0
                         - jnp.log(var_ratio))


# --------------------------------------------------------------------------- one agent
def _tree_at(tree: Any, h: int) -> Any:
    return jax.tree.map(lambda x: x[h], tree)


def _tree_slice(tree: Any, lo: int, hi: int) -> Any:
    return jax.tree.map(lambda x: x[lo:hi], tree)


def optimistic_value(q_pair: jax.Array, optimism: float) -> jax.Array:
    """Terminal value from two critic heads ``(2, ...)``: their mean plus ``optimism`` times
    half their disagreement, ``-> (...)``. 0 is TD-MPC2's average (the paper's planner); 1 is
    the larger head, the optimistic mirror of the TD target's min."""
    mean = jnp.mean(q_pair, axis=0)
    if optimism == 0.0:
        return mean
    return mean + optimism * 0.5 * jnp.abs(q_pair[0] - q_pair[1])


def _sequence_values(model: AgentModel, actions: jax.Array, discount: jax.Array,
                     key: jax.Array, optimism: float = 0.0) -> jax.Array:
    """Eq. 6 for ``actions (N, H, A)``: ``Σ_h γ^h R̂(ẑ_h, a_h, e_h) + γ^H Q̂(ẑ_H, π(ẑ_H), e_H)``,
    with Q̂ from :func:`optimistic_value`.

    All N samples go through each layer as one matmul; the horizon is a ``lax.scan``.
    """
    horizon = actions.shape[1]
    z, r0 = model.first_step(actions[:, 0])

    def body(carry, xs):
        z, ret, disc = carry
        c, a = xs
        z, r = model.step(c, z, a)
        return (z, ret + disc * r, disc * discount), None

    xs = (_tree_slice(model.ctx, 1, horizon), jnp.swapaxes(actions[:, 1:], 0, 1))
    (z, ret, disc), _ = jax.lax.scan(body, (z, r0, discount), xs, unroll=_UNROLL_H)
    a_term, _ = model.pi(_tree_at(model.ctx, horizon), z, key)
    return ret + disc * optimistic_value(model.q(z, a_term), optimism)


def sequence_values(wm: Any, p: Params, obs: jax.Array, msg: Message, actions: jax.Array,
                    discount: Any, key: jax.Array, optimism: float = 0.0,
                    pessimism: float = 0.0) -> jax.Array:
    """What MPPI maximises (Eq. 6) for one agent's candidate plans ``actions (N, H, A)``:
    ``-> (N,)``, given its parameters ``p`` (no agent axis), observation ``obs (O,)`` and
    message trajectory ``msg`` (latent (H+1, n, d_z), action (H+1, n, A), mask (H+1, n);
    ``message.empty(n, d_z, A, (H + 1,))`` for the first agent in sequential order);
    ``optimism``: as ``PlannerConfig.value_optimism`` (:func:`optimistic_value`);
    ``pessimism``: as ``PlannerConfig.reward_pessimism``.

    For diagnosis: score plans the planner did not choose (``experiments/probe_actions.py``).
    """
    k_model, k_value = jax.random.split(key)
    model = agent_model(wm, p, obs, as_input(msg), k_model, pessimism)
    return _sequence_values(model, actions, discount, k_value, optimism)


def _actor_rollouts(model: AgentModel, num: int, horizon: int, key: jax.Array) -> jax.Array:
    """``num`` action sequences ``(num, H, A)`` sampled from π^i along its own latent rollout.

    Computed once per agent and control step, as TD-MPC2 does; they join every iteration's
    candidates and are re-valued with them (one batched pass, fresh terminal-π samples).
    """
    z0 = jnp.broadcast_to(model.z0, (num, model.z0.shape[-1]))

    def body(z, xs):
        c, k = xs
        a, _ = model.pi(c, z, k)
        z, _ = model.step(c, z, a)  # (the last step's ẑ_H is unused)
        return z, a

    xs = (_tree_slice(model.ctx, 0, horizon), jax.random.split(key, horizon))
    _, actions = jax.lax.scan(body, z0, xs, unroll=_UNROLL_H)
    return jnp.swapaxes(actions, 0, 1)


def _broadcast(model: AgentModel, mean: jax.Array, key: jax.Array
               ) -> tuple[jax.Array, jax.Array]:
    """The message an agent sends (§4.2): its final mean rolled through its own model.

    Returns latents ``(H+1, d_z)`` = ẑ_{h+1} and actions ``(H+1, A)`` = μ_h for h < H; step H
    uses the actor's mean action at ẑ_H, so successors also have e_H for their terminal value.
    The actor runs once, at ẑ_H (one row; its sample is not used).
    """
    horizon = mean.shape[0]

    def body(z, xs):
        c, a = xs
        z, _ = model.step(c, z, a[None])
        return z, z[0]

    xs = (_tree_slice(model.ctx, 0, horizon), mean)
    z_h, latents = jax.lax.scan(body, model.z0[None], xs, unroll=_UNROLL_H)
    c_h = _tree_at(model.ctx, horizon)
    _, a_h = model.pi(c_h, z_h, key)
    z_last, _ = model.step(c_h, z_h, a_h)
    return (jnp.concatenate([latents, z_last], axis=0),
            jnp.concatenate([mean, a_h], axis=0))


class _AgentPlan(NamedTuple):
    action: jax.Array            # (A,) executed
    mean: jax.Array              # (H, A)
    std: jax.Array               # (H, A)
    iterations: jax.Array        # () int32
    kl: jax.Array                # ()
    elite_value_mean: jax.Array  # ()
    elite_value_max: jax.Array   # ()
    latent: jax.Array            # (H+1, d_z) broadcast
    bcast_action: jax.Array      # (H+1, A) broadcast


def _sampling_noise(key: jax.Array, iterations: int, num_samples: int, horizon: int,
                    a_dim: int, cutoff_ratio: float | None) -> tuple[jax.Array, jax.Array]:
    """Every MPPI iteration's noise in one draw, low-pass filtered in time (App. A.2, Eq. 10),
    so the loop body holds no RNG and no filter. Returns the noise (K, N_p, H, A), iteration
    k using row k, and the K keys of the sampled Q heads."""
    k_noise, k_value = jax.random.split(key)
    noise = jax.random.normal(k_noise, (iterations, num_samples, horizon, a_dim))
    return filter_noise(noise, cutoff_ratio, axis=2), jax.random.split(k_value, iterations)


def refit_to_elites(actions: jax.Array, values: jax.Array, num_elites: int, temperature: float,
                    min_std: float, max_std: float
                    ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """MPPI's refit (Eq. 8): the top-``num_elites`` sequences weighted by
    ``exp(τ (V − max V))``; returns their mean and std (H, A), σ clipped to
    ``[min_std, max_std]``, and the elites' values (M,), best first.

    actions (N, H, A), values (N,); a NaN value never makes an elite."""
    values = jnp.nan_to_num(values, nan=-jnp.inf)
    elite_values, idx = jax.lax.top_k(values, num_elites)
    elites = actions[idx]                                          # (M, H, A)
    w = jnp.exp(temperature * (elite_values - elite_values[0]))    # [0] is the max
    w = w / jnp.sum(w)
    mean = jnp.einsum("m,mha->ha", w, elites)
    std = jnp.sqrt(jnp.einsum("m,mha->ha", w, jnp.square(elites - mean)))
    return mean, jnp.clip(std, min_std, max_std), elite_values


class _MPPICarry(NamedTuple):
    """The MPPI loop's state: iterations run, the early stop's flag, the sampling
    distribution μ, σ (H, A), its last KL step and the elites' mean and best value."""

    k: jax.Array
    converged: jax.Array
    mean: jax.Array
    std: jax.Array
    kl: jax.Array
    elite_mean: jax.Array
    elite_max: jax.Array


def _mppi_start(prev_mean: jax.Array, max_std: float) -> _MPPICarry:
    """Warm start: last control step's plan one step on (its last step repeated), σ wide."""
    return _MPPICarry(
        k=jnp.zeros((), jnp.int32), converged=jnp.zeros((), bool),
        mean=_shift(prev_mean), std=jnp.full(prev_mean.shape, max_std),
        kl=jnp.full((), jnp.inf), elite_mean=jnp.zeros(()), elite_max=jnp.zeros(()),
    )


def _mppi_advance(c: _MPPICarry, new_mean: jax.Array, new_std: jax.Array,
                  elite_values: jax.Array, kl_threshold: float | None) -> _MPPICarry:
    """Takes one iteration's refit unless the plan had converged (KL early stop).

    The freeze is explicit: a converged plan keeps its μ, σ while a batch (vmap over teams or
    agents) runs on, so batched and single calls give identical results."""
    kl = gaussian_kl(new_mean, new_std, c.mean, c.std)
    live = ~c.converged
    keep = lambda new, old: jnp.where(live, new, old)  # noqa: E731
    done = (kl < kl_threshold) if kl_threshold is not None else jnp.zeros((), bool)
    return _MPPICarry(
        k=c.k + live.astype(jnp.int32),
        converged=c.converged | (live & done),
        mean=keep(new_mean, c.mean), std=keep(new_std, c.std), kl=keep(kl, c.kl),
        elite_mean=keep(jnp.mean(elite_values), c.elite_mean),
        elite_max=keep(elite_values[0], c.elite_max),
    )


def _run_mppi(iterate: Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, ...]],
              init: _MPPICarry, iterations: int,
              kl_threshold: float | None) -> _MPPICarry:
    """Up to ``iterations`` refits; ``iterate(mean, std, k)`` gives one (μ, σ, elite values).

    Without a threshold the trip count is fixed (``fori_loop``: no per-iteration predicate
    read back to the host); with one, a ``while_loop`` stops at convergence."""
    def body(c: _MPPICarry) -> _MPPICarry:
        return _mppi_advance(c, *iterate(c.mean, c.std, c.k), kl_threshold)

    if kl_threshold is None:
        return jax.lax.fori_loop(0, iterations, lambda _, c: body(c), init)
    return jax.lax.while_loop(lambda c: (c.k < iterations) & ~c.converged, body, init)


def _plan_agent(wm: Any, cfg: PlannerConfig, p: Params, obs: jax.Array, msg: Message,
                prev_mean: jax.Array, key: jax.Array, discount: jax.Array,
                train: bool) -> _AgentPlan:
    """MPPI for one agent given its message trajectory (App. A.1 S2-S5).

    p: one agent's params; obs (O,); msg: latent (H+1, n, d_z), action (H+1, n, A),
    mask (H+1, n); prev_mean (H, A) from the last control step (shifted here).
    """
    horizon, a_dim = prev_mean.shape
    k_model, k_actor, k_iter, k_exec, k_bcast = jax.random.split(key, 5)
    # The named scopes label the compiled program's instructions (their op_name metadata),
    # so a profile's kernels can be attributed to these phases (experiments.bench.attribute).
    with jax.named_scope("agent_model"):
        model = agent_model(wm, p, obs, as_input(msg), k_model, cfg.reward_pessimism)
    optimism = cfg.value_optimism if train else 0.0  # evaluation plans greedily
    if cfg.num_pi_trajs > 0:
        with jax.named_scope("policy_rollouts"):
            pi_actions = _actor_rollouts(model, cfg.num_pi_trajs, horizon, k_actor)
    with jax.named_scope("noise"):
        noise, value_keys = _sampling_noise(k_iter, cfg.iterations, cfg.num_samples, horizon,
                                            a_dim, cfg.cutoff_ratio)

    def iterate(mean, std, k):
        """One MPPI iteration: sample around (μ, σ), value the sequences (Eq. 6), refit."""
        actions = jnp.clip(mean + std * noise[k], -1.0, 1.0)
        if cfg.num_pi_trajs > 0:
            actions = jnp.concatenate([actions, pi_actions], axis=0)
        values = _sequence_values(model, actions, discount, value_keys[k],
                                  optimism)  # (N_p + N_a,)
        return refit_to_elites(actions, values, cfg.num_elites, cfg.temperature,
                               cfg.min_std, cfg.max_std)

    with jax.named_scope("mppi_iterations"):
        out = _run_mppi(iterate, _mppi_start(prev_mean, cfg.max_std), cfg.iterations,
                        cfg.kl_threshold)
    action = out.mean[0]
    if train:  # explore around the plan: the first step's N(μ_0, σ_0²)
        action = action + out.std[0] * jax.random.normal(k_exec, (a_dim,))
    action = jnp.clip(action, -1.0, 1.0)
    with jax.named_scope("broadcast"):
        latent, bcast_action = _broadcast(model, out.mean, k_bcast)
    return _AgentPlan(action, out.mean, out.std, out.k, out.kl, out.elite_mean, out.elite_max,
                      latent, bcast_action)


# --------------------------------------------------------------------------- checks
def _check_world_model(wm: Any, cfg: PlannerConfig) -> tuple[int, int, int, int]:
    """The planner's config type and the world model's interface; returns (n, O, A, d_z)."""
    if not isinstance(cfg, PlannerConfig):
        raise ValueError(f"plan: cfg must be a PlannerConfig, got {type(cfg).__name__}")
    try:
        n, o_dim, a_dim = wm.spec.num_agents, wm.spec.obs_size, wm.spec.action_size
        d_z, mode = wm.cfg.latent_dim, getattr(wm.cfg, "message_mode", "seq")
    except AttributeError as err:
        raise ValueError("plan: world_model must expose spec.(num_agents, obs_size, "
                         "action_size) and cfg.latent_dim like seqwm_jax.WorldModel") from err
    if mode not in ("seq", "dec"):
        raise ValueError(f"plan: message_mode {mode!r} is not supported by the planner "
                         "(supported: 'seq', 'dec')")
    return n, o_dim, a_dim, d_z


def _check_params(wm: Any, params: Params, n: int) -> None:
    """Team params: a leading agent axis on every leaf; for a WorldModel, init_team's tree."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        shape = tuple(np.shape(leaf))
        if not shape or shape[0] != n:
            raise ValueError(
                f"plan: params{jax.tree_util.keystr(path)} has shape {shape}: team params "
                f"need a leading agent axis of size num_agents={n} (WorldModel.init_team)")
    if not isinstance(wm, WorldModel):
        return
    want = jax.eval_shape(wm.init_team, jax.random.key(0))
    if jax.tree.structure(want) != jax.tree.structure(params):
        raise ValueError("plan: params do not have the structure of world_model.init_team(key)")
    for (path, w), g in zip(jax.tree_util.tree_leaves_with_path(want), jax.tree.leaves(params),
                            strict=True):
        if tuple(w.shape) != tuple(np.shape(g)):
            raise ValueError(
                f"plan: params{jax.tree_util.keystr(path)} has shape {tuple(np.shape(g))}, "
                f"but this world model expects {tuple(w.shape)}")


def _check_state(state: PlannerState, horizon: int, n: int, a_dim: int, d_z: int) -> None:
    """The planner state's type and shapes (init_planner_state's)."""
    if not isinstance(state, PlannerState):
        raise ValueError(f"plan: state must be a PlannerState, got {type(state).__name__}")
    expect = {"mean": (n, horizon, a_dim), "cache_latent": (n, horizon + 1, d_z),
              "cache_action": (n, horizon + 1, a_dim), "cache_valid": (n,)}
    for name, shape in expect.items():
        got = tuple(np.shape(getattr(state, name)))
        if got != shape:
            raise ValueError(
                f"plan: state.{name} has shape {got}, expected {shape} for n={n}, "
                f"H={horizon}, A={a_dim}, d_z={d_z}; make it with "
                f"init_planner_state(world_model, cfg)")


def _check(wm: Any, cfg: PlannerConfig, params: Params, state: PlannerState, obs: jax.Array,
           key: jax.Array, discount: Any, order: jax.Array | None) -> None:
    """Trace-time validation with messages that name the offending input and its shapes."""
    n, o_dim, a_dim, d_z = _check_world_model(wm, cfg)
    obs_shape = tuple(np.shape(obs))
    if obs_shape != (n, o_dim):
        raise ValueError(
            f"plan: obs must be one team's observations of shape (num_agents, obs_size) = "
            f"({n}, {o_dim}), got {obs_shape}; vmap plan over teams for a batch")
    _check_params(wm, params, n)
    _check_state(state, cfg.horizon, n, a_dim, d_z)
    key_shape = tuple(np.shape(key))
    typed = jnp.issubdtype(getattr(key, "dtype", np.float32), jax.dtypes.prng_key)
    if (typed and key_shape != ()) or (not typed and key_shape != (2,)):
        raise ValueError(f"plan: key must be a single PRNG key (jax.random.key or PRNGKey), "
                         f"got shape {key_shape}; vmap plan over teams for a batch of keys")
    if np.shape(discount) != ():
        raise ValueError(f"plan: discount must be a scalar, got shape {np.shape(discount)}")
    if order is not None:
        if tuple(np.shape(order)) != (n,) or not jnp.issubdtype(order.dtype, jnp.integer):
            raise ValueError(f"plan: order must be an integer permutation of shape ({n},), got "
                             f"{getattr(order, 'dtype', type(order))}{tuple(np.shape(order))}")


# --------------------------------------------------------------------------- the team
def _message(latent: jax.Array, action: jax.Array, mask: jax.Array) -> Message:
    """Slots ``(n, H+1, ·)`` (by sender) with a slot mask ``(n,)`` -> a per-step Message."""
    h1 = latent.shape[1]
    return Message(latent=jnp.swapaxes(latent, 0, 1), action=jnp.swapaxes(action, 0, 1),
                   mask=jnp.broadcast_to(mask, (h1, mask.shape[0])))


def _sequential(wm, cfg, params, state, obs, keys, drop, discount, train, order):
    """Agents plan in ``order`` (a ``lax.scan``); the carry is the team's fresh broadcasts."""
    n = obs.shape[0]
    cached_z, cached_a = _shift(state.cache_latent, 1), _shift(state.cache_action, 1)
    dec = getattr(wm.cfg, "message_mode", "seq") == "dec"

    def body(carry, xs):
        fresh_z, fresh_a, filled = carry
        agent, p, o, prev_mean, k, drop_row = xs
        # Link j -> agent: fresh if j has planned and the link holds; j's cache shifted by a
        # step if the link dropped (communication cache, §4.2); else empty.
        fresh = filled * (1.0 - drop_row)
        cached = filled * drop_row * state.cache_valid * float(cfg.use_cache)
        if dec:
            fresh, cached = jnp.zeros_like(fresh), jnp.zeros_like(cached)
        mask = fresh + cached
        lat = fresh[:, None, None] * fresh_z + cached[:, None, None] * cached_z
        act = fresh[:, None, None] * fresh_a + cached[:, None, None] * cached_a
        res = _plan_agent(wm, cfg, p, o, _message(lat, act, mask), prev_mean, k, discount,
                          train)
        carry = (fresh_z.at[agent].set(res.latent), fresh_a.at[agent].set(res.bcast_action),
                 filled.at[agent].set(1.0))
        return carry, (res, mask, cached > 0)

    if order is None:
        agents = jnp.arange(n)
        xs = (agents, params, obs, state.mean, keys, drop)
    else:
        agents = order
        take = lambda x: x[order]  # noqa: E731 - one gather; scan then slices in order
        xs = (agents, jax.tree.map(take, params), obs[order], state.mean[order], keys[order],
              drop[order])
    init = (jnp.zeros_like(state.cache_latent), jnp.zeros_like(state.cache_action),
            jnp.zeros((n,)))
    _, (res, mask, used) = jax.lax.scan(body, init, xs)
    if order is not None:  # scan outputs are by position; return them by agent id
        inv = jnp.argsort(order)
        res, mask, used = jax.tree.map(lambda y: y[inv], (res, mask, used))
    return res, mask, used


def _blocking_free(wm, cfg, params, state, obs, keys, drop, discount, train, order):
    """All agents plan at once from their predecessors' shifted caches (App. A.3)."""
    n = obs.shape[0]
    pos = jnp.arange(n) if order is None else jnp.argsort(order)  # position of each agent
    pred = (pos[None, :] < pos[:, None]).astype(jnp.float32)       # [i, j]: j precedes i
    mask = pred * state.cache_valid[None, :] * (1.0 - drop)
    if getattr(wm.cfg, "message_mode", "seq") == "dec":
        mask = jnp.zeros_like(mask)
    cached_z, cached_a = _shift(state.cache_latent, 1), _shift(state.cache_action, 1)

    def one(p, o, prev_mean, k, m):
        msg = _message(m[:, None, None] * cached_z, m[:, None, None] * cached_a, m)
        return _plan_agent(wm, cfg, p, o, msg, prev_mean, k, discount, train)

    res = jax.vmap(one)(params, obs, state.mean, keys, mask)
    return res, mask, mask > 0


@functools.partial(jax.jit, static_argnames=("world_model", "cfg", "train"))
def plan(world_model: WorldModel, cfg: PlannerConfig, params: Params, state: PlannerState,
         obs: jax.Array, key: jax.Array, discount: float | jax.Array, train: bool = False,
         order: jax.Array | None = None) -> tuple[jax.Array, PlannerState, PlanInfo]:
    """One control step of the sequential MPPI planner for one team (paper §4.2, App. A).

    Args:
      world_model: static; a :class:`~seqwm_jax.world_model.WorldModel` (or an object with its
        public methods), ``n = spec.num_agents``, ``O = spec.obs_size``,
        ``A = spec.action_size``, ``d_z = cfg.latent_dim``.
      cfg: static :class:`~seqwm_jax.config.PlannerConfig` (``H = cfg.horizon``).
      params: team parameters, every leaf with a leading agent axis ``(n, ...)``
        (``world_model.init_team``).
      state: :class:`PlannerState` of this team (:func:`init_planner_state` at an episode
        start, or :func:`reset_planner_state`).
      obs: ``(n, O)`` this team's observations, row i = agent i.
      key: one PRNG key (``jax.random.key`` or ``PRNGKey``).
      discount: scalar γ (traced: changing it does not recompile).
      train: static; sample the executed action around the plan mean (else the mean).
      order: optional ``(n,)`` int permutation, ``order[k]`` = the agent planning k-th
        (default ``arange(n)``). Pass it unbatched (``in_axes=None``) under ``vmap`` over
        teams: a per-team order makes every team gather its own copy of the parameters.

    Returns:
      actions ``(n, A)`` in [-1, 1] (row i = agent i), the new :class:`PlannerState`
      (final means; caches = this step's broadcasts) and a :class:`PlanInfo`.

    Batched use: ``jax.vmap(plan, in_axes=(None, None, None, 0, 0, 0, None))`` over teams
    (with static args bound via ``functools.partial`` first, e.g.
    ``jax.vmap(partial(plan, wm, cfg, train=True), in_axes=(None, 0, 0, 0, None))``).
    """
    _check(world_model, cfg, params, state, obs, key, discount, order)
    n = obs.shape[0]
    discount = jnp.asarray(discount, jnp.float32)
    k_drop, k_agents = jax.random.split(key)
    keys = jax.random.split(k_agents, n)  # by agent id: both modes give agent i the same key
    if cfg.exec_drop_prob > 0.0:
        drop = jax.random.bernoulli(k_drop, cfg.exec_drop_prob, (n, n)).astype(jnp.float32)
    else:
        drop = jnp.zeros((n, n))
    run = _sequential if cfg.mode == "sequential" else _blocking_free
    res, received, used = run(world_model, cfg, params, state, obs, keys, drop, discount,
                              train, order)

    pos = jnp.arange(n) if order is None else jnp.argsort(order)
    pred = pos[None, :] < pos[:, None]
    new_state = PlannerState(mean=res.mean, cache_latent=res.latent,
                             cache_action=res.bcast_action, cache_valid=jnp.ones((n,)))
    info = PlanInfo(
        broadcast_latent=res.latent, broadcast_action=res.bcast_action,
        iterations=res.iterations, kl=res.kl, elite_value_mean=res.elite_value_mean,
        elite_value_max=res.elite_value_max, std=res.std, received=received,
        used_cache=used, dropped=(drop > 0) & pred,
    )
    return res.action, new_state, info
