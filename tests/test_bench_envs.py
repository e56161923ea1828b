"""The env benchmark's memory floor (the bytes of one env's physics state), its profile and its
overrides."""

import os

import jax
import jax.numpy as jnp

from experiments.bench.envs import data_bytes_per_env, parse_overrides, profile_rollout


def test_data_bytes_per_env_counts_every_array_leaf_once_per_env():
    batch = 4
    data = {"qpos": jnp.zeros((batch, 7)),                     # 28 bytes per env
            "contact": {"dist": jnp.zeros((batch, 3), jnp.int8),  # 3
                        "frame": jnp.zeros((batch, 3, 3, 3))},    # 108
            "unused": None}
    assert data_bytes_per_env(data, batch) == 28 + 3 + 108


def test_a_profiled_rollout_counts_its_instructions_by_mjx_stage(tmp_path):
    def rollout(state, key):  # a physics-step stand-in with two of MJX's named stages
        with jax.named_scope("fwd_position"):
            state = jnp.sin(state) * 2.0
        with jax.named_scope("solve"):
            state = jax.lax.fori_loop(0, 4, lambda i, x: jnp.tanh(x) + i, state)
        return state, state.sum()

    out = profile_rollout(jax.jit(rollout), jnp.ones(8), jax.random.PRNGKey(0), str(tmp_path))
    assert set(out["census"]) >= {"fwd_position", "solve", "total"}
    assert out["census"]["solve"] >= 4  # the loop's body, every trip counted
    assert os.path.exists(tmp_path / "rollout.hlo.txt")
    assert out["stages"] == {}  # no device trace on a CPU: only the census is filled


def test_parse_overrides_splits_variants_on_top_level_commas():
    assert parse_overrides(["ls_iterations=3,solver=cg", "n=2.5,box_mass_range=(5.0, 7.0)"]) == {
        "ls_iterations": 3, "solver": "cg", "n": 2.5, "box_mass_range": (5.0, 7.0)}
