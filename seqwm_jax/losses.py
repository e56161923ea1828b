"""Loss terms of one agent's world model and actor (paper Eq. 3-5; SPEC §2.2; TD-MPC2).

Every function is pure and takes already-computed network outputs, so the sequential update
(:mod:`seqwm_jax.agent`) only wires networks to losses. Shapes: ``H`` rollout horizon, ``T =
H + n_step - 1`` transitions of a sub-trajectory, ``B`` batch, ``d`` latent size, ``K`` bins,
``Q`` critic heads.

Normalisation follows TD-MPC2 (whose coefficients the paper's Table 2 reuses): each term is
``sum_t rho^t * mean_batch(...)`` divided by the number of time steps (and by the number of
heads for the value loss), i.e. the paper's ``sum_t rho^t`` up to a constant factor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from seqwm_jax.world_model import WorldModel


def rho_weights(length: int, rho: float) -> jax.Array:
    """The temporal weights ``rho^t`` of Eq. 3 and Eq. 5, ``(length,)``."""
    return jnp.power(rho, jnp.arange(length, dtype=jnp.float32))


def live_mask(ended: jax.Array, length: int) -> jax.Array:
    """``(length, B)``: 1 at the steps ``t`` that still belong to the sub-trajectory's first
    episode, ``prod_{l<t} (1 - end_l)``; 0 after it ended.

    A sampled window may run past the end of an episode, a termination or a time-out
    (:func:`seqwm_jax.replay.sample`), so that the last steps of every episode start
    windows as often as any other; the transition that ends the episode is real (its reward,
    its true final observation), what follows is the next episode's and is masked out of
    every loss term.
    ended: (T, B) 1 where the episode ended (``Batch.ended``), with ``T >= length - 1``.
    """
    cont = 1.0 - ended[: length - 1]
    return jnp.concatenate([jnp.ones_like(ended[:1]), jnp.cumprod(cont, axis=0)], axis=0)


def masked_mean(x: jax.Array, mask: jax.Array, axis: int | None) -> jax.Array:
    """Mean of ``x`` over ``axis`` (None: all) at the entries where ``mask`` is 1 (0 where
    none is); ``mask`` broadcasts against ``x``. For diagnostics over live steps
    (:func:`live_mask`)."""
    return jnp.sum(x * mask, axis=axis) / jnp.maximum(jnp.sum(mask, axis=axis), 1.0)


def _discounted_mean(per_sample: jax.Array, rho: float, mask: jax.Array | None) -> jax.Array:
    """``sum_t rho^t mean_B(mask * x)_t / L`` of a ``(L, B)`` array. Masked entries count as
    zeros, not as absent samples, so a live sample-step weighs the same with or without masks."""
    if mask is not None:
        per_sample = per_sample * mask
    per_t = jnp.mean(per_sample, axis=1)
    return jnp.sum(rho_weights(per_t.shape[0], rho) * per_t) / per_t.shape[0]


def consistency_loss(z_pred: jax.Array, z_target: jax.Array, rho: float,
                     mask: jax.Array | None = None) -> jax.Array:
    """Latent consistency ``sum_t rho^t ||ẑ_{t+1} - sg(E(o_{t+1}))||^2 / H`` (Eq. 3, dynamics term).

    z_pred:   (H, B, d) rollout latents ẑ_1..ẑ_H (predicted latents fed forward).
    z_target: (H, B, d) encoded next observations; detached here (sg in Eq. 3).
    mask:     (H, B) live steps (:func:`live_mask`), or None for all.
    The squared error is averaged over batch *and* latent dims, as TD-MPC2's ``F.mse_loss``.
    Returns a scalar.
    """
    err = jnp.mean(jnp.square(z_pred - jax.lax.stop_gradient(z_target)), axis=2)  # (H, B)
    return _discounted_mean(err, rho, mask)


def reward_loss(wm: WorldModel, logits: jax.Array, reward: jax.Array, rho: float,
                mask: jax.Array | None = None) -> jax.Array:
    """Reward soft cross-entropy ``sum_t rho^t mean_k SoftCE(R̂^k_t, r_t) / H`` (Eq. 3,
    reward term; every head ``k`` fits the same targets, as the critic's do).

    logits: (R, H, B, K) every reward head's logits at the rollout latents
    (``WorldModel.reward_heads``); reward: (H, B) team rewards; mask: (H, B) live steps or
    None. Returns a scalar.
    """
    ce = wm.soft_ce(logits, reward[None])  # (R, H, B)
    return _discounted_mean(jnp.mean(ce, axis=0), rho, mask)


def value_loss(wm: WorldModel, q_logits: jax.Array, td_target: jax.Array,
               rho: float, mask: jax.Array | None = None) -> jax.Array:
    """Critic soft cross-entropy over all heads ``sum_t rho^t mean_q SoftCE(Q̂^q_t, G_t) / H``
    (Eq. 3, Q term; TD-MPC2 sums heads and divides by ``H * num_q``).

    q_logits: (Q, H, B, K) every head's logits at the rollout latents and data actions.
    td_target: (H, B) TD targets ``G_t`` (detached here). mask: (H, B) live steps or None.
    Returns a scalar.
    """
    ce = wm.soft_ce(q_logits, jax.lax.stop_gradient(td_target)[None])  # (Q, H, B)
    return _discounted_mean(jnp.mean(ce, axis=0), rho, mask)


def _alive_before(ended: jax.Array, horizon: int, n_step: int) -> jax.Array:
    """``(H, n, B)``: ``alive_{t,k} = prod_{l<k} (1 - end_{t+l})``, 1 while reward
    ``r_{t+k}`` still belongs to the episode of ``t``. ended: (T, B), T = H + n - 1."""
    idx = jnp.arange(horizon)[:, None] + jnp.arange(n_step)[None, :]  # (H, n)
    alive = jnp.cumprod(1.0 - ended[idx], axis=1)
    return jnp.concatenate([jnp.ones_like(alive[:, :1]), alive[:, :-1]], axis=1)


def bootstrap_steps(ended: jax.Array, horizon: int, n_step: int) -> jax.Array:
    """``m_t = min(n, k + 1)`` for ``t = 0..H-1``, ``k`` the first step from ``t`` on whose
    transition ends the episode: the number of rewards in ``G_t``, which bootstraps at
    ``z_{t+m_t}`` (the true final observation after a time-out). ended: (T, B) -> (H, B) int32.
    """
    return jnp.sum(_alive_before(ended, horizon, n_step), axis=1).astype(jnp.int32)


def n_step_td_target(reward: jax.Array, terminated: jax.Array, truncated: jax.Array,
                     bootstrap: jax.Array, gamma: float, n_step: int) -> jax.Array:
    """n-step TD targets ``G_t`` for ``t = 0..H-1`` (SPEC §2.2), truncated at the episode's end:

        G_t = sum_{k<m_t} gamma^k r_{t+k}  +  gamma^{m_t} (1 - term_{t+m_t-1}) Q̄(z_{t+m_t}, ...)

    with ``m_t`` of :func:`bootstrap_steps`: ``n`` when the episode goes on, fewer when it
    ends inside the n steps. A termination stops both later rewards and the bootstrap; a
    time-out stops the rewards and bootstraps from the true final observation (a time-out is
    not a terminal state). With ``n_step = 1`` this is
    ``r_t + gamma (1 - term_t) Q̄(z_{t+1}, π(z_{t+1}), e_{t+1})``.

    reward, terminated, truncated: (T, B) with ``T = H + n_step - 1``.
    bootstrap: (H, B) target values at ``z_{t+m_t}`` (min of 2 random target heads).
    Returns (H, B), detached.
    """
    horizon = bootstrap.shape[0]
    if reward.shape[0] != horizon + n_step - 1:
        raise ValueError(f"n_step_td_target: reward has {reward.shape[0]} steps, expected "
                         f"horizon + n_step - 1 = {horizon + n_step - 1}")
    idx = jnp.arange(horizon)[:, None] + jnp.arange(n_step)[None, :]  # (H, n)
    ended = jnp.maximum(terminated, truncated)
    alive_before = _alive_before(ended, horizon, n_step)
    powers = jnp.arange(n_step + 1, dtype=jnp.float32)[None, :, None]
    disc = jnp.power(gamma, powers)  # (1, n+1, 1)
    returns = jnp.sum(disc[:, :-1] * alive_before * reward[idx], axis=1)
    goes_on = alive_before[:, -1] * (1.0 - ended[idx[:, -1]])
    boot_weight = (gamma**n_step * goes_on  # no end within the n steps
                   + jnp.sum(disc[:, 1:] * alive_before * truncated[idx], axis=1))  # time-out
    return jax.lax.stop_gradient(returns + boot_weight * bootstrap)


def lambda_weights(n_step: int, lam: float) -> jax.Array:
    """``(n,)`` weights of the k-step returns ``k = 1..n`` in a λ-return truncated at n:
    ``(1 - λ) λ^{k-1}`` for ``k < n`` and the remaining ``λ^{n-1}`` on the n-step return, so
    they sum to 1 (λ = 1: the n-step return alone; λ = 0: the one-step return)."""
    k = jnp.arange(n_step, dtype=jnp.float32)
    w = (1.0 - lam) * jnp.power(lam, k)
    return w.at[-1].set(lam ** (n_step - 1))


def lambda_td_target(reward: jax.Array, terminated: jax.Array, truncated: jax.Array,
                     values: jax.Array, gamma: float, n_step: int, lam: float) -> jax.Array:
    """TD(λ) targets truncated at n steps, ``G^λ_t = sum_{k=1..n} w_k G^{(k)}_t`` for
    ``t = 0..H-1`` (:func:`lambda_weights`; Sutton & Barto eq. 12.9 truncated at the window).

    Each ``G^{(k)}_t`` is the k-step return of :func:`n_step_td_target` (cut at the episode's
    end, bootstrapped at a time-out's final observation, not through a termination), so
    ``lam = 1`` gives exactly the n-step target. Averaging the k-step returns trades the
    n-step return's variance (a sum of n noisy rewards) against the bias of short bootstraps.

    reward, terminated, truncated: (T, B) with ``T = H + n_step - 1``.
    values: (T, B) target values at ``z_1..z_T`` (entry ``j`` is the value of ``o_{j+1}``).
    Returns (H, B), detached.
    """
    t_len = reward.shape[0]
    horizon = t_len - n_step + 1
    if values.shape[0] != t_len or horizon < 1:
        raise ValueError(f"lambda_td_target: reward has {t_len} steps and values "
                         f"{values.shape[0]}; both must be horizon + n_step - 1 with n_step = "
                         f"{n_step}")
    idx = jnp.arange(horizon)[:, None] + jnp.arange(n_step)[None, :]  # (H, n): t + j
    ended = jnp.maximum(terminated, truncated)
    alive = _alive_before(ended, horizon, n_step)  # (H, n, B)
    disc = jnp.power(gamma, jnp.arange(1, n_step + 1, dtype=jnp.float32))[None, :, None]
    # k-step return for k = j + 1: rewards up to r_{t+j}, plus every time-out bootstrap up to
    # there, plus gamma^k V(o_{t+k}) if the episode runs on through step t + j.
    rewards = jnp.cumsum(disc / gamma * alive * reward[idx], axis=1)
    timeouts = jnp.cumsum(disc * alive * truncated[idx] * values[idx], axis=1)
    runs_on = disc * alive * (1.0 - ended[idx]) * values[idx]
    k_step = rewards + timeouts + runs_on  # (H, n, B)
    w = lambda_weights(n_step, lam)[None, :, None]
    return jax.lax.stop_gradient(jnp.sum(w * k_step, axis=1))


def actor_loss(log_prob: jax.Array, q: jax.Array, scale: jax.Array, entropy_coef: float,
               rho: float, mask: jax.Array | None = None) -> jax.Array:
    """HASAC actor loss ``sum_t rho^t mean_B[alpha log π(â_t|z_t,e_t) - Q̄(z_t,â_t,e_t)/scale] / L``
    (paper Eq. 5 with SPEC's sign convention; TD-MPC2's ``update_pi``).

    log_prob: (L, B) log-densities of the reparameterised actions (gradient to the actor).
    q: (L, B) mean of 2 random online heads at the actor's actions (critic params detached).
    scale: () running Q scale (detached here). mask: (L, B) live steps or None.
    Returns a scalar.
    """
    per_sample = entropy_coef * log_prob - q / jax.lax.stop_gradient(scale)
    return _discounted_mean(per_sample, rho, mask)


def update_q_scale(scale: jax.Array, q: jax.Array, tau: float) -> jax.Array:
    """TD-MPC2's RunningScale: EMA (rate ``tau``) of the 5-95 percentile range of ``q``,
    floored at 1 so small values are never amplified. scale: (), q: (B,) -> ()."""
    lo, hi = jnp.percentile(jax.lax.stop_gradient(q), jnp.array([5.0, 95.0]))
    return scale + tau * (jnp.maximum(hi - lo, 1.0) - scale)
