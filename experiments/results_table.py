"""Regenerates the learning-result table and figures from the committed CSVs.

Each run lives in ``experiments/results/<task>_<card>_seed<k>/`` with the trainer's
``eval.csv`` (and ``config.json``). Runs of one ``<task>_<card>`` are seeds of one setting:
the table gives the final success/return (mean and a 95% normal interval over seeds), the
figures success vs env steps and vs wall-clock.

    python -m experiments.results_table [--results experiments/results] [--figures docs/figures]
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import re
from collections import defaultdict

from seqwm_jax.logger import read_csv


def _groups(results: str) -> dict[str, list[list[dict[str, float]]]]:
    groups: dict[str, list[list[dict[str, float]]]] = defaultdict(list)
    for path in sorted(glob.glob(os.path.join(results, "*_seed*", "eval.csv"))):
        name = re.sub(r"_seed\d+$", "", os.path.basename(os.path.dirname(path)))
        groups[name].append(read_csv(path))
    return groups


def _mean_ci(values: list[float]) -> tuple[float, float]:
    mean = sum(values) / len(values)
    if len(values) < 2:
        return mean, float("nan")
    var = sum((v - mean) ** 2 for v in values) / (len(values) - 1)
    return mean, 1.96 * math.sqrt(var / len(values))


def table(groups: dict[str, list[list[dict[str, float]]]]) -> str:
    lines = ["| setting | seeds | env steps | success | return | first step with success ≥ 0.9 |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, runs in groups.items():
        finals = [r[-1] for r in runs]
        s, s_ci = _mean_ci([f["eval/success"] for f in finals])
        g, g_ci = _mean_ci([f["eval/return"] for f in finals])
        first = [next((row["env_steps"] for row in r if row["eval/success"] >= 0.9), math.inf)
                 for r in runs]
        steps = int(min(f["env_steps"] for f in finals))
        ci = (lambda c: "" if math.isnan(c) else f" ± {c:.2f}")  # noqa: E731
        lines.append(f"| {name} | {len(runs)} | {steps:,} | {s:.2f}{ci(s_ci)} | "
                     f"{g:.1f}{ci(g_ci)} | {max(first):,.0f} |")
    return "\n".join(lines)


def figures(groups: dict[str, list[list[dict[str, float]]]], out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    for name, runs in groups.items():
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        for x_key, ax, label in (("env_steps", axes[0], "env steps"),
                                 ("time_s", axes[1], "wall-clock (s)")):
            for i, r in enumerate(runs):
                ax.plot([row[x_key] for row in r], [row["eval/success"] for row in r],
                        marker="o", label=f"seed {i}")
            ax.set_xlabel(label)
            ax.set_ylabel("eval success")
            ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
        axes[0].legend()
        fig.suptitle(name)
        fig.tight_layout()
        fig.savefig(os.path.join(out, f"{name}_success.png"), dpi=100)
        plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default="experiments/results")
    parser.add_argument("--figures", default="docs/figures")
    args = parser.parse_args()
    groups = _groups(args.results)
    print(table(groups))
    figures(groups, args.figures)


if __name__ == "__main__":
    main()
