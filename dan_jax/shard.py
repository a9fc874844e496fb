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

With compacted learner updates (``LoopConfig.update_slots``) the batch-level gather of
pending arms spans every arm, so XLA's partitioner moves learner state between devices
on every block (64 arms learning on 2 CPU host devices: 319 s per 7,500-step window, against
219 s idle for the per-device loop, docs/scaling.md). ``loop.batched_rollout(..., mesh=mesh)`` runs the rollout under
``jax.shard_map`` instead (:func:`local`): each device loops over its own arms with
``update_slots`` slots of its own, and nothing crosses devices.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "arms"


def arm_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"arms"`` over ``devices`` (default: all, every host)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (AXIS,))


def specs(axes: Any):
    """``in_axes``-style prefix (``0`` / ``None``) -> ``PartitionSpec`` prefix over the arm axis."""
    return jax.tree.map(
        lambda a: PartitionSpec() if a is None else PartitionSpec(AXIS), axes, is_leaf=lambda a: a is None
    )


def local(rollout: Callable, mesh: Mesh, model_axes: Any = 0, params_axes: Any = None) -> Callable:
    """``rollout(states, models, params, n_steps)`` over a batch of arms, run by every device
    of ``mesh`` on its own arms (``jax.shard_map``; ``n_steps`` static).

    ``rollout`` takes and returns arrays with a leading arm axis (records too), e.g.
    :func:`dan_jax.loop.make_batched_rollout`; it sees ``arms / devices`` arms, so
    anything it does across its batch (the compacted learner updates) stays on one device.
    """
    in_specs = (PartitionSpec(AXIS), specs(model_axes), specs(params_axes))

    def run(states, models, params, n_steps: int):
        body = lambda s, m, p: rollout(s, m, p, n_steps)  # noqa: E731
        return jax.shard_map(body, mesh=mesh, in_specs=in_specs, out_specs=PartitionSpec(AXIS), check_vma=False)(
            states, models, params
        )

    return run


def put(tree: Any, mesh: Mesh, axes: Any = 0):
    """Place ``tree`` with its leading (arm) axis split over ``mesh``.

    ``axes`` is an ``in_axes``-style prefix pytree: ``0`` where a leaf has an arm
    axis, ``None`` where it is shared (replicated); zero-size leaves are replicated
    too. The arm count must be a multiple of the number of devices.
    """
    n_dev = mesh.devices.size
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    repl = NamedSharding(mesh, PartitionSpec())

    def place(ax, sub):
        def one(x):
            # zero-size leaves (MJX data has several) are replicated: XLA returns them so, and a
            # state whose layout changed after one call would make the next call compile again
            if ax is None or not hasattr(x, "shape") or np.ndim(x) == 0 or np.size(x) == 0:
                return jax.device_put(x, repl)
            if x.shape[0] % n_dev:
                raise ValueError(f"arm axis of size {x.shape[0]} is not a multiple of {n_dev} devices")
            return jax.device_put(x, split)

        return jax.tree.map(one, sub)

    if axes == 0 or axes is None:
        return place(axes, tree)
    return jax.tree.map(place, axes, tree, is_leaf=lambda a: a is None or isinstance(a, int))
