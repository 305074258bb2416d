"""The Gen3's kinematic model in numpy, built from its URDF: forward kinematics, the tool point's Jacobian, the IK step
the controller's CLIK converges to for small moves, the capsule envelope and its clearances.

A kinematic state is a tuple ``(R, P, tool_R, tool_p)``: link rotations (B, 8, 3, 3) and origins (B, 8, 3) in
``ARM_LINKS`` order (base frame), and the tool frame's rotation (B, 3, 3) and point (B, 3). No simulator: the expert
plans with it, the task places its start capsules with it, and the tests check it against SAPIEN.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from transforms3d.euler import euler2mat

from ms_visavoid.geometry import (
    point_obstacle_distance,
    point_segment_distance,
    quat_to_matrix,
    segment_obstacle_distance,
    segment_segment_distance,
)
from ms_visavoid.robot.constants import (
    ARM_LINKS,
    KINEMATICS_URDF_PATH,
    REACH,
    SELF_COLLISION_PAIRS,
    URDF_PATH,
    WORKSPACE_HALF,
)
from ms_visavoid.spec.label import OBSTACLE_SHAPES, Obstacles
from ms_visavoid.spec.state import STATE_JOINTS
from ms_visavoid.spec.variants import TaskConfig


def read_capsules(urdf_path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Per link with a capsule collision: its segment ends ``(a, b)`` in the link frame and its radius."""
    capsules = {}
    for link in ET.parse(urdf_path).getroot().iter("link"):
        for collision in link.iter("collision"):
            capsule = collision.find("geometry/capsule")
            if capsule is None:
                continue
            origin = collision.find("origin")
            xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
            rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
            axis = euler2mat(*rpy, axes="sxyz")[:, 2]
            half = float(capsule.get("length")) / 2
            capsules[link.get("name")] = (xyz - axis * half, xyz + axis * half, float(capsule.get("radius")))
    return capsules



# ------------------------------------------------------------------------------------------ kinematics
def _origin(joint) -> np.ndarray:
    o = joint.find("origin")
    xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
    t = np.eye(4)
    t[:3, :3] = euler2mat(*rpy, axes="sxyz")
    t[:3, 3] = xyz
    return t


class Gen3Model:
    """Batched numpy forward kinematics, Jacobian, IK and capsule collision model of the Gen3 (URDF-read).

    A kinematic state is a tuple ``(R, P, tool_R, tool_p)``: link rotations (B, 8, 3, 3) and origins
    (B, 8, 3) in ARM_LINKS order (base frame), and the tool frame's rotation (B, 3, 3) and point (B, 3).
    """

    def __init__(self, kinematics_urdf=KINEMATICS_URDF_PATH, capsule_urdf=URDF_PATH,
                 obstacle_radius: float = TaskConfig.obstacle_radius):
        root = ET.parse(kinematics_urdf).getroot()
        joints = {j.get("name"): j for j in root.iter("joint")}
        names = [f"joint_{i}" for i in range(1, 8)]
        for n in names:
            axis = [float(v) for v in joints[n].find("axis").get("xyz").split()]
            assert np.allclose(axis, [0, 0, 1]), f"{n}: expected a z axis"
        origins = np.stack([_origin(joints[n]) for n in names])
        # origin @ Rz(q) = cos(q) * _oc + sin(q) * _os + _o0
        self._oc = np.zeros_like(origins)
        self._os = np.zeros_like(origins)
        self._o0 = origins.copy()
        self._oc[:, :, 0], self._oc[:, :, 1] = origins[:, :, 0], origins[:, :, 1]
        self._os[:, :, 0], self._os[:, :, 1] = origins[:, :, 1], -origins[:, :, 0]
        self._o0[:, :, :2] = 0.0
        self._tool = _origin(joints["end_effector"]) @ _origin(joints["tool_frame_joint"])
        self.lower = np.array([float(joints[n].find("limit").get("lower")) for n in names])
        self.upper = np.array([float(joints[n].find("limit").get("upper")) for n in names])
        caps = read_capsules(capsule_urdf)
        self.cap_a = np.stack([caps[n][0] for n in ARM_LINKS])
        self.cap_b = np.stack([caps[n][1] for n in ARM_LINKS])
        self.cap_ends = np.stack([self.cap_a, self.cap_b], axis=2)  # (8, 3, 2): both ends as columns
        self.radii = np.array([caps[n][2] for n in ARM_LINKS])
        self.obstacle_radius = float(obstacle_radius)
        self.pair_i = np.array([p[0] for p in SELF_COLLISION_PAIRS])
        self.pair_j = np.array([p[1] for p in SELF_COLLISION_PAIRS])
        self.pair_r = self.radii[self.pair_i] + self.radii[self.pair_j]
        rot, pos, tool_r, tool_p = self.fk(np.zeros((1, 7)))
        self.wrist_in_tool = tool_r[0].T @ (pos[0, 6] - tool_p[0])  # the wrist centre (J6) in the tool frame
        self.eye6 = np.eye(6)

    # forward kinematics ------------------------------------------------------------
    def fk(self, q: np.ndarray):
        """The kinematic state (R, P, tool_R, tool_p) of configurations q (B, 7)."""
        b = len(q)
        c, s = np.cos(q)[:, :, None, None], np.sin(q)[:, :, None, None]
        m = c * self._oc + s * self._os + self._o0  # (B, 7, 4, 4): origin_i @ Rz(q_i)
        t = np.empty((b, 8, 4, 4))
        t[:, 0] = np.eye(4)
        cur = m[:, 0]
        t[:, 1] = cur
        for i in range(1, 7):
            cur = cur @ m[:, i]
            t[:, i + 1] = cur
        tool = cur @ self._tool
        return t[:, :, :3, :3], t[:, :, :3, 3], tool[:, :3, :3], tool[:, :3, 3]

    def recover_q3(self, q6: np.ndarray, tool_quat: np.ndarray) -> np.ndarray:
        """Joint 3 from joints 1, 2, 4, 5, 6, 7 and the tool orientation (closed form)."""
        q = np.zeros((len(q6), 7))
        q[:, STATE_JOINTS] = q6
        rot, _, tool_r, _ = self.fk(q)  # with q3 = 0: half_arm_2's frame is A, the tool's is A B
        a_t = np.swapaxes(rot[:, 3], 1, 2)
        b_t = np.swapaxes(a_t @ tool_r, 1, 2)
        m = a_t @ quat_to_matrix(tool_quat) @ b_t
        return np.arctan2(m[:, 1, 0], m[:, 0, 0])

    def full_q(self, q6: np.ndarray, tool_quat: np.ndarray) -> np.ndarray:
        q = np.zeros((len(q6), 7))
        q[:, STATE_JOINTS] = q6
        q[:, 2] = self.recover_q3(q6, tool_quat)
        return q

    def capsules(self, state) -> tuple[np.ndarray, np.ndarray]:
        """World capsule ends (B, 8, 3) each."""
        ends = state[0] @ self.cap_ends + state[1][..., None]
        return ends[..., 0], ends[..., 1]

    @staticmethod
    def jacobian(state) -> np.ndarray:
        """Geometric Jacobian (B, 6, 7) of the tool point: linear rows, then angular (world frame)."""
        z = state[0][:, 1:, :, 2]
        d = state[3][:, None] - state[1][:, 1:]
        j = np.empty((len(z), 6, 7))
        j[:, 0] = z[..., 1] * d[..., 2] - z[..., 2] * d[..., 1]
        j[:, 1] = z[..., 2] * d[..., 0] - z[..., 0] * d[..., 2]
        j[:, 2] = z[..., 0] * d[..., 1] - z[..., 1] * d[..., 0]
        j[:, 3:] = np.swapaxes(z, 1, 2)
        return j

    # inverse kinematics -------------------------------------------------------------
    @staticmethod
    def pose_error(state, p: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(B, 6): position error and sin(angle) * axis of the rotation error (world frame)."""
        m = r @ np.swapaxes(state[2], 1, 2)
        err = np.empty((len(p), 6))
        err[:, :3] = p - state[3]
        err[:, 3] = 0.5 * (m[:, 2, 1] - m[:, 1, 2])
        err[:, 4] = 0.5 * (m[:, 0, 2] - m[:, 2, 0])
        err[:, 5] = 0.5 * (m[:, 1, 0] - m[:, 0, 1])
        return err

    def ik_step(self, q, state, p, r, damping: float = 1e-5, max_step: float = 0.6):
        """The controller's IK, modelled: one damped least-squares step from ``q`` (kinematic state
        ``state``) to tool pose (p, R), the minimum-norm joint motion the controller's CLIK converges to
        for small moves. Success needs the joint limits and the wrist centre within the arm's reach
        (the shoulder to wrist distance strictly inside ``REACH``: elbow at its limit / stretched).
        Returns (q_target, success)."""
        err = self.pose_error(state, p, r)
        j = self.jacobian(state)
        jt = np.swapaxes(j, 1, 2)
        dq = (jt @ np.linalg.solve(j @ jt + damping * self.eye6, err[..., None]))[..., 0]
        big = np.abs(dq).max(1)
        q_new = q + dq * np.minimum(1.0, max_step / np.maximum(big, 1e-12))[:, None]
        w = p + (r @ self.wrist_in_tool) - state[1][:, 2]
        reach = np.sqrt((w * w).sum(1))
        ok = (q_new >= self.lower).all(1) & (q_new <= self.upper).all(1) & (reach < REACH[1]) & (reach > REACH[0])
        return q_new, ok & (big < max_step)

    # collision model ----------------------------------------------------------------
    def clearances(self, state, agent_pos, obstacle, self_check: bool = True):
        """Per row: arm-obstacle, agent-obstacle, self, workspace clearances (m; <= 0 is a collision).

        ``obstacle``: ``Obstacles`` (B, K), every one checked (spheres with the point-segment distance, other shapes
        with ``geometry.segment_obstacle_distance``), or centres (B, 3) of spheres of ``obstacle_radius``.
        ``self_check=False`` skips the (costlier) self-collision term (returned as +inf).

        The same capsule model as the task's ``task.checks.collisions`` and the same distance functions
        (``ms_visavoid.geometry``), but as float64 margins for planning (the expert scores them against its margins and
        keeps their least over a rollout) where the task decides booleans on its float32 batch, numpy or torch: one
        function for both would change the rounding of one of them, and with it the reference rollouts or the expert's
        plans."""
        ends = self.capsules(state)
        a = np.moveaxis(ends[0], 2, 0)  # (3, B, 8): coordinates first, elementwise arithmetic below
        b = np.moveaxis(ends[1], 2, 0)
        if not isinstance(obstacle, Obstacles):
            obstacle = Obstacles(obstacle[:, None], np.zeros((len(obstacle), 1), dtype=np.int64),
                                 np.full((len(obstacle), 1, 3), self.obstacle_radius))
        if (obstacle.shape == OBSTACLE_SHAPES.index("sphere")).all():
            o = np.moveaxis(obstacle.centre, 2, 0)[..., None]  # (3, B, K, 1)
            radius = obstacle.half[..., 0]  # (B, K)
            gap = point_segment_distance(o, a[:, :, None], b[:, :, None], coordinates="first")  # (B, K, 8)
            arm = (gap - (self.radii + radius[..., None])).min(2).min(1)
            da = agent_pos[:, None] - obstacle.centre
            agent = (np.sqrt((da * da).sum(2)) - radius).min(1)
        else:  # exact for every shape
            gap = segment_obstacle_distance(ends[0][:, None], ends[1][:, None], obstacle.centre[:, :, None],
                                            obstacle.shape[:, :, None], obstacle.half[:, :, None])  # (B, K, 8)
            arm = (gap - self.radii).min(2).min(1)
            agent = point_obstacle_distance(agent_pos[:, None], *obstacle).min(1)
        if self_check:
            i, j = self.pair_i, self.pair_j
            gap = segment_segment_distance(a[:, :, i], b[:, :, i], a[:, :, j], b[:, :, j], coordinates="first")
            selfc = (gap - self.pair_r).min(1)
        else:
            selfc = np.full(len(agent), np.inf)
        floor = np.minimum(a[2, :, 1:] - self.radii[1:], b[2, :, 1:] - self.radii[1:]).min(1)
        ext = np.maximum(np.maximum(np.abs(a[0, :, 1:]), np.abs(a[1, :, 1:])),
                         np.maximum(np.abs(b[0, :, 1:]), np.abs(b[1, :, 1:])))
        wall = WORKSPACE_HALF - (ext + self.radii[1:]).max(1)
        return arm, agent, selfc, np.minimum(floor, wall)
