"""The obstacle label: every obstacle's centre, size and shape as the auxiliary head regresses it and as the
privileged policies read it at the head of the scalar observation. Encoded (``LabelLayout.encode``, the task's
``info["obstacle_label"]``) and parsed (``LabelLayout.parse``) here, and nowhere else.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any, NamedTuple

import numpy as np
import torch

from ms_visavoid.arrays import like, namespace, norm
from ms_visavoid.robot.constants import START_TCP

OBSTACLE_SHAPES = ("sphere", "box", "capsule")
"""Obstacle shapes; a shape's id (``info["obstacle_shape"]``) is its index here, in every task."""
SPHERE_RADIUS = 0.075
"""The dissertation's sphere radius (m; its 15 cm sphere): the task's default ``obstacle_radius``."""


def label_order(obstacle_pos):
    """(N, K) int: the obstacles' slots (centres (N, K, 3), numpy or torch) in the label's order, nearest to
    ``START_TCP`` first (a function of the scene alone). ``instance_segmentation``'s grey levels follow it too."""
    return norm(obstacle_pos - like(START_TCP, obstacle_pos)).argsort(-1)


def match_obstacles(pred: torch.Tensor, true: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The order of ``pred``'s obstacles (N, K, F) that fits ``true``'s (N, K, F) best, and the squared error of each
    matched obstacle: (permutations (N, K): row i's obstacle j is predicted by slot perm[i, j]; squared errors (N, K, F)).
    The fit is the least squared error summed over the F values, over all K! orders (6 for three obstacles; DETR's
    matching, exhaustive); a loss or an error on it does not depend on which obstacle either lists first."""
    n, k = true.shape[:2]
    perms = torch.tensor(list(itertools.permutations(range(k))), device=pred.device)  # (P, K)
    squared = (pred[:, perms] - true[:, None]).square()  # (N, P, K, F)
    best = squared.sum((2, 3)).argmin(1)
    return perms[best], squared[torch.arange(n, device=pred.device), best]


class Obstacles(NamedTuple):
    """Obstacles as arrays (numpy or torch), batched (..., K): centres (..., K, 3), shape ids (..., K) of
    ``OBSTACLE_SHAPES`` and half extents (..., K, 3)."""

    centre: Any
    shape: Any
    half: Any

    def take(self, index) -> Obstacles:
        """The rows ``index`` of every field."""
        return Obstacles(self.centre[index], self.shape[index], self.half[index])


@dataclasses.dataclass(frozen=True)
class LabelLayout:
    """How ``obstacle_label`` (the scalar observation's first values) is laid out for a task's arguments, known without
    building the task: ``num_obstacles`` obstacles of ``shapes``, F values each (``feature_names``: centre, then half
    extents where ``sized``, then a one-hot of the shape where there are several shapes); ``radius`` is every size
    where the label has none (the task's ``obstacle_radius``). ``LabelLayout.of(env_id)`` is a registered task's;
    ``LabelLayout.for_width(D + 23)`` the registered one a scalar observation's width names."""

    num_obstacles: int = 1
    shapes: tuple[str, ...] = ("sphere",)
    sized: bool = False
    radius: float = SPHERE_RADIUS

    @classmethod
    def of(cls, env_id: str) -> LabelLayout:
        """The layout of the registered task ``env_id``."""
        from ms_visavoid.spec.variants import task_config

        return task_config(env_id).label_layout

    @classmethod
    def for_width(cls, width: int) -> LabelLayout:
        """The layout of the registered tasks whose scalar observation has ``width`` values (D + 23); a ValueError
        saying the widths there are where none or several different layouts have it."""
        from ms_visavoid.spec.variants import VARIANTS

        layouts: dict[LabelLayout, list[str]] = {}
        for env_id in VARIANTS:
            layouts.setdefault(cls.of(env_id), []).append(env_id)
        fits = [layout for layout in layouts if layout.scalar_width == width]
        if len(fits) != 1:
            known = "; ".join(f"{lay.scalar_width} values: {', '.join(ids)}" for lay, ids in layouts.items())
            raise ValueError(f"a scalar observation of {width} values fits {'no' if not fits else 'more than one'} "
                             f"registered task ({known}); name the task (env_id=...) or pass its LabelLayout")
        return fits[0]

    @classmethod
    def resolve(cls, width: int, layout: LabelLayout | None = None, who: str = "a privileged policy") -> LabelLayout:
        """The layout of a scalar observation ``width`` values wide: ``layout`` (checked against the width), or
        ``for_width``'s; a ValueError saying what was expected otherwise."""
        if layout is None:
            try:
                return cls.for_width(width)
            except ValueError as e:
                raise ValueError(f"{who} reads the scalar observation (obstacle label + 23 values): {e}") from None
        if layout.scalar_width != width:
            raise ValueError(f"{who} was made for scalar observations of {layout.scalar_width} values "
                             f"({layout}), got {width} values: make it for this task (env_id=... or layout=...)")
        return layout

    @property
    def feature_names(self) -> list[str]:
        """The F values of one obstacle."""
        names = ["x", "y", "z"]
        if self.sized:
            names += ["half_x", "half_y", "half_z"]
        if len(self.shapes) > 1:
            names += [f"is_{shape}" for shape in self.shapes]
        return names

    @property
    def dim(self) -> int:
        """Width of the label: K * F (3 zeros without obstacles)."""
        return self.num_obstacles * len(self.feature_names) if self.num_obstacles else 3

    @property
    def scalar_width(self) -> int:
        """Width of the scalar observation: the label and the 23 values."""
        from ms_visavoid.spec.state import STATE_DIM

        return self.dim + STATE_DIM

    def split(self, obs):
        """A scalar observation (N, D + 23), or a dict with it under ``"state"``, as its label (N, D) and its agent state
        (N, 23); views, in the observation's array type."""
        obs = obs["state"] if isinstance(obs, dict) else obs
        return obs[:, :self.dim], obs[:, self.dim:]

    def encode(self, obstacle_pos, shape, half_extents):
        """The label (N, K * F) of obstacles (centres (N, K, 3), shapes (N, K), half extents (N, K, 3); numpy or torch):
        per obstacle ``feature_names``, nearest to ``START_TCP`` first, so that the order is a function of the scene
        alone. The centre (N, 3) for the dissertation's task; zeros (N, 3) without obstacles."""
        xp = namespace(obstacle_pos)
        n, k = obstacle_pos.shape[:2]
        if not k:
            return xp.zeros_like(obstacle_pos.sum(1)) if n else obstacle_pos.reshape(0, 3)
        parts = [obstacle_pos]
        if self.sized:
            parts.append(half_extents)
        if len(self.shapes) > 1:
            ids = like([OBSTACLE_SHAPES.index(name) for name in self.shapes], shape)
            one_hot = shape[..., None] == ids
            parts.append(one_hot.to(obstacle_pos.dtype) if xp is torch else one_hot.astype(obstacle_pos.dtype))
        features = parts[0] if len(parts) == 1 else xp.concatenate(parts, axis=-1)
        if k > 1:
            order = label_order(obstacle_pos)[..., None]  # (N, K, 1)
            if xp is torch:
                features = torch.take_along_dim(features, order, dim=1)
            else:
                features = np.take_along_axis(features, order, axis=1)
        return features.reshape(n, -1)

    def match(self, pred: torch.Tensor, label: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``match_obstacles`` of two batches of labels (N, D), all F values of each obstacle compared."""
        k = max(self.num_obstacles, 1)
        return match_obstacles(pred.reshape(len(pred), k, -1), label.reshape(len(label), k, -1))

    def set_mse(self, pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """The mean squared error of ``pred`` against ``label`` under the best order of its obstacles (``match``): the
        order-free auxiliary loss (equal to the plain MSE where the predicted order is the label's)."""
        return self.match(pred, label)[1].mean()

    def parse(self, label) -> Obstacles:
        """The ``Obstacles`` (N, K) a batch of labels (N, D) describes (numpy; sizes from ``radius`` where the label has
        none: (r, r, r), a capsule's (r, r, 2 r), as the task builds them)."""
        label = np.asarray(label, dtype=np.float64)
        n, k = len(label), self.num_obstacles
        features = label.reshape(n, k, -1)
        if len(self.shapes) > 1:
            local = features[..., -len(self.shapes):].argmax(-1)
        else:
            local = np.zeros((n, k), dtype=np.int64)
        shape = np.array([OBSTACLE_SHAPES.index(s) for s in self.shapes])[local]
        if self.sized:
            half = features[..., 3:6].copy()
        else:
            half = np.full((n, k, 3), self.radius)
            if self.shapes == ("capsule",):
                half[..., 2] *= 2
        return Obstacles(features[..., 0:3].copy(), shape, half)
