"""experiments/results_table.py on hand-made CSVs: the numbers RESULTS.md is built from."""

import csv
import gzip
import lzma
import os

import numpy as np
import pytest
from PIL import Image

from experiments import results_table as rt


def _write(path, rows):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


@pytest.fixture
def results(tmp_path):
    for k, (s1, s2) in enumerate([(0.2, 0.8), (0.4, 1.0), (0.6, 0.9)]):
        _write(tmp_path / "task_card" / f"seed{k}" / "eval.csv", [
            {"env_steps": 100, "time_s": 10 + k, "eval/success": s1, "eval/return": 10 * s1},
            {"env_steps": 200, "time_s": 20 + k, "eval/success": s2, "eval/return": 10 * s2}])
        # two iterations with finished training episodes, one past the comparison step
        _write(tmp_path / "task_card" / f"seed{k}" / "metrics.csv", [
            {"env_steps": 50, "episodes": 0, "episode_success": 0.0},
            {"env_steps": 100, "episodes": 4, "episode_success": 0.25 * k},
            {"env_steps": 150, "episodes": 4, "episode_success": 1.0},
            {"env_steps": 300, "episodes": 8, "episode_success": 1.0}])
    return str(tmp_path)


def test_mean_ci_is_the_normal_interval_over_seeds():
    mean, ci = rt.mean_ci(np.array([1.0, 2.0, 3.0]))
    assert mean == pytest.approx(2.0)
    assert ci == pytest.approx(1.96 * 1.0 / np.sqrt(3))
    assert np.isnan(rt.mean_ci(np.array([1.0]))[1])


def test_table_reports_final_mean_and_first_step_at_target(results):
    line = rt.table(rt.load_groups(results)).splitlines()[-1]
    # finals 0.8, 1.0, 0.9: mean 0.90 ± 1.96*0.1/sqrt(3) = 0.11; mean success hits 0.9 at 200
    assert line.startswith("| task_card | 3 | 200 | 21 s | 0.90 ± 0.11 |"), line
    assert "200 steps, 21 s" in line


def test_training_table_weights_episodes_up_to_the_step(results):
    # seed k by step 150: (4 * 0.25k + 4 * 1.0) / 8 episodes
    groups = rt.load_groups(results, "metrics.csv")
    rates = [rt.training_success(r, 150)[0] for r in groups["task_card"]]
    assert rates == pytest.approx([(k + 4) / 8 for k in range(3)])
    assert "| task_card | 3 | 24 |" in rt.training_table(groups, 150)
    assert "task_card" not in rt.training_table(groups, 10_000)  # no seed got that far


def test_training_table_leaves_out_seeds_with_no_episode_by_the_step(results):
    # Gate-5's 300-step episodes of 128 synchronous envs end only at step 38,400: a seed
    # with none by the step is shown as '–' and left out of the mean, not averaged as NaN.
    groups = rt.load_groups(results, "metrics.csv")
    runs = [[{**row, "episodes": 0} if row["env_steps"] <= 150 else row for row in run]
            for run in groups["task_card"]]
    assert "| task_card | 3 | 0 | – | –, –, – |" in rt.training_table({"task_card": runs}, 150)
    runs[2] = groups["task_card"][2]
    assert "| task_card | 3 | 8 | 0.75 | –, –, 0.75 |" in rt.training_table(
        {"task_card": runs}, 150)


@pytest.mark.parametrize("compressed", [gzip.open, lzma.open])
def test_compressed_metrics_read_as_the_plain_csv(results, compressed):
    plain = rt.load_groups(results, "metrics.csv")
    seed0 = os.path.join(results, "task_card", "seed0", "metrics.csv")
    suffix = ".gz" if compressed is gzip.open else ".xz"
    with open(seed0, "rb") as f, compressed(seed0 + suffix, "wb") as g:
        g.write(f.read())
    os.remove(seed0)
    assert rt.load_groups(results, "metrics.csv") == plain


def test_late_table_counts_the_seeds_stuck_in_the_last_third(results):
    # last third of 300 steps = (200, 300]: every seed's episodes there succeed (1.0)
    groups = rt.load_groups(results, "metrics.csv")
    assert "| task_card | 200–300 | 0 of 3 | 1.00, 1.00, 1.00 |" in rt.late_table(groups)
    assert "| task_card | 200–300 | 3 of 3 |" in rt.late_table(groups, threshold=1.5)


def test_late_table_does_not_count_a_seed_without_episodes_there_as_stuck(results):
    # Synchronous 150-step episodes end only every 19,200 env steps on Gate: a last third
    # with no finished episode says nothing about the seed.
    groups = rt.load_groups(results, "metrics.csv")
    runs = [[r for r in run if r["env_steps"] != 300] + [{"env_steps": 300, "episodes": 0}]
            for run in groups["task_card"]]
    runs[0] = groups["task_card"][0]
    assert "| task_card | 200–300 | 0 of 1 | 1.00, –, – |" in rt.late_table({"task_card": runs})
    runs[0] = runs[1]
    assert "| task_card | 200–300 | no episode ended | –, –, – |" in rt.late_table(
        {"task_card": runs})


def test_terms_table_weights_each_window_by_its_episodes(tmp_path):
    rows = [{"env_steps": 100, "episodes": 1, "episode_return": 1.0, "episode_success": 0.0,
             "episode_terms/collision": -4.0},
            {"env_steps": 200, "episodes": 3, "episode_return": 5.0, "episode_success": 1.0,
             "episode_terms/collision": 0.0},
            {"env_steps": 300, "episodes": 2, "episode_return": 9.0, "episode_success": 1.0,
             "episode_terms/collision": -1.0}]
    w = rt.window_means(rows, 0, 200)
    assert w["episodes"] == 4 and w["episode_terms/collision"] == pytest.approx(-1.0)
    assert w["episode_return"] == pytest.approx(4.0)
    table = rt.terms_table([rows], parts=3)
    assert "| seed | env steps | episodes | return | success | collision |" in table
    assert "| 0 | 200–300 | 2 | 9.00 | 1.00 | -1.00 |" in table


def test_arms_table_pools_settings_and_counts_seeds_below_half(results, tmp_path):
    _write(tmp_path / "other" / "seed0" / "eval.csv", [
        {"env_steps": 100, "time_s": 5, "eval/success": 0.0, "eval/return": 0.0}])
    groups = rt.load_groups(results)
    arms = [rt.parse_arm("n=1=task_card,other"), rt.parse_arm("card=task_card")]
    assert arms[0] == ("n=1", ["task_card", "other"])
    lines = rt.arms_table(groups, arms, [100, 200]).splitlines()
    # step 100: 0.2, 0.4, 0.6 and 0.0 -> mean 0.30, three below 0.5; "other" has no step 200
    assert lines[2] == "| n=1 | task_card, other | 4 | 0.30 (3 of 4) | – |"
    assert lines[3] == "| card | task_card | 3 | 0.40 (2 of 3) | 0.90 (0 of 3) |"
    with pytest.raises(ValueError, match="LABEL=SETTING"):
        rt.parse_arm("task_card")
    with pytest.raises(ValueError, match="no results for"):
        rt.arms_table(groups, [("x", ["missing"])], [100])


def test_compare_figure_draws_the_arms_and_refuses_unaligned_seeds(results, tmp_path):
    _write(tmp_path / "other" / "seed0" / "eval.csv", [
        {"env_steps": 150, "time_s": 5, "eval/success": 0.0, "eval/return": 0.0}])
    groups = rt.load_groups(results)
    path = str(tmp_path / "figs" / "a_vs_b.png")
    rt.compare_figure(groups, [("a", ["task_card"]), ("b", ["other"])], path)
    with Image.open(path) as image:  # saved with a palette (seqwm_jax.logger.save_figure)
        assert image.format == "PNG" and image.mode == "P" and image.size == (900, 600)
        assert len(image.getcolors(256)) > 8  # the curves' colours and grey lines survive
    with pytest.raises(ValueError, match="different steps"):  # 150 against 100: not poolable
        rt.compare_figure(groups, [("a", ["task_card", "other"])], path)
    with pytest.raises(ValueError, match="no results for"):
        rt.compare_figure(groups, [("x", ["missing"])], path)
