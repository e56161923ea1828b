"""Shared machinery of the multi-agent MJX environments (JaxMARL / MuJoCo Playground style).

A task subclasses :class:`MultiAgentEnv` and provides

* ``_build_spec()`` -> ``mujoco.MjSpec``: the scene, built procedurally from constants;
* ``_bind(mj_model)``: static index look-ups in the compiled model;
* ``_init_episode(key, data)`` -> ``(data, info)``: spawn poses and per-episode randomisation;
* ``_observe(data, info, key)`` -> ``(num_agents, obs_size)``;
* ``_evaluate(prev, data, info, hits)`` -> :class:`Transition`: raw reward terms, success,
  termination (``hits`` are the contact flags gathered over the substeps);
* optionally ``_pre_physics(data, info)`` (e.g. the sheep's own controller) and
  ``_episode_model(info)`` (domain randomisation of model parameters).

The base class owns what is common: building the ``mjx.Model`` once, action sanitising, the
actuation delay/noise, the physics substeps inside one ``lax.scan`` (the model is closed over,
never a traced argument: passing it cost 5-7 ms per call, SPEC 3.4), contact bookkeeping,
time-outs, reward-term scaling from the config (``reward_<term>`` fields) and metrics.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx.robots import ROBOTS, RobotModel, make_robot

# A contact counts as a collision when the geoms are closer than this (soft contacts rest at a
# small penetration; 1 mm of clearance still counts as touching).
CONTACT_TOL = 1e-3

_SOLVERS = {
    "newton": mujoco.mjtSolver.mjSOL_NEWTON,
    "cg": mujoco.mjtSolver.mjSOL_CG,
}


def _check(cond: bool, cfg: Any, name: str, what: str) -> None:
    if not cond:
        raise ValueError(
            f"{type(cfg).__name__}.{name} must be {what}, got {getattr(cfg, name)!r}"
        )


@dataclass(frozen=True)
class EnvConfig:
    """Options shared by every multi-agent task. Task configs subclass this.

    Reward scales are the task's ``reward_<term>`` fields; each term's scaled contribution is
    reported in ``metrics[<term>]``.
    """

    episode_length: int | None = None
    """Control steps per episode; ``None`` takes the task's default (documented per task)."""
    ctrl_dt: float = 0.1
    """Control period in seconds (10 Hz, as the paper's robots)."""
    sim_dt: float = 0.025
    """Physics timestep; ``ctrl_dt / sim_dt`` substeps run inside one ``lax.scan`` per step."""
    robot: str = "base"
    """Robot model (``envs_mjx.robots.ROBOTS``)."""
    solver: str = "newton"
    """MuJoCo constraint solver: ``newton`` or ``cg``."""
    solver_iterations: int = 4
    """Newton iterations per substep (upper bound; it stops at convergence). With 1-2 the
    robots pushing the PushBox box felt ~3x too much friction (unconverged solution)."""
    ls_iterations: int = 4
    """Line-search iterations per solver iteration. Under ``vmap`` MJX runs every one of them
    (a ``cond`` in a ``scan`` becomes a ``select``); 4 give 8's next state to the bit on Gate
    and Shepherd and change < 0.5% of PushBox's (step, env) pairs, none by 1% of the step's
    velocity change (``experiments.solver_caps``), for a 15-21% faster step on a CPU."""
    ego_centric: bool = True
    """Express observations in each agent's own frame (paper App. C: sim-to-real)."""
    randomize: bool = True
    """Master switch for domain randomisation (spawn poses, targets/gates, friction, mass)."""
    obs_noise_std: float = 0.0
    """Std of Gaussian noise on measured positions (m) and yaws (rad), per step."""
    action_delay: int = 0
    """Actuation delay in control steps (the command applied is the one from k steps ago)."""
    action_noise_std: float = 0.0
    """Std of Gaussian noise added to the (normalised) command before clipping."""
    terminate_on_success: bool = False
    """End the episode (``done = 1``) when the task is solved."""

    def __post_init__(self) -> None:
        if self.episode_length is not None:
            _check(self.episode_length >= 1, self, "episode_length", ">= 1 or None")
        _check(self.ctrl_dt > 0, self, "ctrl_dt", "> 0")
        # The servos run at kv * dt / m = 0.5 for 25 ms; above 50 ms Euler would oscillate.
        _check(0 < self.sim_dt <= min(self.ctrl_dt, 0.05), self, "sim_dt",
               "in (0, min(ctrl_dt, 0.05)]")
        ratio = self.ctrl_dt / self.sim_dt
        _check(abs(ratio - round(ratio)) < 1e-6, self, "sim_dt", "a divisor of ctrl_dt")
        _check(self.robot in ROBOTS, self, "robot", f"one of {sorted(ROBOTS)}")
        _check(self.solver in _SOLVERS, self, "solver", f"one of {sorted(_SOLVERS)}")
        _check(self.solver_iterations >= 1, self, "solver_iterations", ">= 1")
        _check(self.ls_iterations >= 1, self, "ls_iterations", ">= 1")
        _check(self.obs_noise_std >= 0, self, "obs_noise_std", ">= 0")
        _check(self.action_noise_std >= 0, self, "action_noise_std", ">= 0")
        _check(0 <= self.action_delay <= 10, self, "action_delay", "in [0, 10]")

    @property
    def n_substeps(self) -> int:
        return int(round(self.ctrl_dt / self.sim_dt))


@struct.dataclass
class EnvState:
    """State of one environment (all leaves fixed-shape; vmap adds a leading batch axis).

    Attributes:
      data: ``mjx.Data`` of the scene.
      obs: ``(num_agents, obs_size)`` observations.
      reward: scalar team reward of the last transition (float32).
      done: 1.0 if the last transition terminated the episode (not a time-out).
      truncated: 1.0 if the episode hit its time limit.
      info: ``rng`` (PRNG key), ``step`` (int32), ``success`` (0/1, reached at least once this
        episode), ``last_action`` ``(num_agents, action_size)``, task entries; under auto-reset
        also ``final_obs``.
      metrics: the scaled reward terms of the last transition and counters.
    """

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    info: dict[str, Any]
    metrics: dict[str, jax.Array]


class Transition(NamedTuple):
    """What a task reports about one control step (``_evaluate``)."""

    terms: dict[str, jax.Array]  # raw (unscaled) reward terms, scalars
    success: jax.Array  # () bool/float: task solved in the new state
    terminated: jax.Array  # () bool/float: task-specific termination (besides success)
    info: dict[str, Any]  # updated task entries of ``info``
    counters: dict[str, jax.Array]  # extra metrics (not summed into the reward)


class Pair(NamedTuple):
    """An explicit collision pair and the contact class it is reported under."""

    geom1: str
    geom2: str
    kind: str  # e.g. "robot_wall", "robot_robot", "robot_box"
    condim: int = 1
    friction: float = 1.0


class MultiAgentEnv:
    """Base of every multi-agent MJX task (see the module docstring for the hooks)."""

    config_cls: type[EnvConfig] = EnvConfig
    reward_terms: tuple[str, ...] = ()
    contact_kinds: tuple[str, ...] = ()
    default_episode_seconds: float = 15.0
    max_contact_points: int = -1

    def __init__(self, config: EnvConfig | None = None):
        self._set_config(config)
        cfg = self.config
        self.num_agents = self._num_agents()
        names = [f"robot{i}" for i in range(self.num_agents)]
        self.robots: RobotModel = make_robot(cfg.robot, names)
        self.action_size = self.robots.command_size
        self._build_model()

    def _build_model(self) -> None:
        """Timing, the compiled MuJoCo/MJX models, static look-ups and ``obs_size``: the part of
        construction every task family shares (after agents and actions are known)."""
        cfg = self.config
        self.dt = cfg.ctrl_dt
        self.n_substeps = cfg.n_substeps
        if cfg.episode_length is not None:
            self.episode_length = int(cfg.episode_length)
        else:
            self.episode_length = int(round(self._episode_seconds() / cfg.ctrl_dt))
        self._pairs: list[Pair] = []
        spec = self._build_spec()
        self._configure_options(spec)
        self.mj_model = self._finalize_model(spec.compile())
        self.mjx_model = mjx.put_model(self.mj_model)
        self.sys = self.mjx_model
        self._bind_model(self.mj_model)
        self._data0 = mjx.make_data(self.mj_model)
        # Shapes only: the reset without its closing kinematics traces ~2x faster (hand tasks).
        obs = jax.eval_shape(lambda k: self._reset(k, kinematics=False).obs, jax.random.PRNGKey(0))
        self.obs_size = int(obs.shape[-1])

    def _finalize_model(self, m: mujoco.MjModel) -> mujoco.MjModel:
        """Hook: edits of the compiled model that MjSpec cannot express (default: none)."""
        return m

    def _bind_model(self, m: mujoco.MjModel) -> None:
        """Static look-ups in the compiled model: robots, contact classes, then the task's."""
        self.robots.bind(m)
        self._bind_contacts()
        self._bind(m)

    def _set_config(self, config: EnvConfig | None) -> None:
        """Stores the task config (default: ``config_cls()``), checking its type and that
        every reward term has its ``reward_<term>`` scale."""
        self.config = config if config is not None else self.config_cls()
        if not isinstance(self.config, self.config_cls):
            raise ValueError(f"{type(self).__name__} needs a {self.config_cls.__name__}")
        for term in self.reward_terms:
            if not hasattr(self.config, f"reward_{term}"):
                raise ValueError(f"{self.config_cls.__name__} lacks the scale reward_{term}")

    # ----------------------------------------------------------------- task hooks
    def _num_agents(self) -> int:
        raise NotImplementedError

    def _episode_seconds(self) -> float:
        return self.default_episode_seconds

    def _build_spec(self) -> mujoco.MjSpec:
        raise NotImplementedError

    def _bind(self, mj_model: mujoco.MjModel) -> None:
        """Static index look-ups after compilation."""

    def _init_episode(self, key: jax.Array, data: mjx.Data) -> tuple[mjx.Data, dict[str, Any]]:
        raise NotImplementedError

    def _observe(self, data: mjx.Data, info: dict[str, Any], key: jax.Array) -> jax.Array:
        raise NotImplementedError

    def _evaluate(
        self, prev: mjx.Data, data: mjx.Data, info: dict[str, Any], hits: dict[str, jax.Array]
    ) -> Transition:
        raise NotImplementedError

    def _pre_physics(self, data: mjx.Data, info: dict[str, Any]) -> mjx.Data:
        """Sets non-robot controls once per control step (default: nothing)."""
        return data

    def _episode_model(self, info: dict[str, Any]) -> mjx.Model:
        """The ``mjx.Model`` for this episode (override to randomise model parameters)."""
        return self.mjx_model

    # ------------------------------------------------------------- scene helpers
    def add_robot_pairs(self, spec: mujoco.MjSpec, walls: Sequence[str],
                        objects: Sequence[Pair] = ()) -> None:
        """Declares, robot by robot, its pairs with each of ``objects`` (``Pair`` templates
        whose ``geom1`` is filled with the robot's geom), with every wall and with every later
        robot."""
        geoms = [g[0] for g in self.robots.collision_geoms()]
        for i, g in enumerate(geoms):
            for obj in objects:
                self.add_pair(spec, obj._replace(geom1=g))
            for wall in walls:
                self.add_pair(spec, Pair(g, wall, "robot_wall"))
            for h in geoms[i + 1:]:
                self.add_pair(spec, Pair(g, h, "robot_robot"))

    def add_pair(self, spec: mujoco.MjSpec, pair: Pair) -> None:
        """Declares an explicit contact pair; only declared pairs ever collide."""
        if pair.kind not in self.contact_kinds:
            raise ValueError(f"contact kind {pair.kind!r} not in {self.contact_kinds}")
        spec.add_pair(
            geomname1=pair.geom1,
            geomname2=pair.geom2,
            condim=pair.condim,
            friction=[pair.friction, pair.friction, 0.005, 0.0001, 0.0001],
        )
        self._pairs.append(pair)

    def _configure_options(self, spec: mujoco.MjSpec) -> None:
        cfg = self.config
        opt = spec.option
        opt.timestep = cfg.sim_dt
        # Semi-implicit Euler: the servo gains keep kv * dt / m at ~0.5 (stable, no overshoot)
        # at 25 ms. implicitfast was tried first and blew up (box speeds > 100 m/s) as soon as
        # a robot pushed the free box with pyramidal box-floor friction, on MuJoCo C and MJX.
        opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        opt.solver = _SOLVERS[cfg.solver]
        opt.iterations = cfg.solver_iterations
        opt.ls_iterations = cfg.ls_iterations
        opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
        # Nothing here uses equality constraints, joint limits, friction loss, springs or
        # passive dampers: switching them off removes their (empty) passes from the graph.
        opt.disableflags |= (
            mujoco.mjtDisableBit.mjDSBL_EQUALITY
            | mujoco.mjtDisableBit.mjDSBL_LIMIT
            | mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS
            | mujoco.mjtDisableBit.mjDSBL_SPRING
            | mujoco.mjtDisableBit.mjDSBL_DAMPER
            | mujoco.mjtDisableBit.mjDSBL_SENSOR
        )
        if self.max_contact_points > 0:
            # MJX keeps only the k deepest contacts per condim group: fewer constraint rows.
            spec.add_numeric(name="max_contact_points", data=[self.max_contact_points])

    def _bind_contacts(self) -> None:
        """Builds static look-up tables ``(ngeom, ngeom)`` from geom pairs to contact classes."""
        m = self.mj_model
        kinds = self.contact_kinds
        kind_of = np.full((m.ngeom, m.ngeom), -1, np.int32)
        agent_of = np.zeros((m.ngeom, m.ngeom, self.num_agents), np.float32)
        geom_agent = np.full(m.ngeom, -1)
        for i, geoms in enumerate(self.robots.collision_geoms()):
            for g in geoms:
                geom_agent[m.geom(g).id] = i
        for p in self._pairs:
            g1, g2 = m.geom(p.geom1).id, m.geom(p.geom2).id
            for a, b in ((g1, g2), (g2, g1)):
                kind_of[a, b] = kinds.index(p.kind)
                for g in (a, b):
                    if geom_agent[g] >= 0:
                        agent_of[a, b, geom_agent[g]] = 1.0
        self._kind_of = jnp.asarray(kind_of)
        self._agent_of = jnp.asarray(agent_of)

    def contact_hits(self, data: mjx.Data) -> jax.Array:
        """Per contact class and agent, whether the agent touches it now: ``(n_kinds, N)``."""
        contact = data._impl.contact
        if contact.dist.shape[0] == 0:
            return jnp.zeros((len(self.contact_kinds), self.num_agents), bool)
        g1, g2 = contact.geom[:, 0], contact.geom[:, 1]
        active = (contact.dist < CONTACT_TOL).astype(jnp.float32)  # (ncon,)
        kind = jax.nn.one_hot(self._kind_of[g1, g2], len(self.contact_kinds))  # (ncon, K)
        agents = self._agent_of[g1, g2] * active[:, None]  # (ncon, N)
        return (kind.T @ agents) > 0

    def contact_any(self, data: mjx.Data) -> jax.Array:
        """Per contact class, whether any contact of that class is active: ``(n_kinds,)``."""
        contact = data._impl.contact
        if contact.dist.shape[0] == 0:
            return jnp.zeros((len(self.contact_kinds),), bool)
        active = (contact.dist < CONTACT_TOL).astype(jnp.float32)
        kind = jax.nn.one_hot(self._kind_of[contact.geom[:, 0], contact.geom[:, 1]],
                              len(self.contact_kinds))
        return (kind.T @ active) > 0

    # ------------------------------------------------------------------ noise
    def noise(self, key: jax.Array, shape: Sequence[int], std: float) -> jax.Array:
        """Gaussian noise, or exact zeros (no RNG work) when ``std == 0``."""
        if std == 0.0:
            return jnp.zeros(shape, jnp.float32)
        return std * jax.random.normal(key, shape, jnp.float32)

    # ------------------------------------------------------------------- API
    @property
    def unwrapped(self) -> MultiAgentEnv:
        return self

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.num_agents, self.action_size)

    def reset(self, key: jax.Array) -> EnvState:
        """Starts an episode. ``key``: PRNG key. Returns the initial :class:`EnvState`."""
        return self._reset(key, kinematics=True)

    def _reset(self, key: jax.Array, kinematics: bool) -> EnvState:
        k_episode, k_obs, rng = jax.random.split(key, 3)
        data, task_info = self._init_episode(k_episode, self._data0)
        if kinematics:
            # Observations read qpos only; kinematics just makes xpos/geom_xpos valid for users
            # (renderers). The auto-reset path skips it: the next mjx.step recomputes all.
            data = mjx.kinematics(self._episode_model(task_info), data)
        info = {
            "rng": rng,
            "step": jnp.zeros((), jnp.int32),
            "success": jnp.zeros((), jnp.float32),
            "last_action": jnp.zeros(self.action_shape, jnp.float32),
            **task_info,
        }
        if self.config.action_delay > 0:
            info["action_queue"] = jnp.zeros(
                (self.config.action_delay, *self.action_shape), jnp.float32
            )
        obs = self._observe(data, info, k_obs)
        zero = jnp.zeros((), jnp.float32)
        metrics = {t: zero for t in self.reward_terms}
        metrics.update({k: zero for k in self._counter_names()})
        metrics["nonfinite_actions"] = zero
        return EnvState(data, obs, zero, zero, zero, info, metrics)

    def _counter_names(self) -> tuple[str, ...]:
        return tuple(self._counters)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One control step. ``action``: ``(num_agents, action_size)`` in [-1, 1]."""
        cfg = self.config
        action, n_bad = self._sanitize(action)
        info = dict(state.info)
        rng, k_act, k_obs = jax.random.split(info["rng"], 3)

        # Actuation delay: apply the command from `action_delay` steps ago (FIFO in info).
        applied = action
        if cfg.action_delay > 0:
            queue = info["action_queue"]
            applied = queue[0]
            info["action_queue"] = jnp.concatenate([queue[1:], action[None]], axis=0)
        applied = jnp.clip(applied + self.noise(k_act, applied.shape, cfg.action_noise_std), -1, 1)

        data, hits = self._simulate(state.data, applied, info)
        step = info["step"] + 1
        info.update(rng=rng, step=step, last_action=action)
        tr = self._evaluate(state.data, data, info, hits)
        info.update(tr.info)

        scaled = {t: jnp.float32(getattr(cfg, f"reward_{t}")) * tr.terms[t]
                  for t in self.reward_terms}
        reward = sum(scaled.values(), jnp.zeros((), jnp.float32)).astype(jnp.float32)
        success_now = jnp.asarray(tr.success, jnp.float32)
        # `success` is sticky within an episode; step 0 marks a fresh episode (auto-reset).
        prev = jnp.where(state.info["step"] == 0, 0.0, state.info["success"])
        info["success"] = jnp.maximum(prev, success_now)
        done = jnp.asarray(tr.terminated, bool)
        if cfg.terminate_on_success:
            done = done | (success_now > 0)
        truncated = (step >= self.episode_length) & ~done
        obs = self._observe(data, info, k_obs)

        metrics = {k: v.astype(jnp.float32) for k, v in scaled.items()}
        metrics.update({k: jnp.asarray(v, jnp.float32) for k, v in tr.counters.items()})
        metrics["nonfinite_actions"] = n_bad
        return EnvState(
            data=data,
            obs=obs,
            reward=reward,
            done=done.astype(jnp.float32),
            truncated=truncated.astype(jnp.float32),
            info=info,
            metrics=metrics,
        )

    def _sanitize(self, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Checks the shape (at trace time), zeroes NaN/inf entries and clips to [-1, 1]."""
        action = jnp.asarray(action)
        if action.shape != self.action_shape:
            raise ValueError(
                f"{type(self).__name__}.step: action must have shape (num_agents, action_size)"
                f" = {self.action_shape}, got {tuple(action.shape)}"
            )
        action = action.astype(jnp.float32)
        finite = jnp.isfinite(action)
        n_bad = jnp.sum(~finite).astype(jnp.float32)
        return jnp.clip(jnp.where(finite, action, 0.0), -1.0, 1.0), n_bad

    def _simulate(
        self, data: mjx.Data, command: jax.Array, info: dict[str, Any]
    ) -> tuple[mjx.Data, dict[str, jax.Array]]:
        """Runs the physics substeps; returns the new data and contact flags per class.

        ``hits[kind]`` is ``(N,)`` bool: agent touched that class during any substep.
        """
        model = self._episode_model(info)
        data = self._pre_physics(data, info)
        kinds = self.contact_kinds

        def substep(carry, _):
            d, hit = carry
            d = self.robots.apply_command(d, command)
            d = mjx.step(model, d)
            return (d, hit | self.contact_hits(d)), None

        hit0 = jnp.zeros((len(kinds), self.num_agents), bool)
        (data, hit), _ = jax.lax.scan(substep, (data, hit0), None, length=self.n_substeps)
        return data, {k: hit[i] for i, k in enumerate(kinds)}

    # Counters a task reports in metrics (names must be fixed for a fixed pytree structure).
    _counters: tuple[str, ...] = ()


class AutoResetWrapper:
    """Resets an episode that ended (``done | truncated``) with a fresh key inside ``step``.

    The returned state carries the reset observation in ``obs`` and the true last observation
    of the finished episode in ``info["final_obs"]`` (equal to ``obs`` when nothing ended), so a
    replay buffer never stores a reset observation as a next state. ``reward``, ``done``,
    ``truncated``, ``metrics`` and ``info["success"]`` stay those of the transition that ended.
    """

    def __init__(self, env: MultiAgentEnv):
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> MultiAgentEnv:
        return self.env.unwrapped

    def reset(self, key: jax.Array) -> EnvState:
        state = self.env.reset(key)
        return state.replace(info={**state.info, "final_obs": state.obs})

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        inner = state.replace(info={k: v for k, v in state.info.items() if k != "final_obs"})
        nxt = self.env.step(inner, action)
        ended = (nxt.done + nxt.truncated) > 0
        rng, k_reset = jax.random.split(nxt.info["rng"])
        fresh = self.env._reset(k_reset, kinematics=False)
        fresh_info = {**fresh.info, "success": nxt.info["success"]}

        def pick(a, b):
            return jnp.where(ended, a, b)

        data = jax.tree_util.tree_map(pick, fresh.data, nxt.data)
        info = jax.tree_util.tree_map(pick, fresh_info, {**nxt.info, "rng": rng})
        info["final_obs"] = nxt.obs
        return nxt.replace(data=data, obs=pick(fresh.obs, nxt.obs), info=info)


def validate_config(cfg_cls: type[EnvConfig], overrides: dict[str, Any]) -> None:
    """Raises ``ValueError`` for override names that are not fields of ``cfg_cls``."""
    names = [f.name for f in dataclasses.fields(cfg_cls)]
    bad = sorted(set(overrides) - set(names))
    if bad:
        raise ValueError(
            f"unknown option(s) {bad} for {cfg_cls.__name__}; valid options: {sorted(names)}"
        )


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wraps angles to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi
