"""A step's outcome from the task state: collisions, distances, the reward's terms and the step info (``INFO_SCHEMA``).

Pure functions of a ``TaskConfig`` and a task state (``Gen3ReachAvoidEnv.task_state``: the tool point, the agent, the
target, the obstacles, the arm's capsules), numpy or torch (``ms_visavoid.arrays``): the same code runs the CPU
backend's one scene in numpy and the GPU's batch in torch. The reward is documented once, in the task's docstring.
"""

from __future__ import annotations

from ms_visavoid.arrays import namespace, norm
from ms_visavoid.geometry import (
    obstacle_core,
    point_box_distance,
    point_obstacle_distance,
    point_segment_distance,
    segment_box_distance,
    segment_segment_distance,
)
from ms_visavoid.robot.constants import WORKSPACE_HALF
from ms_visavoid.spec.variants import TaskConfig

INFO_SCHEMA = {
    "success": "bool (N,): the tool point is within success_distance of the target and nothing collides",
    "fail": "bool (N,): a collision of any kind (ends the episode)",
    "collision_obstacle": "bool (N,): an arm link or the agent touches an obstacle",
    "collision_workspace": "bool (N,): a link touches the floor or a wall",
    "collision_self": "bool (N,): two links at least three apart in the chain touch",
    "target_pos": "float (N, 3): the target (m, sub-scene frame)",
    "obstacle_pos": "float (N, 3) with one obstacle (zeros without), (N, K, 3) with K > 1: every obstacle's centre (m)",
    "obstacle_shape": "int64 (N, K): each obstacle's shape, an index of spec.OBSTACLE_SHAPES (0 sphere, 1 box, "
                      "2 capsule)",
    "obstacle_half_extents": "float (N, K, 3): each obstacle's size, the half sizes of its axis-aligned bounding box (m)",
    "obstacle_label": "float (N, K * F): the auxiliary head's label (spec.LabelLayout.encode); obstacle_pos by default",
    "tcp_pos": "float (N, 3): the tool point (m)",
    "agent_pos": "float (N, 3): the agent, the controller's target pose (m)",
    "d_target": "float (N,): tool point to target (m)",
    "d_obstacle": "float (N,): the obstacle term's distance, d_obstacle_surface + obstacle_radius: for spheres of "
                  "radius obstacle_radius (the default) the distance to the nearest centre (m)",
    "d_obstacle_surface": "float (N,): tool point to the nearest obstacle surface, 0 inside one, inf without (m)",
    "d_decoupling": "float (N,): agent to tool point (m)",
    "ik_success": "bool (N,): the IK followed the agent this step (False: the arm held its last valid configuration)",
    "arm_segments": "float (N, 8, 2, 3): each link's capsule axis, both ends (m)",
    "reward_target": "float (N,): the target term, 0 on success",
    "reward_obstacle": "float (N,): the obstacle term, 0 on success",
    "reward_decoupling": "float (N,): the decoupling term, 0 on success",
    "reward_outcome": "float (N,): +success_reward on success, collision_reward on a collision, else 0",
}
"""The task's step info (``evaluate``), declared once: the batch (``ms_visavoid.vector``), evaluation and Rerun review
read these keys. The four ``reward_*`` terms sum to the reward (formulas: the task's docstring, Rewards). K is
``num_obstacles``."""
INFO_KEYS = tuple(INFO_SCHEMA)


def huber(x, delta: float):
    """Huber loss: x^2/2 for |x| <= delta, else delta * (|x| - delta/2); numpy or torch."""
    ax = abs(x)
    return namespace(x).where(ax <= delta, 0.5 * x * x, delta * (ax - 0.5 * delta))


def collisions(config: TaskConfig, state: dict, self_pairs) -> dict:
    """The three collision kinds (N,) and the capsule segments (N, L, 2, 3) of a task state; ``self_pairs`` (2, P) the
    link index pairs checked for self-collision."""
    a, b = state["segments"]
    radii = state["radii"]
    xp = namespace(a)
    if config.num_obstacles:
        obs, agent = state["obstacle_pos"], state["agent_pos"][:, None]
        if config.spheres_only:  # the dissertation's distances, as they were
            radius = state["obstacle_half_extents"][..., 0]  # (N, K)
            dist = point_segment_distance(obs[:, :, None], a[:, None], b[:, None]) - radii  # (N, K, L)
            inside = norm(obs - agent) <= radius
        else:  # exact for every shape: the capsule axis to the obstacle's core
            core, radius = obstacle_core(state["obstacle_shape"], state["obstacle_half_extents"])  # (N, K, 3), (N, K)
            dist = segment_box_distance(a[:, None], b[:, None], obs[:, :, None], core[:, :, None]) - radii
            inside = point_box_distance(agent, obs, core) <= radius
        obstacle = (dist <= radius[..., None]).any(-1).any(-1) | inside.any(-1)
    else:
        obstacle = xp.zeros_like(a[:, 0, 0], dtype=bool)
    ends = xp.concatenate([a[:, 1:], b[:, 1:]], axis=1)  # every link but the fixed base
    r = xp.concatenate([radii[1:], radii[1:]])
    floor_or_wall = ((ends[..., 2] - r) <= 0).any(-1) | ((abs(ends[..., :2]) + r[:, None]) >= WORKSPACE_HALF).any(-1).any(-1)
    i, j = self_pairs
    gap = segment_segment_distance(a[:, i], b[:, i], a[:, j], b[:, j]) - radii[i] - radii[j]
    self_collision = (gap <= 0).any(-1)
    return dict(collision_obstacle=obstacle, collision_workspace=floor_or_wall, collision_self=self_collision,
                arm_segments=xp.stack([a, b], axis=2))


def step_info(config: TaskConfig, state: dict, self_pairs) -> dict:
    """The step info (``INFO_SCHEMA``) of a task state, in its array type."""
    tcp_pos, agent_pos, obstacle_pos = state["tcp_pos"], state["agent_pos"], state["obstacle_pos"]
    xp = namespace(tcp_pos)
    d_target = norm(tcp_pos - state["target_pos"])
    shape, half = state["obstacle_shape"], state["obstacle_half_extents"]
    k = config.num_obstacles
    if k:
        if config.spheres_only:
            centre = norm(obstacle_pos - tcp_pos[:, None])  # (N, K)
            d_surface = xp.amin(centre - half[..., 0], axis=1).clip(0, None)
        else:
            surface = point_obstacle_distance(tcp_pos[:, None], obstacle_pos, shape, half)  # (N, K)
            d_surface = xp.amin(surface, axis=1).clip(0, None)
        if config.dissertation_obstacles:  # the same number, as the dissertation computes it
            d_obstacle = xp.amin(centre, axis=1)
        else:
            d_obstacle = d_surface + config.obstacle_radius
    else:
        d_obstacle = xp.full_like(d_target, float("inf"))
        d_surface = xp.full_like(d_target, float("inf"))
    kinds = collisions(config, state, self_pairs)
    arm_segments = kinds.pop("arm_segments")
    fail = kinds["collision_obstacle"] | kinds["collision_workspace"] | kinds["collision_self"]
    info = dict(
        success=(d_target <= config.success_distance) & ~fail,
        fail=fail,
        **kinds,
        target_pos=state["target_pos"],
        obstacle_pos=(obstacle_pos[:, 0] if k == 1 else obstacle_pos) if k else xp.zeros_like(tcp_pos),
        obstacle_shape=shape,
        obstacle_half_extents=half,
        obstacle_label=config.label_layout.encode(obstacle_pos, shape, half),
        tcp_pos=tcp_pos,
        agent_pos=agent_pos,
        d_target=d_target,
        d_obstacle=d_obstacle,
        d_obstacle_surface=d_surface,
        d_decoupling=norm(agent_pos - tcp_pos),
        arm_segments=arm_segments,
        ik_success=state["ik_success"],
    )
    info.update(reward_terms(config, info))
    return info


def reward_terms(config: TaskConfig, info: dict) -> dict:
    """The reward's four signed terms (the task's docstring, Rewards); their sum is the reward at every step."""
    success, fail = info["success"], info["fail"]
    xp = namespace(success)
    r_target = -config.c_target * huber(info["d_target"], config.huber_delta)
    r_obstacle = -config.c_obstacle * (config.d_ref / (info["d_obstacle"] + config.d_ref)) ** config.obstacle_power
    d_dec = info["d_decoupling"]
    r_decoupling = -config.c_decoupling * xp.where(d_dec < config.decoupling_deadband, xp.zeros_like(d_dec), d_dec)
    zero = xp.zeros_like(r_target)
    outcome = xp.where(success, zero + config.success_reward, xp.where(fail, zero + config.collision_reward, zero))
    return dict(
        reward_target=xp.where(success, zero, r_target),
        reward_obstacle=xp.where(success, zero, r_obstacle),
        reward_decoupling=xp.where(success, zero, r_decoupling),
        reward_outcome=outcome,
    )
