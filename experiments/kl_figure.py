"""The planner's time per step, as in the paper's App. C.2 figure: against the horizon H and
the MPPI iterations K (left), and the KL early stop's time saved and return lost (right).

Reads ``experiments.planner_sweep`` records (JSON) of trained teams and, for every KL
threshold eta evaluated there, sets its time per control step and return against the same
team planning without the early stop:

* rows of the ``kl`` section compare with that section's ``kl_threshold = None`` row;
* rows of the ``variants`` section (``iterations=6,kl_threshold=2``) compare with the variant
  of the same fields without ``kl_threshold`` (``iterations=6``).

Prints one markdown table per record and draws one PNG: time per control step (left) and
return (right), both relative to no early stop, against eta, one line per record, with the
paper's BottleCap point (eta = 0.5: 57.3% of the time saved for 5.9% of the performance).
With ``--bench``, an ``experiments.bench.planner`` record with a ``horizon_iterations``
section (``--horizons 1 3 5 --iterations 2 4 6``) adds the left panel: one team's latency
against H, one line per K.

    python -m experiments.kl_figure SWEEP.json [SWEEP.json ...] --out docs/figures/kl.png
        [--labels LABEL ...] [--bench BENCH.json]
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence

from seqwm_jax.logger import save_figure

PAPER_ETA, PAPER_TIME_SAVED, PAPER_RETURN_LOST = 0.5, 0.573, 0.059  # App. C.2, BottleCap


def _base_variant(text: str) -> str:
    """``iterations=6,kl_threshold=2`` -> ``iterations=6``: the variant without the stop."""
    return ",".join(p for p in text.split(",") if not p.startswith("kl_threshold="))


def early_stop_rows(record: dict) -> list[dict]:
    """Every KL-threshold row of a sweep record with its no-early-stop reference.

    Returns rows sorted by eta: ``eta``, ``iterations`` (MPPI iterations used per agent and
    control step), ``ms`` (per control step), ``return``, ``success``, and ``time_saved`` =
    1 - ms / ms_ref and ``return_change`` = (return - return_ref) / |return_ref|.
    """
    pairs = []
    kl = record.get("kl", [])
    ref = next((r for r in kl if r.get("kl_threshold") is None), None)
    pairs += [(r, ref) for r in kl if r.get("kl_threshold") is not None and ref]
    variants = {r["variant"]: r for r in record.get("variants", [])}
    for text, row in variants.items():
        if row.get("kl_threshold") is not None and _base_variant(text) in variants:
            pairs.append((row, variants[_base_variant(text)]))
    rows = [{"eta": float(r["kl_threshold"]), "iterations": r["iterations_per_agent_step"],
             "ms": r["ms_per_control_step"], "return": r["return"], "success": r["success"],
             "time_saved": 1.0 - r["ms_per_control_step"] / b["ms_per_control_step"],
             "return_change": (r["return"] - b["return"]) / abs(b["return"])}
            for r, b in pairs]
    return sorted(rows, key=lambda r: r["eta"])


def latency_by_iterations(bench: dict) -> dict[int, list[tuple[int, float]]]:
    """A planner benchmark's ``horizon_iterations`` rows as {K: [(H, ms), ...] sorted by H}."""
    lines: dict[int, list[tuple[int, float]]] = {}
    for row in bench.get("horizon_iterations", []):
        lines.setdefault(row["iterations"], []).append((row["horizon"], row["ms"]))
    return {k: sorted(v) for k, v in sorted(lines.items())}


def markdown(rows: list[dict]) -> str:
    """The rows as the table docs/PERFORMANCE.md quotes."""
    lines = ["| eta | iterations used | ms per control step | time saved | return | "
             "return change | success |", "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r['eta']:g} | {r['iterations']:.2f} | {r['ms']:.2f} | "
              f"{100 * r['time_saved']:+.1f}% | {r['return']:.1f} | "
              f"{100 * r['return_change']:+.1f}% | {r['success']:.2f} |" for r in rows]
    return "\n".join(lines)


def figure(curves: dict[str, list[dict]], out: str, bench: dict | None = None) -> None:
    """Time saved and return change against eta, one line per labelled record; with
    ``bench``, a first panel of latency against H per K."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 3 if bench else 2
    fig, axes = plt.subplots(1, panels, figsize=(4.5 * panels, 4.2))
    left, right = axes[-2:]
    if bench:
        for k, points in latency_by_iterations(bench).items():
            axes[0].plot(*zip(*points, strict=True), marker="o", label=f"K = {k}")
        axes[0].set_xlabel("horizon H")
        size = bench["horizon_iterations"][0]["size"]
        axes[0].set_ylabel(f"ms per planning step, 1 team\n({size} sizes, {bench['device']})")
        axes[0].xaxis.get_major_locator().set_params(integer=True)
        axes[0].set_ylim(bottom=0)
        axes[0].grid(alpha=0.3)
        axes[0].legend(fontsize=8)
    for label, rows in curves.items():
        etas = [r["eta"] for r in rows]
        left.plot(etas, [100 * r["time_saved"] for r in rows], marker="o", label=label)
        right.plot(etas, [100 * r["return_change"] for r in rows], marker="o", label=label)
    left.plot([PAPER_ETA], [100 * PAPER_TIME_SAVED], "k*", ms=10, label="paper, BottleCap")
    right.plot([PAPER_ETA], [-100 * PAPER_RETURN_LOST], "k*", ms=10, label="paper, BottleCap")
    for ax, ylabel in ((left, "time saved per control step (%)"),
                       (right, "return change (%)")):
        ax.set_xscale("symlog", linthresh=0.1)  # eta = 0 (stop on no change) stays on it
        ax.set_xlabel("KL threshold η")
        ax.set_ylabel(ylabel)
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.grid(alpha=0.3)
    left.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.3))
    fig.suptitle(("Latency against H and K (left); " if bench else "")
                 + "the KL early stop against planning without it (same team, same episodes)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    save_figure(fig, out, dpi=100, bbox_inches="tight")  # the legend sits below the axes
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweeps", nargs="+", help="experiments.planner_sweep JSON records")
    parser.add_argument("--labels", nargs="*", default=[],
                        help="one legend label per record (default: task, device, K)")
    parser.add_argument("--out", required=True, help="PNG path")
    parser.add_argument("--bench", help="experiments.bench.planner JSON with a "
                                        "horizon_iterations section: the left panel")
    args = parser.parse_args(argv)
    if args.labels and len(args.labels) != len(args.sweeps):
        raise ValueError(f"--labels: {len(args.labels)} labels for {len(args.sweeps)} sweeps")
    curves = {}
    for k, path in enumerate(args.sweeps):
        with open(path) as f:
            record = json.load(f)
        rows = early_stop_rows(record)
        if not rows:
            raise ValueError(f"{path}: no KL-threshold row with a no-early-stop reference")
        label = (args.labels[k] if args.labels else
                 f"{record['task']}, {record['device']}, {record['env_steps']} steps")
        print(f"{label} ({path}, {record['episodes']} episodes)\n\n{markdown(rows)}\n")
        curves[label] = rows
    bench = None
    if args.bench:
        with open(args.bench) as f:
            bench = json.load(f)
        if not latency_by_iterations(bench):
            raise ValueError(f"--bench {args.bench}: no horizon_iterations rows")
    figure(curves, args.out, bench)


if __name__ == "__main__":
    main()
