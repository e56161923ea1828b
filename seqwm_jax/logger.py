"""Host-side logging: progress bar, CSV, TensorBoard and the learning-curve PNG.

Files under the run directory: ``metrics.csv`` (every iteration), ``eval.csv`` (evaluations),
``events.*`` (TensorBoard), ``learning_curve.png`` (redrawn at each evaluation).
"""

from __future__ import annotations

import csv
import gzip
import io
import lzma
import math
import os
import sys
import time

from tqdm import tqdm


def format_cell(value: float | int | str) -> str:
    """A CSV cell: integers exactly, other numbers to 7 significant digits.

    The logged metrics are float32 (about 7 significant digits); Python's shortest repr of
    their float64 value writes 17, noise that doubles a gzipped training log's size.
    """
    if isinstance(value, str):
        return value
    if float(value).is_integer() and abs(value) < 2**53:
        return str(int(value))
    return f"{float(value):.7g}"


class CsvLog:
    """Appends rows to a CSV whose columns are fixed by the first row written (or the file);
    numbers are written by :func:`format_cell`."""

    def __init__(self, path: str):
        self.path = path
        self.columns: list[str] | None = None
        if os.path.exists(path) and os.path.getsize(path) > 0:
            with open(path) as f:
                self.columns = next(csv.reader(f))

    def write(self, row: dict[str, float]) -> None:
        new = self.columns is None
        if new:
            self.columns = list(row)
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, self.columns, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow({k: format_cell(v) for k, v in row.items()})


def open_text(path: str):
    """``path`` opened for reading text, decompressed where it ends in ``.xz`` or ``.gz`` (the
    committed training logs under ``experiments/results``)."""
    opener = {".xz": lzma.open, ".gz": gzip.open}.get(os.path.splitext(path)[1])
    return opener(path, "rt", newline="") if opener else open(path, newline="")


def read_csv(path: str) -> list[dict[str, float]]:
    """The rows of a numeric CSV (plain, ``.xz`` or ``.gz``) as dicts, empty cells left out."""
    with open_text(path) as f:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(f)]


def _last_time_s(metrics_csv: str) -> float:
    """The ``time_s`` of the last row of an existing ``metrics.csv`` (0 if none)."""
    if not os.path.exists(metrics_csv) or os.path.getsize(metrics_csv) == 0:
        return 0.0
    rows = read_csv(metrics_csv)
    return rows[-1].get("time_s", 0.0) if rows else 0.0


def save_figure(fig, path: str, **savefig_kwargs) -> None:
    """Writes matplotlib ``fig`` to ``path`` as a PNG of at most 256 colours.

    The plots' lines, bands and text look the same at about a third of the bytes, and the
    project's figures travel with every GPU call (64 MiB for the whole checkout).
    """
    from PIL import Image  # matplotlib's own dependency

    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig_kwargs)
    buf.seek(0)
    with Image.open(buf) as image:
        image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(
            path, format="PNG", optimize=True)


def plot_learning_curve(eval_csv: str, out_png: str, title: str = "") -> None:
    """Success rate and return vs env steps from ``eval.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_csv(eval_csv)
    steps = [r["env_steps"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, key, label in zip(axes, ("eval/success", "eval/return"), ("success rate", "return"),
                              strict=True):
        ax.plot(steps, [r.get(key, float("nan")) for r in rows], marker="o")
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, out_png, dpi=100)
    plt.close(fig)


class Logger:
    """Progress bar with env steps, success, return, steps/s and ETA; CSV + TensorBoard."""

    def __init__(self, run_dir: str, total_env_steps: int, progress: bool = True,
                 label: str = ""):
        from tensorboardX import SummaryWriter

        self.run_dir = run_dir
        self.metrics = CsvLog(os.path.join(run_dir, "metrics.csv"))
        self.evals = CsvLog(os.path.join(run_dir, "eval.csv"))
        self.tb = SummaryWriter(run_dir)
        # Redrawn live on a terminal; into a log file (no tty) once every 30 s only.
        self.bar = tqdm(total=total_env_steps, unit="step", dynamic_ncols=True,
                        disable=not progress, smoothing=0.1,
                        mininterval=0.1 if sys.stderr.isatty() else 30.0)
        self.last_eval: dict[str, float] = {}
        # A resumed run continues its clock, so time_s is the job's training wall-clock summed
        # over every call that ran it (the time between calls is not counted).
        self.start = time.time() - _last_time_s(self.metrics.path)
        self.label = label or os.path.basename(os.path.dirname(run_dir))

    def log(self, env_steps: int, scalars: dict[str, float],
            bar_eval: dict[str, float] | None = None) -> None:
        """Writes one row; the bar shows ``bar_eval`` (e.g. a mean over seeds) if given."""
        row = {"env_steps": env_steps, "time_s": time.time() - self.start, **scalars}
        self.metrics.write(row)
        for key, value in scalars.items():
            # An iteration in which no episode ended has NaN episode means: the CSV keeps
            # them, TensorBoard gets a gap (tensorboardX would warn on every one).
            if math.isfinite(value):
                self.tb.add_scalar(key, value, env_steps)
        if any(k.startswith("eval/") for k in scalars):
            self.last_eval = {k: v for k, v in scalars.items() if k.startswith("eval/")}
            self.evals.write({"env_steps": env_steps, "time_s": row["time_s"], **self.last_eval})
            plot_learning_curve(self.evals.path, os.path.join(self.run_dir, "learning_curve.png"),
                                title=self.label)
            tqdm.write(f"[{self.label}] eval @ {env_steps} steps ({row['time_s']:.0f} s): success "
                       f"{self.last_eval.get('eval/success', float('nan')):.2f}, return "
                       f"{self.last_eval.get('eval/return', float('nan')):.1f}, "
                       f"{scalars.get('steps_per_s', 0.0):.0f} steps/s")
        shown = bar_eval or self.last_eval
        # No forced refresh: update() redraws at most every mininterval (30 s into a log file).
        self.bar.set_postfix(refresh=False, ordered_dict={
            "success": f"{shown.get('eval/success', float('nan')):.2f}",
            "return": f"{shown.get('eval/return', float('nan')):.1f}",
            "sps": f"{scalars.get('steps_per_s', 0.0):.0f}",
        })
        self.bar.update(env_steps - self.bar.n)

    def close(self) -> None:
        self.bar.close()
        self.tb.close()
