"""A pytree's small leaves as one vector per dtype, its large leaves whole: ``pack(tree) -> Packed``.

Every array that crosses a jitted call is dispatched on its own, and host acting copies each to
the host on its own, so a network of many small layers pays per leaf, on every update, for what
is a few kilobytes of numbers; packed, its small leaves are one array. Large leaves stay whole: a
network pass reads a packed leaf by slicing it out of its vector (a copy), and the gradient is
written back into one, which is nothing for a bias and a pass over memory for a large kernel.

``Packed`` is a pytree node: its children are the vectors (``[..., n]``, one per dtype of the
small leaves) and the large leaves; its static part, a ``Layout``, says where each leaf of the
tree lies. So an optax state, a target copy or the vmapped members of a ``Packed`` are ``Packed``
of the same layout, and ``unpack`` gives each back as the tree, with whatever leading axes its
children carry (members: ``[S, ...]``); on numpy children the leaves are views.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# leaves with fewer elements than this are packed into their dtype's vector
PACK_BELOW = 2**14


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each leaf of a tree (``treedef``, leaves in ``jax.tree`` order) lies in a
    ``Packed``: ``places[i] = (vector, offset, shape)``, a slice ``[offset, offset + size)`` of
    vector ``vector``, or ``(-1, k, shape)``: large leaf ``k``. ``dtypes``: each vector's."""

    treedef: Any
    places: tuple[tuple[int, int, tuple[int, ...]], ...]
    dtypes: tuple[str, ...]

    @functools.cached_property
    def slices(self) -> tuple[tuple[int, int, int, tuple[int, ...]], ...]:
        """``(vector, start, end, shape)`` of each leaf (``(-1, k, k, shape)``: large leaf ``k``)."""
        return tuple(
            (vector, offset, offset if vector < 0 else offset + math.prod(shape), shape)
            for vector, offset, shape in self.places
        )


@jax.tree_util.register_pytree_with_keys_class
class Packed:
    """A tree as ``vectors`` (one ``[..., n]`` per dtype of its small leaves) and ``large`` (its
    other leaves, whole), with its ``layout``; see the module docstring."""

    def __init__(self, vectors: tuple, large: tuple, layout: Layout):
        self.vectors, self.large, self.layout = tuple(vectors), tuple(large), layout

    def tree_flatten(self):  # the fast path of every jitted call's argument handling
        return (*self.vectors, *self.large), self.layout

    def tree_flatten_with_keys(self):
        children = [(jax.tree_util.GetAttrKey(f"vector_{i}"), v) for i, v in enumerate(self.vectors)]
        children += [(jax.tree_util.GetAttrKey(f"large_{i}"), leaf) for i, leaf in enumerate(self.large)]
        return children, self.layout

    @classmethod
    def tree_unflatten(cls, layout: Layout, children):
        count = len(layout.dtypes)
        return cls(children[:count], children[count:], layout)

    def unpack(self):
        """The tree, each small leaf a slice of its vector reshaped to ``[*lead, *shape]``
        (``lead``: the vectors' leading axes)."""
        lead = self.vectors[0].shape[:-1] if self.vectors else ()
        leaves = [
            self.large[start] if vector < 0 else self.vectors[vector][..., start:end].reshape(*lead, *shape)
            for vector, start, end, shape in self.layout.slices
        ]
        return self.layout.treedef.unflatten(leaves)

    def __repr__(self) -> str:
        return f"Packed(vectors={self.vectors!r}, large={self.large!r})"


def layout_of(tree, pack_below: int = PACK_BELOW) -> Layout:
    """The ``Layout`` that packs ``tree``'s leaves (arrays or shape structs, no leading axes) of
    fewer than ``pack_below`` elements, in ``jax.tree`` order, one vector per dtype."""
    leaves, treedef = jax.tree.flatten(tree)
    dtypes: list[str] = []
    sizes: list[int] = []
    places = []
    large = 0
    for leaf in leaves:
        shape, size = tuple(leaf.shape), math.prod(leaf.shape)
        if size >= pack_below:
            places.append((-1, large, shape))
            large += 1
            continue
        dtype = str(np.dtype(leaf.dtype))
        if dtype not in dtypes:
            dtypes.append(dtype)
            sizes.append(0)
        vector = dtypes.index(dtype)
        places.append((vector, sizes[vector], shape))
        sizes[vector] += size
    return Layout(treedef, tuple(places), tuple(dtypes))


def pack(tree, layout: Layout | None = None) -> Packed:
    """``tree`` as a ``Packed`` of ``layout`` (default: ``layout_of(tree)``). With a ``layout``,
    the leaves may carry leading axes (members ``[S, *shape]``), which the vectors keep; numpy
    leaves give numpy children."""
    layout = layout_of(tree) if layout is None else layout
    leaves, treedef = jax.tree.flatten(tree)
    shapes = [shape for _, _, shape in layout.places]
    if (
        treedef != layout.treedef
        or [tuple(leaf.shape[leaf.ndim - len(s) :]) for leaf, s in zip(leaves, shapes)] != shapes
    ):
        got = jax.tree.map(lambda leaf: leaf.shape, tree)
        raise ValueError(f"a tree of shapes {got} does not have the leaves of the layout's tree ({shapes}).")
    xp = np if all(isinstance(leaf, np.ndarray) for leaf in leaves) else jnp
    parts: list[list] = [[] for _ in layout.dtypes]
    large = []
    for leaf, (vector, _, shape) in zip(leaves, layout.places, strict=True):
        lead = leaf.shape[: leaf.ndim - len(shape)]
        if vector < 0:
            large.append(leaf)
        else:
            parts[vector].append(leaf.reshape(*lead, -1).astype(layout.dtypes[vector]))
    vectors = tuple(xp.concatenate(group, axis=-1) for group in parts)
    return Packed(vectors, tuple(large), layout)


def is_packed(node) -> bool:
    return isinstance(node, Packed)


def unpacked(tree):
    """``tree`` with each ``Packed`` in it replaced by the tree it packs (``Packed.unpack``)."""
    return jax.tree.map(lambda node: node.unpack() if is_packed(node) else node, tree, is_leaf=is_packed)


def packed_like(template, tree):
    """The inverse of ``unpacked`` for a tree shaped as ``unpacked(template)``: each subtree
    where ``template`` has a ``Packed`` packed with that one's layout (leading axes kept)."""
    return jax.tree.map(
        lambda like, node: pack(node, like.layout) if is_packed(like) else node, template, tree, is_leaf=is_packed
    )
