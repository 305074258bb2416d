"""The expert's model of the task's controller (``robot.agent.AgentPoseController``) and of the arm's drives, for many
candidates at once in numpy float64, and the record of a rollout made with it.

One control step: the agent moves by the action (``POS_STEP`` / ``ROT_STEP`` per unit, the rotation as XYZ Euler angles
in the base frame, as the controller), is clamped to the agent box and to ``max_decoupling`` from the tool point; the
joint target becomes one damped least-squares IK step towards the agent (``Gen3Model.ik_step``), or stays where the IK
fails (the agent decouples); the joints then cover ``TRACKING`` of the way to their target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ms_visavoid.geometry import euler_xyz_matrix
from ms_visavoid.robot.constants import AGENT_HIGH, AGENT_LOW, ARM_DAMPING, ARM_STIFFNESS, CONTROL_DT, POS_STEP, ROT_STEP
from ms_visavoid.robot.kinematics import Gen3Model

TRACKING = 1.0 - np.exp(-CONTROL_DT * np.array(ARM_STIFFNESS) / np.array(ARM_DAMPING))
"""Fraction of the way to its joint target a joint covers in one control step (0.05 s): the PD drives
(gravity compensated) behave as first-order lags of time constant damping / stiffness (fitted: 0.39 for
joints 1-4, 0.45-0.46 for joints 5-7)."""


@dataclass
class ArmState:
    """The modelled state of B candidates: the agent, the joints, the controller's joint target and the kinematic state
    (``Gen3Model.fk``) of the joints."""

    agent_pos: np.ndarray
    """(B, 3) the agent's position (m, base frame)."""
    agent_rot: np.ndarray
    """(B, 3, 3) the agent's orientation."""
    q: np.ndarray
    """(B, 7) joint positions."""
    q_target: np.ndarray
    """(B, 7) the joint target the controller holds."""
    kinematics: tuple
    """``Gen3Model.fk(q)``: link rotations and origins, tool rotation and point."""

    @property
    def tool_pos(self) -> np.ndarray:
        """(B, 3) the tool point."""
        return self.kinematics[3]

    @property
    def link_pos(self) -> np.ndarray:
        """(B, 8, 3) the link origins."""
        return self.kinematics[1]

    def take(self, index) -> ArmState:
        """The candidates ``index``."""
        return ArmState(self.agent_pos[index], self.agent_rot[index], self.q[index], self.q_target[index],
                        tuple(x[index] for x in self.kinematics))


@dataclass
class ControllerModel:
    """The task's controller and the arm's drives, modelled with the kinematic model ``kin``."""

    kin: Gen3Model
    max_decoupling: float
    """Largest distance (m) of the agent from the tool point (the task's ``max_decoupling``)."""
    tracking: np.ndarray
    """(7,) fraction of the way to the joint target covered per control step (``TRACKING``)."""

    def step(self, arm: ArmState, move: np.ndarray, rot: np.ndarray) -> tuple[ArmState, np.ndarray]:
        """``arm`` after one control step with translation ``move`` (B, 3; m) and rotation action ``rot`` (B, 3; in
        [-1, 1]), and the largest joint change (B,) of the IK step where the IK accepted it (0 where it failed)."""
        agent_rot = euler_xyz_matrix(rot * ROT_STEP) @ arm.agent_rot
        agent_pos = np.minimum(np.maximum(arm.agent_pos + move, np.array(AGENT_LOW)), np.array(AGENT_HIGH))
        offset = agent_pos - arm.tool_pos
        distance = np.sqrt((offset * offset).sum(1))
        agent_pos = arm.tool_pos + offset * np.minimum(self.max_decoupling / np.maximum(distance, 1e-9), 1.0)[:, None]
        q_ik, ok = self.kin.ik_step(arm.q, arm.kinematics, agent_pos, agent_rot)
        change = np.where(ok, np.abs(q_ik - arm.q).max(1), 0.0)
        q_target = np.where(ok[:, None], q_ik, arm.q_target)
        q = arm.q + self.tracking * (q_target - arm.q)  # the joints' first-order response over one control step
        return ArmState(agent_pos, agent_rot, q, q_target, self.kin.fk(q)), change


@dataclass
class Rollout:
    """B candidates' modelled trajectories, time first: the state after each of up to ``horizon`` steps (index 0 the
    start) and the action of each step."""

    agent_pos: np.ndarray
    """(H + 1, B, 3) the agent's position."""
    agent_rot: np.ndarray
    """(H + 1, B, 3, 3) the agent's orientation."""
    action: np.ndarray
    """(H, B, 6) the action (dx, dy, dz, droll, dpitch, dyaw) in [-1, 1]."""
    tool_pos: np.ndarray
    """(H + 1, B, 3) the tool point."""
    link_pos: np.ndarray
    """(H + 1, B, 8, 3) the link origins."""

    @classmethod
    def start(cls, horizon: int, arm: ArmState) -> Rollout:
        """An empty record of ``horizon`` steps from ``arm``."""
        b = len(arm.agent_pos)
        rollout = cls(np.zeros((horizon + 1, b, 3)), np.zeros((horizon + 1, b, 3, 3)), np.zeros((horizon, b, 6)),
                      np.zeros((horizon + 1, b, 3)), np.zeros((horizon + 1, b, 8, 3)))
        rollout.agent_pos[0], rollout.agent_rot[0] = arm.agent_pos, arm.agent_rot
        rollout.tool_pos[0], rollout.link_pos[0] = arm.tool_pos, arm.link_pos
        return rollout

    def record(self, t: int, rows: np.ndarray, move: np.ndarray, rot: np.ndarray, arm: ArmState) -> None:
        """Step ``t`` of the candidates ``rows``: translation ``move`` (m), rotation action ``rot``, the state after."""
        self.action[t, rows, :3] = move / POS_STEP
        self.action[t, rows, 3:] = rot
        self.agent_pos[t + 1, rows], self.agent_rot[t + 1, rows] = arm.agent_pos, arm.agent_rot
        self.tool_pos[t + 1, rows], self.link_pos[t + 1, rows] = arm.tool_pos, arm.link_pos
