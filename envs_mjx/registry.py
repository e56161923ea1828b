"""Task registry: name -> (module, class, fixed overrides), imported lazily.

Adding a task is one line in ``_REGISTRY``; nothing is imported (and no MuJoCo model is built)
until ``make`` is called, so ``import envs_mjx`` stays fast.
"""

from __future__ import annotations

import importlib
from typing import Any, NamedTuple


class TaskEntry(NamedTuple):
    module: str
    cls: str
    fixed: dict[str, Any]


_REGISTRY: dict[str, TaskEntry] = {
    "gate": TaskEntry("envs_mjx.gate", "Gate", {}),
    "gate5": TaskEntry("envs_mjx.gate", "Gate", {"n_agents": 5}),
    "pushbox": TaskEntry("envs_mjx.pushbox", "PushBox", {}),
    "shepherd": TaskEntry("envs_mjx.shepherd", "Shepherd", {}),
    # Dual Shadow-hand tasks (envs_mjx/hands, after Bi-DexHands).
    "hands_over": TaskEntry("envs_mjx.hands.over", "Over", {}),
    "hands_catch_abreast": TaskEntry("envs_mjx.hands.catch_abreast", "CatchAbreast", {}),
    "hands_catch_over2underarm": TaskEntry(
        "envs_mjx.hands.catch_over2underarm", "CatchOver2Underarm", {}
    ),
    "hands_bottle_cap": TaskEntry("envs_mjx.hands.bottle_cap", "BottleCap", {}),
    "hands_pen": TaskEntry("envs_mjx.hands.pen", "Pen", {}),
    "hands_scissors": TaskEntry("envs_mjx.hands.scissors", "Scissors", {}),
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
    env = cls(config)
    return AutoResetWrapper(env) if auto_reset else env
