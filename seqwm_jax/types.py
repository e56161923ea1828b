"""Data types shared by the replay buffer and the sequential update."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Batch:
    """A batch of ``B`` team sub-trajectories, time-major, as the update consumes it.

    Each sub-trajectory holds ``T = horizon + n_step - 1`` consecutive transitions of one env.
    Its first episode may end anywhere inside it, by a termination or a time-out; the steps
    after that (the next episode's) are masked out of every loss (``losses.live_mask``), and
    the n-step targets stop at the end (``losses.n_step_td_target``).

    obs:        (T+1, B, n, O) per-agent observations ``o_0 .. o_T``; ``obs[t+1]`` is the true
                next observation of ``action[t]``: after the step where an episode ends it is
                the episode's true final observation (the env's ``info["final_obs"]``),
                never the observation after an auto-reset.
    action:     (T, B, n, A)   the executed actions ``a_t`` (in [-1, 1]).
    reward:     (T, B)         the team reward ``r_t`` received for ``(o_t, a_t)``.
    terminated: (T, B)         float 1.0 where ``o_{t+1}`` is a true terminal state (TD targets
                do not bootstrap from it), else 0.0. A time-out is *not* a termination: it is
                0 there, and the targets bootstrap through the final observation.
    truncated:  (T, B)         float 1.0 where the episode was cut off by its time limit at
                ``t`` (``o_{t+1}`` is its true final observation, not terminal), else 0.0.

    All floating point (float32). Leading shapes are static, so a jitted update traces once.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array

    @property
    def ended(self) -> jax.Array:
        """(T, B) 1.0 where the episode ended at ``t``, by a termination or a time-out."""
        return jnp.maximum(self.terminated, self.truncated)

    @property
    def length(self) -> int:
        """T, the number of transitions."""
        return self.action.shape[0]

    @property
    def batch_size(self) -> int:
        return self.action.shape[1]
