"""experiments/value_error.py: the realised returns, their unknown tails and the critic's
values at every executed step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.value_error import (
    calibration,
    calibration_rows,
    realised_returns,
    reward_error,
    step_predictions,
    unknown_tail,
)
from seqwm_jax.agent import make_agent
from seqwm_jax.config import preset
from seqwm_jax.world_model import EnvSpec


def test_returns_stop_at_each_episode_end():
    g = realised_returns(jnp.array([1.0, 2.0, 3.0, 4.0]), jnp.array([0.0, 1.0, 0.0, 1.0]), 0.5)
    np.testing.assert_allclose(g, [1 + 0.5 * 2, 2, 3 + 0.5 * 4, 4])


def test_unknown_tail_is_the_discount_beyond_a_time_out_and_zero_after_a_termination():
    alive = jnp.array([1.0, 1.0, 1.0, 0.0])
    timed_out = unknown_tail(jnp.zeros(4), alive, 0.5)
    np.testing.assert_allclose(timed_out, [0.5**3, 0.5**2, 0.5, 0.0])
    terminated = unknown_tail(jnp.array([0.0, 0.0, 1.0, 0.0]), alive, 0.5)
    np.testing.assert_array_equal(terminated, 0.0)


def test_calibration_reports_bias_error_and_correlation():
    q, g = np.array([1.0, 2.0, 3.0, 9.0]), np.array([0.0, 2.0, 4.0, 0.0])
    row = calibration(q, g, np.array([True, True, True, False]))
    assert row["steps"] == 3 and row["bias"] == 0.0 and row["mae"] == 2 / 3
    assert row["mean_q"] == 2.0 and abs(row["corr"] - 1.0) < 1e-9


def test_rows_split_by_position_steps_and_outcome():
    # 1 agent, 2 episodes (the first succeeds) of 2 steps; the second step of each has a
    # nonzero term; the last step's return is unknown.
    q = np.array([[[1.0, 2.0], [3.0, 4.0]]])
    r_hat, r = q - 1.0, np.zeros((2, 2))
    g = np.array([[0.0, 2.0], [3.0, 0.0]])
    exact = np.array([[True, True], [True, False]])
    succeeded = np.array([[True], [False]])
    on = np.array([[False, True], [False, True]])
    rows = calibration_rows(q, r_hat, r, g, exact, succeeded,
                            {"any": np.ones_like(on), "t != 0": on, "t = 0": ~on})
    key = lambda row: (row["term"], row["episodes"])  # noqa: E731
    got = {key(row): (row["steps"], row["bias"], row["reward_bias"]) for row in rows}
    assert got == {("any", "all"): (3, 1 / 3, 1.0), ("any", "success"): (2, 0.5, 0.5),
                   ("any", "failure"): (1, 0.0, 2.0), ("t != 0", "all"): (1, 0.0, 1.0),
                   ("t != 0", "success"): (1, 0.0, 1.0), ("t = 0", "all"): (2, 0.5, 1.0),
                   ("t = 0", "success"): (1, 1.0, 0.0), ("t = 0", "failure"): (1, 0.0, 2.0)}


def _random_steps(key, e, t):
    k_obs, k_act, k_rew = jax.random.split(key, 3)
    return {"obs": jax.random.normal(k_obs, (e, t + 1, 2, 6)),
            "action": jax.random.uniform(k_act, (e, t, 2, 2), minval=-1, maxval=1),
            "reward": jax.random.normal(k_rew, (e, t)), "terminated": jnp.zeros((e, t)),
            "truncated": jnp.zeros((e, t))}


def test_reward_error_is_against_the_kept_rewards():
    row = reward_error(np.array([1.0, 0.0, 5.0]), np.array([0.0, -2.0, 0.0]),
                       np.array([True, True, False]))
    assert row == {"reward_bias": 1.5, "reward_mae": 1.5, "mean_abs_r": 1.0}
    spread = reward_error(np.zeros(3), np.zeros(3), np.array([True, True, False]),
                          spread=np.array([0.2, 0.4, 9.0]))["reward_spread"]
    assert spread == pytest.approx(0.3)


def _perturbed(params, seed: int, scale: float):
    """Every leaf plus ``scale`` times standard normal noise, drawn on the host: with
    jax.random each leaf shape compiled its own sampler (17 programs, 12 s on 2 cores)."""
    rng = np.random.default_rng(seed)
    noise = lambda x: np.float32(scale) * rng.standard_normal(x.shape, np.float32)  # noqa: E731
    return jax.tree.map(lambda x: np.asarray(x) + noise(x), params)


def test_step_predictions_are_those_of_each_step_alone():
    # One horizon-1 window per executed step: a step's Q and R̂ must not depend on which other steps
    # share the batch (a reshaping mistake would mix steps, episodes or agents). Two batches of
    # one shape (one compilation) share only step 1 of episode 1.
    spec = EnvSpec(num_agents=2, obs_size=6, action_size=2, episode_length=50)
    cfg = preset("smoke")
    wm, agent = make_agent(cfg, spec, jax.random.key(0))
    # A fresh critic's output layer is zero (Q = 0 everywhere): shift every parameter.
    params = _perturbed(agent.params, 2, 0.1)
    e, t, key = 2, 3, jax.random.key(1)
    steps, others = _random_steps(jax.random.key(3), e, t), _random_steps(jax.random.key(4), e, t)
    shared = {k: v.at[1, 1].set(steps[k][1, 1]) for k, v in others.items() if k != "obs"}
    shared["obs"] = others["obs"].at[1, 1:3].set(steps["obs"][1, 1:3])
    pred = step_predictions(wm, cfg.update, params, steps, key)
    pred_shared = step_predictions(wm, cfg.update, params, shared, key)
    changed = [0, 1, 2, 3, 5]  # every other (episode, step), flattened
    for name in ("q", "reward"):
        x, x_shared = np.asarray(pred[name]), np.asarray(pred_shared[name])
        assert x.shape == (2, e, t), name
        np.testing.assert_allclose(x_shared[:, 1, 1], x[:, 1, 1], rtol=1e-5, atol=1e-6)
        flat, flat_shared = x.reshape(2, -1)[:, changed], x_shared.reshape(2, -1)[:, changed]
        assert np.abs(flat_shared - flat).min() > 1e-4, name
        assert np.abs(flat - x[:, 1, 1:2]).min() > 1e-4, name  # steps do differ
