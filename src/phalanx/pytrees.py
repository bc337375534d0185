"""Pytree structures that tell node classes apart, for static arguments and cache keys.

``PyTreeDef`` equality does not compare the class of a node registered with
``jax.tree_util.register_dataclass``: a user's subclass of a controller that keeps its
parent's fields and overrides ``step`` has a treedef equal to its parent's. A treedef alone
as a ``jax.jit`` static argument, a cache key or a grouping key would then hand the
subclass its parent's compiled program, or stack the two into one batch. :class:`Structure`
is the treedef together with the class of every node, compared on both.
"""

from __future__ import annotations


class Structure:
    """A pytree's treedef (``tree``) and the classes of its nodes (``types``, depth first),
    hashable and compared on both."""

    __slots__ = ("tree", "types")

    def __init__(self, tree):
        self.tree = tree
        types, todo = [], [tree]
        while todo:
            t = todo.pop()
            data = t.node_data()
            if data is not None:
                types.append(data[0])
            todo.extend(t.children())
        self.types = tuple(types)

    def __eq__(self, other) -> bool:
        return (isinstance(other, Structure) and self.types == other.types
                and self.tree == other.tree)

    def __hash__(self) -> int:
        return hash((self.types, self.tree))

    def __repr__(self) -> str:
        return f"Structure({self.tree})"


def structure(tree) -> Structure:
    """The :class:`Structure` of a pytree."""
    import jax

    return Structure(jax.tree.structure(tree))


def flatten(tree) -> tuple[list, Structure]:
    """``jax.tree.flatten`` with the :class:`Structure` in place of the treedef."""
    import jax

    leaves, treedef = jax.tree.flatten(tree)
    return leaves, Structure(treedef)
