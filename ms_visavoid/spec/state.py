"""The agent state: the 23 values both observation kinds end with, and the grey levels of the policy's image.

``STATE_SLICES`` names each part of the 23 values; ``AgentState.of(obs)`` reads them from a visual observation (a dict
with ``"state"``) or a scalar one (label then the 23 values), numpy or torch, so that no policy slices a state by hand.
``state_from_poses`` builds them from the target, the agent and tool poses and the joints: the task's observation and
the deployment (``ms_visavoid.deploy``) both use it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

STATE_FIELDS = (
    ("target_pos", 3, "the target (m)"),
    ("agent_pos", 3, "the agent's position (m)"),
    ("agent_quat", 4, "the agent's orientation, quaternion wxyz with w >= 0"),
    ("joints", 6, "joints 1, 2, 4, 5, 6, 7 divided by pi (joint 3 is the IK's free parameter)"),
    ("tcp_pos", 3, "the tool point (m)"),
    ("tcp_quat", 4, "the tool's orientation, quaternion wxyz with w >= 0"),
)
"""The 23 values in order: name, width, meaning. Positions are in the sub-scene frame (origin at the robot base)."""
STATE_SLICES: dict[str, slice] = {}
_start = 0
for _name, _width, _ in STATE_FIELDS:
    STATE_SLICES[_name] = slice(_start, _start + _width)
    _start += _width
STATE_DIM = _start
"""Width of the agent state (23)."""
STATE_JOINTS = [0, 1, 3, 4, 5, 6]
"""Joint indices (0-based) in ``joints``: every joint but joint 3 (index 2)."""

GREY = {"workspace": 0, "obstacle": 85, "arm": 255}
"""The policy image's grey level per class (target and agent are never drawn)."""


def obstacle_levels(num_obstacles: int) -> tuple[int, ...]:
    """With ``instance_segmentation`` each obstacle has its own grey level, in the label's order (``label_order``):
    ``GREY["obstacle"]`` for the first, then evenly spaced below the arm's (85, 130, 175 for three)."""
    return tuple(GREY["obstacle"] + k * 135 // max(num_obstacles, 1) for k in range(num_obstacles))


def obstacle_pixels(image):
    """Where the policy's image (any shape; numpy or torch) shows an obstacle: neither workspace nor arm, so every
    obstacle's level with ``instance_segmentation`` and the obstacle class without."""
    return (image != GREY["workspace"]) & (image != GREY["arm"])


DEPTH_UNIT_MM = 10
"""The policy's depth image (``camera_depth``): uint8, each pixel's distance along its camera's optical axis in units of
10 mm (1 cm a level), 255 at 2.55 m and beyond (the cameras' far plane is 2.5 m), 0 where nothing was hit."""
REQUIRED_OBS_MODE = {"visual": "segmentation", "scalar": "state_dict"}
"""The ManiSkill observation mode each observation kind ("model") is made from (with ``camera_depth``, the visual one
is ``"depth+segmentation"``: ``TaskConfig.obs_mode``)."""
MODELS = tuple(REQUIRED_OBS_MODE)


def encode_depth(depth_mm):
    """Depth in mm (ManiSkill's int16, or float; any shape; numpy or torch) as the policy's uint8 levels of
    ``DEPTH_UNIT_MM``, rounded to the nearest level and clipped to 0 .. 255."""
    if isinstance(depth_mm, torch.Tensor):
        return torch.floor(depth_mm.float() / DEPTH_UNIT_MM + 0.5).clamp(0, 255).to(torch.uint8)
    return np.clip(np.floor(np.asarray(depth_mm, dtype=np.float32) / DEPTH_UNIT_MM + 0.5), 0, 255).astype(np.uint8)


def canonical_quaternion(q):
    """q and -q are one rotation: pick the one with w >= 0 (wxyz, (N, 4)); numpy or torch."""
    return (torch if isinstance(q, torch.Tensor) else np).where(q[:, :1] < 0, -q, q)


def state_from_poses(target_pos, agent_pose, tcp_pose, qpos):
    """The (N, 23) agent state in ``STATE_FIELDS`` order from the target (N, 3), the agent and tool poses (N, 7:
    position, quaternion wxyz; base frame) and the seven joint angles (N, 7, rad); numpy or torch, as the inputs.
    The task's observation (``task.wrappers.agent_state``) and ``ms_visavoid.deploy`` both build it here."""
    xp = torch if isinstance(target_pos, torch.Tensor) else np
    values = dict(target_pos=target_pos, agent_pos=agent_pose[:, :3], agent_quat=canonical_quaternion(agent_pose[:, 3:]),
                  joints=qpos[:, STATE_JOINTS] / np.pi, tcp_pos=tcp_pose[:, :3],
                  tcp_quat=canonical_quaternion(tcp_pose[:, 3:]))
    return xp.concatenate([values[name] for name, _, _ in STATE_FIELDS], axis=1)


def state_of(obs):
    """The (N, 23) agent state of an observation: ``obs["state"]`` of a visual one, the last 23 values of a scalar one."""
    return (obs["state"] if isinstance(obs, dict) else obs)[:, -STATE_DIM:]


class AgentState(NamedTuple):
    """The 23 values by name (views of the observation, its array type): see ``STATE_FIELDS``."""

    target_pos: Any
    agent_pos: Any
    agent_quat: Any
    joints: Any
    tcp_pos: Any
    tcp_quat: Any

    @classmethod
    def of(cls, obs) -> AgentState:
        """The named parts of an observation's agent state (``state_of``)."""
        state = state_of(obs)
        return cls(*(state[:, STATE_SLICES[name]] for name, _, _ in STATE_FIELDS))
