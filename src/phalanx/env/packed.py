"""A pytree as one flat array per dtype, for cheap calls of compiled functions.

Each leaf of a pytree passed to or returned by a compiled function costs the call 1-5 us on
the host; an environment's state and step outputs have about 45 leaves, most of a single
small environment's step (bench/README.md, "Learning environments beside VMAS"). A
:class:`Packer`, made from the tree's structure, packs every leaf of one dtype into one
1-D array (leaves raveled and joined in tree order), a plain tuple of a few arrays, and
unpacks it again. Under vmap each packed array gets the batch axis in front; ``unpack``
keeps leading axes (on JAX or NumPy arrays alike).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class Packer:
    """Packs trees of one structure (leaf shapes and dtypes) into a tuple of 1-D arrays.

    Parameters
    ----------
    example : pytree
        A tree of that structure (arrays or ``jax.ShapeDtypeStruct``, e.g. from
        ``jax.eval_shape``).
    """

    def __init__(self, example):
        leaves, self.tree = jax.tree.flatten(example)
        self.dtypes: list = []
        sizes: list[int] = []
        self.slots: list[tuple[int, int, tuple]] = []  # (array, offset, shape) per leaf
        for leaf in leaves:
            dt = jnp.dtype(leaf.dtype)
            if dt not in self.dtypes:
                self.dtypes.append(dt)
                sizes.append(0)
            k = self.dtypes.index(dt)
            shape = tuple(leaf.shape)
            self.slots.append((k, sizes[k], shape))
            sizes[k] += int(np.prod(shape, dtype=np.int64))
        self.sizes = tuple(sizes)

    def pack(self, tree) -> tuple:
        """The tree as a tuple of 1-D arrays, one per dtype (traceable)."""
        parts: list[list] = [[] for _ in self.dtypes]
        for (k, _, _), leaf in zip(self.slots, jax.tree.leaves(tree), strict=True):
            parts[k].append(jnp.ravel(leaf))
        return tuple(p[0] if len(p) == 1 else jnp.concatenate(p) for p in parts)

    def unpack(self, arrays: tuple):
        """The tree of a packed tuple (leading axes of the arrays lead every leaf)."""
        leaves = []
        for k, off, shape in self.slots:
            a = arrays[k]
            size = int(np.prod(shape, dtype=np.int64))
            leaves.append(a[..., off:off + size].reshape(a.shape[:-1] + shape))
        return jax.tree.unflatten(self.tree, leaves)
