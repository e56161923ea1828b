"""Dual Shadow-hand tasks (envs_mjx/hands): model checks, physics and success criteria.

CPU budget: one compiled MJX step (hands_over, raw env) shared by the physics tests; the
success tests of BottleCap / Pen / Scissors set the object joint in ``qpos`` and evaluate the
task's transition on ``mjx.kinematics`` output, which compiles in seconds instead of a full
physics step per task. The generic contract (jit, vmap, determinism, NaN actions, auto-reset)
is ``tests/test_envs_contract.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs_mjx
from envs_mjx.hands import assets

HAND_TASKS = {
    # task: (action size, obs size, episode length)
    "hands_over": (20, 181, 75),
    "hands_catch_abreast": (26, 193, 150),
    "hands_catch_over2underarm": (26, 193, 75),
    "hands_bottle_cap": (26, 191, 125),
    "hands_pen": (26, 188, 125),
    "hands_scissors": (26, 189, 150),
}


def test_hand_tasks_registered_with_documented_sizes():
    for task, (act, obs, ep) in HAND_TASKS.items():
        assert task in envs_mjx.TASKS
        env = envs_mjx.make(task)
        assert env.num_agents == 2
        assert (env.action_size, env.obs_size, env.episode_length) == (act, obs, ep), task
        assert env.dt == pytest.approx(1.0 / 60.0)
        assert env.n_substeps == 2
    with pytest.raises(ValueError, match="valid options"):
        envs_mjx.make("hands_pen", no_such_option=1)
    with pytest.raises(ValueError, match="base_force"):
        envs_mjx.make("hands_pen", base_force=-1.0)


def test_hand_model_is_the_openai_hand_made_mjx_friendly():
    m = mujoco.MjModel.from_xml_string(assets.hand_xml())
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    hinges = [m.joint(i).name for i in range(m.njnt) if m.jnt_type[i] == hinge]
    assert hinges == list(assets.JOINTS)  # 24 joints, original order
    assert [m.actuator(i).name for i in range(m.nu)] == list(assets.ACTUATORS)  # 20 servos
    assert m.ntendon == 4  # the distal couplings
    colliding = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    types = {int(m.geom_type[g]) for g in colliding}
    assert types <= {int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_BOX)}
    assert len(colliding) == 20

    env = envs_mjx.make("hands_bottle_cap")
    mm = env.mj_model
    # No mesh or cylinder collider anywhere in a scene; two hands never collide with each other.
    for g in range(mm.ngeom):
        if mm.geom_contype[g] or mm.geom_conaffinity[g]:
            assert mm.geom_type[g] not in (mujoco.mjtGeom.mjGEOM_MESH,
                                           mujoco.mjtGeom.mjGEOM_CYLINDER)
    h0 = mm.geom("h0_C_palm0").id
    h1 = mm.geom("h1_C_palm0").id
    mask = (mm.geom_contype[h0] & mm.geom_conaffinity[h1]) | (
        mm.geom_contype[h1] & mm.geom_conaffinity[h0])
    assert mask == 0
    assert env.contact_budget <= 40


@pytest.fixture(scope="module")
def over(fast_jit):
    """Raw (no auto-reset) hands_over without reset randomisation, jitted reset/step."""
    env = envs_mjx.make("hands_over", auto_reset=False, randomize=False)
    return env, fast_jit(env.reset), fast_jit(env.step)


def _egg_z(env, state):
    return float(state.data.qpos[env.mj_model.joint("egg").qposadr[0] + 2])


@pytest.mark.slow
def test_egg_rests_on_the_palm_and_falls_when_unsupported(over):
    env, reset, step = over
    zero = jnp.zeros(env.action_shape)
    s0 = reset(jax.random.PRNGKey(0))
    z0 = _egg_z(env, s0)
    s = s0
    touching, saturated = 0.0, 0.0
    for _ in range(12):
        s = step(s, zero)
        touching = max(touching, float(s.metrics["contacts_active"]))
        saturated = max(saturated, float(s.metrics["contacts_saturated"]))
    assert _egg_z(env, s) > z0 - 0.02 and touching > 0  # supported by the palm
    assert saturated == 0.0  # within the contact budget

    # Same state with the egg moved to free space: it falls as 1/2 g t^2.
    adr = env.mj_model.joint("egg").qposadr[0]
    qpos = s0.data.qpos.at[adr : adr + 3].set(jnp.array([0.4, 0.4, 1.2]))
    s = s0.replace(data=s0.data.replace(qpos=qpos))
    n = 12
    for _ in range(n):
        s = step(s, zero)
    t = n * env.dt
    assert _egg_z(env, s) == pytest.approx(1.2 - 0.5 * 9.81 * t * t, abs=0.015)


@pytest.mark.slow
def test_finger_targets_close_and_open_the_finger_joints(over):
    env, reset, step = over
    m = env.mj_model
    s = reset(jax.random.PRNGKey(0))
    adr = m.joint("egg").qposadr[0]  # egg out of the way: the closing must not be blocked
    s = s.replace(data=s.data.replace(qpos=s.data.qpos.at[adr : adr + 3].set(
        jnp.array([0.5, 0.5, 0.2]))))
    # Flexion servos (J2, J1) of the four fingers to the top of their range; the rest at 0,
    # i.e. the middle of each range.
    flex = [i for i, a in enumerate(assets.ACTUATORS) if a[-2:] in ("J2", "J1")
            and not a.startswith("A_TH")]

    def joints(state, names):
        return np.array([[float(state.data.qpos[m.joint(p + n).qposadr[0]]) for n in names]
                         for p in assets.PREFIXES])

    # J0 (distal) is unactuated: it follows J1 through the coupling tendon.
    finger_joints = [f + j for f in ("FF", "MF", "RF", "LF") for j in ("J2", "J1", "J0")]
    for target, check in ((1.0, lambda q: q > 0.8), (-1.0, lambda q: q < 0.3)):
        action = jnp.zeros(env.action_shape).at[:, flex].set(target)
        for _ in range(45):  # 0.75 s: the OpenAI servos (kp 1) are slow
            s = step(s, action)
            assert bool(jnp.all(jnp.isfinite(s.obs)))
        q = joints(s, finger_joints)
        assert check(q).all(), (target, finger_joints, q.round(2))
        thumb = joints(s, ["THJ3"])  # commanded to its range middle (0.61 rad)
        assert np.all(np.abs(thumb - 0.611) < 0.2), thumb


def _success_after_setting(task: str, joint: str, values, fast_jit) -> list[float]:
    """Set ``task``'s ``joint`` to each value (spawn pose otherwise), report its success."""
    env = envs_mjx.make(task, auto_reset=False)
    data0 = env.unwrapped._data0  # qpos0: the spawn pose (objects closed)
    info = {"last_action": jnp.zeros(env.action_shape)}
    adr = env.mj_model.joint(joint).qposadr[0]

    @fast_jit
    def success(qpos):
        data = mjx.kinematics(env.mjx_model, data0.replace(qpos=qpos))
        return jnp.asarray(env._evaluate(data0, data, info, {}).success, jnp.float32)

    return [float(success(data0.qpos.at[adr].set(v))) for v in values]


@pytest.mark.slow
def test_bottle_cap_success_when_the_cap_is_off_by_3cm(fast_jit):
    # rest, 2 cm, 4 cm, 8 cm along the slide
    assert _success_after_setting("hands_bottle_cap", "cap_slide", [0.0, 0.02, 0.04, 0.08],
                                  fast_jit) == [0.0, 0.0, 1.0, 1.0]


@pytest.mark.slow
def test_pen_success_when_the_handles_are_30cm_apart(fast_jit):
    # closed pen: handles 10.5 cm apart; the slide adds its travel
    assert _success_after_setting("hands_pen", "pen_cap", [0.0, 0.15, 0.18, 0.22, 0.25],
                                  fast_jit) == [0.0, 0.0, 0.0, 1.0, 1.0]


@pytest.mark.slow
def test_scissors_success_when_opened_past_minus_0_3(fast_jit):
    assert _success_after_setting("hands_scissors", "scissors", [-0.59, -0.4, -0.25, 0.2],
                                  fast_jit) == [0.0, 0.0, 1.0, 1.0]


@pytest.mark.slow
def test_ego_centric_hand_state_is_the_same_for_both_spawns(fast_jit):
    # Over's hands face each other in identical poses: in each agent's own frame their hand
    # states coincide, while the shared egg block (egg on hand 0) differs between agents.
    env = envs_mjx.make("hands_over", auto_reset=False, randomize=False, ego_centric=True)
    obs = np.asarray(fast_jit(env.reset)(jax.random.PRNGKey(0)).obs)
    hand = 24 * 3 + 5 * 13
    np.testing.assert_allclose(obs[0, :hand], obs[1, :hand], atol=1e-4)
    assert not np.allclose(obs[0, hand + 20 : hand + 23], obs[1, hand + 20 : hand + 23], atol=1e-2)
