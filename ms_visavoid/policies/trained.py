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
from ms_visavoid.spec import STATE_DIM, TASK_ID, AgentState, LabelLayout, task_config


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
        none, instance segmentation or none, another label width). The deployment (``ms_visavoid.deploy``) refuses a
        task by the same check."""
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
        instances = task_config(self.env_id).instance_segmentation
        if self.actor.image_shape is not None and instances != config.instance_segmentation:
            sees = "one grey level per obstacle" if instances else "one grey level for every obstacle"
            raise ValueError(f"{self.name} was trained on images with {sees}, but {env_id} has instance_segmentation="
                             f"{config.instance_segmentation}: use the task it was trained on, {self.env_id}")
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
    its ``predict_obstacle`` is the head's estimate, which evaluation scores and Rerun shows beside the true obstacle.

    ``hold`` (m; 0: none): the expert is given the estimate of an episode's first step, and a new one only where an
    obstacle's estimated centre has moved more than ``hold`` from it (or a new episode begins: another target). The
    expert replans whenever its obstacles change, so with ``hold`` 0 a head whose estimate moves a little every step
    makes it replan every step (which is cheap for one sphere, and 17-211 ms a row for the clutter scenes); a hold
    turns that into a replan when the estimate has really moved, as a perception module with a change threshold would."""

    def __init__(self, perception: TrainedPolicy, expert: ExpertPolicy | None = None, hold: float = 0.0):
        if perception.model != "visual":
            raise ValueError(f"expert:FILE needs a visual model (its auxiliary head sees the image); got a "
                             f"{perception.model} one")
        self.check_hold(hold)
        self.perception, self.expert, self.model = perception, expert or ExpertPolicy(), "visual"
        self.env_id, self.hold = perception.env_id, float(hold)
        self.held: torch.Tensor | None = None
        """(N, D): the estimate the expert plans with (``hold`` > 0); ``_held_target`` (N, 3) the targets it was taken for."""
        self._held_target: torch.Tensor | None = None

    @staticmethod
    def check_hold(hold: float) -> None:
        """A ValueError unless ``hold`` >= 0 (m): the constructor's check, also the policy grammar's at parse time."""
        if not hold >= 0:
            raise ValueError(f"the modular baseline's hold must be >= 0 (m), got {hold}")

    def predict_obstacle(self, obs: Any) -> torch.Tensor:
        return self.perception.predict_obstacle(obs)

    def check_task(self, env_id: str) -> str | None:
        return self.perception.check_task(env_id)

    def __call__(self, obs: Any) -> torch.Tensor:
        state = torch.as_tensor(obs["state"]).cpu()
        estimate = self.predict_obstacle(obs).cpu()
        if self.hold > 0:
            estimate = self._hold(estimate, AgentState.of(state).target_pos)
        return self.expert(torch.cat([estimate, state], dim=1))

    def _hold(self, estimate: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The estimate each row plans with: its held one unless the target changed or a centre moved > ``hold``."""
        if self.held is None or self.held.shape != estimate.shape:
            self.held, self._held_target = estimate.clone(), target.clone()
            return self.held.clone()
        layout = LabelLayout.resolve(estimate.shape[1] + STATE_DIM, self.expert.layout, "the modular baseline")
        k = max(layout.num_obstacles, 1)
        moved = (estimate - self.held).reshape(len(estimate), k, -1)[..., :3].norm(dim=-1).amax(-1) > self.hold
        fresh = moved | (target != self._held_target).any(-1)
        self.held[fresh], self._held_target[fresh] = estimate[fresh], target[fresh]
        return self.held.clone()
