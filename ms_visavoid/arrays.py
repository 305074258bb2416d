"""One piece of arithmetic for numpy arrays and torch tensors alike.

The task's per-step arithmetic (the agent's pose, the capsule distances, the reward terms) is written
once against ``xp``, the array module of its inputs: torch for the batched GPU path, numpy for the
CPU backend's single scene, where a torch operation on a (1, 3) tensor costs several microseconds
and the same numpy operation a fraction of that. Only what both modules spell the same way is used:
operators, ``abs``, ``x.sum(axis)``, ``x.clip(low, high)``, ``x[..., None]`` and ``xp.where``,
``xp.stack``, ``xp.concatenate``, ``xp.sqrt`` with ``axis=`` / ``keepdims=``; ``norm`` below.
"""

from __future__ import annotations

import numpy as np
import torch


def namespace(*arrays):
    """The array module of ``arrays``: ``torch`` if any is a tensor, else ``numpy``."""
    return torch if any(isinstance(a, torch.Tensor) for a in arrays) else np


def norm(x, axis: int = -1, keepdims: bool = False):
    """Euclidean norm along ``axis``; numpy or torch (``np.linalg.norm`` costs several times more on a (1, 3) array)."""
    return namespace(x).sqrt((x * x).sum(axis, keepdims=keepdims))


def like(data, array):
    """``data`` as an array of ``array``'s module, dtype (and device)."""
    if isinstance(array, torch.Tensor):
        return torch.as_tensor(data, dtype=array.dtype, device=array.device)
    return np.asarray(data, dtype=array.dtype)


def to_numpy(tree):
    """Tensors (in dicts, tuples, lists) as numpy arrays; anything else as it is."""
    if isinstance(tree, dict):
        return {k: to_numpy(v) for k, v in tree.items()}
    if isinstance(tree, (tuple, list)):
        return type(tree)(to_numpy(v) for v in tree)
    return tree.cpu().numpy() if isinstance(tree, torch.Tensor) else tree


def to_torch(tree, device: torch.device | str = "cpu"):
    """numpy arrays (in dicts, tuples, lists) as torch tensors on ``device``; anything else as it is."""
    if isinstance(tree, dict):
        return {k: to_torch(v, device) for k, v in tree.items()}
    if isinstance(tree, (tuple, list)):
        return type(tree)(to_torch(v, device) for v in tree)
    return torch.from_numpy(tree).to(device) if isinstance(tree, np.ndarray) else tree
