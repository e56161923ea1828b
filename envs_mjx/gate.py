"""Gate: N quadrupeds pass one after another through a 1 m opening (paper Multi-Quad, SPEC 3.2).

Scene: a corridor ``1.5 N`` m wide (``y in [-W/2, W/2]``) closed at ``x = 0`` and
``x = corridor_length`` by plane walls; a wall at ``x = gate_x`` with a ``gate_opening`` m
opening whose centre ``y`` is drawn per episode. Robots spawn at ``x = 1.0`` m, 1.5 m apart.
An agent has *passed* when ``x > pass_x``.

Observation per agent ``i`` (ego-centric by default; sizes for ``N`` agents):
  one-hot id (N) | [own x, y, sin, cos yaw (4) only if not ego-centric] |
  per other agent: x, y, yaw, distance, sin, cos of relative yaw (6 (N-1)) |
  x, y, distance of: gate centre, upper post, lower post, own target, the point 0.25 m behind
  the gate (15) | passed flags of all agents (N).
  N = 2: 25 values, N = 5: 49.

Reward (team, per step), each term scaled by ``reward_<term>``:
  progress    sum over agents not yet through of the decrease in distance to (pass_x, gate_y)
  forward     sum over agents of dx
  collision   1 if any robot touches a wall or another robot (scale -2); with
              ``collision_per_robot`` the number of robots that touch one
  all_passed  1 while all agents are through (scale +1)
  crowding    sum over pairs closer than crowding_radius = sqrt(0.5) of 1/d^2 (scale -0.1)
Success: all agents passed. Termination: wall contact if ``terminate_on_wall_collision``.
Episode: 5 (N + 1) s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import quad_common as qc
from envs_mjx.base import EnvConfig, MultiAgentEnv, Transition, _check


@dataclass(frozen=True)
class GateConfig(EnvConfig):
    """Gate task options (defaults: the paper's task; sim-to-real options from App. C)."""

    n_agents: int = 2
    """Number of robots, 2-5; the corridor is 1.5 * n_agents m wide."""
    corridor_length: float = 6.0
    """Length of the corridor (plane walls at x = 0 and x = corridor_length), m."""
    gate_x: float = 3.5
    """x of the gate wall's centre line, m."""
    gate_thickness: float = 0.1
    """Thickness of the gate wall, m."""
    gate_opening: float = 1.0
    """Width of the opening, m (two robots side by side do not fit)."""
    pass_x: float = 3.75
    """An agent has passed when x > pass_x (0.25 m behind the gate)."""
    target_x: float = 4.75
    """x of each agent's own target beyond the gate (its y is the agent's spawn lane)."""
    spawn_x: float = 1.0
    """Spawn x, m."""
    spawn_spacing: float = 1.5
    """Lateral spacing of the spawn lanes, m."""
    gate_offset_range: float = 0.5
    """Domain randomisation: opening centre y ~ U[-r, r] per episode (0 when not randomize)."""
    spawn_pos_noise: float = 0.15
    """Domain randomisation: uniform spawn position jitter (+-, m) per axis."""
    spawn_yaw_noise: float = 0.3
    """Domain randomisation: uniform spawn yaw jitter (+-, rad) around facing +x."""
    terminate_on_wall_collision: bool = False
    """End the episode when a robot touches a wall (it is penalised either way)."""
    collision_per_robot: bool = False
    """Count the robots in contact in the collision term instead of the team's indicator
    (SPEC's ``[collision]``). With many robots the indicator is on whenever any one robot is,
    so a robot that leaves a wall changes nothing while another still touches one."""
    crowding_radius: float = math.sqrt(0.5)
    """Pairs closer than this are penalised with 1/d^2, m."""
    reward_progress: float = 1.0
    reward_forward: float = 1.0
    reward_collision: float = -2.0
    reward_all_passed: float = 1.0
    reward_crowding: float = -0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(2 <= self.n_agents <= 5, self, "n_agents", "in [2, 5]")
        _check(0.4 < self.gate_opening < 1.5 * self.n_agents, self, "gate_opening",
               "in (0.4, corridor width)")
        width = 1.5 * self.n_agents
        _check(0 <= self.gate_offset_range <= width / 2 - self.gate_opening / 2 - 0.05, self,
               "gate_offset_range", "in [0, (corridor width - opening) / 2 - 0.05]")
        _check(0 < self.spawn_x < self.gate_x < self.pass_x < self.corridor_length, self,
               "gate_x", "with 0 < spawn_x < gate_x < pass_x < corridor_length")
        _check(self.pass_x < self.target_x < self.corridor_length, self, "target_x",
               "in (pass_x, corridor_length)")
        _check(0 <= self.spawn_pos_noise <= 0.5, self, "spawn_pos_noise", "in [0, 0.5]")
        _check(0 <= self.spawn_yaw_noise <= math.pi, self, "spawn_yaw_noise", "in [0, pi]")
        _check(self.crowding_radius > 0, self, "crowding_radius", "> 0")
        _check(self.gate_thickness > 0, self, "gate_thickness", "> 0")


class Gate(MultiAgentEnv):
    """The Gate task (see the module docstring)."""

    config_cls = GateConfig
    reward_terms = ("progress", "forward", "collision", "all_passed", "crowding")
    contact_kinds = ("robot_wall", "robot_robot")
    _counters = ("n_passed", "wall_contacts", "robot_contacts")

    config: GateConfig

    def _num_agents(self) -> int:
        return self.config.n_agents

    def _episode_seconds(self) -> float:
        return 5.0 * (self.config.n_agents + 1)

    @property
    def width(self) -> float:
        return 1.5 * self.config.n_agents

    # ------------------------------------------------------------------ scene
    def _build_spec(self) -> mujoco.MjSpec:
        cfg, w = self.config, self.width
        spec = qc.new_spec("gate", extent=cfg.corridor_length)
        walls = [
            qc.add_wall_plane(spec, "wall_back", (0.0, 0.0), (1, 0), w / 2),
            qc.add_wall_plane(spec, "wall_end", (cfg.corridor_length, 0.0), (-1, 0), w / 2),
            qc.add_wall_plane(spec, "wall_right", (cfg.corridor_length / 2, -w / 2), (0, 1),
                              cfg.corridor_length / 2),
            qc.add_wall_plane(spec, "wall_left", (cfg.corridor_length / 2, w / 2), (0, -1),
                              cfg.corridor_length / 2),
        ]
        # The gate is a mocap body: the opening moves per episode without recompiling. Each
        # half is a corridor wide, so it still reaches the side wall at the largest offset.
        gate = spec.worldbody.add_body(name="gate", mocap=True, pos=[cfg.gate_x, 0.0, 0.0])
        half = (cfg.gate_thickness / 2, w / 2)
        off = cfg.gate_opening / 2 + w / 2
        walls.append(qc.add_box_geom(gate, "gate_upper", (0.0, off), half))
        walls.append(qc.add_box_geom(gate, "gate_lower", (0.0, -off), half))

        self.robots.add_to_spec(spec, qc.ROBOT_RGBA)
        self.add_robot_pairs(spec, walls)
        return spec

    def _bind(self, mj_model: mujoco.MjModel) -> None:
        cfg, n = self.config, self.config.n_agents
        self._gate_mocap = int(mj_model.body("gate").mocapid[0])
        self._others = qc.others_index(n)
        self._ids = jnp.eye(n, dtype=jnp.float32)
        self._lanes = jnp.asarray((np.arange(n) - (n - 1) / 2) * cfg.spawn_spacing, jnp.float32)

    # ---------------------------------------------------------------- episode
    def _init_episode(self, key: jax.Array, data: mjx.Data) -> tuple[mjx.Data, dict[str, Any]]:
        cfg, n = self.config, self.config.n_agents
        k_gate, k_pos, k_yaw = jax.random.split(key, 3)
        gate_y = jnp.zeros((), jnp.float32)
        pose = jnp.stack([jnp.full((n,), cfg.spawn_x), self._lanes, jnp.zeros((n,))], -1)
        if cfg.randomize:
            r = cfg.gate_offset_range
            gate_y = jax.random.uniform(k_gate, (), jnp.float32, -r, r)
            jitter = cfg.spawn_pos_noise * jax.random.uniform(k_pos, (n, 2), jnp.float32, -1, 1)
            yaw = cfg.spawn_yaw_noise * jax.random.uniform(k_yaw, (n,), jnp.float32, -1, 1)
            pose = pose + jnp.concatenate([jitter, yaw[:, None]], -1)
        qpos = self.robots.set_pose(data.qpos, pose)
        mocap = data.mocap_pos.at[self._gate_mocap].set(jnp.stack([cfg.gate_x, gate_y, 0.0]))
        data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), mocap_pos=mocap,
                            ctrl=jnp.zeros_like(data.ctrl))
        targets = jnp.stack([jnp.full((n,), cfg.target_x), self._lanes], -1)
        return data, {"gate_y": gate_y, "targets": targets}

    # ------------------------------------------------------------ observation
    def _points(self, info: dict[str, Any]) -> jax.Array:
        """Gate centre, upper post, lower post, point behind the gate: ``(4, 2)``."""
        cfg, y = self.config, info["gate_y"]
        h = cfg.gate_opening / 2
        x = jnp.array([cfg.gate_x, cfg.gate_x, cfg.gate_x, cfg.pass_x])
        return jnp.stack([x, jnp.stack([y, y + h, y - h, y])], -1)

    def _observe(self, data: mjx.Data, info: dict[str, Any], key: jax.Array) -> jax.Array:
        cfg, ego = self.config, self.config.ego_centric
        pose = self.robots.pose(data)
        passed = (pose[:, 0] > cfg.pass_x).astype(jnp.float32)
        pose = pose + self.noise(key, pose.shape, cfg.obs_noise_std)  # measured poses
        pts = self._points(info)
        # Per agent the 5 points in the documented order (own target is 4th).
        per_agent = jnp.concatenate(
            [jnp.broadcast_to(pts[:3], (cfg.n_agents, 3, 2)), info["targets"][:, None],
             jnp.broadcast_to(pts[3:], (cfg.n_agents, 1, 2))], axis=1)
        return jnp.concatenate([
            self._ids,
            qc.own_pose_features(pose, ego),
            qc.pose_features(pose[self._others], pose, ego),
            qc.point_features(per_agent, pose, ego),
            jnp.broadcast_to(passed, (cfg.n_agents, cfg.n_agents)),
        ], axis=-1)

    # ----------------------------------------------------------------- reward
    def _evaluate(self, prev, data, info, hits) -> Transition:
        cfg = self.config
        p0, p1 = self.robots.pose(prev)[:, :2], self.robots.pose(data)[:, :2]
        goal = jnp.stack([cfg.pass_x, info["gate_y"]])
        passed0, passed1 = p0[:, 0] > cfg.pass_x, p1[:, 0] > cfg.pass_x
        wall, robot = hits["robot_wall"], hits["robot_robot"]
        d = qc.pair_distances(p1)
        terms = {
            "progress": progress(p0, p1, goal, passed0),
            "forward": jnp.sum(p1[:, 0] - p0[:, 0]),
            "collision": collision(wall | robot, cfg.collision_per_robot),
            "all_passed": jnp.all(passed1).astype(jnp.float32),
            "crowding": crowding(d, cfg.crowding_radius),
        }
        terminated = jnp.any(wall) if cfg.terminate_on_wall_collision else jnp.array(False)
        counters = {
            "n_passed": jnp.sum(passed1),
            "wall_contacts": jnp.sum(wall),
            "robot_contacts": jnp.sum(robot),
        }
        return Transition(terms, jnp.all(passed1), terminated, {}, counters)


def progress(p0: jax.Array, p1: jax.Array, goal: jax.Array, passed: jax.Array) -> jax.Array:
    """Summed decrease of distance to ``goal`` ``(2,)`` of agents (``(N, 2)``) not yet through."""
    d0 = jnp.linalg.norm(p0 - goal, axis=-1)
    d1 = jnp.linalg.norm(p1 - goal, axis=-1)
    return jnp.sum(jnp.where(passed, 0.0, d0 - d1))


def collision(touching: jax.Array, per_robot: bool) -> jax.Array:
    """The collision term from per-robot contact flags ``(N,)``: any robot (the team's
    indicator) or, ``per_robot``, how many."""
    touching = touching.astype(jnp.float32)
    return jnp.sum(touching) if per_robot else jnp.max(touching)


def crowding(d: jax.Array, radius: float) -> jax.Array:
    """Sum of ``1/d^2`` over pairs closer than ``radius`` (d floored at 5 cm)."""
    return jnp.sum(jnp.where(d < radius, 1.0 / jnp.maximum(d, 0.05) ** 2, 0.0))
