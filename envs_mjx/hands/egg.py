"""The egg and the shared base of the three object-transfer tasks (Over, CatchAbreast,
CatchOver2Underarm), after Bi-DexHands' ``shadow_hand_over`` / ``_catch_*`` tasks.

Egg: the OpenAI/Bi-DexHands egg, an ellipsoid of semi-axes 3 x 3 x 4 cm at density 500
(75 g). MJX has no ellipsoid-box collision and its ellipsoid-capsule test is the slow SDF
path, so the egg *collides* as a capsule of radius 3 cm and half-length 1 cm - the same
6 x 6 x 8 cm extent, rounded ends - while its mass and inertia are the ellipsoid's and a
non-colliding ellipsoid is drawn. The goal is a mocap marker (drawn only).

Task block of the observation (24): object position (3), quaternion (4), linear velocity (3),
angular velocity x 0.2 (3), goal position (3), goal quaternion (4), object * conj(goal)
quaternion (4) - Bi-DexHands' object/goal block.

Reward (Bi-DexHands): ``goal = exp(-0.2 (dist_reward_scale * d + rot))`` with ``d`` the
object-goal distance and ``rot`` the angle between their orientations; success: ``d <
success_tolerance`` (3 cm) at any step; failure (episode end): object below ``fall_height``,
or (floating bases) a palm more than ``max_base_drift`` from its spawn position.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx.base import _check
from envs_mjx.hands import assets
from envs_mjx.hands.common import (
    VEL_OBS_SCALE,
    Feature,
    HandsConfig,
    HandsEnv,
    quat_angle,
    quat_conj,
    quat_mul,
    quat_rotate,
    random_quat_xy,
)

EGG_SEMI_AXES = (0.03, 0.03, 0.04)
EGG_DENSITY = 500.0  # IsaacGym object density in Bi-DexHands
EGG_CAPSULE = (0.03, 0.01)  # radius, half-length: the ellipsoid's 6 x 6 x 8 cm extent


def egg_inertial() -> tuple[float, tuple[float, float, float]]:
    """Mass and principal inertia of the solid ellipsoid egg."""
    a, b, c = EGG_SEMI_AXES
    mass = EGG_DENSITY * 4.0 / 3.0 * np.pi * a * b * c
    inertia = (mass / 5 * (b * b + c * c), mass / 5 * (a * a + c * c), mass / 5 * (a * a + b * b))
    return float(mass), inertia


def add_egg(spec: mujoco.MjSpec, pos, name: str = "egg") -> None:
    """Adds the free egg body at ``pos`` and a mocap goal marker ``goal``."""
    mass, inertia = egg_inertial()
    body = spec.worldbody.add_body(name=name, pos=pos)
    joint = body.add_freejoint(name=name)
    joint.damping = [0.01, 0.0, 0.0]  # as the OpenAI egg's free joint (linear coefficient)
    body.explicitinertial = True
    body.mass = mass
    body.inertia = inertia
    # Set the inertial frame explicitly: MjSpec's add_body(pos=...) leaves ipos = pos, which
    # put the centre of mass 0.67 m away from the egg (found by the free-fall test).
    body.ipos = [0.0, 0.0, 0.0]
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=(*EGG_CAPSULE, 0),
        contype=assets.OBJECT_CONTYPE,
        conaffinity=assets.OBJECT_CONAFFINITY,
        friction=(1.0, 0.005, 0.0001),
        mass=0.0,
        group=3,
        rgba=(0.9, 0.8, 0.6, 0.3),
    )
    body.add_geom(
        name=name + "_visual",
        type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        size=EGG_SEMI_AXES,
        contype=0,
        conaffinity=0,
        mass=0.0,
        rgba=(0.95, 0.88, 0.7, 1),
    )
    goal = spec.worldbody.add_body(name="goal", pos=pos, mocap=True)
    goal.add_geom(
        type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        size=EGG_SEMI_AXES,
        contype=0,
        conaffinity=0,
        rgba=(0.3, 0.9, 0.3, 0.35),
    )


@dataclass(frozen=True)
class EggTaskConfig(HandsConfig):
    """Options of the egg-transfer tasks (task files set the Bi-DexHands defaults)."""

    dist_reward_scale: float = 50.0
    """Weight of the distance inside the exponent (Bi-DexHands ``distRewardScale``)."""
    success_tolerance: float = 0.03
    """Success when the egg is within this distance of the goal, m."""
    fall_height: float = 0.2
    """Failure when the egg's centre drops below this height, m."""
    max_base_drift: float = 0.1
    """Floating bases: failure when a palm moves farther than this from its spawn, m."""
    reward_goal: float = 1.0
    """Scale of ``goal = exp(-0.2 (dist_reward_scale d + rot))``."""
    reward_success: float = 0.0
    """Bonus per step while the egg is within ``success_tolerance`` (Bi-DexHands: none)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.dist_reward_scale >= 0, self, "dist_reward_scale", ">= 0")
        _check(self.success_tolerance > 0, self, "success_tolerance", "> 0")
        _check(self.max_base_drift > 0, self, "max_base_drift", "> 0")


class EggTaskEnv(HandsEnv):
    """Shared egg-transfer task: spawn the egg at ``egg_pos``, bring it to ``goal_pos``."""

    config_cls = EggTaskConfig
    config: EggTaskConfig
    reward_terms = ("goal", "success", "action")
    task_counters = ("goal_dist", "goal_rot", "object_height")
    egg_pos: tuple[float, float, float]
    goal_pos: tuple[float, float, float]
    #: Bi-DexHands draws the egg's start orientation at random (``randomize_rotation``).
    random_egg_rotation: bool = True

    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        add_egg(spec, self.egg_pos)

    def _bind_objects(self, m: mujoco.MjModel) -> None:
        jid = m.joint("egg").id
        self._egg_qadr = int(m.jnt_qposadr[jid])
        self._egg_dadr = int(m.jnt_dofadr[jid])
        # Spawn palm positions (default pose) for the base-drift failure.
        d = mujoco.MjData(m)
        d.qpos[np.asarray(self._hand_qadr)] = np.asarray(self._default_q)
        mujoco.mj_kinematics(m, d)
        self._palm_body = jnp.asarray([m.body(p + "palm").id for p in assets.PREFIXES])
        self._palm0 = jnp.asarray(d.xpos[np.asarray(self._palm_body)], jnp.float32)

    def _init_objects(self, key, qpos):
        cfg = self.config
        k_pos, k_rot, k_goal = jax.random.split(key, 3)
        pos = jnp.asarray(self.egg_pos, jnp.float32)
        quat = jnp.array([1.0, 0.0, 0.0, 0.0])
        goal_quat = jnp.array([1.0, 0.0, 0.0, 0.0])
        if cfg.randomize:
            if cfg.reset_object_noise > 0:
                pos = pos + cfg.reset_object_noise * jax.random.uniform(
                    k_pos, (3,), minval=-1.0, maxval=1.0
                )
            if self.random_egg_rotation:
                quat = random_quat_xy(k_rot)
            goal_quat = random_quat_xy(k_goal)
        a = self._egg_qadr
        qpos = qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(quat)
        goal_pos = jnp.asarray(self.goal_pos, jnp.float32)
        info = {"goal_pos": goal_pos, "goal_quat": goal_quat}
        return qpos, info, {"pos": goal_pos[None], "quat": goal_quat[None]}

    def object_pose(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        a = self._egg_qadr
        return data.qpos[a : a + 3], data.qpos[a + 3 : a + 7]

    def _task_features(self, data, info):
        pos, quat = self.object_pose(data)
        d = self._egg_dadr
        lin = data.qvel[d : d + 3]
        ang = quat_rotate(quat, data.qvel[d + 3 : d + 6])  # free-joint omega is body-frame
        return [
            Feature("pos", pos),
            Feature("quat", quat),
            Feature("vec", lin),
            Feature("vec", VEL_OBS_SCALE * ang),
            Feature("pos", info["goal_pos"]),
            Feature("quat", info["goal_quat"]),
            Feature("raw", quat_mul(quat, quat_conj(info["goal_quat"]))),
        ]

    def _task_transition(self, data, info):
        cfg = self.config
        pos, quat = self.object_pose(data)
        dist = jnp.linalg.norm(pos - info["goal_pos"])
        rot = quat_angle(quat_mul(quat, quat_conj(info["goal_quat"])))
        success = dist < cfg.success_tolerance
        terms = {
            "goal": jnp.exp(-0.2 * (cfg.dist_reward_scale * dist + rot)),
            "success": success.astype(jnp.float32),
        }
        failure = pos[2] <= cfg.fall_height
        if self.floating:
            drift = jnp.linalg.norm(data.xpos[self._palm_body] - self._palm0, axis=-1)
            failure = failure | jnp.any(drift >= cfg.max_base_drift)
        counters = {"goal_dist": dist, "goal_rot": rot, "object_height": pos[2]}
        return terms, success, failure, counters
