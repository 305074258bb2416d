"""The expert's planner (steps 2 to 4 of the method, see the package docstring): candidate agent paths around the
obstacles, orientation modes, the whole-body rollout of every candidate with the controller model, its clearances, and
the choice of one ``Plan`` per row.

Every row's candidates are rolled out in one batch (rows x paths x modes); candidates leave the batch when they collide,
reach the target, or can no longer beat their row's best safe candidate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ms_visavoid.geometry import obstacle_extent, quat_to_matrix, rotation_log, segment_obstacle_distance
from ms_visavoid.policies.expert.controller import ArmState, ControllerModel, Rollout
from ms_visavoid.robot.constants import POS_STEP, ROT_STEP, SHOULDER
from ms_visavoid.spec.label import Obstacles

MODES = ("hold", "motion", "target", "radial", "restore")
"""The orientation modes by index: hold the agent's orientation; turn the tool axis towards the motion (the current
waypoint), towards the target, or away from the shoulder; back to the tool's observed orientation (only for a decoupled
agent)."""
HOLD, MOTION, TARGET, RADIAL, RESTORE = range(len(MODES))


@dataclass
class Plan:
    """One row's chosen rollout, the expert's plan for a scene: the modelled states after 0 .. ``valid`` steps, the
    actions of its ``valid`` steps, and how it was chosen."""

    key: np.ndarray
    """The scene it was planned for: the obstacle label and the target."""
    agent_pos: np.ndarray
    """(valid + 1, 3) the agent's position."""
    agent_rot: np.ndarray
    """(valid + 1, 3, 3) the agent's orientation."""
    action: np.ndarray
    """(valid, 6) the actions."""
    tool_pos: np.ndarray
    """(valid + 1, 3) the tool point."""
    link_pos: np.ndarray
    """(valid + 1, 8, 3) the link origins."""
    mode: int
    """The orientation mode (an index of ``MODES``)."""
    vertices: np.ndarray
    """The agent path's vertices after the start (the last one the target)."""
    cost: float
    """Steps plus the soft-clearance penalty; inf where no candidate was safe (a short plan, replanned soon)."""
    min_arm: float
    """The least arm-obstacle clearance along the rollout (m)."""
    min_other: float
    """The least agent-obstacle, self and workspace clearance (m)."""
    done_at: int
    """The step the tool reached the target (-1: never)."""
    jumped: bool
    """Whether a joint jumped (an IK branch switch)."""
    k: int = 0
    """The step the observation was last matched to."""

    @property
    def valid(self) -> int:
        """Steps of the plan."""
        return len(self.action)

    def is_for(self, key: np.ndarray) -> bool:
        """Whether the plan was made for the scene ``key`` (to 1e-5)."""
        return self.key.shape == key.shape and not np.abs(self.key - key).max() > 1e-5


@dataclass
class Candidates:
    """B candidates (a row's path and an orientation mode): the row each plans for, its mode, its path's vertices
    (padded with the last), and the row's target, obstacles and observed tool orientation."""

    owner: np.ndarray
    mode: np.ndarray
    vertices: np.ndarray
    """(B, V, 3) the path's vertices after the start, padded with its last."""
    num_vertices: np.ndarray
    target: np.ndarray
    obstacles: Obstacles
    tool_rot: np.ndarray

    def take(self, index) -> Candidates:
        """The candidates ``index``."""
        return Candidates(self.owner[index], self.mode[index], self.vertices[index], self.num_vertices[index],
                          self.target[index], self.obstacles.take(index), self.tool_rot[index])


@dataclass
class Outcome:
    """Per candidate, what its rollout came to."""

    min_arm: np.ndarray
    """The least arm-obstacle clearance (m)."""
    min_other: np.ndarray
    """The least agent-obstacle, self and workspace clearance (m)."""
    jumped: np.ndarray
    """A joint jumped."""
    done_at: np.ndarray
    """The step the tool reached the target (-1: never)."""
    dead_at: np.ndarray
    """The step of a collision (-1: none)."""
    steps: int
    """Steps rolled out (the last candidates' last step)."""


def rotation_action(mode, agent_rot, agent_pos, waypoint, target, tool_rot) -> np.ndarray:
    """The rotation action (B, 3) in [-1, 1] of each candidate's orientation mode (``MODES``)."""
    axis = agent_rot[:, :, 2]
    want = np.where((mode == MOTION)[:, None], waypoint - agent_pos,
                    np.where((mode == TARGET)[:, None], target - agent_pos, agent_pos - SHOULDER))
    norm = np.sqrt((want * want).sum(1))
    want = want / np.maximum(norm, 1e-9)[:, None]
    cross = np.stack([axis[:, 1] * want[:, 2] - axis[:, 2] * want[:, 1],
                      axis[:, 2] * want[:, 0] - axis[:, 0] * want[:, 2],
                      axis[:, 0] * want[:, 1] - axis[:, 1] * want[:, 0]], 1)
    sin = np.sqrt((cross * cross).sum(1))
    angle = np.arctan2(sin, (axis * want).sum(1))
    scale = np.where((norm > 0.02) & (mode != HOLD), angle / np.maximum(sin, 1e-9), 0.0)
    rotvec = cross * scale[:, None]
    restore = mode == RESTORE
    if restore.any():
        rotvec[restore] = rotation_log(tool_rot[restore] @ np.swapaxes(agent_rot[restore], 1, 2))
    return np.minimum(np.maximum(rotvec / ROT_STEP, -1.0), 1.0)


@dataclass
class Planner:
    """Candidate paths, their rollouts with ``controller`` and the choice (the ``ExpertPolicy`` arguments of the same
    names)."""

    controller: ControllerModel
    radii: tuple[float, ...]
    directions: int
    obstacle_margin: float
    margin: float
    soft_clearance: float
    soft_weight: float
    success_distance: float
    horizon: int
    jump: float
    modes: tuple[int, ...]
    block_distance: float

    def plan(self, key, obstacles: Obstacles, target, agent_pos, agent_quat, q, tool_pos, tool_quat,
             kinematics, paths: list[list[np.ndarray]] | None = None) -> list[Plan]:
        """One plan per row (R) of the given scenes (keys, obstacles, targets) and observed states (agent pose, full
        joint configuration, tool pose, its kinematic state); ``paths``: each row's candidate agent paths (vertices
        after the agent, the last the target) instead of ``candidate_paths``'."""
        if paths is None:
            paths = self.candidate_paths(obstacles, target, agent_pos, tool_pos)
        decoupled = np.linalg.norm(agent_pos - tool_pos, axis=1) > 0.02
        owner, verts, mode = [], [], []
        for r, row_paths in enumerate(paths):
            for path in row_paths:
                for m in self.modes + (RESTORE,) if decoupled[r] else self.modes:
                    owner.append(r)
                    verts.append(path)
                    mode.append(m)
        owner = np.array(owner)
        vertices = np.zeros((len(owner), max(len(v) for v in verts), 3))
        num_vertices = np.zeros(len(owner), dtype=np.int64)
        for j, v in enumerate(verts):
            vertices[j, : len(v)] = v
            vertices[j, len(v):] = v[-1]
            num_vertices[j] = len(v)
        candidates = Candidates(owner, np.array(mode), vertices, num_vertices, target[owner], obstacles.take(owner),
                                quat_to_matrix(tool_quat[owner]))
        q0 = q[owner].copy()
        start = ArmState(agent_pos[owner].copy(), quat_to_matrix(agent_quat[owner]), q0, q0.copy(),
                         tuple(x[owner] for x in kinematics))
        rollout, outcome = self.rollout(candidates, start, len(target))
        return [self.choose(np.flatnonzero(owner == r), key[r], candidates, verts, rollout, outcome)
                for r in range(len(target))]

    # ------------------------------------------------------------------ candidate paths
    def candidate_paths(self, obstacles: Obstacles, target, agent_pos, tool_pos) -> list[list[np.ndarray]]:
        """Per row, agent paths, each its vertices (V, 3) after the agent's position (the last the target): the straight
        line and one waypoint around an obstacle, the one nearest to the line (least surface distance) and any other
        within ``block_distance`` of it, at ``radii`` from its centre plus its extent in that direction beyond the
        model's default sphere (``Gen3Model.obstacle_radius``); from the tool point too where the agent is decoupled."""
        out = []
        for r in range(len(target)):
            goal = target[r]
            starts = [agent_pos[r]]
            if np.linalg.norm(agent_pos[r] - tool_pos[r]) > 0.02:
                starts.append(tool_pos[r])
            paths = []
            for si, s0 in enumerate(starts):
                pre = [s0] if si > 0 else []
                paths.append(np.array(pre + [goal]))
                u = goal - s0
                u = u / max(np.linalg.norm(u), 1e-9)
                e1 = np.array([0.0, 0.0, 1.0]) - u[2] * u
                if np.linalg.norm(e1) < 1e-3:
                    e1 = np.array([0.0, 1.0, 0.0]) - u[1] * u
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(u, e1)
                for centre, shape, half in self.blocking(obstacles.take(r), s0, goal):
                    for k in range(self.directions):
                        angle = 2 * math.pi * k / self.directions
                        d = math.cos(angle) * e1 + math.sin(angle) * e2
                        grow = obstacle_extent(shape, half, d) - self.controller.kin.obstacle_radius  # 0: the sphere
                        for radius in self.radii:
                            paths.append(np.array(pre + [centre + (radius + grow) * d, goal]))
            out.append(paths)
        return out

    @staticmethod
    def same_way_paths(plan: Plan, agent_pos, tool_pos) -> list[np.ndarray]:
        """The paths that go around the obstacles the way ``plan`` went, from the agent's position (and, decoupled, from
        the tool point first): every suffix of its vertices (the waypoints not passed yet, then the target)."""
        pre = [[tool_pos]] if np.linalg.norm(agent_pos - tool_pos) > 0.02 else []
        suffixes = [plan.vertices[i:] for i in range(len(plan.vertices))]
        return [np.asarray(suffix) for suffix in suffixes] + [np.concatenate([p, suffix]) for p in pre
                                                               for suffix in suffixes]

    def blocking(self, obstacles: Obstacles, start, goal) -> list[tuple]:
        """(centre, shape, half extents) of a scene's obstacles (K) to go around from ``start`` to ``goal``: the
        nearest to the segment, then any other within ``block_distance`` of it (by surface distance)."""
        if len(obstacles.shape) == 1:
            return [(obstacles.centre[0], obstacles.shape[0], obstacles.half[0])]
        gap = segment_obstacle_distance(start, goal, *obstacles)
        order = np.argsort(gap, kind="stable")
        return [(obstacles.centre[j], obstacles.shape[j], obstacles.half[j])
                for n, j in enumerate(order) if n == 0 or gap[j] < self.block_distance]

    # ------------------------------------------------------------------ whole-body rollout
    def rollout(self, candidates: Candidates, arm: ArmState, num_rows: int) -> tuple[Rollout, Outcome]:
        """Every candidate rolled out from ``arm`` for at most ``horizon`` steps: the agent walks its path (a vertex is
        passed once within one step of it) turning by its mode, the controller model moves the arm, the clearances are
        checked each step (self-collision every other step)."""
        b = len(candidates.owner)
        owner = candidates.owner
        rollout = Rollout.start(self.horizon, arm)
        min_arm, min_other = np.full(b, np.inf), np.full(b, np.inf)
        jumped = np.zeros(b, dtype=bool)
        done_at, dead_at = np.full(b, -1), np.full(b, -1)
        best = np.full(num_rows, np.inf)  # each row's cheapest safe candidate so far
        live = np.arange(b)  # the candidates still rolled out; ``c``, ``arm`` and ``vi`` hold theirs
        c = candidates
        vi = np.zeros(b, dtype=np.int64)  # the vertex each walks to
        steps = 0
        for t in range(self.horizon):
            rows = np.arange(len(live))
            waypoint = c.vertices[rows, vi]
            off = waypoint - arm.agent_pos
            dist = np.sqrt((off * off).sum(1))
            reached = (dist < 1e-6) & (vi < c.num_vertices - 1)
            if reached.any():
                vi = vi + reached
                waypoint = c.vertices[rows, vi]
                off = waypoint - arm.agent_pos
                dist = np.sqrt((off * off).sum(1))
            move = off * (np.minimum(dist, POS_STEP) / np.maximum(dist, 1e-12))[:, None]
            advance = (dist <= POS_STEP) & (vi < c.num_vertices - 1)
            rot = rotation_action(c.mode, arm.agent_rot, arm.agent_pos, waypoint, c.target, c.tool_rot)
            arm, change = self.controller.step(arm, move, rot)
            jumped[live] |= change > self.jump
            vi = vi + advance
            arm_gap, agent_gap, self_gap, workspace = self.controller.kin.clearances(
                arm.kinematics, arm.agent_pos, c.obstacles, self_check=t % 2 == 1)
            other = np.minimum(np.minimum(agent_gap, self_gap), workspace)
            min_arm[live] = np.minimum(min_arm[live], arm_gap)
            min_other[live] = np.minimum(min_other[live], other)
            rollout.record(t, live, move, rot, arm)
            steps = t + 1
            dead = (arm_gap <= 0) | (other <= 0)
            dead_at[live[dead]] = t + 1
            gd = arm.tool_pos - c.target
            success = ~dead & ((gd * gd).sum(1) <= self.success_distance**2)
            done_at[live[success]] = t + 1
            keep = ~(dead | success)
            sl = live[success]
            safe = sl[self.is_safe(min_arm[sl], min_other[sl], jumped[sl])]
            if len(safe):
                np.minimum.at(best, owner[safe], self.cost(done_at[safe], min_arm[safe]))
            keep &= (t + 1) < best[c.owner]  # rows whose best cannot be beaten any more
            if not keep.all():
                if not keep.any():
                    break
                live, arm, c, vi = live[keep], arm.take(keep), c.take(keep), vi[keep]
        return rollout, Outcome(min_arm, min_other, jumped, done_at, dead_at, steps)

    def is_safe(self, min_arm, min_other, jumped):
        """Clearances above the margins and no joint jump."""
        return (min_arm > self.obstacle_margin) & (min_other > self.margin) & ~jumped

    def cost(self, done_at, min_arm):
        """Steps plus ``soft_weight`` times the arm's clearance under ``soft_clearance``."""
        return done_at + self.soft_weight * np.maximum(0.0, self.soft_clearance - min_arm)

    # ------------------------------------------------------------------ choice
    def choose(self, cand: np.ndarray, key, candidates: Candidates, verts, rollout: Rollout, outcome: Outcome) -> Plan:
        """The plan of one row from its candidates ``cand``: the cheapest safe one that reaches the target; without one,
        the first few steps of the one keeping the most clearance (then progress)."""
        o = outcome
        cost = np.full(len(cand), np.inf)
        ok = (o.done_at[cand] > 0) & self.is_safe(o.min_arm[cand], o.min_other[cand], o.jumped[cand])
        cost[ok] = self.cost(o.done_at[cand], o.min_arm[cand])[ok]
        if np.isfinite(cost).any():
            best = int(np.argmin(cost))
            n_steps = int(o.done_at[cand[best]])
        else:
            safety = np.minimum(o.min_arm[cand] - self.obstacle_margin, o.min_other[cand] - self.margin)
            safety = np.minimum(safety, 0.0) - 0.05 * o.jumped[cand]
            end = np.where(o.done_at[cand] > 0, o.done_at[cand], np.where(o.dead_at[cand] > 0, o.dead_at[cand], o.steps))
            progress = -np.linalg.norm(rollout.tool_pos[end, cand] - candidates.target[cand], axis=1)
            score = 10 * safety + 0.1 * progress + 0.01 * (o.done_at[cand] > 0)
            best = int(np.argmax(score))
            dead_at = int(o.dead_at[cand[best]])
            n_steps = max(1, min(8, dead_at - 1 if dead_at > 0 else int(end[best])))
        j = cand[best]
        return Plan(
            key=key.copy(), agent_pos=rollout.agent_pos[: n_steps + 1, j].copy(),
            agent_rot=rollout.agent_rot[: n_steps + 1, j].copy(), action=rollout.action[:n_steps, j].copy(),
            tool_pos=rollout.tool_pos[: n_steps + 1, j].copy(), link_pos=rollout.link_pos[: n_steps + 1, j].copy(),
            mode=int(candidates.mode[j]), vertices=verts[j], cost=float(cost[best]), min_arm=float(o.min_arm[j]),
            min_other=float(o.min_other[j]), done_at=int(o.done_at[j]), jumped=bool(o.jumped[j]),
        )
