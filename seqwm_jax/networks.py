"""TD-MPC2 layers in Flax linen: ``Linear -> (Dropout) -> LayerNorm -> Mish``.

Linen is used throughout (see docs/DECISIONS.md): parameters are plain pytrees, so one agent's
modules are initialised once and ``jax.vmap``-ed over agent keys to get parameters stacked on a
leading agent axis, which ``lax.scan`` over the agent sequence indexes directly.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from seqwm_jax.math import simnorm


class NormedLinear(nn.Module):
    """Dense -> optional dropout -> LayerNorm -> activation ('mish' or 'simnorm')."""

    features: int
    activation: str = "mish"
    dropout: float = 0.0
    simnorm_dim: int = 8

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = nn.Dense(self.features)(x)
        if self.dropout > 0.0:
            x = nn.Dropout(self.dropout, deterministic=not train)(x)
        x = nn.LayerNorm()(x)
        if self.activation == "simnorm":
            return simnorm(x, self.simnorm_dim)
        return jax.nn.mish(x)


class MLP(nn.Module):
    """Hidden ``NormedLinear`` layers, then an output layer.

    ``out_activation='simnorm'`` makes the output a SimNorm-ed latent (encoder, dynamics);
    ``None`` gives a plain linear head, zero-initialised when ``zero_out`` (reward and Q heads
    start at 0, as in TD-MPC2). ``dropout`` applies to the first hidden layer only.
    """

    hidden: Sequence[int]
    out: int
    out_activation: str | None = None
    dropout: float = 0.0
    simnorm_dim: int = 8
    zero_out: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        for i, width in enumerate(self.hidden):
            x = NormedLinear(width, dropout=self.dropout if i == 0 else 0.0)(x, train)
        if self.out_activation is not None:
            return NormedLinear(self.out, self.out_activation, simnorm_dim=self.simnorm_dim)(x)
        init = nn.initializers.zeros if self.zero_out else nn.initializers.lecun_normal()
        return nn.Dense(self.out, kernel_init=init)(x)


class Ensemble(nn.Module):
    """``num`` independent copies of an MLP evaluated on the same input: ``(num, ..., out)``."""

    num: int
    hidden: Sequence[int]
    out: int
    dropout: float = 0.0
    zero_out: bool = True

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        stacked = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True, "dropout": True},
            in_axes=None,
            axis_size=self.num,
        )
        return stacked(self.hidden, self.out, dropout=self.dropout, zero_out=self.zero_out)(
            x, train)


def concat(*xs: jax.Array) -> jax.Array:
    """Concatenates features, broadcasting leading batch dims (e.g. a shared message)."""
    batch = jnp.broadcast_shapes(*(x.shape[:-1] for x in xs))
    return jnp.concatenate([jnp.broadcast_to(x, (*batch, x.shape[-1])) for x in xs], axis=-1)
