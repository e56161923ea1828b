"""End-to-end jitted SeqWM training (SPEC §4).

One jitted :meth:`Trainer.iteration` does a whole iteration on the device: it steps ``num_envs``
vmapped environments with the sequential planner for ``steps_per_iter`` steps (``lax.scan``),
inserts the transitions into the device replay buffer, and runs a ``lax.scan`` of sequential
world-model updates. A traced ``phase`` selects seeding (random actions, no updates),
pretraining (updates only) or training, so all three share one compilation. The host loop in
:func:`train` only evaluates, logs and checkpoints.

``train.num_seeds`` independent runs train together: every leaf of the state has a leading seed
axis and the iteration is the single-run iteration ``vmap``-ed over it, so seeds share each
kernel launch (the small update matmuls get wider, not more numerous).

Usage: ``python -m seqwm_jax.train --task gate --preset smoke`` (``--help`` lists every option).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

import envs_mjx
from seqwm_jax import checkpoint, replay, sharding
from seqwm_jax.agent import AgentState, init_agent_state, jit_once, update
from seqwm_jax.config import (
    Config,
    UpdateConfig,
    discount_from_episode_length,
    env_overrides,
    preset,
)
from seqwm_jax.evaluation import episode_success, episode_sums, planner_episode
from seqwm_jax.planner import PlannerState, init_planner_state, plan, reset_planner_state
from seqwm_jax.world_model import EnvSpec, WorldModel

SEED, PRETRAIN, TRAIN = 0, 1, 2
EnvFactory = Callable[[bool], Any]  # auto_reset -> env on the envs_mjx interface
SeedPolicy = Callable[[Any, jax.Array], jax.Array]
"""The seeding phase's behaviour: (the E envs' batched states, key) -> actions (E, n, A)."""


def _make_task_env(cfg: Config) -> EnvFactory:
    return lambda auto_reset: envs_mjx.make(cfg.task, auto_reset=auto_reset,
                                            **env_overrides(cfg))


@struct.dataclass
class EpisodeStats:
    """Per-episode sums over the training episodes, kept on the device between logs.

    A sum is kept of the reward (``return``) and of every per-step metric the env reports
    (its scaled reward terms and counters, e.g. Gate's ``progress`` or ``wall_contacts``), so
    the log shows which terms make up the return.

    running:  ``{name: (E,)}`` sums over each env's running episode.
    finished: ``()`` episodes finished since the last log.
    totals:   ``{name: ()}`` the finished episodes' sums added up, plus ``success`` (the
              success flag at the episode's end).
    """

    running: dict[str, jax.Array]
    finished: jax.Array
    totals: dict[str, jax.Array]

    @classmethod
    def zeros(cls, names: Sequence[str], num_envs: int) -> EpisodeStats:
        zero = jnp.zeros((), jnp.float32)
        names = ("return", *names)
        return cls({k: jnp.zeros(num_envs) for k in names}, zero,
                   {k: zero for k in (*names, "success")})

    def add(self, values: dict[str, jax.Array], end: jax.Array,
            success: jax.Array) -> EpisodeStats:
        """One step of every env: ``values`` ``{name: (E,)}``, ``end`` and ``success`` (E,)."""
        running = {k: v + values[k] for k, v in self.running.items()}
        totals = {k: self.totals[k] + jnp.sum(v * end) for k, v in running.items()}
        totals["success"] = self.totals["success"] + jnp.sum(success * end)
        running = {k: jnp.where(end > 0, 0.0, v) for k, v in running.items()}
        return EpisodeStats(running, self.finished + end.sum(), totals)

    def means(self) -> dict[str, jax.Array]:
        """Per finished episode: ``episode_return``, ``episode_success`` and, per env metric,
        ``episode_terms/<name>``; plus the count ``episodes``. NaN where none finished (a 0
        would read as a failed episode in the CSV and TensorBoard)."""
        out = {"episodes": self.finished}
        for k, v in self.totals.items():
            key = f"episode_{k}" if k in ("return", "success") else f"episode_terms/{k}"
            out[key] = jnp.where(self.finished > 0, v / jnp.maximum(self.finished, 1.0),
                                 jnp.nan)
        return out

    def cleared(self) -> EpisodeStats:
        """Running episodes kept, the totals of finished ones reset (after a log)."""
        return EpisodeStats(self.running, jnp.zeros_like(self.finished),
                            jax.tree.map(jnp.zeros_like, self.totals))


@struct.dataclass
class TrainState:
    """Everything that changes during training; a checkpoint is exactly this pytree.

    Shapes are those of one run; the trainer's states carry a leading seed axis on every leaf.
    """

    agent: AgentState
    planner: PlannerState  # batched over envs (E, ...)
    env: Any  # envs_mjx EnvState batched over envs
    buffer: replay.ReplayBuffer
    stats: EpisodeStats
    key: jax.Array  # raw uint32 key data, so checkpoints hold plain arrays
    env_steps: jax.Array  # () team transitions collected, summed over envs
    iteration: jax.Array  # ()


def replay_updates(wm: WorldModel, ucfg: UpdateConfig, agent: AgentState,
                   buffer: replay.ReplayBuffer, key: jax.Array, count: int, window: int,
                   constrain: Callable[[Any], Any] | None = None
                   ) -> tuple[AgentState, dict[str, jax.Array]]:
    """``count`` sequential updates (``lax.scan``), each on a fresh batch of ``window``-step
    sub-trajectories from ``buffer``; returns the agent and the metrics' means.
    ``constrain`` maps each sampled batch (e.g. onto a sharding) before its update."""
    def one(agent, k):
        k_sample, k_update = jax.random.split(k)
        with jax.named_scope("replay_sample"):
            batch = replay.sample(buffer, k_sample, ucfg.batch_size, window)
        if constrain is not None:
            batch = constrain(batch)
        return update(wm, ucfg, agent, batch, k_update)

    agent, metrics = jax.lax.scan(one, agent, jax.random.split(key, count))
    return agent, jax.tree.map(jnp.mean, metrics)


class Trainer:
    """Builds the jitted pieces for one config; holds only static objects."""

    def __init__(self, cfg: Config, make_env: EnvFactory | None = None,
                 seed_policy: SeedPolicy | None = None):
        """``make_env(auto_reset)`` replaces ``envs_mjx.make(cfg.task)``; ``seed_policy``
        replaces the uniform random commands of the seeding phase (e.g. demonstrations:
        ``experiments/scripted_seeding.py``)."""
        self.cfg = cfg
        self.seed_policy = seed_policy or self._uniform_actions
        make_env = make_env or _make_task_env(cfg)
        self.env = make_env(True)
        self.eval_env = make_env(False)
        self.spec = EnvSpec.from_env(self.env)
        tc = cfg.train
        self.num_updates = max(1, round(tc.utd_ratio * tc.num_envs * tc.steps_per_iter))
        self.pretrain_iters = math.ceil(tc.pretrain_updates / self.num_updates)
        self.discount = (cfg.update.discount if cfg.update.discount is not None
                         else discount_from_episode_length(self.spec.episode_length))
        self.window = cfg.update.horizon + cfg.update.n_step - 1
        if self.window > self.spec.episode_length:  # every n-step target would be cut short
            raise ValueError(
                f"UpdateConfig.horizon + n_step - 1 = {self.window} transitions exceed the "
                f"episode length {self.spec.episode_length}: lower UpdateConfig.n_step")
        # Seed at least one full window per env: before it, no window can be sampled.
        self.seed_iters = max(math.ceil(tc.seed_steps / (tc.num_envs * tc.steps_per_iter)),
                              math.ceil(self.window / tc.steps_per_iter))
        self.rows = replay.buffer_rows(tc.buffer_size, tc.num_envs, tc.steps_per_iter)
        self.wm = WorldModel(cfg.model, self.spec)
        self.mesh = sharding.make_mesh(tc.devices)
        sharding.check_divisible("TrainConfig.num_envs", tc.num_envs, self.mesh)
        sharding.check_divisible("UpdateConfig.batch_size", cfg.update.batch_size, self.mesh)
        self.state_sharding = self._state_sharding()
        rep = sharding.replicated(self.mesh)
        self.iteration = jax.jit(self._iteration_seeds, donate_argnums=0,
                                 in_shardings=(self.state_sharding, rep),
                                 out_shardings=(self.state_sharding, rep))
        self.evaluate = jax.jit(self._evaluate_seeds)
        # One program, written straight into its shards: run eagerly, the init dispatched
        # hundreds of small ops, each compiled alone (16 s of the toy trainer's 2-core start).
        self._init_jit = jit_once(self._init_seeds, out_shardings=self.state_sharding)
        self.traces = 0  # incremented at trace time: the retrace test reads it

    def _precision(self):
        """Context fixing the float32 matmul algorithm of everything traced inside it."""
        p = self.cfg.train.matmul_precision
        return jax.default_matmul_precision(None if p == "default" else p)

    def _iteration_seeds(self, ts: TrainState, phase: jax.Array) -> tuple[TrainState, dict]:
        """:meth:`_iteration` of every seed at once; metrics get a leading seed axis."""
        self.traces += 1
        with self._precision():
            return jax.vmap(self._iteration, in_axes=(0, None))(ts, phase)

    def _evaluate_seeds(self, params: Any, keys: jax.Array) -> dict[str, jax.Array]:
        """:meth:`_evaluate` of every seed's parameters, one key each: (S,) metrics."""
        with self._precision():
            return jax.vmap(self._evaluate)(params, keys)

    # ------------------------------------------------------------------ state
    def _state_sharding(self) -> TrainState:
        """Env-axis pieces split over the mesh, learner pieces replicated (seqwm_jax.sharding).

        Axis 0 of every leaf is the seed; envs are axis 1 (axis 2 of the buffer's rows).
        """
        shape = jax.eval_shape(self._init_seeds, jax.random.key(0))
        mesh, tree = self.mesh, sharding.tree_shardings
        rep = sharding.replicated(mesh)
        return TrainState(
            agent=tree(shape.agent, mesh, None), planner=tree(shape.planner, mesh, 1),
            env=tree(shape.env, mesh, 1),
            buffer=replay.ReplayBuffer(tree(shape.buffer.data, mesh, 2), rep, rep),
            stats=tree(shape.stats, mesh, 1), key=rep, env_steps=rep, iteration=rep)

    def init(self, key: jax.Array) -> TrainState:
        """Fresh agents, planner states, envs and empty buffers of every seed, on the mesh."""
        return self._init_jit(key)

    def seed_keys(self, key: jax.Array) -> jax.Array:
        """(S,) keys: run k of any multi-seed job draws from ``fold_in(key, k)``."""
        return jax.vmap(lambda k: jax.random.fold_in(key, k))(
            jnp.arange(self.cfg.train.num_seeds))

    def _init_seeds(self, key: jax.Array) -> TrainState:
        return jax.vmap(self._init)(self.seed_keys(key))

    def _init(self, key: jax.Array) -> TrainState:
        """One run's fresh state (no seed axis)."""
        tc, spec = self.cfg.train, self.spec
        k_agent, k_env, k_run = jax.random.split(key, 3)
        agent = init_agent_state(self.wm, self.cfg.update, k_agent)
        one = init_planner_state(self.wm, self.cfg.planner)
        planner = jax.tree.map(lambda x: jnp.broadcast_to(x, (tc.num_envs, *x.shape)), one)
        # Envs keep raw uint32 keys in their state, so checkpoints hold plain arrays.
        env_keys = jax.random.key_data(jax.random.split(k_env, tc.num_envs))
        env = jax.vmap(self.env.reset)(env_keys)
        buffer = replay.init(self.rows, tc.num_envs, spec.num_agents, spec.obs_size,
                             spec.action_size)
        stats = EpisodeStats.zeros(sorted(env.metrics), tc.num_envs)
        ts = TrainState(agent, planner, env, buffer, stats, jax.random.key_data(k_run),
                        jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
        # The iteration donates its input: no two leaves may alias one device buffer.
        return jax.tree.map(lambda x: jnp.array(x, copy=True), ts)

    def phase(self, ts_env_steps: int, ts_iteration: int) -> int:
        """Which phase the next iteration runs (host-side, from the counters)."""
        if ts_iteration < self.seed_iters:
            return SEED
        if ts_iteration < self.seed_iters + self.pretrain_iters:
            return PRETRAIN
        return TRAIN

    # ------------------------------------------------------------- collection
    def _uniform_actions(self, env: Any, key: jax.Array) -> jax.Array:
        """The default seeding behaviour: uniform random commands ``(E, n, A)``."""
        shape = (env.obs.shape[0], self.spec.num_agents, self.spec.action_size)
        return jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)

    def _act(self, params: Any, planner: PlannerState, env: Any, key: jax.Array,
             seeding: jax.Array) -> tuple[jax.Array, PlannerState]:
        """Planner actions for every env (E, n, A), or the seed policy's while seeding."""
        obs = env.obs
        keys = jax.random.split(key, obs.shape[0] + 1)

        def planned(_):
            acts, new_state, _info = jax.vmap(
                lambda s, o, k: plan(self.wm, self.cfg.planner, params, s, o, k,
                                     discount=self.discount, train=True))(planner, obs, keys[1:])
            return acts, new_state

        def seed(_):
            return self.seed_policy(env, keys[0]), planner

        return jax.lax.cond(seeding, seed, planned, None)

    def _collect(self, ts: TrainState, key: jax.Array,
                 seeding: jax.Array) -> tuple[TrainState, replay.Transitions]:
        """``steps_per_iter`` vmapped env steps (``lax.scan``), returning the transitions."""
        def step(carry, k):
            env, planner, stats = carry
            actions, planner = self._act(ts.agent.params, planner, env, k, seeding)
            with jax.named_scope("env_step"):  # (profile attribution, experiments.bench)
                nxt = jax.vmap(self.env.step)(env, actions)
            end = jnp.maximum(nxt.done, nxt.truncated)
            # A new episode starts from a fresh planner (no stale warm start or caches).
            planner = reset_planner_state(planner, end > 0)
            stats = stats.add(dict(nxt.metrics, **{"return": nxt.reward}), end,
                              nxt.info["success"])
            tr = replay.Transitions(obs=env.obs, action=actions, reward=nxt.reward,
                                    terminated=nxt.done, end=end,
                                    next_obs=nxt.info["final_obs"])
            return (nxt, planner, stats), tr

        keys = jax.random.split(key, self.cfg.train.steps_per_iter)
        (env, planner, stats), chunk = jax.lax.scan(step, (ts.env, ts.planner, ts.stats), keys)
        added = self.cfg.train.num_envs * self.cfg.train.steps_per_iter
        return ts.replace(env=env, planner=planner, stats=stats,
                          env_steps=ts.env_steps + added), chunk

    # ---------------------------------------------------------------- updates
    def _updates(self, agent: AgentState, buffer: replay.ReplayBuffer,
                 key: jax.Array) -> tuple[AgentState, dict[str, jax.Array]]:
        """``num_updates`` :func:`replay_updates`, each batch split over the devices (XLA
        then averages the gradients across them)."""
        def split_over_devices(batch):
            return jax.lax.with_sharding_constraint(
                batch, sharding.tree_shardings(batch, self.mesh, 1))

        return replay_updates(self.wm, self.cfg.update, agent, buffer, key, self.num_updates,
                              self.window, constrain=split_over_devices)

    def _iteration(self, ts: TrainState, phase: jax.Array) -> tuple[TrainState, dict]:
        """One run's iteration: collect (unless pretraining), insert, update (unless seeding)."""
        key, k_collect, k_update = jax.random.split(jax.random.wrap_key_data(ts.key), 3)

        def collect(ts):
            ts, chunk = self._collect(ts, k_collect, phase == SEED)
            with jax.named_scope("replay_insert"):
                return ts.replace(buffer=replay.insert(ts.buffer, chunk))

        ts = jax.lax.cond(phase == PRETRAIN, lambda t: t, collect, ts)
        _, template = jax.eval_shape(self._updates, ts.agent, ts.buffer, k_update)
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)
        agent, metrics = jax.lax.cond(
            phase == SEED, lambda a: (a, zeros),
            lambda a: self._updates(a, ts.buffer, k_update), ts.agent)
        metrics = dict(metrics, **ts.stats.means())
        ts = ts.replace(agent=agent, key=jax.random.key_data(key), iteration=ts.iteration + 1,
                        stats=ts.stats.cleared())
        return ts, metrics

    # ------------------------------------------------------------- evaluation
    def _evaluate(self, params: Any, key: jax.Array) -> dict[str, jax.Array]:
        """Planner-mean-action episodes in fixed agent order: success rate, return, length,
        and the per-episode sum of every env metric (``eval/terms/<name>``), means over the
        ``eval_episodes`` episodes."""
        def emit(state, acts, info):
            summed = {"return": state.reward, **{f"terms/{k}": v for k, v in state.metrics.items()}}
            return {"success": state.info["success"], "summed": summed}

        def episode(k):
            return planner_episode(self.eval_env, self.wm, self.cfg.planner, params, k,
                                   length=self.spec.episode_length, discount=self.discount,
                                   emit=emit)[1]

        steps = jax.vmap(episode)(jax.random.split(key, self.cfg.train.eval_episodes))
        alive = steps["alive"]
        sums = episode_sums(steps["summed"], alive)
        out = {"eval/success": episode_success(steps["success"], alive).mean(),
               "eval/return": sums.pop("return").mean(), "eval/length": alive.sum(-1).mean()}
        return dict(out, **{f"eval/{k}": v.mean() for k, v in sorted(sums.items())})


# ---------------------------------------------------------------------- host side
def _run_dir(cfg: Config) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = os.path.join(cfg.train.log_dir, cfg.task, stamp)
    os.makedirs(path, exist_ok=True)
    return path


def config_to_json(cfg: Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


# Model fields whose default changed after runs were saved without them: such a run was
# trained with the value given here (its checkpoint's shapes, its LayerNorm's and planner's
# rounding), not today's default.
_SAVED_BEFORE = {"model": {"input_pad_multiple": 1, "layer_norm": "fast",
                           "stack_planner_networks": False, "mish": "tanh_softplus",
                           "fuse_action_rows": False}}


def config_from_json(blob: dict[str, Any]) -> Config:
    """Rebuilds a :class:`Config` saved by :func:`config_to_json` (validating it again)."""
    from seqwm_jax import config as C

    sub = {"model": C.WorldModelConfig, "update": C.UpdateConfig,
           "planner": C.PlannerConfig, "train": C.TrainConfig}
    kwargs = {k: (sub[k](**{**_SAVED_BEFORE.get(k, {}), **v}) if k in sub else v)
              for k, v in blob.items()}
    kwargs["env_options"] = tuple(kwargs.get("env_options", ()))
    return Config(**kwargs)


def _traced_part(cfg: Config) -> Config:
    """``cfg`` without the host-only schedule fields (they never reach a jitted function)."""
    return cfg.with_(**{"train.total_env_steps": 1, "train.eval_every": 1,
                        "train.checkpoint_every": 1, "train.log_dir": "",
                        "train.time_limit_s": None, "train.compile_cache": True})


def load_config(run_dir: str) -> Config:
    """The :class:`Config` saved in ``run_dir/config.json``."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise checkpoint.CheckpointError(f"{path} not found: not a run directory")
    with open(path) as f:
        return config_from_json(json.load(f))


def seed_dirs(run_dir: str, num_seeds: int) -> list[str]:
    """Where each seed's logs go: the run dir itself for one seed, ``seed<k>/`` for several."""
    if num_seeds == 1:
        return [run_dir]
    paths = [os.path.join(run_dir, f"seed{k}") for k in range(num_seeds)]
    for path in paths:
        os.makedirs(path, exist_ok=True)
    return paths


def _per_seed(metrics: dict[str, Any], num_seeds: int) -> list[dict[str, float]]:
    """(S,)-shaped metrics (fetched to the host) -> one dict of floats per seed."""
    return [{k: float(v[s]) for k, v in metrics.items()} for s in range(num_seeds)]


def _seed_mean(evals: list[dict[str, float]]) -> dict[str, float]:
    return {k: sum(e[k] for e in evals) / len(evals) for k in evals[0]}


def _open_run(cfg: Config, resume: str | None, make_env: EnvFactory | None,
              trainer: Trainer | None) -> tuple[Trainer, TrainState, str]:
    """The trainer, its state and the run directory of a new run (its ``config.json``
    written) or of one resumed from its latest checkpoint (whose traced config must match)."""
    if resume is not None:
        saved = load_config(resume)
        if _traced_part(saved) != _traced_part(cfg):
            raise ValueError(f"--resume {resume}: only the schedule options (total_env_steps, "
                             "eval_every, checkpoint_every, log_dir, time_limit_s, "
                             "compile_cache) may differ from the run's config.json")
    if trainer is None:
        trainer = Trainer(cfg, make_env)
    elif _traced_part(trainer.cfg) != _traced_part(cfg):
        raise ValueError("train: the given trainer was built for a different config")
    ts = trainer.init(jax.random.key(cfg.seed))
    run_dir = resume or _run_dir(cfg)
    if resume is not None:
        ts, _meta = checkpoint.restore(run_dir, ts)
    else:
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(config_to_json(cfg), f, indent=2)
    return trainer, ts, run_dir


def _evaluate(trainer: Trainer, ts: TrainState, seed: int, iteration: int
              ) -> list[dict[str, float]]:
    """Each seed's evaluation of its current team; the keys depend on the iteration only,
    so a resumed run evaluates as the uninterrupted one would."""
    k_eval = jax.random.fold_in(jax.random.key(seed + 1), iteration)
    return _per_seed(jax.device_get(trainer.evaluate(ts.agent.params,
                                                     trainer.seed_keys(k_eval))),
                     trainer.cfg.train.num_seeds)


def train(cfg: Config, *, resume: str | None = None, progress: bool = True,
          stop_after_iterations: int | None = None,
          make_env: EnvFactory | None = None,
          trainer: Trainer | None = None) -> dict[str, Any]:
    """Runs (or resumes) a whole training job; returns the final evaluation and the run dir.

    The returned ``eval/*`` figures are means over seeds; ``seeds`` holds each seed's.
    ``stop_after_iterations`` ends the job early after a checkpoint (tests use it to simulate
    a killed run); ``make_env(auto_reset)`` replaces ``envs_mjx.make(cfg.task)``; a prebuilt
    ``trainer`` for the same config reuses its compiled functions.
    """
    from seqwm_jax.logger import Logger

    trainer, ts, run_dir = _open_run(cfg, resume, make_env, trainer)
    tc = cfg.train
    loggers = [Logger(d, tc.total_env_steps, progress=progress and k == 0,
                      label=f"{cfg.task} seed {cfg.seed}.{k}" if tc.num_seeds > 1 else cfg.task)
               for k, d in enumerate(seed_dirs(run_dir, tc.num_seeds))]
    env_steps, it = int(ts.env_steps[0]), int(ts.iteration[0])
    next_eval = (env_steps // tc.eval_every + 1) * tc.eval_every
    next_ckpt = (env_steps // tc.checkpoint_every + 1) * tc.checkpoint_every
    evals: list[dict[str, float]] = [{} for _ in loggers]
    start, start_steps = time.time(), env_steps
    while env_steps < tc.total_env_steps:
        phase = trainer.phase(env_steps, it)
        ts, metrics = trainer.iteration(ts, jnp.int32(phase))
        # One host transfer per iteration: the metrics and both counters together.
        metrics, steps, iters = jax.device_get((metrics, ts.env_steps, ts.iteration))
        rows = _per_seed(metrics, tc.num_seeds)
        env_steps, it = int(steps[0]), int(iters[0])
        shared = {"steps_per_s": (env_steps - start_steps) / max(time.time() - start, 1e-9),
                  "phase": phase}
        done = env_steps >= tc.total_env_steps
        timed_out = tc.time_limit_s is not None and time.time() - start > tc.time_limit_s
        if env_steps >= next_eval or done or timed_out:  # a time-limited job ends evaluated
            evals = _evaluate(trainer, ts, cfg.seed, it)
            rows = [dict(r, **e) for r, e in zip(rows, evals, strict=True)]
            next_eval += tc.eval_every
        for logger, row in zip(loggers, rows, strict=True):
            logger.log(env_steps, dict(row, **shared), bar_eval=_seed_mean(evals))
        stop = timed_out or (stop_after_iterations is not None and it >= stop_after_iterations)
        if env_steps >= next_ckpt or done or stop:
            checkpoint.save(run_dir, env_steps, ts, {"env_steps": env_steps, "iteration": it})
            next_ckpt += tc.checkpoint_every
        if stop:
            break
    for logger in loggers:
        logger.close()
    return {"run_dir": run_dir, "env_steps": env_steps, "iterations": it, **_seed_mean(evals),
            "seeds": evals, "state": ts}


def use_compile_cache(path: str) -> None:
    """Turns on JAX's persistent compilation cache in ``path`` for programs that take > 2 s to
    compile (the iteration takes 60-110 s on a GPU; a repeated config then loads it)."""
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def parse_cli(argv: Sequence[str] | None = None,
              description: str = "SeqWM training") -> tuple[Config, str | None]:
    """The training CLI: ``--preset NAME`` and ``--resume RUN_DIR`` first, then every Config
    field (tyro); returns the config and the run to resume (or None). Turns the compile cache
    on where the config asks for it."""
    import argparse

    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="default")
    pre.add_argument("--resume", default=None)
    known, rest = pre.parse_known_args(argv)
    base = load_config(known.resume) if known.resume else preset(known.preset)
    cfg = tyro.cli(Config, default=base, args=rest,
                   description=f"{description} (preset {known.preset!r}; also: --preset "
                               "{default,smoke}; --resume RUN_DIR continues a run, where only "
                               "schedule options such as --train.total-env-steps may change)")
    if cfg.train.compile_cache:
        use_compile_cache(os.environ.get("JAX_COMPILATION_CACHE_DIR")
                          or os.path.join(cfg.train.log_dir, ".jax_cache"))
    return cfg, known.resume


def main(argv: Sequence[str] | None = None) -> None:
    """CLI (:func:`parse_cli`): trains, then prints the final evaluation as JSON."""
    cfg, resume = parse_cli(argv)
    result = train(cfg, resume=resume)
    result.pop("state")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
