"""Losses and the jitted sequential update (paper §4.1, Eq. 3-5; SPEC §2.2).

Most tests share one compiled ``update`` (seq mode) on a small synthetic 2-agent system in which
agent 1's next state depends strongly on agent 0's action (not on anything agent 1 observes);
the last test trains seq, dec and cen models on it (the paper's Fig. 6 in miniature).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import FAST_COMPILE

from seqwm_jax import agent as A
from seqwm_jax import losses
from seqwm_jax.config import Config, PlannerConfig, UpdateConfig, WorldModelConfig
from seqwm_jax.planner import init_planner_state, plan
from seqwm_jax.types import Batch
from seqwm_jax.world_model import EnvSpec, WorldModel

SPEC = EnvSpec(num_agents=2, obs_size=4, action_size=2, episode_length=50)
UCFG = UpdateConfig(batch_size=64, horizon=3, lr=3e-3)
T = UCFG.horizon + UCFG.n_step - 1


def model_cfg(mode: str) -> WorldModelConfig:
    return WorldModelConfig(latent_dim=16, mlp_dim=32, num_q=2, num_bins=41, message_mode=mode)


# ---------------------------------------------------------------- synthetic system
def simulate(rng: np.random.Generator, batch: int, steps: int = T) -> Batch:
    """Two agents with states s^0, s^1 in R^2 and random actions in [-1, 1]^2:

        s^0' = 0.8 s^0 + 0.3 a^0
        s^1' = 0.5 s^1 + 0.6 a^0 + (0, 0.3) * a^1      (driven by agent 0's action)
        r    = 2 s^1'_x

    Both agents observe both states (o^0 = (s^0, s^1), o^1 = (s^1, s^0)); agent 0's action is
    i.i.d., so agent 1 can predict its next state and the reward only from the message.
    """
    s = rng.uniform(-1, 1, (batch, 2, 2))
    a = rng.uniform(-1, 1, (steps, batch, 2, 2))
    states, rewards = [s], []
    for t in range(steps):
        s0 = 0.8 * s[:, 0] + 0.3 * a[t, :, 0]
        s1 = 0.5 * s[:, 1] + 0.6 * a[t, :, 0] + np.array([0.0, 0.3]) * a[t, :, 1]
        s = np.stack([s0, s1], axis=1)
        states.append(s)
        rewards.append(2.0 * s1[:, 0])
    st = np.stack(states)  # (T+1, B, 2, 2)
    obs = np.stack([np.concatenate([st[:, :, 0], st[:, :, 1]], -1),
                    np.concatenate([st[:, :, 1], st[:, :, 0]], -1)], axis=2)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Batch(obs=f32(obs), action=f32(a), reward=f32(np.stack(rewards)),
                 terminated=jnp.zeros((steps, batch), jnp.float32),
                 truncated=jnp.zeros((steps, batch), jnp.float32))


@functools.cache
def world_model(mode: str) -> WorldModel:
    return WorldModel(model_cfg(mode), SPEC)


@pytest.fixture(scope="module")
def state0():
    """The initial team state; it does not depend on the message mode, so every mode's model
    starts from the same parameters (and make_agent compiles once)."""
    wm, state = A.make_agent(Config(model=model_cfg("seq"), update=UCFG), SPEC,
                             jax.random.key(0))
    assert wm == world_model("seq")
    return state


def test_make_agent_also_traces_inside_another_program(state0):
    # Its init is compiled as a top-level program of its own (agent.jit_once); traced by a
    # caller (eval_shape, jit) it must give the same state as the compiled call.
    cfg = Config(model=model_cfg("seq"), update=UCFG)
    traced = jax.eval_shape(lambda k: A.make_agent(cfg, SPEC, k)[1], jax.random.key(0))
    shape = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype), tree)  # noqa: E731
    assert shape(traced) == shape(state0)


@pytest.fixture(scope="module")
def batch():
    return simulate(np.random.default_rng(0), UCFG.batch_size)


# For programs that a test runs a few times: compiled without backend optimisation (3.5 s
# instead of 14 s on 2 cores, each run 4x slower). The seq / dec / cen programs of UCFG, which
# the Fig. 6 test runs 300 times each, are the library's `update`.
fast_update = jax.jit(A.update.__wrapped__, static_argnums=(0, 1), compiler_options=FAST_COMPILE)


def run(mode: str, state, batch, key, ucfg: UpdateConfig = UCFG):
    update = A.update if ucfg == UCFG else fast_update
    return update(world_model(mode), ucfg, state, batch, key)


def agent_slice(tree, i):
    return jax.tree.map(lambda x: np.asarray(x[i]), tree)


def trees_equal(a, b) -> bool:
    return all(np.array_equal(x, y)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _scale_row(x, i: int, factor: float) -> np.ndarray:
    """``x`` with row ``i`` (agent i's slice) times ``factor``, on the host: an eager
    ``.at[i].multiply`` compiles a scatter per leaf shape."""
    y = np.array(x)
    y[i] *= factor
    return y


def key_with_first_agent(first: int) -> jax.Array:
    """A key whose random order starts with ``first`` (the update draws the permutation from
    the first of three subkeys)."""
    for seed in range(100):
        key = jax.random.key(seed)
        if int(jax.random.permutation(jax.random.split(key, 3)[0], 2)[0]) == first:
            return key
    raise AssertionError


# ----------------------------------------------------------------------- loss terms
def test_n_step_td_target_hand_computed():
    reward = jnp.array([[1.0], [2.0], [3.0], [4.0]])  # T = 4 = H + n - 1 with H = 2, n = 3
    boot = jnp.array([[10.0], [20.0]])  # target values at z_{t+m_t}
    none = jnp.zeros((4, 1))
    g = losses.n_step_td_target(reward, none, none, boot, 0.5, 3)
    np.testing.assert_allclose(g[:, 0], [1 + 1 + 0.75 + 1.25, 2 + 1.5 + 1 + 2.5])
    term = none.at[2].set(1.0)  # o_3 terminal: no reward after it, no bootstrap through it
    g = losses.n_step_td_target(reward, term, none, boot, 0.5, 3)
    np.testing.assert_allclose(g[:, 0], [1 + 1 + 0.75, 2 + 1.5])
    cut = none.at[1].set(1.0)  # a time-out at t = 1: no reward after it, bootstrap at o_2
    g = losses.n_step_td_target(reward, none, cut, boot, 0.5, 3)
    np.testing.assert_allclose(g[:, 0], [1 + 1 + 0.25 * 10, 2 + 0.5 * 20])
    g1 = losses.n_step_td_target(reward[:2], jnp.array([[0.0], [1.0]]), none[:2], boot, 0.9, 1)
    np.testing.assert_allclose(g1[:, 0], [1 + 0.9 * 10, 2])
    with pytest.raises(ValueError, match="horizon \\+ n_step - 1"):
        losses.n_step_td_target(reward, none, none, boot, 0.5, 1)


def test_lambda_td_target_averages_the_k_step_targets():
    """G^λ_t = sum_k w_k G^(k)_t, each G^(k) the k-step target of ``n_step_td_target`` with
    its own bootstrap o_{t+m}: checked with a termination, a time-out and an episode that
    runs on; λ = 1 is the n-step target, λ = 0 the one-step target."""
    h, n, b, gamma = 2, 4, 3, 0.9
    rng = np.random.default_rng(0)
    reward = jnp.asarray(rng.normal(size=(h + n - 1, b)), jnp.float32)
    values = jnp.asarray(rng.normal(size=(h + n - 1, b)), jnp.float32)  # V(o_1..o_T)
    term, cut = np.zeros((2, h + n - 1, b), np.float32)
    term[2, 0] = 1.0  # sample 0 terminates at t = 2, sample 1 times out at t = 1
    cut[1, 1] = 1.0
    term, cut = jnp.asarray(term), jnp.asarray(cut)

    def k_step(k):  # the k-step target for t = 0..h-1 from the tested n-step function
        m = losses.bootstrap_steps(jnp.maximum(term, cut)[: h + k - 1], h, k)
        boot = values[jnp.arange(h)[:, None] + m - 1, jnp.arange(b)[None, :]]
        return losses.n_step_td_target(reward[: h + k - 1], term[: h + k - 1],
                                       cut[: h + k - 1], boot, gamma, k)

    returns = jnp.stack([k_step(k) for k in range(1, n + 1)])  # (n, h, b)
    for lam in (0.0, 0.7, 1.0):
        w = np.array([(1 - lam) * lam ** (k - 1) for k in range(1, n)] + [lam ** (n - 1)])
        np.testing.assert_allclose(losses.lambda_weights(n, lam), w, rtol=1e-6)
        np.testing.assert_allclose(
            losses.lambda_td_target(reward, term, cut, values, gamma, n, lam),
            jnp.tensordot(jnp.asarray(w, jnp.float32), returns, axes=1), rtol=1e-5, atol=1e-6)
    # The terminated sample never bootstraps past its end; the timed-out one bootstraps at o_2.
    one = losses.lambda_td_target(reward, term, cut, values, gamma, n, 0.0)
    np.testing.assert_allclose(one, reward[:h] + gamma * values[:h] * (1 - term[:h]), rtol=1e-6)
    with pytest.raises(ValueError, match="horizon \\+ n_step - 1"):
        losses.lambda_td_target(reward, term, cut, values[:-1], gamma, n, 0.5)


def test_bootstrap_steps_and_policy_observations_stop_at_the_episode_end():
    h, n, b = 2, 3, 3
    ended = np.zeros((h + n - 1, b), np.float32)
    ended[1, 1] = 1.0  # sample 1's episode ends at t = 1; sample 2's at t = 3 (after G_1's n)
    ended[3, 2] = 1.0
    m = losses.bootstrap_steps(jnp.asarray(ended), h, n)
    np.testing.assert_array_equal(m, [[3, 2, 3], [3, 1, 3]])
    obs = jnp.broadcast_to(jnp.arange(h + n, dtype=jnp.float32)[:, None, None, None],
                           (h + n, b, 2, 1))  # o_t = t
    zeros = jnp.zeros((h + n - 1, b))
    batch = Batch(obs=obs, action=jnp.zeros((h + n - 1, b, 2, 1)), reward=zeros,
                  terminated=zeros, truncated=jnp.asarray(ended))
    times = A.policy_observations(batch, h, n)[..., 0, 0]  # (P, B): the time of each obs
    assert times.shape == (A.num_policy_times(h, n), b)
    np.testing.assert_array_equal(times, [[0, 0, 0], [1, 1, 1], [2, 2, 2],
                                          [3, 2, 3], [4, 2, 4]])
    np.testing.assert_array_equal(A.policy_observations(batch, h, 1), obs[: h + 1])
    # A λ-return bootstraps at every o_1..o_T: the policy times are the whole window.
    assert A.num_policy_times(h, n, 0.5) == h + n
    np.testing.assert_array_equal(A.policy_observations(batch, h, n, 0.5), obs)
    # The update reads its bootstraps (and actor / consistency times) from these positions.
    for lam, boot_times in [(1.0, np.arange(h)[:, None] + m), (0.5, np.arange(1, h + n))]:
        ucfg = UpdateConfig(batch_size=b, horizon=h, n_step=n, td_lambda=lam)
        actor_s, target_s, boot_s = A._slices(ucfg)
        times = np.asarray(A.policy_observations(batch, h, n, lam)[..., 0, 0])
        np.testing.assert_array_equal(times[boot_s], np.broadcast_to(
            boot_times.reshape(-1, 1 if lam < 1 else b), times[boot_s].shape))
        np.testing.assert_array_equal(times[actor_s][:, 0], np.arange(h + 1))
        np.testing.assert_array_equal(times[target_s][:, 0], np.arange(1, h + 1))


def test_rollout_losses_and_actor_loss_hand_computed():
    z_target = jnp.zeros((3, 4, 8))
    offsets = jnp.array([1.0, 2.0, 3.0])[:, None, None]
    # sum_t rho^t * mean((z - z')^2) / H with rho = 0.5: (1 + 0.5 * 4 + 0.25 * 9) / 3
    np.testing.assert_allclose(losses.consistency_loss(z_target + offsets, z_target, 0.5),
                               (1 + 2 + 2.25) / 3, rtol=1e-6)
    log_prob = jnp.full((2, 5), -1.0)
    q = jnp.stack([jnp.full(5, 4.0), jnp.full(5, 8.0)])
    # (rho^0 (a (-1) - 4/2) + rho^1 (a (-1) - 8/2)) / 2 with a = 0.1, rho = 0.5
    np.testing.assert_allclose(losses.actor_loss(log_prob, q, jnp.array(2.0), 0.1, 0.5),
                               ((-0.1 - 2.0) + 0.5 * (-0.1 - 4.0)) / 2, rtol=1e-6)


def test_live_mask_removes_the_steps_after_an_episode_end():
    term = jnp.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # (T=3, B=3)
    np.testing.assert_array_equal(losses.live_mask(term, 4),
                                  [[1, 1, 1], [1, 0, 1], [0, 0, 1], [0, 0, 1]])
    # A masked sample-step adds nothing and the live ones keep their weight (1/B, not 1/live).
    z_target, z = jnp.zeros((2, 2, 4)), jnp.ones((2, 2, 4))
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0]])
    np.testing.assert_allclose(losses.consistency_loss(z, z_target, 0.5, mask),
                               (1.0 + 0.5 * 0.5) / 2, rtol=1e-6)


def test_q_scale_is_running_5_95_percentile_range():
    q = jnp.arange(101.0)  # 5th / 95th percentiles 5 and 95: range 90
    np.testing.assert_allclose(losses.update_q_scale(jnp.array(1.0), q, 0.01), 1 + 0.01 * 89,
                               rtol=1e-6)
    small = jnp.linspace(0.0, 0.5, 50)  # a range below 1 never amplifies Q
    np.testing.assert_allclose(losses.update_q_scale(jnp.array(3.0), small, 0.5), 2.0)


def test_batch_shape_errors(state0, batch):
    short = jax.tree.map(lambda x: x[:-1], batch)
    with pytest.raises(ValueError, match="Batch.obs"):
        run("seq", state0, short, jax.random.key(0))
    with pytest.raises(ValueError, match="Batch.reward"):
        run("seq", state0, batch.replace(reward=batch.reward[..., None]), jax.random.key(0))


# ------------------------------------------------------------------------ the agent
def test_make_agent_state(state0):
    n = SPEC.num_agents
    assert state0.q_scale.shape == (n,) and state0.q_scale.dtype == jnp.float32
    np.testing.assert_array_equal(state0.q_scale, 1.0)
    assert state0.skipped.shape == (n,) and state0.skipped.dtype == jnp.int32
    assert state0.step.shape == () and int(state0.step) == 0
    assert set(state0.params) == {"encoder", "dynamics", "reward", "critic", "actor"}
    for x in jax.tree.leaves(state0.params) + jax.tree.leaves(state0.model_opt_state):
        assert x.shape[0] == n
    assert trees_equal(state0.target_critic, state0.params["critic"])
    kernel = state0.params["dynamics"]["NormedLinear_0"]["Dense_0"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])  # independent per-agent initialisation


def test_update_traces_once_and_keeps_the_state_types(state0):
    rng = np.random.default_rng(1)
    before = A.update._cache_size()
    state = state0
    for i in range(3):
        state, metrics = run("seq", state, simulate(rng, UCFG.batch_size), jax.random.key(i))
    jax.block_until_ready(state)
    assert A.update._cache_size() - before <= 1  # 0 if an earlier test compiled it
    again = A.update._cache_size()
    run("seq", state, simulate(rng, UCFG.batch_size), jax.random.key(9))
    assert A.update._cache_size() == again
    assert int(state.step) == 3
    spec = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype, getattr(x, "weak_type", 0)), t)  # noqa: E731
    assert jax.tree.structure(state) == jax.tree.structure(state0)
    assert spec(state) == spec(state0)
    for name in ("consistency_loss", "reward_loss", "value_loss", "actor_loss", "q_scale",
                 "model_grad_norm", "actor_grad_norm", "skipped", "skipped_total"):
        assert name in metrics and metrics[name].shape == ()
        assert f"{name}/agent1" in metrics or name.startswith("skipped_total")
    assert all(np.isfinite(v) for v in metrics.values())


def test_first_step_uses_the_configured_learning_rates(state0, batch):
    """Adam's first step moves every weight by ~lr (m/sqrt(v) = ±1): the encoder by
    lr * enc_lr_scale, the rest and the actor (own Adam) by lr; the target critic moves by
    tau of the critic's step."""
    state, _ = run("seq", state0, batch, jax.random.key(0))
    lr = UCFG.lr

    def max_step(module):
        return max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                   for a, b in zip(jax.tree.leaves(state.params[module]),
                                   jax.tree.leaves(state0.params[module]), strict=True))

    np.testing.assert_allclose(max_step("encoder"), lr * UCFG.enc_lr_scale, rtol=1e-2)
    for module in ("dynamics", "reward", "critic", "actor"):
        np.testing.assert_allclose(max_step(module), lr, rtol=1e-2, err_msg=module)
    for tgt, new, old in zip(jax.tree.leaves(state.target_critic),
                             jax.tree.leaves(state.params["critic"]),
                             jax.tree.leaves(state0.params["critic"]), strict=True):
        np.testing.assert_allclose(tgt, old + UCFG.tau * (new - old), atol=1e-7)


def test_repeated_updates_on_a_fixed_batch_reduce_every_loss(state0, batch):
    state, first = run("seq", state0, batch, jax.random.key(0))
    history = []
    for i in range(1, 150):
        state, m = run("seq", state, batch, jax.random.key(i))
        history.append(m)
    last = jax.tree.map(lambda *x: float(np.mean(x)), *history[-10:])
    for name in ("consistency_loss", "reward_loss", "value_loss"):
        for i in range(2):
            key = f"{name}/agent{i}"
            assert last[key] < 0.7 * float(first[key]), (key, float(first[key]), last[key])
    for i in range(2):  # the actor improves: its loss falls and its Q rises
        assert last[f"actor_loss/agent{i}"] < float(first[f"actor_loss/agent{i}"])
        assert last[f"actor_q/agent{i}"] > float(first[f"actor_q/agent{i}"])
    assert last["skipped_total"] == 0


# --------------------------------------------------------------- sequential update
def test_an_agent_update_sees_only_its_predecessors(state0, batch):
    """seq: agent 0's update ignores agent 1's data and parameters when it goes first, and
    depends on them (through the message) when it goes second; dec: never."""
    other = simulate(np.random.default_rng(5), UCFG.batch_size)
    # Agent 1's observations and actions from another batch, agent 0's (and the reward) kept.
    swapped = batch.replace(obs=batch.obs.at[:, :, 1].set(other.obs[:, :, 1]),
                            action=batch.action.at[:, :, 1].set(other.action[:, :, 1]))
    bumped = state0.replace(params=jax.tree.map(lambda x: _scale_row(x, 1, 1.1), state0.params))
    for first, mode, same in [(0, "seq", True), (1, "seq", False), (1, "dec", True)]:
        key = key_with_first_agent(first)
        base, m = run(mode, state0, batch, key)
        assert float(m["first_agent"]) == first
        for variant in (run(mode, state0, swapped, key)[0], run(mode, bumped, batch, key)[0]):
            assert trees_equal(agent_slice(base.params, 0), agent_slice(variant.params, 0)) \
                == same, (first, mode)


@pytest.mark.parametrize("td_lambda", [1.0, 0.8])
@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_what_follows_an_episode_end_never_reaches_the_update(state0, batch, end, td_lambda):
    """A window may run past the end of an episode, a termination or a time-out (the replay
    buffer lets it); whatever the next episode put after it (observations, actions, rewards,
    ends) must not change the update, with n-step or λ-return targets (which bootstrap at
    every step). The episode ends at steps 0, 1 and 2 of a third of the samples each, the
    rest go on."""
    ucfg = dataclasses.replace(UCFG, td_lambda=td_lambda)
    b = UCFG.batch_size
    k = np.arange(b) % 6  # k < 3: ends at step k; k >= 3: goes on
    ended = jnp.asarray((np.arange(T)[:, None] == k[None, :]).astype(np.float32))  # (T, B)
    after = np.arange(T + 1)[:, None] > k[None, :] + 1  # obs beyond the true final o_{k+1}
    base = batch.replace(**{end: ended})
    rng = np.random.default_rng(9)
    junk = lambda x, m: jnp.where(jnp.asarray(m).reshape(m.shape + (1,) * (x.ndim - 2)),  # noqa: E731
                                  jnp.asarray(rng.normal(0, 3, x.shape), x.dtype), x)
    cut = (k < 3)[None, :]
    later = np.arange(T)[:, None] > k[None, :]  # transitions after the last one
    flags = lambda x: jnp.where(jnp.asarray(later & cut),  # noqa: E731
                                jnp.asarray(rng.integers(0, 2, ended.shape), jnp.float32), x)
    noisy = base.replace(
        obs=junk(base.obs, after & cut), action=junk(base.action, later & cut),
        reward=junk(base.reward, later & cut), terminated=flags(base.terminated),
        truncated=flags(base.truncated))
    key = jax.random.key(3)
    s_base, m_base = run("seq", state0, base, key, ucfg)
    s_noisy, m_noisy = run("seq", state0, noisy, key, ucfg)
    for name in ("consistency_loss", "reward_loss", "value_loss", "actor_loss", "td_target",
                 "actor_q", "entropy"):  # the diagnostics too are means over live steps
        np.testing.assert_allclose(m_noisy[name], m_base[name], rtol=1e-5, err_msg=name)
    for x, y in zip(jax.tree.leaves(s_base.params), jax.tree.leaves(s_noisy.params), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    # And the junk would have mattered without the masks: the same junk rewards in windows
    # without a termination move the reward head's update (its loss at the zero-initialised
    # head is log K whatever the targets, its gradient is not).
    live_junk = batch.replace(reward=junk(batch.reward, later & cut))
    head = lambda st: np.asarray(st.params["reward"]["Dense_0"]["kernel"])  # noqa: E731
    assert not np.allclose(head(run("seq", state0, live_junk, key, ucfg)[0]),
                           head(run("seq", state0, batch, key, ucfg)[0]), rtol=1e-4, atol=1e-6)


def test_non_finite_updates_are_skipped_and_counted(state0, batch):
    bad = batch.replace(obs=batch.obs.at[1, 3, 1, 0].set(jnp.nan))  # agent 1's data only
    # Agent 0 first: it updates normally; agent 1 is skipped and keeps everything.
    state, m = run("seq", state0, bad, key_with_first_agent(0))
    np.testing.assert_array_equal(state.skipped, [0, 1])
    assert float(m["skipped"]) == 1 and float(m["skipped/agent1"]) == 1
    assert trees_equal(agent_slice(state.params, 1), agent_slice(state0.params, 1))
    assert trees_equal(agent_slice(state.model_opt_state, 1),
                       agent_slice(state0.model_opt_state, 1))
    assert trees_equal(agent_slice(state.target_critic, 1), agent_slice(state0.target_critic, 1))
    assert not trees_equal(agent_slice(state.params, 0), agent_slice(state0.params, 0))
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state))
    # Agent 1 first: its non-finite message reaches agent 0, which is skipped too.
    state, m = run("seq", state, bad, key_with_first_agent(1))
    np.testing.assert_array_equal(state.skipped, [1, 2])
    assert float(m["skipped_total"]) == 3
    # A clean batch trains on from finite parameters; the counters stay.
    state, m = run("seq", state, batch, jax.random.key(3))
    assert float(m["skipped"]) == 0 and float(m["skipped_total"]) == 3
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state))


# ------------------------------------------------------------ Fig. 6 in miniature
def test_seq_model_predicts_like_cen_and_far_better_than_dec(state0):
    """Train seq / dec / cen models briefly on the synthetic system (random agent order per
    batch, as in training) and compare open-loop 3-step prediction errors with order [0, 1]:
    agent 1 can only know agent 0's action through the message."""
    rng = np.random.default_rng(2)
    data = simulate(rng, 4096)
    test = simulate(np.random.default_rng(3), 1024)
    errors = {}
    for mode in ("seq", "dec", "cen"):
        wm, state, pick = world_model(mode), state0, np.random.default_rng(4)
        keys = jax.random.split(jax.random.key(5), 300)
        for key in keys:
            idx = pick.integers(0, 4096, UCFG.batch_size)
            sub = jax.tree.map(lambda x, i=idx: x[:, i], data)
            state, _ = A.update(wm, UCFG, state, sub, key)
        err = jax.jit(A.prediction_errors, static_argnums=0)(wm, state.params, test,
                                                              jnp.arange(2))
        errors[mode] = {k: np.asarray(v) for k, v in err.items()}  # (H, n) each
    reward = {m: float(e["reward"][:, 1].mean()) for m, e in errors.items()}
    latent = {m: float(e["latent"][:, 1].mean()) for m, e in errors.items()}
    report = f"reward MSE of agent 1: {reward}, latent MSE: {latent}"
    assert reward["seq"] < 0.25 * reward["dec"], report
    assert reward["seq"] - reward["cen"] < 0.15 * (reward["dec"] - reward["cen"]), report
    assert latent["seq"] < 0.7 * latent["dec"], report
    team = {m: float(e["reward"].mean()) for m, e in errors.items()}
    assert team["seq"] < 0.3 * team["dec"], team


def test_split_first_layers_give_the_same_update(state0, batch):
    """``split_first_layer`` computes the same model with the same parameters, and the input
    gradients it no longer forms were never read: one update from the same state, batch and
    key gives the same losses and parameters, to float rounding."""
    split = WorldModel(dataclasses.replace(model_cfg("seq"), split_first_layer=True), SPEC)
    key = jax.random.key(3)
    want, want_m = run("seq", state0, batch, key)
    got, got_m = fast_update(split, UCFG, state0, batch, key)
    for name in ("consistency_loss", "reward_loss", "value_loss", "actor_loss"):
        np.testing.assert_allclose(got_m[name], want_m[name], rtol=1e-4, atol=1e-6)
    for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(want.params), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_bf16_activations_give_nearly_the_float32_update_and_learn(state0, batch):
    """``activation_dtype='bfloat16'``: the hidden layers compute and store bf16 (their
    matmuls read bf16 and write bf16), the networks' outputs stay float32, and the update is
    float32's to bf16 rounding: the same state, batch and key give losses within a few
    percent. Trained on the fixed batch it learns as float32 does."""
    bf16 = WorldModel(dataclasses.replace(model_cfg("seq"), activation_dtype="bfloat16"), SPEC)
    jaxpr = jax.make_jaxpr(lambda p, o: bf16.encode(p, o))(
        jax.tree.map(lambda x: x[0], state0.params), batch.obs[0, :, 0])
    dots = [e.outvars[0].aval.dtype for e in jaxpr.jaxpr.eqns if e.primitive.name == "dot_general"]
    assert jnp.bfloat16 in dots and jaxpr.out_avals[0].dtype == jnp.float32
    key = jax.random.key(3)
    _, want = run("seq", state0, batch, key)
    state, first = fast_update(bf16, UCFG, state0, batch, key)
    for name in ("consistency_loss", "reward_loss", "value_loss", "actor_loss"):
        np.testing.assert_allclose(first[name], want[name], rtol=5e-2, atol=1e-3)
    for i in range(1, 40):  # float32's test takes 150; these losses are below 0.6x by 40
        state, m = fast_update(bf16, UCFG, state, batch, jax.random.key(i))
    for name in ("consistency_loss", "reward_loss", "value_loss"):
        assert float(m[name]) < 0.7 * float(first[name]), (name, float(first[name]), m[name])
    assert float(m["skipped_total"]) == 0


def _mish_terms(closed_jaxpr, width: int) -> int:
    """How many ``tanh`` and ``log1p`` ops (``jax.nn.mish``'s) the program applies to arrays
    ``width`` wide, every called, looped and differentiated sub-program walked. The actor's
    tanh squash and symlog's log1p act on narrower arrays."""
    from jax.extend.core import jaxprs_in_params

    def count(jaxpr) -> int:
        found = 0
        for eqn in jaxpr.eqns:
            if eqn.primitive.name in ("tanh", "log1p"):
                found += eqn.outvars[0].aval.shape[-1:] == (width,)
            found += sum(count(sub) for sub in jaxprs_in_params(eqn.params))
        return found

    return count(closed_jaxpr.jaxpr)


def test_rational_mish_reaches_every_hidden_layer(state0, batch):
    """``mish='rational'`` replaces ``jax.nn.mish`` in every hidden layer the update and the
    planner evaluate (the encoder, dynamics, reward, critic and actor, their gradients, the
    planner's stacked and folded networks): none of the update's or the plan's programs
    applies a tanh or log1p to a hidden-width array, where those of 'tanh_softplus' do. Traced
    only; ``math.mish_rational`` is tested against ``jax.nn.mish`` in tests/test_math.py."""
    width, key = model_cfg("seq").mlp_dim, jax.random.key(0)
    pcfg = PlannerConfig(horizon=2, iterations=2, num_samples=16, num_pi_trajs=2,
                         num_elites=4)
    obs = jnp.zeros((SPEC.num_agents, SPEC.obs_size))

    def terms(form: str, stacked: bool) -> tuple[int, int]:
        wm = WorldModel(dataclasses.replace(model_cfg("seq"), mish=form,
                                            stack_planner_networks=stacked), SPEC)
        update = jax.make_jaxpr(lambda s, b, k: A.update(wm, UCFG, s, b, k))
        planned = jax.make_jaxpr(lambda p, s, o, k: plan(wm, pcfg, p, s, o, k, 0.99))
        return (_mish_terms(update(state0, batch, key), width),
                _mish_terms(planned(state0.params, init_planner_state(wm, pcfg), obs, key),
                            width))

    for stacked in (True, False):
        tanh_softplus, rational = terms("tanh_softplus", stacked), terms("rational", stacked)
        assert min(tanh_softplus) > 0 and rational == (0, 0), (stacked, tanh_softplus, rational)
