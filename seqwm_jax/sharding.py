"""Data-parallel placement of the training state over a device mesh (``jax.sharding``).

One mesh axis, ``"data"``. Environments, planner states, episode accumulators and the replay
buffer are split along the env axis; parameters, optimizer states, PRNG keys and counters are
replicated. Replay batches are split along the batch axis, so XLA's SPMD partitioner computes
each device's share of the loss and all-reduces (averages) the gradients before every
optimizer step — the update is the same function of the global batch on any number of
devices. One device is the same code path with a mesh of one.

Several hosts: call ``jax.distributed.initialize()`` before building the trainer, so that
``jax.devices()`` lists every host's devices (not exercised by the tests).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "data"


def make_mesh(num_devices: int = 0) -> Mesh:
    """A 1-D mesh over the first ``num_devices`` devices (0 = all)."""
    devices = jax.devices()
    if num_devices < 0 or num_devices > len(devices):
        raise ValueError(f"TrainConfig.devices must be in [0, {len(devices)}] (0 = all), "
                         f"got {num_devices}")
    return Mesh(np.array(devices[: num_devices or len(devices)]), (AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def split_axis(mesh: Mesh, axis: int) -> NamedSharding:
    """Shards dimension ``axis`` over the mesh, replicates the rest."""
    return NamedSharding(mesh, P(*([None] * axis), AXIS))


def tree_shardings(tree: Any, mesh: Mesh, axis: int | None) -> Any:
    """One sharding per leaf: split along ``axis`` (scalars replicated), or all replicated."""
    def one(leaf: Any) -> NamedSharding:
        if axis is None or np.ndim(leaf) <= axis:
            return replicated(mesh)
        return split_axis(mesh, axis)

    return jax.tree.map(one, tree)


def check_divisible(name: str, size: int, mesh: Mesh) -> None:
    count = mesh.devices.size
    if size % count:
        raise ValueError(f"{name} ({size}) must be a multiple of the number of devices "
                         f"({count}) for data-parallel training")
