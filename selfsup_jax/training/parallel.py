"""Data parallelism with `jax.sharding`: a 1-D mesh over devices, batch on 'data', params replicated."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def make_mesh(num_devices: int = 0) -> Mesh:
    """Mesh over the first `num_devices` devices (0 = all of them), one axis named 'data'."""
    devices = jax.devices()
    if num_devices < 0 or num_devices > len(devices):
        raise ValueError(
            f"config field 'train.num_devices' = {num_devices}: must be 0 (all) or between 1 and the "
            f"{len(devices)} available devices"
        )
    return Mesh(np.asarray(devices[: num_devices or len(devices)]), (DATA_AXIS,))


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    """The batch is split evenly over the devices; anything else is a configuration error."""
    count = mesh.devices.size
    if batch_size < 1 or batch_size % count:
        raise ValueError(
            f"config field 'train.batch_size' = {batch_size} must be a positive multiple of the number "
            f"of devices ({count}) for data-parallel training; change the batch size or set "
            f"train.num_devices"
        )


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over 'data', other axes whole."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Places a host batch (pytree of arrays with a leading batch axis) on the mesh."""
    leaves = jax.tree.leaves(batch)
    if leaves:
        check_batch_size(int(np.shape(leaves[0])[0]), mesh)
    return jax.device_put(batch, batch_sharding(mesh))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places a pytree (state, params) on every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))
