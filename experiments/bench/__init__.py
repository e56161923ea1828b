"""Benchmarks: each script prints a table and writes JSON (SPEC section 5)."""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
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


REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def code_digest(paths: tuple[str, ...] = CODE_PATHS, root: str = REPO_ROOT) -> str:
    """The first 12 hex digits of a SHA-256 over the ``*.py`` files under ``paths`` (each
    file's path relative to ``root``, then its bytes, in sorted order).

    It names the code itself, where :func:`commit` names what git says: on a warm device
    machine a record once read an older commit than the tree it ran (thirty-fourth session;
    most likely that machine's ``.git`` from its first call). ``git checkout C && python -c
    'from experiments.bench import code_digest; print(code_digest())'`` gives a commit's
    digest to match."""
    digest = hashlib.sha256()
    files = sorted(os.path.relpath(os.path.join(d, f), root)
                   for p in paths for d, _, names in os.walk(os.path.join(root, p))
                   for f in names if f.endswith(".py"))
    for rel in files:
        with open(os.path.join(root, rel), "rb") as fh:
            digest.update(rel.replace(os.sep, "/").encode() + b"\0" + fh.read() + b"\0")
    return digest.hexdigest()[:12]


def provenance() -> dict:
    """Where and with what a record was measured: the device, backend, jax, UTC date, commit,
    the code's digest (:func:`code_digest`) and ``XLA_FLAGS`` (variants such as command
    buffers differ only there)."""
    import jax

    return {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
            "jax": jax.__version__,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "commit": commit(), "code_digest": code_digest(),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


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


def measured_bandwidth(num_floats: int) -> float:
    """The device's copy bandwidth, bytes/s: ``x + 1`` reads and writes ``num_floats``
    float32s (median of 5 after a warm-up), the unit of a memory floor and of
    ``experiments.bench.hlo.kernel_bytes``'s time (both count bytes read plus written)."""
    import jax
    import jax.numpy as jnp

    x = jnp.zeros((num_floats,), jnp.float32)
    f = jax.jit(lambda a: a + 1.0)
    ms, _ = median_ms(lambda _: f(x), None, reps=5)
    return 2 * 4 * num_floats / (ms * 1e-3)


@functools.cache
def copy_bandwidth() -> float:
    """:func:`measured_bandwidth` at the size the benchmarks use: 1 GiB on an accelerator,
    where smaller copies do not reach the ceiling (H100: 0.77, 1.76 and 2.50 TB/s at 64 MiB,
    256 MiB and 1 GiB), 16 MiB on a CPU. Measured once per process (every trainer variant's
    bytes share it)."""
    import jax

    return measured_bandwidth(2**22 if jax.default_backend() == "cpu" else 2**28)
