"""Scissors: the two hands open a pair of scissors (Bi-DexHands ``ShadowHandScissors``).

Scene: see ``envs_mjx.hands.table_common``. The scissors (procedural capsules, density
2000) lie flat on the table, pivot at the origin, blades toward -x and the two handles toward
the hands (+x): blade/handle A (the root, free body ``scissors``) with the "right" handle on
hand 0's side (+y), blade/handle B (body ``scissors_b``) on a hinge at the pivot with the
"left" handle (-y). The hinge angle is Bi-DexHands' object dof: -0.59 rad closed (its reset
value), opening as it grows (limit +0.4 rad; 0.05 N m friction, 0.01 N m s damping).

Task block (20): Bi-DexHands' 19 (scissors pose (7), linear velocity (3), angular velocity
x 0.2 (3), right handle (3), left handle (3)) plus the hinge angle (1).

Reward terms (Bi-DexHands' ``2 + up - d_r - d_l``), ``d_r``/``d_l`` the summed fingertip
distances of hand 0 / hand 1 to their handle:
  alive        1 per step (scale 2)
  right_reach  d_r (scale -1)              left_reach  d_l (scale -1)
  open         (angle + 0.59) while d_r < 0.7 and d_l < 0.7 (scale 5)
Success: angle > -0.3 rad. Failure: d_r or d_l above 1.75 m. Episode: 150 steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import mujoco

from envs_mjx.base import _check
from envs_mjx.hands import assets
from envs_mjx.hands.common import Feature
from envs_mjx.hands.table_common import TABLE_HEIGHT, TableTaskConfig, TableTaskEnv, add_table

CLOSED_ANGLE = -0.59
OPEN_LIMIT = 0.4
BLADE_RADIUS = 0.005
HANDLE_RADIUS = 0.01
BLADE_LENGTH = 0.10
HANDLE_FROM = (0.025, 0.012)
HANDLE_TO = (0.085, 0.035)
DENSITY = 2000.0


@dataclass(frozen=True)
class ScissorsConfig(TableTaskConfig):
    """Scissors options (defaults: Bi-DexHands' ShadowHandScissors.yaml)."""

    success_angle: float = -0.3
    """Success when the hinge angle exceeds this, rad (closed: -0.59)."""
    open_reach: float = 0.7
    """``open`` counts only while both hands' summed fingertip distances are below this, m."""
    max_finger_dist: float = 1.75
    """Failure when a hand's summed fingertip distance to its handle exceeds this, m."""
    hinge_friction: float = 0.05
    """Friction of the hinge, N m."""
    reward_alive: float = 2.0
    """Per-step constant (Bi-DexHands' 2)."""
    reward_right_reach: float = -1.0
    """Scale of hand 0's summed fingertip distance to the right handle."""
    reward_left_reach: float = -1.0
    """Scale of hand 1's summed fingertip distance to the left handle."""
    reward_open: float = 5.0
    """Scale of the opening angle beyond closed (rad) once both hands are near."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(CLOSED_ANGLE < self.success_angle < OPEN_LIMIT, self, "success_angle",
               f"in ({CLOSED_ANGLE}, {OPEN_LIMIT})")
        _check(self.hinge_friction >= 0, self, "hinge_friction", ">= 0")


def add_scissors(spec: mujoco.MjSpec, pos, hinge_friction: float) -> None:
    """Scissors: free body ``scissors`` (blade + right handle), child ``scissors_b`` on hinge
    ``scissors`` (blade + left handle); built in the closed pose (hinge ref = -0.59)."""
    common = dict(
        contype=assets.OBJECT_CONTYPE, conaffinity=assets.OBJECT_CONAFFINITY, density=DENSITY
    )
    capsule = mujoco.mjtGeom.mjGEOM_CAPSULE
    (x0, y0), (x1, y1) = HANDLE_FROM, HANDLE_TO
    a = spec.worldbody.add_body(name="scissors", pos=pos)
    a.add_freejoint(name="scissors_root")
    a.add_geom(name="blade_a", type=capsule, fromto=(0, 0, 0, -BLADE_LENGTH, 0, 0),
               size=(BLADE_RADIUS, 0, 0), rgba=(0.75, 0.75, 0.8, 1), **common)
    a.add_geom(name="handle_a", type=capsule, fromto=(x0, y0, 0, x1, y1, 0),
               size=(HANDLE_RADIUS, 0, 0), rgba=(0.85, 0.3, 0.25, 1), **common)
    a.add_site(name="right_handle", pos=(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0))
    b = a.add_body(name="scissors_b")
    hinge = b.add_joint(
        name="scissors", type=mujoco.mjtJoint.mjJNT_HINGE, axis=(0, 0, -1),
        range=(CLOSED_ANGLE, OPEN_LIMIT), ref=CLOSED_ANGLE,
    )
    hinge.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    hinge.frictionloss = hinge_friction
    hinge.damping = [0.01, 0.0, 0.0]
    b.add_geom(name="blade_b", type=capsule, fromto=(0, 0, 0.002, -BLADE_LENGTH, 0, 0.002),
               size=(BLADE_RADIUS, 0, 0), rgba=(0.75, 0.75, 0.8, 1), **common)
    b.add_geom(name="handle_b", type=capsule, fromto=(x0, -y0, 0, x1, -y1, 0),
               size=(HANDLE_RADIUS, 0, 0), rgba=(0.25, 0.4, 0.85, 1), **common)
    b.add_site(name="left_handle", pos=(0.5 * (x0 + x1), -0.5 * (y0 + y1), 0))


class Scissors(TableTaskEnv):
    """``hands_scissors``: 2 agents x 26 actions, floating bases."""

    config_cls = ScissorsConfig
    config: ScissorsConfig
    default_episode_steps = 150
    reward_terms = ("alive", "right_reach", "left_reach", "open", "action")
    task_counters = ("opening",)
    object_name = "scissors_root"
    object_pos = (0.0, 0.0, TABLE_HEIGHT + HANDLE_RADIUS + 0.001)

    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        add_table(spec)
        add_scissors(spec, self.object_pos, self.config.hinge_friction)

    def _bind_object_joints(self, m: mujoco.MjModel) -> None:
        self._hinge_qadr = int(m.jnt_qposadr[m.joint("scissors").id])

    def _init_object_joints(self, qpos):
        return qpos.at[self._hinge_qadr].set(CLOSED_ANGLE)

    def opening(self, data) -> jnp.ndarray:
        """Hinge angle, rad (-0.59 closed)."""
        return data.qpos[self._hinge_qadr]

    def _task_features(self, data, info):
        return [*self.object_features(data), Feature("raw", self.opening(data)[None])]

    def _task_transition(self, data, info):
        cfg = self.config
        d_r, d_l = self.finger_distances(data)
        angle = self.opening(data)
        near = (d_r < cfg.open_reach) & (d_l < cfg.open_reach)
        terms = {
            "alive": jnp.ones(()),
            "right_reach": d_r,
            "left_reach": d_l,
            "open": jnp.where(near, angle - CLOSED_ANGLE, 0.0),
        }
        success = angle > cfg.success_angle
        failure = (d_r >= cfg.max_finger_dist) | (d_l >= cfg.max_finger_dist)
        return terms, success, failure, {"opening": angle}
