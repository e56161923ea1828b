"""Multi-agent MuJoCo MJX environments for SeqWM-JAX (SPEC section 3).

``make(task, **overrides)`` builds a task (auto-reset by default, ``auto_reset=False`` for the
raw env); ``TASKS`` lists the names. Task modules are imported lazily by ``make``.
"""

from envs_mjx.registry import make, tasks

TASKS: tuple[str, ...] = tasks()

__all__ = ["TASKS", "make"]
