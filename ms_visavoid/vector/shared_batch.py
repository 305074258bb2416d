"""A batch of tensors in one shared-memory buffer: how the worker processes' steps reach the main process.

A worker's step is about 30 small arrays (observations, rewards, the task info). Pickled through the
pipe they cost about half a millisecond to pack in the worker and as much to unpack in the main
process, which then concatenated the workers' parts, key by key: together more than a millisecond
of a two-worker step of a few milliseconds. Here every array of the batch has a fixed place in one
shared buffer, all rows of an array together, so each worker copies its rows into place, the pipe
carries only a short message, and the main process copies the buffer once and cuts the batched
tensors out of that copy, with no concatenation. The layout (``spec``) comes from a first batch
(``SharedBatch.like``): the first reply of each kind crosses the pipe pickled, once.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

ALIGN = 16
"""Each array starts at a multiple of this many bytes, so that any dtype can be viewed in place."""


def leaves(tree, out: list | None = None) -> list[torch.Tensor]:
    """The tensors of a tree of dicts and tuples, in order."""
    out = [] if out is None else out
    if isinstance(tree, dict):
        for v in tree.values():
            leaves(v, out)
    elif isinstance(tree, tuple):
        for v in tree:
            leaves(v, out)
    elif isinstance(tree, torch.Tensor):
        out.append(tree)
    else:
        raise TypeError(f"a shared batch holds tensors in dicts and tuples, got {type(tree).__name__}")
    return out


def skeleton(tree, count: list[int] | None = None):
    """``tree`` with each tensor replaced by its index in ``leaves(tree)``."""
    count = [0] if count is None else count
    if isinstance(tree, dict):
        return {k: skeleton(v, count) for k, v in tree.items()}
    if isinstance(tree, tuple):
        return tuple(skeleton(v, count) for v in tree)
    count[0] += 1
    return count[0] - 1


def fill(layout, values: list):
    """The tree of a ``skeleton`` (``layout``) with index i replaced by ``values[i]``."""
    if isinstance(layout, dict):
        return {k: fill(v, values) for k, v in layout.items()}
    if isinstance(layout, tuple):
        return tuple(fill(v, values) for v in layout)
    return values[layout]


class SharedBatch:
    """Trees of tensors batched over rows (dim 0) in one shared CPU buffer; ``spec`` is
    ``(skeleton, [(dtype, shape, offset), ...])``, one entry per tensor (numpy dtypes, shapes over all rows).

    The copying is numpy's: on arrays this small a numpy slice or copy costs a fraction of a microsecond where a
    torch view or slice assignment costs several."""

    def __init__(self, spec: tuple[Any, list[tuple[np.dtype, tuple[int, ...], int]]], buffer: torch.Tensor):
        self.spec, self.buffer = spec, buffer
        flat = buffer.numpy()
        self.arrays = [np.ndarray(shape, dtype, flat, offset) for dtype, shape, offset in spec[1]]

    @classmethod
    def like(cls, parts: list) -> SharedBatch:
        """A new shared batch laid out for ``parts`` (trees of the same layout, one per worker, each batched over
        that worker's rows) and holding them, in order."""
        entries, offset = [], 0
        for column in zip(*(leaves(part) for part in parts), strict=True):
            dtype = column[0].numpy().dtype
            shape = (sum(len(t) for t in column), *column[0].shape[1:])
            entries.append((dtype, shape, offset))
            offset += -(-math.prod(shape) * dtype.itemsize // ALIGN) * ALIGN
        batch = cls((skeleton(parts[0]), entries), torch.empty(offset, dtype=torch.uint8).share_memory_())
        start = 0
        for part in parts:
            batch.write(part, start)
            start += len(leaves(part)[0])
        return batch

    def write(self, tree, start: int) -> None:
        """Put ``tree`` (this layout's tensors for the rows ``start, start + 1, ...``) in its place."""
        values = leaves(tree)
        if len(values) != len(self.arrays):
            raise ValueError(f"a tree of {len(values)} tensors for a shared batch of {len(self.arrays)}")
        for array, value in zip(self.arrays, values, strict=True):
            value = value.numpy()
            np.copyto(array[start : start + len(value)], value, casting="no")  # a dtype that drifted raises

    def read(self):
        """A copy of the batch as its tree of tensors (one memory copy; the tensors are views into it)."""
        flat = self.buffer.numpy().copy()
        return fill(self.spec[0], [torch.from_numpy(np.ndarray(shape, dtype, flat, offset))
                                   for dtype, shape, offset in self.spec[1]])
