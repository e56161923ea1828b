"""experiments.campaign without training: which run a job resumes, its command, what is packed."""

from __future__ import annotations

import os
import tarfile
import time

import jax.numpy as jnp

from experiments.campaign import (
    JOBS,
    compiled_since,
    job_command,
    pack,
    restore_compile_cache,
    resumable_run,
    save_compile_cache,
)
from seqwm_jax import checkpoint


def _run(root, name: str, stamp: str, step: int | None) -> str:
    run_dir = os.path.join(root, name, JOBS[name].task, stamp)
    os.makedirs(os.path.join(run_dir, "seed0"), exist_ok=True)
    if step is not None:
        checkpoint.save(run_dir, step, {"w": jnp.ones(3)}, {"env_steps": step})
    return run_dir


def test_a_job_resumes_its_newest_checkpointed_run_and_starts_fresh_without_one(tmp_path):
    root = str(tmp_path)
    cmd, step = job_command("gate_dec", JOBS["gate_dec"], root, 300)
    assert step == 0 and "--resume" not in cmd
    flag = lambda c, name: c[c.index(name) + 1]  # noqa: E731
    assert flag(cmd, "--task") == "gate" and flag(cmd, "--model.message-mode") == "dec"
    assert flag(cmd, "--train.num-seeds") == "3" and flag(cmd, "--train.time-limit-s") == "300"

    older = _run(root, "gate_dec", "20261215-100000", 20_480)
    _run(root, "gate_dec", "20261215-110000", None)  # killed before its first checkpoint
    assert resumable_run(os.path.join(root, "gate_dec"), "gate") == (older, 20_480)
    cmd, step = job_command("gate_dec", JOBS["gate_dec"], root, 250)
    assert step == 20_480 and flag(cmd, "--resume") == older
    # Resuming may change schedule options only: the model and seeds come from config.json.
    assert "--task" not in cmd and "--model.message-mode" not in cmd
    assert flag(cmd, "--train.total-env-steps") == str(JOBS["gate_dec"].total_env_steps)
    assert flag(cmd, "--train.log-dir") == os.path.join(root, "gate_dec")


def test_a_jobs_options_reach_a_new_run_only(tmp_path):
    root = str(tmp_path)
    cmd, _ = job_command("gate_n1", JOBS["gate_n1"], root, 300)
    assert cmd[cmd.index("--update.n-step") + 1] == "1"
    _run(root, "gate_n1", "20261215-100000", 20_480)
    cmd, _ = job_command("gate_n1", JOBS["gate_n1"], root, 300)
    assert "--update.n-step" not in cmd  # a resumed run keeps its config.json


def test_a_job_can_train_through_another_script(tmp_path):
    root = str(tmp_path)
    cmd, _ = job_command("gate5_scriptseed", JOBS["gate5_scriptseed"], root, 300)
    script = cmd.index("experiments.scripted_seeding")
    assert cmd[script + 1:script + 4] == ["--scripted-fraction", "0.5", "--"]
    assert cmd.index("--") < cmd.index("--task") and cmd[cmd.index("--task") + 1] == "gate5"
    assert cmd[cmd.index("--train.seed-steps") + 1] == "38400"
    _run(root, "gate5_scriptseed", "20261215-100000", 20_480)
    cmd, _ = job_command("gate5_scriptseed", JOBS["gate5_scriptseed"], root, 300)
    assert cmd.index("--") < cmd.index("--resume")  # the resumed run is seeded the same way



def test_the_gate3_arms_differ_only_in_their_message_mode(tmp_path):
    seq, _ = job_command("gate3_scriptseed", JOBS["gate3_scriptseed"], str(tmp_path), 300)
    dec, _ = job_command("gate3_dec_scriptseed", JOBS["gate3_dec_scriptseed"], str(tmp_path), 300)
    assert seq[seq.index("--env-options") + 1] == "n_agents=3"
    assert seq[seq.index("--train.seed-steps") + 1] == "25600"  # one 200-step episode per env
    mode = seq.index("--model.message-mode") + 1
    assert (seq[mode], dec[mode]) == ("seq", "dec")
    differ = [i for i, (a, b) in enumerate(zip(seq, dec, strict=True)) if a != b]
    assert all(i == mode or "gate3" in seq[i] for i in differ), differ

def test_pack_returns_the_curves_but_neither_checkpoints_nor_the_compile_cache(tmp_path):
    root = os.path.join(str(tmp_path), "gpu")
    run_dir = _run(root, "shepherd", "20261215-100000", 10_240)
    for rel in ("seed0/eval.csv", "seed0/learning_curve.png", "config.json"):
        with open(os.path.join(run_dir, rel), "w") as f:
            f.write("x")
    os.makedirs(os.path.join(root, ".jax_cache"))
    with open(os.path.join(root, ".jax_cache", "prog.json"), "w") as f:
        f.write("{}")
    with open(os.path.join(root, "shepherd.log"), "w") as f:
        f.write("log")
    out = os.path.join(str(tmp_path), "results.tgz")
    assert pack(root, out) == 4
    with tarfile.open(out) as tar:
        names = tar.getnames()
    assert "gpu/shepherd.log" in names
    assert any(n.endswith("seed0/eval.csv") for n in names)
    assert not any("checkpoints" in n or ".jax_cache" in n for n in names), names


def test_the_sweep_stage_asks_planner_sweep_for_the_kl_thresholds_only():
    from experiments.campaign import sweep_args
    from experiments.planner_sweep import parse_args
    args = parse_args(["RUN", *sweep_args(["none", "0.5"])])
    assert args.kl == ["none", "0.5"] and args.drop == [] and args.order == []
    assert args.seed_index == 0


def test_a_stage_after_training_gets_the_jobs_run_and_is_stopped_at_the_deadline(
        tmp_path, monkeypatch):
    import time

    from experiments.campaign import after_training
    (tmp_path / "stage_probe.py").write_text(
        "import sys, time\n"
        "open(sys.argv[1] + '/argv.txt', 'w').write(' '.join(sys.argv[1:]))\n"
        "time.sleep(60)\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    root = str(tmp_path / "runs")
    run_dir = _run(root, "gate", "20261220-100000", 1_280)
    start = time.time()
    after_training(["gate", "shepherd"], root, "stage_probe", ["--kl", "none"], start + 3.0)
    assert time.time() - start < 20  # killed, not waited for
    assert open(os.path.join(run_dir, "argv.txt")).read() == f"{run_dir} --kl none"


def _cache_file(cache_dir: str, name: str, size: int) -> str:
    path = os.path.join(cache_dir, name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(os.urandom(size))
    return name


def test_the_compile_cache_travels_in_tars_of_its_card_and_comes_back_unchanged(tmp_path):
    cache, out, fresh = (str(tmp_path / d) for d in ("cache", "out", "fresh"))
    os.makedirs(out)
    iteration, evaluate, init, autotuned, huge = (_cache_file(cache, name, size) for name, size in (
        ("jit_iteration-a-cache", 700), ("jit_evaluate-b-cache", 500), ("jit_init-c-cache", 150),
        ("xla_gpu_per_fusion_autotune_cache_dir/fusion", 50), ("jit_huge-d-cache", 2000)))
    tars = save_compile_cache(cache, out, "NVIDIA H200", max_bytes=1400, part_bytes=1000)
    assert [os.path.basename(t) for t in tars] == ["jax_cache.0.tar", "jax_cache.1.tar"]
    kept = {iteration, evaluate, init, autotuned}  # an entry larger than a tar is left out
    assert {m for t in tars for m in tarfile.open(t).getnames()} == {"DEVICE", *kept}
    small = save_compile_cache(cache, str(tmp_path), "NVIDIA H200", max_bytes=1000)
    assert set(tarfile.open(*small).getnames()) == {"DEVICE", iteration, init, autotuned}
    since = time.time()
    assert restore_compile_cache(tars, fresh, "NVIDIA H100 80GB HBM3") == 0  # another card
    assert restore_compile_cache([*tars, str(tmp_path / "none.tar")], fresh, "NVIDIA H200") == 4
    for name in kept:
        with open(os.path.join(cache, name), "rb") as a, open(os.path.join(fresh, name), "rb") as b:
            assert a.read() == b.read()
    assert restore_compile_cache(tars, fresh, "NVIDIA H200") == 0  # entries already there kept
    assert compiled_since(fresh, since) == []  # restored entries keep their first times
    _cache_file(fresh, "jit_new-e-cache", 10)
    assert compiled_since(fresh, since) == ["jit_new"]
