"""Agent state, optimisers and the sequential update of SeqWM (paper §4.1, Eq. 3-5; SPEC §2.2).

One update step (:func:`update`, jitted, the world model and update config static):

1. draw the agent order (a random permutation per batch, ``UpdateConfig.random_order``);
2. ``lax.scan`` over the order; the carry holds the per-agent state (parameters raveled to one
   ``(n, P)`` matrix, see :class:`Layout`) and the message buffers (:class:`TeamMessages`).
   Agent ``k`` (the k-th in the order)
   - reads its messages: the slots its predecessors have written (``seq``), every other slot
     (``cen``) or none (``dec``), each slot dropped with ``comm_drop_prob``;
   - computes its TD targets with its current parameters, takes one optimizer step on the
     world-model loss (Eq. 3), then one on the actor loss (Eq. 5) with the updated critic,
     Polyak-averages its target critic and updates its running Q scale;
   - skips all of that (keeps its old parameters and optimizer states) if a loss or gradient
     is non-finite, and counts it;
   - recomputes its own predictions with its *new* parameters and writes them into its slot
     for the successors (HARL's sequential scheme: "predictions exploit the most up-to-date
     outputs").

What an agent broadcasts (slot ``j``, written by agent ``j``; see docs/DECISIONS.md):

- ``rollout`` messages, at the rollout steps ``t = 0..H-1`` of the world-model losses:
  ``(ẑ^j_{t+1}, a^j_t)`` -- j's own latent rollout on the data actions, ``ẑ^j_0 = E^j(o^j_0)``,
  ``ẑ^j_{t+1} = D^j(ẑ^j_t, a^j_t, e^j_t)``, exactly what the planner broadcasts for a plan.
- ``policy`` messages, at encoded latents ``z^j_t = E^j(o^j_t)`` for the times the TD target
  and the actor loss evaluate the policy: ``(D^j(z^j_t, â^j_t, ē^j_t), â^j_t)`` with
  ``â^j_t ~ π^j(z^j_t, ē^j_t)``, i.e. the message the predecessor would send if it acted with
  its actor at ``t``.
- ``cen`` mode carries *current* latents instead: ``(ẑ^j_t, a^j_t)`` and ``(z^j_t, â^j_t)``,
  from every other agent, whatever the order.

Everything read from the channel goes through :func:`seqwm_jax.message.as_input`, which applies
``stop_gradient``: no loss of agent ``i`` has a gradient w.r.t. agent ``j != i``'s parameters.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from seqwm_jax import losses, message
from seqwm_jax.config import Config, UpdateConfig, discount_from_episode_length
from seqwm_jax.message import Message
from seqwm_jax.types import Batch
from seqwm_jax.world_model import EnvSpec, Params, WorldModel, agent_params

__all__ = [
    "AgentState", "Batch", "TeamMessages", "Layout", "MODEL_KEYS", "make_agent",
    "init_agent_state", "jit_once", "make_optimizers", "update", "build_messages",
    "agent_losses", "visible_slots", "receive", "rollout", "team_rollout", "prediction_errors",
    "num_policy_times", "policy_observations", "discount", "batch_shapes", "check_batch",
    "flat_modules", "model_params",
]

MODEL_KEYS = ("encoder", "dynamics", "reward", "critic")
"""The world-model modules trained by Eq. 3 (one optimizer); the actor has its own."""


# --------------------------------------------------------------------------- state
@struct.dataclass
class AgentState:
    """Everything the sequential update changes; every per-agent leaf has a leading axis n.

    params:          team parameters ``{encoder, dynamics, reward, critic, actor}``, (n, ...).
    target_critic:   Polyak-averaged critic ensembles, (n, ...) like ``params["critic"]``.
    model_opt_state: per-agent optax state of the world-model optimizer, stacked (n, ...); it
                     acts on each module's parameters raveled into one vector
                     (:func:`flat_modules`), so its Adam moments are ``{module: (n, P_module)}``.
    actor_opt_state: per-agent optax state of the actor optimizer (raveled actor), (n, ...).
    q_scale:         (n,) float32 running Q scale (TD-MPC2 RunningScale), initially 1.
    step:            () int32 number of updates applied.
    skipped:         (n,) int32 per-agent count of updates skipped for non-finite values.
    """

    params: Params
    target_critic: Params
    model_opt_state: Any
    actor_opt_state: Any
    q_scale: jax.Array
    step: jax.Array
    skipped: jax.Array


def model_params(p: Params) -> Params:
    """The world-model part (everything but the actor) of one agent's (or the team's) params."""
    return {k: p[k] for k in MODEL_KEYS}


@dataclass(frozen=True)
class Layout:
    """Where each weight array of one agent's parameters sits in its raveled vector.

    Leaves are in ``jax.tree.leaves`` order (dict keys sorted), so every module
    (actor, critic, dynamics, encoder, reward) is one contiguous segment. Inside the update the
    team's parameters live as one ``(n, P)`` matrix: reading/writing an agent is one dynamic
    slice/update, and the optimizers, the NaN guard and the Polyak average act on a few
    vectors instead of dozens of small arrays: fewer XLA kernels (CPU compile time, GPU
    launches).
    """

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    modules: tuple[tuple[str, int, int], ...]  # (name, first leaf, last leaf + 1), top level

    @classmethod
    def of(cls, tree: Any, lead: int = 0) -> Layout:
        """Layout of ``tree``, ignoring ``lead`` leading (e.g. agent) axes of its leaves."""
        leaves, treedef = jax.tree.flatten(tree)
        shapes = tuple(tuple(x.shape[lead:]) for x in leaves)
        modules, first = [], 0
        if isinstance(tree, dict):
            for k in sorted(tree):
                count = len(jax.tree.leaves(tree[k]))
                modules.append((k, first, first + count))
                first += count
        return cls(treedef, shapes, tuple(modules))

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(int(np.prod(s)) for s in self.shapes)

    @property
    def offsets(self) -> tuple[int, ...]:
        return tuple(int(o) for o in np.cumsum((0,) + self.sizes))

    def flatten(self, tree: Any) -> jax.Array:
        """``tree`` (leaves ``(*lead, *shape)``) -> ``(*lead, P)``."""
        leaves = jax.tree.leaves(tree)
        lead = leaves[0].shape[: leaves[0].ndim - len(self.shapes[0])]
        return jnp.concatenate([x.reshape(*lead, -1) for x in leaves], axis=-1)

    def unflatten(self, flat: jax.Array) -> Any:
        """``(*lead, P)`` -> tree with leaves ``(*lead, *shape)`` (static slices)."""
        lead, off = flat.shape[:-1], self.offsets
        leaves = [flat[..., off[i]:off[i + 1]].reshape(*lead, *s)
                  for i, s in enumerate(self.shapes)]
        return jax.tree.unflatten(self.treedef, leaves)

    def segment(self, name: str) -> slice:
        """The slice of module ``name`` in the raveled vector."""
        for k, first, last in self.modules:
            if k == name:
                return slice(self.offsets[first], self.offsets[last])
        raise KeyError(name)

    def sub(self, name: str) -> Layout:
        """The layout of module ``name`` alone."""
        for k, first, last in self.modules:
            if k == name:
                leaves = jax.tree.unflatten(self.treedef, range(len(self.shapes)))[k]
                treedef = jax.tree.structure(leaves)
                return Layout(treedef, self.shapes[first:last], ())
        raise KeyError(name)

    def join(self, segments: dict[str, jax.Array]) -> jax.Array:
        """Concatenates per-module vectors back into one raveled vector."""
        return jnp.concatenate([segments[k] for k, _, _ in self.modules], axis=-1)


def flat_modules(p: Params) -> dict[str, jax.Array]:
    """One agent's modules, each raveled into one vector ``{module: (P_module,)}`` (the
    representation the optimizers act on)."""
    return {k: Layout.of(v).flatten(v) for k, v in p.items()}


def make_optimizers(ucfg: UpdateConfig) -> tuple[optax.GradientTransformation,
                                                  optax.GradientTransformation]:
    """Per-agent optimizers (TD-MPC2): ``(model_tx, actor_tx)``.

    model_tx: global-norm clip -> Adam(lr) with the encoder's step scaled by ``enc_lr_scale``
    (Adam is invariant to gradient scale, so scaling its output == a smaller encoder lr).
    actor_tx: global-norm clip -> its own Adam(lr, eps=1e-5), as TD-MPC2's ``pi_optim``.
    Both act on :func:`flat_modules` vectors (``{encoder, dynamics, reward, critic}`` and
    ``{actor}``); the clip's global norm is the same as over the original arrays.
    """
    encoder_only = lambda tree: {k: k == "encoder" for k in tree}  # noqa: E731
    model_tx = optax.chain(
        optax.clip_by_global_norm(ucfg.grad_clip),
        optax.adam(ucfg.lr),
        optax.masked(optax.scale(ucfg.enc_lr_scale), encoder_only),
    )
    actor_tx = optax.chain(optax.clip_by_global_norm(ucfg.grad_clip),
                           optax.adam(ucfg.lr, eps=1e-5))
    return model_tx, actor_tx


def init_agent_state(wm: WorldModel, ucfg: UpdateConfig, key: jax.Array) -> AgentState:
    """A team's fresh :class:`AgentState` (see :func:`make_agent`); traceable, for callers
    that initialise inside their own jitted program (the trainer's init)."""
    params = wm.init_team(key)
    model_tx, actor_tx = make_optimizers(ucfg)
    n = wm.spec.num_agents
    return AgentState(
        params=params,
        target_critic=jax.tree.map(jnp.copy, params["critic"]),
        model_opt_state=jax.vmap(lambda p: model_tx.init(flat_modules(model_params(p))))(params),
        actor_opt_state=jax.vmap(lambda p: actor_tx.init(flat_modules({"actor": p["actor"]})))(
            params),
        q_scale=jnp.ones((n,), jnp.float32),
        step=jnp.zeros((), jnp.int32),
        skipped=jnp.zeros((n,), jnp.int32),
    )


UNOPTIMISED_COMPILE = {"xla_backend_optimization_level": 0}
"""``jax.jit`` compiler options that skip XLA's backend (LLVM) optimisation: for programs run
once (:func:`jit_once`) or a few times (the CPU tests' MJX steps)."""


def jit_once(fn: Callable, **jit_kwargs: Any) -> Callable:
    """``jax.jit(fn, **jit_kwargs)`` for a program that runs once, such as an initialiser.

    XLA's backend (LLVM) optimisation of such code costs compile time that it can never pay
    back: at smoke sizes on 2 CPU cores, 6.5 s -> 0.9 s for :func:`make_agent`'s init and
    17.7 s -> 1.0 s for the trainer's; the values agree to float32 rounding (<= 2 ulp).
    Compiler options belong to top-level programs only, so inside another trace (``jit``,
    ``eval_shape``) the call is an ordinary nested ``jit``.
    """
    once = jax.jit(fn, compiler_options=UNOPTIMISED_COMPILE, **jit_kwargs)
    nested = jax.jit(fn, **jit_kwargs)

    def call(*args: Any) -> Any:
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args))
        return (nested if traced else once)(*args)

    return call


# One compiled program instead of hundreds of eagerly dispatched init ops (much faster on CPU).
_init_state_jit = jit_once(init_agent_state, static_argnums=(0, 1))


def make_agent(cfg: Config, spec: EnvSpec, key: jax.Array) -> tuple[WorldModel, AgentState]:
    """The (static) world model and the initial :class:`AgentState` of a team (SPEC §4).

    Parameters are initialised independently per agent (no sharing); the target critics start
    as copies of the online critics, the Q scales at 1."""
    wm = WorldModel(cfg.model, spec)
    return wm, _init_state_jit(wm, cfg.update, key)


# ------------------------------------------------------------------------ helpers
def discount(wm: WorldModel, ucfg: UpdateConfig) -> float:
    """gamma: ``ucfg.discount`` or TD-MPC2's heuristic from the episode length."""
    if ucfg.discount is not None:
        return float(ucfg.discount)
    return discount_from_episode_length(wm.spec.episode_length)


def num_policy_times(horizon: int, n_step: int, td_lambda: float = 1.0) -> int:
    """P, the number of observation times at which the update evaluates the policy (see
    :func:`policy_observations`): ``H + 1``, plus ``H`` bootstrap times when ``n_step > 1``,
    or every time of the window, ``H + n_step``, for a λ-return (``td_lambda < 1``)."""
    if n_step == 1:
        return horizon + 1
    return 2 * horizon + 1 if td_lambda == 1.0 else horizon + n_step


def policy_observations(batch: Batch, horizon: int, n_step: int,
                        td_lambda: float = 1.0) -> jax.Array:
    """The team's observations at the policy times, ``(P, B, n, O)``: ``o_0..o_H`` for the
    actor loss and the consistency targets, then ``o_{t+m_t}`` for ``t < H``, where the n-step
    target ``G_t`` bootstraps (``losses.bootstrap_steps``: ``m_t = n`` unless the episode ends
    sooner). With ``n_step = 1``, ``m_t = 1`` and the bootstraps are ``o_1..o_H`` already in
    the first run, so nothing is appended. A λ-return (``td_lambda < 1``) bootstraps at every
    ``o_1..o_T``: the policy times are the whole window ``o_0..o_T``."""
    head = batch.obs[: horizon + 1]
    if n_step == 1:
        return head
    if td_lambda < 1.0:
        return batch.obs
    t_boot = jnp.arange(horizon)[:, None] + losses.bootstrap_steps(batch.ended, horizon, n_step)
    boot = batch.obs[t_boot, jnp.arange(batch.batch_size)[None, :]]  # (H, B, n, O)
    return jnp.concatenate([head, boot], axis=0)


def _lambda_return(ucfg: UpdateConfig) -> bool:
    """Whether the targets are λ-returns over the window (else plain n-step returns)."""
    return ucfg.n_step > 1 and ucfg.td_lambda < 1.0


def _num_policy_times(ucfg: UpdateConfig) -> int:
    return num_policy_times(ucfg.horizon, ucfg.n_step, ucfg.td_lambda)


def _policy_observations(batch: Batch, ucfg: UpdateConfig) -> jax.Array:
    return policy_observations(batch, ucfg.horizon, ucfg.n_step, ucfg.td_lambda)


def batch_shapes(spec: EnvSpec, ucfg: UpdateConfig, batch_size: int | None
                 ) -> dict[str, tuple]:
    """The shape of each :class:`Batch` field the update takes: ``T = horizon + n_step - 1``
    transitions of ``batch_size`` samples (obs ``(T+1, B, n, O)``, action ``(T, B, n, A)``,
    reward and end flags ``(T, B)``)."""
    t, b = ucfg.horizon + ucfg.n_step - 1, batch_size
    n, o, a = spec.num_agents, spec.obs_size, spec.action_size
    return {"obs": (t + 1, b, n, o), "action": (t, b, n, a), "reward": (t, b),
            "terminated": (t, b), "truncated": (t, b)}


def check_batch(batch: Batch, spec: EnvSpec, ucfg: UpdateConfig) -> None:
    """Raises ``ValueError`` naming the field whose (static) shape is wrong."""
    t = ucfg.horizon + ucfg.n_step - 1
    n, o, a = spec.num_agents, spec.obs_size, spec.action_size
    b = batch.action.shape[1] if batch.action.ndim > 1 else None  # B: any, but consistent
    for name, shape in batch_shapes(spec, ucfg, b).items():
        got = getattr(batch, name).shape
        if got != shape:
            raise ValueError(
                f"Batch.{name} has shape {got}, expected {shape} (T = horizon + n_step - 1 = "
                f"{t}, B, n = {n}, O = {o}, A = {a})")


def _take_agent(x: jax.Array, agent: jax.Array, axis: int = 2) -> jax.Array:
    """Agent ``agent``'s slice of a team array along ``axis`` (``agent`` may be traced)."""
    return jax.lax.dynamic_index_in_dim(x, agent, axis, keepdims=False)


def _set_agent(tree: Any, agent: jax.Array, value: Any) -> Any:
    """Writes one agent's slice back into a stacked pytree (dynamic update, no scatter)."""
    return jax.tree.map(
        lambda x, v: jax.lax.dynamic_update_index_in_dim(x, v.astype(x.dtype), agent, 0),
        tree, value)


def _all_finite(*trees: Any) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for t in trees for x in jax.tree.leaves(t)]
    return jnp.all(jnp.stack(leaves))


def _global_norm(tree: Any) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def _to_agent_axis(per_position: jax.Array, order: jax.Array) -> jax.Array:
    """Reorders scan outputs (leading axis = position in the order) to agent index."""
    return jnp.zeros_like(per_position).at[order].set(per_position)


# ----------------------------------------------------------------------- messages
@struct.dataclass
class TeamMessages:
    """The message buffers of one update; slot ``j`` holds what agent ``j`` broadcast.

    rollout: Message with latent (H, B, n, d_z), action (H, B, n, A), mask (H, B, n).
    policy:  Message with latent (P, B, n, d_z), action (P, B, n, A), mask (P, B, n), at the
             observation times of :func:`policy_observations` (P of them).
    """

    rollout: Message
    policy: Message


def _empty_messages(wm: WorldModel, horizon: int, num_policy: int, batch_size: int
                    ) -> TeamMessages:
    n, d, a = wm.spec.num_agents, wm.cfg.latent_dim, wm.spec.action_size
    return TeamMessages(message.empty(n, d, a, (horizon, batch_size)),
                        message.empty(n, d, a, (num_policy, batch_size)))


def visible_slots(wm: WorldModel, order: jax.Array, agent: jax.Array) -> jax.Array:
    """Which slots agent ``agent`` may read under ``order``, (n,) 0/1: its predecessors
    (``seq``), every other agent (``cen``) or none (``dec``)."""
    n = wm.spec.num_agents
    mode = wm.cfg.message_mode
    if mode == "dec":
        return jnp.zeros((n,))
    if mode == "cen":
        return 1.0 - jax.nn.one_hot(agent, n)
    rank = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    return (rank < rank[agent]).astype(jnp.float32)


def receive(msgs: TeamMessages, visible: jax.Array, key: jax.Array,
            drop_prob: float) -> tuple[Message, Message]:
    """An agent's view of the buffers: only the ``visible`` (n,) slots (see
    :func:`visible_slots`), each kept with probability ``1 - drop_prob`` per time step and
    sample (MAE-style masking, paper §4.1)."""
    def view(m: Message, k: jax.Array) -> Message:
        keep = jnp.broadcast_to(visible, m.mask.shape)
        if drop_prob > 0.0:
            keep = keep * jax.random.bernoulli(k, 1.0 - drop_prob, m.mask.shape)
        return message.keep(m, keep)

    k_roll, k_pi = jax.random.split(key)
    return view(msgs.rollout, k_roll), view(msgs.policy, k_pi)


def rollout(wm: WorldModel, p: Params, obs0: jax.Array, actions: jax.Array,
            e: jax.Array) -> jax.Array:
    """Latent rollout fed forward (Eq. 2): ``ẑ_0 = E(o_0)``, ``ẑ_{t+1} = D(ẑ_t, a_t, e_t)``.

    obs0 (B, O), actions (H, B, A), e (H, B, M) flattened messages -> latents (H+1, B, d_z).
    """
    z0 = wm.encode(p, obs0)

    def step(z, xs):
        a, e_t = xs
        z = wm.next(p, z, a, e_t)
        return z, z

    _, zs = jax.lax.scan(step, z0, (actions, e))
    return jnp.concatenate([z0[None], zs], axis=0)


def _broadcast(wm: WorldModel, p: Params, obs0: jax.Array, actions: jax.Array,
               z_pi: jax.Array, e_roll: jax.Array, e_pi: jax.Array, msgs: TeamMessages,
               agent: jax.Array, key: jax.Array) -> TeamMessages:
    """Agent ``agent`` recomputes its predictions with ``p`` and writes its slot.

    obs0 (B, O), actions (H, B, A) data actions, z_pi (P, B, d) encoded latents at the policy
    times (with ``p``'s encoder), e_roll (H, B, M) / e_pi (P, B, M) the messages it received.
    """
    zs = rollout(wm, p, obs0, actions, e_roll)  # (H+1, B, d)
    a_pi, _ = wm.pi(p, z_pi, e_pi, key)  # (P, B, A)
    if wm.cfg.message_mode == "cen":  # current latents
        roll_latent, pi_latent = zs[:-1], z_pi
    else:  # seq: predicted next latents
        roll_latent, pi_latent = zs[1:], wm.next(p, z_pi, a_pi, e_pi)
    return TeamMessages(message.write(msgs.rollout, agent, roll_latent, actions),
                        message.write(msgs.policy, agent, pi_latent, a_pi))


def _others(full: Message, agent: jax.Array) -> jax.Array:
    """Flattened input of a full (everyone's) message with ``agent``'s own slot emptied."""
    not_self = 1.0 - jax.nn.one_hot(agent, full.num_agents)
    return message.as_input(message.keep(full, jnp.broadcast_to(not_self, full.mask.shape)))


def _joint_rollout(wm: WorldModel, params: Params, obs0: jax.Array, actions: jax.Array
                   ) -> tuple[jax.Array, Message]:
    """Centralised (``cen``) rollout of the whole team, every agent stepping at once with the
    other agents' current latents and actions as its message.

    obs0 (B, n, O), actions (H, B, n, A) -> latents (H+1, B, n, d), and the full messages
    (latent (H, B, n, d) = current latents ẑ_t, action a_t, mask 1).
    """
    n = wm.spec.num_agents
    agents = jnp.arange(n)
    z0 = jax.vmap(wm.encode, in_axes=(0, 1), out_axes=1)(params, obs0)
    ones = jnp.ones(obs0.shape[:-1])  # (B, n)

    def step(z, a):  # z (B, n, d), a (B, n, A)
        full = Message(z, a, ones)
        nxt = lambda p, i, z_i, a_i: wm.next(p, z_i, a_i, _others(full, i))  # noqa: E731
        z_next = jax.vmap(nxt, in_axes=(0, 0, 1, 1), out_axes=1)(params, agents, z, a)
        return z_next, z

    z_last, z_cur = jax.lax.scan(step, z0, actions)
    latents = jnp.concatenate([z_cur, z_last[None]], axis=0)
    return latents, Message(z_cur, actions, jnp.ones(actions.shape[:-1]))


def _initial_messages(wm: WorldModel, ucfg: UpdateConfig, params: Params, batch: Batch,
                      key: jax.Array) -> TeamMessages:
    """Buffers before the first agent of the order: empty, except in ``cen`` mode, where
    everyone's current latents are known up front: the rollout slots come from a joint
    rollout with the current parameters, the policy slots from one simultaneous (Jacobi)
    sweep of the actors, each seeing the others' latents with zero actions. The sequential
    scan then refreshes each slot with the updated agent's predictions (Gauss-Seidel)."""
    h, b = ucfg.horizon, batch.batch_size
    if wm.cfg.message_mode != "cen":
        return _empty_messages(wm, h, _num_policy_times(ucfg), b)
    _, roll = _joint_rollout(wm, params, batch.obs[0], batch.action[:h])
    n = wm.spec.num_agents
    obs_pi = _policy_observations(batch, ucfg)
    z_pi = jax.vmap(wm.encode, in_axes=(0, 2), out_axes=2)(params, obs_pi)
    zero_actions = Message(z_pi, jnp.zeros((*z_pi.shape[:-1], wm.spec.action_size)),
                           jnp.ones(z_pi.shape[:-1]))

    def act(p, i, z_i, k):
        return wm.pi(p, z_i, _others(zero_actions, i), k)[0]

    a_pi = jax.vmap(act, in_axes=(0, 0, 2, 0), out_axes=2)(
        params, jnp.arange(n), z_pi, jax.random.split(key, n))
    return TeamMessages(roll, Message(z_pi, a_pi, jnp.ones(z_pi.shape[:-1])))


def build_messages(wm: WorldModel, ucfg: UpdateConfig, params: Params, batch: Batch,
                   order: jax.Array, key: jax.Array) -> TeamMessages:
    """The message buffers every agent would broadcast with the given (fixed) team params, in
    ``order``; the forward-only counterpart of the update's scan (no parameter changes).
    With ``comm_drop_prob > 0`` agent ``order[k]``'s received slots are dropped with the key
    of position ``k``."""
    obs_pi = _policy_observations(batch, ucfg)
    k_init, k_agents = jax.random.split(key)
    msgs = _initial_messages(wm, ucfg, params, batch, k_init)
    if wm.cfg.message_mode != "seq":  # dec: nothing; cen: everyone's, from the same params
        return msgs

    def body(msgs, xs):
        agent, k = xs
        k_recv, k_pi = jax.random.split(k)
        p = agent_params(params, agent)
        actions = _take_agent(batch.action, agent)[: ucfg.horizon]
        e_roll, e_pi = receive(msgs, visible_slots(wm, order, agent), k_recv,
                               ucfg.comm_drop_prob)
        z_pi = wm.encode(p, _take_agent(obs_pi, agent))
        obs0 = _take_agent(batch.obs[0], agent, 1)
        return _broadcast(wm, p, obs0, actions, z_pi, message.as_input(e_roll),
                          message.as_input(e_pi), msgs, agent, k_pi), None

    keys = jax.random.split(k_agents, wm.spec.num_agents)
    msgs, _ = jax.lax.scan(body, msgs, (order, keys))
    return msgs


# ------------------------------------------------------------------- agent losses
def _td_target(wm: WorldModel, ucfg: UpdateConfig, gamma: float, p: Params,
               target_critic: Params, z_boot: jax.Array, e_boot: jax.Array, batch: Batch,
               key: jax.Array) -> jax.Array:
    """``G_t``, t = 0..H-1 (SPEC §2.2): n-step returns, cut at the episode's end, bootstrapped
    with the min of 2 random target heads at ``(z_{t+m}, â, e_{t+m})``, ``â ~ π(z_{t+m},
    e_{t+m})`` (current actor; ``m = m_t``, ``losses.bootstrap_steps``); with ``td_lambda <
    1`` the λ-average of the 1..n-step returns (``losses.lambda_td_target``).

    z_boot (H, B, d) encoded latents at ``t+m_t`` -- (T, B, d) at ``1..T`` for a λ-return --,
    e_boot the policy messages there. Returns (H, B), detached.
    """
    k_pi, k_q = jax.random.split(key)
    a, _ = wm.pi(p, z_boot, e_boot, k_pi)
    q = jax.lax.stop_gradient(wm.q_value(target_critic, z_boot, a, e_boot, k_q, reduce="min"))
    if _lambda_return(ucfg):
        return losses.lambda_td_target(batch.reward, batch.terminated, batch.truncated, q,
                                       gamma, ucfg.n_step, ucfg.td_lambda)
    return losses.n_step_td_target(batch.reward, batch.terminated, batch.truncated, q, gamma,
                                   ucfg.n_step)


def _model_loss(wm: WorldModel, ucfg: UpdateConfig, mp: Params, obs0: jax.Array,
                actions: jax.Array, z_target: jax.Array, e_roll: jax.Array,
                reward: jax.Array, td: jax.Array, live: jax.Array,
                dropout_key: jax.Array | None) -> tuple[jax.Array, dict[str, jax.Array]]:
    """World-model loss of Eq. 3 for one agent: c_dyn consistency + c_rew reward + c_q value.

    mp: model params (encoder, dynamics, reward, critic). obs0 (B, O), actions (H, B, A),
    z_target (H, B, d) = sg(E(o_{1..H})), e_roll (H, B, M), reward (H, B), td (H, B),
    live (H, B) the steps before the window's first episode end (``losses.live_mask``).
    Reward and Q logits are taken at the rollout latents ẑ_0..ẑ_{H-1} (TD-MPC2).
    """
    zs = rollout(wm, mp, obs0, actions, e_roll)  # (H+1, B, d)
    z = zs[:-1]
    cons = losses.consistency_loss(zs[1:], z_target, ucfg.rho, live)
    rew = losses.reward_loss(wm, wm.reward_heads(mp, z, actions, e_roll), reward, ucfg.rho,
                             live)
    val = losses.value_loss(wm, wm.Q(mp["critic"], z, actions, e_roll, dropout_key), td,
                            ucfg.rho, live)
    total = (ucfg.consistency_coef * cons + ucfg.reward_coef * rew + ucfg.value_coef * val)
    return total, {"consistency_loss": cons, "reward_loss": rew, "value_loss": val,
                   "model_loss": total}


def _actor_loss(wm: WorldModel, ucfg: UpdateConfig, actor: Params, critic: Params,
                z: jax.Array, e: jax.Array, live: jax.Array, scale: jax.Array, key: jax.Array
                ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """HASAC actor loss (Eq. 5) at encoded latents ``z`` (L, B, d) (detached) with policy
    messages ``e`` (L, B, M) at the live steps ``live`` (L, B); Q̄ = mean of 2 random online
    heads, critic detached, no dropout. The running scale is updated with Q̄ at t = 0 first
    (always live), as TD-MPC2 does."""
    k_pi, k_q = jax.random.split(key)
    a, info = wm.pi({"actor": actor}, z, e, k_pi)
    q = wm.q_value(jax.lax.stop_gradient(critic), z, a, e, k_q, reduce="avg")  # (L, B)
    new_scale = losses.update_q_scale(scale, q[0], ucfg.tau)
    loss = losses.actor_loss(info["log_prob"], q, new_scale, ucfg.entropy_coef, ucfg.rho,
                             live)
    return loss, {"actor_loss": loss, "actor_q": losses.masked_mean(q, live, None),
                  "entropy": -losses.masked_mean(info["log_prob"], live, None),
                  "q_scale": new_scale}


def _agent_inputs(wm: WorldModel, ucfg: UpdateConfig, batch: Batch, msgs: TeamMessages,
                  order: jax.Array, agent: jax.Array, key: jax.Array) -> dict[str, jax.Array]:
    """Agent ``agent``'s slice of the batch and its (flattened, detached) messages."""
    obs_pi = _policy_observations(batch, ucfg)  # (P, B, n, O)
    e_roll, e_pi = receive(msgs, visible_slots(wm, order, agent), key, ucfg.comm_drop_prob)
    return {"obs0": _take_agent(batch.obs[0], agent, 1), "obs_pi": _take_agent(obs_pi, agent),
            "actions": _take_agent(batch.action, agent)[: ucfg.horizon],
            "e_roll": message.as_input(e_roll), "e_pi": message.as_input(e_pi)}


def _slices(ucfg: UpdateConfig) -> tuple[slice, slice, slice]:
    """Positions in the policy times (:func:`policy_observations`) of: the actor's 0..H, the
    consistency targets 1..H and the bootstraps (``t + m_t`` for t < H; 1..T for a λ-return)."""
    h, p = ucfg.horizon, _num_policy_times(ucfg)
    boot = slice(1, p) if ucfg.n_step == 1 or _lambda_return(ucfg) else slice(h + 1, p)
    return slice(0, h + 1), slice(1, h + 1), boot


def agent_losses(wm: WorldModel, ucfg: UpdateConfig, p: Params, target_critic: Params,
                 q_scale: jax.Array, batch: Batch, agent: jax.Array | int,
                 msgs: TeamMessages, order: jax.Array, key: jax.Array) -> dict[str, jax.Array]:
    """All loss terms of one agent with fixed parameters ``p`` and given message buffers
    (e.g. from :func:`build_messages`) -- the update's losses without the optimizer steps;
    the agent reads the slots :func:`visible_slots` allows under ``order``.
    Returns scalars: consistency/reward/value/model/actor losses and diagnostics."""
    agent = jnp.asarray(agent)
    k_recv, k_td, k_drop, k_actor = jax.random.split(key, 4)
    x = _agent_inputs(wm, ucfg, batch, msgs, order, agent, k_recv)
    actor_s, target_s, boot_s = _slices(ucfg)
    z_pi = jax.lax.stop_gradient(wm.encode(p, x["obs_pi"]))
    td = _td_target(wm, ucfg, discount(wm, ucfg), p, target_critic, z_pi[boot_s],
                    x["e_pi"][boot_s], batch, k_td)
    dropout_key = k_drop if wm.cfg.dropout > 0 else None
    live = losses.live_mask(batch.ended, ucfg.horizon + 1)  # (H+1, B)
    _, out = _model_loss(wm, ucfg, model_params(p), x["obs0"], x["actions"], z_pi[target_s],
                         x["e_roll"], batch.reward[: ucfg.horizon], td, live[:-1],
                         dropout_key)
    _, actor_out = _actor_loss(wm, ucfg, p["actor"], p["critic"], z_pi[actor_s],
                               x["e_pi"][actor_s], live, q_scale, k_actor)
    return {**out, **actor_out, "td_target": losses.masked_mean(td, live[:-1], None)}


# ------------------------------------------------------------------ the update
@struct.dataclass
class _Carry:
    """The update's per-agent tensors during the scan, parameters raveled (see Layout)."""

    params: jax.Array  # (n, P)
    target_critic: jax.Array  # (n, P_critic)
    model_opt_state: Any
    actor_opt_state: Any
    q_scale: jax.Array  # (n,)
    skipped: jax.Array  # (n,)


def _optimizer_step(tx: optax.GradientTransformation, grads: Params, opt_state: Any,
                    flat_params: dict[str, jax.Array]
                    ) -> tuple[dict[str, jax.Array], Any, dict[str, jax.Array]]:
    """One optax step on raveled modules (``{module: (P_module,)}``, :func:`flat_modules`);
    returns the new flat parameters, the new optimizer state and the flat gradients."""
    flat_grads = flat_modules(grads)
    updates, new_state = tx.update(flat_grads, opt_state, flat_params)
    return optax.apply_updates(flat_params, updates), new_state, flat_grads


def _model_step(wm: WorldModel, ucfg: UpdateConfig, tx: optax.GradientTransformation,
                layout: Layout, p: Params, flat_p: jax.Array, opt_state: Any,
                x: dict[str, jax.Array], z_target: jax.Array, reward: jax.Array,
                td: jax.Array, live: jax.Array, dropout_key: jax.Array | None
                ) -> tuple[Any, ...]:
    """One agent's world-model step (Eq. 3): the gradient of its model loss w.r.t. the four
    model modules and one optimizer step. Returns (new flat modules, optimizer state, loss
    terms, flat gradients)."""
    (_, out), grads = jax.value_and_grad(
        lambda q: _model_loss(wm, ucfg, q, x["obs0"], x["actions"], z_target, x["e_roll"],
                              reward, td, live, dropout_key),
        has_aux=True)(model_params(p))
    flat_mp = {k: flat_p[layout.segment(k)] for k in MODEL_KEYS}
    new_flat, new_state, flat_grads = _optimizer_step(tx, grads, opt_state, flat_mp)
    return new_flat, new_state, out, flat_grads


def _actor_step(wm: WorldModel, ucfg: UpdateConfig, tx: optax.GradientTransformation,
                layout: Layout, p: Params, flat_p: jax.Array, opt_state: Any,
                new_model: Params, x: dict[str, jax.Array], live: jax.Array,
                scale: jax.Array, key: jax.Array) -> tuple[Any, ...]:
    """One agent's actor step (Eq. 5) at latents of its *updated* encoder, valued by its
    updated critic (``new_model``), as TD-MPC2's ``update_pi``. Returns (new flat actor,
    optimizer state, loss terms, flat gradients, the latents (P, B, d))."""
    actor_s = _slices(ucfg)[0]
    z_new = jax.lax.stop_gradient(wm.encode(new_model, x["obs_pi"]))
    (_, out), grads = jax.value_and_grad(
        lambda act: _actor_loss(wm, ucfg, act, new_model["critic"], z_new[actor_s],
                                x["e_pi"][actor_s], live, scale, key),
        has_aux=True)(p["actor"])
    new_flat, new_state, flat_grads = _optimizer_step(
        tx, {"actor": grads}, opt_state, {"actor": flat_p[layout.segment("actor")]})
    return new_flat, new_state, out, flat_grads, z_new


def _commit(carry: _Carry, layout: Layout, tau: float, agent: jax.Array, ok: jax.Array,
            flat_p: jax.Array, new_segments: dict[str, jax.Array], flat_target: jax.Array,
            model_opt: tuple[Any, Any], actor_opt: tuple[Any, Any],
            q_scale: tuple[jax.Array, jax.Array]) -> tuple[_Carry, jax.Array]:
    """Writes agent ``agent``'s step into the carry, atomically: if ``ok`` is false (a
    non-finite loss or gradient) the agent keeps its parameters, target critic, optimizer
    states and Q scale, and its skip count goes up. ``model_opt``, ``actor_opt`` and
    ``q_scale`` are (new, old) pairs. Returns the carry and the agent's flat parameters (P,)."""
    pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)  # noqa: E731
    flat_p_out = jnp.where(ok, layout.join(new_segments), flat_p)
    flat_target_out = jnp.where(
        ok, optax.incremental_update(flat_p_out[layout.segment("critic")], flat_target, tau),
        flat_target)
    carry = _Carry(
        params=jax.lax.dynamic_update_index_in_dim(carry.params, flat_p_out, agent, 0),
        target_critic=jax.lax.dynamic_update_index_in_dim(carry.target_critic,
                                                          flat_target_out, agent, 0),
        model_opt_state=_set_agent(carry.model_opt_state, agent, pick(*model_opt)),
        actor_opt_state=_set_agent(carry.actor_opt_state, agent, pick(*actor_opt)),
        q_scale=carry.q_scale.at[agent].set(jnp.where(ok, *q_scale)),
        skipped=carry.skipped.at[agent].add(jnp.where(ok, 0, 1).astype(jnp.int32)),
    )
    return carry, flat_p_out


def _agent_update(wm: WorldModel, ucfg: UpdateConfig, gamma: float, layout: Layout,
                  carry: _Carry, msgs: TeamMessages, batch: Batch, order: jax.Array,
                  agent: jax.Array, is_last: jax.Array, key: jax.Array
                  ) -> tuple[_Carry, TeamMessages, dict[str, jax.Array]]:
    """One agent's turn in the sequential update (see the module docstring)."""
    model_tx, actor_tx = make_optimizers(ucfg)
    k_recv, k_td, k_drop, k_actor, k_bcast = jax.random.split(key, 5)
    flat_p = _take_agent(carry.params, agent, 0)  # (P,)
    p = layout.unflatten(flat_p)
    flat_target = _take_agent(carry.target_critic, agent, 0)  # (P_critic,)
    target = layout.sub("critic").unflatten(flat_target)
    m_opt = agent_params(carry.model_opt_state, agent)
    a_opt = agent_params(carry.actor_opt_state, agent)
    scale = carry.q_scale[agent]
    x = _agent_inputs(wm, ucfg, batch, msgs, order, agent, k_recv)
    _, target_s, boot_s = _slices(ucfg)

    # TD targets and consistency targets with the parameters before this step (TD-MPC2).
    with jax.named_scope("td_target"):
        z_pi = jax.lax.stop_gradient(wm.encode(p, x["obs_pi"]))  # (P, B, d)
        td = _td_target(wm.inference, ucfg, gamma, p, target, z_pi[boot_s],
                        x["e_pi"][boot_s], batch, k_td)
    live = losses.live_mask(batch.ended, ucfg.horizon + 1)  # (H+1, B)
    with jax.named_scope("model_step"):
        flat_mp_new, m_opt_new, m_out, flat_mg = _model_step(
            wm, ucfg, model_tx, layout, p, flat_p, m_opt, x, z_pi[target_s],
            batch.reward[: ucfg.horizon], td, live[:-1], k_drop if wm.cfg.dropout > 0 else None)
        mp_new = {k: layout.sub(k).unflatten(flat_mp_new[k]) for k in ("encoder", "critic")}
    with jax.named_scope("actor_step"):
        flat_ap_new, a_opt_new, a_out, flat_ag, z_new = _actor_step(
            wm, ucfg, actor_tx, layout, p, flat_p, a_opt, mp_new, x, live, scale, k_actor)

    ok = _all_finite(m_out["model_loss"], a_out["actor_loss"], flat_mg, flat_ag)
    carry, flat_p_out = _commit(carry, layout, ucfg.tau, agent, ok, flat_p,
                                {**flat_mp_new, **flat_ap_new}, flat_target,
                                (m_opt_new, m_opt), (a_opt_new, a_opt),
                                (a_out["q_scale"], scale))

    # Broadcast the new predictions for the successors (the last agent has none).
    if wm.cfg.message_mode != "dec":
        p_out = layout.unflatten(flat_p_out)
        z_b = jnp.where(ok, z_new, z_pi)  # encoded with p_out's encoder
        with jax.named_scope("update_broadcast"):
            msgs = jax.lax.cond(
                is_last, lambda m: m,
                lambda m: _broadcast(wm.inference, p_out, x["obs0"], x["actions"], z_b,
                                     x["e_roll"], x["e_pi"], m, agent, k_bcast),
                msgs)

    metrics = {
        **m_out, **{k: v for k, v in a_out.items() if k != "q_scale"},
        "q_scale": carry.q_scale[agent], "td_target": losses.masked_mean(td, live[:-1], None),
        "model_grad_norm": _global_norm(flat_mg),
        "actor_grad_norm": _global_norm(flat_ag),
        "skipped": 1.0 - ok.astype(jnp.float32),
    }
    return carry, msgs, metrics


def _update(wm: WorldModel, ucfg: UpdateConfig, state: AgentState, batch: Batch,
            key: jax.Array) -> tuple[AgentState, dict[str, jax.Array]]:
    check_batch(batch, wm.spec, ucfg)
    n = wm.spec.num_agents
    gamma = discount(wm, ucfg)
    k_order, k_init, k_agents = jax.random.split(key, 3)
    order = (jax.random.permutation(k_order, n) if ucfg.random_order
             else jnp.arange(n))
    # Named scopes here and in _agent_update label the compiled instructions by phase, so
    # a profile's kernels can be attributed (experiments.bench.attribute).
    with jax.named_scope("initial_messages"):
        msgs = _initial_messages(wm.inference, ucfg, state.params, batch, k_init)
    layout = Layout.of(state.params, lead=1)
    critic_layout = layout.sub("critic")
    carry = _Carry(layout.flatten(state.params), critic_layout.flatten(state.target_critic),
                   state.model_opt_state, state.actor_opt_state, state.q_scale, state.skipped)

    def body(carry, xs):
        carry, msgs = carry
        pos, agent, k = xs
        carry, msgs, metrics = _agent_update(wm, ucfg, gamma, layout, carry, msgs, batch,
                                             order, agent, pos == n - 1, k)
        return (carry, msgs), metrics

    xs = (jnp.arange(n), order, jax.random.split(k_agents, n))
    (carry, _), per_pos = jax.lax.scan(body, (carry, msgs), xs)
    state = AgentState(
        params=layout.unflatten(carry.params),
        target_critic=critic_layout.unflatten(carry.target_critic),
        model_opt_state=carry.model_opt_state, actor_opt_state=carry.actor_opt_state,
        q_scale=carry.q_scale, step=state.step + 1, skipped=carry.skipped)

    # One (n, M) array reordered from positions to agents, instead of one scatter per metric.
    names = sorted(per_pos)
    table = _to_agent_axis(jnp.stack([per_pos[k] for k in names], axis=1), order)  # (n, M)
    means = jnp.mean(table, axis=0)
    metrics: dict[str, jax.Array] = {}
    for j, name in enumerate(names):
        metrics[name] = means[j]
        for i in range(n):
            metrics[f"{name}/agent{i}"] = table[i, j]
    metrics["skipped"] = jnp.sum(table[:, names.index("skipped")])
    metrics["skipped_total"] = jnp.sum(state.skipped).astype(jnp.float32)
    metrics["first_agent"] = order[0].astype(jnp.float32)
    return state, metrics


update = jax.jit(_update, static_argnums=(0, 1))
"""``update(wm, ucfg, state, batch, key) -> (state, metrics)``: one sequential update of all
agents (paper §4.1). ``wm`` (:class:`WorldModel`) and ``ucfg`` (:class:`UpdateConfig`) are
static; ``batch`` is a :class:`Batch` with ``T = horizon + n_step - 1`` transitions. Metrics are
a flat dict of float scalars: each term averaged over agents (``name``) and per agent
(``name/agent{i}``), plus ``skipped`` (agents skipped in this update) and ``skipped_total``."""


# --------------------------------------------------------------- team predictions
def team_rollout(wm: WorldModel, params: Params, obs0: jax.Array, actions: jax.Array,
                 order: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Multi-step team prediction on given actions, under the model's message protocol.

    ``seq``: agents in ``order``, each conditioned on its predecessors' rollouts
    ``(ẑ^j_{t+1}, a^j_t)``; ``dec``: independent; ``cen``: joint rollout (everyone's current
    latents). obs0 (B, n, O), actions (H, B, n, A) -> latents (H+1, B, n, d) (``[0]`` encoded,
    then predicted) and reward logits (H, B, n, K) (every agent predicts the team reward).
    """
    h, b, n = actions.shape[0], actions.shape[1], wm.spec.num_agents
    reward_of = lambda p, z, a, e: wm.reward(p, z, a, e)  # noqa: E731
    if wm.cfg.message_mode == "cen":
        latents, full = _joint_rollout(wm, params, obs0, actions)
        es = jax.vmap(lambda i: _others(full, i), out_axes=2)(jnp.arange(n))  # (H, B, n, M)
        logits = jax.vmap(reward_of, in_axes=(0, 2, 2, 2), out_axes=2)(
            params, latents[:-1], actions, es)
        return latents, logits

    def body(buf, agent):
        p = agent_params(params, agent)
        a = _take_agent(actions, agent)
        visible = visible_slots(wm, order, agent)
        e = message.as_input(message.keep(buf, jnp.broadcast_to(visible, buf.mask.shape)))
        zs = rollout(wm, p, _take_agent(obs0, agent, 1), a, e)
        logits = wm.reward(p, zs[:-1], a, e)
        if wm.cfg.message_mode == "seq":
            buf = message.write(buf, agent, zs[1:], a)
        return buf, (zs, logits)

    buf = message.empty(n, wm.cfg.latent_dim, wm.spec.action_size, (h, b))
    _, (zs, logits) = jax.lax.scan(body, buf, order)  # (n, ...) by position
    zs, logits = _to_agent_axis(zs, order), _to_agent_axis(logits, order)
    return jnp.moveaxis(zs, 0, 2), jnp.moveaxis(logits, 0, 2)


def prediction_errors(wm: WorldModel, params: Params, batch: Batch,
                      order: jax.Array) -> dict[str, jax.Array]:
    """Open-loop prediction errors over the batch's whole length (paper Fig. 6):
    ``latent`` (H, n) mean squared error of ẑ^i_{t+1} against E^i(o^i_{t+1}) and ``reward``
    (H, n) mean squared error of the predicted team reward, per step t and agent, over the
    samples still in their first episode at t (``losses.live_mask``)."""
    latents, logits = team_rollout(wm, params, batch.obs[0], batch.action, order)
    enc = jax.vmap(wm.encode, in_axes=(0, 2), out_axes=2)(params, batch.obs[1:])
    live = losses.live_mask(batch.ended, batch.length)[..., None]  # (H, B, 1)
    latent_err = losses.masked_mean(jnp.mean(jnp.square(latents[1:] - enc), axis=3), live, 1)
    reward_err = losses.masked_mean(
        jnp.square(wm.to_scalar(logits) - batch.reward[..., None]), live, 1)
    return {"latent": latent_err, "reward": reward_err}
