"""Pluggable robot models for the Multi-Quad tasks.

A robot model knows how to (1) add ``n`` robots to an ``mujoco.MjSpec``, (2) find its joints
and actuators in the compiled model, (3) read planar poses ``(x, y, yaw)`` from ``mjx.Data``,
(4) turn a normalised body-frame command ``[vx, vy, yaw_rate] in [-1, 1]^3`` into actuator
controls, once per physics substep, and (5) write spawn poses into ``qpos``.

Only the "base" model exists now: a Go1/Go2-sized rigid trunk at a fixed height on planar joints
(slide x, slide y, hinge yaw) driven by force-limited velocity servos. A later "legged" model
(12-DoF quadruped executing the same velocity command through a learned locomotion policy) only
has to implement the same five methods and be added to ``ROBOTS``.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

# Trunk of a Go1/Go2: 0.38 x 0.09 x 0.11 m collision box (SPEC 3.2), about 15 kg, carried at a
# standing height of 0.30 m.
TRUNK_HALF_SIZE = (0.19, 0.045, 0.055)
TRUNK_MASS = 15.0
TRUNK_HEIGHT = 0.30
# Command scale: the paper's robots take [vx, vy, yaw_rate] up to 1.0 m/s, 0.5 m/s, 0.5 rad/s.
MAX_VEL = (1.0, 0.5, 0.5)
# Velocity-servo gains and force limits. kv / m = 20 1/s gives a ~50 ms velocity time constant
# (close to a Go2's locomotion controller); kv * dt / m = 0.5 keeps these dampers stable and
# non-oscillating under semi-implicit Euler at 25 ms substeps (yaw: 4 * 0.025 / 0.19 = 0.53).
# 70 N / 15 Nm: roughly what a Go2 can push, above the 30-44 N needed to slide the PushBox box
# (one robot can move it but not steer it) and below the ~98 N that tips a 1 m cube pushed at
# trunk height.
KV_LIN = 300.0
KV_YAW = 4.0
FORCE_LIN = 70.0
TORQUE_YAW = 15.0


class RobotModel(abc.ABC):
    """Interface of a pluggable multi-robot model (``n`` identical robots)."""

    #: number of command dims per robot (the agent's action size)
    command_size: int = 3

    def __init__(self, names: Sequence[str]):
        self.names = tuple(names)
        self.n = len(self.names)

    @abc.abstractmethod
    def add_to_spec(self, spec: mujoco.MjSpec, rgba: Sequence[Sequence[float]]) -> None:
        """Adds the ``n`` robots (bodies, joints, actuators, collision geoms) to ``spec``."""

    @abc.abstractmethod
    def collision_geoms(self) -> tuple[tuple[str, ...], ...]:
        """Per robot, the names of the geoms that must collide with the scene."""

    @abc.abstractmethod
    def bind(self, mj_model: mujoco.MjModel) -> None:
        """Looks up qpos/qvel/actuator addresses in the compiled model."""

    @abc.abstractmethod
    def pose(self, data: mjx.Data) -> jnp.ndarray:
        """Planar poses ``(n, 3)``: world x, y and yaw."""

    @abc.abstractmethod
    def velocity(self, data: mjx.Data) -> jnp.ndarray:
        """World-frame planar velocities ``(n, 3)``: vx, vy, yaw rate."""

    @abc.abstractmethod
    def apply_command(self, data: mjx.Data, command: jnp.ndarray) -> mjx.Data:
        """Sets ``data.ctrl`` for a body-frame command ``(n, 3)`` in [-1, 1] (once per substep)."""

    @abc.abstractmethod
    def set_pose(self, qpos: jnp.ndarray, pose: jnp.ndarray) -> jnp.ndarray:
        """Writes spawn poses ``(n, 3)`` into ``qpos`` and returns it."""


class BaseRobot(RobotModel):
    """Rigid trunk on planar joints with force-limited velocity servos (SPEC 3.2 "base")."""

    def add_to_spec(self, spec: mujoco.MjSpec, rgba: Sequence[Sequence[float]]) -> None:
        for name, color in zip(self.names, rgba, strict=False):  # rgba: >= n colours
            # The body frame sits at the world origin lifted to standing height, so the slide
            # joint values *are* the world x, y and the hinge value is the yaw.
            body = spec.worldbody.add_body(name=name, pos=[0.0, 0.0, TRUNK_HEIGHT])
            for suffix, jtype, axis in (
                ("x", mujoco.mjtJoint.mjJNT_SLIDE, [1, 0, 0]),
                ("y", mujoco.mjtJoint.mjJNT_SLIDE, [0, 1, 0]),
                ("yaw", mujoco.mjtJoint.mjJNT_HINGE, [0, 0, 1]),
            ):
                body.add_joint(name=f"{name}_{suffix}", type=jtype, axis=axis)
            body.add_geom(
                name=f"{name}_trunk",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=list(TRUNK_HALF_SIZE),
                mass=TRUNK_MASS,
                rgba=list(color),
                # Collisions are declared as explicit pairs by the task: no implicit pairs.
                contype=0,
                conaffinity=0,
            )
            # A visual-only "head" marks the forward (+x) direction in renders.
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[0.04, 0, 0],
                pos=[TRUNK_HALF_SIZE[0], 0.0, 0.03],
                rgba=[0.1, 0.1, 0.1, 1.0],
                contype=0,
                conaffinity=0,
                mass=0.0,
                group=1,
            )
            # World-frame targets are the rotated body command: |v| <= hypot(1.0, 0.5).
            vlin = float(np.hypot(MAX_VEL[0], MAX_VEL[1]))
            for suffix, kv, limit, vmax in (
                ("x", KV_LIN, FORCE_LIN, vlin),
                ("y", KV_LIN, FORCE_LIN, vlin),
                ("yaw", KV_YAW, TORQUE_YAW, MAX_VEL[2]),
            ):
                act = spec.add_actuator(
                    name=f"{name}_v{suffix}",
                    target=f"{name}_{suffix}",
                    trntype=mujoco.mjtTrn.mjTRN_JOINT,
                )
                act.set_to_velocity(kv=kv)
                act.ctrllimited = True
                act.ctrlrange = [-vmax, vmax]
                act.forcelimited = True
                act.forcerange = [-limit, limit]

    def collision_geoms(self) -> tuple[tuple[str, ...], ...]:
        return tuple((f"{name}_trunk",) for name in self.names)

    def bind(self, mj_model: mujoco.MjModel) -> None:
        def jnt(name: str, suffix: str) -> int:
            return mj_model.joint(f"{name}_{suffix}").id

        jids = np.array([[jnt(n, s) for s in ("x", "y", "yaw")] for n in self.names])
        self.qadr = mj_model.jnt_qposadr[jids]  # (n, 3)
        self.vadr = mj_model.jnt_dofadr[jids]  # (n, 3)
        self.act = np.array(
            [[mj_model.actuator(f"{n}_v{s}").id for s in ("x", "y", "yaw")] for n in self.names]
        )
        self._vmax = jnp.asarray(MAX_VEL, jnp.float32)

    def pose(self, data: mjx.Data) -> jnp.ndarray:
        return data.qpos[self.qadr]

    def velocity(self, data: mjx.Data) -> jnp.ndarray:
        return data.qvel[self.vadr]

    def apply_command(self, data: mjx.Data, command: jnp.ndarray) -> mjx.Data:
        # The slide joints are world-aligned: rotate the body-frame linear command by the
        # *current* yaw so that "forward" stays forward while the robot turns within a step.
        v = command * self._vmax  # (n, 3) body frame
        yaw = data.qpos[self.qadr[:, 2]]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        world = jnp.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], -1)
        return data.replace(ctrl=data.ctrl.at[self.act].set(world))

    def set_pose(self, qpos: jnp.ndarray, pose: jnp.ndarray) -> jnp.ndarray:
        return qpos.at[self.qadr].set(pose)


ROBOTS: dict[str, type[RobotModel]] = {"base": BaseRobot}


def make_robot(kind: str, names: Sequence[str]) -> RobotModel:
    """Returns the robot model ``kind`` for robots called ``names``."""
    if kind not in ROBOTS:
        raise ValueError(f"unknown robot model {kind!r}; valid choices: {sorted(ROBOTS)}")
    return ROBOTS[kind](names)
