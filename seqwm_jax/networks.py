"""TD-MPC2 layers in Flax linen: ``Linear -> (Dropout) -> LayerNorm -> Mish``.

Linen is used throughout (see docs/DECISIONS.md): parameters are plain pytrees, so one agent's
modules are initialised once and ``jax.vmap``-ed over agent keys to get parameters stacked on a
leading agent axis, which ``lax.scan`` over the agent sequence indexes directly.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from seqwm_jax.math import mish_rational, simnorm


def padding(width: int, multiple: int) -> int:
    """Zero features that round ``width`` up to a multiple of ``multiple``."""
    return -width % multiple


def zero_pad(x: jax.Array, pad: int, axis: int = -1) -> jax.Array:
    """``x`` with ``pad`` zeros appended along ``axis`` (``x`` itself when ``pad`` is 0)."""
    if not pad:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, pad)
    return jnp.pad(x, widths)


def pad_features(x: jax.Array, multiple: int) -> jax.Array:
    """``x`` with zero features appended up to a multiple of ``multiple``: ``(..., F) ->
    (..., F + padding(F, multiple))``."""
    return zero_pad(x, padding(x.shape[-1], multiple))


def cast(x: jax.Array, dtype: Any) -> jax.Array:
    """``x`` in ``dtype`` (``x`` itself when ``dtype`` is None: the layer's default)."""
    return x if dtype is None else x.astype(dtype)


def hidden_weights_in(dtype: Any, tree: dict) -> dict:
    """``tree`` with every ``NormedLinear``'s ``Dense_0`` kernel and bias in ``dtype`` (``tree``
    itself when None), other leaves (LayerNorms, plain output ``Dense`` layers) as they are.

    The same function: a NormedLinear's Dense casts them to its ``dtype`` anyway. Done once by
    a caller that runs the layers inside a loop, the loop carries the cast weights instead of
    converting them every trip: XLA left those converts inside the MPPI loop, and for the drawn
    critic heads, whose weights are per team, they moved 78 of the 768 GB of a 1,024-team
    planning step with bf16 activations (H200 HLO, docs/PERFORMANCE.md)."""
    if dtype is None:
        return tree

    def leaf(path, x):
        names = [getattr(k, "key", None) for k in path]
        hidden = any(isinstance(n, str) and n.startswith("NormedLinear_") for n in names)
        return x.astype(dtype) if hidden and "Dense_0" in names else x

    return jax.tree_util.tree_map_with_path(leaf, tree)


def zero_padded_init(init: Callable, pad: int) -> Callable:
    """A kernel initialiser: ``init`` on the first ``in - pad`` rows of an ``(in, out)`` kernel
    (the values it would draw without padding), zeros on the last ``pad`` rows. The padded
    input features are zeros, so those rows get zero gradients and stay zero."""
    if not pad:
        return init

    def padded(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
        return zero_pad(init(key, (shape[0] - pad, *shape[1:]), dtype), pad, axis=0)

    return padded


class TwoPassLayerNorm(nn.Module):
    """LayerNorm as ``(x − μ) · rsqrt(mean((x − μ)²) + ε) · scale + bias`` over the last axis:
    the function and parameters (``scale``, ``bias``) of ``nn.LayerNorm()``, whose variance is
    ``E[x²] − E[x]²``. Centred first and scaled last, it is two chained reductions whose
    means each have one user, the pattern XLA's GPU normalisation rewriter fuses
    (docs/PERFORMANCE.md); flax's form compiles to three kernels per LayerNorm there.
    Statistics in float32 whatever ``x``'s dtype; the output in ``dtype`` (None: float32),
    as ``nn.LayerNorm(dtype=...)``."""

    epsilon: float = 1e-6
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        bias = self.param("bias", nn.initializers.zeros, (x.shape[-1],))
        x = x.astype(jnp.float32)
        centred = x - jnp.mean(x, axis=-1, keepdims=True)
        variance = jnp.mean(jnp.square(centred), axis=-1, keepdims=True)
        return cast(centred * jax.lax.rsqrt(variance + self.epsilon) * scale + bias, self.dtype)


def layer_norm(form: str, dtype: Any = None) -> nn.Module:
    """A LayerNorm of ``WorldModelConfig.layer_norm``'s form writing ``dtype`` (None: float32
    for float32 inputs), named as flax names its own (``LayerNorm_0`` in a compact module with
    one), so both forms have one parameter tree."""
    if form == "two_pass":
        return TwoPassLayerNorm(dtype=dtype, name="LayerNorm_0")
    return nn.LayerNorm(dtype=dtype)


Inputs = jax.Array | tuple[jax.Array, ...]
"""A network's input: one array, or its parts (e.g. ``(z, a, e)``) for :class:`SplitDense`."""


class SplitDense(nn.Module):
    """``nn.Dense`` over the concatenation of ``parts`` (the same kernel, bias and initial
    values), computed as the bias plus each part times its rows of the kernel. The same
    function, but backpropagation forms an input gradient only for the parts that carry one
    (a concatenation's is the full width, most of it then dropped), and a part shared by
    every sample (no batch axes) is multiplied once and broadcast. ``pad_rows``: trailing
    kernel rows no part meets (the padding of the concatenated form); ``dtype``: of the
    computation, as ``nn.Dense``'s (None: the inputs')."""

    features: int
    kernel_init: Callable = nn.initializers.lecun_normal()
    pad_rows: int = 0
    dtype: Any = None

    @nn.compact
    def __call__(self, parts: tuple[jax.Array, ...]) -> jax.Array:
        widths = [part.shape[-1] for part in parts]
        kernel = self.param("kernel", self.kernel_init,
                            (sum(widths) + self.pad_rows, self.features))
        out = cast(self.param("bias", nn.initializers.zeros, (self.features,)), self.dtype)
        start = 0
        for part, width in zip(parts, widths, strict=True):
            if width:
                out = out + cast(part, self.dtype) @ cast(kernel[start: start + width],
                                                          self.dtype)
            start += width
        return out


def dense(features: int, kernel_init: Callable, pad_rows: int, x: Inputs,
          dtype: Any = None) -> jax.Array:
    """A first (or any) layer's affine map of ``x``: :class:`SplitDense` for parts, else
    ``nn.Dense``; both named ``Dense_0``, the same parameters either way. ``dtype``: of the
    matmul and its output (None: promoted from the input's and the float32 kernel's)."""
    init = zero_padded_init(kernel_init, pad_rows)
    if isinstance(x, tuple):
        return SplitDense(features, init, pad_rows, dtype, name="Dense_0")(x)
    return nn.Dense(features, kernel_init=init, dtype=dtype)(x)


_MISH = {"mish": jax.nn.mish, "mish_rational": mish_rational}


def activate(x: jax.Array, activation: str, simnorm_dim: int = 8) -> jax.Array:
    """A layer's activation: 'mish' (``jax.nn.mish``), 'mish_rational' (the same function with
    one exponential, :func:`~seqwm_jax.math.mish_rational`), or 'simnorm' over groups of
    ``simnorm_dim``."""
    if activation == "simnorm":
        return simnorm(x, simnorm_dim)
    if activation not in _MISH:
        raise ValueError(f"unknown activation {activation!r}; expected one of "
                         f"{sorted(_MISH) + ['simnorm']}")
    return _MISH[activation](x)


class NormedLinear(nn.Module):
    """Dense -> optional dropout -> LayerNorm -> activation (:func:`activate`).
    ``pad_rows``: trailing input features that are zero padding (:func:`zero_padded_init`);
    ``norm``: the LayerNorm's form (:func:`layer_norm`); ``dtype``: of the matmul and the
    activations it writes (``WorldModelConfig.activation_dtype``; None: float32). A SimNorm
    layer (a network's latent output) normalises and writes float32 whatever ``dtype``."""

    features: int
    activation: str = "mish"
    dropout: float = 0.0
    simnorm_dim: int = 8
    pad_rows: int = 0
    norm: str = "fast"
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Inputs, train: bool = False) -> jax.Array:
        x = dense(self.features, nn.initializers.lecun_normal(), self.pad_rows, x, self.dtype)
        if self.dropout > 0.0:
            x = nn.Dropout(self.dropout, deterministic=not train)(x)
        latent = self.activation == "simnorm"
        x = layer_norm(self.norm, None if latent else self.dtype)(x)
        return activate(x, self.activation, self.simnorm_dim)


class MLP(nn.Module):
    """Hidden ``NormedLinear`` layers, then an output layer.

    ``out_activation='simnorm'`` makes the output a SimNorm-ed latent (encoder, dynamics);
    ``None`` gives a plain linear head, zero-initialised when ``zero_out`` (reward and Q heads
    start at 0, as in TD-MPC2). ``dropout`` applies to the first hidden layer only.
    ``input_multiple`` zero-pads the input features to a multiple of it, so that the first
    layer's matmuls have aligned widths (a GPU float32 GEMM with a width that is not a multiple
    of 4 runs unvectorised kernels; docs/PERFORMANCE.md); the padded rows of the first kernel
    are zeros, so the function and the other rows' initial values are those of 1 (no padding).
    ``norm``: every LayerNorm's form (:func:`layer_norm`); ``activation``: the hidden layers'
    (:func:`activate`: 'mish' or 'mish_rational'). The input may be a tuple of parts
    (:class:`SplitDense` for the first layer; the same parameters as their concatenation).
    ``dtype``: of the hidden layers' matmuls and activations (:class:`NormedLinear`); the
    output is float32 either way (a plain head promotes its input to its float32 kernel's
    dtype).
    """

    hidden: Sequence[int]
    out: int
    out_activation: str | None = None
    dropout: float = 0.0
    simnorm_dim: int = 8
    zero_out: bool = False
    input_multiple: int = 1
    norm: str = "fast"
    dtype: Any = None
    activation: str = "mish"

    @nn.compact
    def __call__(self, x: Inputs, train: bool = False) -> jax.Array:
        if isinstance(x, tuple):  # parts: the kernel keeps the padded rows, no input is padded
            pad = padding(sum(part.shape[-1] for part in x), self.input_multiple)
        else:
            pad = padding(x.shape[-1], self.input_multiple)
            x = pad_features(x, self.input_multiple)
        for i, width in enumerate(self.hidden):
            x = NormedLinear(width, self.activation, dropout=self.dropout if i == 0 else 0.0,
                             pad_rows=pad if i == 0 else 0, norm=self.norm,
                             dtype=self.dtype)(x, train)
        pad = 0 if self.hidden else pad
        if self.out_activation is not None:
            return NormedLinear(self.out, self.out_activation, simnorm_dim=self.simnorm_dim,
                                pad_rows=pad, norm=self.norm, dtype=self.dtype)(x)
        init = nn.initializers.zeros if self.zero_out else nn.initializers.lecun_normal()
        return dense(self.out, init, pad, x)


class Ensemble(nn.Module):
    """``num`` independent copies of an MLP evaluated on the same input: ``(num, ..., out)``."""

    num: int
    hidden: Sequence[int]
    out: int
    dropout: float = 0.0
    zero_out: bool = True
    input_multiple: int = 1
    norm: str = "fast"
    dtype: Any = None
    activation: str = "mish"

    @nn.compact
    def __call__(self, x: Inputs, train: bool = False) -> jax.Array:
        stacked = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True, "dropout": True},
            in_axes=None,
            axis_size=self.num,
        )
        return stacked(self.hidden, self.out, dropout=self.dropout, zero_out=self.zero_out,
                       input_multiple=self.input_multiple, norm=self.norm,
                       dtype=self.dtype, activation=self.activation)(x, train)


def concat(*xs: jax.Array) -> jax.Array:
    """Concatenates features, broadcasting leading batch dims (e.g. a shared message)."""
    batch = jnp.broadcast_shapes(*(x.shape[:-1] for x in xs))
    return jnp.concatenate([jnp.broadcast_to(x, (*batch, x.shape[-1])) for x in xs], axis=-1)


# ------------------------------------------------------------ stacked networks (inference)
# Networks that read the same input through hidden layers of the same widths (an agent's
# dynamics and reward heads, the critic's heads) can run as one: the first layer as one matmul
# against their kernels side by side, every further hidden layer as one batched matmul, each
# LayerNorm + Mish once over all of them. Only their output layers differ. The planner's
# per-sample steps launch fewer GPU kernels so (WorldModelConfig.stack_planner_networks).


def members(tree: dict) -> dict:
    """An MLP's (or Ensemble's) param tree with a leading member axis: an Ensemble's
    ``(num, ...)`` leaves as they are, a single MLP's with an axis of 1."""
    if "VmapMLP_0" in tree:
        return tree["VmapMLP_0"]
    return jax.tree.map(lambda x: x[None], tree)


def hidden_names(tree: dict) -> list[str]:
    """The names of an MLP tree's ``NormedLinear`` layers in order (for a network with a
    plain ``Dense`` output, its hidden layers)."""
    names = [k for k in tree if k.startswith("NormedLinear_")]
    return sorted(names, key=lambda k: int(k.rsplit("_", 1)[1]))


def side_by_side(kernel: jax.Array) -> jax.Array:
    """Members' first kernels ``(M, in, w)`` as one ``(in, M·w)`` matmul operand."""
    m, d_in, w = kernel.shape
    return jnp.moveaxis(kernel, 0, 1).reshape(d_in, m * w)


def rank_update(u: jax.Array, rows: jax.Array) -> jax.Array:
    """``u (..., A) @ rows (A, F)`` as A broadcast multiply-adds in float32: ``-> (..., F)``.

    Unrolled over the A columns on purpose: a dot this thin is a GPU kernel of its own that
    writes all of ``(..., F)``, where multiply-adds fuse into the kernel that consumes them."""
    u, rows = u.astype(jnp.float32), rows.astype(jnp.float32)
    out = u[..., :1] * rows[0]
    for i in range(1, u.shape[-1]):
        out = out + u[..., i: i + 1] * rows[i]
    return out


def stacked_hidden(layers: Sequence[dict], first_kernel: jax.Array | None,
                   first_bias: jax.Array, x: jax.Array | None, norm: str, dtype: Any = None,
                   activation: str = "mish",
                   side: tuple[jax.Array, jax.Array] | None = None) -> jax.Array:
    """The hidden layers of M networks that read the same ``x (..., in)``: ``-> (M, ..., w)``.

    ``layers``: each hidden ``NormedLinear``'s params stacked on (M, ...), in order (the
    first's ``Dense_0`` is ignored, and so is its dropout: inference); ``first_kernel (in, M·w)``
    (:func:`side_by_side`) and ``first_bias (M, w)`` replace it, so a caller may fold shared
    inputs into the bias. ``side = (u (..., A), rows (A, M·w))`` adds a few more input columns
    by :func:`rank_update` instead of through the matmul (``x`` and ``first_kernel`` may then
    be None: no matmul). The same function as each network's own hidden layers (``dtype`` and
    ``activation`` as theirs, :class:`NormedLinear`)."""
    m, w = first_bias.shape
    batch = (x if x is not None else side[0]).shape[:-1]
    h = 0.0 if x is None else cast(x, dtype) @ cast(first_kernel, dtype)
    if side is not None:
        h = cast(rank_update(*side) + h, dtype)   # float32 sums, in the layer's dtype
    h = jnp.moveaxis(h.reshape(*batch, m, w) + cast(first_bias, dtype), -2, 0)

    def normalise(params, h):
        return activate(layer_norm(norm, dtype).apply({"params": params}, h), activation)

    h = jax.vmap(normalise)(layers[0]["LayerNorm_0"], h)
    layer = NormedLinear(w, activation, norm=norm, dtype=dtype)
    for params in layers[1:]:
        h = jax.vmap(lambda params, h: layer.apply({"params": params}, h))(params, h)
    return h


def member_dense(dense_params: dict, h: jax.Array) -> jax.Array:
    """Each member's own output ``Dense`` (kernel ``(M, w, out)``, bias ``(M, out)``) on its
    hidden features ``h (M, ..., w)``: ``-> (M, ..., out)``."""
    kernel, bias = dense_params["kernel"], dense_params["bias"]
    out = jnp.einsum("m...w,mwo->m...o", h, kernel)
    return out + bias.reshape(bias.shape[0], *(1,) * (h.ndim - 2), bias.shape[-1])
