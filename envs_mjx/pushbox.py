"""PushBox: two quadrupeds push a 1 m box onto a target (paper Multi-Quad, SPEC 3.2).

Scene: a 5 x 4 m arena (``x in [0, 5]``, ``y in [-2, 2]``) bounded by plane walls; a
1 x 1 x 1 m, 6 kg box that slides, yaws and rests on the floor under gravity (kept upright),
with explicit box-floor friction pairs at four corner feet (0.6 by default, randomised in
[0.5, 0.75]: the real cardboard box had ~0.5); box spawn (2, 0) +- 0.2, target (4, 0) +- 0.2;
the robots spawn behind the box (smaller x) on either side of its centre line.
The box is large compared with a robot: one robot pushing off-centre turns it, so steering needs
both (App. C; checked in tests/test_envs_quad_physics.py).

Observation per agent (ego-centric by default), 32 values:
  one-hot id (2) | [own x, y, sin, cos yaw (4) only if not ego-centric] |
  other robot x, y, yaw, distance, sin, cos (6) | box x, y, yaw, distance, sin, cos (6) |
  target x, y, distance (3) | target - box x, y, norm (3) | four box corners x, y, distance (12).

Reward (team mean over agents; each term scaled by ``reward_<term>``, defaults in brackets):
  step            1 every step [-0.1]
  success         1 on the step the box reaches the target [+50] (episode ends by default)
  box_progress    decrease of the box-target distance, m [10]
  approach        mean decrease of each robot's distance to its nearest push point, m [1]
                  (push points: 0.74 m behind the box centre along box->target, +-0.25 lateral)
  heading         mean cos(angle between robot heading and box->target) [0.02]
  push            mean robot-box contact x box speed toward the target (m/s, clipped to 1) [0.5]
  proximity       mean exp(-d^2 / 0.5), d = distance to the nearest push point [0.05]
  face_alignment  cos(4 (box yaw - direction box->target)): a box face points at the target [0.05]
Success: box centre within 0.3 m of the target. Episode 15 s.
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
from envs_mjx.robots import TRUNK_HALF_SIZE

ARENA_X = (0.0, 5.0)
ARENA_Y = (-2.0, 2.0)
BOX_HALF = 0.5
FOOT_RADIUS = 0.02
# Push points sit just behind the box face a robot would push (trunk half-length + 5 cm).
PUSH_BACK = BOX_HALF + TRUNK_HALF_SIZE[0] + 0.05
PUSH_LATERAL = 0.25


@dataclass(frozen=True)
class PushBoxConfig(EnvConfig):
    """PushBox task options (defaults: the paper's task; sim-to-real options from App. C)."""

    box_mass: float = 6.0
    """Nominal box mass, kg."""
    box_mass_range: tuple[float, float] = (5.0, 7.0)
    """Domain randomisation: box mass ~ U[range] per episode (nominal when not randomize)."""
    box_friction: float = 0.6
    """Nominal box-floor friction coefficient."""
    box_friction_range: tuple[float, float] = (0.5, 0.75)
    """Domain randomisation: box-floor friction ~ U[range] per episode."""
    robot_box_friction: float = 0.0
    """Friction between a robot's trunk and the box; 0 = frictionless contact (condim 1).
    The default is 0: with friction (condim 3) the fixed-height trunk's pyramidal friction
    produced spurious vertical impulses that launched the box (MJX, 4 Newton iterations)."""
    box_spawn: tuple[float, float] = (2.0, 0.0)
    """Nominal box spawn (x, y), m."""
    target: tuple[float, float] = (4.0, 0.0)
    """Nominal target (x, y), m."""
    spawn_noise: float = 0.2
    """Domain randomisation: uniform +- jitter of box spawn and target per axis, m."""
    box_yaw_noise: float = 0.2
    """Domain randomisation: uniform +- box spawn yaw, rad."""
    robot_pos_noise: float = 0.15
    """Domain randomisation: uniform +- robot spawn jitter per axis, m."""
    robot_yaw_noise: float = 0.3
    """Domain randomisation: uniform +- robot spawn yaw around facing +x, rad."""
    robot_spawn_offset: tuple[float, float] = (1.2, 0.25)
    """Robots spawn at box - (dx, -+dy): behind the box on either side of its centre line."""
    success_radius: float = 0.3
    """Success when the box centre is this close to the target, m."""
    terminate_on_success: bool = True
    reward_step: float = -0.1
    reward_success: float = 50.0
    reward_box_progress: float = 10.0
    reward_approach: float = 1.0
    reward_heading: float = 0.02
    reward_push: float = 0.5
    reward_proximity: float = 0.05
    reward_face_alignment: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.box_mass > 0, self, "box_mass", "> 0")
        lo, hi = self.box_mass_range
        _check(0 < lo <= hi, self, "box_mass_range", "(lo, hi) with 0 < lo <= hi")
        _check(self.box_friction > 0, self, "box_friction", "> 0")
        lo, hi = self.box_friction_range
        _check(0 < lo <= hi <= 2, self, "box_friction_range", "(lo, hi) with 0 < lo <= hi <= 2")
        _check(self.robot_box_friction >= 0, self, "robot_box_friction", ">= 0")
        for name in ("box_spawn", "target"):
            x, y = getattr(self, name)
            _check(ARENA_X[0] + 0.8 <= x <= ARENA_X[1] - 0.8 and abs(y) <= ARENA_Y[1] - 0.8,
                   self, name, "inside the arena with 0.8 m clearance")
        _check(0 <= self.spawn_noise <= 0.5, self, "spawn_noise", "in [0, 0.5]")
        _check(0 <= self.box_yaw_noise <= math.pi / 4, self, "box_yaw_noise", "in [0, pi/4]")
        _check(0 <= self.robot_pos_noise <= 0.3, self, "robot_pos_noise", "in [0, 0.3]")
        _check(0 <= self.robot_yaw_noise <= math.pi, self, "robot_yaw_noise", "in [0, pi]")
        _check(self.robot_spawn_offset[0] >= BOX_HALF + 0.5, self, "robot_spawn_offset",
               "(dx, dy) with dx >= 1.0 (clear of the box)")
        _check(self.success_radius > 0, self, "success_radius", "> 0")


class PushBox(MultiAgentEnv):
    """The PushBox task (see the module docstring)."""

    config_cls = PushBoxConfig
    reward_terms = ("step", "success", "box_progress", "approach", "heading", "push",
                    "proximity", "face_alignment")
    contact_kinds = ("robot_wall", "robot_robot", "robot_box", "box_env")
    _counters = ("box_dist", "box_contacts", "wall_contacts")

    config: PushBoxConfig

    def _num_agents(self) -> int:
        return 2

    # ------------------------------------------------------------------ scene
    def _build_spec(self) -> mujoco.MjSpec:
        cfg = self.config
        (x0, x1), (y0, y1) = ARENA_X, ARENA_Y
        xm, hx, hy = (x0 + x1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
        spec = qc.new_spec("pushbox", extent=x1)
        walls = [
            qc.add_wall_plane(spec, "wall_back", (x0, 0.0), (1, 0), hy),
            qc.add_wall_plane(spec, "wall_end", (x1, 0.0), (-1, 0), hy),
            qc.add_wall_plane(spec, "wall_right", (xm, y0), (0, 1), hx),
            qc.add_wall_plane(spec, "wall_left", (xm, y1), (0, -1), hx),
        ]
        # The box slides, falls and yaws (x, y, z, yaw joints) but cannot roll or pitch: a free
        # 1 m cube pushed at the robots' 0.3 m height by 2 x 70 N rocked up to ~15 deg and, on
        # impacts, tipped over (tipping needs only ~98 N here). The paper's real box was 0.5 m
        # tall and never tipped, so keeping it upright is the faithful choice.
        box = spec.worldbody.add_body(name="box", pos=[0.0, 0.0, BOX_HALF])
        for suffix, jtype, axis in (
            ("x", mujoco.mjtJoint.mjJNT_SLIDE, [1, 0, 0]),
            ("y", mujoco.mjtJoint.mjJNT_SLIDE, [0, 1, 0]),
            ("z", mujoco.mjtJoint.mjJNT_SLIDE, [0, 0, 1]),
            ("yaw", mujoco.mjtJoint.mjJNT_HINGE, [0, 0, 1]),
        ):
            box.add_joint(name=f"box_{suffix}", type=jtype, axis=axis)
        box.add_geom(name="box_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX_HALF] * 3,
                     mass=cfg.box_mass, rgba=[0.75, 0.55, 0.3, 1.0], contype=0, conaffinity=0)
        # The box stands on four small spheres at its bottom corners. MJX's plane-box collider
        # keeps only vertices within 1 mm of the deepest one, so a slightly tilted box rested
        # on one corner, sank 1-2 cm and kept spinning; sphere-plane contacts are always there.
        foot = BOX_HALF - FOOT_RADIUS
        for i, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
            box.add_geom(name=f"box_foot{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                         size=[FOOT_RADIUS, 0, 0], pos=[sx * foot, sy * foot, -foot], mass=0.0,
                         rgba=[0.4, 0.3, 0.2, 1.0], contype=0, conaffinity=0, group=3)
        # The target: a flat visual marker.
        spec.worldbody.add_body(name="target", mocap=True, pos=[*cfg.target, 0.0]).add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX, size=[cfg.success_radius, cfg.success_radius, 0.002],
            rgba=[0.2, 0.8, 0.2, 0.5], contype=0, conaffinity=0)

        self.robots.add_to_spec(spec, qc.ROBOT_RGBA)
        # Box-floor friction is what makes pushing (and turning) the box realistic: explicit
        # pair with pyramidal friction (condim 3); its coefficient is randomised per episode.
        for i in range(4):
            self.add_pair(spec, Pair(f"box_foot{i}", "floor", "box_env", 3, cfg.box_friction))
        for wall in walls:
            self.add_pair(spec, Pair("box_geom", wall, "box_env"))
        condim = 3 if cfg.robot_box_friction > 0 else 1
        box = Pair("", "box_geom", "robot_box", condim, cfg.robot_box_friction)
        self.add_robot_pairs(spec, walls, objects=(box,))
        return spec

    def _bind(self, mj_model: mujoco.MjModel) -> None:
        jids = [mj_model.joint(f"box_{s}").id for s in ("x", "y", "z", "yaw")]
        self._box_qpose = mj_model.jnt_qposadr[np.array(jids)[[0, 1, 3]]]  # x, y, yaw
        self._box_q = int(mj_model.jnt_qposadr[jids[0]])
        self._box_v = int(mj_model.jnt_dofadr[jids[0]])
        self._box_body = mj_model.body("box").id
        self._target_mocap = int(mj_model.body("target").mocapid[0])
        floor = mj_model.geom("floor").id
        self._floor_pairs = np.flatnonzero(
            (mj_model.pair_geom1 == floor) | (mj_model.pair_geom2 == floor))
        self._others = qc.others_index(2)
        self._ids = jnp.eye(2, dtype=jnp.float32)
        corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float32) * BOX_HALF
        self._corners = jnp.asarray(corners)

    # ---------------------------------------------------------------- episode
    def _init_episode(self, key: jax.Array, data: mjx.Data) -> tuple[mjx.Data, dict[str, Any]]:
        cfg = self.config
        ks = jax.random.split(key, 7)
        box = jnp.asarray(cfg.box_spawn, jnp.float32)
        target = jnp.asarray(cfg.target, jnp.float32)
        box_yaw = jnp.zeros((), jnp.float32)
        mass = jnp.float32(cfg.box_mass)
        friction = jnp.float32(cfg.box_friction)
        dx, dy = cfg.robot_spawn_offset
        pose = jnp.array([[-dx, dy, 0.0], [-dx, -dy, 0.0]], jnp.float32)
        if cfg.randomize:
            u = lambda k, shape, r: r * jax.random.uniform(k, shape, jnp.float32, -1, 1)  # noqa: E731
            box = box + u(ks[0], (2,), cfg.spawn_noise)
            target = target + u(ks[1], (2,), cfg.spawn_noise)
            box_yaw = u(ks[2], (), cfg.box_yaw_noise)
            pose = pose + jnp.concatenate(
                [u(ks[3], (2, 2), cfg.robot_pos_noise), u(ks[4], (2, 1), cfg.robot_yaw_noise)], -1)
            mass = jax.random.uniform(ks[5], (), jnp.float32, *cfg.box_mass_range)
            friction = jax.random.uniform(ks[6], (), jnp.float32, *cfg.box_friction_range)
        pose = pose.at[:, :2].add(box)
        qpos = self.robots.set_pose(data.qpos, pose)
        qpos = qpos.at[self._box_qpose].set(jnp.concatenate([box, box_yaw[None]]))
        mocap = data.mocap_pos.at[self._target_mocap].set(jnp.concatenate([target, jnp.zeros(1)]))
        data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), mocap_pos=mocap,
                            ctrl=jnp.zeros_like(data.ctrl))
        return data, {"target": target, "box_mass": mass, "friction": friction}

    def _episode_model(self, info: dict[str, Any]) -> mjx.Model:
        m = self.mjx_model
        scale = info["box_mass"] / self.config.box_mass
        b = self._box_body
        return m.replace(
            pair_friction=m.pair_friction.at[self._floor_pairs, :2].set(info["friction"]),
            body_mass=m.body_mass.at[b].multiply(scale),
            body_inertia=m.body_inertia.at[b].multiply(scale),
        )

    # --------------------------------------------------------------- geometry
    def box_pose(self, data: mjx.Data) -> jax.Array:
        """Box (x, y, yaw) ``(3,)``."""
        return data.qpos[self._box_qpose]

    def _corners_world(self, box: jax.Array) -> jax.Array:
        return box[:2] + qc.rotate(self._corners, box[2])  # (4, 2)

    def _push_points(self, box: jax.Array, target: jax.Array) -> jax.Array:
        """The two push points behind the box along box->target: ``(2, 2)``."""
        u = target - box[:2]
        u = u / jnp.maximum(jnp.linalg.norm(u), 1e-6)
        perp = jnp.stack([-u[1], u[0]])
        return box[:2] - PUSH_BACK * u + PUSH_LATERAL * jnp.stack([perp, -perp])

    # ------------------------------------------------------------ observation
    def _observe(self, data: mjx.Data, info: dict[str, Any], key: jax.Array) -> jax.Array:
        cfg, ego = self.config, self.config.ego_centric
        k_r, k_b = jax.random.split(key)
        pose = self.robots.pose(data) + self.noise(k_r, (2, 3), cfg.obs_noise_std)
        box = self.box_pose(data) + self.noise(k_b, (3,), cfg.obs_noise_std)
        target = info["target"]
        return jnp.concatenate([
            self._ids,
            qc.own_pose_features(pose, ego),
            qc.pose_features(pose[self._others], pose, ego),
            qc.pose_features(box[None], pose, ego),
            qc.point_features(target[None], pose, ego),
            qc.vector_features((target - box[:2])[None], pose[:, 2], ego),
            qc.point_features(self._corners_world(box), pose, ego),
        ], axis=-1)

    # ----------------------------------------------------------------- reward
    def _evaluate(self, prev, data, info, hits) -> Transition:
        cfg, target = self.config, info["target"]
        box0, box1 = self.box_pose(prev), self.box_pose(data)
        pose0, pose1 = self.robots.pose(prev), self.robots.pose(data)
        d_box0 = jnp.linalg.norm(box0[:2] - target)
        d_box1 = jnp.linalg.norm(box1[:2] - target)
        box_progress = d_box0 - d_box1
        d_push0 = nearest_distance(pose0[:, :2], self._push_points(box0, target))
        d_push1 = nearest_distance(pose1[:, :2], self._push_points(box1, target))
        u = target - box1[:2]
        direction = jnp.arctan2(u[1], u[0])
        touch = hits["robot_box"].astype(jnp.float32)
        success = d_box1 < cfg.success_radius
        terms = {
            "step": jnp.float32(1.0),
            "success": success.astype(jnp.float32),
            "box_progress": box_progress,
            "approach": jnp.mean(d_push0 - d_push1),
            "heading": jnp.mean(jnp.cos(pose1[:, 2] - direction)),
            "push": jnp.mean(touch) * jnp.clip(box_progress / cfg.ctrl_dt, 0.0, 1.0),
            "proximity": jnp.mean(jnp.exp(-(d_push1**2) / 0.5)),
            "face_alignment": jnp.cos(4.0 * (box1[2] - direction)),
        }
        counters = {
            "box_dist": d_box1,
            "box_contacts": jnp.sum(touch),
            "wall_contacts": jnp.sum(hits["robot_wall"]),
        }
        return Transition(terms, success, jnp.array(False), {}, counters)


def nearest_distance(xy: jax.Array, points: jax.Array) -> jax.Array:
    """Distance of each of ``xy`` ``(N, 2)`` to the nearest of ``points`` ``(K, 2)``: ``(N,)``."""
    return jnp.min(jnp.linalg.norm(xy[:, None] - points[None], axis=-1), axis=1)
