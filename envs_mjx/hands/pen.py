"""Pen: the two hands pull a pen's cap off (Bi-DexHands ``ShadowHandPen``).

Scene: see ``envs_mjx.hands.table_common`` (two floating hands over a table). The pen
(procedural capsules, density 500) lies on the table along y: the body (radius 1.2 cm, from
y = -2 to +12 cm) on hand 0's side, the cap (radius 1.3 cm, from -2 to -9 cm) on hand 1's
side on a slide joint along -y (0 - 25 cm of travel, 1 N friction and 1 N s/m damping, so a
single hand pulling the cap drags the whole pen rather than opening it). Handles: the middle
of the body ("right", hand 0) and of the cap ("left", hand 1), 10.5 cm apart when closed.

Task block (19, as Bi-DexHands): pen-body position (3), quaternion (4), linear velocity (3),
angular velocity x 0.2 (3), right handle (3), left handle (3).

Reward terms (Bi-DexHands' ``exp(-10 d_r) + exp(-10 d_l) + up``), ``d_r``/``d_l`` the summed
fingertip distances of hand 0 / hand 1 to their handle:
  right_reach  exp(-10 d_r) (scale 1)     left_reach  exp(-10 d_l) (scale 1)
  pull         (|right - left handle| - 0.16) while d_r < 0.75 and d_l < 0.75 (scale 5:
               Bi-DexHands' 5 |.| - 0.8)
Success: the handles more than 0.3 m apart (Bi-DexHands: 5 |.| > 1.5). Failure: d_r or d_l
above 1.5 m. Episode: 125 steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import mujoco

from envs_mjx.base import _check
from envs_mjx.hands import assets
from envs_mjx.hands.table_common import TABLE_HEIGHT, TableTaskConfig, TableTaskEnv, add_table

PEN_RADIUS = 0.012
CAP_RADIUS = 0.013
BODY_SPAN = (-0.02, 0.12)  # y extent of the pen body
CAP_SPAN = (-0.02, -0.09)  # y extent of the cap (closed)
CAP_TRAVEL = 0.25
DENSITY = 500.0


@dataclass(frozen=True)
class PenConfig(TableTaskConfig):
    """Pen options (defaults: Bi-DexHands' ShadowHandPen.yaml)."""

    success_distance: float = 0.3
    """Success when the two handle points are farther apart than this, m."""
    pull_reach: float = 0.75
    """``pull`` counts only while both hands' summed fingertip distances are below this, m."""
    pull_offset: float = 0.16
    """``pull`` = handle distance - pull_offset (Bi-DexHands' 0.8 / 5), m."""
    max_finger_dist: float = 1.5
    """Failure when a hand's summed fingertip distance to its handle exceeds this, m."""
    cap_friction: float = 1.0
    """Friction of the cap's slide joint, N."""
    reward_right_reach: float = 1.0
    """Scale of exp(-10 d_r)."""
    reward_left_reach: float = 1.0
    """Scale of exp(-10 d_l)."""
    reward_pull: float = 5.0
    """Scale of the handle separation beyond ``pull_offset`` (m) once both hands are near."""

    def __post_init__(self) -> None:
        super().__post_init__()
        closed = 0.5 * (BODY_SPAN[0] + BODY_SPAN[1]) - 0.5 * (CAP_SPAN[0] + CAP_SPAN[1])
        _check(closed < self.success_distance < closed + CAP_TRAVEL, self, "success_distance",
               f"in ({closed:.3f}, {closed + CAP_TRAVEL:.3f}) (closed pen .. full travel)")
        _check(self.cap_friction >= 0, self, "cap_friction", ">= 0")


def add_pen(spec: mujoco.MjSpec, pos, cap_friction: float) -> None:
    """The pen (free body ``pen``) with its cap (body ``pen_cap`` on slide ``pen_cap``)."""
    common = dict(
        contype=assets.OBJECT_CONTYPE, conaffinity=assets.OBJECT_CONAFFINITY, density=DENSITY
    )
    pen = spec.worldbody.add_body(name="pen", pos=pos)
    pen.add_freejoint(name="pen")
    pen.add_geom(
        name="pen_body", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=(0, BODY_SPAN[0], 0, 0, BODY_SPAN[1], 0), size=(PEN_RADIUS, 0, 0),
        rgba=(0.2, 0.35, 0.8, 1), **common,
    )
    pen.add_site(name="right_handle", pos=(0, 0.5 * (BODY_SPAN[0] + BODY_SPAN[1]), 0))
    cap = pen.add_body(name="pen_cap")
    slide = cap.add_joint(
        name="pen_cap", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=(0, -1, 0),
        range=(0.0, CAP_TRAVEL),
    )
    slide.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    slide.frictionloss = cap_friction
    slide.damping = [1.0, 0.0, 0.0]
    cap.add_geom(
        name="pen_cap", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=(0, CAP_SPAN[0], 0, 0, CAP_SPAN[1], 0), size=(CAP_RADIUS, 0, 0),
        rgba=(0.85, 0.25, 0.25, 1), **common,
    )
    cap.add_site(name="left_handle", pos=(0, 0.5 * (CAP_SPAN[0] + CAP_SPAN[1]), 0))


class Pen(TableTaskEnv):
    """``hands_pen``: 2 agents x 26 actions, floating bases."""

    config_cls = PenConfig
    config: PenConfig
    default_episode_steps = 125
    reward_terms = ("right_reach", "left_reach", "pull", "action")
    task_counters = ("handle_distance",)
    object_name = "pen"
    object_pos = (0.0, 0.0, TABLE_HEIGHT + CAP_RADIUS + 0.001)

    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        add_table(spec)
        add_pen(spec, self.object_pos, self.config.cap_friction)

    def _bind_object_joints(self, m: mujoco.MjModel) -> None:
        self._cap_qadr = int(m.jnt_qposadr[m.joint("pen_cap").id])

    def _init_object_joints(self, qpos):
        return qpos.at[self._cap_qadr].set(0.0)

    def handle_distance(self, data) -> jnp.ndarray:
        h = self.handle_positions(data)
        return jnp.linalg.norm(h[0] - h[1])

    def _task_features(self, data, info):
        return self.object_features(data)

    def _task_transition(self, data, info):
        cfg = self.config
        d_r, d_l = self.finger_distances(data)
        sep = self.handle_distance(data)
        near = (d_r < cfg.pull_reach) & (d_l < cfg.pull_reach)
        terms = {
            "right_reach": jnp.exp(-10.0 * d_r),
            "left_reach": jnp.exp(-10.0 * d_l),
            "pull": jnp.where(near, sep - cfg.pull_offset, 0.0),
        }
        success = sep > cfg.success_distance
        failure = (d_r >= cfg.max_finger_dist) | (d_l >= cfg.max_finger_dist)
        return terms, success, failure, {"handle_distance": sep}
