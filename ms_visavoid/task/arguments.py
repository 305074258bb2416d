"""The task's constructor arguments, checked before ManiSkill builds anything: the task's own (``TaskConfig``) apart
from ManiSkill's, an unknown one refused, the renderer chosen (or a camera without one refused), and the task arguments
that need one scene per process refused for a batch."""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

import torch
from mani_skill.envs.sapien_env import BaseEnv

from ms_visavoid.spec.variants import TASK_ID, TaskConfig
from ms_visavoid.task.render_check import CAMERA_OBS_MODES, renderer_available, require_renderer


def split_arguments(args: tuple, kwargs: dict[str, Any]) -> tuple[TaskConfig, dict[str, Any]]:
    """The task's config and ManiSkill's keyword arguments of ``Gen3ReachAvoidEnv(*args, **kwargs)``, with
    ``render_backend`` filled in: "gpu" with CUDA, else "cpu", or "none" where no renderer works (then only state modes
    are available). ``TypeError`` for an unknown or positional argument, ``ValueError`` for a bad combination."""
    base_args = set(inspect.signature(BaseEnv.__init__).parameters) - {"self"}
    own = [f.name for f in dataclasses.fields(TaskConfig)]
    unknown = set(kwargs) - base_args - set(own)
    if unknown or args:
        raise TypeError(
            f"{TASK_ID}: unknown argument(s) {sorted(unknown) or list(args)}. Task arguments: {own}; "
            f"ManiSkill arguments: {sorted(base_args - set(own))}."
        )
    config, kwargs = TaskConfig.split(kwargs)
    obs_mode = kwargs.get("obs_mode") or "state"
    needs_camera = any(m in CAMERA_OBS_MODES for m in obs_mode.split("+")) or kwargs.get("render_mode") is not None
    if needs_camera and kwargs.get("render_backend") == "none":
        raise ValueError(f"{TASK_ID}: obs_mode={obs_mode!r} needs a camera, but render_backend='none' was given; "
                         "leave render_backend out (the task picks the renderer) or use obs_mode='state'.")
    if needs_camera:
        require_renderer(kwargs.get("render_backend"))
    if kwargs.get("render_backend") is None:
        # Without a renderer, state-only use still works: SAPIEN then gets no render system at all.
        kwargs["render_backend"] = ("gpu" if torch.cuda.is_available() else "cpu") if renderer_available() else "none"
    if config.sizes_per_episode and kwargs.get("num_envs", 1) > 1:
        raise ValueError(f"{TASK_ID}: obstacle_size_per_episode=True resizes each sub-scene's obstacles at its "
                         f"reset, which one scene per process allows (the CPU backend); a batch of "
                         f"{kwargs['num_envs']} sub-scenes cannot change an actor's shapes after the scene is "
                         "built. Leave it False there (sizes are drawn per reconfiguration) or use num_envs=1.")
    return config, kwargs
