"""Multi-agent MuJoCo MJX environments for SeqWM-JAX (SPEC section 3).

``make(task, **overrides)`` builds a task (auto-reset by default, ``auto_reset=False`` for the
raw env); ``TASKS`` lists the names; ``use_task_xla_flags(task)`` sets the XLA flags a task
needs on a CPU before JAX starts (``make`` calls it). Task modules are imported lazily by
``make``.
"""

from envs_mjx.registry import make, tasks, use_task_xla_flags

TASKS: tuple[str, ...] = tasks()

__all__ = ["TASKS", "make", "use_task_xla_flags"]
