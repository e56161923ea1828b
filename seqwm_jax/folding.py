"""One agent's world model bound to its observation and message, as MPPI consumes it.

:func:`agent_model` returns an :class:`AgentModel`: the latent ``z_0``, a per-horizon-step
context, and the few functions the planner calls per sample (a model step with its reward,
the actor, the terminal Q). For a :class:`~seqwm_jax.world_model.WorldModel` it is
:func:`folded_model`: the message ``e_h`` (and at ``h = 0`` the latent ``z_0``) is the same
for every sample, so its contribution to each network's first layer is computed once per
control step and folded into that layer's bias ("shared-input folding"); the per-sample
matmuls then see only ``(z, a)`` (``a`` alone at ``h = 0``), only the two sampled Q heads run,
and with ``WorldModelConfig.stack_planner_networks`` networks that read the same input run as
one stacked network. Any other object with WorldModel's public methods is planned
through those methods (:func:`generic_model`, also the reference the fast path is tested
against).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from seqwm_jax import math as sm
from seqwm_jax.networks import (
    NormedLinear,
    cast,
    concat,
    hidden_names,
    hidden_weights_in,
    member_dense,
    members,
    pad_features,
    padding,
    side_by_side,
    stacked_hidden,
    zero_pad,
)
from seqwm_jax.world_model import Params, WorldModel

_EMPTY = np.zeros((0,), np.float32)  # a zero-width network input (a folded-away operand)


class AgentModel(NamedTuple):
    """One agent's model with its message trajectory bound (what MPPI needs).

    z0:         (d_z,)  E^i(o^i).
    ctx:        pytree with leading axis H+1: whatever encodes e^i_h for step h.
    first_step: a (N, A) -> (ẑ_1 (N, d_z), r̂_0 (N,)) from z0 at h = 0.
    step:       (ctx_h, z (N, d_z), a (N, A)) -> (ẑ' (N, d_z), r̂ (N,)).
    pi:         (ctx_h, z (N, d_z), key) -> (sampled action (N, A), mean action (N, A)).
    q:          (z (N, d_z), a (N, A)) -> Q̂ (2, N) at h = H from two random critic heads,
                chosen once per agent and control step (the planner's
                ``optimistic_value`` combines them).
    """

    z0: jax.Array
    ctx: Any
    first_step: Any
    step: Any
    pi: Any
    q: Any


def generic_model(wm: Any, p: Params, obs: jax.Array, e: jax.Array,
                  key: jax.Array, pessimism: float = 0.0) -> AgentModel:
    """Through the public WorldModel methods with the full message input (any compatible
    object; also the reference the folded model is tested against). ``e``: (H+1, msg);
    ``pessimism``: as ``PlannerConfig.reward_pessimism`` (``WorldModel.reward_value``).

    With a ``Q`` method (all heads) ``q`` returns the two heads ``sm.two_distinct_heads`` draws,
    the same as the folded model; otherwise ``q_value(key)`` twice.
    """
    z0 = wm.encode(p, obs)

    def step(e_h, z, a):
        if pessimism == 0.0:  # the paper's objective, for any object with a reward head
            return wm.next(p, z, a, e_h), wm.to_scalar(wm.reward(p, z, a, e_h))
        return wm.next(p, z, a, e_h), wm.reward_value(p, z, a, e_h, pessimism)

    def pi(e_h, z, k):
        a, info = wm.pi(p, z, e_h, k)
        return a, info["mean"]

    if hasattr(wm, "Q"):
        heads = sm.two_distinct_heads(key, wm.cfg.num_q)

        def q(z, a):
            return wm.to_scalar(wm.Q(p["critic"], z, a, e[-1])[heads])
    else:  # a single value: the two "heads" agree
        def q(z, a):
            v = wm.q_value(p["critic"], z, a, e[-1], key, reduce="avg")
            return jnp.stack([v, v])

    return AgentModel(z0, e, lambda a: step(e[0], z0, a), step, pi, q)


def _first_dense(tree: Params) -> tuple[tuple[str, ...], dict]:
    """Path and leaves of the first Dense layer of a networks.MLP (or Ensemble) param tree."""
    path = ("VmapMLP_0",) if "VmapMLP_0" in tree else ()
    path = (*path, "NormedLinear_0", "Dense_0")
    node = tree
    for k in path:
        node = node[k]
    return path, node


def _kernel_rows(kernel: jax.Array, lo: int, hi: int, multiple: int) -> jax.Array:
    """Rows ``lo:hi`` of a first-layer kernel ``(..., in, out)``, with the zero rows that
    networks.MLP's ``input_multiple`` padding of an input ``hi - lo`` wide meets."""
    return zero_pad(kernel[..., lo:hi, :], padding(hi - lo, multiple), axis=-2)


def _replace_first_dense(tree: Params, path: tuple[str, ...], kernel: jax.Array,
                         bias: jax.Array) -> Params:
    if not path:
        return {"kernel": kernel, "bias": bias}
    return {**tree, path[0]: _replace_first_dense(tree[path[0]], path[1:], kernel, bias)}


class _FoldedLayer(NamedTuple):
    """A network's first layer ``[z, a, e] W + b`` with the sample-independent inputs folded
    into its bias; leaves keep an ensemble's leading head axis (the ``...``)."""

    path: tuple[str, ...]  # of its Dense in the param tree (:func:`_first_dense`)
    bias: jax.Array        # (H+1, ..., w): e_h W_e + b
    bias0: jax.Array       # (..., w): at h = 0, plus z_0 W_z
    rows_za: jax.Array     # (..., za_pad, w): the rows a sample's [z, a] meets
    rows_a: jax.Array      # (..., a_pad, w): the rows a sample's a meets at h = 0


def _fold_first_layer(tree: Params, e: jax.Array, z0: jax.Array, d_z: int, a_dim: int,
                      multiple: int) -> _FoldedLayer:
    """Folds ``e (H+1, msg)`` and ``z0 (d_z,)`` into the first layer of a dynamics, reward or
    critic tree (rows ``[z | a | e]``); the per-sample rows are zero-padded as the networks
    pad their inputs (``input_pad_multiple``)."""
    path, d = _first_dense(tree)
    kernel, za = d["kernel"], d_z + a_dim
    bias = jnp.einsum("hm,...mo->h...o", e, kernel[..., za: za + e.shape[-1], :]) + d["bias"]
    bias0 = bias[0] + jnp.einsum("d,...do->...o", z0, kernel[..., :d_z, :])
    return _FoldedLayer(path, bias, bias0, _kernel_rows(kernel, 0, za, multiple),
                        _kernel_rows(kernel, d_z, za, multiple))


def folded_model(wm: WorldModel, p: Params, obs: jax.Array, e: jax.Array,
                 key: jax.Array, pessimism: float = 0.0) -> AgentModel:
    """WorldModel with the sample-independent inputs folded into first-layer biases.

    Every module's first layer is ``x W + b`` with ``x = [z, a, e]`` (actor: ``[z, e]``), so
    ``[z, a] W_za + (e W_e + b)``: ``e_h W_e`` is computed once per horizon step instead of
    once per sample and iteration (the message is ``n (d_z + A + 1)`` wide, the largest part of
    the input). At ``h = 0`` ``z_0`` is shared too and folds likewise. Exactly the same
    function as :func:`generic_model`, up to float rounding (tested). With
    ``WorldModelConfig.stack_planner_networks`` the dynamics and reward heads run as one
    stacked network, and so do the two critic heads (:func:`_stacked_steps`). With bf16
    activations the weights the per-sample loops multiply by are cast here, once per agent
    and control step (``networks.hidden_weights_in``), the same function as casting them in
    every layer call.
    """
    wm = wm.inference  # planning needs no input gradients: concatenated first layers
    d_z, a_dim, m = wm.cfg.latent_dim, wm.spec.action_size, wm.cfg.input_pad_multiple
    z0 = wm.encode(p, obs)
    dyn = _fold_first_layer(p["dynamics"], e, z0, d_z, a_dim, m)
    rew = _fold_first_layer(p["reward"], e, z0, d_z, a_dim, m)
    if wm.cfg.stack_planner_networks:
        ctx, first_step, step = _stacked_steps(wm, p, dyn, rew, pessimism)
    else:
        ctx, first_step, step = _separate_steps(wm, p, dyn, rew, pessimism)

    act_path, act = _first_dense(p["actor"])
    ctx["actor"] = e @ act["kernel"][d_z: d_z + e.shape[-1]] + act["bias"]  # (H+1, mlp)
    act_z = cast(_kernel_rows(act["kernel"], 0, d_z, m), wm.activation_dtype)
    actor = hidden_weights_in(wm.activation_dtype, p["actor"])

    def pi(c, z, k):
        pa = {**p, "actor": _replace_first_dense(actor, act_path, act_z, c["actor"])}
        a, info = wm.pi(pa, z, _EMPTY, k)
        return a, info["mean"]

    # Terminal Q: two random heads (fixed for this agent and step), and only those two run.
    heads = sm.two_distinct_heads(key, wm.cfg.num_q)
    critic = jax.tree.map(lambda x: x[heads], p["critic"])
    crit = _fold_first_layer(critic, e[-1:], z0, d_z, a_dim, m)
    if wm.cfg.stack_planner_networks:
        q_logits = _stacked_critic(wm, critic, crit)
    else:
        critic = _replace_first_dense(critic, crit.path, crit.rows_za, crit.bias[0])
        critic = hidden_weights_in(wm.activation_dtype, critic)  # per team: cast once
        two_heads = wm._critic_pair  # noqa: SLF001 - the critic's Ensemble with 2 members

        def q_logits(z, a):
            return two_heads.apply({"params": critic}, concat(z, a))

    return AgentModel(z0, ctx, first_step, step, pi,
                      lambda z, a: wm.to_scalar(q_logits(z, a)))


def _separate_steps(wm: WorldModel, p: Params, dyn: _FoldedLayer, rew: _FoldedLayer,
                    pessimism: float) -> tuple[dict, Any, Any]:
    """``(ctx, first_step, step)`` through the dynamics and reward networks one by one
    (``WorldModel.next`` and ``WorldModel.reward_heads`` with the folded first layers)."""
    dtype = wm.activation_dtype
    cast_p = {name: hidden_weights_in(dtype, p[name]) for name in ("dynamics", "reward")}

    def with_first(name, folded, rows, bias):
        return {**p, name: _replace_first_dense(cast_p[name], folded.path, rows, bias)}

    def run(rows, b_dyn, b_rew, z, a):
        z_next = wm.next(with_first("dynamics", dyn, rows[0], b_dyn), z, a, _EMPTY)
        heads = wm.reward_heads(with_first("reward", rew, rows[1], b_rew), z, a, _EMPTY)
        return z_next, wm.score_reward_heads(heads, pessimism)

    za = (cast(dyn.rows_za, dtype), cast(rew.rows_za, dtype))
    a_only = (cast(dyn.rows_a, dtype), cast(rew.rows_a, dtype))
    return ({"dynamics": dyn.bias, "reward": rew.bias},
            lambda a: run(a_only, dyn.bias0, rew.bias0, _EMPTY, a),
            lambda c, z, a: run(za, c["dynamics"], c["reward"], z, a))


def _stacked_steps(wm: WorldModel, p: Params, dyn: _FoldedLayer, rew: _FoldedLayer,
                   pessimism: float) -> tuple[dict, Any, Any]:
    """``(ctx, first_step, step)`` with the dynamics and the reward heads as one stacked
    network of ``1 + num_reward_heads`` members (``networks.stacked_hidden``): one matmul per
    hidden layer for all of them. The same function as :func:`_separate_steps`; the stacked
    first kernels and biases are built once per agent and control step, outside the loops.
    With ``WorldModelConfig.fuse_action_rows`` the first layer matmuls ``z`` alone and adds
    ``a``'s rows by ``networks.rank_update`` (at ``h = 0``, no matmul at all), so no
    per-sample ``[z, a]`` is joined."""
    one_head = wm.cfg.num_reward_heads == 1
    norm, dtype = wm.cfg.layer_norm, wm.activation_dtype

    def stack(d, r, axis):  # the dynamics' leaf and the reward heads' on a member axis
        r = jnp.expand_dims(r, axis) if one_head else r
        return jnp.concatenate([jnp.expand_dims(d, axis), r], axis=axis)

    dyn_params = hidden_weights_in(dtype, p["dynamics"])   # cast once, outside the loops
    dyn_tree, rew_tree = members(dyn_params), members(hidden_weights_in(dtype, p["reward"]))
    names = hidden_names(rew_tree)

    def members_of(name, part=None):  # one layer (or its part) of every member, stacked
        d, r = dyn_tree[name], rew_tree[name]
        d, r = (d, r) if part is None else (d[part], r[part])
        return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), d, r)

    # The first layer's Dense is the side-by-side kernels below: only its LayerNorm stacks.
    layers = [{"LayerNorm_0": members_of(names[0], "LayerNorm_0")},
              *(members_of(n) for n in names[1:])]
    out = NormedLinear(wm.cfg.latent_dim, "simnorm", simnorm_dim=wm.cfg.simnorm_dim, norm=norm,
                       dtype=dtype)
    out_params = dyn_params[f"NormedLinear_{len(names)}"]
    bias0 = cast(stack(dyn.bias0, rew.bias0, 0), dtype)           # (M, w), outside the loops
    ctx = {"stacked": stack(dyn.bias, rew.bias, 1)}               # (H+1, M, w)

    def run(first, bias, *parts):
        kernel, inputs = first
        x, side = inputs(*parts)
        h = stacked_hidden(layers, kernel, bias, x, norm, dtype, wm.hidden_activation, side)
        z_next = out.apply({"params": out_params}, h[0])
        heads = member_dense(rew_tree["Dense_0"], h[1:])          # (R, N, bins)
        return z_next, wm.score_reward_heads(heads, pessimism)

    first_za = _sample_inputs(wm, stack(dyn.rows_za, rew.rows_za, 0), wm.cfg.latent_dim)
    first_a = _sample_inputs(wm, stack(dyn.rows_a, rew.rows_a, 0), 0)
    return (ctx, lambda a: run(first_a, bias0, a),
            lambda c, z, a: run(first_za, c["stacked"], z, a))


def _sample_inputs(wm: WorldModel, rows: jax.Array, d_lead: int) -> tuple[Any, Any]:
    """How a sample's ``(z, a)`` (``a`` alone where ``d_lead`` is 0) meets a stacked first
    layer whose per-sample rows ``rows (M, in, w)`` are ``d_lead`` latent rows, then the
    action's, zero-padded: ``(kernel (in, M·w) or None, inputs)``, ``inputs(*parts) -> (x,
    side)`` for ``networks.stacked_hidden``. With ``WorldModelConfig.fuse_action_rows`` (the
    default) the kernel holds the latent rows only and the action comes in as multiply-adds
    (``side``), so nothing is joined; without it the parts are joined and padded for one
    matmul."""
    dtype = wm.activation_dtype
    if wm.cfg.fuse_action_rows:
        rows_a = side_by_side(rows[..., d_lead: d_lead + wm.spec.action_size, :])
        kernel = cast(side_by_side(rows[..., :d_lead, :]), dtype) if d_lead else None
        return kernel, lambda *parts: (parts[0] if d_lead else None, (parts[-1], rows_a))
    multiple = wm.cfg.input_pad_multiple
    return (cast(side_by_side(rows), dtype),
            lambda *parts: (pad_features(concat(*parts), multiple), None))


def _stacked_critic(wm: WorldModel, critic: Params, crit: _FoldedLayer) -> Any:
    """The two drawn critic heads as one stacked network: ``(z, a) -> logits (2, N, bins)``,
    the same function as their Ensemble with the folded first layer."""
    # The drawn heads' weights are per team: cast once here, not in every MPPI iteration.
    dtype, norm, act = wm.activation_dtype, wm.cfg.layer_norm, wm.hidden_activation
    tree = hidden_weights_in(dtype, members(critic))
    layers = [tree[n] for n in hidden_names(tree)]
    bias = cast(crit.bias[0], dtype)
    kernel, inputs = _sample_inputs(wm, crit.rows_za, wm.cfg.latent_dim)

    def q_logits(z, a):
        x, side = inputs(z, a)
        h = stacked_hidden(layers, kernel, bias, x, norm, dtype, act, side)
        return member_dense(tree["Dense_0"], h)

    return q_logits


def agent_model(wm: Any, p: Params, obs: jax.Array, e: jax.Array,
                key: jax.Array, pessimism: float = 0.0) -> AgentModel:
    """Agent ``p``'s model for planning from ``obs (O,)`` with message inputs ``e (H+1, msg)``:
    :func:`folded_model` for a WorldModel, else :func:`generic_model`."""
    if isinstance(wm, WorldModel):
        return folded_model(wm, p, obs, e, key, pessimism)
    return generic_model(wm, p, obs, e, key, pessimism)
