"""Matmul FLOPs of a compiled XLA program, counting every loop trip.

XLA's ``cost_analysis()`` counts a ``while`` body once whatever its trip count (a 10-trip
``fori_loop`` of one matmul reports one matmul's FLOPs), so for the update, whose agents and
horizon are ``lax.scan`` loops, it reports less than half of what runs. This walks the
optimised HLO text instead: each ``dot`` contributes ``2 · prod(output) · prod(contracted)``
times the product of the known trip counts of the loops around it; fusions are entered, and
of a ``conditional`` only the costliest branch counts (one runs). ``by_width`` splits the
total by the operand widths it names (e.g. the unaligned 1,547-wide input). Read the CPU
backend's text: a GPU compile turns most dots into cuBLAS custom calls, which carry no dot.

    compiled = jax.jit(f).lower(*args).compile()
    matmul_flops(compiled.as_text(), by_width={"1547 wide": 1547})
"""

from __future__ import annotations

import collections
import math
import re

_SHAPE = re.compile(r"^%?([\w.\-]+) = \w+\[([\d,]*)\]")
_DOT = re.compile(r"= \w+\[([\d,]*)\]\S* dot\(%([\w.\-]+), %([\w.\-]+)\)")


def _computations(hlo_text: str) -> tuple[dict[str, list[str]], str]:
    """Instruction lines per computation name, and the entry computation's name."""
    comps: dict[str, list[str]] = {}
    name, entry = None, None
    for line in hlo_text.splitlines():
        if line and not line.startswith(" ") and line.rstrip().endswith("{"):
            head = line.split()
            name = (head[1] if head[0] == "ENTRY" else head[0]).lstrip("%")
            comps[name] = []
            entry = name if head[0] == "ENTRY" else entry
        elif name is not None and line.startswith("  ") and " = " in line:
            comps[name].append(line.strip().removeprefix("ROOT "))
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return comps, entry


def _dims(text: str) -> list[int]:
    return [int(d) for d in text.split(",") if d]


def _walk(comps: dict[str, list[str]], name: str, trips: int, widths: dict[str, int],
          total: collections.Counter, pick=max) -> None:
    lines = comps[name]
    shapes = {m.group(1): _dims(m.group(2)) for m in map(_SHAPE.match, lines) if m}
    for line in lines:
        if " while(" in line:
            trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
            body = re.search(r"body=%?([\w.\-]+)", line).group(1)
            _walk(comps, body, trips * (int(trip.group(1)) if trip else 1), widths, total, pick)
        elif " conditional(" in line:
            branches = re.search(r"branch_computations=\{([^}]*)\}", line).group(1)
            costs = []
            for branch in branches.split(","):
                costs.append(collections.Counter())
                _walk(comps, branch.strip().lstrip("%"), trips, widths, costs[-1], pick)
            total.update(pick(costs, key=lambda c: c["total"]))
        elif " fusion(" in line or " call(" in line:
            callee = re.search(r"(?:calls|to_apply)=%?([\w.\-]+)", line).group(1)
            _walk(comps, callee, trips, widths, total, pick)
        elif (dot := _DOT.search(line)) is not None:
            out, lhs, rhs = _dims(dot.group(1)), shapes[dot.group(2)], shapes[dot.group(3)]
            contracted = _dims(re.search(r"lhs_contracting_dims=\{([\d,]*)\}", line).group(1))
            flops = 2 * math.prod(out) * math.prod(lhs[i] for i in contracted) * trips
            total["total"] += flops
            for label, width in widths.items():
                if width in {*lhs, *rhs, *out}:
                    total[label] += flops


def matmul_flops(hlo_text: str, by_width: dict[str, int] | None = None) -> dict[str, float]:
    """``{"total": FLOPs, label: FLOPs of the dots with an operand dimension of that width,
    "total_cheapest_branches": FLOPs}`` of the optimised HLO text of one compiled program
    (``compiled.as_text()``). ``total`` takes every conditional's costliest branch,
    ``total_cheapest_branches`` its cheapest: a branch taken on some loop trips only (the
    update's broadcast, skipped for the last agent) lies between the two."""
    comps, entry = _computations(hlo_text)
    widths = dict(by_width or {})
    total: collections.Counter = collections.Counter()
    cheapest: collections.Counter = collections.Counter()
    _walk(comps, entry, 1, widths, total)
    _walk(comps, entry, 1, widths, cheapest, min)
    return {"total": float(total["total"]), **{label: float(total[label]) for label in widths},
            "total_cheapest_branches": float(cheapest["total"])}
