"""The envs_mjx interface contract (SPEC 3.1), for every registered task.

Parametrised over ``envs_mjx.TASKS`` so tasks added to the registry are covered automatically
(the compiled checks over :data:`JITTED`). Each task is compiled at one shape (a vmap over 4),
shared by all tests here.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import registry
from envs_mjx.registry import env_class

EPISODE = 6  # short episodes so the auto-reset is exercised within a few steps
BATCH = 4
# Compiling a dual-hand step takes 50-140 s on 2 CPU cores, so the jitted checks run on every
# quadruped task and one representative hand task (26-dim, floating bases, table, jointed
# object); the other hand tasks get every check that only traces (structure, shapes, errors),
# and tests/test_envs_hands.py compiles and steps the rest.
JITTED = tuple(t for t in envs_mjx.TASKS if not t.startswith("hands_")) + tuple(
    t for t in envs_mjx.TASKS if t == "hands_bottle_cap")


@pytest.fixture(scope="module")
def compiled(fast_jit):
    """Per task: env (auto-reset, short episodes) and jit(vmap(reset)), jit(vmap(step)).

    One compiled shape per task (a batch of 4): single-env structure is checked by tracing
    (``jax.eval_shape``), and single-env jitted stepping by tests/test_envs_quad_physics.py.
    """
    cache: dict = {}

    def get(task: str):
        if task not in cache:
            env = envs_mjx.make(task, episode_length=EPISODE)
            cache[task] = (env, fast_jit(jax.vmap(env.reset)), fast_jit(jax.vmap(env.step)))
        return cache[task]

    return get


def _keys(seed, batch=BATCH):
    return jax.random.split(jax.random.PRNGKey(seed), batch)


def _actions(env, key, batch=(BATCH,)):
    return jax.random.uniform(key, (*batch, env.num_agents, env.action_size), minval=-1, maxval=1)


def _finite(tree) -> bool:
    # On the host: eagerly, jnp compiled an isfinite and a reduction per leaf shape.
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)
              if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)]
    return all(bool(np.isfinite(x).all()) for x in leaves)


@pytest.mark.slow
@pytest.mark.parametrize("task", envs_mjx.TASKS)
def test_single_env_structure(task, compiled):
    env, _, _ = compiled(task)
    n, a, o = env.num_agents, env.action_size, env.obs_size
    assert n >= 2 and a >= 1 and o >= 1
    assert env.episode_length == EPISODE and env.dt > 0
    assert env.unwrapped is not env and env.unwrapped.unwrapped is env.unwrapped
    assert env.mj_model is not None and env.sys is not None
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert s.obs.shape == (n, o) and s.obs.dtype == jnp.float32
    assert s.info["final_obs"].shape == (n, o)
    assert s.info["step"].shape == () and s.info["success"].shape == ()
    nxt = jax.eval_shape(env.step, s, jax.ShapeDtypeStruct((n, a), jnp.float32))
    assert jax.tree_util.tree_structure(nxt) == jax.tree_util.tree_structure(s)  # scan-able
    for x, y in zip(jax.tree_util.tree_leaves(nxt), jax.tree_util.tree_leaves(s), strict=True):
        assert (x.shape, x.dtype) == (y.shape, y.dtype)
    for name in ("reward", "done", "truncated"):
        x = getattr(nxt, name)
        assert x.shape == () and x.dtype == jnp.float32, name


@pytest.mark.slow
@pytest.mark.parametrize("task", JITTED)
def test_jit_vmap_step_values(task, compiled):
    env, vreset, vstep = compiled(task)
    n, o = env.num_agents, env.obs_size
    s = vreset(_keys(0))
    assert s.obs.shape == (BATCH, n, o) and s.reward.shape == (BATCH,)
    assert (np.asarray(s.info["step"]) == 0).all() and (np.asarray(s.info["success"]) == 0).all()
    for k in jax.random.split(jax.random.PRNGKey(1), 3):
        s = vstep(s, _actions(env, k))
        assert s.obs.shape == (BATCH, n, o)
        assert _finite(s)
        assert set(np.unique(np.asarray(s.info["success"]))) <= {0.0, 1.0}
        assert set(np.unique(np.asarray(s.done))) <= {0.0, 1.0}
        # The reward is the sum of the reported, already scaled reward terms.
        terms = sum(np.asarray(s.metrics[t]) for t in env.unwrapped.reward_terms)
        np.testing.assert_allclose(np.asarray(s.reward), terms, rtol=1e-5, atol=1e-5)
    assert (np.asarray(s.info["step"]) == 3).all()
    # The batch members are different episodes (randomised spawns / independent keys).
    assert not np.allclose(s.obs[0], s.obs[1])


@pytest.mark.slow
@pytest.mark.parametrize("task", JITTED)
def test_same_key_same_rollout(task, compiled):
    env, vreset, vstep = compiled(task)

    def rollout(seed):
        s = vreset(_keys(seed))
        out = [s.obs]
        for k in jax.random.split(jax.random.PRNGKey(7), 3):
            s = vstep(s, _actions(env, k))
            out += [s.obs, s.reward]
        return np.concatenate([np.ravel(x) for x in out])

    first = rollout(3)
    np.testing.assert_array_equal(first, rollout(3))
    if env.config.randomize:  # domain randomisation: another key, another episode
        size = BATCH * env.num_agents * env.obs_size
        assert not np.allclose(first[:size], rollout(4)[:size])


@pytest.mark.slow
@pytest.mark.parametrize("task", JITTED)
def test_auto_reset_keeps_final_obs(task, compiled):
    env, vreset, vstep = compiled(task)
    s = vreset(_keys(0))
    ended_seen = False
    for k in jax.random.split(jax.random.PRNGKey(1), EPISODE + 1):
        act = _actions(env, k)
        nxt = vstep(s, act)
        # Reference for the true next observation without compiling the raw env: the same
        # transition from a state whose step counter is rewound cannot time out (no reset).
        ref = vstep(s.replace(info={**s.info, "step": jnp.zeros_like(s.info["step"])}), act)
        ended = np.asarray((nxt.done + nxt.truncated) > 0)
        ref_kept = np.asarray((ref.done + ref.truncated) == 0)
        for b in range(BATCH):
            if ref_kept[b]:
                np.testing.assert_array_equal(nxt.info["final_obs"][b], ref.obs[b])
            if ended[b]:
                ended_seen = True
                assert int(nxt.info["step"][b]) == 0
                assert not np.allclose(nxt.obs[b], nxt.info["final_obs"][b])
            else:
                np.testing.assert_array_equal(nxt.obs[b], nxt.info["final_obs"][b])
                assert int(nxt.info["step"][b]) == int(s.info["step"][b]) + 1
        s = nxt
    assert ended_seen, "no episode ended within episode_length + 1 steps"
    assert _finite(s)


@pytest.mark.slow
@pytest.mark.parametrize("task", JITTED)
def test_actions_clipped_and_nonfinite_counted(task, compiled):
    env, vreset, vstep = compiled(task)
    s = vreset(jnp.broadcast_to(jax.random.PRNGKey(5), (BATCH, 2)))  # 4 identical envs
    act = np.zeros((BATCH, env.num_agents, env.action_size), np.float32)
    act[:, 0, 0], act[:, -1, -1] = 1.0, -1.0
    act[1, 0, 0], act[1, -1, -1] = 7.5, -3.0  # out of range: clipped
    act[2, 0, -1], act[2, -1, 0] = np.nan, np.inf  # non-finite: replaced by 0 and counted
    act[3] = act[1]
    act[3, 0, -1], act[3, -1, 0] = -np.inf, np.nan
    nxt = vstep(s, jnp.asarray(act))
    np.testing.assert_array_equal(np.asarray(nxt.metrics["nonfinite_actions"]), [0, 0, 2, 2])
    for b in (1, 3):  # same transition as the clean action
        np.testing.assert_array_equal(nxt.obs[b], nxt.obs[0])
        np.testing.assert_array_equal(nxt.data.qpos[b], nxt.data.qpos[0])
    assert _finite(nxt)


@pytest.mark.parametrize("task", envs_mjx.TASKS)
def test_wrong_action_shape_raises(task, compiled):
    env, _, _ = compiled(task)
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    bad = jax.ShapeDtypeStruct((env.num_agents + 1, env.action_size), jnp.float32)
    with pytest.raises(ValueError, match=r"\(num_agents, action_size\).*got"):
        jax.eval_shape(env.step, s, bad)  # raised while tracing


def test_registry_lists_tasks():
    assert {"gate", "gate5", "pushbox", "shepherd"} <= set(envs_mjx.TASKS)
    for task in envs_mjx.TASKS:
        cls = env_class(task)
        assert dataclasses.is_dataclass(cls.config_cls)


def test_hand_tasks_set_their_cpu_flag_before_jax_starts(monkeypatch):
    flag = registry.SERIAL_CPU_SCHEDULER
    jnp.zeros(1).block_until_ready()
    assert registry._backend_started()  # the private API the check relies on still answers
    monkeypatch.setattr(registry, "_backend_started", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_foo=1")
    registry.use_task_xla_flags("gate")  # needs none
    assert os.environ["XLA_FLAGS"] == "--xla_foo=1"
    registry.use_task_xla_flags("hands_pen")
    assert os.environ["XLA_FLAGS"] == f"--xla_foo=1 {flag}"
    registry.use_task_xla_flags("hands_over")  # there already: not repeated
    assert os.environ["XLA_FLAGS"] == f"--xla_foo=1 {flag}"
    own = flag.replace("=false", "=true")  # the user's own value wins
    monkeypatch.setenv("XLA_FLAGS", own)
    registry.use_task_xla_flags("hands_pen")
    assert os.environ["XLA_FLAGS"] == own
    # Too late (JAX already started, on a CPU): a warning, nothing changed.
    monkeypatch.setattr(registry, "_backend_started", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "")
    with pytest.warns(UserWarning, match="hands_pen.*32 or more envs may hang"):
        registry.use_task_xla_flags("hands_pen")
    assert os.environ["XLA_FLAGS"] == ""


def test_cpu_scheduler_hang_reproducer_runs():
    # The hang itself is random (2 of 12 trials at the script's defaults); this checks the
    # script's program runs at sizes too small to hang, and that a trial still running at
    # its timeout counts as hung.
    from experiments import cpu_scheduler_hang
    tiny = ["--trials", "1", "--settings", "off", "--batch", "2", "--n", "4", "--length", "2"]
    assert cpu_scheduler_hang.main([*tiny, "--timeout-s", "300"]) == {"off": 0}
    assert cpu_scheduler_hang.main([*tiny, "--timeout-s", "0.01"]) == {"off": 1}


def test_unknown_task_raises():
    with pytest.raises(ValueError, match="valid tasks.*gate"):
        envs_mjx.make("gaet")


@pytest.mark.parametrize("task", envs_mjx.TASKS)
def test_unknown_override_raises(task):
    with pytest.raises(ValueError, match="valid options.*episode_length"):
        envs_mjx.make(task, no_such_option=1)


def test_config_ranges_validated():
    with pytest.raises(ValueError, match="n_agents"):
        envs_mjx.make("gate", n_agents=7)
    with pytest.raises(ValueError, match="n_agents"):
        envs_mjx.make("gate5", n_agents=3)  # gate5 fixes n_agents=5
    with pytest.raises(ValueError, match="obs_noise_std"):
        envs_mjx.make("gate", obs_noise_std=-1.0)
    with pytest.raises(ValueError, match="sim_dt"):
        envs_mjx.make("pushbox", sim_dt=0.03)  # not a divisor of ctrl_dt
    with pytest.raises(ValueError, match="box_friction_range"):
        envs_mjx.make("pushbox", box_friction_range=(0.8, 0.5))


def test_gate_scales_with_agents():
    env = envs_mjx.make("gate", n_agents=3, auto_reset=False)
    assert env.num_agents == 3
    assert env.obs_size == 3 + 6 * 2 + 15 + 3
    assert env.episode_length == 5 * (3 + 1) * 10
    assert envs_mjx.make("gate5", auto_reset=False).obs_size == 49
