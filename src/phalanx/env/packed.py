"""A pytree as a few flat arrays, for cheap calls of compiled functions.

Each leaf of a pytree passed to or returned by a compiled function costs the call 1-5 us on
the host; an environment's state and step outputs have about 45 leaves, most of a single
small environment's step (bench/README.md, "Learning environments beside VMAS"). A
:class:`Packer`, made from the tree's structure, packs the leaves of each dtype into 1-D
arrays (leaves raveled and joined in tree order), a plain tuple of a few arrays, and
unpacks it again. Under vmap each packed array gets the batch axis in front; ``unpack``
keeps leading axes (on JAX or NumPy arrays alike), or with ``batch_last`` moves trailing
batch axes to the front (the layout of a lanes batch, whose arrays go in and out of its
program without a transpose).

With ``max_bytes``, no packed array is larger than that: a leaf too large for one is split
into blocks of rows (its first axis), and the pieces fill arrays of at most ``max_bytes``
in order. XLA:CPU runs a program's kernels one after the other in the calling thread only
when every buffer of the program is at most 512 bytes (otherwise through its thread
pool); a single small environment's step with every array in and out under that size costs
about half as much per call.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

#: XLA:CPU's limit [bytes] below which every buffer must stay for sequential execution
SEQUENTIAL_BYTES = 512


class Packer:
    """Packs trees of one structure (leaf shapes and dtypes) into a tuple of 1-D arrays.

    Parameters
    ----------
    example : pytree
        A tree of that structure (arrays or ``jax.ShapeDtypeStruct``, e.g. from
        ``jax.eval_shape``).
    max_bytes : int, optional
        The largest packed array [bytes] (None: one array per dtype). A leaf's rows are
        never split, so a leaf whose single row is larger keeps that row whole.
    """

    def __init__(self, example, max_bytes: int | None = None):
        leaves, self.tree = jax.tree.flatten(example)
        self.dtypes: list = []  # the dtype of each packed array
        sizes: list[int] = []
        open_: dict = {}  # dtype -> index of the array being filled
        # per leaf: its shape and its pieces (array, offset, rows start, rows stop)
        self.slots: list[tuple[tuple, list[tuple[int, int, int, int]]]] = []
        for leaf in leaves:
            dt = jnp.dtype(leaf.dtype)
            shape = tuple(leaf.shape)
            size = int(np.prod(shape, dtype=np.int64))
            cap = None if max_bytes is None else max(int(max_bytes) // dt.itemsize, 1)
            if cap is None or size <= cap or not shape:
                blocks = [(0, shape[0] if shape else 1, size)]
            else:
                row = int(np.prod(shape[1:], dtype=np.int64))
                per = max(cap // max(row, 1), 1)
                blocks = [(r, min(r + per, shape[0]), (min(r + per, shape[0]) - r) * row)
                          for r in range(0, shape[0], per)]
            pieces = []
            for r0, r1, n in blocks:
                k = open_.get(dt)
                if k is None or (cap is not None and sizes[k] + n > cap and sizes[k] > 0):
                    k = open_[dt] = len(self.dtypes)
                    self.dtypes.append(dt)
                    sizes.append(0)
                pieces.append((k, sizes[k], r0, r1))
                sizes[k] += n
            self.slots.append((shape, pieces))
        self.sizes = tuple(sizes)

    def pack(self, tree) -> tuple:
        """The tree as a tuple of 1-D arrays (traceable)."""
        parts: list[list] = [[] for _ in self.dtypes]
        for (_, pieces), leaf in zip(self.slots, jax.tree.leaves(tree), strict=True):
            for k, _, r0, r1 in pieces:
                part = leaf if len(pieces) == 1 else leaf[r0:r1]
                parts[k].append(jnp.ravel(part))
        return tuple(p[0] if len(p) == 1 else jnp.concatenate(p) for p in parts)

    def unpack(self, arrays: tuple, batch_last: bool = False):
        """The tree of a packed tuple (leading axes of the arrays lead every leaf).

        batch_last: the arrays hold the packed values on their *first* axis and batch axes
        after it (a lanes batch's layout); every leaf then gets those batch axes in front
        again, as views of NumPy arrays (no copy).
        """
        leaves = []
        for shape, pieces in self.slots:
            out = []
            for k, off, r0, r1 in pieces:
                a = arrays[k]
                block = shape if len(pieces) == 1 else (r1 - r0,) + shape[1:]
                size = int(np.prod(block, dtype=np.int64))
                if batch_last:
                    nb, nl = a.ndim - 1, len(block)
                    x = a[off:off + size].reshape(block + a.shape[1:])
                    # the batch axes to the front (for NumPy a view)
                    out.append(x.transpose(tuple(range(nl, nl + nb)) + tuple(range(nl))))
                else:
                    out.append(a[..., off:off + size].reshape(a.shape[:-1] + block))
            if len(out) == 1:
                leaves.append(out[0])
            else:
                axis = out[0].ndim - len(shape)
                cat = np.concatenate if isinstance(out[0], np.ndarray) else jnp.concatenate
                leaves.append(cat(out, axis=axis))
        return jax.tree.unflatten(self.tree, leaves)
