"""experiments/reward_model.py: every stored transition becomes one window, variants parse."""

import jax.numpy as jnp
import numpy as np
import pytest

from experiments.reward_model import as_batch, parse_variant
from seqwm_jax import replay


def test_every_stored_transition_is_one_window_with_its_own_next_observation():
    buffer = replay.init(rows=4, num_envs=2, num_agents=3, obs_size=5, action_size=2)
    step = jnp.arange(4 * 2, dtype=jnp.float32).reshape(4, 2)  # transition id by (row, env)
    data = replay.Transitions(
        obs=jnp.broadcast_to(step[..., None, None], (4, 2, 3, 5)),
        action=jnp.broadcast_to(step[..., None, None], (4, 2, 3, 2)),
        reward=step, terminated=(step == 5).astype(jnp.float32),
        end=((step == 5) | (step == 6)).astype(jnp.float32),
        next_obs=jnp.broadcast_to(100 + step[..., None, None], (4, 2, 3, 5)))
    batch = as_batch(replay.insert(buffer, data))
    assert batch.obs.shape == (2, 8, 3, 5) and batch.action.shape == (1, 8, 3, 2)
    np.testing.assert_array_equal(batch.reward[0], np.arange(8))
    np.testing.assert_array_equal(batch.obs[1, :, 0, 0], 100 + np.arange(8))
    np.testing.assert_array_equal(np.nonzero(np.asarray(batch.terminated[0]))[0], [5])
    np.testing.assert_array_equal(np.nonzero(np.asarray(batch.truncated[0]))[0], [6])


def test_variants_are_typed_overrides():
    assert parse_variant("control") == {}
    assert parse_variant("update.reward_coef=1.0,model.two_hot_space=value") == {
        "update.reward_coef": 1.0, "model.two_hot_space": "value"}
    with pytest.raises(ValueError, match="--fresh"):
        parse_variant("model.mlp_dim")
