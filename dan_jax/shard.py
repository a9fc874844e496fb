"""Spread a population of arms over devices with JAX's own sharding.

The batched closed loop is already a function of arrays with a leading arm axis;
placing those arrays on a 1-D device mesh along that axis (``NamedSharding`` with
``PartitionSpec("arms")``) makes XLA partition the whole compiled program — physics,
safety, learning — with no communication between devices, because arms never
interact. Leaves without an arm axis (shared params, unbatched model fields) are
replicated.

Several processes (hosts) work the same way once ``jax.distributed.initialize()`` has
run in each: ``jax.devices()`` then lists every process's devices, :func:`arm_mesh`
spans them all, and every process runs the same program on the arms its own devices
hold. An array on such a mesh is global: no process holds all of it, so :func:`put`
builds it from what each process has (the whole tree, the same everywhere, or only its
own arms with ``process_local=True``), and results are read per process from
``x.addressable_shards`` (or gathered, ``jax.experimental.multihost_utils``).
``tests/test_multiprocess.py`` runs two processes and gets the one-process result bit
for bit.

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

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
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


def _local(rollout: Callable, mesh: Mesh, model_axes: Any = 0, params_axes: Any = None) -> Callable:
    """``rollout(states, models, params, n_steps)`` over a batch of arms, run by every device
    of ``mesh`` on its own arms (``jax.shard_map``; ``n_steps`` static).

    ``rollout`` takes and returns arrays with a leading arm axis (records too), e.g.
    :func:`dan_jax.loop.batched_rollout`'s compacted rollout; it sees ``arms / devices`` arms, so
    anything it does across its batch (the compacted learner updates) stays on one device.
    """
    in_specs = (PartitionSpec(AXIS), specs(model_axes), specs(params_axes))

    def run(states, models, params, n_steps: int):
        body = lambda s, m, p: rollout(s, m, p, n_steps)  # noqa: E731
        return jax.shard_map(body, mesh=mesh, in_specs=in_specs, out_specs=PartitionSpec(AXIS), check_vma=False)(
            states, models, params
        )

    return run


def put(tree: Any, mesh: Mesh, axes: Any = 0, *, process_local: bool = False):
    """Place ``tree`` with its leading (arm) axis split over ``mesh``.

    ``axes`` is an ``in_axes``-style prefix pytree: ``0`` where a leaf has an arm
    axis, ``None`` where it is shared (replicated); zero-size leaves are replicated
    too. The arm count must be a multiple of the number of devices.

    On a mesh spanning several processes every process calls ``put`` with the same
    ``tree`` (every arm; shared leaves must be equal everywhere, which is not checked),
    and each one places the rows its own devices hold. With ``process_local=True``
    each process passes only its own arms instead, the rows its devices of ``mesh``
    hold, in their order (:func:`process_rows`); the arm axis of the result is then
    the processes' rows together. Leaves already spread over processes (what a rollout on
    the mesh returns) keep their rows. On a mesh of this process's devices only (one
    process, the usual case) ``process_local`` changes nothing.
    """
    n_dev = mesh.devices.size
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    repl = NamedSharding(mesh, PartitionSpec())
    if split.is_fully_addressable:

        def one(ax, x):
            # zero-size leaves (MJX data has several) are replicated: XLA returns them so, and a
            # state whose layout changed after one call would make the next call compile again
            if ax is None or not hasattr(x, "shape") or np.ndim(x) == 0 or np.size(x) == 0:
                return jax.device_put(x, repl)
            if x.shape[0] % n_dev:
                raise ValueError(f"arm axis of size {x.shape[0]} is not a multiple of {n_dev} devices")
            return jax.device_put(x, split)

    else:
        # device_put refuses an array already on this process's device (what jit and
        # loop.init return) for a sharding other processes share, and checks NumPy input
        # for equality across processes with one collective per leaf; building every leaf
        # from host data with make_array_from_process_local_data needs neither.
        n_local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
        n_proc = len({d.process_index for d in mesh.devices.flat})

        def one(ax, x):
            if isinstance(x, jax.Array) and not x.is_fully_addressable:  # already global: a rollout's output
                return jax.device_put(x, split if ax is not None and x.ndim and x.size else repl)
            key = _is_key(x)
            host = np.asarray(jax.random.key_data(x) if key else jnp.asarray(x))
            shape = jnp.shape(x)  # a key array's own shape, without its key data's trailing axis
            arms = ax is not None and len(shape) > 0
            global_shape = (host.shape[0] * n_proc,) + host.shape[1:] if arms and process_local else host.shape
            if arms and math.prod(shape) == 0:  # replicated, as on one process
                host, arms = np.zeros(global_shape, host.dtype), False
            per = n_local if process_local else n_dev
            if arms and host.shape[0] % per:
                raise ValueError(f"arm axis of size {host.shape[0]} is not a multiple of {per} devices")
            out = jax.make_array_from_process_local_data(split if arms else repl, host, global_shape)
            return jax.random.wrap_key_data(out, impl=jax.random.key_impl(x)) if key else out

    def place(ax, sub):
        return jax.tree.map(lambda x: one(ax, x), sub)

    if axes == 0 or axes is None:
        return place(axes, tree)
    return jax.tree.map(place, axes, tree, is_leaf=lambda a: a is None or isinstance(a, int))


def process_rows(n_arms: int, mesh: Mesh) -> slice:
    """The rows of an arm axis of ``n_arms`` that this process's devices of ``mesh`` hold
    (what it passes to ``put(..., process_local=True)``)."""
    n_dev = mesh.devices.size
    if n_arms % n_dev:
        raise ValueError(f"{n_arms} arms are not a multiple of {n_dev} devices")
    at = [i for i, d in enumerate(mesh.devices.flat) if d.process_index == jax.process_index()]
    if not at or at[-1] - at[0] + 1 != len(at):
        raise ValueError("this process's devices are not one contiguous run of the mesh")
    per = n_arms // n_dev
    return slice(at[0] * per, (at[-1] + 1) * per)


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
