"""experiments/kl_figure.py on a hand-made planner_sweep record."""

import json

import pytest

from experiments import kl_figure


def _row(ms, ret, iters, **fields):
    return {**fields, "success": 1.0, "return": ret, "length": 150.0,
            "iterations_per_agent_step": iters, "ms_per_control_step": ms}


RECORD = {
    "task": "gate", "device": "cpu", "env_steps": 36000, "episodes": 4,
    "kl": [_row(10.0, 100.0, 3.0, kl_threshold=None), _row(5.0, 95.0, 1.5, kl_threshold=2.0),
           _row(8.0, 100.0, 2.4, kl_threshold=0.5)],
    "variants": [_row(20.0, -50.0, 6.0, variant="iterations=6"),
                 _row(4.0, -60.0, 1.0, variant="iterations=6,kl_threshold=20",
                      iterations=6, kl_threshold=20.0),
                 # a variant that names no threshold is a reference, not a row
                 _row(9.0, 1.0, 6.0, variant="iterations=6,kl_threshold=none",
                      iterations=6, kl_threshold=None),
                 # no reference without the stop: left out, not compared with another one
                 _row(1.0, 0.0, 1.0, variant="num_samples=64,kl_threshold=5",
                      num_samples=64, kl_threshold=5.0)],
}


def test_each_threshold_is_set_against_its_own_reference():
    rows = kl_figure.early_stop_rows(RECORD)
    assert [r["eta"] for r in rows] == [0.5, 2.0, 20.0]
    by_eta = {r["eta"]: r for r in rows}
    assert by_eta[2.0]["time_saved"] == pytest.approx(0.5)
    assert by_eta[2.0]["return_change"] == pytest.approx(-0.05)
    assert by_eta[0.5]["time_saved"] == pytest.approx(0.2)
    # the variant's reference is iterations=6 (20 ms, return -50), not the kl section's
    assert by_eta[20.0]["time_saved"] == pytest.approx(0.8)
    assert by_eta[20.0]["return_change"] == pytest.approx(-0.2)
    assert "| 2 | 1.50 | 5.00 | +50.0% | 95.0 | -5.0% | 1.00 |" in kl_figure.markdown(rows)


BENCH = {"device": "cpu", "horizon_iterations": [
    {"size": "smoke", "horizon": h, "iterations": k, "ms": float(h * k)}
    for h in (3, 1) for k in (4, 2)]}


def test_bench_rows_become_one_latency_line_per_iteration_count():
    assert kl_figure.latency_by_iterations(BENCH) == {2: [(1, 2.0), (3, 6.0)],
                                                      4: [(1, 4.0), (3, 12.0)]}


def test_cli_draws_the_figure_and_rejects_bad_input(tmp_path, capsys):
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(RECORD))
    out = tmp_path / "kl.png"
    kl_figure.main([str(path), "--out", str(out)])
    assert out.stat().st_size > 0
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps(BENCH))
    kl_figure.main([str(path), "--out", str(out), "--bench", str(bench)])
    bench.write_text(json.dumps({"device": "cpu", "latency": []}))
    with pytest.raises(ValueError, match="no horizon_iterations rows"):
        kl_figure.main([str(path), "--out", str(out), "--bench", str(bench)])
    assert "gate, cpu, 36000 steps" in capsys.readouterr().out
    with pytest.raises(ValueError, match="--labels"):
        kl_figure.main([str(path), "--labels", "a", "b", "--out", str(out)])
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({**RECORD, "kl": [], "variants": []}))
    with pytest.raises(ValueError, match="no KL-threshold row"):
        kl_figure.main([str(empty), "--out", str(out)])
