"""A pytree held as a few flat buffers, one per dtype: cheap to pass in and out of ``jit``.

On a CPU a jitted call pays per output leaf: every returned array becomes its own Python
object. The controller's state has 41 leaves; returning it costs about 0.2 ms, more than
the control law itself (see docs/robot.md). A :class:`Layout` records where each leaf of
a pytree lives in one 1-D buffer per dtype, so a jitted function can take and return the
buffers and unpack them inside. Packing only slices, reshapes and concatenates, so every
value is bit for bit the same. PRNG key arrays are stored as their key data (``uint32``)
and rewrapped with their own implementation.

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import packing
    >>> tree = {"w": jnp.ones((2, 3)), "n": jnp.int32(7), "key": jax.random.key(0)}
    >>> layout = packing.Layout.of(tree)
    >>> bufs = layout.pack(tree)
    >>> [(str(b.dtype), b.shape) for b in bufs]
    [('float32', (6,)), ('int32', (1,)), ('uint32', (2,))]
    >>> int(layout.unpack(bufs)["n"])
    7
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _is_key(x) -> bool:
    return jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


@dataclasses.dataclass(frozen=True)
class _Leaf:
    group: int  # index of the buffer (dtype) the leaf lives in
    offset: int
    shape: tuple
    impl: Any  # PRNG implementation of a key leaf, else None


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each leaf of one pytree structure lives in the per-dtype buffers (hashable: a static argument).

    Attributes:
      treedef: the pytree structure.
      dtypes: one buffer per dtype, in this order (dtype names, sorted).
      sizes: elements per buffer.
      leaves: each leaf's buffer, offset, shape and (for keys) PRNG implementation.
    """

    treedef: Any
    dtypes: tuple
    sizes: tuple
    leaves: tuple

    @classmethod
    def of(cls, tree) -> Layout:
        """The layout of ``tree`` (arrays, NumPy arrays, scalars, or ``jax.ShapeDtypeStruct`` leaves other than keys)."""
        flat, treedef = jax.tree.flatten(tree)
        specs = []
        for x in flat:
            x = x if hasattr(x, "dtype") and hasattr(x, "shape") else jnp.asarray(x)
            if _is_key(x):
                if not isinstance(x, jax.Array):
                    raise ValueError("a PRNG key leaf must be a key array (its implementation is read from it)")
                data = jax.eval_shape(jax.random.key_data, x)
                specs.append((str(data.dtype), tuple(data.shape), jax.random.key_impl(x)))
            else:
                specs.append((str(jnp.dtype(x.dtype)), tuple(x.shape), None))
        dtypes = tuple(sorted({d for d, _, _ in specs}))
        sizes = [0] * len(dtypes)
        leaves = []
        for d, shape, impl in specs:
            g = dtypes.index(d)
            leaves.append(_Leaf(g, sizes[g], shape, impl))
            sizes[g] += math.prod(shape)
        return cls(treedef, dtypes, tuple(sizes), tuple(leaves))

    def pack(self, tree) -> tuple:
        """The buffers of ``tree`` (traceable; ``tree`` must have this layout)."""
        flat = jax.tree.leaves(tree)
        if len(flat) != len(self.leaves):
            raise ValueError(f"the tree has {len(flat)} leaves, the layout {len(self.leaves)}")
        parts = [[] for _ in self.dtypes]
        for x, leaf in zip(flat, self.leaves):
            x = jax.random.key_data(x) if leaf.impl is not None else jnp.asarray(x)
            if tuple(x.shape) != leaf.shape or str(x.dtype) != self.dtypes[leaf.group]:
                raise ValueError(
                    f"leaf of shape {x.shape} and dtype {x.dtype} where the layout has {leaf.shape} "
                    f"{self.dtypes[leaf.group]}"
                )
            parts[leaf.group].append(jnp.ravel(x))
        return tuple(jnp.concatenate(p) if p else jnp.zeros((0,), d) for p, d in zip(parts, self.dtypes, strict=True))

    def unpack(self, buffers):
        """The tree back from its buffers (traceable; NumPy buffers give NumPy leaves, without keys)."""
        out = []
        for leaf in self.leaves:
            n = math.prod(leaf.shape)
            x = buffers[leaf.group][leaf.offset : leaf.offset + n].reshape(leaf.shape)
            out.append(jax.random.wrap_key_data(x, impl=leaf.impl) if leaf.impl is not None else x)
        return jax.tree.unflatten(self.treedef, out)

    def host(self, buffers):
        """:meth:`unpack` on host copies of the buffers: NumPy leaves (a key leaf keeps its key data)."""
        bufs = [np.asarray(b) for b in buffers]
        out = []
        for leaf in self.leaves:
            n = math.prod(leaf.shape)
            out.append(bufs[leaf.group][leaf.offset : leaf.offset + n].reshape(leaf.shape))
        return jax.tree.unflatten(self.treedef, out)


__all__ = ["Layout"]
