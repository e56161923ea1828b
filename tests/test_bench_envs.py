"""The env benchmark's memory floor: the bytes of one env's physics state."""

import jax.numpy as jnp

from experiments.bench.envs import data_bytes_per_env


def test_data_bytes_per_env_counts_every_array_leaf_once_per_env():
    batch = 4
    data = {"qpos": jnp.zeros((batch, 7)),                     # 28 bytes per env
            "contact": {"dist": jnp.zeros((batch, 3), jnp.int8),  # 3
                        "frame": jnp.zeros((batch, 3, 3, 3))},    # 108
            "unused": None}
    assert data_bytes_per_env(data, batch) == 28 + 3 + 108
