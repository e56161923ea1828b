"""Pure math helpers (TD-MPC2 style): explicit arguments, never a config object.

Shapes use ``...`` for any leading batch dimensions.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def symlog(x: jax.Array) -> jax.Array:
    """sign(x) * log(1 + |x|), elementwise."""
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x: jax.Array) -> jax.Array:
    """Inverse of :func:`symlog`: sign(x) * (exp(|x|) - 1)."""
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def bin_centers(num_bins: int, vmin: float, vmax: float) -> jax.Array:
    """The ``num_bins`` equally spaced support points in symlog space, ``(num_bins,)``."""
    return jnp.linspace(vmin, vmax, num_bins)


def two_hot(x: jax.Array, num_bins: int, vmin: float, vmax: float) -> jax.Array:
    """Two-hot encoding of ``symlog(x)`` over the support: ``(...,) -> (..., num_bins)``.

    The mass is split between the two neighbouring bins so that the expectation over the
    bin centres recovers ``symlog(x)`` exactly (values outside the support are clipped).
    """
    y = jnp.clip(symlog(x), vmin, vmax)
    width = (vmax - vmin) / (num_bins - 1)
    pos = (y - vmin) / width
    lower = jnp.clip(jnp.floor(pos), 0, num_bins - 2)
    upper_weight = pos - lower
    lower_i = lower.astype(jnp.int32)
    return (jax.nn.one_hot(lower_i, num_bins) * (1.0 - upper_weight)[..., None]
            + jax.nn.one_hot(lower_i + 1, num_bins) * upper_weight[..., None])


def two_hot_inv(logits: jax.Array, num_bins: int, vmin: float, vmax: float) -> jax.Array:
    """Expected value of a discrete regression head: ``(..., num_bins) -> (...,)``.

    Softmax over bins, expectation over the symlog-space centres, then ``symexp``.
    """
    probs = jax.nn.softmax(logits, axis=-1)
    return symexp(jnp.sum(probs * bin_centers(num_bins, vmin, vmax), axis=-1))


def log_mean_probs(logits: jax.Array, axis: int = 0) -> jax.Array:
    """Logits of the equal mixture of the categoricals ``softmax(logits)`` along ``axis``:
    ``log mean_k softmax(logits_k)``, the axis removed."""
    log_p = jax.nn.log_softmax(logits, axis=-1)
    return jax.nn.logsumexp(log_p, axis=axis) - jnp.log(logits.shape[axis])


def two_hot_linear(x: jax.Array, num_bins: int, vmin: float, vmax: float) -> jax.Array:
    """Two-hot encoding of ``x`` itself over the support's values ``symexp(bin_centers)``:
    ``(...,) -> (..., num_bins)``.

    The same symlog-spaced support as :func:`two_hot`, but the mass is split linearly in
    ``x``, so that the expectation over the support values recovers ``x`` (clipped to the
    support). Being linear in ``x``, the average encoding of many targets decodes to their
    mean, where :func:`two_hot` decodes to ``symexp(mean symlog)`` (a Jensen gap: above
    the mean of negative targets, below that of positive ones).
    """
    values = symexp(bin_centers(num_bins, vmin, vmax))
    x = jnp.clip(x, values[0], values[-1])
    width = (vmax - vmin) / (num_bins - 1)
    lower = jnp.clip(jnp.floor((symlog(x) - vmin) / width), 0, num_bins - 2).astype(jnp.int32)
    lo, hi = values[lower], values[lower + 1]
    upper_weight = jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return (jax.nn.one_hot(lower, num_bins) * (1.0 - upper_weight)[..., None]
            + jax.nn.one_hot(lower + 1, num_bins) * upper_weight[..., None])


def two_hot_linear_inv(logits: jax.Array, num_bins: int, vmin: float,
                       vmax: float) -> jax.Array:
    """Expected value under :func:`two_hot_linear`: ``(..., num_bins) -> (...,)``, the
    softmax's expectation over the support values ``symexp(bin_centers)``."""
    probs = jax.nn.softmax(logits, axis=-1)
    return jnp.sum(probs * symexp(bin_centers(num_bins, vmin, vmax)), axis=-1)


def soft_ce(logits: jax.Array, target: jax.Array, num_bins: int, vmin: float,
            vmax: float, linear: bool = False) -> jax.Array:
    """Cross-entropy between ``logits`` (..., num_bins) and the two-hot of ``target`` (...,):
    :func:`two_hot`, or with ``linear`` :func:`two_hot_linear`."""
    encode = two_hot_linear if linear else two_hot
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.sum(encode(target, num_bins, vmin, vmax) * log_probs, axis=-1)


def simnorm(x: jax.Array, group_size: int) -> jax.Array:
    """Simplicial normalisation: softmax within consecutive groups of ``group_size`` features."""
    shape = x.shape
    x = x.reshape(*shape[:-1], shape[-1] // group_size, group_size)
    return jax.nn.softmax(x, axis=-1).reshape(shape)


def mish_rational(x: jax.Array) -> jax.Array:
    """Mish, ``x · tanh(softplus(x))``, as ``x · n / (n + 2)`` with ``n = eˣ (eˣ + 2)``, since
    ``tanh(log(1 + e)) = ((1 + e)² − 1) / ((1 + e)² + 1)``: one exponential and a division per
    element where ``jax.nn.mish`` takes an exponential, a log1p and a tanh (float32 results
    within ~5e-7 relative). The ratio reads ``x`` clipped at 20, where it is 1 in float32, so
    ``n`` and the gradient stay finite. Computed in float32 at least, returned in ``x``'s
    dtype; elementwise."""
    wide = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    e = jnp.exp(jnp.minimum(wide, 20.0))
    n = e * (e + 2.0)
    return (wide * (n / (n + 2.0))).astype(x.dtype)


def two_distinct_heads(key: jax.Array, num_heads: int) -> jax.Array:
    """Two distinct ensemble members drawn uniformly (TD-MPC2's critic pair): ``(2,)`` int.

    first ~ U{0..Q-1}, second = first + U{1..Q-1} mod Q: the distribution of
    ``choice(Q, 2, replace=False)`` without its sort-based shuffle.
    """
    k1, k2 = jax.random.split(key)
    first = jax.random.randint(k1, (), 0, num_heads)
    return jnp.stack([first, (first + jax.random.randint(k2, (), 1, num_heads)) % num_heads])


def gaussian_log_prob(eps: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of ``mu + eps * exp(log_std)`` under N(mu, std^2), summed over the last axis."""
    residual = -0.5 * jnp.square(eps) - log_std
    return jnp.sum(residual, axis=-1) - 0.5 * math.log(2 * math.pi) * eps.shape[-1]


def tanh_squash(mu: jax.Array, action: jax.Array,
                log_prob: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Squashes a Gaussian sample into [-1, 1] and applies the tanh change of variables."""
    mu, action = jnp.tanh(mu), jnp.tanh(action)
    log_prob = log_prob - jnp.sum(jnp.log(jax.nn.relu(1.0 - jnp.square(action)) + 1e-6), axis=-1)
    return mu, action, log_prob


def butterworth_beta(cutoff_ratio: float) -> float:
    """Pole of the first-order Butterworth low-pass after the bilinear transform (App. A.2, Eq. 10).

    ``beta = (1 - tan(pi f_c/f_s)) / (1 + tan(pi f_c/f_s))``.
    """
    t = math.tan(math.pi * cutoff_ratio)
    return (1.0 - t) / (1.0 + t)


def lowpass_filter(x: jax.Array, beta: float, axis: int = 0) -> jax.Array:
    """First-order Butterworth low-pass along ``axis`` (App. A.2, Eq. 10).

    ``y[h] = (1 - beta)/2 * (x[h] + x[h-1]) + beta * y[h-1]``: the bilinear transform of
    ``H(s) = 2 pi f_c / (s + 2 pi f_c)``. The paper prints ``- beta y[h-1]``; with its beta that
    has DC gain (1 - beta)/(1 + beta), not 1, so the sign is a typo (docs/DECISIONS.md).
    A zero initial state would shrink the first sample; the filter instead starts at rest on
    the first sample (``x[-1] = y[-1] = x[0]``), so a constant input passes with gain 1.
    """
    x = jnp.moveaxis(x, axis, 0)
    c = 0.5 * (1.0 - beta)

    def step(carry, x_h):
        x_prev, y_prev = carry
        y = c * (x_h + x_prev) + beta * y_prev
        return (x_h, y), y

    _, y = jax.lax.scan(step, (x[0], x[0]), x)
    return jnp.moveaxis(y, 0, axis)
