"""Which phase of the planner or the update each kernel of a traced call comes from.

``experiments.bench.planner --profile DIR --dump-hlo`` leaves, per single-team row, a
``jax.profiler`` trace and the optimised HLO of the planner (``plan.hlo.txt``);
``experiments.bench.train --profile DIR --dump-hlo`` a trace per phase (``DIR/pretrain``,
``DIR/train``) and the training iteration's HLO (``DIR/iteration.hlo.txt``). A GPU kernel is
found in that HLO by its ``hlo_op`` stat where the trace has one, else by its name (XLA names a
fusion's kernel after the instruction, ``.`` written ``_``), else by the ``XLA Ops`` event it
runs inside (cuBLAS kernels have library names); the instruction's ``op_name`` metadata then
names the ``jax.named_scope`` it was traced in: the planner's (``agent_model``,
``policy_rollouts``, ``noise``, ``mppi_iterations``, ``broadcast``) and the update's
(``initial_messages``, ``td_target``, ``model_step``, ``actor_step``, ``update_broadcast``) and
the trainer's (``env_step``, ``replay_insert``, ``replay_sample``). The table gives kernels and
kernel time per call for each phase, beside the compile-time census of the same HLO
(``experiments.bench.hlo.census``), so the phases to shorten are read off measurements.

    python -m experiments.bench.attribute ROW_DIR [ROW_DIR ...] [--calls 10]
    python -m experiments.bench.attribute --hlo plan.hlo.txt[.gz]   # HLO only: census, loops
    python -m experiments.bench.attribute --hlo iteration.hlo.txt.gz --top 30  # + costliest

``--hlo`` reads a saved optimised HLO without its trace: the census per phase and, per
``while`` loop, what one trip launches (``experiments.bench.hlo.loop_census``); ``--top N``
adds the N instructions whose kernels move the most bytes per call (every loop trip summed),
with their phase, output type and the ``op_name`` they were traced from.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import os
from collections.abc import Sequence
from typing import Any

from experiments.bench.hlo import (
    census,
    costliest_instructions,
    elementwise_ops,
    instruction_scopes,
    kernel_bytes,
    loop_census,
)

PLANNER_SCOPES = ("agent_model", "policy_rollouts", "noise", "mppi_iterations", "broadcast")
UPDATE_SCOPES = ("initial_messages", "td_target", "model_step", "actor_step",
                 "update_broadcast")
TRAINER_SCOPES = ("env_step", "replay_insert", "replay_sample")


def _stat(event: Any, key: str) -> Any:
    return next((v for k, v in getattr(event, "stats", ()) if k == key), None)


def _instruction(event: Any, known: dict[str, str], ops: list[tuple[float, float, str]]
                 ) -> str | None:
    """The HLO instruction a kernel event ran (None if it cannot be told)."""
    hlo_op = _stat(event, "hlo_op")
    if hlo_op in known:
        return hlo_op
    if event.name in known:
        return event.name
    head, _, tail = event.name.rpartition("_")
    if head and tail.isdigit() and f"{head}.{tail}" in known:
        return f"{head}.{tail}"
    for start, end, op in ops:  # the XLA Ops event the kernel starts inside
        if start <= event.start_ns < end and op in known:
            return op
    return None


def attribute_planes(planes: Any, scopes: dict[str, str], calls: int = 1) -> dict[str, dict]:
    """``{phase: {"kernels": per call, "ms": kernel time per call}}`` of the GPU planes'
    kernels, ``scopes`` mapping instruction names to phases (:func:`instruction_scopes`);
    kernels not found in it count under ``"unattributed"``, with ``"names"``."""
    out: dict[str, dict] = collections.defaultdict(lambda: {"kernels": 0.0, "ms": 0.0})
    missing: collections.Counter = collections.Counter()
    for plane in planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        ops = [(float(e.start_ns), float(e.start_ns + e.duration_ns), e.name.lstrip("%"))
               for line in plane.lines if line.name == "XLA Ops" for e in line.events]
        for line in plane.lines:
            if not line.name.startswith("Stream"):
                continue
            for event in line.events:
                inst = _instruction(event, scopes, ops)
                phase = scopes[inst] if inst is not None else "unattributed"
                if inst is None:
                    missing[event.name[:60]] += 1
                out[phase]["kernels"] += 1 / calls
                out[phase]["ms"] += event.duration_ns / 1e6 / calls
    result = dict(out)
    if missing:
        result["unattributed"]["names"] = dict(missing.most_common(10))
    return result


def attribute_dir(directory: str, calls: int,
                  phases: Sequence[str] = PLANNER_SCOPES + UPDATE_SCOPES + TRAINER_SCOPES
                  ) -> dict:
    """:func:`attribute_planes` of the trace under ``directory`` with the ``*.hlo.txt`` in it
    (or in its parent), and the HLO's census (instructions per call) per phase."""
    import jax

    from experiments.bench.trace import latest_trace

    found = (glob.glob(os.path.join(directory, "*.hlo.txt"))
             or glob.glob(os.path.join(directory, os.pardir, "*.hlo.txt")))
    if not found:
        raise FileNotFoundError(f"no *.hlo.txt in {directory} or its parent (--dump-hlo)")
    with open(found[0]) as f:
        hlo = f.read()
    planes = jax.profiler.ProfileData.from_file(latest_trace(directory)).planes
    return {"kernels": attribute_planes(planes, instruction_scopes(hlo, phases), calls),
            "census": census(hlo, phases)}


def print_hlo(path: str, phases: Sequence[str] = PLANNER_SCOPES + UPDATE_SCOPES
              + TRAINER_SCOPES, top: int = 0) -> None:
    """The census per phase, the bytes its kernels move per call (by phase and kernel kind),
    the loops of a saved HLO text (gzipped or not) and its ``top`` costliest instructions."""
    with (gzip.open if path.endswith(".gz") else open)(path, "rt") as f:
        hlo = f.read()
    print(census(hlo, phases))
    print({k: f"{v / 1e6:.1f} MB" for k, v in sorted(kernel_bytes(hlo, phases).items())})
    print({k: f"{v / 1e9:.1f} G elements" for k, v in sorted(elementwise_ops(hlo).items())
           if "/" not in k})
    for loop in loop_census(hlo):
        print(f"loop {loop['body']}: {loop['trips']} trips x {loop['per_trip']} launches "
              f"{loop['kinds']}")
    for row in costliest_instructions(hlo, top, phases):
        print(f"{row['bytes'] / 1e6:10.1f} MB {row['scope']:>16} {row['name'][:40]:40} "
              f"{row['type'][:60]:60} {row['op_name'][-60:]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="*", help="trace directories of a --profile --dump-hlo run")
    parser.add_argument("--calls", type=int, default=10,
                        help="calls per trace (the planner bench traces 10, the trainer "
                             "bench --repeats)")
    parser.add_argument("--hlo", help="a saved optimised HLO text, without its trace: the "
                                      "census, bytes and loops")
    parser.add_argument("--top", type=int, default=0,
                        help="with --hlo, also list the N instructions that move the most bytes")
    args = parser.parse_args()
    if args.top < 0:
        parser.error("--top must be >= 0")
    if args.hlo:
        print_hlo(args.hlo, top=args.top)
    for directory in args.dirs:
        found = attribute_dir(directory, args.calls)
        print(f"\n{os.path.basename(directory.rstrip('/'))}")
        print(f"{'phase':>16} {'kernels':>8} {'ms':>7} {'HLO census':>10}")
        phases = sorted(set(found["kernels"]) | set(found["census"]) - {"total"},
                        key=lambda p: -found["kernels"].get(p, {}).get("ms", 0.0))
        for phase in phases:
            k = found["kernels"].get(phase, {"kernels": 0.0, "ms": 0.0})
            print(f"{phase:>16} {k['kernels']:8.1f} {k['ms']:7.3f} "
                  f"{found['census'].get(phase, 0):10d}")
        if "names" in found["kernels"].get("unattributed", {}):
            print("  unattributed:", found["kernels"]["unattributed"]["names"])


if __name__ == "__main__":
    main()
