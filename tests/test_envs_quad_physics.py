"""Physics of the Multi-Quad tasks (SPEC 3.2): commands, walls, box pushing, sheep, gate passage.

Each task is compiled once (raw env, no randomisation) and driven by scripted commands.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.gate import collision
from envs_mjx.robots import MAX_VEL, TRUNK_HALF_SIZE
from envs_mjx.shepherd import ShepherdConfig, flee_velocity
from experiments import scripted_gate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def gate(jitted_env):
    return jitted_env("gate", auto_reset=False, randomize=False)


@pytest.fixture(scope="module")
def pushbox(jitted_env):
    return jitted_env("pushbox", auto_reset=False, randomize=False)


@pytest.fixture(scope="module")
def shepherd(jitted_env):
    return jitted_env("shepherd", auto_reset=False, randomize=False)


def _with_poses(env, state, pose):
    """``state`` with the robots placed at ``pose`` ``(N, 3)``."""
    qpos = env.robots.set_pose(state.data.qpos, jnp.asarray(pose, jnp.float32))
    return state.replace(data=state.data.replace(qpos=qpos))


def _run(step, state, command, n):
    """Steps ``n`` times with a constant command; returns the final state and all states."""
    command = jnp.asarray(command, jnp.float32)
    states = []
    for _ in range(n):
        state = step(state, command)
        states.append(state)
    return state, states


def _corners(pose):
    """World xy of the trunk box corners, ``(N, 4, 2)``, from poses ``(N, 3)``."""
    hx, hy = TRUNK_HALF_SIZE[:2]
    local = np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]])
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (N, 2, 2)
    return pose[:, None, :2] + np.einsum("nij,kj->nki", rot, local)


# --------------------------------------------------------------------------- robot model
@pytest.mark.parametrize(
    "yaws, command",
    [
        ((0.0, 0.0), ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))),  # forward / lateral at yaw 0
        ((math.pi / 2, math.pi), ((1.0, 0.0, 0.0), (0.5, 0.0, 0.0))),  # yawed: still "forward"
    ],
)
def test_command_moves_robot_in_its_own_frame(gate, yaws, command):
    env, reset, step = gate
    s = reset(jax.random.PRNGKey(0))
    pose0 = np.array(env.robots.pose(s.data))
    pose0[:, 2] = yaws
    s = _with_poses(env, s, pose0)
    seconds = 1.0
    s, _ = _run(step, s, command, int(round(seconds / env.dt)))
    pose1 = np.array(env.robots.pose(s.data))
    for i in range(2):
        c, sn = math.cos(pose0[i, 2]), math.sin(pose0[i, 2])
        d = pose1[i, :2] - pose0[i, :2]
        body = np.array([c * d[0] + sn * d[1], -sn * d[0] + c * d[1]])  # displacement, own frame
        expected = np.array(command[i][:2]) * np.array(MAX_VEL[:2]) * seconds
        # ~50 ms servo lag: within 10% of v * t, no cross-track drift, heading kept.
        np.testing.assert_allclose(body, expected, atol=0.1 * np.abs(expected).max() + 0.02)
        assert abs(pose1[i, 2] - pose0[i, 2]) < 0.02


def test_yaw_rate_command(gate):
    env, reset, step = gate
    s = reset(jax.random.PRNGKey(0))
    s, _ = _run(step, s, ((0.0, 0.0, 1.0), (0.0, 0.0, -0.5)), 10)
    yaw = np.array(env.robots.pose(s.data))[:, 2]
    np.testing.assert_allclose(yaw, [0.5 * MAX_VEL[2] * 2, -0.25 * MAX_VEL[2] * 2], atol=0.05)


def test_robot_cannot_pass_through_walls(gate):
    env, reset, step = gate
    cfg = env.config
    s = reset(jax.random.PRNGKey(0))
    pose0 = np.array(env.robots.pose(s.data))
    pose0[1, 2] = 0.5  # the second robot drives diagonally into the side wall first
    s = _with_poses(env, s, pose0)
    face = cfg.gate_x - cfg.gate_thickness / 2
    half_width = 1.5 * cfg.n_agents / 2
    s, states = _run(step, s, ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)), 40)
    # Soft contacts: on impact at 1 m/s a corner may sink up to one substep of travel
    # (2.5 cm) into the wall before it is pushed out; it never gets through.
    for st in states:
        corners = _corners(np.array(env.robots.pose(st.data)))
        assert corners[..., 0].max() < face + 0.025
        assert np.abs(corners[..., 1]).max() < half_width + 0.025
    # Both end pressed against the gate wall (the lanes are outside the opening), resting
    # within 5 mm of its face, and the contact is penalised.
    pose = np.array(env.robots.pose(s.data))
    corners = _corners(pose)
    assert (corners[..., 0].max(axis=1) > face - 0.005).all()
    assert corners[..., 0].max() < face + 0.005
    assert float(s.metrics["wall_contacts"]) == 2.0
    assert float(s.metrics["collision"]) == pytest.approx(cfg.reward_collision)
    assert float(s.metrics["n_passed"]) == 0.0


def test_collision_term_is_the_team_indicator_or_the_count_of_touching_robots():
    touching = jnp.array([True, False, True, False, False])
    assert float(collision(touching, per_robot=False)) == 1.0
    assert float(collision(touching, per_robot=True)) == 2.0
    assert float(collision(jnp.zeros(5, bool), per_robot=True)) == 0.0


# --------------------------------------------------------------------------- gate passage
def test_scripted_gate_passage_succeeds_and_ramming_fails(gate):
    env, reset, step = gate
    cfg = env.config
    s0 = reset(jax.random.PRNGKey(0))
    gate_y = 0.3  # an off-centre opening, as domain randomisation would place it
    mocap = s0.data.mocap_pos.at[env._gate_mocap, 1].set(gate_y)
    s0 = s0.replace(data=s0.data.replace(mocap_pos=mocap),
                    info={**s0.info, "gate_y": jnp.float32(gate_y)})

    # The queue of experiments/scripted_gate.py: one robot after the other, then park aside.
    queue = jax.jit(lambda state: scripted_gate.scripted(env, state))
    s, success_step, wall = s0, None, 0.0
    for t in range(env.episode_length):
        s = step(s, queue(s))
        wall += float(s.metrics["wall_contacts"])
        if success_step is None and float(s.info["success"]) == 1.0:
            success_step = t + 1
    assert success_step is not None and success_step < env.episode_length
    assert wall == 0.0
    assert float(s.metrics["n_passed"]) == cfg.n_agents
    assert float(s.metrics["all_passed"]) == pytest.approx(cfg.reward_all_passed)

    s = s0
    for _ in range(env.episode_length):
        s = step(s, jnp.array([[1.0, 0.0, 0.0]] * cfg.n_agents))
    assert float(s.info["success"]) == 0.0 and float(s.truncated) == 1.0


# --------------------------------------------------------------------------- pushbox
def test_mixed_seed_policy_plays_the_queue_in_its_share_of_the_envs(gate):
    # experiments/scripted_seeding.py: the first round(f * E) envs get the queue's commands.
    from experiments.scripted_seeding import mixed_seed_policy

    env, reset, _ = gate
    # Host-side stacking and slicing, and every policy jitted: eager jnp ops here compiled
    # ~200 small programs (5 s on 2 cores).
    states = jax.tree.map(lambda *xs: np.stack(xs), *[reset(jax.random.PRNGKey(k))
                                                      for k in range(4)])
    policy = jax.jit(mixed_seed_policy(env, 0.5))
    actions = np.asarray(policy(states, jax.random.PRNGKey(1)))
    first = jax.tree.map(lambda x: x[0], states)
    queue = np.asarray(jax.jit(lambda s: scripted_gate.scripted(env, s))(first))
    assert actions.shape == (4, env.num_agents, 3)
    np.testing.assert_allclose(actions[:2], np.stack([queue, queue]), atol=1e-6)
    assert np.abs(actions[2:] - queue).max() > 0.1 and np.abs(actions).max() <= 1.0
    uniform = jax.random.uniform(jax.random.PRNGKey(1), actions.shape, minval=-1.0, maxval=1.0)
    none_scripted = jax.jit(mixed_seed_policy(env, 0.0))(states, jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(none_scripted), np.asarray(uniform))


def test_gate_episodes_reports_who_passes_and_who_touches_a_wall(gate):
    from experiments.gate_episodes import summarise

    env, reset, _ = gate
    s0 = reset(jax.random.PRNGKey(0))
    # Three recorded steps: robot 0 crosses the pass line at step 2; robot 1 stands in the
    # gate wall (|y| > half the opening) at steps 2 and 3.
    poses = [[[1.0, -0.75, 0.0], [1.0, 0.75, 0.0]], [[3.0, -0.75, 0.0], [2.0, 0.75, 0.0]],
             [[4.0, 0.0, 0.0], [3.5, 1.0, 0.0]], [[4.5, 0.0, 0.0], [3.5, 1.0, 0.0]]]
    qpos = np.stack([env.robots.set_pose(s0.data.qpos, jnp.asarray(p)) for p in poses])
    mocap = np.repeat(np.asarray(s0.data.mocap_pos)[None, None], len(poses), 1)
    arrays = {"qpos": qpos[None], "mocap_pos": mocap, "alive": np.ones((1, 3)),
              "success": np.zeros((1, 3)), "reward": np.ones((1, 3))}
    report = summarise(env, arrays)
    assert report["first_through_step"] == [[2, -1]]
    assert report["wall_steps"] == [[0, 2]]
    assert report["final_xy"] == [[[4.5, 0.0], [3.5, 1.0]]]
    assert report["return"] == 3.0 and report["success"] == 0.0


def test_two_robots_push_box_straight_to_target(pushbox):
    env, reset, step = pushbox
    s0 = reset(jax.random.PRNGKey(0))
    box0 = np.array(env.box_pose(s0.data))
    target = np.array(s0.info["target"])
    s, _ = _run(step, s0, ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)), 20)
    box = np.array(env.box_pose(s.data))
    assert np.linalg.norm(target - box[:2]) < np.linalg.norm(target - box0[:2]) - 1.0
    assert abs(box[2]) < 0.05 and abs(box[1] - box0[1]) < 0.05  # straight, no turning
    assert float(s.metrics["box_contacts"]) == 2.0
    assert float(s.metrics["box_progress"]) > 0.0
    s, states = _run(step, s, ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)), 15)
    assert float(s.info["success"]) == 1.0
    done = [float(st.done) for st in states]
    assert 1.0 in done  # the episode terminates on the success step (+50 once)
    assert float(states[done.index(1.0)].metrics["success"]) == env.config.reward_success


def test_one_robot_off_centre_turns_the_box(pushbox):
    env, reset, step = pushbox
    s0 = reset(jax.random.PRNGKey(0))
    s, _ = _run(step, s0, ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)), 25)
    box = np.array(env.box_pose(s.data))
    # Pushed alone at 0.25 m off its centre line the box yaws away instead of going straight.
    assert abs(box[2]) > 0.2
    assert float(s.info["success"]) == 0.0


def test_box_rests_on_the_floor(pushbox):
    env, reset, step = pushbox
    s, _ = _run(step, reset(jax.random.PRNGKey(0)), np.zeros((2, 3)), 10)
    z = float(s.data.qpos[env._box_q + 2])  # slide-z displacement from the 0.5 m rest height
    assert abs(z) < 0.005
    assert np.abs(np.array(s.data.qvel[env._box_v:env._box_v + 4])).max() < 1e-3


# --------------------------------------------------------------------------- shepherd
def test_sheep_flees_an_approaching_dog(shepherd):
    env, reset, step = shepherd
    s = reset(jax.random.PRNGKey(0))
    pose = np.array(env.robots.pose(s.data))
    sheep0 = np.array(s.data.qpos[env._sheep_q])
    rel = sheep0 - pose[0, :2]
    pose[0, 2] = math.atan2(rel[1], rel[0])  # dog 0 faces the sheep
    s = _with_poses(env, s, pose)
    s = step(s, jnp.zeros((2, 3)))
    speed0 = float(s.metrics["sheep_speed"])
    s, _ = _run(step, s, ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)), 12)
    sheep = np.array(s.data.qpos[env._sheep_q])
    away = (sheep - sheep0) @ (rel / np.linalg.norm(rel))
    assert away > 0.15  # moved away from the dog
    assert float(s.metrics["sheep_speed"]) > 2 * speed0  # faster as the dog closes in
    dog = np.array(env.robots.pose(s.data))[0, :2]
    assert np.linalg.norm(sheep - dog) > 0.4  # kept its distance


def test_flee_law():
    cfg = ShepherdConfig()
    sheep = jnp.array([3.0, 0.0])
    v = flee_velocity(sheep, jnp.array([[2.0, 0.0], [3.0, -3.5]]), cfg)  # 2nd dog beyond 3 m
    np.testing.assert_allclose(v, [0.2, 0.0], atol=1e-6)  # 0.2 * rel / |rel|^2.8 at 1 m
    v = flee_velocity(sheep, jnp.array([[2.95, 0.0], [3.0, 0.05]]), cfg)
    np.testing.assert_allclose(jnp.linalg.norm(v), cfg.sheep_max_speed, rtol=1e-5)


def test_probe_go_controller_reads_the_observation_and_passes_the_gate(gate):
    # experiments/probe_actions.py's "go" branch steers from Gate's ego-centric observation
    # alone: a yawed robot in line with the opening drives through without touching a wall.
    from experiments.probe_actions import _point, go_command, pick_agent

    env, reset, step = gate
    cfg, n = env.config, env.config.n_agents
    s = reset(jax.random.PRNGKey(0))
    gate_y = float(s.info["gate_y"])
    s = _with_poses(env, s, [[2.6, gate_y + 0.1, 0.6], [1.0, gate_y + 1.2, 0.0]][:n])
    s = step(s, jnp.zeros((n, 3)))
    assert int(pick_agent(s.obs, n)) == 0
    wall = 0.0
    for _ in range(40):
        through = float(s.obs[0, -n]) > 0
        target = _point(s.obs, n, 3 if through else 4)[0]
        s = step(s, jnp.zeros((n, 3)).at[0].set(go_command(target)))
        wall += float(s.metrics["wall_contacts"])
    pose = np.array(env.robots.pose(s.data))
    assert pose[0, 0] > cfg.pass_x and wall == 0.0, (pose, wall)
