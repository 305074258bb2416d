"""The rules: random actions, the naive straight line, and the privileged detour rule (a function of the scalar
observation: it reads the true obstacle positions). Each reads the observation through ``ms_visavoid.spec``."""

from __future__ import annotations

import math

import torch

from ms_visavoid.geometry import obstacle_extent, point_obstacle_distance, segment_obstacle_distance
from ms_visavoid.robot.constants import POS_STEP, ROT_STEP
from ms_visavoid.spec import AgentState, LabelLayout, Obstacles, state_of
from ms_visavoid.spec.label import SPHERE_RADIUS  # the reference the detour rule's trigger and clearance are set for


class RandomPolicy:
    """Uniform actions in [-1, 1]^6 (seeded)."""

    def __init__(self, model: str = "visual", seed: int = 0):
        self.model = model
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, obs) -> torch.Tensor:
        n = len(state_of(obs))
        return torch.rand(n, 6, generator=self.generator) * 2 - 1


def _norm(v: torch.Tensor) -> torch.Tensor:
    """|v| (N, 1), at least 1e-9."""
    return torch.linalg.norm(v, dim=1, keepdim=True).clamp_min(1e-9)


def step_towards(goal: torch.Tensor, agent_pos: torch.Tensor, agent_quat: torch.Tensor, align: bool,
                 rot_gain: float = 1.0) -> torch.Tensor:
    """The action moving the agent at most one step (1 cm) straight to ``goal``; with ``align``, also turning the tool
    axis (the agent frame's z) towards the goal: the rotation vector / (``rot_gain`` * one rotation step, 2 degrees),
    clipped to one step per axis (``rot_gain`` = 1: full steps unless nearly aligned)."""
    offset = goal - agent_pos
    dist = _norm(offset)
    translation = offset / dist * torch.clamp(dist / POS_STEP, max=1.0)
    rotation = torch.zeros_like(translation)
    if align:
        w, x, y, z = agent_quat.unbind(1)
        tool_axis = torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], 1)
        direction = offset / dist
        axis = torch.linalg.cross(tool_axis, direction)
        angle = torch.atan2(torch.linalg.norm(axis, dim=1, keepdim=True), (tool_axis * direction).sum(1, keepdim=True))
        rotvec = axis / _norm(axis) * angle
        rotation = torch.clamp(rotvec / (rot_gain * ROT_STEP), -1.0, 1.0)
    return torch.cat([translation, rotation], dim=1).float()


class NaivePolicy:
    """Straight-line steps of the agent towards the target, ignoring the obstacle.

    As the original code: at most 1 cm per step, no rotation. ``align=True`` is the text's variant
    that also turns the agent's tool axis towards the target, to help the IK.
    """

    def __init__(self, model: str = "visual", align: bool = False):
        self.model = model
        self.align = align

    def __call__(self, obs) -> torch.Tensor:
        s = AgentState.of(obs)
        return step_towards(s.target_pos, s.agent_pos, s.agent_quat, self.align)


class DetourPolicy:
    """A privileged closed-loop rule (scalar observation: it reads the true obstacle positions): one detour waypoint.

    Every step, from the current state alone: let d be the distance from the obstacle centre to the straight segment
    from the agent to the target. The detour point lies ``clearance`` from the centre in the direction from the centre
    to the segment's closest point, tilted upwards (+``lift`` z) and made perpendicular to the segment. The goal is the
    detour point where d < ``trigger`` - ``band``, the target where d > ``trigger`` + ``band``, and between the two
    linearly in d (``band`` = 0: a switch at ``trigger``, the obstacle radius + 10 cm). The action moves the agent 1 cm
    towards the goal and turns the tool axis towards it, proportionally: the angle / (``rot_gain`` * 2 degrees) per
    axis, clipped to one rotation step (``rot_gain`` = 1: full steps as naive-align).

    ``height_weight`` scales the height (z) of the centre-to-segment direction before the detour direction is taken
    from it: 1 (the default) is the rule above; 0 takes the side from the horizontal offset alone (then lifted), so
    the way around does not flip between over and under with the obstacle's height relative to the path, which a
    top-down camera sees worst. Where the obstacle sits on the path its side flips, and a student that sees it 1-2 cm
    off regresses the mean of both sides, the lift alone; a wider ``clearance`` puts that mean high enough over the
    obstacle. The visual DAgger recipe's teacher is ``clearance=0.35, lift=0.5, height_weight=0``; how each setting
    was chosen, with its measurements: docs/results.md, "Where the level-rule students fail, and a teacher they can imitate".

    Other obstacles (a variant's label, ``LabelLayout``): d is the segment's distance to the obstacle's surface plus
    the dissertation's radius (``SPHERE_RADIUS``; the task's d_obstacle convention: the sphere's d at the same
    clearance; exact for every shape, ``geometry.segment_obstacle_distance``), the detour goes around the obstacle
    of least d, and its point lies ``clearance`` + (the obstacle's extent in that direction - ``SPHERE_RADIUS``) from
    the centre. With several obstacles the detour direction is turned about the segment, 45 degrees at a time, to
    the first whose point is at least ``trigger`` - ``SPHERE_RADIUS`` (10 cm) from every other obstacle's surface
    (else the one farthest from them). ``layout``: the label's layout (a ``LabelLayout`` or a task id); None reads it
    from the observation's width (26 values: the dissertation's one sphere; 50: the clutter variant).

    Its action is a continuous function of the observation (no plan, no memory) on one obstacle, which makes it a
    consistent DAgger teacher (with several, the choice of obstacle and of direction can switch); ``ExpertPolicy``
    (the whole-arm planner) solves more scenes. ``band`` and ``rot_gain`` were chosen on tuning scenes by
    ``eval/tune_detour.py`` (docs/results.md); ``DetourPolicy(band=0, rot_gain=1)`` is the learning notes' switching rule,
    whose bang-bang rotation a student fits worst (docs/results.md).
    """

    TURNS = (0, 45, -45, 90, -90, 135, -135, 180)
    """Detour directions tried with several obstacles (degrees about the segment, in order)."""

    def __init__(self, trigger: float = 0.175, clearance: float = 0.25, lift: float = 0.7, band: float = 0.05,
                 rot_gain: float = 10.0, height_weight: float = 1.0,
                 layout: LabelLayout | str | None = None):
        if band < 0 or rot_gain <= 0 or not 0.0 <= height_weight <= 1.0 or not 0.0 < trigger < clearance:
            raise ValueError(f"DetourPolicy needs band >= 0, rot_gain > 0, 0 <= height_weight <= 1 and 0 < trigger < "
                             f"clearance (the detour point lies beyond the distance that triggers it), got band={band}, "
                             f"rot_gain={rot_gain}, height_weight={height_weight}, trigger={trigger}, clearance={clearance}")
        self.model, self.trigger, self.clearance, self.lift = "scalar", trigger, clearance, lift
        self.band, self.rot_gain, self.height_weight = band, rot_gain, height_weight
        self.layout = LabelLayout.of(layout) if isinstance(layout, str) else layout

    def __call__(self, obs) -> torch.Tensor:
        goal, _, agent_pos, agent_quat = self._goal(obs)
        return step_towards(goal, agent_pos, agent_quat, align=True, rot_gain=self.rot_gain)

    def detour_weight(self, obs) -> torch.Tensor:
        """(N, 1) in [0, 1]: how far the rule's goal has moved from the target to its detour point in each state (0:
        straight to the target, 1: to the detour point; between the two within ``band`` of ``trigger``)."""
        return self._goal(obs)[1].float()

    def _goal(self, obs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The goal (N, 3), its detour weight (N, 1), the agent's position and quaternion."""
        obs = torch.as_tensor(obs["state"] if isinstance(obs, dict) else obs, dtype=torch.float64)
        layout = LabelLayout.resolve(obs.shape[-1], self.layout, "DetourPolicy")
        label, state = layout.split(obs)
        obstacles = _tensors(layout.parse(label))
        state = AgentState.of(state)
        target, agent_pos, agent_quat = state.target_pos, state.agent_pos, state.agent_quat
        centre = obstacles.centre  # (N, K, 3)
        segment = target - agent_pos
        length = _norm(segment)
        along = segment / length
        t = ((centre - agent_pos[:, None]) * along[:, None]).sum(-1, keepdim=True).clamp(min=0.0).minimum(length[:, None])
        away = agent_pos[:, None] + t * along[:, None] - centre
        if layout.shapes == ("sphere",):  # the centre's distance (the dissertation's rule, as it was)
            distance = torch.linalg.norm(away, dim=-1) + (SPHERE_RADIUS - obstacles.half[..., 0])
        else:
            distance = segment_obstacle_distance(agent_pos[:, None], target[:, None], centre, obstacles.shape,
                                                 obstacles.half) + SPHERE_RADIUS
        j = distance.argmin(1, keepdim=True)  # the most blocking obstacle
        distance = distance.gather(1, j)
        pick = j[..., None].expand(-1, 1, 3)
        centre_j, away = centre.gather(1, pick)[:, 0], away.gather(1, pick)[:, 0]
        if self.band > 0:
            weight = ((self.trigger + self.band - distance) / (2 * self.band)).clamp(0.0, 1.0)
        else:
            weight = (distance < self.trigger).double()
        up = torch.zeros_like(away)
        up[:, 2] = self.lift
        if self.height_weight != 1.0:  # the direction from the obstacle's offset in height, weighted
            away = away * away.new_tensor([1.0, 1.0, self.height_weight])
        side = away / _norm(away) + up
        side = side - (side * along).sum(1, keepdim=True) * along
        side = side / _norm(side)
        if layout.num_obstacles > 1:
            detour = self._free_detour(side, along, obstacles, j)
        else:
            grow = obstacle_extent(obstacles.shape[:, 0], obstacles.half[:, 0], side)[:, None] - SPHERE_RADIUS  # sphere: 0
            detour = centre_j + (self.clearance + grow) * side
        return weight * detour + (1 - weight) * target, weight, agent_pos, agent_quat

    def _free_detour(self, side, along, obstacles, j) -> torch.Tensor:
        """(N, 3): the detour point around obstacle ``j`` (N, 1) in the first of ``TURNS`` (side turned about the
        segment) that keeps ``trigger`` - ``SPHERE_RADIUS`` from every other obstacle, else the most clear one."""
        n, k = obstacles.shape.shape
        angles = torch.deg2rad(torch.tensor(self.TURNS, dtype=torch.float64))[None, :, None]
        sides = side[:, None] * torch.cos(angles) + torch.linalg.cross(along, side)[:, None] * torch.sin(angles)
        blocking = obstacles.take((torch.arange(n)[:, None], j.expand(-1, len(self.TURNS))))  # (N, M)
        grow = obstacle_extent(blocking.shape, blocking.half, sides) - SPHERE_RADIUS
        points = blocking.centre + (self.clearance + grow)[..., None] * sides
        gap = point_obstacle_distance(points[:, :, None], obstacles.centre[:, None], obstacles.shape[:, None],
                                      obstacles.half[:, None])  # (N, M, K)
        others = torch.arange(k)[None, None] != j[:, :, None]
        gap = torch.where(others, gap, torch.full_like(gap, math.inf)).amin(-1)  # (N, M)
        free = gap >= self.trigger - SPHERE_RADIUS
        choice = torch.where(free.any(1), free.double().argmax(1), gap.argmax(1))
        return points[torch.arange(n), choice]


def _tensors(obstacles: Obstacles) -> Obstacles:
    return Obstacles(*(torch.as_tensor(x) for x in obstacles))
