"""Trained policies: a checkpoint's actor (``TrainedPolicy``), and the modular baseline (``ModularPolicy``: the expert
planning on a visual actor's obstacle estimate). Each knows the task it was trained on and whether it can see another
(``check_task``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ms_visavoid.policies.checkpoint import load_checkpoint, rebuild_actor
from ms_visavoid.policies.expert import ExpertPolicy
from ms_visavoid.policies.networks import Actor, obs_to
from ms_visavoid.spec import TASK_ID, task_config


class TrainedPolicy:
    """A trained actor's deterministic actions and obstacle estimate, without gradients (a loaded checkpoint's, or the
    training actor's in the in-training evaluation). ``env_id`` is the task it was trained on; ``name`` how messages
    call it (the file)."""

    def __init__(self, actor: Actor, device: torch.device | str = "cpu", env_id: str = TASK_ID, name: str = "the actor"):
        self.actor, self.device, self.model = actor, torch.device(device), actor.model
        self.env_id, self.name = env_id, name

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> TrainedPolicy:
        """The policy of a checkpoint or shipped policy (.pt), on ``device``; its task from the run's arguments."""
        ckpt = load_checkpoint(path)
        env_id = (ckpt.get("args") or {}).get("env_id", TASK_ID)
        return cls(rebuild_actor(ckpt, path).to(device), device, env_id, str(path))

    @torch.no_grad()
    def __call__(self, obs: Any) -> torch.Tensor:
        return self.actor(obs_to(obs, self.device))

    @torch.no_grad()
    def predict_obstacle(self, obs: Any) -> torch.Tensor:
        """(N, D): the actor's auxiliary head (visual), or the obstacle label the scalar observation holds."""
        return self.actor.predict_obstacle(obs_to(obs, self.device))

    def check_task(self, env_id: str) -> str | None:
        """None if this policy was trained on ``env_id``; one line saying it was not, where it can still see that task
        (evaluating it there measures transfer); a ValueError where it cannot (other cameras or image size, depth or
        none, another label width). The deployment (``ms_visavoid.deploy``) refuses a task by the same check."""
        config = task_config(env_id)
        views = len(config.camera_views)
        if self.actor.image_shape is not None and self.actor.image_shape[0] != views:
            raise ValueError(f"{self.name} sees {self.actor.image_shape[0]} camera view(s), but {env_id} gives {views} "
                             f"({', '.join(config.camera_views)}): use the task it was trained on, {self.env_id}")
        size = config.camera_size
        if self.actor.image_shape is not None and tuple(self.actor.image_shape[1:]) != (size, size):
            raise ValueError(f"{self.name} sees {tuple(self.actor.image_shape[1:])} images, but {env_id}'s cameras give "
                             f"{(size, size)}: use the task it was trained on, {self.env_id}")
        if self.actor.image_shape is not None and bool(self.actor.depth_channels) != config.camera_depth:
            reads = "reads" if self.actor.depth_channels else "does not read"
            raise ValueError(f"{self.name} {reads} depth images, but {env_id} has camera_depth={config.camera_depth}: "
                             f"use the task it was trained on, {self.env_id}")
        width = config.label_layout.scalar_width
        if self.actor.image_shape is None and self.actor.state_dim != width:
            raise ValueError(f"{self.name} reads {self.actor.state_dim} scalar values, but {env_id} gives {width}: use "
                             f"the task it was trained on, {self.env_id}")
        if env_id != self.env_id:
            return f"note: {self.name} was trained on {self.env_id}; playing it on {env_id} measures transfer"
        return None


class ModularPolicy:
    """The modular visual baseline: a visual checkpoint's auxiliary head estimates the obstacle position from the
    image, and the expert plans with that estimate. It sees what the visual actor sees (the image and the 23 values);
    its ``predict_obstacle`` is the head's estimate, which evaluation scores and Rerun shows beside the true obstacle."""

    def __init__(self, perception: TrainedPolicy, expert: ExpertPolicy | None = None):
        if perception.model != "visual":
            raise ValueError(f"expert:FILE needs a visual model (its auxiliary head sees the image); got a "
                             f"{perception.model} one")
        self.perception, self.expert, self.model = perception, expert or ExpertPolicy(), "visual"
        self.env_id = perception.env_id

    def predict_obstacle(self, obs: Any) -> torch.Tensor:
        return self.perception.predict_obstacle(obs)

    def check_task(self, env_id: str) -> str | None:
        return self.perception.check_task(env_id)

    def __call__(self, obs: Any) -> torch.Tensor:
        estimate = self.predict_obstacle(obs).cpu()
        return self.expert(torch.cat([estimate, torch.as_tensor(obs["state"]).cpu()], dim=1))
