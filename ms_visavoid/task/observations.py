"""The task's cameras and the parts of its observation that differ from ManiSkill's (``Gen3ReachAvoidEnv`` calls these
from its hooks; the observation is documented in its docstring, Observation Space)."""

from __future__ import annotations

import dataclasses
import math

from mani_skill.render.shaders import PREBUILT_SHADER_CONFIGS, ShaderConfig
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils

from ms_visavoid.spec.variants import CAMERA_FAR, CAMERA_NEAR, CAMERA_POSES, CAMERAS
from ms_visavoid.task.reality_gap import camera_pose


def policy_shader(obs_mode_struct) -> ShaderConfig:
    """ManiSkill's minimal shader (its default one where normal or albedo images are asked for: the minimal has
    none); where the observation has neither position nor depth, its combined texture gives the segmentation
    alone. ManiSkill's transform also builds the depth and position images of every frame (copies) that
    ``Camera.get_obs`` then drops: a tenth of the frame's fetch on this 64x64 camera."""
    minimal = PREBUILT_SHADER_CONFIGS["minimal"]
    visual = obs_mode_struct.visual
    if visual.normal or visual.albedo:
        return PREBUILT_SHADER_CONFIGS["default"]
    if visual.position or visual.depth:
        return minimal
    transforms = dict(minimal.texture_transforms, PositionSegmentation=lambda data: {"segmentation": data[..., 3:4]})
    return dataclasses.replace(minimal, texture_transforms=transforms)


def sensor_configs(camera_views, camera_size: int, obs_mode_struct, mounts: dict | None = None) -> list[CameraConfig]:
    """One camera per entry of ``camera_views`` (``spec.CAMERA_POSES``), square, ``camera_size`` pixels; on its mount
    where ``mounts`` has one (``reality_gap.build_camera_mounts``: the pose drawn per episode)."""
    configs = []
    for view in camera_views:
        pose, mount = camera_pose(view, mounts or {})
        configs.append(CameraConfig(CAMERAS[view], pose, camera_size, camera_size, math.radians(CAMERA_POSES[view]["fov_deg"]),
                                    CAMERA_NEAR, CAMERA_FAR, mount=mount, shader_config=policy_shader(obs_mode_struct)))
    return configs


def human_render_camera() -> CameraConfig:
    pose = sapien_utils.look_at(eye=[0.9, -0.9, 1.3], target=[0.0, 0.0, 0.45])
    return CameraConfig("render_camera", pose, 512, 512, math.radians(70), 0.01, 10)


def obs_agent(agent) -> dict:
    """ManiSkill's proprioception, with a copy of the controller's live target pose (which ManiSkill's controller
    reset overwrites in place, under any observation kept from before)."""
    obs = agent.get_proprioception()
    if "controller" in obs:
        obs["controller"] = {key: value.clone() for key, value in obs["controller"].items()}
    return obs


def obs_extra(env, info: dict) -> dict:
    obs = dict(tcp_pose=env.agent.tcp_pose.raw_pose, agent_pose=env.agent_pose.raw_pose.clone(),
               target_pos=env._target_pos.clone())
    if env.obs_mode_struct.use_state and env.num_obstacles:
        obs["obstacle_pos"] = env._obstacle_pos.reshape(env.num_envs, -1).clone()
        if env.label_layout.dim > 3:
            obs["obstacle_label"] = info["obstacle_label"].clone()
    return obs
