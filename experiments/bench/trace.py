"""What the GPU did during a traced call: kernels, busy time and the gaps between them.

``summarise`` reads a ``jax.profiler`` trace (``*.xplane.pb``, through
``jax.profiler.ProfileData``) and reports, for the device planes (``/device:GPU:k``), the
kernels on their stream lines: how many ran, their summed time, the time the card was busy
(union of kernel intervals), the span from the first kernel's start to the last one's end,
and the kernels that took the most time. ``busy / span`` well below 1 with many short
kernels means a launch-bound program (docs/PERFORMANCE.md): fewer, larger kernels help,
faster arithmetic does not.

    with jax.profiler.trace(DIR):
        ...                                 # the calls to look at
    print(summarise(latest_trace(DIR), calls=3))

or, for a function that maps a carry to the next one, ``trace_calls(step, carry, 3, DIR)``.
"""

from __future__ import annotations

import collections
import glob
import json
import os
from collections.abc import Callable
from typing import Any

import jax


def latest_trace(directory: str) -> str:
    """The newest ``*.xplane.pb`` under ``directory``."""
    paths = glob.glob(os.path.join(directory, "**", "*.xplane.pb"), recursive=True)
    if not paths:
        raise FileNotFoundError(f"no *.xplane.pb under {directory}")
    return max(paths, key=os.path.getmtime)


def _kernel_events(planes: Any) -> list[tuple[str, float, float]]:
    """(name, start ns, duration ns) of every kernel on a GPU stream line."""
    events = []
    for plane in planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            if line.name.startswith("Stream"):
                events += [(e.name, float(e.start_ns), float(e.duration_ns))
                           for e in line.events]
    return events


def _busy_ns(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of ``(start, end)`` intervals."""
    busy, end = 0.0, -float("inf")
    for s, e in sorted(intervals):
        if e > end:
            busy += e - max(s, end)
            end = e
    return busy


def summarise_planes(planes: Any, calls: int = 1, top: int = 15) -> dict:
    """Kernel statistics of a trace's planes (objects with ``name``, ``lines``; lines with
    ``name``, ``events``; events with ``name``, ``start_ns``, ``duration_ns``), per traced call
    where the trace holds ``calls`` identical calls."""
    events = _kernel_events(planes)
    if not events:
        return {"kernels": 0}
    intervals = [(s, s + d) for _, s, d in events]
    span = max(e for _, e in intervals) - min(s for s, _ in intervals)
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for name, _, d in events:
        by_name[name][0] += 1
        by_name[name][1] += d
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    kernel_ns = sum(d for _, _, d in events)
    return {
        "calls": calls,
        "kernels_per_call": len(events) / calls,
        "kernel_ms_per_call": kernel_ns / calls / 1e6,
        "busy_ms_per_call": _busy_ns(intervals) / calls / 1e6,
        "span_ms_per_call": span / calls / 1e6,
        "mean_kernel_us": kernel_ns / len(events) / 1e3,
        "gemm_share": sum(d for n, _, d in events if "gemm" in n.lower()) / kernel_ns,
        "top": [{"name": n[:120], "count_per_call": c / calls, "ms_per_call": t / calls / 1e6}
                for n, (c, t) in ranked],
    }


def summarise(path: str, calls: int = 1, top: int = 15) -> dict:
    """:func:`summarise_planes` of the trace file ``path``."""
    return summarise_planes(jax.profiler.ProfileData.from_file(path).planes, calls, top)


def trace_calls(step: Callable[[Any], Any], carry: Any, calls: int, directory: str,
                top: int = 15) -> tuple[Any, dict]:
    """Runs ``carry = step(carry)`` ``calls`` times under the profiler, each call waited on
    (so the trace holds whole calls, not overlapped dispatch), and returns the last carry and
    :func:`summarise` per call. Warm ``step`` up first: a compile inside the trace is counted."""
    with jax.profiler.trace(directory):
        for _ in range(calls):
            carry = jax.block_until_ready(step(carry))
    return carry, summarise(latest_trace(directory), calls=calls, top=top)


def describe(summary: dict, label: str = "") -> list[str]:
    """Printable lines of a :func:`summarise` row: its figures (without the kernel list), then
    its ``phases`` where ``experiments.bench.attribute`` added them (kernels and ms per call)."""
    brief = {k: v for k, v in summary.items() if k not in ("top", "phases")}
    lines = [f"  profile{' ' + label if label else ''}: {json.dumps(brief)}"]
    lines += [f"    {phase:>16}: {v['kernels']:9.1f} kernels, {v['ms']:8.3f} ms per call"
              for phase, v in summary.get("phases", {}).items()]
    return lines
