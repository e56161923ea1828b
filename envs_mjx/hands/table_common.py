"""Shared set-up of the two table tasks, Pen and Scissors (Bi-DexHands ``ShadowHandPen`` /
``ShadowHandScissors``).

Both hands float above a table (top at 0.6 m), palms down, fingers along -x: hand 0 at
(0.55, 0.2, 0.8), hand 1 at (0.55, -0.2, 0.8), IsaacGym ``from_euler_zyx(pi, 0, 1.57)``. The
table is a plane at the table-top height that objects and hands collide with (a 0.5 x 1 m
box in Bi-DexHands; nothing here reaches past its edges, and a plane is the cheapest
collider for 40 hand geoms). The object lies on it with two handle points, one per hand;
hand 0 reaches for the "right" handle, hand 1 for the "left" one (Bi-DexHands' names).
Base force 833 N, torque 1.67 N m at |a| = 1 (``transition_scale`` 0.5,
``orientation_scale`` 0.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco

from envs_mjx.hands import assets
from envs_mjx.hands.common import VEL_OBS_SCALE, Feature, HandsConfig, HandsEnv, quat_rotate

TABLE_HEIGHT = 0.6
PLACEMENTS = (
    assets.HandPlacement(
        (0.55, 0.2, 0.8), tuple(assets.euler_zyx_quat(3.14159, 0.0, 1.57)), floating=True
    ),
    assets.HandPlacement(
        (0.55, -0.2, 0.8), tuple(assets.euler_zyx_quat(3.14159, 0.0, 1.57)), floating=True
    ),
)


@dataclass(frozen=True)
class TableTaskConfig(HandsConfig):
    """Options shared by Pen and Scissors (defaults: their Bi-DexHands yaml files)."""

    randomize: bool = False
    """Bi-DexHands resets these tasks deterministically; True adds the ``reset_*`` noise."""
    reset_object_noise: float = 0.02
    """Object position noise in the table plane at reset when ``randomize``, m."""
    reset_dof_noise: float = 0.1
    """Joint-position noise at reset when ``randomize`` (fraction of the half range)."""

    base_force: float = 1.0 / 60.0 * 0.5 * 1e5
    """Base force at |a| = 1, N."""
    base_torque: float = 1.0 / 60.0 * 0.1 * 1e3
    """Base torque at |a| = 1, N m."""


def add_table(spec: mujoco.MjSpec) -> None:
    spec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=(0.25, 0.5, 0.05),
        pos=(0.0, 0.0, TABLE_HEIGHT),
        rgba=(0.55, 0.45, 0.35, 1),
        contype=assets.TABLE_CONTYPE,
        conaffinity=assets.TABLE_CONAFFINITY,
        friction=(1.0, 0.005, 0.0001),
    )


class TableTaskEnv(HandsEnv):
    """Pen / Scissors base: a free object on the table with ``right_handle`` and
    ``left_handle`` sites; reward helpers for the fingertip-to-handle distances."""

    placements = PLACEMENTS
    floor_height = None  # the table plane is the floor
    object_name: str
    object_pos: tuple[float, float, float]

    def _bind_objects(self, m: mujoco.MjModel) -> None:
        j = m.joint(self.object_name).id
        self._obj_qadr, self._obj_dadr = int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
        self._obj_quat0 = jnp.asarray(m.qpos0[self._obj_qadr + 3 : self._obj_qadr + 7])
        self._handles = jnp.asarray([m.site("right_handle").id, m.site("left_handle").id])
        self._bind_object_joints(m)

    def _bind_object_joints(self, m: mujoco.MjModel) -> None:
        """Look-ups of the object's internal joint(s)."""

    def _init_object_joints(self, qpos: jax.Array) -> jax.Array:
        return qpos

    def _init_objects(self, key, qpos):
        cfg = self.config
        a = self._obj_qadr
        pos = jnp.asarray(self.object_pos, jnp.float32)
        if cfg.randomize and cfg.reset_object_noise > 0:
            # Only in the table plane: the object must start resting on the table.
            xy = cfg.reset_object_noise * jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
            pos = pos.at[:2].add(xy)
        qpos = qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(self._obj_quat0)
        return self._init_object_joints(qpos), {}, {}

    def handle_positions(self, data) -> jax.Array:
        """``(2, 3)``: the right (hand 0) and left (hand 1) handle points."""
        return data.site_xpos[self._handles]

    def finger_distances(self, data) -> jax.Array:
        """``(2,)``: per hand, the summed distance of its five fingertips to its handle."""
        tips = self.hand_positions(data)["tips"]  # (2, 5, 3)
        handles = self.handle_positions(data)
        return jnp.sum(jnp.linalg.norm(tips - handles[:, None], axis=-1), axis=-1)

    def object_features(self, data) -> list[Feature]:
        """Bi-DexHands' block: object pose, velocities, right and left handle points (19)."""
        a, d = self._obj_qadr, self._obj_dadr
        quat = data.qpos[a + 3 : a + 7]
        handles = self.handle_positions(data)
        return [
            Feature("pos", data.qpos[a : a + 3]),
            Feature("quat", quat),
            Feature("vec", data.qvel[d : d + 3]),
            Feature("vec", VEL_OBS_SCALE * quat_rotate(quat, data.qvel[d + 3 : d + 6])),
            Feature("pos", handles[0]),
            Feature("pos", handles[1]),
        ]
