"""Files a training run's logs as a setting of ``experiments/results`` (docs/RESULTS.md).

A setting is ``<results>/<setting>/`` with the run's ``config.json`` (and any other JSON
record beside it, e.g. ``scripted_seeding.json``, except a measurement of an earlier
checkpoint than the logs end at: a resumed run keeps its 36k ``value_error_seed0.json`` beside
108k logs) and, per seed,
``seed<k>/eval.csv`` and the training log xz-compressed as ``seed<k>/metrics.csv.xz``. Every
cell is rewritten by :func:`seqwm_jax.logger.format_cell` (integers exactly, other numbers to 7
significant digits, about what their float32 holds), and xz writes no time stamp, so filing
the same run twice gives the same bytes. ``--reformat`` rewrites the committed settings in
place that way (logs written before ``format_cell`` carried 17 digits, twice the compressed
size; logs filed gzipped, ``metrics.csv.gz``, become ``.xz``, 19% smaller: the results travel
with every GPU call, whose checkout may hold 64 MiB).

    python -m experiments.collect RUN_DIR SETTING [--results experiments/results] [--force]
    python -m experiments.collect --reformat [--results experiments/results]
"""

from __future__ import annotations

import argparse
import csv
import glob
import io
import json
import lzma
import os
import shutil
from collections.abc import Sequence

from seqwm_jax.logger import format_cell, open_text, read_csv

XZ_PRESET = 9 | lzma.PRESET_EXTREME
"""xz's strongest preset: the logs are written once and read rarely."""


def reformatted(text: str) -> str:
    """CSV ``text`` with every numeric cell through :func:`format_cell` (blank cells kept)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\r\n")  # the logger's csv.DictWriter default
    for i, row in enumerate(csv.reader(io.StringIO(text))):
        writer.writerow(row if i == 0 else [cell if cell == "" else format_cell(float(cell))
                                            for cell in row])
    return out.getvalue()


def read_text(path: str) -> str:
    """A CSV file's text (plain, ``.xz`` or ``.gz``)."""
    with open_text(path) as f:
        return f.read()


def csv_bytes(text: str, path: str) -> bytes:
    """``text`` reformatted, as the bytes of ``path``: xz-compressed where ``path`` ends in
    ``.xz`` (xz writes no time stamp: the same numbers give the same file)."""
    data = reformatted(text).encode()
    return lzma.compress(data, preset=XZ_PRESET) if path.endswith(".xz") else data


def write_csv(text: str, path: str) -> None:
    """Writes ``text`` reformatted to ``path`` (:func:`csv_bytes`)."""
    with open(path, "wb") as f:
        f.write(csv_bytes(text, path))


def last_env_steps(eval_csv: str) -> int:
    """The env steps of ``eval_csv``'s last row: where the run's logs (and, as training
    ends on an evaluation and a checkpoint, its last checkpoint) stand."""
    rows = read_csv(eval_csv)
    return int(rows[-1]["env_steps"]) if rows else 0


def measured_steps(record_path: str) -> int | None:
    """The env steps of the checkpoint a JSON record measured (``env_steps``, one number or
    one per seed: the fewest), or None for a record of no checkpoint (``config.json``, a
    random team's ``-1``)."""
    with open(record_path) as f:
        record = json.load(f)
    steps = record.get("env_steps") if isinstance(record, dict) else None
    steps = min(steps) if isinstance(steps, list) and steps else steps
    return steps if isinstance(steps, int) and steps >= 0 else None


def copy_records(run_dir: str, setting_dir: str, final_steps: int) -> list[str]:
    """Copies ``run_dir``'s JSON records into ``setting_dir``, except those that measured a
    checkpoint before ``final_steps``; returns the paths left out."""
    stale = []
    for record in sorted(glob.glob(os.path.join(run_dir, "*.json"))):
        steps = measured_steps(record)
        if steps is not None and steps < final_steps:
            stale.append(record)
        else:
            shutil.copyfile(record, os.path.join(setting_dir, os.path.basename(record)))
    return stale


def collect(run_dir: str, setting_dir: str) -> list[str]:
    """Files ``run_dir``'s JSON records (its config; :func:`copy_records`) and every seed's
    logs under ``setting_dir``; returns the seed directories written."""
    # A one-seed run logs into the run dir itself (seqwm_jax.train.seed_dirs): its seed0.
    seeds = sorted(glob.glob(os.path.join(run_dir, "seed*", "eval.csv"))) or sorted(
        glob.glob(os.path.join(run_dir, "eval.csv")))
    if not seeds:
        raise FileNotFoundError(f"no eval.csv nor seed*/eval.csv under {run_dir}")
    os.makedirs(setting_dir, exist_ok=True)
    final_steps = max(last_env_steps(eval_csv) for eval_csv in seeds)
    for record in copy_records(run_dir, setting_dir, final_steps):
        print(f"left out {record}: it measured a checkpoint before {final_steps} env steps")
    written = []
    for eval_csv in seeds:
        src = os.path.dirname(eval_csv)
        dst = os.path.join(setting_dir, "seed0" if src == run_dir.rstrip("/") else
                           os.path.basename(src))
        os.makedirs(dst, exist_ok=True)
        write_csv(read_text(eval_csv), os.path.join(dst, "eval.csv"))
        metrics = os.path.join(src, "metrics.csv")
        if os.path.exists(metrics):
            write_csv(read_text(metrics), os.path.join(dst, "metrics.csv.xz"))
        written.append(dst)
    return written


def reformat(results: str) -> int:
    """Rewrites every committed ``eval.csv`` and training log under ``results`` in place, a
    gzipped ``metrics.csv.gz`` as ``metrics.csv.xz``; returns how many files changed."""
    changed = 0
    for path in sorted(glob.glob(os.path.join(results, "*", "seed*", "*.csv*"))):
        with open(path, "rb") as f:
            before = f.read()
        target = path[:-len(".gz")] + ".xz" if path.endswith(".gz") else path
        after = csv_bytes(read_text(path), target)
        if target != path or after != before:
            with open(target, "wb") as f:
                f.write(after)
            if target != path:
                os.remove(path)
            changed += 1
    return changed


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", nargs="?")
    parser.add_argument("setting", nargs="?")
    parser.add_argument("--results", default="experiments/results")
    parser.add_argument("--force", action="store_true", help="overwrite an existing setting")
    parser.add_argument("--reformat", action="store_true",
                        help="rewrite the committed settings' CSVs in place instead")
    args = parser.parse_args(argv)
    if args.reformat:
        print(f"{reformat(args.results)} files rewritten under {args.results}")
        return
    if not (args.run_dir and args.setting):
        parser.error("RUN_DIR and SETTING are required (or --reformat)")
    setting_dir = os.path.join(args.results, args.setting)
    if os.path.exists(setting_dir) and not args.force:
        parser.error(f"{setting_dir} exists (--force overwrites it)")
    for seed_dir in collect(args.run_dir, setting_dir):
        print(seed_dir)


if __name__ == "__main__":
    main()
