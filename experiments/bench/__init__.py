"""Benchmarks: each script prints a table and writes JSON (SPEC section 5)."""

from __future__ import annotations

import dataclasses
import datetime
import os
import statistics
import subprocess
import time
from typing import Any

CODE_PATHS = ("seqwm_jax", "envs_mjx", "experiments/bench")
"""What a benchmark's figures depend on: a change there marks the commit ``+dirty``."""


def commit(paths: tuple[str, ...] = CODE_PATHS) -> str:
    """HEAD's short hash, with ``+dirty`` when ``paths`` differ from it; ``unknown`` outside
    a git checkout (a device machine may get the tree without its history)."""
    def git(*args: str) -> str:
        return subprocess.check_output(["git", *args], text=True,
                                       stderr=subprocess.DEVNULL).strip()
    try:
        dirty = git("status", "--porcelain", "--", *paths)
        return git("rev-parse", "--short", "HEAD") + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def provenance() -> dict:
    """Where and with what a record was measured: the device, backend, jax, UTC date, commit
    and ``XLA_FLAGS`` (variants such as command buffers differ only there)."""
    import jax

    return {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
            "jax": jax.__version__,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "commit": commit(), "xla_flags": os.environ.get("XLA_FLAGS", "")}


ModelVariant = tuple[tuple[str, Any], ...]
"""WorldModelConfig overrides as hashable ``(name, value)`` pairs; ``()`` is the default."""


def model_variant(text: str) -> ModelVariant:
    """``'NAME=VALUE[,NAME=VALUE...]'`` of ``WorldModelConfig`` fields (``''``: the defaults),
    values as Python literals or bare strings, e.g. ``input_pad_multiple=1,layer_norm=two_pass``.
    An unknown name raises ``ValueError`` naming it (``argparse`` reports it as such)."""
    from seqwm_jax.config import WorldModelConfig, parse_assignments

    pairs = parse_assignments([item for item in text.split(",") if item], "--models")
    fields = {f.name for f in dataclasses.fields(WorldModelConfig)}
    for name in pairs:
        if name not in fields:
            raise ValueError(f"--models: {name!r} is not a WorldModelConfig field "
                             f"({', '.join(sorted(fields))})")
    return tuple(pairs.items())


def model_overrides(variant: ModelVariant) -> dict[str, Any]:
    """The variant as ``Config.with_`` overrides (``model.<name>``)."""
    return {f"model.{k}": v for k, v in variant}


def variant_label(variant: ModelVariant) -> str:
    """The variant as written on the command line (``'default'`` for no overrides)."""
    return ",".join(f"{k}={v}" for k, v in variant) or "default"


def median_ms(fn, carry, reps: int, warmup: int = 1) -> tuple[float, Any]:
    """Median wall time (ms) of ``carry = fn(carry)`` over ``reps`` calls after ``warmup``
    (the first compiles), each waited on; and the last carry."""
    import jax  # as in provenance: importing the package (hlo, xla_flags) needs no jax

    for _ in range(warmup):
        carry = jax.block_until_ready(fn(carry))
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        carry = jax.block_until_ready(fn(carry))
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), carry
