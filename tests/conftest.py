"""Shared pytest fixtures."""

from __future__ import annotations

import os

import pytest

# XLA:CPU's older loop emitters instead of its fusion emitters: every compile of the suite
# (most of its 10 minutes on 2 cores) is ~20-30% shorter, run time unchanged
# (docs/DECISIONS.md, "CPU test cost"). Set before any test imports jax; appended, so a
# user's own XLA_FLAGS still apply.
CPU_TEST_FLAGS = "--xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {CPU_TEST_FLAGS}".strip()

# XLA:CPU backend optimisation off: MJX steps compile ~2x faster (14 s -> 7 s on 2 cores) and
# run ~3x slower, the right trade for tests that run a few hundred steps.
from seqwm_jax.agent import UNOPTIMISED_COMPILE as FAST_COMPILE  # noqa: E402  (after XLA_FLAGS)


@pytest.fixture(scope="session")
def fast_jit():
    """``fast_jit(fn)``: ``jax.jit`` with :data:`FAST_COMPILE` options."""
    import jax

    def jit(fn):
        return jax.jit(fn, compiler_options=FAST_COMPILE)

    return jit


@pytest.fixture(scope="session")
def jitted_env(fast_jit):
    """``jitted_env(task, **overrides)`` -> ``(env, jit(reset), jit(step))``, built once per
    (task, overrides) in the session: MJX steps take 10-40 s to compile on 2 CPU cores."""
    import envs_mjx

    cache: dict = {}

    def get(task: str, **overrides):
        key = (task, tuple(sorted(overrides.items())))
        if key not in cache:
            env = envs_mjx.make(task, **overrides)
            cache[key] = (env, fast_jit(env.reset), fast_jit(env.step))
        return cache[key]

    return get
