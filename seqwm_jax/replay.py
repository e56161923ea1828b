"""Device replay buffer: a ring of synchronous env streams, sampled as sub-trajectories.

Layout: every array is ``(L, E, ...)`` — ``L`` rows of time for each of ``E`` parallel
environments, written one chunk of rows at a time (all envs step together). Each row is one team
transition ``(o_t, a_t, r_t, term_t, end_t, o'_t)`` where ``o'_t`` is the *true* next observation
(the env's ``info["final_obs"]``), so an episode's last transition never points at a reset
observation. A sub-trajectory of ``T`` transitions starting at row ``r`` is valid when its rows
are written and consecutive in time (it does not run over the write head); sampling is uniform
over all valid (row, env) starts.

A window may run past the end of an episode, a termination or a time-out: the update masks
what follows it (:func:`seqwm_jax.losses.live_mask`) and stops its n-step returns there
(:func:`seqwm_jax.losses.n_step_td_target`, bootstrapping from the true final observation
after a time-out). Were such windows refused, the last ``T - 1`` steps of every episode would
start no window: with the paper's ``n_step = 20`` the success that ends a PushBox episode
would lie beyond the rollout horizon of every window that holds it (the reward model would
never see it), and the last 19 of every 150-step episode that times out would be in no loss.

The env axis ``E`` is the natural axis to shard over devices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from seqwm_jax.types import Batch


@struct.dataclass
class Transitions:
    """A chunk of ``S`` rows of transitions for ``E`` envs (time-major)."""

    obs: jax.Array  # (S, E, n, O)
    action: jax.Array  # (S, E, n, A)
    reward: jax.Array  # (S, E)
    terminated: jax.Array  # (S, E) 1 on a true termination
    end: jax.Array  # (S, E) 1 where the episode ended (termination or time-out)
    next_obs: jax.Array  # (S, E, n, O) true next observation


@struct.dataclass
class ReplayBuffer:
    """Ring-buffer storage plus its write head; ``filled`` rows (<= L) hold data."""

    data: Transitions  # arrays of shape (L, E, ...)
    head: jax.Array  # () int32, next row to write
    filled: jax.Array  # () int32, rows written so far, capped at L

    @property
    def rows(self) -> int:
        return self.data.reward.shape[0]

    @property
    def num_envs(self) -> int:
        return self.data.reward.shape[1]


def buffer_rows(capacity: int, num_envs: int, chunk: int) -> int:
    """Rows ``L`` for ``capacity`` transitions over ``num_envs`` envs, a multiple of ``chunk``
    so that a chunk never wraps around the ring (at least two chunks)."""
    rows = max(capacity // num_envs, 2 * chunk)
    return rows - rows % chunk


def init(rows: int, num_envs: int, num_agents: int, obs_size: int,
         action_size: int) -> ReplayBuffer:
    """An empty buffer of ``rows x num_envs`` transitions (float32 storage)."""
    def zeros(*shape: int) -> jax.Array:
        return jnp.zeros((rows, num_envs, *shape), jnp.float32)

    data = Transitions(
        obs=zeros(num_agents, obs_size), action=zeros(num_agents, action_size),
        reward=zeros(), terminated=zeros(), end=zeros(), next_obs=zeros(num_agents, obs_size),
    )
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def insert(buffer: ReplayBuffer, chunk: Transitions) -> ReplayBuffer:
    """Writes ``chunk`` (S rows) at the head. ``S`` must divide ``L`` (see :func:`buffer_rows`)."""
    size = chunk.reward.shape[0]
    if buffer.rows % size:
        raise ValueError(f"chunk of {size} rows does not divide the buffer's {buffer.rows} rows")
    data = jax.tree.map(
        lambda store, new: jax.lax.dynamic_update_slice_in_dim(store, new.astype(store.dtype),
                                                               buffer.head, axis=0),
        buffer.data, chunk)
    return ReplayBuffer(data, (buffer.head + size) % buffer.rows,
                        jnp.minimum(buffer.filled + size, buffer.rows))


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int, length: int) -> Batch:
    """Samples ``batch_size`` sub-trajectories of ``length`` transitions, uniformly over the
    valid starts (every written row that is ``length`` rows or more behind the write head, in
    every env), as a time-major :class:`~seqwm_jax.types.Batch`:
    obs ``(length+1, B, n, O)``, action ``(length, B, n, A)``, reward/terminated/truncated
    ``(length, B)``.

    The caller must ensure a valid start exists (the trainer seeds the buffer with at least
    one full window per env first); with none, windows start at the oldest row.
    """
    k_start, k_env = jax.random.split(key)
    oldest = (buffer.head - buffer.filled) % buffer.rows
    num_starts = jnp.maximum(buffer.filled - length + 1, 1)
    age = jax.random.randint(k_start, (batch_size,), 0, num_starts)
    start = (oldest + age) % buffer.rows
    env = jax.random.randint(k_env, (batch_size,), 0, buffer.num_envs)
    rows = (start[None, :] + jnp.arange(length)[:, None]) % buffer.rows  # (T, B)
    take = lambda x: x[rows, env[None, :]]  # noqa: E731  (T, B, ...)
    d = buffer.data
    # o_{t+1} is each transition's own next observation: the true final one where an episode
    # ends inside the window, equal to the next row's o_t everywhere else.
    obs = jnp.concatenate([take(d.obs)[:1], take(d.next_obs)], axis=0)
    terminated = take(d.terminated)
    return Batch(obs=obs, action=take(d.action), reward=take(d.reward), terminated=terminated,
                 truncated=take(d.end) * (1.0 - terminated))
