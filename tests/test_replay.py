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


def test_windows_cross_episode_ends_but_never_the_write_head():
    buf = replay.init(rows=8, num_envs=2, num_agents=1, obs_size=2, action_size=1)
    buf = replay.insert(buf, _chunk(0, 4, 2))
    buf = replay.insert(buf, _chunk(4, 4, 2, ends={(1, 0): "trunc", (1, 1): "term"}))  # time 5
    buf = replay.insert(buf, _chunk(8, 4, 2))  # rows 0..3 now hold times 8..11
    # Chronological times 4..11 are stored; windows of 3 start at times 4..9 (never running
    # over the head, time 11+), in both envs, across the time-out and the termination alike.
    batch = replay.sample(buf, jax.random.key(1), 1024, 3)
    t = np.asarray(batch.reward)
    assert set(t[0].astype(int)) == set(range(4, 10))
    np.testing.assert_array_equal(t, t[:1] + np.arange(3)[:, None])  # consecutive in time
    empty = replay.init(rows=8, num_envs=2, num_agents=1, obs_size=2, action_size=1)
    short = replay.insert(empty, _chunk(0, 4, 2))  # 4 rows: windows of 5 cannot start yet
    np.testing.assert_array_equal(replay.sample(short, jax.random.key(2), 8, 5).reward[0], 0)


def test_sampled_windows_hold_the_true_final_obs_and_the_kind_of_each_end():
    buf = replay.init(rows=16, num_envs=3, num_agents=1, obs_size=2, action_size=1)
    buf = replay.insert(buf, _chunk(0, 8, 3, ends={(3, 0): "trunc", (5, 2): "term"}))
    batch = replay.sample(buf, jax.random.key(0), 512, 3)
    assert batch.obs.shape == (4, 512, 1, 2) and batch.action.shape == (3, 512, 1, 1)
    obs = np.asarray(batch.obs[:, :, 0])
    t, env = obs[..., 0], obs[0, :, 1]
    t0 = t[0].astype(int)
    term, trunc = np.asarray(batch.terminated), np.asarray(batch.truncated)
    for h in range(3):
        # o_{h+1} is transition h's own next observation: the true final one (-1000 - time)
        # where an episode ends at h, the next time step everywhere else.
        cut_at_h, term_at_h = (t0 + h == 3) & (env == 0), (t0 + h == 5) & (env == 2)
        np.testing.assert_array_equal(t[h + 1], np.where(cut_at_h | term_at_h,
                                                         -1000.0 - (t0 + h), t0 + h + 1))
        np.testing.assert_array_equal(term[h], term_at_h.astype(np.float32))
        np.testing.assert_array_equal(trunc[h], cut_at_h.astype(np.float32))
    np.testing.assert_array_equal(batch.ended, np.maximum(term, trunc))
    # Every (start, env) is drawn: 3 envs x 6 starts, the time-out and termination inside.
    starts = set(zip(t0, env.astype(int), strict=True))
    assert len(starts) == 18
