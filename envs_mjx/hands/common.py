"""Shared base of the dual Shadow-hand tasks (SPEC 3.3, after Bi-DexHands).

Two Shadow hands, one agent each (agent 0 = Bi-DexHands' ``hand`` / robot0, called the right
hand in its rewards; agent 1 = ``another_hand`` / robot1, the left hand), plus procedural task
objects. A task subclasses :class:`HandsEnv` and provides the scene objects, the episode
initialisation of its objects, a shared object/goal observation block, and its reward terms,
success and terminations (hooks ``_add_objects``, ``_bind_objects``, ``_init_objects``,
``_task_features``, ``_task_transition``).

Action per agent, in [-1, 1] (Bi-DexHands order):
  floating-base tasks (26): base force (3) | base torque (3) | 20 servo targets
  fixed-base tasks (20):    20 servo targets
Servo targets map linearly onto each actuator's control range (= the joint range of the
actuated joint), as Bi-DexHands' ``scale(action, lower, upper)`` with no moving average.
Base force/torque are world-frame wrenches on the forearm, ``base_force * a`` N and
``base_torque * a`` N m; the free base is heavily damped (``base_damping``, 1/s, as IsaacGym's
linear/angular damping of 100), so it behaves like a velocity command, and gravity is
compensated on the hands (Bi-DexHands disables their gravity).

Observation per agent (world frame unless ``ego_centric``; the agent's own hand only, as in
Bi-DexHands' multi-agent split, plus the shared task block):
  joint positions scaled to [-1, 1] (24) | joint velocities x 0.2 (24) |
  actuator joint torques, N m (24) |
  per fingertip (ff, mf, rf, lf, th): position 2 cm out on the distal link, distal-link
  quaternion, linear velocity, angular velocity x 0.2 (5 x 13 = 65) |
  floating base only: forearm position (3) and rotation vector relative to the spawn
  orientation (3) |
  last action (20 or 26) | task block (object state, goal, ...; per task).
With ``ego_centric`` every position, vector and quaternion is expressed in the agent's spawn
(actor) frame instead of the world frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx.base import EnvConfig, EnvState, MultiAgentEnv, Transition, _check
from envs_mjx.hands import assets

# Velocity observation scale of Bi-DexHands (vel_obs_scale).
VEL_OBS_SCALE = 0.2


@dataclass(frozen=True)
class HandsConfig(EnvConfig):
    """Options shared by the dual-hand tasks (task configs subclass this).

    Inherited options keep their meaning; ``robot`` must stay "base" (hands have no pluggable
    robot model) and ``ego_centric`` defaults to False (Bi-DexHands observes in the world
    frame). ``randomize`` switches all reset randomisation (object/goal orientation, position
    and joint noise) on or off.
    """

    ctrl_dt: float = 1.0 / 60.0
    """Control period, s: 60 Hz, as Bi-DexHands (its episode lengths are in these steps)."""
    sim_dt: float = 1.0 / 120.0
    """Physics timestep, s (2 substeps per control step, as Bi-DexHands' 2 PhysX substeps)."""
    solver_iterations: int = 4
    """Newton iterations per substep (upper bound; 1.2-2 are used on average, and random-action
    rollouts with a cap of 4 match fully converged ones)."""
    ls_iterations: int = 6
    """Line-search iterations per Newton iteration."""
    ego_centric: bool = False
    """Express observations in each agent's spawn frame instead of the world frame."""
    max_contact_points: int = 16
    """MJX keeps the k deepest contacts per condim group (hand-object and self-collision)."""
    max_geom_pairs: int = 8
    """MJX narrow-phases only the k nearest candidate pairs per geom-type pair."""
    self_collision: bool = True
    """Keep the 18 finger-thumb self-collision pairs of the OpenAI hand (condim 1)."""
    base_force: float = 0.0
    """Floating base: force at |action| = 1, N (task default from Bi-DexHands'
    ``transition_scale``: dt * scale * 1e5)."""
    base_torque: float = 0.0
    """Floating base: torque at |action| = 1, N m (``orientation_scale``: dt * scale * 1e3)."""
    base_damping: float = 100.0
    """Floating base: linear and angular velocity damping rate, 1/s (IsaacGym's 100)."""
    reset_dof_noise: float = 0.0
    """Joint-position noise at reset, as a fraction of each joint's half range."""
    reset_object_noise: float = 0.0
    """Object position noise at reset, m (uniform per axis)."""
    terminate_on_failure: bool = True
    """End the episode on Bi-DexHands' failure resets (object dropped, base drifted away,
    hand too far from its target); off: only time-outs end episodes."""
    reward_action: float = 0.0
    """Scale of the action-magnitude penalty term ``action`` (= -sum a^2); Bi-DexHands
    computes it but leaves it out of these tasks' rewards, hence 0."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.robot == "base", self, "robot", '"base" (the hand tasks have no robot model)')
        _check(self.max_contact_points >= 4, self, "max_contact_points", ">= 4")
        _check(self.max_geom_pairs >= 1, self, "max_geom_pairs", ">= 1")
        _check(self.base_force >= 0, self, "base_force", ">= 0")
        _check(self.base_torque >= 0, self, "base_torque", ">= 0")
        _check(self.base_damping >= 0, self, "base_damping", ">= 0")
        _check(0 <= self.reset_dof_noise <= 1, self, "reset_dof_noise", "in [0, 1]")
        _check(self.reset_object_noise >= 0, self, "reset_object_noise", ">= 0")


# ---------------------------------------------------------------------------------------------
# Quaternion helpers (w, x, y, z), batched over leading axes.
def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    w1, x1, y1, z1 = jnp.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotates vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_angle(q_diff: jax.Array) -> jax.Array:
    """Rotation angle of a unit quaternion, as Bi-DexHands: 2 asin(min(|xyz|, 1))."""
    return 2.0 * jnp.arcsin(jnp.clip(jnp.linalg.norm(q_diff[..., 1:], axis=-1), 0.0, 1.0))


def quat_to_rotvec(q: jax.Array) -> jax.Array:
    """Rotation vector (axis * angle) of unit quaternions, continuous near identity."""
    q = jnp.where(q[..., :1] < 0, -q, q)
    s = jnp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    # angle / sin(angle / 2) -> 2 as s -> 0; guard the division.
    scale = jnp.where(s > 1e-6, angle / jnp.maximum(s, 1e-6), 2.0)
    return q[..., 1:] * scale


def random_quat_xy(key: jax.Array) -> jax.Array:
    """Bi-DexHands' ``randomize_rotation``: rotation about x then about y, each U(-pi, pi)."""
    a, b = jax.random.uniform(key, (2,), minval=-jnp.pi, maxval=jnp.pi)
    qx = jnp.array([jnp.cos(a / 2), jnp.sin(a / 2), 0.0, 0.0])
    qy = jnp.array([jnp.cos(b / 2), 0.0, jnp.sin(b / 2), 0.0])
    return quat_mul(qx, qy)


# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Feature:
    """One entry of the shared task block: how it transforms into an agent's frame."""

    kind: str  # "pos" (3), "vec" (3: direction / velocity), "quat" (4), "raw" (any)
    value: jax.Array


class HandsEnv(MultiAgentEnv):
    """Base of the dual Shadow-hand tasks (see the module docstring)."""

    config_cls: type[HandsConfig] = HandsConfig
    #: Bi-DexHands actor poses of the two hands (position, (w, x, y, z)).
    placements: tuple[assets.HandPlacement, assets.HandPlacement]
    #: episode length in 60 Hz control steps (SPEC 3.3).
    default_episode_steps: int = 100
    #: reset joint positions (24, JOINTS order); Bi-DexHands' default is all zeros.
    default_dof: tuple[float, ...] = (0.0,) * assets.NUM_JOINTS
    #: z of the floor plane (objects only), None for no floor.
    floor_height: float | None = 0.0
    _common_counters = ("contacts_active", "contacts_saturated")

    config: HandsConfig

    def __init__(self, config: HandsConfig | None = None):
        # MultiAgentEnv.__init__ without the quadruped robot model: the hands are added by
        # the scene builder and actuated by `_apply_action`.
        self._set_config(config)
        self.num_agents = 2
        self.floating = self.placements[0].floating
        self.action_size = assets.NUM_ACTUATORS + (6 if self.floating else 0)
        self._build_model()

    def _bind_model(self, m: mujoco.MjModel) -> None:
        self._bind(m)  # no quadruped robots, no robot contact classes

    # ------------------------------------------------------------------ task hooks
    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        """Adds the task's bodies (objects, table, goal marker) to the scene spec."""
        raise NotImplementedError

    def _bind_objects(self, m: mujoco.MjModel) -> None:
        """Static index look-ups of the task's objects."""

    def _init_objects(
        self, key: jax.Array, qpos: jax.Array
    ) -> tuple[jax.Array, dict[str, Any], dict[str, jax.Array]]:
        """Object spawn: returns (qpos, task info entries, mocap {"pos", "quat"} or {})."""
        raise NotImplementedError

    def _task_features(self, data: mjx.Data, info: dict[str, Any]) -> list[Feature]:
        """The shared object/goal observation block."""
        raise NotImplementedError

    def _task_transition(
        self, data: mjx.Data, info: dict[str, Any]
    ) -> tuple[dict[str, jax.Array], jax.Array, jax.Array, dict[str, jax.Array]]:
        """(raw reward terms, success, failure, counters) for the new state."""
        raise NotImplementedError

    # -------------------------------------------------------------- construction
    def _num_agents(self) -> int:
        return 2

    def _episode_seconds(self) -> float:
        return self.default_episode_steps / 60.0

    @property
    def _counters(self) -> tuple[str, ...]:  # type: ignore[override]
        return self._common_counters + self.task_counters

    task_counters: tuple[str, ...] = ()

    def physics_options(self) -> assets.PhysicsOptions:
        cfg = self.config
        return assets.PhysicsOptions(
            timestep=cfg.sim_dt,
            iterations=cfg.solver_iterations,
            ls_iterations=cfg.ls_iterations,
            max_contact_points=cfg.max_contact_points,
            max_geom_pairs=cfg.max_geom_pairs,
            self_collision=cfg.self_collision,
        )

    def _build_spec(self) -> mujoco.MjSpec:
        return assets.build_scene(
            self.placements,
            self._add_objects,
            self.physics_options(),
            floor_height=self.floor_height,
        )

    def _configure_options(self, spec: mujoco.MjSpec) -> None:
        # The scene builder set the options; only the solver choice comes from EnvConfig.
        spec.option.solver = (
            mujoco.mjtSolver.mjSOL_NEWTON if self.config.solver == "newton"
            else mujoco.mjtSolver.mjSOL_CG
        )
        # Sensors are not used (observations read mjx.Data).
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR

    def _finalize_model(self, m: mujoco.MjModel) -> mujoco.MjModel:
        """Per-dof base damping (MJCF has one damping value per joint)."""
        if not self.floating:
            return m
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        qm = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, qm)
        rate = self.config.base_damping
        for prefix in assets.PREFIXES:
            adr = m.jnt_dofadr[m.joint(prefix + "base").id]
            mass = qm[adr, adr]  # total hand mass
            inertia = np.mean(np.diag(qm)[adr + 3 : adr + 6])  # about the mount, mean axis
            m.dof_damping[adr : adr + 3] = rate * mass
            m.dof_damping[adr + 3 : adr + 6] = rate * inertia
        return m

    def _bind(self, m: mujoco.MjModel) -> None:
        def ids(obj: mujoco.mjtObj, names: Sequence[str]) -> np.ndarray:
            out = np.array([[mujoco.mj_name2id(m, obj, p + n) for n in names]
                            for p in assets.PREFIXES])
            if (out < 0).any():
                raise ValueError(f"missing {obj} in the hand model: {names}")
            return out

        jnt = ids(mujoco.mjtObj.mjOBJ_JOINT, assets.JOINTS)  # (2, 24)
        self._hand_qadr = jnp.asarray(m.jnt_qposadr[jnt])
        self._hand_dadr = jnp.asarray(m.jnt_dofadr[jnt])
        lo, hi = m.jnt_range[jnt][..., 0], m.jnt_range[jnt][..., 1]
        self._jnt_lo, self._jnt_hi = jnp.asarray(lo), jnp.asarray(hi)
        self._default_q = jnp.clip(jnp.asarray(self.default_dof, jnp.float32), lo[0], hi[0])

        act = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, assets.ACTUATORS)  # (2, 20)
        self._act_ids = jnp.asarray(act)
        self._ctrl_lo = jnp.asarray(m.actuator_ctrlrange[act][..., 0])
        self._ctrl_hi = jnp.asarray(m.actuator_ctrlrange[act][..., 1])
        # Reset servo targets: the default pose of each actuated joint.
        act_jnt = m.actuator_trnid[act][..., 0]  # (2, 20) joint ids
        q0 = np.asarray(self._default_q)
        jpos = {int(j): q0[k] for k, j in enumerate(jnt[0])}
        jpos.update({int(j): q0[k] for k, j in enumerate(jnt[1])})
        self._ctrl0 = jnp.asarray(np.vectorize(jpos.get)(act_jnt), jnp.float32)

        tips = [n[:2] + "tip" for n in assets.FINGERTIP_BODIES]
        self._tip_sites = jnp.asarray(ids(mujoco.mjtObj.mjOBJ_SITE, tips))  # (2, 5)
        self._tip_bodies = jnp.asarray(ids(mujoco.mjtObj.mjOBJ_BODY, assets.FINGERTIP_BODIES))
        self._palm_site = jnp.asarray(ids(mujoco.mjtObj.mjOBJ_SITE, ["palm_center"])[:, 0])
        self._forearm = jnp.asarray(ids(mujoco.mjtObj.mjOBJ_BODY, ["forearm"])[:, 0])
        self._body_root = jnp.asarray(m.body_rootid)
        if self.floating:
            base = ids(mujoco.mjtObj.mjOBJ_JOINT, ["base"])[:, 0]
            self._base_qadr = jnp.asarray(m.jnt_qposadr[base])
        # Agent frames (Bi-DexHands actor poses) and the spawn orientation of each mount.
        self._frame_pos = jnp.asarray([p.pos for p in self.placements], jnp.float32)
        self._frame_quat = jnp.asarray([p.quat for p in self.placements], jnp.float32)
        self._mount_quat0 = jnp.asarray(
            [assets.mount_quat(p.quat) for p in self.placements], jnp.float32
        )
        # Contact slots per condim group (MJX orders contacts by condim): to detect a full
        # budget (some touching pair might then be dropped).
        from mujoco.mjx._src import collision_driver

        dims = collision_driver.make_condim(m)
        self._contact_groups = [np.nonzero(dims == c)[0] for c in np.unique(dims)]
        self.contact_budget = int(dims.size)
        self._bind_objects(m)

    # ----------------------------------------------------------------- episodes
    def _init_episode(self, key: jax.Array, data: mjx.Data) -> tuple[mjx.Data, dict[str, Any]]:
        cfg = self.config
        k_dof, k_obj = jax.random.split(key)
        qpos = data.qpos
        q = jnp.broadcast_to(self._default_q, (2, assets.NUM_JOINTS))
        noise = cfg.reset_dof_noise if cfg.randomize else 0.0
        if noise > 0:
            half = 0.5 * (self._jnt_hi - self._jnt_lo)
            q = q + noise * half * jax.random.uniform(k_dof, q.shape, minval=-1.0, maxval=1.0)
            q = jnp.clip(q, self._jnt_lo, self._jnt_hi)
        qpos = qpos.at[self._hand_qadr].set(q)
        qpos, task_info, mocap = self._init_objects(k_obj, qpos)
        data = data.replace(
            qpos=qpos,
            qvel=jnp.zeros_like(data.qvel),
            ctrl=data.ctrl.at[self._act_ids].set(self._ctrl0),
            xfrc_applied=jnp.zeros_like(data.xfrc_applied),
        )
        if mocap:
            data = data.replace(mocap_pos=mocap["pos"], mocap_quat=mocap["quat"])
        # Observations read site/body poses: make them valid also on the auto-reset path
        # (which skips the base class' kinematics call).
        data = mjx.kinematics(self.mjx_model, data)
        return data, task_info

    # ------------------------------------------------------------------ physics
    def _apply_action(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """Servo targets (and base wrench) for the action ``(2, action_size)``."""
        targets = action[:, -assets.NUM_ACTUATORS :]
        ctrl = self._ctrl_lo + 0.5 * (targets + 1.0) * (self._ctrl_hi - self._ctrl_lo)
        data = data.replace(ctrl=data.ctrl.at[self._act_ids].set(ctrl))
        if self.floating:
            cfg = self.config
            wrench = jnp.concatenate(
                [cfg.base_force * action[:, :3], cfg.base_torque * action[:, 3:6]], axis=-1
            )
            data = data.replace(xfrc_applied=data.xfrc_applied.at[self._forearm].set(wrench))
        return data

    def _contact_stats(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """(number of touching contacts, 1 if some condim group has every slot touching)."""
        contact = data._impl.contact
        if contact.dist.shape[0] == 0:
            return jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32)
        touching = contact.dist < 0.0
        full = jnp.zeros((), bool)
        for idx in self._contact_groups:
            full = full | jnp.all(touching[idx])
        return jnp.sum(touching).astype(jnp.float32), full.astype(jnp.float32)

    def _simulate(
        self, data: mjx.Data, command: jax.Array, info: dict[str, Any]
    ) -> tuple[mjx.Data, dict[str, jax.Array]]:
        model = self.mjx_model
        # Targets and wrench are held over the substeps (zero-order hold at 60 Hz).
        data = self._apply_action(data, command)

        def substep(carry, _):
            d, n_max, full = carry
            d = mjx.step(model, d)
            n, f = self._contact_stats(d)
            return (d, jnp.maximum(n_max, n), jnp.maximum(full, f)), None

        zero = jnp.zeros((), jnp.float32)
        (data, n_max, full), _ = jax.lax.scan(
            substep, (data, zero, zero), None, length=self.n_substeps
        )
        return data, {"contacts_active": n_max, "contacts_saturated": full}

    def _evaluate(
        self, prev: mjx.Data, data: mjx.Data, info: dict[str, Any], hits: dict[str, jax.Array]
    ) -> Transition:
        terms, success, failure, counters = self._task_transition(data, info)
        terms = {**terms, "action": -jnp.sum(jnp.square(info["last_action"]))}
        terminated = failure if self.config.terminate_on_failure else jnp.zeros((), bool)
        counters = {**counters, **hits}
        return Transition(terms, success, terminated, {}, counters)

    # -------------------------------------------------------------- observation
    def hand_positions(self, data: mjx.Data) -> dict[str, jax.Array]:
        """World positions Bi-DexHands' rewards use: ``palm`` (2, 3), ``tips`` (2, 5, 3)."""
        return {"palm": data.site_xpos[self._palm_site], "tips": data.site_xpos[self._tip_sites]}

    def _point_velocity(self, data: mjx.Data, body: jax.Array, point: jax.Array):
        """World linear and angular velocity of ``point`` fixed on ``body``."""
        cvel = data.cvel[body]  # (..., 6): angular, linear at the root subtree com
        com = data.subtree_com[self._body_root[body]]
        ang, lin = cvel[..., :3], cvel[..., 3:]
        return lin + jnp.cross(ang, point - com), ang

    def _observe(self, data: mjx.Data, info: dict[str, Any], key: jax.Array) -> jax.Array:
        cfg = self.config
        q = data.qpos[self._hand_qadr]
        qn = 2.0 * (q - self._jnt_lo) / (self._jnt_hi - self._jnt_lo) - 1.0
        dq = VEL_OBS_SCALE * data.qvel[self._hand_dadr]
        tau = data.qfrc_actuator[self._hand_dadr]
        tip_pos = data.site_xpos[self._tip_sites]  # (2, 5, 3)
        tip_quat = data.xquat[self._tip_bodies]  # (2, 5, 4)
        tip_lin, tip_ang = self._point_velocity(data, self._tip_bodies, tip_pos)

        fp, fq = self._frame_pos[:, None], self._frame_quat[:, None]
        if cfg.ego_centric:
            inv = quat_conj(fq)
            tip_pos = quat_rotate(inv, tip_pos - fp)
            tip_lin = quat_rotate(inv, tip_lin)
            tip_ang = quat_rotate(inv, tip_ang)
            tip_quat = quat_mul(jnp.broadcast_to(inv, tip_quat.shape), tip_quat)
        tips = jnp.concatenate([tip_pos, tip_quat, tip_lin, VEL_OBS_SCALE * tip_ang], axis=-1)
        parts = [qn, dq, tau, tips.reshape(2, -1)]
        if self.floating:
            base_pos = data.qpos[self._base_qadr[:, None] + jnp.arange(3)]
            base_quat = data.qpos[self._base_qadr[:, None] + 3 + jnp.arange(4)]
            if cfg.ego_centric:
                base_pos = quat_rotate(quat_conj(self._frame_quat), base_pos - self._frame_pos)
            rel = quat_mul(quat_conj(self._mount_quat0), base_quat)
            parts += [base_pos, quat_to_rotvec(rel)]
        parts.append(self._task_block(data, info))
        state = jnp.concatenate(parts, axis=-1)
        state = state + self.noise(key, state.shape, cfg.obs_noise_std)
        return jnp.concatenate([state[:, : -self._task_dim], info["last_action"],
                                state[:, -self._task_dim :]], axis=-1)

    def _task_block(self, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
        """Shared task features for both agents ``(2, task_dim)``, in each agent's frame."""
        feats = self._task_features(data, info)
        out = []
        for f in feats:
            v = jnp.broadcast_to(f.value, (2, *f.value.shape))
            if self.config.ego_centric and f.kind != "raw":
                fq = self._frame_quat
                if f.kind == "pos":
                    v = quat_rotate(quat_conj(fq), v - self._frame_pos)
                elif f.kind == "vec":
                    v = quat_rotate(quat_conj(fq), v)
                elif f.kind == "quat":
                    v = quat_mul(quat_conj(fq), v)
            out.append(v.reshape(2, -1))
        block = jnp.concatenate(out, axis=-1)
        self._task_dim = block.shape[-1]
        return block


def step_fn(env: HandsEnv):
    """A jitted ``(state, action) -> state`` of ``env`` (helper for scripts and tests)."""
    return jax.jit(env.step)


__all__ = ["Feature", "HandsConfig", "HandsEnv", "EnvState", "quat_angle", "quat_mul",
           "quat_conj", "quat_rotate", "random_quat_xy", "step_fn"]
