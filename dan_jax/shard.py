"""Spread a population of arms over devices with JAX's own sharding.

The batched closed loop is already a function of arrays with a leading arm axis;
placing those arrays on a 1-D device mesh along that axis (``NamedSharding`` with
``PartitionSpec("arms")``) makes XLA partition the whole compiled program — physics,
safety, learning — with no communication between devices, because arms never
interact. Leaves without an arm axis (shared params, unbatched model fields) are
replicated. Several hosts work the same way once ``jax.distributed.initialize()``
has run on each: ``jax.devices()`` then lists every host's devices.

Example::

    mesh = shard.arm_mesh()                     # all devices
    state = shard.put(state, mesh)              # arm axis split over devices
    models = shard.put(models, mesh, axes)      # only batched fields split
    state, rec = fn(state, models, params, n)   # the same compiled rollout
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "arms"


def arm_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"arms"`` over ``devices`` (default: all, every host)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (AXIS,))


def put(tree: Any, mesh: Mesh, axes: Any = 0):
    """Place ``tree`` with its leading (arm) axis split over ``mesh``.

    ``axes`` is an ``in_axes``-style prefix pytree: ``0`` where a leaf has an arm
    axis, ``None`` where it is shared (replicated). The arm count must be a
    multiple of the number of devices.
    """
    n_dev = mesh.devices.size
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    repl = NamedSharding(mesh, PartitionSpec())

    def place(ax, sub):
        def one(x):
            if ax is None or not hasattr(x, "shape") or np.ndim(x) == 0:
                return jax.device_put(x, repl)
            if x.shape[0] % n_dev:
                raise ValueError(f"arm axis of size {x.shape[0]} is not a multiple of {n_dev} devices")
            return jax.device_put(x, split)

        return jax.tree.map(one, sub)

    if axes == 0 or axes is None:
        return place(axes, tree)
    return jax.tree.map(place, axes, tree, is_leaf=lambda a: a is None or isinstance(a, int))
