"""A privileged closed-loop expert for Gen3ReachAvoid-v1 and its variants (scalar observation), planning with the
whole arm.

``ExpertPolicy(model="scalar")`` reads only the scalar observation (the obstacle label, then target, agent pose,
joints 1, 2, 4, 5, 6, 7 over pi, tool pose: 26 values for the dissertation's one sphere, 50 for the clutter variant's
three obstacles with their sizes and shapes; ``spec.LabelLayout`` parses the label) and the robot's kinematic model
(the URDF's joint chain and the task's capsule envelope, ``ms_visavoid.geometry.read_capsules``). It never touches
the simulator: its action is computed from the observation (plus a cached plan for the same scene), so it can act, or
label a learner's states, from any state.

Method
------
1. *State reconstruction.* Joint 3 (the IK's free parameter) is not in the observation; it is recovered
   in closed form from the tool orientation: R_tool = A(q1, q2) Rz(q3) B(q4..q7), so
   Rz(q3) = A^T R_tool B^T. Forward kinematics of the full configuration then gives every link capsule.
2. *Candidate agent paths.* From the agent's position (and, when the agent is decoupled from the tool,
   also from the tool point: first bring the agent back) to the target: the straight line, and
   polylines through one waypoint at the obstacle centre + r * d, for 8 directions d perpendicular to
   the line and radii r in ``radii`` (with several obstacles: around the one nearest to the line and any
   other within ``block_distance`` of it; r grows by the obstacle's extent along d beyond the 7.5 cm
   sphere). Each path is combined with orientation modes: hold the agent's orientation, turn the tool
   axis towards the motion (the current waypoint), towards the target, or away from the robot's
   shoulder (the reach-friendly pose for far, high targets).
3. *Whole-body rollout.* Every candidate is rolled out step by step with a model of the task's
   controller: 1 cm / 2 degree agent steps (XYZ Euler rotation as the controller), the agent clamped to
   the workspace box and to 0.3 m from the tool point; the joint target is one damped least-squares IK
   step from the current configuration (the minimum-norm joint motion the controller's CLIK converges to
   for small moves), a success only within the joint limits and with the wrist centre within reach of
   the shoulder (else the target is held and the agent decouples, as in the task); and the joints follow
   their target as first-order lags (``TRACKING``: the PD drives cover ~40% of the way per control step,
   which is why the real tool trails the agent by ~1.5 cm and why the model must include it). At each
   step the rollout evaluates the task's capsule collision model (every link and the agent against every
   obstacle, spheres by the point-segment distance, boxes and capsules by ``collision.segment_obstacle_distance``,
   the exact shape distance; link pairs three apart for self-collision on every other step, floor and walls) and
   flags joint jumps (a branch switch of the IK, whose swing the model cannot predict).
4. *Choice.* A candidate is safe when its clearances stay above margins (``obstacle_margin`` for the
   arm against the obstacle, ``margin`` for the rest) and no joint jump occurs; among safe candidates
   that reach the target (tool within ``success_distance``) the cheapest wins: steps plus a penalty for
   clearance under ``soft_clearance``. Without one, the candidate with the most clearance / progress
   is taken and a replan is forced a few steps later.
5. *Closed-loop tracking.* The chosen rollout is cached per environment row, keyed on (obstacle
   label, target): every obstacle. At every call the observed agent pose, tool point and link origins are matched against
   the rollout; the action is the step from the observed agent pose to the rollout's next agent pose.
   When the state departs from the rollout (the arm branches or lags otherwise than modelled, the agent is
   decoupled unexpectedly, another scene, or the plan ran out) the row is replanned from the
   observation. The whole computation is deterministic (no randomness; numpy float64).

All rows needing a plan in one call are planned in one batched rollout (rows x candidates).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from ms_visavoid.geometry import euler_xyz_matrix, obstacle_extent, quat_to_matrix, rotation_log, segment_obstacle_distance
from ms_visavoid.robot.constants import ARM_DAMPING, ARM_STIFFNESS, CONTROL_DT, POS_STEP, ROT_STEP, SHOULDER
from ms_visavoid.robot.kinematics import Gen3Model
from ms_visavoid.spec.label import LabelLayout, Obstacles

TRACKING = 1.0 - np.exp(-CONTROL_DT * np.array(ARM_STIFFNESS) / np.array(ARM_DAMPING))
"""Fraction of the way to its joint target a joint covers in one control step (0.05 s): the PD drives
(gravity compensated) behave as first-order lags of time constant damping / stiffness (fitted: 0.39 for
joints 1-4, 0.45-0.46 for joints 5-7)."""


# ------------------------------------------------------------------------------------------ the expert
class ExpertPolicy:
    """Privileged whole-arm expert on the scalar observation (see the module docstring for the method).

    ``policy(obs) -> (N, 6)`` float32 actions in [-1, 1], ordered (dx, dy, dz, droll, dpitch, dyaw);
    ``obs`` is the (N, D + 23) scalar observation, or a dict with it under ``"state"``: (N, 26) for the dissertation's
    task; ``layout`` (a ``spec.LabelLayout`` or a task id) says how its obstacle label is laid out, None: the registered
    task of that width (50 values: the clutter variant). ``obstacle_radius`` is the obstacles' size where the label has
    none; ``block_distance`` (m) adds detour candidates around a further obstacle that near the straight line.
    """

    def __init__(self, model: str = "scalar", radii=(0.2, 0.27, 0.35), directions: int = 8,
                 obstacle_margin: float = 0.02, margin: float = 0.01, soft_clearance: float = 0.05,
                 soft_weight: float = 300.0, success_distance: float = 0.085, horizon: int = 180,
                 max_decoupling: float = 0.3, obstacle_radius: float = 0.075, jump: float = 0.35,
                 tool_tolerance: float = 0.02, link_tolerance: float = 0.03, alpha=None, modes=(0, 1, 2, 3),
                 track_tolerance: float | None = None, track_angle: float = 0.35, block_distance: float = 0.15,
                 layout: LabelLayout | str | None = None):
        if model != "scalar":
            raise ValueError(f"ExpertPolicy reads the obstacle position: model must be 'scalar', got {model!r}")
        self.model = model
        self.kin = Gen3Model(obstacle_radius=obstacle_radius)
        self.radii = tuple(radii)
        self.directions = int(directions)
        self.obstacle_margin, self.margin = obstacle_margin, margin
        self.soft_clearance, self.soft_weight = soft_clearance, soft_weight
        self.success_distance = success_distance
        self.horizon = int(horizon)
        self.max_decoupling = max_decoupling
        self.jump = jump
        self.tool_tolerance, self.link_tolerance = tool_tolerance, link_tolerance
        self.modes = tuple(modes)
        self.track_tolerance, self.track_cos = track_tolerance, math.cos(track_angle)
        self.block_distance = block_distance
        self.layout = LabelLayout.of(layout) if isinstance(layout, str) else layout
        self.alpha = np.asarray(TRACKING if alpha is None else alpha, dtype=np.float64)
        self.plans: dict[int, dict] = {}
        self.stats = dict(calls=0, rows=0, replans=0, plan_rows=0, tracked_rows=0)
        self.debug: list | None = None

    # ------------------------------------------------------------------ public
    @torch.no_grad()
    def __call__(self, obs) -> torch.Tensor:
        state = obs["state"] if isinstance(obs, dict) else obs
        device = state.device if isinstance(state, torch.Tensor) else None
        s = state.detach().cpu().double().numpy() if isinstance(state, torch.Tensor) else np.asarray(state, np.float64)
        s = np.atleast_2d(s)
        layout = LabelLayout.resolve(s.shape[-1], self.layout, "ExpertPolicy")
        n, d = len(s), layout.dim
        self.stats["calls"] += 1
        self.stats["rows"] += n
        if not layout.sized:  # every obstacle of the expert's obstacle_radius
            layout = dataclasses.replace(layout, radius=self.kin.obstacle_radius)
        obstacles = layout.parse(s[:, :d])
        key = s[:, : d + 3]  # a plan's scene: the label and the target
        st = s[:, d:]  # the 23 values
        target = st[:, 0:3]
        agent_p, agent_q = st[:, 3:6], st[:, 6:10]
        q = self.kin.full_q(st[:, 10:16] * math.pi, st[:, 19:23])
        kstate = self.kin.fk(q)
        links = kstate[1]
        tool_p = st[:, 16:19]
        agent_r = quat_to_matrix(agent_q)
        actions = np.zeros((n, 6))
        replan = []
        index = np.zeros(n, dtype=np.int64)
        tracked = {}
        for i in range(n):
            k = self._match(i, key[i], agent_p[i], links[i], tool_p[i], agent_r[i])
            if k is not None:
                index[i] = k
            elif (action := self._track(i, key[i], agent_p[i], agent_r[i])) is not None:
                tracked[i] = action
            else:
                replan.append(i)
        self.stats["tracked_rows"] += len(tracked)
        if replan:
            rows = np.array(replan)
            self.stats["replans"] += 1
            self.stats["plan_rows"] += len(rows)
            self._plan(rows, key[rows], obstacles.take(rows), target[rows], agent_p[rows], agent_q[rows], q[rows],
                       tool_p[rows], st[rows, 19:23], tuple(x[rows] for x in kstate))
            index[rows] = 0
        for i in range(n):
            if i in tracked:
                actions[i] = tracked[i]
                continue
            plan = self.plans[i]
            k = int(index[i])
            plan["k"] = k
            actions[i, :3] = np.clip((plan["P"][k + 1] - agent_p[i]) / POS_STEP, -1, 1)
            actions[i, 3:] = plan["U"][k, 3:]
        out = torch.as_tensor(actions, dtype=torch.float32)
        return out.to(device) if device is not None else out

    def reset(self):
        """Forget every cached plan."""
        self.plans.clear()

    # ------------------------------------------------------------------ plan tracking
    def _match(self, i: int, key: np.ndarray, agent_p: np.ndarray, links: np.ndarray, tool_p: np.ndarray,
               agent_r: np.ndarray) -> int | None:
        """Index of the cached plan's point this observation (its scene ``key``: label and target) is at, or None
        (replan)."""
        plan = self.plans.get(i)
        if plan is None:
            return None
        if plan["key"].shape != key.shape or np.abs(plan["key"] - key).max() > 1e-5:
            return None
        valid = plan["valid"]
        for k in (plan["k"] + 1, plan["k"]):
            if k < valid and self._close(plan, k, agent_p, links, tool_p, agent_r):
                return k
        d = np.linalg.norm(plan["P"][:valid] - agent_p, axis=1)
        for k in np.argsort(d)[:3]:
            if d[k] < 3e-3 and self._close(plan, int(k), agent_p, links, tool_p, agent_r):
                return int(k)
        return None

    def _track(self, i: int, key: np.ndarray, agent_p: np.ndarray, agent_r: np.ndarray) -> np.ndarray | None:
        """With ``track_tolerance`` (labelling a learner's states, DAgger): the action back onto the cached plan for an
        agent that left it by at most ``track_tolerance`` (m) and ``track_angle`` (rad), instead of a replan: the
        step from the observed agent pose to the plan's pose after the nearest one. None: replan."""
        plan = self.plans.get(i)
        if (self.track_tolerance is None or plan is None or plan["key"].shape != key.shape
                or np.abs(plan["key"] - key).max() > 1e-5):
            return None
        valid = plan["valid"]
        d = np.linalg.norm(plan["P"][:valid] - agent_p, axis=1)
        k = int(np.argmin(d))
        if d[k] > self.track_tolerance or (np.trace(plan["R"][k].T @ agent_r) - 1) / 2 < self.track_cos:
            return None
        plan["k"] = k
        action = np.empty(6)
        action[:3] = np.clip((plan["P"][k + 1] - agent_p) / POS_STEP, -1, 1)
        action[3:] = np.clip(rotation_log(plan["R"][k + 1] @ agent_r.T) / ROT_STEP, -1, 1)
        return action

    def _close(self, plan, k, agent_p, links, tool_p, agent_r) -> bool:
        why = None
        if np.linalg.norm(plan["P"][k] - agent_p) > 3e-3:
            why = "agent"
        elif np.trace(plan["R"][k].T @ agent_r) < 2.999:
            why = "quat"
        elif np.linalg.norm(plan["X"][k] - tool_p) > self.tool_tolerance:
            why = "tool"
        elif np.linalg.norm(plan["L"][k] - links, axis=1).max() > self.link_tolerance:
            why = "links"
        if why is not None and self.debug is not None:
            self.debug.append((k, len(plan["U"]), why, float(np.linalg.norm(plan["X"][k] - tool_p)),
                               float(np.linalg.norm(plan["L"][k] - links, axis=1).max())))
        return why is None

    # ------------------------------------------------------------------ planning
    def _candidates(self, obstacles: Obstacles, target, agent_p, tool_p):
        """Per row, a list of agent paths, each its vertices (V, 3) after the agent's position (the last the target):
        the straight line and one waypoint around an obstacle, the one nearest to the line (least surface distance)
        and any other within ``block_distance`` of it, at ``radii`` from its centre plus its extent in that direction
        beyond the dissertation's sphere (``obstacle_radius``)."""
        out = []
        for r in range(len(target)):
            g = target[r]
            starts = [agent_p[r]]
            if np.linalg.norm(agent_p[r] - tool_p[r]) > 0.02:
                starts.append(tool_p[r])
            paths = []
            for si, s0 in enumerate(starts):
                pre = [s0] if si > 0 else []
                paths.append(np.array(pre + [g]))
                u = g - s0
                u = u / max(np.linalg.norm(u), 1e-9)
                e1 = np.array([0.0, 0.0, 1.0]) - u[2] * u
                if np.linalg.norm(e1) < 1e-3:
                    e1 = np.array([0.0, 1.0, 0.0]) - u[1] * u
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(u, e1)
                for c, shape, half in self._blocking(obstacles.take(r), s0, g):
                    for k in range(self.directions):
                        ang = 2 * math.pi * k / self.directions
                        d = math.cos(ang) * e1 + math.sin(ang) * e2
                        grow = obstacle_extent(shape, half, d) - self.kin.obstacle_radius  # 0 for the sphere
                        for rad in self.radii:
                            paths.append(np.array(pre + [c + (rad + grow) * d, g]))
            out.append(paths)
        return out

    def _blocking(self, obstacles: Obstacles, start, goal) -> list[tuple]:
        """(centre, shape, half extents) of a scene's obstacles (K) to go around from ``start`` to ``goal``: the
        nearest to the segment, then any other within ``block_distance`` of it (by surface distance)."""
        if len(obstacles.shape) == 1:
            return [(obstacles.centre[0], obstacles.shape[0], obstacles.half[0])]
        gap = segment_obstacle_distance(start, goal, *obstacles)
        order = np.argsort(gap, kind="stable")
        return [(obstacles.centre[j], obstacles.shape[j], obstacles.half[j])
                for n, j in enumerate(order) if n == 0 or gap[j] < self.block_distance]

    def _plan(self, rows, key, obstacles: Obstacles, target, agent_p, agent_q, q, tool_p, tool_q, kstate):
        paths = self._candidates(obstacles, target, agent_p, tool_p)
        decoupled = np.linalg.norm(agent_p - tool_p, axis=1) > 0.02
        # Flatten (row, path, mode) into one batch.
        owner, verts, mode = [], [], []
        for r, row_paths in enumerate(paths):
            for path in row_paths:
                for m in self.modes + (4,) if decoupled[r] else self.modes:
                    owner.append(r)
                    verts.append(path)
                    mode.append(m)
        owner = np.array(owner)
        mode = np.array(mode)
        b = len(owner)
        vmax = max(len(v) for v in verts)
        vert = np.zeros((b, vmax, 3))
        nvert = np.zeros(b, dtype=np.int64)
        for j, v in enumerate(verts):
            vert[j, : len(v)] = v
            vert[j, len(v):] = v[-1]
            nvert[j] = len(v)
        obs_c, goal = obstacles.take(owner), target[owner]
        h = self.horizon
        P = np.zeros((h + 1, b, 3))
        RA = np.zeros((h + 1, b, 3, 3))
        U = np.zeros((h, b, 6))
        X = np.zeros((h + 1, b, 3))
        L = np.zeros((h + 1, b, 8, 3))
        min_arm = np.full(b, np.inf)
        min_other = np.full(b, np.inf)
        jumped = np.zeros(b, dtype=bool)
        done_at = np.full(b, -1)
        dead_at = np.full(b, -1)
        best = np.full(len(rows), np.inf)
        # The live candidates' state (compacted as candidates finish).
        live = np.arange(b)
        p = agent_p[owner].copy()
        ra = quat_to_matrix(agent_q[owner])
        tool_r = quat_to_matrix(tool_q[owner])
        qc = q[owner].copy()
        q_goal = qc.copy()  # the joint target the controller holds
        ks = tuple(x[owner] for x in kstate)
        vi = np.zeros(b, dtype=np.int64)
        P[0], RA[0], X[0], L[0] = p, ra, ks[3], ks[1]
        c_obs, c_goal, c_mode, c_vert, c_nvert, c_owner, c_tool_r = obs_c, goal, mode, vert, nvert, owner, tool_r
        low, high = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0])
        steps = 0
        for t in range(h):
            m = len(live)
            rng = np.arange(m)
            # ---- the action: translation towards the current vertex, rotation by mode
            cur = c_vert[rng, vi]
            off = cur - p
            dist = np.sqrt((off * off).sum(1))
            reached = (dist < 1e-6) & (vi < c_nvert - 1)
            if reached.any():
                vi = vi + reached
                cur = c_vert[rng, vi]
                off = cur - p
                dist = np.sqrt((off * off).sum(1))
            move = off * (np.minimum(dist, POS_STEP) / np.maximum(dist, 1e-12))[:, None]
            advance = (dist <= POS_STEP) & (vi < c_nvert - 1)
            rot = self._rotation(c_mode, ra, p, cur, c_goal, c_tool_r)
            # ---- the controller model
            ra = euler_xyz_matrix(rot * ROT_STEP) @ ra
            newp = np.minimum(np.maximum(p + move, low), high)
            offset = newp - ks[3]
            od = np.sqrt((offset * offset).sum(1))
            newp = ks[3] + offset * np.minimum(self.max_decoupling / np.maximum(od, 1e-9), 1.0)[:, None]
            q_new, ok = self.kin.ik_step(qc, ks, newp, ra)
            jumped[live] |= ok & (np.abs(q_new - qc).max(1) > self.jump)
            q_goal = np.where(ok[:, None], q_new, q_goal)
            qc = qc + self.alpha * (q_goal - qc)  # the joints' first-order response over one control step
            ks = self.kin.fk(qc)
            p = newp
            vi = vi + advance
            arm, agent, selfc, ws = self.kin.clearances(ks, p, c_obs, self_check=t % 2 == 1)
            other = np.minimum(np.minimum(agent, selfc), ws)
            min_arm[live] = np.minimum(min_arm[live], arm)
            min_other[live] = np.minimum(min_other[live], other)
            U[t, live, :3] = move / POS_STEP
            U[t, live, 3:] = rot
            P[t + 1, live], RA[t + 1, live], X[t + 1, live], L[t + 1, live] = p, ra, ks[3], ks[1]
            steps = t + 1
            dead = (arm <= 0) | (other <= 0)
            dead_at[live[dead]] = t + 1
            gd = ks[3] - c_goal
            success = ~dead & ((gd * gd).sum(1) <= self.success_distance**2)
            done_at[live[success]] = t + 1
            keep = ~(dead | success)
            sl = live[success]
            safe = sl[(min_arm[sl] > self.obstacle_margin) & (min_other[sl] > self.margin) & ~jumped[sl]]
            if len(safe):
                np.minimum.at(best, owner[safe], self._cost(done_at[safe], min_arm[safe]))
            keep &= (t + 1) < best[c_owner]  # rows whose best cannot be beaten any more
            if not keep.all():
                if not keep.any():
                    break
                live = live[keep]
                p, ra, qc, q_goal, vi = p[keep], ra[keep], qc[keep], q_goal[keep], vi[keep]
                ks = tuple(x[keep] for x in ks)
                c_obs, c_goal, c_mode = c_obs.take(keep), c_goal[keep], c_mode[keep]
                c_vert, c_nvert = c_vert[keep], c_nvert[keep]
                c_owner, c_tool_r = c_owner[keep], c_tool_r[keep]
        # ---- choose per row
        cost = np.full(b, np.inf)
        ok_safe = (done_at > 0) & (min_arm > self.obstacle_margin) & (min_other > self.margin) & ~jumped
        cost[ok_safe] = self._cost(done_at, min_arm)[ok_safe]
        for r, row in enumerate(rows):
            cand = np.flatnonzero(owner == r)
            c = cost[cand]
            if np.isfinite(c).any():
                j = cand[int(np.argmin(c))]
                n_steps = int(done_at[j])
            else:
                # No safe candidate: the one keeping the most clearance (then progress); replan soon.
                safety = np.minimum(min_arm[cand] - self.obstacle_margin, min_other[cand] - self.margin)
                safety = np.minimum(safety, 0.0) - 0.05 * jumped[cand]
                end = np.where(done_at[cand] > 0, done_at[cand], np.where(dead_at[cand] > 0, dead_at[cand], steps))
                progress = -np.linalg.norm(X[end, cand] - goal[cand], axis=1)
                score = 10 * safety + 0.1 * progress + 0.01 * (done_at[cand] > 0)
                best_i = int(np.argmax(score))
                j = cand[best_i]
                limit = int(dead_at[j]) - 1 if dead_at[j] > 0 else int(end[best_i])
                n_steps = max(1, min(8, limit))
            self.plans[int(row)] = dict(
                key=key[r].copy(),
                P=P[: n_steps + 1, j].copy(), R=RA[: n_steps + 1, j].copy(), U=U[:n_steps, j].copy(),
                X=X[: n_steps + 1, j].copy(), L=L[: n_steps + 1, j].copy(), k=0, valid=n_steps,
                info=dict(cost=float(cost[j]), mode=int(mode[j]), vertices=verts[j], min_arm=float(min_arm[j]),
                          min_other=float(min_other[j]), done_at=int(done_at[j]), jumped=bool(jumped[j])),
            )

    def _cost(self, done_at, min_arm):
        return done_at + self.soft_weight * np.maximum(0.0, self.soft_clearance - min_arm)

    @staticmethod
    def _rotation(mode, ra, p, cur, goal, tool_r):
        """Rotation action (B, 3) in [-1, 1]: 0 hold, 1 tool axis to the motion, 2 to the target, 3 radial
        (away from the shoulder), 4 back to the tool's observed orientation (for a decoupled agent)."""
        axis = ra[:, :, 2]
        want = np.where((mode == 1)[:, None], cur - p, np.where((mode == 2)[:, None], goal - p, p - SHOULDER))
        norm = np.sqrt((want * want).sum(1))
        want = want / np.maximum(norm, 1e-9)[:, None]
        cross = np.stack([axis[:, 1] * want[:, 2] - axis[:, 2] * want[:, 1],
                          axis[:, 2] * want[:, 0] - axis[:, 0] * want[:, 2],
                          axis[:, 0] * want[:, 1] - axis[:, 1] * want[:, 0]], 1)
        sin = np.sqrt((cross * cross).sum(1))
        angle = np.arctan2(sin, (axis * want).sum(1))
        scale = np.where((norm > 0.02) & (mode > 0), angle / np.maximum(sin, 1e-9), 0.0)
        rotvec = cross * scale[:, None]
        restore = mode == 4
        if restore.any():
            rotvec[restore] = rotation_log(tool_r[restore] @ np.swapaxes(ra[restore], 1, 2))
        return np.minimum(np.maximum(rotvec / ROT_STEP, -1.0), 1.0)
