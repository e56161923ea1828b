"""Device replay buffer: ring insertion, window validity, true final observations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from seqwm_jax import replay


def _chunk(step0: int, rows: int, envs: int, ends: dict[tuple[int, int], str] | None = None):
    """Rows whose obs encode (time, env) so sampled windows can be checked exactly."""
    t = np.arange(step0, step0 + rows, dtype=np.float32)[:, None] * np.ones((1, envs), np.float32)
    e = np.ones((rows, 1), np.float32) * np.arange(envs, dtype=np.float32)[None, :]
    obs = np.stack([t, e], -1)[:, :, None, :]  # (S, E, n=1, O=2)
    next_obs = obs.copy()
    next_obs[..., 0] += 1.0
    end = np.zeros((rows, envs), np.float32)
    term = np.zeros((rows, envs), np.float32)
    for (row, env), kind in (ends or {}).items():
        end[row, env] = 1.0
        term[row, env] = 1.0 if kind == "term" else 0.0
        next_obs[row, env, 0, 0] = -1000.0 - row  # the true final obs differs from a reset obs
    return replay.Transitions(
        obs=jnp.asarray(obs), action=jnp.asarray(obs[..., :1]), reward=jnp.asarray(t),
        terminated=jnp.asarray(term), end=jnp.asarray(end), next_obs=jnp.asarray(next_obs))


def test_buffer_rows_is_a_multiple_of_the_chunk():
    assert replay.buffer_rows(1000, 8, 10) % 10 == 0
    assert replay.buffer_rows(10, 8, 10) == 20  # at least two chunks


def test_insert_wraps_and_counts():
    buf = replay.init(rows=8, num_envs=2, num_agents=1, obs_size=2, action_size=1)
    for i in range(3):
        buf = replay.insert(buf, _chunk(4 * i, 4, 2))
    assert int(buf.head) == 4 and int(buf.filled) == 8
    # The oldest chunk (times 0..3) was overwritten by times 8..11.
    np.testing.assert_array_equal(np.asarray(buf.data.reward[:, 0]), [8, 9, 10, 11, 4, 5, 6, 7])
    with pytest.raises(ValueError, match="does not divide"):
        replay.insert(buf, _chunk(0, 3, 2))


def test_windows_never_cross_episode_ends_or_the_write_head():
    buf = replay.init(rows=8, num_envs=2, num_agents=1, obs_size=2, action_size=1)
    buf = replay.insert(buf, _chunk(0, 4, 2, ends={(1, 0): "trunc"}))
    buf = replay.insert(buf, _chunk(4, 4, 2, ends={(1, 1): "term"}))  # time 5, env 1
    buf = replay.insert(buf, _chunk(8, 4, 2))  # rows 0..3 now hold times 8..11
    valid = np.asarray(replay.valid_starts(buf, 3))
    # Chronological times 4..11 are stored; windows of 3 may start at times 4..9, must not have
    # an episode end before their last transition, and must not run over the head (time 11+).
    times = np.asarray(buf.data.reward)
    for r in range(8):
        for e in range(2):
            t0 = times[r, e]
            ends = [(t, e) for t in range(int(t0), int(t0) + 2)]
            crosses = (5, 1) in ends  # the termination at time 5 in env 1
            assert valid[r, e] == (t0 <= 9 and not crosses), (r, e, t0)


def test_sampled_windows_are_consecutive_and_end_in_the_true_final_obs():
    buf = replay.init(rows=16, num_envs=3, num_agents=1, obs_size=2, action_size=1)
    buf = replay.insert(buf, _chunk(0, 8, 3, ends={(3, 0): "trunc", (5, 2): "term"}))
    batch = replay.sample(buf, jax.random.key(0), 512, 3)
    assert batch.obs.shape == (4, 512, 1, 2) and batch.action.shape == (3, 512, 1, 1)
    obs = np.asarray(batch.obs[:, :, 0])
    t, env = obs[..., 0], obs[0, :, 1]
    ends_here = (obs[-1, :, 0] < -900)
    # Consecutive times within one env, except a true final obs closing the window.
    np.testing.assert_array_equal(t[1:3], t[0:2] + 1)
    assert np.all((t[3] == t[2] + 1) | ends_here)
    # An episode end only at the last transition: those windows close with the final obs.
    last_t = t[2]
    expected_ends = ((last_t == 3) & (env == 0)) | ((last_t == 5) & (env == 2))
    np.testing.assert_array_equal(ends_here, expected_ends)
    term = np.asarray(batch.terminated)
    np.testing.assert_array_equal(term[-1], ((last_t == 5) & (env == 2)).astype(np.float32))
    assert term[:-1].sum() == 0
    # Every valid (start, env) is drawn: 3 envs x 6 starts minus the crossing ones.
    starts = set(zip(t[0].astype(int), env.astype(int), strict=True))
    assert len(starts) == 18 - 2 - 2
