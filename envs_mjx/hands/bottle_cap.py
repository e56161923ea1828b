"""BottleCap: hand 1 holds a bottle, hand 0 pulls its cap off (Bi-DexHands
``ShadowHandBottleCap``).

Hands (floating bases): hand 0 at (0, -1.05, 0.5), ``from_euler_zyx(0.5, pi, pi)`` (fingers
toward +y, palm down, over the cap); hand 1 at (0, -0.25, 0.45), ``from_euler_zyx(0, 0.87,
0)`` (palm up, tilted), the bottle lying across its palm. Both start with the thumb folded
(Bi-DexHands' default joint pose for this task).

Bottle (procedural, capsules only - MJX has no cylinder-box collision): body radius 3.5 cm
from -10 to +10 cm along its axis, neck radius 1.5 cm; the bottle frame's origin is its
middle (Bi-DexHands' object position, on hand 1's palm), axis z; spawn at (0, -0.6, 0.5)
tilted by -0.7 rad about y. The cap (radius 2 cm, a child body 15 cm up the axis -
Bi-DexHands' cap point; 26 cm bottle with the cap) sits on a slide joint
along the axis (0 - 10 cm, 0.5 N friction so gravity alone cannot open it, 0.1 N s/m damping)
and a hinge about it (unlimited, 0.005 N m friction). Density 500 (IsaacGym's).

Task block (22): bottle position (3), quaternion (4), linear velocity (3), angular velocity x
0.2 (3), the cap's rest point on the bottle (3), the cap's position (3), cap displacement
along the axis (1), sin/cos of the cap's turn (2). (Bi-DexHands: pose, velocities, bottle
position, cap point, cap position: also 22.)

Reward terms (Bi-DexHands' ``2 - d_fingers - d_hold + up``):
  alive      1 per step (scale 2)
  cap_reach  sum of hand 0's five fingertip distances to the cap's rest point (scale -1)
  hold       distance of hand 1's palm centre to the bottle's origin (scale -1)
  cap_lift   cap displacement while ``cap_reach <= 0.3`` (scale 30; Bi-DexHands multiplies the
             cap-to-bottle distance, which is not 0 at rest - the displacement is)
Success: cap displaced by more than 3 cm. Failure: the cap point below 0.5 m (bottle
dropped), hand 0's palm farther than 0.5 m from it, hand 1's palm farther than 0.2 m from the
bottle. Episode: 125 steps. Base force 167 N, torque 1.67 N m at |a| = 1
(``transition_scale`` = ``orientation_scale`` = 0.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco

from envs_mjx.base import _check
from envs_mjx.hands import assets
from envs_mjx.hands.common import (
    VEL_OBS_SCALE,
    Feature,
    HandsConfig,
    HandsEnv,
    quat_rotate,
)

# Bottle frame: origin at the middle of the bottle (Bi-DexHands' object position, which it
# places on hand 1's palm), axis z; the cap point is 0.15 up the axis as in Bi-DexHands.
BOTTLE_RADIUS = 0.035
BOTTLE_BOTTOM = -0.10
BOTTLE_SHOULDER = 0.10
NECK_RADIUS = 0.015
CAP_OFFSET = 0.15
CAP_RADIUS = 0.02
CAP_HALF_LENGTH = 0.012
CAP_TRAVEL = 0.10
DENSITY = 500.0
BOTTLE_FRICTION = 2.0
BOTTLE_POS = (0.0, -0.6, 0.5)
BOTTLE_TILT = -0.7  # about y


@dataclass(frozen=True)
class BottleCapConfig(HandsConfig):
    """BottleCap options (defaults: Bi-DexHands' ShadowHandBottleCap.yaml)."""

    randomize: bool = False
    """Bi-DexHands resets this task deterministically; True adds the ``reset_*`` noise."""
    reset_object_noise: float = 0.01
    """Bottle position noise at reset when ``randomize``, m (uniform, along the bottle axis
    and along y: in the plane of hand 1's palm)."""
    reset_dof_noise: float = 0.1
    """Joint-position noise at reset when ``randomize`` (fraction of the half range)."""

    base_force: float = 1.0 / 60.0 * 0.1 * 1e5
    """Base force at |a| = 1, N."""
    base_torque: float = 1.0 / 60.0 * 0.1 * 1e3
    """Base torque at |a| = 1, N m."""
    success_displacement: float = 0.03
    """Success when the cap has moved this far off its seat, m."""
    lift_reach: float = 0.3
    """``cap_lift`` counts only while hand 0's summed fingertip distance is below this, m."""
    min_cap_height: float = 0.5
    """Failure when the bottle's cap point drops below this height, m."""
    max_cap_hand_dist: float = 0.5
    """Failure when hand 0's palm is farther than this from the cap point, m."""
    max_hold_dist: float = 0.2
    """Failure when hand 1's palm is farther than this from the bottle, m."""
    cap_friction: float = 0.5
    """Friction of the cap's slide joint, N."""
    reward_alive: float = 2.0
    """Per-step constant (Bi-DexHands' 2)."""
    reward_cap_reach: float = -1.0
    """Scale of hand 0's summed fingertip-to-cap distance."""
    reward_hold: float = -1.0
    """Scale of hand 1's palm-to-bottle distance."""
    reward_cap_lift: float = 30.0
    """Scale of the cap displacement (m) once hand 0 is at the cap."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(0 < self.success_displacement < CAP_TRAVEL, self, "success_displacement",
               f"in (0, {CAP_TRAVEL})")
        _check(self.cap_friction >= 0, self, "cap_friction", ">= 0")


def add_bottle(spec: mujoco.MjSpec, cap_friction: float) -> None:
    """The bottle (free body ``bottle``) with its cap (body ``cap``: slide + hinge)."""
    quat = assets.axis_angle_quat((0, 1, 0), BOTTLE_TILT)
    bottle = spec.worldbody.add_body(name="bottle", pos=BOTTLE_POS, quat=quat)
    bottle.add_freejoint(name="bottle")
    common = dict(
        contype=assets.OBJECT_CONTYPE,
        conaffinity=assets.OBJECT_CONAFFINITY,
        density=DENSITY,
        # Bi-DexHands sets the bottle's friction to 100; 2 is enough for it to rest on hand
        # 1's palm, tilted 50 degrees (needs > tan 50 = 1.2), and keeps the solver conditioned.
        friction=(BOTTLE_FRICTION, 0.005, 0.0001),
    )
    r = BOTTLE_RADIUS
    bottle.add_geom(
        name="bottle_body",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=(0, 0, BOTTLE_BOTTOM + r, 0, 0, BOTTLE_SHOULDER - r),
        size=(r, 0, 0),
        rgba=(0.3, 0.55, 0.85, 1),
        **common,
    )
    bottle.add_geom(
        name="bottle_neck",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=(0, 0, BOTTLE_SHOULDER - r, 0, 0, CAP_OFFSET - CAP_HALF_LENGTH),
        size=(NECK_RADIUS, 0, 0),
        rgba=(0.3, 0.55, 0.85, 1),
        **common,
    )
    bottle.add_site(name="cap_seat", pos=(0, 0, CAP_OFFSET))
    cap = bottle.add_body(name="cap", pos=(0, 0, CAP_OFFSET))
    slide = cap.add_joint(
        name="cap_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=(0, 0, 1),
        range=(0.0, CAP_TRAVEL),
    )
    slide.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    slide.frictionloss = cap_friction
    slide.damping = [0.1, 0.0, 0.0]
    hinge = cap.add_joint(name="cap_turn", type=mujoco.mjtJoint.mjJNT_HINGE, axis=(0, 0, 1))
    hinge.frictionloss = 0.005
    hinge.damping = [0.001, 0.0, 0.0]
    cap.add_geom(
        name="cap",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=(CAP_RADIUS, CAP_HALF_LENGTH, 0),
        rgba=(0.85, 0.3, 0.25, 1),
        **common,
    )


class BottleCap(HandsEnv):
    """``hands_bottle_cap``: 2 agents x 26 actions, floating bases."""

    config_cls = BottleCapConfig
    config: BottleCapConfig
    default_episode_steps = 125
    reward_terms = ("alive", "cap_reach", "hold", "cap_lift", "action")
    task_counters = ("cap_displacement",)
    placements = (
        assets.HandPlacement(
            (0.0, -1.05, 0.5), tuple(assets.euler_zyx_quat(0.5, 3.14159, 3.14159)),
            floating=True,
        ),
        assets.HandPlacement(
            (0.0, -0.25, 0.45), tuple(assets.euler_zyx_quat(0.0, 1.57 - 0.7, 0.0)),
            floating=True,
        ),
    )
    # Bi-DexHands' default pose for this task: thumb folded (THJ4 -1.04, THJ3 1.2, THJ0 -1.57).
    default_dof = (0.0,) * 19 + (-1.04, 1.2, 0.0, 0.0, -1.57)

    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        add_bottle(spec, self.config.cap_friction)

    def _bind_objects(self, m: mujoco.MjModel) -> None:
        j = m.joint("bottle").id
        self._bottle_qadr, self._bottle_dadr = int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
        self._slide_qadr = int(m.jnt_qposadr[m.joint("cap_slide").id])
        self._turn_qadr = int(m.jnt_qposadr[m.joint("cap_turn").id])
        self._cap_body = m.body("cap").id
        self._seat_site = m.site("cap_seat").id

    def _init_objects(self, key, qpos):
        cfg = self.config
        a = self._bottle_qadr
        pos = jnp.asarray(BOTTLE_POS, jnp.float32)
        if cfg.randomize and cfg.reset_object_noise > 0:
            # In the plane of hand 1's palm only (along the bottle axis and along y), so the
            # bottle never starts inside the palm.
            u = cfg.reset_object_noise * jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
            axis = jnp.asarray(assets.axis_angle_quat((0, 1, 0), BOTTLE_TILT), jnp.float32)
            axis = quat_rotate(axis, jnp.array([0.0, 0.0, 1.0]))
            pos = pos + u[0] * axis + u[1] * jnp.array([0.0, 1.0, 0.0])
        qpos = qpos.at[a : a + 3].set(pos)
        qpos = qpos.at[a + 3 : a + 7].set(
            jnp.asarray(assets.axis_angle_quat((0, 1, 0), BOTTLE_TILT), jnp.float32)
        )
        qpos = qpos.at[self._slide_qadr].set(0.0).at[self._turn_qadr].set(0.0)
        return qpos, {}, {}

    def cap_displacement(self, data) -> jax.Array:
        """How far the cap has moved off its seat (m), from positions (any joint path)."""
        return jnp.linalg.norm(data.xpos[self._cap_body] - data.site_xpos[self._seat_site])

    def _task_features(self, data, info):
        a, d = self._bottle_qadr, self._bottle_dadr
        quat = data.qpos[a + 3 : a + 7]
        turn = data.qpos[self._turn_qadr]
        return [
            Feature("pos", data.qpos[a : a + 3]),
            Feature("quat", quat),
            Feature("vec", data.qvel[d : d + 3]),
            Feature("vec", VEL_OBS_SCALE * quat_rotate(quat, data.qvel[d + 3 : d + 6])),
            Feature("pos", data.site_xpos[self._seat_site]),
            Feature("pos", data.xpos[self._cap_body]),
            Feature("raw", self.cap_displacement(data)[None]),
            Feature("raw", jnp.stack([jnp.sin(turn), jnp.cos(turn)])),
        ]

    def _task_transition(self, data, info):
        cfg = self.config
        hand = self.hand_positions(data)
        seat = data.site_xpos[self._seat_site]
        middle = data.qpos[self._bottle_qadr : self._bottle_qadr + 3]
        reach = jnp.sum(jnp.linalg.norm(hand["tips"][0] - seat, axis=-1))
        hold = jnp.linalg.norm(hand["palm"][1] - middle)
        disp = self.cap_displacement(data)
        terms = {
            "alive": jnp.ones(()),
            "cap_reach": reach,
            "hold": hold,
            "cap_lift": jnp.where(reach <= cfg.lift_reach, disp, 0.0),
        }
        success = disp > cfg.success_displacement
        failure = (
            (seat[2] <= cfg.min_cap_height)
            | (jnp.linalg.norm(hand["palm"][0] - seat) >= cfg.max_cap_hand_dist)
            | (hold >= cfg.max_hold_dist)
        )
        return terms, success, failure, {"cap_displacement": disp}
