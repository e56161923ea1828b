"""experiments/reward_model.py: every stored transition becomes one window, variants parse,
errors split at the threshold, and a probe fits what its inputs determine."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.reward_model import (
    as_batch,
    ensemble_errors,
    parse_variant,
    probe_errors,
    split_errors,
)
from seqwm_jax import replay
from seqwm_jax.types import Batch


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
    half = as_batch(replay.insert(buffer, jax.tree.map(lambda x: x[:2], data)))
    np.testing.assert_array_equal(half.reward[0], np.arange(4))  # empty rows are left out


def test_variants_are_typed_overrides():
    assert parse_variant("control") == {}
    assert parse_variant("update.reward_coef=1.0,model.two_hot_space=value") == {
        "update.reward_coef": 1.0, "model.two_hot_space": "value"}
    with pytest.raises(ValueError, match="--fresh"):
        parse_variant("model.mlp_dim")


def test_split_errors_separate_the_steps_below_the_threshold():
    r = np.array([-2.0, 0.0, -3.0, 1.0])
    r_hat = np.array([[-1.0, 0.0, -2.0, 1.0], [-2.0, 0.5, -3.0, 0.5]])  # (n = 2, N = 4)
    out = split_errors(r_hat, r, threshold=-1.0)
    assert out["r < -1"]["steps"] == 2 and out["r < -1"]["mean_r"] == -2.5
    np.testing.assert_allclose(out["r < -1"]["bias"], [1.0, 0.0])
    np.testing.assert_allclose(out["r >= -1"]["mae"], [0.0, 0.5])
    assert split_errors(r_hat, r, threshold=-5.0)["r < -5"]["bias"] is None


def contact_batch(key, shift=0.0):
    """r = -2 where the first observation coordinate is positive: a learnable 'contact' that
    agent 0 sees; ``shift`` moves the other coordinates off the unit Gaussian."""
    obs = jax.random.normal(key, (2, 256, 2, 3)) + shift * jnp.array([0.0, 1.0, 1.0])
    reward = jnp.where(obs[0, :, 0, 0] > 0, -2.0, 0.0)
    return Batch(obs=obs, action=jnp.zeros((1, 256, 2, 1)), reward=reward[None],
                 terminated=jnp.zeros((1, 256)), truncated=jnp.zeros((1, 256)))


def test_a_probe_fits_a_contact_penalty_that_its_inputs_determine():
    """The probe fits it on its training data and on unseen data from the same distribution."""
    batch = contact_batch
    out = probe_errors(batch(jax.random.key(0)), batch(jax.random.key(1)), width=32,
                       steps=400, threshold=-1.0)
    assert abs(out["fit"]["r < -1"]["bias"][0]) < 0.3, out["fit"]
    assert abs(out["r < -1"]["bias"][0]) < 0.5, out
    assert out["r < -1"]["mae"][0] < out["r < -1"]["mae"][1], out  # agent 1 cannot see it


def test_probe_ensemble_disagrees_more_off_its_training_distribution():
    """Members agree where they were fitted and drift apart on observations moved 6 standard
    deviations away. (Scaling the observations instead would not do: the first LayerNorm
    divides the scale out.)"""
    out = ensemble_errors(contact_batch(jax.random.key(0)), contact_batch(jax.random.key(1), 6.0),
                          width=32, steps=400, members=4, threshold=-1.0)
    fit_std = np.mean([v[0] for v in out["fit"]["std"].values()])
    test_std = np.mean([v[0] for v in out["std"].values()])
    assert test_std > 2 * fit_std, (fit_std, test_std)
    assert len(out["std_error_corr"]) == 2 and out["members"] == 4
