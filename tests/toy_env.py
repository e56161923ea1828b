"""A tiny pure-JAX cooperative task on the envs_mjx interface, for fast trainer tests.

Rendezvous: ``n`` point agents in the plane must *both* reach one goal. Each agent sees its own
goal offset and the other agents' offsets (ego-centric, no rotation); actions are velocities.
The team reward is the negative mean distance to the goal plus a bonus while everybody is
there, so an agent that stops early does not make the team succeed. Random actions almost never
succeed; a competent controller succeeds within a few steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.base import EnvState


class Rendezvous:
    def __init__(self, num_agents: int = 2, episode_length: int = 25, speed: float = 0.15,
                 radius: float = 0.15, auto_reset: bool = True):
        self.num_agents, self.action_size = num_agents, 2
        self.obs_size = 2 + 2 * (num_agents - 1)
        self.episode_length, self.dt = episode_length, 0.1
        self.speed, self.radius, self.auto_reset = speed, radius, auto_reset

    def _observe(self, pos: jax.Array, goal: jax.Array) -> jax.Array:
        rel_goal = goal[None] - pos  # (n, 2)
        others = pos[None, :, :] - pos[:, None, :]  # (n, n, 2)
        mask = ~np.eye(self.num_agents, dtype=bool)  # static: boolean indexing needs it
        others = others[mask].reshape(self.num_agents, -1)
        return jnp.concatenate([rel_goal, others], axis=-1)

    def reset(self, key: jax.Array) -> EnvState:
        k_pos, k_goal, rng = jax.random.split(key, 3)
        pos = jax.random.uniform(k_pos, (self.num_agents, 2), minval=-1.0, maxval=1.0)
        goal = jax.random.uniform(k_goal, (2,), minval=-0.5, maxval=0.5)
        obs = self._observe(pos, goal)
        zero = jnp.zeros((), jnp.float32)
        info = {"rng": rng, "step": jnp.zeros((), jnp.int32), "success": zero, "goal": goal}
        if self.auto_reset:
            info["final_obs"] = obs
        return EnvState(data=pos, obs=obs, reward=zero, done=zero, truncated=zero, info=info,
                        metrics={"distance": zero, "together": zero, "nonfinite_actions": zero})

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        pos = state.data + self.speed * action
        goal = state.info["goal"]
        dist = jnp.linalg.norm(pos - goal[None], axis=-1)
        together = jnp.all(dist < self.radius).astype(jnp.float32)
        reward = -dist.mean() + together
        step = state.info["step"] + 1
        truncated = (step >= self.episode_length).astype(jnp.float32)
        obs = self._observe(pos, goal)
        # `success` is sticky within an episode; step 0 marks a fresh one (after auto-reset).
        prev = jnp.where(state.info["step"] == 0, 0.0, state.info["success"])
        info = dict(state.info, step=step, success=jnp.maximum(prev, together))
        nxt = EnvState(data=pos, obs=obs, reward=reward, done=jnp.zeros((), jnp.float32),
                       truncated=truncated, info=info,
                       metrics={"distance": -dist.mean(), "together": together,
                                "nonfinite_actions": jnp.zeros((), jnp.float32)})
        if not self.auto_reset:
            return nxt
        rng, k_reset = jax.random.split(state.info["rng"])
        fresh = self.reset(k_reset)
        pick = lambda a, b: jnp.where(truncated > 0, a, b)  # noqa: E731
        info = jax.tree.map(pick, fresh.info, dict(info, rng=rng))
        info["final_obs"] = obs
        info["success"] = nxt.info["success"]
        return nxt.replace(data=pick(fresh.data, pos), obs=pick(fresh.obs, obs), info=info)
