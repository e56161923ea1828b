"""Checkpoint round trips of a small pytree, without training (the trainer tests cover the full
state)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from seqwm_jax import checkpoint


def _state(scale: float) -> dict:
    return {"w": scale * jnp.arange(6.0).reshape(2, 3), "step": jnp.int32(7), "empty": jnp.zeros(0)}


def test_a_run_dir_given_relative_to_the_cwd_restores(tmp_path, monkeypatch):
    # The CLI writes runs/<task>/<time>/ relative to the working directory; orbax reads
    # metadata only from absolute paths, so a relative run dir once failed to resume.
    monkeypatch.chdir(tmp_path)
    checkpoint.save("runs/job", 100, _state(2.0), {"env_steps": 100})
    restored, meta = checkpoint.restore("runs/job", _state(0.0))
    np.testing.assert_array_equal(restored["w"], _state(2.0)["w"])
    assert meta == {"env_steps": 100} and checkpoint.latest_step("runs/job") == 100


def test_a_differently_shaped_target_is_named(tmp_path):
    checkpoint.save(str(tmp_path), 1, _state(1.0), {})
    wrong = dict(_state(1.0), w=jnp.zeros((3, 2)))
    with pytest.raises(checkpoint.CheckpointError, match="w"):
        checkpoint.restore(str(tmp_path), wrong)


def test_only_the_named_fields_are_read_when_the_rest_changed_layout(tmp_path):
    # A reader of the parameters must not depend on the layout of the rest of the state.
    checkpoint.save(str(tmp_path), 3, {"agent": {"w": 2 * jnp.ones(3)}, "stats": jnp.zeros(4),
                                       "env_steps": jnp.int32(3)}, {"env_steps": 3})
    now = {"agent": {"w": jnp.zeros(3)}, "stats": {"sums": jnp.ones(2)},
           "env_steps": jnp.int32(0)}
    with pytest.raises(checkpoint.CheckpointError, match="stats"):
        checkpoint.restore(str(tmp_path), now)
    restored, meta = checkpoint.restore(str(tmp_path), now, only=("agent", "env_steps"))
    np.testing.assert_array_equal(restored["agent"]["w"], 2 * np.ones(3))
    assert int(restored["env_steps"]) == 3 and meta == {"env_steps": 3}
    np.testing.assert_array_equal(restored["stats"]["sums"], np.ones(2))  # returned as given
    wrong = dict(now, agent={"w": jnp.zeros(5)})
    with pytest.raises(checkpoint.CheckpointError, match="agent__w"):
        checkpoint.restore(str(tmp_path), wrong, only=("agent",))
