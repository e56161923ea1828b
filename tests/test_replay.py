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


def test_windows_cross_terminations_but_not_time_outs_nor_the_write_head():
    buf = replay.init(rows=8, num_envs=2, num_agents=1, obs_size=2, action_size=1)
    buf = replay.insert(buf, _chunk(0, 4, 2))
    buf = replay.insert(buf, _chunk(4, 4, 2, ends={(1, 0): "trunc", (1, 1): "term"}))  # time 5
    buf = replay.insert(buf, _chunk(8, 4, 2))  # rows 0..3 now hold times 8..11
    valid = np.asarray(replay.valid_starts(buf, 3))
    # Chronological times 4..11 are stored; windows of 3 may start at times 4..9, must not hold
    # a time-out before their last transition (env 0's at time 5) and must not run over the
    # head (time 11+). Env 1's termination at time 5 may lie anywhere in a window.
    times = np.asarray(buf.data.reward)
    for r in range(8):
        for e in range(2):
            t0 = int(times[r, e])
            cut_off = e == 0 and 5 in (t0, t0 + 1)
            assert valid[r, e] == (t0 <= 9 and not cut_off), (r, e, t0)


def test_sampled_windows_are_consecutive_and_hold_the_true_final_obs():
    buf = replay.init(rows=16, num_envs=3, num_agents=1, obs_size=2, action_size=1)
    buf = replay.insert(buf, _chunk(0, 8, 3, ends={(3, 0): "trunc", (5, 2): "term"}))
    batch = replay.sample(buf, jax.random.key(0), 512, 3)
    assert batch.obs.shape == (4, 512, 1, 2) and batch.action.shape == (3, 512, 1, 1)
    obs = np.asarray(batch.obs[:, :, 0])
    t, env = obs[..., 0], obs[0, :, 1]
    t0 = t[0].astype(int)
    term = np.asarray(batch.terminated)
    for h in range(3):
        # o_{h+1} is transition h's own next observation: the true final one (-1000 - time)
        # where an episode ends at h, the next time step everywhere else.
        ends_at_h = ((t0 + h == 3) & (env == 0)) | ((t0 + h == 5) & (env == 2))
        np.testing.assert_array_equal(t[h + 1], np.where(ends_at_h, -1000.0 - (t0 + h),
                                                         t0 + h + 1))
        np.testing.assert_array_equal(term[h], ((t0 + h == 5) & (env == 2)).astype(np.float32))
    # Env 0's time-out only at a window's last transition; env 2's termination anywhere.
    assert not np.any((env == 0) & np.isin(t0, [2, 3]))
    assert np.any((env == 2) & (t0 == 3)) and np.any((env == 2) & (t0 == 5))
    # Every valid (start, env) is drawn: 3 envs x 6 starts minus env 0's two cut-off ones.
    starts = set(zip(t0, env.astype(int), strict=True))
    assert len(starts) == 18 - 2
