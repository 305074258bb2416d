"""The agent's update, without a simulator: how one action moves the virtual agent pose, and how the agent is kept in
the workspace box and within ``max_decoupling`` of the tool point.

``AgentPoseController`` (``robot.agent``) calls these in the task, and ``ms_visavoid.deploy`` calls them beside a real
arm: one piece of arithmetic for both. Poses are (N, 7) arrays, position (m) then quaternion wxyz, in the robot's base
frame; numpy or torch (``ms_visavoid.arrays``).
"""

from __future__ import annotations

from ms_visavoid.arrays import like, namespace, norm
from ms_visavoid.geometry import quat_from_euler_xyz, quat_mul


def scale_action(action, pos_step: float, rot_step: float):
    """The normalised action (N, 6) in [-1, 1] (clipped) as a ``pd_ee_delta_pose`` delta: translation (m) scaled by
    ``pos_step``, XYZ Euler rotation (rad) by ``rot_step``."""
    return action.clip(-1.0, 1.0) * like([pos_step] * 3 + [rot_step] * 3, action)


def move_agent(previous, delta):
    """The agent (N, 7) after the scaled ``delta`` (N, 6; ``scale_action``) from the ``previous`` agent (N, 7): the
    translation added in the base frame, the XYZ Euler rotation applied in the base frame (left-multiplied)."""
    xp = namespace(previous)
    q = quat_mul(quat_from_euler_xyz(delta[:, 3:6]), previous[:, 3:])
    return xp.concatenate([previous[:, :3] + delta[:, :3], q / norm(q, axis=1, keepdims=True)], axis=1)


def limit_agent(agent, tcp, low, high, max_decoupling: float):
    """The agent (N, 7) clamped to the box ``[low, high]`` (3 each, base frame, m), then pulled to within
    ``max_decoupling`` metres of the tool point ``tcp`` (N, 3 or more: its position first); orientation unchanged."""
    xp = namespace(agent)
    p = agent[:, :3].clip(like(low, agent), like(high, agent))
    offset = p - tcp[:, :3]
    dist = norm(offset, axis=1, keepdims=True)
    scale = (max_decoupling / dist.clip(1e-9, None)).clip(None, 1.0)
    return xp.concatenate([tcp[:, :3] + offset * scale, agent[:, 3:]], axis=1)
