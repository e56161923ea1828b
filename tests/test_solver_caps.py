"""The solver-cap experiment: its error measures, and that it sees a cap where there is one."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.solver_caps import make_compare, one_step_errors, parse_cap, summarise


def _state(qpos, qvel, reward):
    return SimpleNamespace(data=SimpleNamespace(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel)),
                           reward=jnp.asarray(reward))


def test_parse_cap_reads_iterations_and_line_search_iterations():
    assert parse_cap("4:6") == ("newton", 4, 6) and str(parse_cap("4:6")) == "4:6"
    assert parse_cap("cg:16:6") == ("cg", 16, 6) and str(parse_cap("cg:16:6")) == "cg:16:6"
    for bad in ("4", "cg:4", "4:x"):
        with pytest.raises(ValueError, match="ITERATIONS:LS_ITERATIONS"):
            parse_cap(bad)


def test_one_step_errors_measure_the_velocity_error_against_the_steps_own_change():
    before = _state([[0.0, 0.0]], [[0.0, 0.0]], [0.0])
    ref = _state([[1.0, 0.0]], [[2.0, 0.0]], [1.0])          # the step changed v by 2
    cap = _state([[1.0, 0.5]], [[2.0, 0.2]], [0.75])         # off by 0.2 in v, 0.5 in q
    err = one_step_errors(before, ref, cap)
    np.testing.assert_allclose(err["dqvel_rel"], [0.1], rtol=1e-6)
    np.testing.assert_allclose(err["qpos_max"], [0.5])
    np.testing.assert_allclose(err["reward_abs"], [0.25])


def test_summarise_gives_quantiles_and_the_share_above_one_and_ten_percent():
    rel = np.array([[0.0, 0.005], [0.05, 0.5]])
    s = summarise({"dqvel_rel": rel, "qpos_max": rel, "reward_abs": rel})
    assert s["dqvel_rel"]["q1"] == 0.5
    assert s["dqvel_rel"]["changed"] == 0.75
    assert s["dqvel_rel"]["above_1pct"] == 0.5 and s["dqvel_rel"]["above_10pct"] == 0.25


@pytest.mark.slow
def test_a_one_iteration_cap_moves_pushboxs_next_state_from_the_defaults():
    # PushBox: the box rests on the floor, so its contacts reach the solver from the first step.
    one = parse_cap("1:1")
    compare = make_compare("pushbox", envs=2, steps=2, reference=parse_cap("4:8"), caps=[one])
    errors = jax.device_get(compare(jax.random.PRNGKey(0)))
    assert errors[one]["dqvel_rel"].shape == (2, 2)
    assert np.all(np.isfinite(errors[one]["dqvel_rel"]))
    assert np.max(errors[one]["dqvel_rel"]) > 1e-4 and np.max(errors[one]["qpos_max"]) > 0
