"""ms_visavoid.geometry's obstacle distances against densely sampled surfaces, in numpy and torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ms_visavoid.geometry import (
    obstacle_core,
    point_obstacle_distance,
    point_segment_distance,
    segment_box_distance,
    segment_obstacle_distance,
    segment_segment_distance,
)
from ms_visavoid.spec import OBSTACLE_SHAPES

SPHERE, BOX, CAPSULE = (OBSTACLE_SHAPES.index(name) for name in ("sphere", "box", "capsule"))


def grid(n: int) -> np.ndarray:
    return np.linspace(-1.0, 1.0, n)


def box_surface(centre, half, n: int = 81) -> np.ndarray:
    """A regular grid on each face of an axis-aligned box, edges and corners included: (M, 3)."""
    u, v = np.meshgrid(grid(n), grid(n), indexing="ij")
    u, v = u.ravel(), v.ravel()
    faces = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for side in (-1.0, 1.0):
            p = np.empty((len(u), 3))
            p[:, axis] = side
            p[:, others[0]], p[:, others[1]] = u, v
            faces.append(p)
    return centre + np.concatenate(faces) * half


def capsule_surface(centre, radius, half_length, n: int = 121) -> np.ndarray:
    """An upright capsule's surface: its cylinder on an (angle, height) grid and both hemispheres on (angle, polar)."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    height = np.linspace(-half_length, half_length, n)
    p, h = np.meshgrid(phi, height, indexing="ij")
    cylinder = np.stack([radius * np.cos(p), radius * np.sin(p), h], -1).reshape(-1, 3)
    polar = np.linspace(0, np.pi / 2, n // 2)
    p, t = np.meshgrid(phi, polar, indexing="ij")
    cap = np.stack([radius * np.sin(t) * np.cos(p), radius * np.sin(t) * np.sin(p), radius * np.cos(t)], -1).reshape(-1, 3)
    top, bottom = cap + [0, 0, half_length], cap * [1, 1, -1] - [0, 0, half_length]
    return centre + np.concatenate([cylinder, top, bottom])


def sphere_surface(centre, radius, n: int = 161) -> np.ndarray:
    phi, theta = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n), indexing="ij")
    return centre + radius * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)],
                                      -1).reshape(-1, 3)


def random_scenes(rng, n: int):
    """Segments (arm capsule axes) and obstacles: every shape, sizes 3-15 cm, anywhere around each other."""
    a = rng.uniform(-0.4, 0.4, (n, 3))
    b = a + rng.uniform(-0.3, 0.3, (n, 3))
    centre = rng.uniform(-0.2, 0.2, (n, 3))
    shape = np.arange(n) % 3
    draw = rng.uniform(0.03, 0.15, (n, 3))
    half = draw.copy()
    half[shape == SPHERE] = draw[shape == SPHERE, :1]
    half[shape == CAPSULE] = np.stack([draw[:, 0], draw[:, 0], draw[:, 0] + draw[:, 2]], 1)[shape == CAPSULE]
    return a, b, centre, shape, half


def surface_points(centre, shape, half) -> np.ndarray:
    if shape == SPHERE:
        return sphere_surface(centre, half[0])
    if shape == BOX:
        return box_surface(centre, half)
    return capsule_surface(centre, half[0], half[2] - half[0])


def test_segment_distance_to_every_shape_equals_the_sampled_surface():
    """Away from contact, the analytic distance from a segment to a sphere, box or upright capsule is the least
    distance from the segment to points sampled densely on that surface (and never more than it)."""
    rng = np.random.default_rng(0)
    a, b, centre, shape, half = random_scenes(rng, 60)
    analytic = segment_obstacle_distance(a, b, centre, shape, half)
    checked = 0
    for i in np.flatnonzero(analytic > 0.02):
        points = surface_points(centre[i], shape[i], half[i])
        sampled = point_segment_distance(points, a[i], b[i]).min()
        assert analytic[i] <= sampled + 1e-9, (OBSTACLE_SHAPES[shape[i]], analytic[i], sampled)
        assert sampled - analytic[i] < 1.5e-3, (OBSTACLE_SHAPES[shape[i]], analytic[i], sampled)
        checked += 1
    assert checked >= 30 and set(shape[analytic > 0.02]) == {SPHERE, BOX, CAPSULE}


def test_segment_box_distance_is_the_segments_least_distance_and_zero_inside():
    """Sampling the other way: points densely on the segment, the exact point-to-box distance; 0 where the segment
    crosses the box; a point or a vertical segment is a box too (the sphere's and the capsule's cores)."""
    rng = np.random.default_rng(1)
    n = 400
    a, b = rng.uniform(-0.5, 0.5, (n, 3)), rng.uniform(-0.5, 0.5, (n, 3))
    centre, half = rng.uniform(-0.2, 0.2, (n, 3)), rng.uniform(0, 0.2, (n, 3))
    half[:50] = 0  # points
    half[50:100, :2] = 0  # vertical segments
    exact = segment_box_distance(a, b, centre, half)
    t = np.linspace(0, 1, 10001)[:, None, None]
    along = a + t * (b - a)  # (T, n, 3)
    sampled = np.linalg.norm(np.clip(np.abs(along - centre) - half, 0, None), axis=-1).min(0)
    assert (exact <= sampled + 1e-12).all()
    np.testing.assert_allclose(exact, sampled, atol=5e-5)
    assert (exact == 0).sum() > 20 and (sampled[exact == 0] < 1e-4).all()
    np.testing.assert_allclose(exact[:50], point_segment_distance(centre[:50], a[:50], b[:50]), atol=1e-12)
    ends = [centre[50:100] - half[50:100] * [0, 0, 1], centre[50:100] + half[50:100] * [0, 0, 1]]
    np.testing.assert_allclose(exact[50:100], segment_segment_distance(a[50:100], b[50:100], *ends), atol=1e-12)


def test_point_distance_and_cores_of_each_shape():
    centre = np.array([0.1, -0.2, 0.5])
    shape = np.array([SPHERE, BOX, CAPSULE])
    half = np.array([[0.05, 0.05, 0.05], [0.1, 0.05, 0.2], [0.04, 0.04, 0.14]])
    core, radius = obstacle_core(shape, half)
    np.testing.assert_allclose(core, [[0, 0, 0], [0.1, 0.05, 0.2], [0, 0, 0.1]])
    np.testing.assert_allclose(radius, [0.05, 0, 0.04])
    above = centre + [0, 0, 0.3]  # straight above: the distance to the top of each
    np.testing.assert_allclose(point_obstacle_distance(above, centre, shape, half), 0.3 - half[:, 2], atol=1e-12)
    side = centre + [0.3, 0, 0.1]  # beside the axis, 10 cm up: the capsule's cylinder, the box's face
    np.testing.assert_allclose(point_obstacle_distance(side, centre, shape, half),
                               [np.hypot(0.3, 0.1) - 0.05, 0.2, 0.26], atol=1e-12)
    assert (point_obstacle_distance(centre, centre, shape, half) <= 0).all()  # inside each


def test_numpy_and_torch_agree():
    """The task's CPU backend runs the numpy path, the GPU the torch one: the same numbers (float32)."""
    rng = np.random.default_rng(2)
    a, b, centre, shape, half = (x.astype(np.float32) if x.dtype == np.float64 else x for x in random_scenes(rng, 300))
    as_torch = [torch.from_numpy(x) for x in (a, b, centre, shape, half)]
    np.testing.assert_allclose(segment_obstacle_distance(*as_torch).numpy(),
                               segment_obstacle_distance(a, b, centre, shape, half), atol=1e-6)
    np.testing.assert_allclose(point_obstacle_distance(as_torch[0], *as_torch[2:]).numpy(),
                               point_obstacle_distance(a, centre, shape, half), atol=1e-6)
    # batched as the task does it: (N, K, L) from (N, 1, L, 3) segments and (N, K, 1, 3) obstacles
    n, k, links = 5, 3, 8
    seg_a, seg_b = torch.rand(n, 1, links, 3), torch.rand(n, 1, links, 3)
    obs, sizes = torch.rand(n, k, 1, 3), 0.02 + 0.1 * torch.rand(n, k, 1, 3)
    kinds = torch.randint(3, (n, k, 1))
    batched = segment_obstacle_distance(seg_a, seg_b, obs, kinds, sizes)
    assert batched.shape == (n, k, links)
    one = segment_obstacle_distance(seg_a[2, 0, 4], seg_b[2, 0, 4], obs[2, 1, 0], kinds[2, 1, 0], sizes[2, 1, 0])
    torch.testing.assert_close(batched[2, 1, 4], one)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_parallel_and_degenerate_segments(dtype):
    """A segment parallel to a face or an axis, and a zero-length segment (a point), are exact too."""
    centre, half = np.zeros(3, dtype), np.array([0.1, 0.1, 0.1], dtype)
    a = np.array([[-0.5, 0.3, 0.0], [0.3, 0.0, -0.5], [0.2, 0.2, 0.2]], dtype)
    b = np.array([[0.5, 0.3, 0.0], [0.3, 0.0, 0.5], [0.2, 0.2, 0.2]], dtype)
    np.testing.assert_allclose(segment_box_distance(a, b, centre, half), [0.2, 0.2, np.sqrt(3) * 0.1], rtol=1e-6)
