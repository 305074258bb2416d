"""The dissertation's two reference policies, behind the interface every policy here has.

A policy is a callable ``policy(obs) -> action``: ``obs`` is a batch from ``VisAvoidObservation``
(or ``VisAvoidVecEnv``), ``action`` a float32 tensor (N, 6) in [-1, 1] ordered as ManiSkill's
``pd_ee_delta_pose``: (dx, dy, dz, droll, dpitch, dyaw). ``policy.model`` says which observation
it needs ("visual" or "scalar"); ``policy.predict_obstacle(obs)`` (optional) returns its estimate of
the obstacle position (N, 3), which evaluation and Rerun review show beside the true one.
"""

from __future__ import annotations

import torch

from ms_visavoid.robot import KinovaGen3
from ms_visavoid.wrappers import STATE_DIM

# Where the 23 shared values start in each model's state vector.
_OFFSET = {"visual": 0, "scalar": STATE_DIM["scalar"] - STATE_DIM["visual"]}


def _state(obs, model: str) -> torch.Tensor:
    return (obs["state"] if isinstance(obs, dict) else obs)[:, _OFFSET[model]:]


class RandomPolicy:
    """Uniform actions in [-1, 1]^6 (seeded)."""

    def __init__(self, model: str = "visual", seed: int = 0):
        self.model = model
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, obs) -> torch.Tensor:
        n = len(_state(obs, self.model))
        return torch.rand(n, 6, generator=self.generator) * 2 - 1


class NaivePolicy:
    """Straight-line steps of the agent towards the target, ignoring the obstacle.

    As the original code: at most 1 cm per step, no rotation. ``align=True`` is the text's variant
    that also turns the agent's tool axis towards the target, to help the IK.
    """

    def __init__(self, model: str = "visual", align: bool = False):
        self.model = model
        self.align = align

    def __call__(self, obs) -> torch.Tensor:
        s = _state(obs, self.model)
        target, agent_pos, agent_quat = s[:, 0:3], s[:, 3:6], s[:, 6:10]
        offset = target - agent_pos
        dist = torch.linalg.norm(offset, dim=1, keepdim=True).clamp_min(1e-9)
        translation = offset / dist * torch.clamp(dist / KinovaGen3.pos_step, max=1.0)
        rotation = torch.zeros_like(translation)
        if self.align:
            w, x, y, z = agent_quat.unbind(1)
            tool_axis = torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], 1)
            direction = offset / dist
            axis = torch.linalg.cross(tool_axis, direction)
            angle = torch.atan2(torch.linalg.norm(axis, dim=1, keepdim=True), (tool_axis * direction).sum(1, keepdim=True))
            rotvec = axis / torch.linalg.norm(axis, dim=1, keepdim=True).clamp_min(1e-9) * angle
            rotation = torch.clamp(rotvec / KinovaGen3.rot_step, -1.0, 1.0)
        return torch.cat([translation, rotation], dim=1).float()
