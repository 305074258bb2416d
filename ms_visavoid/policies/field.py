"""``FieldPolicy``: a privileged rule for several obstacles that follows a navigation field (scalar observation: it reads
the true obstacles), the way around chosen by the scene alone, with no plan and no memory of the episode.

For each scene (the obstacle label and the target) it solves once, on a grid around the start, the target and the
obstacles, the travel time T(p) from every point p to the target through a medium whose speed falls near the obstacles
and the floor (the eikonal equation |grad T| = 1 / speed, by fast marching: ``skfmm.travel_time``):

    clearance(p) = min(distance from p to the nearest obstacle surface, height of p + (safe - floor))
    speed(p)     = (slow + (1 - slow) * smoothstep((clearance - block) / (safe - block))) * (1 + up * max(0, z - z_target))

so a path pays for coming within ``safe`` of an obstacle (most within ``block``, the arm's own radius and a margin),
and travels faster above the target's height: among the ways around it prefers over, which keeps the forearm (which
trails the tool from above) clear and makes one way around the default for most scenes, the clutter analogue of the
detour rule's lift. Every step the agent follows the descent of T for ``lookahead`` metres (a carrot on the path the
field traces from the agent) and the action moves 1 cm towards that point and turns the tool axis towards it
(``rules.step_towards``, ``rot_gain`` as the detour rule's). The action is a function of the scalar observation alone
(the field is a function of the scene), so equal states get equal labels, which is what made the detour rule a
teacher students could imitate; unlike that rule it goes around any number of obstacles of any shape.

Its settings were chosen on tuning scenes of ``Gen3ReachAvoidClutter-v1`` (a vector env seeded 5000, then
``eval/evaluate.py``'s seed 4999), never on the evaluation seeds; what each did: docs/results.md, "Clutter: a
navigation-field teacher and order-free perception with depth". The field models the tool point only (the arm's links
are covered by the margins and the preference for over), which is where it falls short of the whole-arm planner
(``ExpertPolicy``). In the open the preference for height arcs the path upwards.
"""

from __future__ import annotations

import time

import numpy as np
import skfmm
import torch
from scipy.ndimage import map_coordinates

from ms_visavoid.geometry import point_obstacle_distance
from ms_visavoid.policies.rules import step_towards
from ms_visavoid.robot.constants import WORKSPACE_HALF
from ms_visavoid.spec import AgentState, LabelLayout, Obstacles

TARGET_RADIUS = 0.03
"""The field's zero level: a sphere of this radius (m) around the target, where the travel time is 0."""
ARRIVED = 0.04
"""Within this distance (m) of the target the carrot is the target itself."""


class FieldPolicy:
    """Privileged navigation-field rule on the scalar observation (see the module docstring).

    ``policy(obs) -> (N, 6)`` float32 actions in [-1, 1]; ``obs`` the (N, D + 23) scalar observation or a dict with it
    under ``"state"``; ``layout`` (a ``LabelLayout`` or a task id) how its label is laid out (None: the registered task
    of that width). Settings (m unless said): ``resolution`` of the grid, ``pad`` around the scene's points, ``block``
    and ``safe`` the clearances where the speed is least and full, ``slow`` the least speed (a fraction), ``floor`` the
    clearance the floor counts as at height 0, ``up`` the speed gained per metre above the target, ``lookahead`` the
    carrot's distance along the field, ``rot_gain`` the rotation's gain (as ``DetourPolicy``). ``stats`` counts the
    fields built and their time (``builds``, ``build_s``) and the labels given (``labels``).
    """

    def __init__(self, resolution: float = 0.025, pad: float = 0.3, block: float = 0.09, safe: float = 0.22,
                 slow: float = 0.02, floor: float = 0.10, up: float = 3.0, lookahead: float = 0.3,
                 rot_gain: float = 10.0, layout: LabelLayout | str | None = None):
        if not (0 < resolution <= 0.1 and pad >= 0 and 0 <= block < safe and 0 < slow <= 1 and 0 <= floor <= safe
                and up >= 0 and lookahead >= resolution and rot_gain > 0):
            raise ValueError(f"FieldPolicy needs 0 < resolution <= 0.1, pad >= 0, 0 <= block < safe, 0 < slow <= 1, "
                             f"0 <= floor <= safe, up >= 0, lookahead >= resolution and rot_gain > 0; got resolution="
                             f"{resolution}, pad={pad}, block={block}, safe={safe}, slow={slow}, floor={floor}, up={up}, "
                             f"lookahead={lookahead}, rot_gain={rot_gain}")
        self.model = "scalar"
        self.resolution, self.pad, self.block, self.safe, self.slow = resolution, pad, block, safe, slow
        self.floor, self.up, self.lookahead, self.rot_gain = floor, up, lookahead, rot_gain
        self.layout = LabelLayout.of(layout) if isinstance(layout, str) else layout
        self.fields: dict[int, tuple[bytes, np.ndarray, np.ndarray]] = {}
        """Per environment row: its scene's key, the grid's lower corner and the unit descent direction (3, X, Y, Z)."""
        self.stats = dict(builds=0, build_s=0.0, labels=0)

    def reset(self):
        """Forget every cached field."""
        self.fields.clear()

    @torch.no_grad()
    def __call__(self, obs) -> torch.Tensor:
        obs = torch.as_tensor(obs["state"] if isinstance(obs, dict) else obs)
        device = obs.device
        obs = obs.detach().cpu().double()
        layout = LabelLayout.resolve(obs.shape[-1], self.layout, "FieldPolicy")
        label, state = layout.split(obs)
        obstacles = layout.parse(label.numpy())
        agent = AgentState.of(state)
        target, agent_pos = agent.target_pos.numpy(), agent.agent_pos.numpy()
        goals = np.empty_like(agent_pos)
        for i in range(len(obs)):
            key = np.concatenate([label[i].numpy(), target[i]]).astype(np.float32).tobytes()
            if i not in self.fields or self.fields[i][0] != key:
                self.fields[i] = (key, *self.field(obstacles.take(i), target[i], agent_pos[i]))
            goals[i] = self.carrot(agent_pos[i], target[i], *self.fields[i][1:])
        self.stats["labels"] += len(obs)
        action = step_towards(torch.as_tensor(goals), agent.agent_pos, agent.agent_quat, align=True,
                              rot_gain=self.rot_gain)
        return action.to(device)

    def field(self, obstacles: Obstacles, target: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The grid's lower corner (3,) and the unit descent direction of the travel time to ``target`` (3, X, Y, Z)
        for one scene's ``obstacles``, on a grid around them, ``target`` and ``start`` inside the workspace."""
        began = time.perf_counter()
        centres = np.asarray(obstacles.centre).reshape(-1, 3)
        points = np.concatenate([centres, target[None], start[None]])
        inner = WORKSPACE_HALF - 0.05
        lo = np.maximum(points.min(0) - self.pad, [-inner, -inner, 0.0])
        hi = np.minimum(points.max(0) + self.pad, [inner, inner, 2 * WORKSPACE_HALF - 0.05])
        axes = [np.arange(a, b + self.resolution, self.resolution) for a, b in zip(lo, hi, strict=True)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)  # (X, Y, Z, 3)
        clearance = np.full(grid.shape[:-1], np.inf)
        if len(centres):
            clearance = point_obstacle_distance(grid[..., None, :], obstacles.centre, obstacles.shape,
                                                obstacles.half).min(-1)
        clearance = np.minimum(clearance, grid[..., 2] + (self.safe - self.floor))
        x = np.clip((clearance - self.block) / (self.safe - self.block), 0.0, 1.0)
        above = np.clip(grid[..., 2] - target[2], 0, None)
        speed = (self.slow + (1 - self.slow) * x * x * (3 - 2 * x)) * (1 + self.up * above)
        phi = np.linalg.norm(grid - target, axis=-1) - TARGET_RADIUS
        if not (phi < 0).any():  # the target lies between grid points: mark the nearest one
            phi.flat[np.argmin(phi)] = -1e-3
        travel = np.asarray(skfmm.travel_time(phi, speed, dx=self.resolution)).astype(np.float64)
        travel[phi < 0] = 0.0
        grad = np.stack(np.gradient(travel, self.resolution), 0)
        descent = -grad / np.linalg.norm(grad, axis=0, keepdims=True).clip(1e-12)
        self.stats["builds"] += 1
        self.stats["build_s"] += time.perf_counter() - began
        return lo, descent

    def carrot(self, p: np.ndarray, target: np.ndarray, lo: np.ndarray, descent: np.ndarray) -> np.ndarray:
        """The point ``lookahead`` along the field's descent from ``p`` (the target once within ``ARRIVED`` of it)."""
        p, left = p.copy(), self.lookahead
        while left > 1e-9:
            to_target = np.linalg.norm(target - p)
            if to_target < ARRIVED:
                return target.copy()
            index = ((p - lo) / self.resolution)[:, None]
            direction = np.array([map_coordinates(descent[j], index, order=1, mode="nearest")[0] for j in range(3)])
            norm = np.linalg.norm(direction)
            if norm < 1e-9:
                return target.copy()
            h = min(self.resolution, left, to_target)
            p, left = p + direction / norm * h, left - h
        return p
