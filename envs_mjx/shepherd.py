"""Shepherd: two quadruped "dogs" herd a sheep through a gate (paper Multi-Quad, SPEC 3.2).

Scene: a corridor 4 m wide (``y in [-2, 2]``) closed at ``x = 0`` and ``x = corridor_length``
by plane walls; a gate wall at ``x = gate_x = 5`` with a 0.8 m opening whose centre ``y`` is
drawn per episode from U[-0.5, 0.5]. Dogs spawn at (1.25, +-1.0); the sheep at (3, 0) +- 0.3.

The sheep (radius 0.2 m, 5 kg; a vertical capsule since MJX rejects cylinder-box collisions)
is a planar body with force-limited velocity servos, so it still collides with walls and dogs.
Once per control step its target velocity is set away from the dogs,
``v = sum_dogs 0.2 rel / |rel|^2.8`` (rel = sheep - dog; dogs beyond 3 m ignored), with the
speed clipped to 2 m/s (the paper's DJI EP moved away from the herding robots with speed
inversely related to distance).

Observation per agent (ego-centric by default), 27 values:
  one-hot id (2) | [own x, y, sin, cos yaw (4) only if not ego-centric] |
  other dog x, y, yaw, distance, sin, cos (6) | sheep x, y, distance (3) |
  sheep velocity x, y, speed (3) | gate centre, upper post, lower post x, y, distance (9) |
  gate centre - sheep x, y, norm (3) | sheep-passed flag (1).

Reward (team, per step; scaled by ``reward_<term>``):
  passed    1 per step while the sheep is past x = pass_x (= 5) [1] (chosen over a one-off
            bonus: it keeps rewarding holding the sheep through, without a termination)
  sheep_dx  the sheep's x displacement this step, m [2]
Success: the sheep's centre past x = pass_x. Episode 15 s.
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
from envs_mjx.base import EnvConfig, MultiAgentEnv, Pair, Transition, _check
from envs_mjx.robots import TRUNK_HEIGHT

CORRIDOR_HALF_WIDTH = 2.0
SHEEP_RADIUS = 0.2
SHEEP_HALF_LENGTH = 0.1
SHEEP_MASS = 5.0
# kv * dt / m = 100 * 0.025 / 5 = 0.5, as for the robots: stable under Euler at 25 ms.
SHEEP_KV = 100.0
SHEEP_FORCE = 50.0


@dataclass(frozen=True)
class ShepherdConfig(EnvConfig):
    """Shepherd task options (defaults: the paper's task; sim-to-real options from App. C)."""

    corridor_length: float = 7.0
    """Length of the corridor (plane walls at x = 0 and x = corridor_length), m."""
    gate_x: float = 5.0
    """x of the gate wall's centre line, m."""
    gate_thickness: float = 0.1
    """Thickness of the gate wall, m."""
    gate_opening: float = 0.8
    """Width of the opening, m."""
    gate_offset_range: float = 0.5
    """Domain randomisation: opening centre y ~ U[-r, r] per episode (0 when not randomize)."""
    pass_x: float = 5.0
    """The sheep has passed when its centre's x > pass_x."""
    dog_spawn: tuple[float, float] = (1.25, 1.0)
    """Dogs spawn at (x, +-y), m."""
    sheep_spawn: tuple[float, float] = (3.0, 0.0)
    """Nominal sheep spawn (x, y), m."""
    sheep_spawn_noise: float = 0.3
    """Domain randomisation: uniform +- jitter of the sheep spawn per axis, m."""
    dog_pos_noise: float = 0.15
    """Domain randomisation: uniform +- dog spawn jitter per axis, m."""
    dog_yaw_noise: float = 0.3
    """Domain randomisation: uniform +- dog spawn yaw around facing +x, rad."""
    flee_gain: float = 0.2
    """Sheep flee velocity gain (m^2.8/s): v = gain * rel / |rel|^2.8 per dog."""
    flee_exponent: float = 2.8
    """Exponent of |rel| in the flee law."""
    flee_radius: float = 3.0
    """Dogs farther than this are ignored, m."""
    sheep_max_speed: float = 2.0
    """Sheep speed clip, m/s."""
    reward_passed: float = 1.0
    reward_sheep_dx: float = 2.0

    def __post_init__(self) -> None:
        super().__post_init__()
        w = CORRIDOR_HALF_WIDTH
        _check(2 * SHEEP_RADIUS < self.gate_opening < 2 * w, self, "gate_opening",
               "in (sheep diameter, corridor width)")
        _check(0 <= self.gate_offset_range <= w - self.gate_opening / 2 - 0.05, self,
               "gate_offset_range", "in [0, (corridor width - opening) / 2 - 0.05]")
        _check(self.sheep_spawn[0] < self.gate_x < self.corridor_length - 0.5, self, "gate_x",
               "between the sheep spawn and corridor_length - 0.5")
        _check(0 < self.dog_spawn[0] < self.sheep_spawn[0] and abs(self.dog_spawn[1]) < w - 0.3,
               self, "dog_spawn", "behind the sheep, inside the corridor")
        _check(abs(self.sheep_spawn[1]) + self.sheep_spawn_noise < w - 0.3, self, "sheep_spawn",
               "inside the corridor (with its noise)")
        _check(0 <= self.sheep_spawn_noise <= 1.0, self, "sheep_spawn_noise", "in [0, 1]")
        _check(0 <= self.dog_pos_noise <= 0.5, self, "dog_pos_noise", "in [0, 0.5]")
        _check(0 <= self.dog_yaw_noise <= math.pi, self, "dog_yaw_noise", "in [0, pi]")
        _check(self.flee_gain >= 0, self, "flee_gain", ">= 0")
        _check(self.flee_exponent > 1, self, "flee_exponent", "> 1")
        _check(self.flee_radius > 0, self, "flee_radius", "> 0")
        _check(self.sheep_max_speed > 0, self, "sheep_max_speed", "> 0")


class Shepherd(MultiAgentEnv):
    """The Shepherd task (see the module docstring)."""

    config_cls = ShepherdConfig
    reward_terms = ("passed", "sheep_dx")
    contact_kinds = ("robot_wall", "robot_robot", "robot_sheep", "sheep_env")
    _counters = ("sheep_x", "sheep_speed", "wall_contacts")

    config: ShepherdConfig

    def _num_agents(self) -> int:
        return 2

    # ------------------------------------------------------------------ scene
    def _build_spec(self) -> mujoco.MjSpec:
        cfg, w = self.config, CORRIDOR_HALF_WIDTH
        length = cfg.corridor_length
        spec = qc.new_spec("shepherd", extent=length)
        walls = [
            qc.add_wall_plane(spec, "wall_back", (0.0, 0.0), (1, 0), w),
            qc.add_wall_plane(spec, "wall_end", (length, 0.0), (-1, 0), w),
            qc.add_wall_plane(spec, "wall_right", (length / 2, -w), (0, 1), length / 2),
            qc.add_wall_plane(spec, "wall_left", (length / 2, w), (0, -1), length / 2),
        ]
        gate = spec.worldbody.add_body(name="gate", mocap=True, pos=[cfg.gate_x, 0.0, 0.0])
        half = (cfg.gate_thickness / 2, w)
        off = cfg.gate_opening / 2 + w
        walls.append(qc.add_box_geom(gate, "gate_upper", (0.0, off), half))
        walls.append(qc.add_box_geom(gate, "gate_lower", (0.0, -off), half))

        sheep = spec.worldbody.add_body(name="sheep", pos=[0.0, 0.0, TRUNK_HEIGHT])
        for axis, name in (([1, 0, 0], "sheep_x"), ([0, 1, 0], "sheep_y")):
            sheep.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
            act = spec.add_actuator(name=f"{name}_v", target=name,
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_velocity(kv=SHEEP_KV)
            act.ctrllimited, act.ctrlrange = True, [-cfg.sheep_max_speed, cfg.sheep_max_speed]
            act.forcelimited, act.forcerange = True, [-SHEEP_FORCE, SHEEP_FORCE]
        sheep.add_geom(name="sheep_geom", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                       size=[SHEEP_RADIUS, SHEEP_HALF_LENGTH, 0], mass=SHEEP_MASS,
                       rgba=[0.95, 0.95, 0.95, 1.0], contype=0, conaffinity=0)

        self.robots.add_to_spec(spec, qc.ROBOT_RGBA)
        for wall in walls:
            self.add_pair(spec, Pair("sheep_geom", wall, "sheep_env"))
        self.add_robot_pairs(spec, walls, objects=(Pair("", "sheep_geom", "robot_sheep"),))
        return spec

    def _bind(self, mj_model: mujoco.MjModel) -> None:
        jids = np.array([mj_model.joint(n).id for n in ("sheep_x", "sheep_y")])
        self._sheep_q = mj_model.jnt_qposadr[jids]
        self._sheep_v = mj_model.jnt_dofadr[jids]
        self._sheep_act = np.array([mj_model.actuator(n).id for n in ("sheep_x_v", "sheep_y_v")])
        self._gate_mocap = int(mj_model.body("gate").mocapid[0])
        self._others = qc.others_index(2)
        self._ids = jnp.eye(2, dtype=jnp.float32)

    # ---------------------------------------------------------------- episode
    def _init_episode(self, key: jax.Array, data: mjx.Data) -> tuple[mjx.Data, dict[str, Any]]:
        cfg = self.config
        ks = jax.random.split(key, 4)
        dx, dy = cfg.dog_spawn
        pose = jnp.array([[dx, dy, 0.0], [dx, -dy, 0.0]], jnp.float32)
        sheep = jnp.asarray(cfg.sheep_spawn, jnp.float32)
        gate_y = jnp.zeros((), jnp.float32)
        if cfg.randomize:
            u = lambda k, shape, r: r * jax.random.uniform(k, shape, jnp.float32, -1, 1)  # noqa: E731
            pose = pose + jnp.concatenate(
                [u(ks[0], (2, 2), cfg.dog_pos_noise), u(ks[1], (2, 1), cfg.dog_yaw_noise)], -1)
            sheep = sheep + u(ks[2], (2,), cfg.sheep_spawn_noise)
            gate_y = u(ks[3], (), cfg.gate_offset_range)
        qpos = self.robots.set_pose(data.qpos, pose).at[self._sheep_q].set(sheep)
        mocap = data.mocap_pos.at[self._gate_mocap].set(jnp.stack([cfg.gate_x, gate_y, 0.0]))
        data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), mocap_pos=mocap,
                            ctrl=jnp.zeros_like(data.ctrl))
        return data, {"gate_y": gate_y}

    def _pre_physics(self, data: mjx.Data, info: dict[str, Any]) -> mjx.Data:
        # The sheep's own controller, at the control rate (as the real DJI EP's).
        v = flee_velocity(data.qpos[self._sheep_q], self.robots.pose(data)[:, :2], self.config)
        return data.replace(ctrl=data.ctrl.at[self._sheep_act].set(v))

    # ------------------------------------------------------------ observation
    def _gate_points(self, info: dict[str, Any]) -> jax.Array:
        """Gate centre, upper post, lower post: ``(3, 2)``."""
        cfg, y = self.config, info["gate_y"]
        h = cfg.gate_opening / 2
        return jnp.stack([jnp.full((3,), cfg.gate_x), jnp.stack([y, y + h, y - h])], -1)

    def _observe(self, data: mjx.Data, info: dict[str, Any], key: jax.Array) -> jax.Array:
        cfg, ego = self.config, self.config.ego_centric
        k_r, k_s = jax.random.split(key)
        sheep_true = data.qpos[self._sheep_q]
        passed = (sheep_true[0] > cfg.pass_x).astype(jnp.float32)
        pose = self.robots.pose(data) + self.noise(k_r, (2, 3), cfg.obs_noise_std)
        sheep = sheep_true + self.noise(k_s, (2,), cfg.obs_noise_std)
        gate = self._gate_points(info)
        return jnp.concatenate([
            self._ids,
            qc.own_pose_features(pose, ego),
            qc.pose_features(pose[self._others], pose, ego),
            qc.point_features(sheep[None], pose, ego),
            qc.vector_features(data.qvel[self._sheep_v][None], pose[:, 2], ego),
            qc.point_features(gate, pose, ego),
            qc.vector_features((gate[0] - sheep)[None], pose[:, 2], ego),
            jnp.full((2, 1), passed),
        ], axis=-1)

    # ----------------------------------------------------------------- reward
    def _evaluate(self, prev, data, info, hits) -> Transition:
        cfg = self.config
        x0, x1 = prev.qpos[self._sheep_q[0]], data.qpos[self._sheep_q[0]]
        passed = x1 > cfg.pass_x
        terms = {"passed": passed.astype(jnp.float32), "sheep_dx": x1 - x0}
        counters = {
            "sheep_x": x1,
            "sheep_speed": jnp.linalg.norm(data.qvel[self._sheep_v]),
            "wall_contacts": jnp.sum(hits["robot_wall"]),
        }
        return Transition(terms, passed, jnp.array(False), {}, counters)


def flee_velocity(sheep: jax.Array, dogs: jax.Array, cfg: ShepherdConfig) -> jax.Array:
    """Sheep target velocity ``(2,)`` away from the dogs ``(N, 2)`` (module docstring)."""
    rel = sheep - dogs  # (N, 2)
    dist = jnp.maximum(jnp.linalg.norm(rel, axis=-1, keepdims=True), 1e-3)
    push = cfg.flee_gain * rel / dist**cfg.flee_exponent
    v = jnp.sum(jnp.where(dist < cfg.flee_radius, push, 0.0), axis=0)
    speed = jnp.linalg.norm(v)
    return v * jnp.minimum(1.0, cfg.sheep_max_speed / jnp.maximum(speed, 1e-6))
