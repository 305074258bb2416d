"""The task's scene: the workspace, the obstacle actors and their sizes, and the draw of each episode's target and
obstacles (the task's docstring, Starting State and Randomizations, says what is drawn and how).

Building reads the env (its ManiSkill scene and config); the samplers are functions of tensors.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import sapien
import torch
from mani_skill.utils.structs import Actor

from ms_visavoid.geometry import obstacle_core, point_box_distance, point_segment_distance, segment_box_distance
from ms_visavoid.robot.constants import START_QPOS, WORKSPACE_HALF
from ms_visavoid.robot.kinematics import Gen3Model
from ms_visavoid.spec.label import OBSTACLE_SHAPES
from ms_visavoid.spec.variants import TASK_ID, TaskConfig

CAPSULE_UPRIGHT = sapien.Pose(q=[math.sqrt(0.5), 0, -math.sqrt(0.5), 0])
"""SAPIEN's capsule lies along x: its visual turned -90 deg about y to stand along z."""
PARKED_Z = -10.0
"""Height (m) where an obstacle actor of a shape not drawn this episode waits: below the floor, beyond every camera."""
COLORS = dict(floor=[0.55, 0.55, 0.55, 1], wall=[0.8, 0.8, 0.8, 1], obstacle=[0.85, 0.15, 0.1, 1],
              target=[0.1, 0.8, 0.2, 1])


def build(scene, name: str, color, body_type: str, pose, *, half_size=None, radius=None, capsule=None,
          collision: bool = True, scene_idxs=None):
    """A box (``half_size``), sphere (``radius``) or vertical capsule (``capsule``: radius, axis half-length; visual
    only) actor, in every sub-scene or in ``scene_idxs``; visuals only where a renderer exists."""
    builder = scene.create_actor_builder()
    if collision:
        builder.add_box_collision(half_size=half_size) if radius is None else builder.add_sphere_collision(radius=radius)
    if scene.can_render():
        material = sapien.render.RenderMaterial(base_color=color)
        if capsule is not None:
            builder.add_capsule_visual(CAPSULE_UPRIGHT, radius=capsule[0], half_length=capsule[1], material=material)
        elif radius is None:
            builder.add_box_visual(half_size=half_size, material=material)
        else:
            builder.add_sphere_visual(radius=radius, material=material)
    if scene_idxs is not None:
        builder.set_scene_idxs(scene_idxs)
    builder.initial_pose = pose
    return builder.build_kinematic(name) if body_type == "kinematic" else builder.build_static(name)


def build_workspace(scene) -> list:
    """The floor and the four walls of the 2 m cube (static boxes)."""
    half = WORKSPACE_HALF
    floor = build(scene, "floor", COLORS["floor"], "static", sapien.Pose([0, 0, -0.05]), half_size=[half, half, 0.05])
    walls = [
        build(scene, f"wall_{i}", COLORS["wall"], "static", sapien.Pose(p), half_size=size)
        for i, (size, p) in enumerate([
            ([0.025, half, half], [half + 0.025, 0, half]),
            ([0.025, half, half], [-half - 0.025, 0, half]),
            ([half, 0.025, half], [0, half + 0.025, half]),
            ([half, 0.025, half], [0, -half - 0.025, half]),
        ])
    ]
    return [floor, *walls]


def draw_sizes(config: TaskConfig, num_envs: int, rng) -> np.ndarray:
    """The half extents (num_envs, K, S, 3) of every obstacle actor (slot, shape of ``obstacle_shapes``) in each
    sub-scene: uniform in ``obstacle_size_range`` from ManiSkill's per-sub-scene episode RNG ``rng``, else (no range,
    or ``rng`` None) ``obstacle_radius``. A sphere uses the first draw as its radius, a capsule the first as its radius
    and the third as its axis half-length."""
    shape = (config.num_obstacles, len(config.obstacle_shapes), 3)
    if config.obstacle_size_range is None or rng is None:
        draw = np.full((num_envs, *shape), config.obstacle_radius)
    else:
        draw = rng.uniform(*config.obstacle_size_range, size=shape).reshape(num_envs, *shape)
    half = draw.copy()
    for s, name in enumerate(config.obstacle_shapes):
        r = draw[:, :, s, 0]
        if name == "sphere":
            half[:, :, s] = r[..., None]
        elif name == "capsule":
            half[:, :, s] = np.stack([r, r, r + draw[:, :, s, 2]], axis=-1)
    return half  # float64: the default's radius reaches SAPIEN as the very number obstacle_radius


def primitive_size(shape: str, half) -> dict:
    """``build``'s size argument of an obstacle of ``shape`` with half extents ``half`` (3,): a sphere's radius, a
    box's half size, a capsule's (radius, axis half-length)."""
    return dict(sphere=dict(radius=float(half[0])), box=dict(half_size=[float(v) for v in half]),
                capsule=dict(capsule=(float(half[0]), float(half[2] - half[0]))))[shape]


def build_obstacles(env, half: np.ndarray) -> list[dict]:
    """Per slot, one kinematic visual-only actor per shape of ``obstacle_shapes`` (a dict shape -> actor), each
    sub-scene with its own size ``half`` (num_envs, K, S, 3) where sizes are drawn (built per sub-scene and merged)."""
    config = env.config
    slots = []
    for k in range(config.num_obstacles):
        slot = {}
        for s, shape in enumerate(config.obstacle_shapes):
            name = f"obstacle_{k}" if config.spheres_only else f"obstacle_{k}_{shape}"
            pose = sapien.Pose([0, 0, 3 + k] if config.spheres_only else [0, 0, PARKED_Z])

            def make(actor_name, h, scene_idxs=None, shape=shape, pose=pose):
                return build(env.scene, actor_name, COLORS["obstacle"], "kinematic", pose, collision=False,
                             scene_idxs=scene_idxs, **primitive_size(shape, h))

            if config.obstacle_size_range is None:  # one size in every sub-scene: one actor
                slot[shape] = make(name, half[0, k, s])
            else:
                parts = [make(f"{name}-{i}", half[i, k, s], [i]) for i in range(env.num_envs)]
                for part in parts:
                    env.remove_from_state_dict_registry(part)
                slot[shape] = Actor.merge(parts, name=name)
                env.add_to_state_dict_registry(slot[shape])
        slots.append(slot)
    return slots


def obstacle_visual(shape: str, half: np.ndarray) -> sapien.render.RenderBodyComponent:
    """A render body of one obstacle of ``shape`` and half extents ``half`` (3,), as ``build`` makes it: what
    ``resize_obstacles`` swaps in."""
    material = sapien.render.RenderMaterial(base_color=COLORS["obstacle"])
    size = primitive_size(shape, half)
    if shape == "sphere":
        part = sapien.render.RenderShapeSphere(size["radius"], material)
    elif shape == "box":
        part = sapien.render.RenderShapeBox(size["half_size"], material)
    else:
        part = sapien.render.RenderShapeCapsule(*size["capsule"], material)
        part.local_pose = CAPSULE_UPRIGHT
    body = sapien.render.RenderBodyComponent()
    body.attach(part)
    return body


def resize_obstacles(env, env_idx: torch.Tensor, half: np.ndarray) -> None:
    """Give the obstacle actors of the sub-scenes ``env_idx`` the half extents ``half`` (n, K, S, 3), without
    rebuilding the scene (``obstacle_size_per_episode``; CPU backend: each actor's render body is swapped for one of
    the new size, a fraction of a millisecond each; its segmentation id is the entity's and stays). Without a renderer
    only the sizes the collision check reads change."""
    rows = env_idx.cpu().tolist()
    env._built_half_extents[env_idx] = torch.as_tensor(half, dtype=torch.float32, device=env.device)
    if not env.scene.can_render():
        return
    for k, slot in enumerate(env.obstacle_actors):
        for s, (shape, actor) in enumerate(slot.items()):
            for row, i in enumerate(rows):
                entity = actor._objs[i]
                old = entity.find_component_by_type(sapien.render.RenderBodyComponent)
                body = obstacle_visual(shape, half[row, k, s])
                body.visibility = old.visibility
                entity.remove_component(old)
                entity.add_component(body)


def sample_target(start: torch.Tensor) -> torch.Tensor:
    """Targets around ``start`` (N, 3): polar axis +x, azimuth from -y over the top to +y."""
    n = len(start)
    r = 0.45 + 0.175 * torch.rand(n)
    theta = torch.deg2rad(100 * torch.rand(n))
    phi = torch.deg2rad(180 * torch.rand(n))
    direction = torch.stack([torch.cos(theta), -torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi)], 1)
    return start + r[:, None] * direction


def sample_shapes(config: TaskConfig, n: int, options: dict) -> torch.Tensor:
    """Each obstacle's shape this episode as an index of ``obstacle_shapes`` (n, K): drawn where there are several
    shapes, or ``options["obstacle_shapes"]`` (one name, or K names)."""
    k, shapes = config.num_obstacles, config.obstacle_shapes
    local = torch.randint(len(shapes), (n, k)) if len(shapes) > 1 else torch.zeros(n, k, dtype=torch.int64)
    if "obstacle_shapes" in options:
        names = options["obstacle_shapes"]
        names = [names] * k if isinstance(names, str) else list(names)
        if len(names) != k or not set(names) <= set(shapes):
            raise ValueError(f"{TASK_ID}: options['obstacle_shapes'] must be one or {k} names of {shapes}, got {names!r}")
        local = torch.tensor([shapes.index(name) for name in names]).expand(n, k)
    return local


def sample_obstacles(start, target, arm_segments, arm_radii, shape, half_extents, max_tries: int = 100) -> torch.Tensor:
    """Obstacle centres (N, K, 3) around the start-target segment for obstacles of ``shape`` (N, K; ids of
    ``OBSTACLE_SHAPES``) and ``half_extents`` (N, K, 3); resampled where one touches the arm (capsule segments
    ``arm_segments`` of radii ``arm_radii``) or the agent at the start, or holds the target."""
    n, k = shape.shape
    core, radius = obstacle_core(shape, half_extents)
    spheres = bool((shape == OBSTACLE_SHAPES.index("sphere")).all())
    seg = target - start
    length = torch.linalg.norm(seg, dim=1, keepdim=True)
    axis = seg / length
    # An orthonormal basis (u, v) of the plane perpendicular to the segment.
    helper = torch.where(axis[:, 2:3].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0]))
    u = torch.linalg.cross(axis, helper)
    u = u / torch.linalg.norm(u, dim=1, keepdim=True)
    v = torch.linalg.cross(axis, u)
    centres = torch.zeros(n, k, 3)
    todo = torch.ones(n, k, dtype=torch.bool)
    a, b = arm_segments
    clearance = radius[..., None] + arm_radii  # (N, K, L)
    for _ in range(max_tries):
        d = 0.30 + (length - 0.45) * torch.rand(n, k)
        r_off = 0.30 * torch.rand(n, k)
        angle = 2 * math.pi * torch.rand(n, k)
        offset = r_off[..., None] * (torch.cos(angle)[..., None] * u[:, None] + torch.sin(angle)[..., None] * v[:, None])
        candidate = start[:, None] + d[..., None] * axis[:, None] + offset
        centres = torch.where(todo[..., None], candidate, centres)
        if spheres:  # the dissertation's check, as it was
            dist_arm = point_segment_distance(centres[:, :, None], a[:, None], b[:, None])  # (N, K, L)
            touching = (dist_arm <= clearance).any(-1)
            touching |= torch.linalg.norm(centres - start[:, None], dim=-1) <= radius
        else:
            dist_arm = segment_box_distance(a[:, None], b[:, None], centres[:, :, None], core[:, :, None])
            touching = (dist_arm <= clearance).any(-1)
            touching |= point_box_distance(start[:, None], centres, core) <= radius
        touching |= point_box_distance(target[:, None], centres, core) <= radius  # never for the dissertation's
        todo = touching
        if not todo.any():
            break
    else:
        raise RuntimeError(f"{TASK_ID}: could not place an obstacle clear of the arm and the target in {max_tries} tries")
    return centres


@functools.cache
def _start_capsules() -> tuple[np.ndarray, np.ndarray]:
    model = Gen3Model()
    return model.capsules(model.fk(START_QPOS[None]))


def start_segments(n: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """The arm's capsule segments (n, L, 3) each at the start configuration, by the kinematic model (the simulated link
    poses are not updated yet at reset on a GPU backend)."""
    return tuple(torch.as_tensor(s, dtype=torch.float32, device=device).expand(n, -1, -1) for s in _start_capsules())
