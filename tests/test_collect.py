"""experiments/collect.py and the logger's output: what a committed setting holds."""

import gzip
import json
import math
import os

import numpy as np
import pytest

from experiments import collect
from experiments import results_table as rt
from seqwm_jax.logger import CsvLog, Logger, format_cell, read_csv


def test_format_cell_writes_integers_exactly_and_float32_to_7_digits():
    assert format_cell(3_000_000) == "3000000"
    assert format_cell(12_345_678.0) == "12345678"  # env steps past 1e7 are not 1.23e+07
    assert format_cell(np.float32(95.0)) == "95"
    value = np.float32(-0.123456789)
    assert format_cell(value) == "-0.1234568"
    assert float(format_cell(value)) == pytest.approx(value, rel=5e-7)  # half the 7th digit
    assert format_cell(float("nan")) == "nan" and format_cell(float("-inf")) == "-inf"


@pytest.fixture
def run(tmp_path):
    """A two-seed run as the trainer writes it (17-digit floats, as logs before format_cell)."""
    run_dir = tmp_path / "run"
    os.makedirs(run_dir)
    (run_dir / "config.json").write_text('{"task": "gate"}')
    (run_dir / "scripted_seeding.json").write_text('{"scripted_fraction": 0.5}')
    for k in range(2):
        os.makedirs(run_dir / f"seed{k}")
        (run_dir / f"seed{k}" / "eval.csv").write_text(
            "env_steps,time_s,eval/success\r\n"
            f"100,12.345678901234567,{0.1 * (k + 1)!r}\r\n")
        (run_dir / f"seed{k}" / "metrics.csv").write_text(
            "env_steps,time_s,episodes,episode_success\r\n"
            "50,1.0000000000000002,0,\r\n"
            f"100,2.718281828459045,4,{math.pi / (k + 1)!r}\r\n")
    return str(run_dir)


def test_collect_files_every_seed_compressed_with_the_values_kept(run, tmp_path):
    setting = str(tmp_path / "results" / "gate_test")
    written = collect.collect(run, setting)
    assert [os.path.basename(d) for d in written] == ["seed0", "seed1"]
    assert sorted(f for f in os.listdir(setting) if f.endswith(".json")) == [
        "config.json", "scripted_seeding.json"]
    groups = rt.load_groups(str(tmp_path / "results"), "metrics.csv")
    rows = groups["gate_test"][1]
    assert rows[0] == {"env_steps": 50.0, "time_s": 1.0, "episodes": 0.0}  # blank cell stays out
    assert rows[1]["episode_success"] == pytest.approx(math.pi / 2, rel=5e-7)
    original = read_csv(os.path.join(run, "seed1", "metrics.csv"))
    assert [set(r) for r in rows] == [set(r) for r in original]


def test_collect_is_byte_stable_and_reformat_leaves_collected_files_alone(run, tmp_path):
    results = str(tmp_path / "results")
    setting = os.path.join(results, "gate_test")
    collect.collect(run, setting)
    xz = os.path.join(setting, "seed0", "metrics.csv.xz")
    with open(xz, "rb") as f:
        first = f.read()
    collect.collect(run, setting)
    with open(xz, "rb") as f:
        assert f.read() == first  # no time stamp in the xz stream
    assert collect.reformat(results) == 0


def test_reformat_rewrites_a_gzipped_log_as_xz_with_the_same_text(run, tmp_path):
    results = str(tmp_path / "results")
    seed0 = os.path.join(results, "gate_test", "seed0")
    collect.collect(run, os.path.dirname(seed0))
    xz = os.path.join(seed0, "metrics.csv.xz")
    with open(xz, "rb") as f:
        filed = f.read()
    text = collect.read_text(xz)
    with gzip.open(os.path.join(seed0, "metrics.csv.gz"), "wt", newline="") as f:
        f.write(text)  # how logs were filed before the xz form
    os.remove(xz)
    assert collect.reformat(results) == 1
    assert sorted(os.listdir(seed0)) == ["eval.csv", "metrics.csv.xz"]
    with open(xz, "rb") as f:
        assert f.read() == filed


def test_collect_leaves_out_records_of_an_earlier_checkpoint(run, tmp_path, capsys):
    # A run resumed from 50 to 100 env steps keeps the records measured at its 50-step end.
    records = {"value_error_seed0.json": {"env_steps": 50, "success": 0.9},
               "value_error_seed1.json": {"env_steps": 100, "success": 0.8},
               "reward_model.json": {"env_steps": [100, 50]},  # one per seed: the fewest
               "planner_sweep.json": {"env_steps": -1}}  # a random team: no checkpoint
    for name, record in records.items():
        (tmp_path / "run" / name).write_text(json.dumps(record))
    setting = str(tmp_path / "results" / "gate_test")
    collect.collect(run, setting)
    assert sorted(f for f in os.listdir(setting) if f.endswith(".json")) == [
        "config.json", "planner_sweep.json", "scripted_seeding.json", "value_error_seed1.json"]
    out = capsys.readouterr().out
    assert "reward_model.json" in out and "value_error_seed0.json" in out
    assert "before 100 env steps" in out


def test_logger_rows_need_no_reformatting(tmp_path):
    path = str(tmp_path / "metrics.csv")
    log = CsvLog(path)
    log.write({"env_steps": 80, "time_s": 101.76319479942322, "loss": np.float32(0.1)})
    with open(path, newline="") as f:
        text = f.read()
    assert text == "env_steps,time_s,loss\r\n80,101.7632,0.1\r\n"
    assert collect.reformatted(text) == text


def test_logger_keeps_nan_episode_means_in_the_csv_and_out_of_tensorboard(tmp_path, caplog):
    # No episode ended in the iteration: its episode means are NaN.
    log = Logger(str(tmp_path), total_env_steps=100, progress=False)
    log.log(10, {"loss": 0.5, "episode_return": float("nan")})
    log.close()
    assert "NaN or Inf" not in caplog.text
    (row,) = read_csv(str(tmp_path / "metrics.csv"))
    assert row["loss"] == 0.5 and np.isnan(row["episode_return"])


def test_a_one_seed_run_is_filed_as_seed0(tmp_path):
    run_dir = tmp_path / "run"  # one seed: the trainer logs into the run dir itself
    os.makedirs(run_dir)
    (run_dir / "config.json").write_text("{}")
    (run_dir / "eval.csv").write_text("env_steps,eval/success\r\n100,0.5\r\n")
    written = collect.collect(str(run_dir), str(tmp_path / "results" / "one"))
    assert [os.path.basename(d) for d in written] == ["seed0"]
    assert os.listdir(written[0]) == ["eval.csv"]  # no metrics.csv in this run


def test_main_refuses_to_overwrite_a_setting(run, tmp_path):
    results = str(tmp_path / "results")
    collect.main([run, "gate_test", "--results", results])
    with pytest.raises(SystemExit):
        collect.main([run, "gate_test", "--results", results])
    collect.main([run, "gate_test", "--results", results, "--force"])
