"""The agent state: the 23 values both observation kinds end with, and the grey levels of the policy's image.

``STATE_SLICES`` names each part of the 23 values; ``AgentState.of(obs)`` reads them from a visual observation (a dict
with ``"state"``) or a scalar one (label then the 23 values), numpy or torch, so that no policy slices a state by hand.
"""

from __future__ import annotations

from typing import Any, NamedTuple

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
REQUIRED_OBS_MODE = {"visual": "segmentation", "scalar": "state_dict"}
"""The ManiSkill observation mode each observation kind ("model") is made from."""
MODELS = tuple(REQUIRED_OBS_MODE)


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
