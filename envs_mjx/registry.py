"""Task registry: name -> (module, class, fixed overrides), imported lazily.

Adding a task is one line in ``_REGISTRY``; nothing is imported (and no MuJoCo model is built)
until ``make`` is called, so ``import envs_mjx`` stays fast.
"""

from __future__ import annotations

import importlib
import os
import warnings
from typing import Any, NamedTuple

SERIAL_CPU_SCHEDULER = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
"""XLA:CPU's concurrency-optimised scheduler off. With it on, two of MJX's batched LAPACK
calls can run at once (gdb caught the hands' mass-matrix Cholesky factorisations; without
MuJoCo two triangular solves hang the same way, ``experiments/cpu_scheduler_hang.py``); each
splits its batch over the same intra-op thread pool and waits for its parts, so on a 2-core
box both threads wait on each other and a hand task stepped 32 or more envs at a time hung
every time (jax 0.10.2). Off, the same step ran (874 env steps/s at 32 envs, 1,104 at 64, 2
cores), but every CPU program of the process loses its concurrency (Gate's env step at 64
envs −26%, 5,820 → 4,320 env steps/s), so only the tasks that need it set it
(docs/DECISIONS.md, "The hands' CPU hang")."""


class TaskEntry(NamedTuple):
    module: str
    cls: str
    fixed: dict[str, Any]
    cpu_xla_flags: tuple[str, ...] = ()
    """``XLA_FLAGS`` the task needs on a CPU (:func:`use_task_xla_flags`)."""


_REGISTRY: dict[str, TaskEntry] = {
    "gate": TaskEntry("envs_mjx.gate", "Gate", {}),
    "gate5": TaskEntry("envs_mjx.gate", "Gate", {"n_agents": 5}),
    "pushbox": TaskEntry("envs_mjx.pushbox", "PushBox", {}),
    "shepherd": TaskEntry("envs_mjx.shepherd", "Shepherd", {}),
    # Dual Shadow-hand tasks (envs_mjx/hands, after Bi-DexHands).
    **{f"hands_{name}": TaskEntry(f"envs_mjx.hands.{name}", cls, {}, (SERIAL_CPU_SCHEDULER,))
       for name, cls in (("over", "Over"), ("catch_abreast", "CatchAbreast"),
                         ("catch_over2underarm", "CatchOver2Underarm"),
                         ("bottle_cap", "BottleCap"), ("pen", "Pen"), ("scissors", "Scissors"))},
}


def tasks() -> tuple[str, ...]:
    """Registered task names, in registration order."""
    return tuple(_REGISTRY)


def env_class(task: str) -> type:
    """The environment class of ``task`` (imports its module)."""
    entry = _entry(task)
    return getattr(importlib.import_module(entry.module), entry.cls)


def _entry(task: str) -> TaskEntry:
    if task not in _REGISTRY:
        raise ValueError(f"unknown task {task!r}; valid tasks: {list(_REGISTRY)}")
    return _REGISTRY[task]


def _backend_started() -> bool:
    from jax._src import xla_bridge  # no public API says whether XLA_FLAGS was read yet

    return xla_bridge.backends_are_initialized()


def use_task_xla_flags(task: str) -> None:
    """Adds ``task``'s CPU flags (``TaskEntry.cpu_xla_flags``) to ``XLA_FLAGS``, which XLA
    reads once, when JAX's backend starts; a flag the user set already keeps the user's value.
    Called by :func:`make`; call it yourself before anything starts JAX if your program
    touches JAX before building the env. Too late, it warns (and changes nothing)."""
    current = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in _entry(task).cpu_xla_flags if f.split("=")[0] not in current]
    if not missing:
        return
    if _backend_started():
        import jax

        if jax.default_backend() != "cpu":  # the hang is XLA:CPU's; GPUs use cuSOLVER
            return
        warnings.warn(f"{task}: JAX started before envs_mjx could set {' '.join(missing)}; on a "
                      f"CPU, batches of 32 or more envs may hang (set XLA_FLAGS before JAX "
                      f"starts, see envs_mjx.registry.SERIAL_CPU_SCHEDULER)", stacklevel=3)
        return
    os.environ["XLA_FLAGS"] = " ".join([current, *missing]).strip()


def make(task: str, auto_reset: bool = True, **overrides: Any):
    """Builds ``task`` with config ``overrides``; wrapped in auto-reset unless ``auto_reset``
    is False. Unknown tasks or options raise ``ValueError`` naming the valid choices."""
    from envs_mjx.base import AutoResetWrapper, validate_config

    entry = _entry(task)
    cls = env_class(task)
    validate_config(cls.config_cls, overrides)
    for name, value in entry.fixed.items():
        if name in overrides and overrides[name] != value:
            raise ValueError(
                f"task {task!r} fixes {name}={value!r}; got {name}={overrides[name]!r}"
                f" (use the base task to change it)"
            )
    config = cls.config_cls(**{**entry.fixed, **overrides})
    use_task_xla_flags(task)  # before the env's arrays start JAX
    env = cls(config)
    return AutoResetWrapper(env) if auto_reset else env
