"""``ExpertPolicy``: the expert as a policy (steps 1 and 5 of the method, see the package docstring). It reconstructs
the arm's state from the scalar observation, keeps one ``Plan`` per environment row, follows it while the observation
matches it (or, labelling a learner's states, steers back onto it), and has the planner replan the rows that left it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from ms_visavoid.geometry import quat_to_matrix, rotation_log
from ms_visavoid.policies.expert.controller import TRACKING, ControllerModel
from ms_visavoid.policies.expert.planner import Plan, Planner
from ms_visavoid.robot.constants import POS_STEP, ROT_STEP
from ms_visavoid.robot.kinematics import Gen3Model
from ms_visavoid.spec.label import LabelLayout
from ms_visavoid.spec.state import AgentState
from ms_visavoid.spec.variants import TaskConfig


class ExpertPolicy:
    """Privileged whole-arm expert on the scalar observation (see the package docstring for the method).

    ``policy(obs) -> (N, 6)`` float32 actions in [-1, 1], ordered (dx, dy, dz, droll, dpitch, dyaw);
    ``obs`` is the (N, D + 23) scalar observation, or a dict with it under ``"state"``: (N, 26) for the dissertation's
    task; ``layout`` (a ``spec.LabelLayout`` or a task id) says how its obstacle label is laid out, None: the registered
    task of that width (50 values: the clutter variant). ``obstacle_radius`` is the obstacles' size where the label has
    none; ``block_distance`` (m) adds detour candidates around a further obstacle that near the straight line.
    ``max_decoupling`` is the task's; ``alpha`` the joints' tracking per step (None: ``TRACKING``); ``jump`` (rad, > 0)
    the IK joint change that counts as a branch switch; ``tool_tolerance`` / ``link_tolerance`` (m) how far the observed
    tool point and link origins may be from the plan's; ``track_tolerance`` (m) and ``track_angle`` (rad), where
    given, how far an agent may be off the plan and still be steered back instead of replanned. With ``same_way``, a
    row of the same scene that left its plan is first replanned along the way around its plan took (its waypoints not
    passed yet: ``Planner.same_way_paths``, a few candidates instead of every direction and radius), and only where none
    of those is safe and reaches the target, from scratch: labels that keep one way around per scene unless it becomes
    unsafe, at a fraction of a full replan's cost.
    """

    def __init__(self, model: str = "scalar", radii=(0.2, 0.27, 0.35), directions: int = 8,
                 obstacle_margin: float = 0.02, margin: float = 0.01, soft_clearance: float = 0.05,
                 soft_weight: float = 300.0, success_distance: float = 0.085, horizon: int = 180,
                 max_decoupling: float = TaskConfig.max_decoupling, obstacle_radius: float = TaskConfig.obstacle_radius,
                 jump: float = 0.35, tool_tolerance: float = 0.02, link_tolerance: float = 0.03, alpha=None,
                 modes=(0, 1, 2, 3), track_tolerance: float | None = None, track_angle: float = 0.35,
                 block_distance: float = 0.15, layout: LabelLayout | str | None = None, same_way: bool = False):
        if model != "scalar":
            raise ValueError(f"ExpertPolicy reads the obstacle position: model must be 'scalar', got {model!r}")
        self.model = model
        self.kin = Gen3Model(obstacle_radius=obstacle_radius)
        tracking = np.asarray(TRACKING if alpha is None else alpha, dtype=np.float64)
        self.planner = Planner(
            ControllerModel(self.kin, max_decoupling, tracking), radii=tuple(radii), directions=int(directions),
            obstacle_margin=obstacle_margin, margin=margin, soft_clearance=soft_clearance, soft_weight=soft_weight,
            success_distance=success_distance, horizon=int(horizon), jump=jump, modes=tuple(modes),
            block_distance=block_distance,
        )
        self.tool_tolerance, self.link_tolerance = tool_tolerance, link_tolerance
        self.track_tolerance, self.track_cos = track_tolerance, math.cos(track_angle)
        self.layout = LabelLayout.of(layout) if isinstance(layout, str) else layout
        self.same_way = same_way
        self.plans: dict[int, Plan] = {}
        """The cached plan of each environment row."""
        self.stats = dict(calls=0, rows=0, replans=0, plan_rows=0, tracked_rows=0, same_way_rows=0)

    @torch.no_grad()
    def __call__(self, obs) -> torch.Tensor:
        state = obs["state"] if isinstance(obs, dict) else obs
        device = state.device if isinstance(state, torch.Tensor) else None
        s = state.detach().cpu().double().numpy() if isinstance(state, torch.Tensor) else np.asarray(state, np.float64)
        s = np.atleast_2d(s)
        layout = LabelLayout.resolve(s.shape[-1], self.layout, "ExpertPolicy")
        n = len(s)
        self.stats["calls"] += 1
        self.stats["rows"] += n
        if not layout.sized:  # every obstacle of the expert's obstacle_radius
            layout = dataclasses.replace(layout, radius=self.kin.obstacle_radius)
        label, _ = layout.split(s)
        obstacles = layout.parse(label)
        agent = AgentState.of(s)
        key = np.concatenate([label, agent.target_pos], axis=1)  # a plan's scene: the label and the target
        # 1. State reconstruction: joint 3 from the tool orientation, then every link by forward kinematics.
        q = self.kin.full_q(agent.joints * math.pi, agent.tcp_quat)
        kinematics = self.kin.fk(q)
        links = kinematics[1]
        agent_rot = quat_to_matrix(agent.agent_quat)
        actions = np.zeros((n, 6))
        replan = []
        index = np.zeros(n, dtype=np.int64)
        tracked = {}
        for i in range(n):
            k = self._match(i, key[i], agent.agent_pos[i], links[i], agent.tcp_pos[i], agent_rot[i])
            if k is not None:
                index[i] = k
            elif (action := self._track(i, key[i], agent.agent_pos[i], agent_rot[i])) is not None:
                tracked[i] = action
            else:
                replan.append(i)
        self.stats["tracked_rows"] += len(tracked)
        if replan and self.same_way:
            same = [i for i in replan if i in self.plans and self.plans[i].is_for(key[i])]
            if same:
                paths = [Planner.same_way_paths(self.plans[i], agent.agent_pos[i], agent.tcp_pos[i]) for i in same]
                found = self._plan(same, key, obstacles, agent, q, kinematics, paths)
                self.stats["same_way_rows"] += len(found)
                replan = [i for i in replan if i not in found]
        if replan:
            self._plan(replan, key, obstacles, agent, q, kinematics)
        for i in range(n):
            if i in tracked:
                actions[i] = tracked[i]
                continue
            plan = self.plans[i]
            plan.k = k = int(index[i])
            actions[i, :3] = np.clip((plan.agent_pos[k + 1] - agent.agent_pos[i]) / POS_STEP, -1, 1)
            actions[i, 3:] = plan.action[k, 3:]
        out = torch.as_tensor(actions, dtype=torch.float32)
        return out.to(device) if device is not None else out

    def reset(self):
        """Forget every cached plan."""
        self.plans.clear()

    def _plan(self, replan: list[int], key, obstacles, agent: AgentState, q, kinematics, paths=None) -> set[int]:
        """Plan the rows ``replan`` (with ``paths``: only those candidates, and keep only the plans that are safe and
        reach the target); cache and return the rows that got a plan (their plan index reset to 0)."""
        rows = np.array(replan)
        self.stats["replans"] += 1
        self.stats["plan_rows"] += len(rows)
        plans = self.planner.plan(key[rows], obstacles.take(rows), agent.target_pos[rows], agent.agent_pos[rows],
                                  agent.agent_quat[rows], q[rows], agent.tcp_pos[rows], agent.tcp_quat[rows],
                                  tuple(x[rows] for x in kinematics), paths=paths)
        got = {i: plan for i, plan in zip(replan, plans, strict=True)
               if paths is None or (math.isfinite(plan.cost) and plan.done_at > 0)}
        self.plans.update(got)
        return set(got)

    # ------------------------------------------------------------------ following a plan
    def _match(self, i: int, key: np.ndarray, agent_pos: np.ndarray, links: np.ndarray, tool_pos: np.ndarray,
               agent_rot: np.ndarray) -> int | None:
        """Index of the cached plan's step this observation (its scene ``key``: label and target) is at, or None
        (replan): the step after the last matched one, that one, or one of the three nearest within 3 mm."""
        plan = self.plans.get(i)
        if plan is None or not plan.is_for(key):
            return None
        for k in (plan.k + 1, plan.k):
            if k < plan.valid and self._close(plan, k, agent_pos, links, tool_pos, agent_rot):
                return k
        d = np.linalg.norm(plan.agent_pos[: plan.valid] - agent_pos, axis=1)
        for k in np.argsort(d)[:3]:
            if d[k] < 3e-3 and self._close(plan, int(k), agent_pos, links, tool_pos, agent_rot):
                return int(k)
        return None

    def _close(self, plan: Plan, k: int, agent_pos, links, tool_pos, agent_rot) -> bool:
        """Whether the observation is at the plan's step ``k``: the agent within 3 mm and at its orientation, the tool
        point within ``tool_tolerance``, every link origin within ``link_tolerance``."""
        return not (np.linalg.norm(plan.agent_pos[k] - agent_pos) > 3e-3
                    or np.trace(plan.agent_rot[k].T @ agent_rot) < 2.999
                    or np.linalg.norm(plan.tool_pos[k] - tool_pos) > self.tool_tolerance
                    or np.linalg.norm(plan.link_pos[k] - links, axis=1).max() > self.link_tolerance)

    def _track(self, i: int, key: np.ndarray, agent_pos: np.ndarray, agent_rot: np.ndarray) -> np.ndarray | None:
        """With ``track_tolerance`` (labelling a learner's states, DAgger): the action back onto the cached plan for an
        agent that left it by at most ``track_tolerance`` (m) and ``track_angle`` (rad), instead of a replan: the
        step from the observed agent pose to the plan's pose after the nearest one. None: replan."""
        plan = self.plans.get(i)
        if self.track_tolerance is None or plan is None or not plan.is_for(key):
            return None
        d = np.linalg.norm(plan.agent_pos[: plan.valid] - agent_pos, axis=1)
        k = int(np.argmin(d))
        if d[k] > self.track_tolerance or (np.trace(plan.agent_rot[k].T @ agent_rot) - 1) / 2 < self.track_cos:
            return None
        plan.k = k
        action = np.empty(6)
        action[:3] = np.clip((plan.agent_pos[k + 1] - agent_pos) / POS_STEP, -1, 1)
        action[3:] = np.clip(rotation_log(plan.agent_rot[k + 1] @ agent_rot.T) / ROT_STEP, -1, 1)
        return action
