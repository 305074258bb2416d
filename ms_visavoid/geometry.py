"""Batched geometry, numpy or torch: the distances the collision checks are made of, and quaternion algebra.

Everything is batched and written once for torch (thousands of GPU sub-scenes) and numpy (the CPU backend's one scene,
where numpy is several times faster on arrays this small); see ``ms_visavoid.arrays``. No simulator.

Obstacles (``OBSTACLE_SHAPES``) are all one kind of solid: an axis-aligned box *core*, possibly flat or a point,
swept by a ball of radius ``r`` (the Minkowski sum of the two, a "rounded box"). A sphere is a point core, a vertical
capsule a vertical segment core, a box a box core with ``r = 0``. ``obstacle_core`` turns a shape and its half extents
(the half sizes of its axis-aligned bounding box, the task's size parameter) into that core and radius, and
``segment_box_distance`` (exact) gives the distance from an arm capsule's axis to a core, so one function serves every
shape: the distance between an arm capsule and an obstacle is ``segment_box_distance - r_link - r_obstacle``.
"""

from __future__ import annotations

import numpy as np
import torch

from ms_visavoid.arrays import namespace, norm
from ms_visavoid.spec.label import OBSTACLE_SHAPES


def coordinates_first(*arrays):
    """``arrays`` (..., 3), broadcast against each other, as views (3, ...) with the coordinate axis first; numpy or
    torch."""
    ndim = max(x.ndim for x in arrays)
    axes = (ndim - 1, *range(ndim - 1))
    out = []
    for x in arrays:
        if x.ndim < ndim:
            x = x.reshape((1,) * (ndim - x.ndim) + tuple(x.shape))
        out.append(x.permute(axes) if isinstance(x, torch.Tensor) else x.transpose(axes))
    return out


def _last(coordinates: str) -> bool:
    if coordinates not in ("last", "first"):
        raise ValueError(f"coordinates must be 'last' (..., 3) or 'first' (3, ...), got {coordinates!r}")
    return coordinates == "last"


def _dot(u, v):
    """Dot products of coordinate-first vectors (3, ...)."""
    return (u * v).sum(0)


def point_segment_distance(p, a, b, coordinates: str = "last"):
    """Distance from points ``p`` to segments ``ab``; all (..., 3), broadcast, or all (3, ...) with
    ``coordinates="first"``; numpy or torch.

    The arithmetic is done on coordinate-first views (``coordinates_first``), its dot products reduce over the first
    axis: numpy adds the three slices elementwise, (u0 v0 + u1 v1) + u2 v2, where a reduction over a last axis of 3 is
    about 4x slower on the expert's (3, B, K, 8) arrays (B = 800, measured) and as fast on the task's one scene. The
    expert's rollout calls it, and ``segment_segment_distance``, with ``coordinates="first"`` every step."""
    if _last(coordinates):
        p, a, b = coordinates_first(p, a, b)
    ab, ap = b - a, p - a
    t = (_dot(ap, ab) / _dot(ab, ab).clip(1e-12, None)).clip(0.0, 1.0)
    d = ap - t * ab
    return namespace(d).sqrt(_dot(d, d))


def segment_segment_distance(a1, b1, a2, b2, coordinates: str = "last"):
    """Distance between segments ``a1b1`` and ``a2b2``; all (..., 3), broadcast, or all (3, ...) with
    ``coordinates="first"``; numpy or torch (Ericson, RTCD 5.1.9; coordinate-first arithmetic as
    ``point_segment_distance``)."""
    if _last(coordinates):
        a1, b1, a2, b2 = coordinates_first(a1, b1, a2, b2)
    xp = namespace(a1, b1, a2, b2)
    d1, d2, r = b1 - a1, b2 - a2, a1 - a2
    a = _dot(d1, d1).clip(1e-12, None)
    e = _dot(d2, d2).clip(1e-12, None)
    f, c, b = _dot(d2, r), _dot(d1, r), _dot(d1, d2)
    s = ((b * f - c * e) / (a * e - b * b).clip(1e-12, None)).clip(0.0, 1.0)
    t = (b * s + f) / e
    # Where t leaves [0, 1], clamp it and recompute s for that end of the second segment.
    t_clamped = t.clip(0.0, 1.0)
    s = xp.where(t != t_clamped, ((b * t_clamped - c) / a).clip(0.0, 1.0), s)
    d = r + s * d1 - t_clamped * d2
    return xp.sqrt(_dot(d, d))


def sort_last(x):
    """``x`` sorted along its last axis; numpy or torch."""
    return torch.sort(x, dim=-1).values if isinstance(x, torch.Tensor) else np.sort(x, axis=-1)


def point_box_distance(p, centre, half):
    """Distance from points ``p`` to axis-aligned boxes (``centre``, half extents ``half``; all (..., 3), broadcast),
    0 inside; numpy or torch."""
    return norm((abs(p - centre) - half).clip(0, None))


def segment_box_distance(a, b, centre, half):
    """Exact distance from segments ``ab`` to axis-aligned boxes (``centre``, half extents ``half`` >= 0, which may be 0
    along any axis: a point or a segment is a box too); all (..., 3), broadcast; 0 where they meet; numpy or torch.

    The squared distance from ``a + t (b - a)`` to the box, ``f(t) = sum_i max(|a_i + t d_i - c_i| - h_i, 0)^2``, is
    convex in t and quadratic between the (at most six) values of t where a coordinate crosses a face plane
    ``c_i +- h_i``. With those knots and 0 and 1 sorted, each of the seven intervals has one quadratic, whose minimum on
    the interval is found in closed form; f is evaluated there exactly and the least of the seven is the minimum over
    [0, 1] (that of a convex piecewise quadratic is the least of its pieces' minima). No iteration, no tolerance: exact
    up to floating point.
    """
    xp = namespace(a, b, centre, half)
    p = a - centre
    d = b - a
    p, d, half = p + 0 * d + 0 * half, d + 0 * p, half + 0 * p  # one broadcast shape (..., 3)
    moving = abs(d) > 1e-12
    safe_d = xp.where(moving, d, xp.ones_like(d))
    knots = [xp.where(moving, (sign * half - p) / safe_d, xp.zeros_like(d)) for sign in (1.0, -1.0)]
    ends = xp.stack([xp.zeros_like(d[..., 0]), xp.ones_like(d[..., 0])], axis=-1)
    t = sort_last(xp.concatenate([ends, *knots], axis=-1).clip(0, 1))  # (..., 8)
    lo, hi = t[..., :-1], t[..., 1:]  # (..., 7) intervals
    mid = 0.5 * (lo + hi)
    q = p[..., None, :] + mid[..., None] * d[..., None, :]  # (..., 7, 3): a point inside each interval
    h = half[..., None, :]
    outside = abs(q) > h  # the axes whose face term is active on the interval, and on which side
    face = xp.where(q > 0, h, -h)
    dd = xp.where(outside, d[..., None, :] * d[..., None, :], xp.zeros_like(q)).sum(-1)
    num = xp.where(outside, d[..., None, :] * (p[..., None, :] - face), xp.zeros_like(q)).sum(-1)
    flat = dd <= 1e-24
    best = xp.where(flat, mid, -num / xp.where(flat, xp.ones_like(dd), dd))
    best = xp.minimum(xp.maximum(best, lo), hi)
    closest = p[..., None, :] + best[..., None] * d[..., None, :]
    gap = (abs(closest) - h).clip(0, None)
    return xp.sqrt(xp.amin((gap * gap).sum(-1), axis=-1))


def obstacle_core(shape, half_extents):
    """The core half extents (..., 3) and radius (...) of obstacles of ``shape`` (ids of ``OBSTACLE_SHAPES``, (...))
    and ``half_extents`` (their bounding boxes' half sizes, (..., 3)): a sphere of radius r has half extents
    (r, r, r); an axis-aligned box its own; a vertical capsule of radius r and axis half-length l has (r, r, r + l)."""
    xp = namespace(half_extents)
    round_ = shape != OBSTACLE_SHAPES.index("box")
    radius = xp.where(round_, half_extents[..., 0], xp.zeros_like(half_extents[..., 0]))
    core = half_extents - radius[..., None]
    core = xp.where((shape == OBSTACLE_SHAPES.index("sphere"))[..., None], xp.zeros_like(core), core)
    return core, radius


def obstacle_extent(shape, half_extents, direction):
    """How far obstacles reach from their centres along unit vectors ``direction`` (..., 3), broadcast: the support
    function of a rounded box, ``core . |direction| + r`` (a sphere's radius in every direction); numpy or torch."""
    core, radius = obstacle_core(shape, half_extents)
    return (core * abs(direction)).sum(-1) + radius


def point_obstacle_distance(p, centre, shape, half_extents):
    """Distance from points ``p`` to the surfaces of obstacles (``centre`` (..., 3), ``shape`` (...),
    ``half_extents`` (..., 3)), broadcast; negative inside a sphere or capsule, 0 inside a box's core."""
    core, radius = obstacle_core(shape, half_extents)
    return point_box_distance(p, centre, core) - radius


def segment_obstacle_distance(a, b, centre, shape, half_extents):
    """Distance from segments ``ab`` to the surfaces of obstacles, as ``point_obstacle_distance``; exact for every
    shape (``segment_box_distance`` to the obstacle's core, minus its radius). A capsule of radius r collides with an
    obstacle where this is <= r."""
    core, radius = obstacle_core(shape, half_extents)
    return segment_box_distance(a, b, centre, core) - radius


def quat_mul(a, b):
    """Hamilton product of wxyz quaternions, batched; numpy or torch."""
    aw, ax, ay, az = (a[..., k] for k in range(4))
    bw, bx, by, bz = (b[..., k] for k in range(4))
    return namespace(a, b).stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)  # fmt: skip


def quat_from_euler_xyz(e):
    """wxyz quaternion of R = Rx(e0) Ry(e1) Rz(e2), as ManiSkill's ``euler_angles_to_matrix(e, "XYZ")``; numpy or torch."""
    xp = namespace(e)
    c, s = xp.cos(e / 2), xp.sin(e / 2)
    # qx * qy * qz expanded: the zero terms of the three axis quaternions drop out exactly.
    w, x, y, z = c[:, 0] * c[:, 1], s[:, 0] * c[:, 1], c[:, 0] * s[:, 1], s[:, 0] * s[:, 1]  # qx * qy
    return xp.stack([w * c[:, 2] - z * s[:, 2], x * c[:, 2] + y * s[:, 2], y * c[:, 2] - x * s[:, 2],
                     w * s[:, 2] + z * c[:, 2]], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of wxyz quaternions (..., 4), normalised first; numpy."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))  # fmt: skip


def euler_xyz_matrix(e: np.ndarray) -> np.ndarray:
    """Rx(e0) Ry(e1) Rz(e2), (B, 3) -> (B, 3, 3), the matrix of ``quat_from_euler_xyz``: the controller's rotation of
    the agent per step; numpy."""
    ca, cb, cc = np.cos(e[:, 0]), np.cos(e[:, 1]), np.cos(e[:, 2])
    sa, sb, sc = np.sin(e[:, 0]), np.sin(e[:, 1]), np.sin(e[:, 2])
    return np.stack([
        cb * cc, -cb * sc, sb,
        ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
        sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb,
    ], 1).reshape(-1, 3, 3)  # fmt: skip


def rotation_log(m: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3); numpy."""
    cos = np.clip((np.trace(m, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    v = 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    sin = np.sin(angle)
    scale = np.where(sin > 1e-6, angle / np.maximum(sin, 1e-12), 1.0)
    return v * scale[..., None]
