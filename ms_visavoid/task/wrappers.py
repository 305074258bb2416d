"""The dissertation's agent state as an observation wrapper.

``VisAvoidObservation(env, model="visual")`` needs ``obs_mode="segmentation"`` (``"depth+segmentation"`` where the task has
``camera_depth``: ``TaskConfig.obs_mode``) and gives a dict:

- ``image``: uint8 (N, V, 64, 64), one grey level per class (floor/walls 0, obstacles 85, arm 255), one channel per
  camera of the task's ``camera_views`` in that order (V = 1, the top camera, by default); with
  ``instance_segmentation`` each obstacle has its own level instead (``spec.obstacle_levels``: 85, 130, 175 for three),
  given in the label's order (nearest to the start tool point first), as an instance segmenter's ids sorted so;
- ``depth`` (only with ``camera_depth``): uint8 (N, V, 64, 64), each pixel's distance along its camera's axis in cm
  (``spec.encode_depth``: 1 cm a level, 255 at 2.55 m and beyond), the same cameras in the same order: from the top
  camera, 200 minus a surface's height in cm. The reality gap's segmentation noise leaves it alone; its own error is
  ``depth_noise_cm`` and ``depth_hole`` (``task.reality_gap``); the camera's randomised pose and field of view apply to
  it as to the segmentation;
- ``state``: float32 (N, 23): target (3), agent position (3), agent quaternion wxyz with w >= 0 (4), joints
  1, 2, 4, 5, 6, 7 divided by pi (6; joint 3 is the IK's free parameter), tool point (3), tool
  quaternion wxyz (4). Positions are in the sub-scene frame.

``VisAvoidObservation(env, model="scalar")`` needs ``obs_mode="state_dict"`` and gives a float32
(N, D + 23) vector: the task's ``obstacle_label`` (D = ``obstacle_label_dim`` values: every obstacle's position, and its
size and shape where those vary, nearest to the start tool point first; the obstacle position, D = 3, by default)
followed by the same 23 values: (N, 26) by default.

The label stays in ``info["obstacle_label"]`` (the auxiliary head's label; ``info["obstacle_pos"]`` by default); the
visual observation never contains it.

The visual wrapper adds ``info["obstacle_visible_px"]``, int64 (N, K): each obstacle's pixels in the returned
observation's image, summed over its cameras, before the reality gap's segmentation noise (what the cameras could see
of it: 0 where it is out of the picture or behind the arm or another obstacle), obstacles in the order of
``info["obstacle_pos"]``. Evaluation's per-obstacle occlusion reads it (``tools.evaluation.evaluate``).
"""

from __future__ import annotations

from typing import Literal

import gymnasium as gym
import numpy as np
import torch

from ms_visavoid.robot.constants import ARM_LINKS, TOOL_LINKS
from ms_visavoid.spec.label import label_order
from ms_visavoid.spec.state import GREY, REQUIRED_OBS_MODE, encode_depth, obstacle_levels, state_from_poses
from ms_visavoid.task.reality_gap import ObservationNoise


def agent_state(obs: dict) -> torch.Tensor:
    """The 23 values shared by both models, from a ManiSkill ``state_dict``/``segmentation`` observation.

    Tensors on the CPU are read as numpy (one scene: a torch operation on a (1, 4) tensor costs several times a
    numpy one; ``ms_visavoid.arrays``), the same float32 arithmetic."""
    extra = obs["extra"]
    parts = extra["target_pos"], extra["agent_pose"], extra["tcp_pose"], obs["agent"]["qpos"]
    cpu = parts[0].device.type == "cpu"
    target, agent, tcp, qpos = (p.numpy() for p in parts) if cpu else parts
    state = state_from_poses(target, agent, tcp, qpos)
    return torch.from_numpy(state.astype(np.float32, copy=False)) if cpu else state.float()


class VisAvoidObservation(gym.ObservationWrapper):
    """The visual (image + 23-state) or scalar (label + 23-state) observation of the dissertation."""

    def __init__(self, env: gym.Env, model: Literal["visual", "scalar"] = "visual"):
        super().__init__(env)
        if model not in REQUIRED_OBS_MODE:
            raise ValueError(f"VisAvoidObservation: model must be 'visual' or 'scalar', got {model!r}.")
        base = env.unwrapped
        needed = base.config.obs_mode(model)
        if base.obs_mode != needed:
            raise ValueError(
                f"VisAvoidObservation(model={model!r}) needs the task made with obs_mode={needed!r}, "
                f"got obs_mode={base.obs_mode!r}."
            )
        self.model = model
        self.noise = None  # the first observation (below) is the spaces' example: undisturbed
        self.cameras = base.camera_names
        self.depth = model == "visual" and base.config.camera_depth
        self.obstacle_dim = base.obstacle_label_dim
        self.single_observation_space = base.config.observation_space(model)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, base.num_envs)
        if model == "visual":
            self.grey = self._grey_lookup(base)
            self.grey_numpy = self.grey.cpu().numpy()
            self.slot = self._slot_lookup(base)
            self.slot_numpy = self.slot.cpu().numpy()
            self.instances = base.config.instance_segmentation and base.num_obstacles > 0
            if self.instances:  # segmentation id -> 1 + its obstacle's slot, 0 for anything else
                self.slot_index_numpy = (self.slot_numpy * np.arange(1, len(base.obstacle_actors) + 1)).sum(1)
                self.slot_index = torch.as_tensor(self.slot_index_numpy, device=base.device)
            self.visible_px: torch.Tensor | None = None
            """(N, K): each obstacle's pixels in the last observation (``info["obstacle_visible_px"]``)."""
            base.sensor_params_in_obs = False  # not read here (see Gen3ReachAvoidEnv.sensor_params_in_obs)
        # The base env's spaces become this observation's (ManiSkill's update_obs_space), so that wrappers that read
        # them (CPUGymWrapper, ManiSkillVectorEnv, gymnasium's check_env) see what is observed.
        raw = base.__dict__.setdefault("_raw_init_obs", base._init_raw_obs)  # ManiSkill's, kept if wrapped again
        base.update_obs_space(self.observation(raw))
        base.single_observation_space, base.observation_space = self.single_observation_space, self.observation_space
        self.noise = ObservationNoise(base) if base.config.observation_noise else None

    @staticmethod
    def _grey_lookup(base) -> torch.Tensor:
        """Segmentation id -> grey level: obstacles 85 (every shape's actor, every sub-scene's part: their ids), arm
        links 255, everything else 0."""
        ids = base.segmentation_id_map
        lut = torch.zeros(max(ids) + 1, dtype=torch.uint8, device=base.device)
        for seg_id, obj in ids.items():
            if getattr(obj, "name", "") in (*ARM_LINKS, *TOOL_LINKS):
                lut[seg_id] = GREY["arm"]
        for obstacle in base.obstacles:
            lut[obstacle.per_scene_id.long()] = GREY["obstacle"]
        return lut

    @staticmethod
    def _slot_lookup(base) -> torch.Tensor:
        """(ids, K) int64, segmentation id -> one-hot of the obstacle it belongs to (any shape's actor of its slot); a
        zero row for anything else."""
        lut = torch.zeros(max(base.segmentation_id_map) + 1, len(base.obstacle_actors), dtype=torch.int64,
                          device=base.device)
        for k, slot in enumerate(base.obstacle_actors):
            for actor in slot.values():
                lut[actor.per_scene_id.long(), k] = 1
        return lut

    def _visible(self, seg) -> torch.Tensor:
        """(N, K) int64: each obstacle's pixels over the cameras' segmentation ``seg`` (N, V, H, W; numpy on the CPU):
        a histogram of the ids per row, summed per obstacle."""
        ids = len(self.slot)
        if isinstance(seg, np.ndarray):
            rows = seg.reshape(len(seg), -1)
            counts = np.stack([np.bincount(row, minlength=ids) for row in rows])
            return torch.from_numpy(counts @ self.slot_numpy)
        rows = seg.flatten(1).long()
        offset = torch.arange(len(rows), device=rows.device)[:, None] * ids
        counts = torch.bincount((rows + offset).flatten(), minlength=len(rows) * ids).reshape(len(rows), ids)
        return (counts[:, :, None] * self.slot).sum(1)  # not a matmul: CUDA has none for int64

    def _instance_levels(self, image, seg):
        """``image`` with each obstacle's pixels (segmentation ``seg``, N, V, H, W) at its own level, in the label's
        order (``instance_segmentation``)."""
        base = self.unwrapped
        rank = label_order(base._obstacle_pos).argsort(-1)  # (N, K): each slot's place in the label's order
        if isinstance(image, np.ndarray):
            table = np.concatenate([np.zeros((len(rank), 1), np.uint8),
                                    np.asarray(obstacle_levels(rank.shape[1]), np.uint8)[rank.numpy()]], axis=1)
            slot = self.slot_index_numpy[seg]  # (N, V, H, W)
            levels = np.take_along_axis(table, slot.reshape(len(slot), -1), axis=1).reshape(slot.shape)
            return np.where(slot > 0, levels, image)
        levels = torch.tensor(obstacle_levels(rank.shape[1]), dtype=torch.uint8, device=image.device)[rank.to(image.device)]
        table = torch.cat([torch.zeros_like(levels[:, :1]), levels], dim=1)
        slot = self.slot_index[seg.long()]
        levels = torch.gather(table, 1, slot.flatten(1)).reshape(slot.shape)
        return torch.where(slot > 0, levels, image)

    def reset(self, **kwargs):
        obs, info = super().reset(**kwargs)
        return obs, self._with_visibility(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, self._with_visibility(info)

    def _with_visibility(self, info: dict) -> dict:
        if self.model == "visual" and self.visible_px is not None:
            info["obstacle_visible_px"] = self.visible_px
        return info

    def observation(self, obs: dict):
        state = agent_state(obs)
        if self.noise is not None and self.model == "scalar":
            _, state = self.noise(None, state)
        if self.model == "scalar":
            extra = obs["extra"]
            obstacle = extra.get("obstacle_label", extra.get("obstacle_pos"))
            if obstacle is None:
                obstacle = torch.zeros(len(state), self.obstacle_dim, device=state.device)
            return torch.cat([obstacle[:, : self.obstacle_dim].float(), state], dim=1)
        data = obs["sensor_data"]
        views = [data[name]["segmentation"][..., 0] for name in self.cameras]  # (N, H, W) each
        if views[0].device.type == "cpu":  # numpy's lookup: a fraction of torch's on one 64x64 frame
            seg = np.stack([v.numpy() for v in views], axis=1)  # (N, V, H, W), stacked once for every use below
            image = self.grey_numpy[seg]
        else:
            seg = torch.stack(views, dim=1)
            image = self.grey[seg.long()]
        self.visible_px = self._visible(seg)
        if self.instances:
            image = self._instance_levels(image, seg)
        if self.noise is not None:  # the reality gap's segmentation and proprioception noise (task.reality_gap)
            image, state = self.noise(image, state)
        out = dict(image=torch.from_numpy(image) if isinstance(image, np.ndarray) else image)
        if self.depth:
            depth = [data[name]["depth"][..., 0] for name in self.cameras]  # (N, H, W) int16 mm each
            cpu = depth[0].device.type == "cpu"
            depth = np.stack([d.numpy() for d in depth], axis=1) if cpu else torch.stack(depth, dim=1)
            if self.noise is not None and self.noise.config.depth_noise:  # a depth camera's error (task.reality_gap)
                depth = self.noise.depth(depth)
            out["depth"] = torch.from_numpy(encode_depth(depth)) if cpu else encode_depth(depth)
        out["state"] = state
        return out
