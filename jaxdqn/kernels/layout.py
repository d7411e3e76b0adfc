"""The array layouts that the jnp programs and the CPU kernels share: one definition each, so a
kernel and its jnp specification can never disagree on where a field lives.

- The sum tree (``jaxdqn.replay.sum_tree``): a ``BRANCHING``-ary tree stored level by level in one flat
  array, leaves first (``level_layout``).
- A replay row's info record (``jaxdqn.replay.state.Rows.info``, ``ReplayState.info``): float32 fields
  ``INFO_ACTION``, ``INFO_REWARD``, ``INFO_FLAGS``, the flag bits ``TERMINATED | TRUNCATED |
  RESET``, and the fields of a prioritised replay's int32 ``cursor``.

This module imports nothing: the kernels (the layer under the pure core) read it without
importing the core.
"""

from __future__ import annotations

import functools

BRANCHING = 16  # children per sum-tree node

INFO_ACTION, INFO_REWARD, INFO_FLAGS, INFO_FIELDS = 0, 1, 2, 3
CURSOR_COUNT, CURSOR_SYNCED, CURSOR_MAX_PRIORITY = 0, 1, 2
TERMINATED, TRUNCATED, RESET = 1, 2, 4  # flag bits: a RESET row is a NEXT_STEP reset step, never a transition


@functools.cache
def level_layout(capacity: int, branching: int) -> tuple[tuple[int, int], ...]:
    """``(offset, size)`` of every level in the flat array, leaves first, top level last.

    Every level's size is a multiple of ``branching``; level ``l + 1`` has one node per
    ``branching`` nodes of level ``l``; the top level has exactly ``branching`` nodes.
    """
    levels, offset = [], 0
    size = -(-capacity // branching) * branching
    while True:
        levels.append((offset, size))
        offset += size
        if size == branching:
            return tuple(levels)
        size = -(-(size // branching) // branching) * branching
