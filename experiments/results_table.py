"""Regenerates the learning-result table and figures from the committed CSVs.

A setting lives in ``experiments/results/<setting>/`` with the trainer's ``config.json`` and
one ``seed<k>/eval.csv`` per seed (a ``--train.num-seeds`` run writes exactly this layout). The
table gives the final success and return (mean and a 95% normal interval over seeds) and the
first evaluation at which the seeds' mean success reached 0.9; the figures show success and
return vs env steps and vs wall-clock, mean over seeds with the 95% band (clipped to [0, 1] for
success). A second table compares settings on their training episodes (``metrics.csv``: the
planner's sampled actions) finished by a common env step, which also covers runs that stopped
before an evaluation (committed compressed, ``metrics.csv.xz``, where they are large; the
plain, ``.xz`` and older ``.gz`` forms are read). A third gives each seed's training-episode
success over the last third of its run and counts the seeds that stay below 0.5 there (stuck
seeds). ``--terms SETTING`` prints, per seed of one setting and per third of its run, the
training episodes' reward terms and counters
(``episode_terms/*``, logged since ``bacb026``): how each seed's return was made. ``--arms
LABEL=SETTING[,SETTING...] ...`` prints arms of a comparison (seeds of several settings pooled)
at equal env steps ``--at``: mean eval success and the seeds below 0.5; with ``--compare NAME``
it also draws the arms' curves on one figure, ``FIGURES/NAME.png``.

    python -m experiments.results_table [--results experiments/results] [--figures docs/figures]
        [--train-steps 19200] [--terms SETTING] [--arms LABEL=SETTING,... ...] [--at STEP ...]
        [--compare NAME]
"""

from __future__ import annotations

import argparse
import glob
import math
import os
from collections import defaultdict

import numpy as np

from seqwm_jax.logger import read_csv, save_figure

Runs = list[list[dict[str, float]]]  # per seed, its evaluation rows


def load_groups(results: str, csv_name: str = "eval.csv") -> dict[str, Runs]:
    """Every setting's per-seed rows of ``csv_name``, read from ``csv_name`` or, where only
    that exists, its compressed ``csv_name.xz`` or ``.gz`` (how the large ``metrics.csv``
    files are committed)."""
    groups: dict[str, Runs] = defaultdict(list)
    for seed_dir in sorted(glob.glob(os.path.join(results, "*", "seed*"))):
        path = os.path.join(seed_dir, csv_name)
        found = [p for p in (path, path + ".xz", path + ".gz") if os.path.exists(p)]
        if found:
            groups[os.path.basename(os.path.dirname(seed_dir))].append(read_csv(found[0]))
    return dict(groups)


def mean_ci(values: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and the half-width of its 95% normal interval (NaN for one seed) along ``axis``."""
    n = values.shape[axis]
    mean = values.mean(axis)
    if n < 2:
        return mean, np.full_like(mean, np.nan)
    return mean, 1.96 * values.std(axis, ddof=1) / math.sqrt(n)


def _aligned(runs: Runs, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, time_s, values (seeds, evals)) over the evaluations every seed has."""
    n = min(len(r) for r in runs)
    steps = np.array([row["env_steps"] for row in runs[0][:n]])
    times = np.mean([[row["time_s"] for row in r[:n]] for r in runs], axis=0)
    return steps, times, np.array([[row[key] for row in r[:n]] for r in runs])


def table(groups: dict[str, Runs]) -> str:
    lines = ["| setting | seeds | env steps | wall-clock | success | return | "
             "first eval with mean success ≥ 0.9 |", "| --- | --- | --- | --- | --- | --- | --- |"]
    fmt = lambda m, c: f"{m:.2f}" + ("" if math.isnan(c) else f" ± {c:.2f}")  # noqa: E731
    for name, runs in groups.items():
        steps, times, success = _aligned(runs, "eval/success")
        _, _, ret = _aligned(runs, "eval/return")
        s, s_ci = mean_ci(success[:, -1])
        g, g_ci = mean_ci(ret[:, -1])
        hit = np.flatnonzero(success.mean(0) >= 0.9)
        first = f"{steps[hit[0]]:,.0f} steps, {times[hit[0]]:.0f} s" if hit.size else "not reached"
        lines.append(f"| {name} | {len(runs)} | {steps[-1]:,.0f} | {times[-1]:.0f} s | "
                     f"{fmt(s, s_ci)} | {fmt(g, g_ci)} | {first} |")
    return "\n".join(lines)


def window_means(rows: list[dict[str, float]], lo: float, hi: float) -> dict[str, float]:
    """Episode-weighted means of the ``episode_*`` columns over training episodes finished in
    ``(lo, hi]`` env steps, and their count ``episodes``."""
    rows = [r for r in rows if lo < r["env_steps"] <= hi and r.get("episodes", 0) > 0]
    count = sum(r["episodes"] for r in rows)
    keys = sorted({k for r in rows for k in r if k.startswith("episode_")})
    means = {k: sum(r[k] * r["episodes"] for r in rows) / count for k in keys} if count else {}
    return {"episodes": count, **means}


def training_success(rows: list[dict[str, float]], upto: float) -> tuple[float, float]:
    """(success rate, episodes) over one seed's training episodes finished by env step ``upto``.

    Each ``metrics.csv`` row holds the mean success of the episodes that ended in its
    iteration; weighting by their count gives the rate over all of them.
    """
    w = window_means(rows, -math.inf, upto)
    return w.get("episode_success", float("nan")), w["episodes"]


def training_table(groups: dict[str, Runs], upto: float) -> str:
    lines = [f"| setting | seeds | training episodes by step {upto:,.0f} | success (sampled "
             "actions) | per seed |", "| --- | --- | --- | --- | --- |"]
    for name, runs in groups.items():
        if max(r[-1]["env_steps"] for r in runs) < upto:
            continue  # the setting did not get that far
        rates, counts = zip(*(training_success(r, upto) for r in runs), strict=True)
        known = [rate for rate in rates if not math.isnan(rate)]  # NaN: no episode ended yet
        success = "–"
        if known:
            m, ci = mean_ci(np.array(known))
            success = f"{m:.2f}" + ("" if math.isnan(ci) else f" ± {ci:.2f}")
        lines.append(f"| {name} | {len(runs)} | {int(sum(counts))} | {success} | "
                     f"{', '.join('–' if math.isnan(x) else f'{x:.2f}' for x in rates)} |")
    return "\n".join(lines)


def terms_table(runs: Runs, parts: int = 3) -> str:
    """Per seed and per ``parts``-th of the run: training episodes and their mean terms."""
    end = min(r[-1]["env_steps"] for r in runs)
    edges = [end * i / parts for i in range(parts + 1)]
    windows = list(zip(edges[:-1], edges[1:], strict=True))
    cells = [[window_means(r, lo, hi) for lo, hi in windows] for r in runs]
    names = sorted({k for seed in cells for w in seed for k in w if k.startswith("episode_")})
    short = [n.removeprefix("episode_terms/").removeprefix("episode_") for n in names]
    lines = ["| seed | env steps | episodes | " + " | ".join(short) + " |",
             "|" + " --- |" * (3 + len(names))]
    for k, seed in enumerate(cells):
        for (lo, hi), w in zip(windows, seed, strict=True):
            values = " | ".join(f"{w[n]:.2f}" if n in w else "–" for n in names)
            lines.append(f"| {k} | {lo:,.0f}–{hi:,.0f} | {w['episodes']:.0f} | {values} |")
    return "\n".join(lines)


def late_table(groups: dict[str, Runs], threshold: float = 0.5) -> str:
    """Per setting: each seed's training-episode success over the last third of the run
    (common to its seeds), and how many seeds stay below ``threshold`` there."""
    lines = [f"| setting | last third (env steps) | seeds below {threshold:g} | training success "
             "per seed, last third |", "| --- | --- | --- | --- |"]
    for name, runs in groups.items():
        end = min(r[-1]["env_steps"] for r in runs)
        rates = [window_means(r, 2 * end / 3, end).get("episode_success", float("nan"))
                 for r in runs]
        known = [rate for rate in rates if not math.isnan(rate)]  # NaN: no episode ended there
        below = sum(rate < threshold for rate in known)
        lines.append(f"| {name} | {2 * end / 3:,.0f}–{end:,.0f} | "
                     f"{f'{below} of {len(known)}' if known else 'no episode ended'} | "
                     f"{', '.join('–' if math.isnan(x) else f'{x:.2f}' for x in rates)} |")
    return "\n".join(lines)


def parse_arm(text: str) -> tuple[str, list[str]]:
    """``"LABEL=SETTING[,SETTING...]"`` -> (label, settings): seeds of several settings pooled."""
    label, sep, settings = text.rpartition("=")  # a label may hold "=" (n=1)
    if not sep or not label or not settings:
        raise ValueError(f"--arms: {text!r} is not LABEL=SETTING[,SETTING...]")
    return label, settings.split(",")


def arm_runs(groups: dict[str, Runs], label: str, names: list[str]) -> Runs:
    """The seeds of one arm: those of its settings ``names``, pooled."""
    missing = [n for n in names if n not in groups]
    if missing:
        raise ValueError(f"--arms {label}: no results for {missing}")
    return [r for n in names for r in groups[n]]


def arms_table(groups: dict[str, Runs], arms: list[tuple[str, list[str]]],
               steps: list[float], threshold: float = 0.5) -> str:
    """Arms of a comparison at equal env steps: per arm (its settings' seeds pooled) and step,
    the mean eval success and, in brackets, the seeds below ``threshold``."""
    lines = ["| arm | settings | seeds | " + " | ".join(f"{s:,.0f}" for s in steps) + " |",
             "| --- | --- | --- |" + " --- |" * len(steps)]
    for label, names in arms:
        runs = arm_runs(groups, label, names)
        cells = []
        for step in steps:
            at = [row["eval/success"] for r in runs for row in r if row["env_steps"] == step]
            cells.append(f"{np.mean(at):.2f} ({sum(x < threshold for x in at)} of {len(at)})"
                         if len(at) == len(runs) else "–")
        lines.append(f"| {label} | {', '.join(names)} | {len(runs)} | {' | '.join(cells)} |")
    return "\n".join(lines)


def _thousands(value: float, _position: int) -> str:
    """An env-step tick as ``40k`` (full numbers overlap on a 9-inch figure)."""
    return f"{value / 1000:g}k"


def _draw(axes, runs: Runs, key: str, label: str, band_label: str | None = None) -> None:
    """``key``'s mean over the seeds of ``runs`` against env steps (``axes[0]``) and wall-clock
    (``axes[1]``), with its 95% band (clipped to [0, 1] for success) where there are seeds."""
    steps, times, values = _aligned(runs, key)
    mean, ci = mean_ci(values)
    for ax, x in zip(axes, (steps, times), strict=True):
        (line,) = ax.plot(x, mean, marker="o", label=label)
        if len(runs) > 1:
            low, high = mean - ci, mean + ci
            if key == "eval/success":  # a rate's normal interval can leave [0, 1]
                low, high = np.clip(low, 0, 1), np.clip(high, 0, 1)
            ax.fill_between(x, low, high, alpha=0.25, facecolor=line.get_color(),
                            label=band_label)


def _panels(title: str, draw) -> object:
    """A 2×2 figure: eval success (top) and return (bottom) against env steps (left) and
    wall-clock (right); ``draw(axes_row, key)`` puts the curves on one row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    fig, axes = plt.subplots(2, 2, figsize=(9, 6))
    for row, (key, label) in enumerate((("eval/success", "eval success"),
                                        ("eval/return", "eval return"))):
        draw(axes[row], key)
        for ax, xlabel in zip(axes[row], ("env steps (per seed)", "wall-clock (s)"), strict=True):
            ax.set_xlim(left=0)  # curves read from the start of training
            ax.set_xlabel(xlabel)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if key == "eval/success":
                ax.set_ylim(-0.05, 1.05)
        axes[row, 0].xaxis.set_major_formatter(ticker.FuncFormatter(_thousands))
    axes[0, 0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _save(fig, path: str) -> None:
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    save_figure(fig, path, dpi=100)
    plt.close(fig)


def figures(groups: dict[str, Runs], out: str) -> None:
    """One figure per setting, ``out/<setting>.png``: its seeds' mean and 95% band."""
    for name, runs in groups.items():
        label = f"mean of {len(runs)} seeds" if len(runs) > 1 else "1 seed"
        fig = _panels(name, lambda axes, key, runs=runs, label=label:
                      _draw(axes, runs, key, label, band_label="95% interval"))
        _save(fig, os.path.join(out, f"{name}.png"))


def compare_figure(groups: dict[str, Runs], arms: list[tuple[str, list[str]]],
                   path: str) -> None:
    """The arms of a comparison on one figure (``path``): per arm, its settings' seeds pooled,
    the mean and 95% band. The pooled seeds must share their evaluation steps."""
    pooled = {label: arm_runs(groups, label, names) for label, names in arms}
    for label, runs in pooled.items():
        shared = min(map(len, runs))  # the evaluations every seed has, as _aligned reads them
        steps = {tuple(row["env_steps"] for row in r[:shared]) for r in runs}
        if len(steps) > 1:
            raise ValueError(f"--arms {label}: its seeds evaluate at different steps {steps}")

    def draw(axes, key):
        for label, runs in pooled.items():
            _draw(axes, runs, key, f"{label} ({len(runs)} seeds)")

    name = os.path.splitext(os.path.basename(path))[0]
    _save(_panels(f"{name}: " + " against ".join(label for label, _ in arms), draw), path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default="experiments/results")
    parser.add_argument("--figures", default="docs/figures")
    parser.add_argument("--train-steps", type=float, default=19_200,
                        help="env step (per seed) up to which training episodes are compared")
    parser.add_argument("--terms", help="print this setting's reward-term table only")
    parser.add_argument("--arms", nargs="+", metavar="LABEL=SETTING[,SETTING...]",
                        help="print the comparison of these arms at --at env steps only")
    parser.add_argument("--compare", metavar="NAME",
                        help="with --arms: also draw the arms on one figure, FIGURES/NAME.png")
    parser.add_argument("--at", type=float, nargs="+",
                        default=[12_000, 18_000, 24_000, 30_000, 36_000])
    args = parser.parse_args()
    if args.terms:
        print(terms_table(load_groups(args.results, "metrics.csv")[args.terms]))
        return
    if args.arms:
        groups, arms = load_groups(args.results), [parse_arm(a) for a in args.arms]
        print(arms_table(groups, arms, args.at))
        if args.compare:
            compare_figure(groups, arms, os.path.join(args.figures, f"{args.compare}.png"))
        return
    groups = load_groups(args.results)
    print(table(groups))
    print()
    training = load_groups(args.results, "metrics.csv")
    print(training_table(training, args.train_steps))
    print()
    print(late_table(training))
    figures(groups, args.figures)


if __name__ == "__main__":
    main()
