"""Agent-wise latent world model (paper §4.1, Eq. 2).

Each agent ``i`` owns an encoder E^i, dynamics D^i, reward R^i, critic ensemble Q^i and actor
π^i with no parameter sharing. :class:`WorldModel` holds the (static, hashable) module
definitions and exposes TD-MPC2-like methods that take *one agent's* parameters explicitly.
Team parameters are the per-agent trees stacked on a leading agent axis (:meth:`init_team`);
``jax.tree.map(lambda x: x[i], team)`` (or a ``lax.scan`` over agents) selects agent ``i``.

The message ``e`` enters every module but the encoder as the flattened vector of
:func:`seqwm_jax.message.as_input`, shape ``(..., n (d_z + A + 1))``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from seqwm_jax import math
from seqwm_jax.config import WorldModelConfig
from seqwm_jax.message import message_size
from seqwm_jax.networks import MLP, Ensemble, Inputs, concat

Params = dict[str, Any]


@dataclass(frozen=True)
class EnvSpec:
    """What the agent needs to know of an environment (per-agent sizes)."""

    num_agents: int
    obs_size: int
    action_size: int
    episode_length: int

    @classmethod
    def from_env(cls, env: Any) -> EnvSpec:
        return cls(env.num_agents, env.obs_size, env.action_size, env.episode_length)


@dataclass(frozen=True)
class WorldModel:
    """One agent's world model; hashable, so it can be a static argument of ``jax.jit``."""

    cfg: WorldModelConfig
    spec: EnvSpec

    # ----------------------------------------------------------------- modules
    @property
    def msg_size(self) -> int:
        return message_size(self.spec.num_agents, self.cfg.latent_dim, self.spec.action_size)

    @property
    def _layout(self) -> dict:
        """The options every network shares: input padding, the LayerNorm's form, the
        activations' dtype and the hidden layers' Mish."""
        return {"input_multiple": self.cfg.input_pad_multiple, "norm": self.cfg.layer_norm,
                "dtype": self.activation_dtype, "activation": self.hidden_activation}

    @property
    def hidden_activation(self) -> str:
        """The hidden layers' activation (``networks.activate``) of ``WorldModelConfig.mish``:
        'mish' (``jax.nn.mish``) or 'mish_rational', the same function."""
        return "mish_rational" if self.cfg.mish == "rational" else "mish"

    @property
    def activation_dtype(self) -> jnp.dtype | None:
        """The hidden layers' dtype (``WorldModelConfig.activation_dtype``); None for float32,
        the layers' own default, so the float32 model is the program it always was."""
        return jnp.bfloat16 if self.cfg.activation_dtype == "bfloat16" else None

    @property
    def inference(self) -> WorldModel:
        """This model with concatenated first layers, for computations no gradient flows
        through (planning, TD targets, messages): there one matmul per first layer beats
        ``split_first_layer``'s one per input. The same parameters and function."""
        if not self.cfg.split_first_layer:
            return self
        return dataclasses.replace(self, cfg=dataclasses.replace(self.cfg,
                                                                 split_first_layer=False))

    def _inputs(self, *parts: jax.Array) -> Inputs:
        """A network's input from its parts: their concatenation, or the parts themselves
        (``WorldModelConfig.split_first_layer``)."""
        return parts if self.cfg.split_first_layer else concat(*parts)

    def _hidden(self, layers: int = 2) -> tuple[int, ...]:
        return (self.cfg.mlp_dim,) * layers

    @property
    def _encoder(self) -> MLP:
        return MLP(self._hidden(self.cfg.num_enc_layers - 1), self.cfg.latent_dim, "simnorm",
                   simnorm_dim=self.cfg.simnorm_dim, **self._layout)

    @property
    def _dynamics(self) -> MLP:
        return MLP(self._hidden(), self.cfg.latent_dim, "simnorm",
                   simnorm_dim=self.cfg.simnorm_dim, **self._layout)

    @property
    def _reward(self) -> MLP | Ensemble:
        if self.cfg.num_reward_heads == 1:  # the paper's single head (and its param tree)
            return MLP(self._hidden(), self.cfg.num_bins, zero_out=True,
                       **self._layout)
        return Ensemble(self.cfg.num_reward_heads, self._hidden(), self.cfg.num_bins,
                        **self._layout)

    @property
    def _critic(self) -> Ensemble:
        return Ensemble(self.cfg.num_q, self._hidden(), self.cfg.num_bins,
                        dropout=self.cfg.dropout, **self._layout)

    @property
    def _critic_pair(self) -> Ensemble:
        """The critic restricted to 2 heads (same per-head structure as :attr:`_critic`)."""
        return Ensemble(2, self._hidden(), self.cfg.num_bins, dropout=self.cfg.dropout,
                        **self._layout)

    @property
    def _actor(self) -> MLP:
        return MLP(self._hidden(), 2 * self.spec.action_size, **self._layout)

    # -------------------------------------------------------------------- init
    def init(self, key: jax.Array) -> Params:
        """One agent's parameters: ``{encoder, dynamics, reward, critic, actor}``."""
        d_z, a_dim = self.cfg.latent_dim, self.spec.action_size
        obs = jnp.zeros((1, self.spec.obs_size))
        z, a, e = jnp.zeros((1, d_z)), jnp.zeros((1, a_dim)), jnp.zeros((1, self.msg_size))
        keys = jax.random.split(key, 5)
        return {
            "encoder": self._encoder.init(keys[0], obs)["params"],
            "dynamics": self._dynamics.init(keys[1], self._inputs(z, a, e))["params"],
            "reward": self._reward.init(keys[2], self._inputs(z, a, e))["params"],
            "critic": self._critic.init(keys[3], self._inputs(z, a, e))["params"],
            "actor": self._actor.init(keys[4], self._inputs(z, e))["params"],
        }

    def init_team(self, key: jax.Array) -> Params:
        """All agents' parameters, independently initialised, stacked on a leading axis (n,)."""
        return jax.vmap(self.init)(jax.random.split(key, self.spec.num_agents))

    # ----------------------------------------------------------------- methods
    def encode(self, p: Params, obs: jax.Array) -> jax.Array:
        """z = E(o): ``(..., O) -> (..., d_z)``."""
        return self._encoder.apply({"params": p["encoder"]}, obs)

    def next(self, p: Params, z: jax.Array, a: jax.Array, e: jax.Array) -> jax.Array:
        """ẑ' = D(z, a, e): ``(..., d_z), (..., A), (..., M) -> (..., d_z)``."""
        return self._dynamics.apply({"params": p["dynamics"]}, self._inputs(z, a, e))

    def reward_heads(self, p: Params, z: jax.Array, a: jax.Array, e: jax.Array) -> jax.Array:
        """Every reward head's logits R^k(z, a, e): ``-> (num_reward_heads, ..., num_bins)``
        (each head trained on the same targets, :func:`seqwm_jax.losses.reward_loss`)."""
        logits = self._reward.apply({"params": p["reward"]}, self._inputs(z, a, e))
        return logits[None] if self.cfg.num_reward_heads == 1 else logits

    def reward(self, p: Params, z: jax.Array, a: jax.Array, e: jax.Array) -> jax.Array:
        """Reward logits R(z, a, e): ``-> (..., num_bins)``; see :meth:`to_scalar`. With
        several heads, the log of their mean distribution (its expected bin is the mean of
        theirs)."""
        return self.mix_reward_heads(self.reward_heads(p, z, a, e))

    def mix_reward_heads(self, heads: jax.Array) -> jax.Array:
        """Reward heads' logits ``(num_reward_heads, ..., num_bins)`` to those of their equal
        mixture ``(..., num_bins)`` (one head: itself)."""
        if self.cfg.num_reward_heads == 1:
            return heads[0]
        return math.log_mean_probs(heads, axis=0)

    def reward_value(self, p: Params, z: jax.Array, a: jax.Array, e: jax.Array,
                     pessimism: float = 0.0) -> jax.Array:
        """Scalar reward the planner scores, ``-> (...,)``: :meth:`score_reward_heads`."""
        return self.score_reward_heads(self.reward_heads(p, z, a, e), pessimism)

    def score_reward_heads(self, heads: jax.Array, pessimism: float = 0.0) -> jax.Array:
        """Reward heads' logits ``(num_reward_heads, ..., num_bins)`` to the planner's scalar
        ``(...,)``: their mixture's :meth:`to_scalar` minus ``pessimism`` times the heads'
        standard deviation of theirs."""
        mixture = self.to_scalar(self.mix_reward_heads(heads))
        if pessimism == 0.0 or self.cfg.num_reward_heads == 1:
            return mixture
        return mixture - pessimism * jnp.std(self.to_scalar(heads), axis=0)

    def Q(self, critic: Params, z: jax.Array, a: jax.Array, e: jax.Array,
          dropout_key: jax.Array | None = None) -> jax.Array:  # noqa: N802
        """Critic logits of every head: ``-> (num_q, ..., num_bins)``.

        Takes the critic's parameters (online ``p["critic"]`` or the Polyak target) so that
        both share one method; ``dropout_key`` switches the first-layer dropout on.
        """
        train = dropout_key is not None
        rngs = {"dropout": dropout_key} if train else {}
        return self._critic.apply({"params": critic}, self._inputs(z, a, e), train, rngs=rngs)

    def q_value(self, critic: Params, z: jax.Array, a: jax.Array, e: jax.Array,
                key: jax.Array, reduce: str = "avg") -> jax.Array:
        """Scalar Q from two random heads, averaged ('avg', planning/actor) or min ('min',
        TD targets) as in TD-MPC2: ``-> (...,)``."""
        heads = math.two_distinct_heads(key, self.cfg.num_q)
        # Evaluate only the two drawn heads (their parameters gathered), not all num_q: the TD
        # target and the actor loss would otherwise spend num_q/2 times the critic FLOPs.
        pair = jax.tree.map(lambda x: x[heads], critic)
        logits = self._critic_pair.apply({"params": pair}, self._inputs(z, a, e))
        q = self.to_scalar(logits)
        return jnp.min(q, axis=0) if reduce == "min" else jnp.mean(q, axis=0)

    def pi(self, p: Params, z: jax.Array, e: jax.Array,
           key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Tanh-Gaussian actor: a ~ π(·|z, e), ``-> (..., A)`` and info (mean, log_prob,
        entropy estimate ``-log_prob``)."""
        out = self._actor.apply({"params": p["actor"]}, self._inputs(z, e))
        mu, log_std = jnp.split(out, 2, axis=-1)
        lo, hi = self.cfg.log_std_min, self.cfg.log_std_max
        log_std = lo + 0.5 * (hi - lo) * (jnp.tanh(log_std) + 1.0)
        eps = jax.random.normal(key, mu.shape)
        log_prob = math.gaussian_log_prob(eps, log_std)
        mean, action, log_prob = math.tanh_squash(mu, mu + eps * jnp.exp(log_std), log_prob)
        return action, {"mean": mean, "log_prob": log_prob, "log_std": log_std}

    def to_scalar(self, logits: jax.Array) -> jax.Array:
        """Discrete-regression logits ``(..., num_bins)`` to values ``(...,)`` (two-hot
        inverse, in the space of ``WorldModelConfig.two_hot_space``)."""
        inverse = math.two_hot_linear_inv if self._linear_two_hot else math.two_hot_inv
        return inverse(logits, self.cfg.num_bins, self.cfg.vmin, self.cfg.vmax)

    def soft_ce(self, logits: jax.Array, target: jax.Array) -> jax.Array:
        """Soft cross-entropy against the two-hot of ``target``: ``-> (...,)``."""
        return math.soft_ce(logits, target, self.cfg.num_bins, self.cfg.vmin, self.cfg.vmax,
                            linear=self._linear_two_hot)

    @property
    def _linear_two_hot(self) -> bool:
        return self.cfg.two_hot_space == "value"


def agent_params(team: Params, i: jax.Array | int) -> Params:
    """Agent ``i``'s slice of stacked team parameters (``i`` may be traced)."""
    return jax.tree.map(lambda x: x[i], team)
