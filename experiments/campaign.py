"""Runs issue #6's training jobs side by side on one GPU machine, resumable across device calls.

A lent machine runs one command at most 10 minutes, and only 64 MiB come back from it, so a
3-seed job (its checkpoint holds three replay buffers, ~1 GB) cannot travel. A held machine,
however, keeps the git-ignored ``runs/`` between calls. So each call of this script:

1. for every named job, resumes the newest run under ``ROOT/<job>/<task>/`` that has a
   checkpoint (``--resume``), or starts one; a job that already reached its step budget is
   skipped;
2. runs the jobs as concurrent processes that share the GPU (``XLA_PYTHON_CLIENT_PREALLOCATE=
   false``: each takes the memory it needs instead of 75% of the card), every one with
   ``--train.time-limit-s`` so that it checkpoints and evaluates before the call ends.
   Side by side they overlap their compilations (CPU) but not their GPU work: on one H100,
   three Gate-sized jobs together collected 623 env steps/s, no more than one 3-seed job
   alone (740 on an H200), and six (16 seed-runs, ~12.5 GB each) ran out of its 80 GB. Name
   the jobs that matter most, two or three per call;
3. every ``--pack-every`` seconds, and at the end, packs what must come back (CSVs, configs,
   logs, learning curves, JSON records, rollouts; never checkpoints nor the compile cache) into
   ``OUT/results.tgz``, so a call cut off mid-way still returns its curves;
4. records ``--rollout`` jobs' trained teams (``experiments.rollout``, 2 episodes of seed 0)
   for rendering on the workstation;
5. evaluates ``--sweep`` jobs' trained teams at each ``--sweep-kl`` threshold
   (``experiments.planner_sweep``: the KL early stop's time and return), in the same call,
   since the next call may find another machine.

The compile cache (``--cache-dir``) is shared by the jobs and kept between calls, so a
resumed job loads its compiled iteration instead of compiling it again (60-110 s on a GPU).
A fresh machine has no cache: its first iteration and first evaluation cost ~200 s more than
a warm one's (docs/performance_log.md, thirty-fifth session), 40% of a call's training. So
``--cache-out`` also writes the cache to ``OUT/jax_cache.<k>.tar`` (each at most 15 MiB,
what a call returns per file; the largest entries first, the slowest programs to compile),
tagged with the card it was compiled for, and ``--cache-in TAR ...`` of a later call unpacks
the tars of the same card before the jobs start. JAX keys every entry by its program, the
card, the jax version, the flags and the cache's own absolute path (it puts XLA's autotune
cache inside and hashes the compile options that name it), so the cache lives at a path
outside the checkout, ``~/.cache/seqwm_jax/xla``, and a tar of another code's programs only
misses. A job whose programs came from a carried cache starts its clock that much earlier
than a fresh machine's would: say so where its wall-clock is reported.

    python -m experiments.campaign --budget-s 540 --jobs gate shepherd [--rollout shepherd]
        [--sweep shepherd --sweep-kl none 0.5 2 5] [--cache-out] [--cache-in runs/carry/*.tar]
        [--root runs/gpu] [--out $OUT] [--preset default] [--dry-run]

Each job is the default preset with a 300k-transition buffer per seed (``JOBS`` below); the
exact commands are printed and logged to ``ROOT/<job>.log``.
"""

from __future__ import annotations

import argparse
import glob
import io
import os
import subprocess
import sys
import tarfile
import time
from collections.abc import Sequence
from dataclasses import dataclass

from seqwm_jax import checkpoint


@dataclass(frozen=True)
class Job:
    """One training job of issue #6 (a task, a message mode, a number of vmapped seeds)."""

    task: str
    total_env_steps: int
    num_seeds: int = 3
    message_mode: str = "seq"
    options: tuple[str, ...] = ()
    """Further trainer options of a new run (e.g. an arm of a comparison)."""
    script: tuple[str, ...] = ("seqwm_jax.train",)
    """The module that trains, with its own options before the trainer's (``--`` ends them);
    it takes the training CLI, ``--resume`` included (``seqwm_jax.train.parse_cli``)."""


JOBS = {
    "gate": Job("gate", 1_000_000),
    "gate_dec": Job("gate", 1_000_000, message_mode="dec"),
    "pushbox": Job("pushbox", 3_000_000),
    "pushbox_dec": Job("pushbox", 3_000_000, message_mode="dec"),
    "shepherd": Job("shepherd", 1_000_000),
    "gate5": Job("gate5", 1_000_000, num_seeds=1),
    # The comparison arm of the default n_step = 20: the one-step targets of sessions 1-5.
    "gate_n1": Job("gate", 1_000_000, options=("--update.n-step", "1")),
    # PushBox's comparison arm: on the smoke preset n = 3 beat 20 (docs/results_log.md,
    # seventh session).
    "pushbox_n3": Job("pushbox", 3_000_000, options=("--update.n-step", "3")),
    # n = 20 with TD(0.8) targets: on the smoke preset as good as n = 3 on PushBox (tenth session).
    "pushbox_l08": Job("pushbox", 3_000_000, options=("--update.td-lambda", "0.8")),
    # Its DecWM arm (issue #6's PushBox ablation, with the targets the SeqWM arm learned with).
    "pushbox_dec_l08": Job("pushbox", 3_000_000, message_mode="dec",
                           options=("--update.td-lambda", "0.8")),
    # Unpadded network inputs (every run before the twenty-third session was; the default pads
    # them to multiples of 8: the same function, faster GPU matmuls, docs/PERFORMANCE.md).
    # The padding arm against "gate"; both use today's default LayerNorm.
    "gate_pad1": Job("gate", 1_000_000, options=("--model.input-pad-multiple", "1")),
    # Three more seeds per mode for the DecWM comparison (root seed 1: seeds 1.0-1.2), which
    # separated the modes over seeds 0.0-0.2, not yet significantly (twenty-third session).
    "gate_s1": Job("gate", 1_000_000, options=("--seed", "1")),
    "gate_dec_s1": Job("gate", 1_000_000, message_mode="dec", options=("--seed", "1")),
    # One seed to where gate_nstep20_h200_r2's three were solved (81,920 env steps, 479 s), in
    # a third of a call: the GPU learning check of this code's defaults, and a trained team
    # for --rollout and --sweep in the same call (a machine is not kept between calls).
    "gate_1seed": Job("gate", 81_920, num_seeds=1),
    # bf16 activations between the layers (WorldModelConfig.activation_dtype; thirty-ninth
    # session): whether the learning curve holds where the byte count says the update gains.
    "gate_bf16": Job("gate", 1_000_000, options=("--model.activation-dtype", "bfloat16")),
    # Its arms on the other two quadruped tasks (Gate's held in the fortieth session), against
    # "pushbox" and "shepherd": what a bf16 default would need first.
    "pushbox_bf16": Job("pushbox", 3_000_000, options=("--model.activation-dtype", "bfloat16")),
    "shepherd_bf16": Job("shepherd", 1_000_000,
                         options=("--model.activation-dtype", "bfloat16")),
    # Gate-5 with half of its 128 envs seeding one episode (300 steps) each with the scripted
    # queue: on the smoke preset 4 such successes made 3 robots learn, not 4 or 5 (13th session).
    "gate5_scriptseed": Job("gate5", 1_000_000, num_seeds=1,
                            options=("--train.seed-steps", "38400"),
                            script=("experiments.scripted_seeding", "--scripted-fraction",
                                    "0.5", "--")),
    # Gate with 3 robots, half of its 128 envs seeding one 200-step episode each with the
    # scripted queue: where the smoke preset separates the modes (SeqWM 0.77 against DecWM
    # 0.37 over 8 seeds per mode, p = 0.0002; 29th and 35th sessions), at the default preset.
    **{name: Job("gate", 1_000_000, message_mode=mode,
                 options=("--env-options", "n_agents=3", "--train.seed-steps", "25600"),
                 script=("experiments.scripted_seeding", "--scripted-fraction", "0.5", "--"))
       for name, mode in (("gate3_scriptseed", "seq"), ("gate3_dec_scriptseed", "dec"))},
}

COMMON = ("--train.buffer-size", "300000", "--train.eval-every", "40960",
          "--train.checkpoint-every", "1000000")
"""Options of every new job: a 300k buffer per seed (three seeds of the default 1M would not
share one card with other jobs), an evaluation every 32 training iterations of 128 envs (on
the H100 of 2026-12-15 an evaluation of 3 seeds × 32 episodes took ~52 s while three jobs
shared the card, as long as ~3 training iterations: every 8 iterations it took a quarter of
the wall-clock; alone on the card one would take about a third of that, ~17 s, against the
5.2 s of a 3-seed iteration on an H200, so every 32 iterations keeps evaluation near a
tenth), and checkpoints only where a job stops (it always checkpoints then)."""

PACKED = ("*.csv", "*.json", "*.png", "*.npz", "*.log")
"""What comes back from a call: small files only (checkpoints stay on the machine)."""


def resumable_run(log_dir: str, task: str) -> tuple[str | None, int]:
    """The newest run dir under ``log_dir/task`` with a checkpoint, and its step (0 if none)."""
    for run_dir in sorted(glob.glob(os.path.join(log_dir, task, "*")), reverse=True):
        step = checkpoint.latest_step(run_dir)
        if step is not None:
            return run_dir, step
    return None, 0


def job_command(name: str, job: Job, root: str, time_limit_s: float, preset: str = "default",
                python: str = sys.executable) -> tuple[list[str], int]:
    """The training command of job ``name`` for this call, and the env steps it starts from."""
    log_dir = os.path.join(root, name)
    run_dir, step = resumable_run(log_dir, job.task)
    cmd = [python, "-m", *job.script]
    if run_dir is not None:
        cmd += ["--resume", run_dir]
    else:
        cmd += ["--task", job.task, "--preset", preset, "--train.num-seeds",
                str(job.num_seeds), "--model.message-mode", job.message_mode, *COMMON,
                *job.options]
    cmd += ["--train.log-dir", log_dir, "--train.total-env-steps", str(job.total_env_steps),
            "--train.time-limit-s", f"{time_limit_s:.0f}"]
    return cmd, step


def pack(root: str, out_path: str) -> int:
    """Writes the small result files under ``root`` to ``out_path`` (tar.gz); returns the count."""
    files = sorted({f for pattern in PACKED
                    for f in glob.glob(os.path.join(root, "**", pattern), recursive=True)
                    if f"{os.sep}checkpoints{os.sep}" not in f and ".jax_cache" not in f})
    tmp = out_path + ".tmp"
    with tarfile.open(tmp, "w:gz") as tar:
        for f in files:
            tar.add(f, arcname=os.path.relpath(f, os.path.dirname(os.path.abspath(root))))
    os.replace(tmp, out_path)  # a call cut off mid-write still returns the previous bundle
    return len(files)


CACHE_DIR = os.path.join("~", ".cache", "seqwm_jax", "xla")
"""The jobs' compile cache: one absolute path on every machine, whatever the checkout's."""

CACHE_PART_BYTES = 15 * 2**20
"""The most one ``jax_cache.<k>.tar`` holds: a call returns files of at most 16 MiB."""


def device_name() -> str:
    """The first GPU's name as nvidia-smi gives it (e.g. "NVIDIA H200"), "cpu" without one: the
    card a compile-cache tar was built for."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=60, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return "cpu"
    return out.strip().splitlines()[0].strip() if out.strip() else "cpu"


def _cache_parts(paths: Sequence[str], max_bytes: int, part_bytes: int) -> list[list[str]]:
    """``paths`` taken largest first while their total fits ``max_bytes``, packed first-fit
    into parts of at most ``part_bytes`` each."""
    parts: list[list[str]] = []
    sizes: list[int] = []
    for path in sorted(paths, key=os.path.getsize, reverse=True):
        size = os.path.getsize(path)
        if sum(sizes) + size > max_bytes or size > part_bytes:
            continue
        fit = next((k for k, used in enumerate(sizes) if used + size <= part_bytes), len(parts))
        if fit == len(parts):
            parts.append([])
            sizes.append(0)
        parts[fit].append(path)
        sizes[fit] += size
    return parts


def save_compile_cache(cache_dir: str, out_dir: str, device: str, max_bytes: int,
                       part_bytes: int = CACHE_PART_BYTES) -> list[str]:
    """Writes the files of JAX's cache in ``cache_dir`` (its entries, and XLA's autotune
    cache under it on a GPU), largest first up to ``max_bytes`` in all, to
    ``out_dir/jax_cache.<k>.tar`` (uncompressed: JAX compresses each entry), each with a
    ``DEVICE`` member naming ``device``; returns the tars written."""
    entries = [f for f in glob.glob(os.path.join(cache_dir, "**"), recursive=True)
               if os.path.isfile(f)]
    parts = _cache_parts(entries, max_bytes, part_bytes)
    written = []
    for k, part in enumerate(parts):
        path = os.path.join(out_dir, f"jax_cache.{k}.tar")
        with tarfile.open(path + ".tmp", "w") as tar:
            tag = tarfile.TarInfo("DEVICE")
            tag.size = len(device.encode())
            tar.addfile(tag, io.BytesIO(device.encode()))
            for entry in part:
                tar.add(entry, arcname=os.path.relpath(entry, cache_dir))
        os.replace(path + ".tmp", path)
        written.append(path)
    left_out = len(entries) - sum(len(part) for part in parts)
    if left_out:
        print(f"[campaign] compile cache: {left_out} of {len(entries)} files left out of "
              f"{max_bytes / 2**20:.0f} MiB", flush=True)
    return written


def compiled_since(cache_dir: str, since: float) -> list[str]:
    """The programs whose cache entries were written after ``since`` (a ``time.time()``):
    those this call compiled (restored entries keep their tar's times)."""
    return sorted(os.path.basename(f).split("-")[0]
                  for f in glob.glob(os.path.join(cache_dir, "*-cache"))
                  if os.path.getmtime(f) >= since)


def restore_compile_cache(tars: Sequence[str], cache_dir: str, device: str) -> int:
    """Unpacks into ``cache_dir`` the entries of each tar built for ``device`` (others are
    skipped, as are entries already there); returns how many it restored."""
    os.makedirs(cache_dir, exist_ok=True)
    restored = 0
    for path in tars:
        if not os.path.isfile(path):
            print(f"[campaign] compile cache: no {path}", flush=True)
            continue
        with tarfile.open(path) as tar:
            tag = tar.extractfile("DEVICE")
            built_for = tag.read().decode() if tag is not None else "?"
            if built_for != device:
                print(f"[campaign] compile cache: {path} is for {built_for!r}, this card is "
                      f"{device!r}; skipped", flush=True)
                continue
            for member in tar.getmembers():
                if (member.isfile() and member.name != "DEVICE"
                        and not os.path.exists(os.path.join(cache_dir, member.name))):
                    tar.extract(member, cache_dir, filter="data")  # no path leaves cache_dir
                    restored += 1
    return restored


def _gpu_env(cache_dir: str) -> dict[str, str]:
    """The environment of every process of a call: memory on demand (several share the card)
    and the shared compile cache."""
    return dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false",
                JAX_COMPILATION_CACHE_DIR=os.path.abspath(os.path.expanduser(cache_dir)))


def run_jobs(names: Sequence[str], root: str, train_s: float, preset: str, out_path: str,
             pack_every: float, cache_dir: str = CACHE_DIR) -> dict[str, int]:
    """Runs the named jobs concurrently for at most ``train_s`` seconds; their return codes."""
    procs = {}
    for name in names:
        job = JOBS[name]
        cmd, step = job_command(name, job, root, train_s, preset)
        if step >= job.total_env_steps:
            print(f"[campaign] {name}: done ({step} env steps)", flush=True)
            continue
        print(f"[campaign] {name} from {step} env steps: {' '.join(cmd)}", flush=True)
        log = open(os.path.join(root, f"{name}.log"), "a")
        procs[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                        env=_gpu_env(cache_dir)), log)
    last_pack = time.time()
    while any(p.poll() is None for p, _ in procs.values()):
        time.sleep(2)
        if time.time() - last_pack > pack_every:
            pack(root, out_path)
            last_pack = time.time()
    for _, log in procs.values():
        log.close()
    return {name: p.returncode for name, (p, _) in procs.items()}


def after_training(names: Sequence[str], root: str, stage: str, args: Sequence[str],
                   deadline: float, cache_dir: str = CACHE_DIR) -> None:
    """Runs ``python -m stage RUN_DIR *args`` on the trained run of each named job, side by
    side; any still running at ``deadline`` (a ``time.time()``) is stopped (both stages save
    what they measured as they go)."""
    procs = {}
    for name in names:
        run_dir, _ = resumable_run(os.path.join(root, name), JOBS[name].task)
        if run_dir is None:
            print(f"[campaign] {stage} {name}: no checkpoint", flush=True)
            continue
        cmd = [sys.executable, "-m", stage, run_dir, *args]
        print(f"[campaign] {' '.join(cmd)}", flush=True)
        procs[name] = subprocess.Popen(cmd, env=_gpu_env(cache_dir))
    while any(p.poll() is None for p in procs.values()) and time.time() < deadline:
        time.sleep(1)
    for name, p in procs.items():
        if p.poll() is None:
            p.kill()
            print(f"[campaign] {stage} {name}: cut off at the deadline", flush=True)


ROLLOUT_ARGS = ("--seed-index", "0", "--episodes", "2")
"""``--rollout``: two evaluation episodes of seed 0, saved next to the run as ``rollout.npz``
for rendering on the workstation (``experiments.rollout``)."""


def sweep_args(thresholds: Sequence[str]) -> list[str]:
    """``--sweep``: seed 0 evaluated at each KL threshold, nothing else
    (``experiments.planner_sweep``, its JSON next to the run)."""
    return ["--seed-index", "0", "--kl", *thresholds, "--drop", "--order"]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", nargs="+", choices=sorted(JOBS), required=True)
    parser.add_argument("--budget-s", type=float, required=True,
                        help="wall-clock of the whole call, rollouts and packing included")
    parser.add_argument("--rollout", nargs="*", default=[], choices=sorted(JOBS),
                        help="jobs whose trained team is recorded after training")
    parser.add_argument("--rollout-s", type=float, default=90.0,
                        help="time kept for the rollouts (they run side by side)")
    parser.add_argument("--sweep", nargs="*", default=[], choices=sorted(JOBS),
                        help="jobs whose trained team is evaluated at each --sweep-kl "
                             "threshold after the rollouts (the KL early stop's time and "
                             "return, SPEC §5)")
    parser.add_argument("--sweep-kl", nargs="+", default=["none", "0.5", "2", "5"])
    parser.add_argument("--sweep-s", type=float, default=180.0,
                        help="time kept for the sweeps (each threshold compiles its own "
                             "evaluation)")
    parser.add_argument("--root", default="runs/gpu")
    parser.add_argument("--preset", default="default",
                        help="of new jobs (resumed ones keep theirs); 'smoke' tries it on a CPU")
    parser.add_argument("--out", default=os.environ.get("OUT", "."),
                        help="where results.tgz goes (default $OUT)")
    parser.add_argument("--margin-s", type=float, default=120.0,
                        help="kept after the training time limit: process start-up and restore "
                             "(before a job's clock starts), its last iteration, evaluation "
                             "(~55 s to compile on a GPU) and checkpoint")
    parser.add_argument("--pack-every", type=float, default=45.0)
    parser.add_argument("--cache-out", action="store_true",
                        help="also write the compile cache to OUT/jax_cache.<k>.tar, for a "
                             "later call's --cache-in")
    parser.add_argument("--cache-max-mib", type=float, default=12.0,
                        help="the most --cache-out writes (largest entries first): the "
                             "checkout, .whl and the tars a later call carries share 64 MiB")
    parser.add_argument("--cache-dir", default=CACHE_DIR,
                        help="the jobs' compile cache (JAX_COMPILATION_CACHE_DIR)")
    parser.add_argument("--cache-in", nargs="*", default=[], metavar="TAR",
                        help="compile-cache tars of an earlier call (those of another card "
                             "are skipped), unpacked before the jobs start")
    parser.add_argument("--dry-run", action="store_true", help="print the commands only")
    args = parser.parse_args(argv)
    start = time.time()
    kept = (args.margin_s + (args.rollout_s if args.rollout else 0.0)
            + (args.sweep_s if args.sweep else 0.0))
    train_s = args.budget_s - kept
    if train_s <= 0:
        raise ValueError(f"--budget-s {args.budget_s:g} leaves no time to train: the margin, "
                         f"the rollouts and the sweeps keep {kept:g} s")
    if args.dry_run:
        for name in args.jobs:
            print(" ".join(job_command(name, JOBS[name], args.root, train_s, args.preset)[0]))
        return
    os.makedirs(args.root, exist_ok=True)
    out_path = os.path.join(args.out, "results.tgz")
    cache_dir = os.path.abspath(os.path.expanduser(args.cache_dir))
    device = device_name() if args.cache_in or args.cache_out else ""
    if args.cache_in:
        print(f"[campaign] compile cache: {restore_compile_cache(args.cache_in, cache_dir, device)}"
              f" entries restored for {device}", flush=True)
    codes = run_jobs(args.jobs, args.root, train_s, args.preset, out_path, args.pack_every,
                     cache_dir)
    print(f"[campaign] return codes {codes} after {time.time() - start:.0f} s", flush=True)
    deadline = start + args.budget_s - 15.0
    if args.rollout:
        after_training(args.rollout, args.root, "experiments.rollout", ROLLOUT_ARGS,
                       deadline - (args.sweep_s if args.sweep else 0.0), cache_dir)
    if args.sweep:
        after_training(args.sweep, args.root, "experiments.planner_sweep",
                       sweep_args(args.sweep_kl), deadline, cache_dir)
    compiled = compiled_since(cache_dir, start)
    print(f"[campaign] compile cache: {len(compiled)} programs compiled in this call "
          f"({', '.join(compiled)})", flush=True)
    if args.cache_out:
        tars = save_compile_cache(cache_dir, args.out, device, int(args.cache_max_mib * 2**20))
        print(f"[campaign] compile cache for {device}: {', '.join(tars) or 'nothing'}",
              flush=True)
    print(f"[campaign] packed {pack(args.root, out_path)} files into {out_path} after "
          f"{time.time() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
