"""The message e^i: one fixed-length slot per agent (paper §4.1, App. A.1 S1).

Slot ``j`` carries agent ``j``'s predicted next latent and its action; a 0/1 ``mask`` marks the
filled slots and is part of the network input. Empty slots (the agent itself, its successors,
dropped messages) are zero. Everything that crosses the channel is ``stop_gradient``-ed when it
is turned into a network input, so no loss flows between agents.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Message:
    """Slots of a message; any leading batch shape ``...``.

    latent: (..., n, d_z) predicted next latents ẑ^j_{t+1}.
    action: (..., n, A)   actions a^j_t.
    mask:   (..., n)      1 where slot j is filled.
    """

    latent: jax.Array
    action: jax.Array
    mask: jax.Array

    @property
    def num_agents(self) -> int:
        return self.mask.shape[-1]


def message_size(num_agents: int, latent_dim: int, action_size: int) -> int:
    """Width of the flattened network input: n (d_z + A) slot features plus the n-wide mask."""
    return num_agents * (latent_dim + action_size + 1)


def empty(num_agents: int, latent_dim: int, action_size: int,
          batch_shape: tuple[int, ...] = ()) -> Message:
    """An all-empty message (the first agent's e^1 = ∅)."""
    return Message(
        latent=jnp.zeros((*batch_shape, num_agents, latent_dim)),
        action=jnp.zeros((*batch_shape, num_agents, action_size)),
        mask=jnp.zeros((*batch_shape, num_agents)),
    )


def write(msg: Message, slot: jax.Array | int, latent: jax.Array, action: jax.Array) -> Message:
    """Fills ``slot`` (int, may be traced) with ``latent (..., d_z)`` and ``action (..., A)``."""
    hit = jax.nn.one_hot(slot, msg.num_agents, dtype=msg.mask.dtype)  # (n,)
    put = lambda old, new: jnp.where(hit[:, None] > 0, new[..., None, :], old)  # noqa: E731
    return Message(
        latent=put(msg.latent, latent),
        action=put(msg.action, action),
        mask=jnp.maximum(msg.mask, jnp.broadcast_to(hit, msg.mask.shape)),
    )


def keep(msg: Message, keep_mask: jax.Array) -> Message:
    """Empties the slots where ``keep_mask (..., n)`` is 0 (dropped links)."""
    mask = msg.mask * keep_mask
    return Message(msg.latent * mask[..., None], msg.action * mask[..., None], mask)


def as_input(msg: Message) -> jax.Array:
    """Flattens to the network input ``(..., n (d_z + A + 1))``, zero in empty slots, detached."""
    msg = jax.tree.map(jax.lax.stop_gradient, msg)
    m = msg.mask[..., None]
    slots = jnp.concatenate([msg.latent * m, msg.action * m], axis=-1)
    return jnp.concatenate([slots.reshape(*slots.shape[:-2], -1), msg.mask], axis=-1)
