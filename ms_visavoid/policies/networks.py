"""The dissertation's networks: the visual encoder with its auxiliary head, the actor and the critic.

Sizes come from the environment's spaces (``net_kwargs(single_observation_space, single_action_space)``), so the
same classes serve the visual model (a dict of a uint8 image and a state vector) and the scalar one (a vector with
the obstacle position first). With the task's spaces they have the dissertation's sizes: a visual actor of 315,961
parameters, a visual critic of 316,212; scalar 74,246 and 74,497.

- ``ObstacleEncoder``: Conv1 (16, 4x4, stride 4) -> Conv2 (32, 4x4, stride 2) -> Fc1 (linear, 128); leaky ReLU between.
- ``Actor``: [Fc1(image), state] -> Fc3 (256) -> Fc4 (256) -> Fc5 (actions, tanh). ``Critic``: the same on
  [Fc1(image), state, action] with one linear output. Fc2 (``aux_head``) maps Fc1's features to the obstacle position.

Variants of the task (``ms_visavoid.spec.VARIANTS``) size the same networks from their spaces: each camera view is one
more image channel, which widens Conv1 only (16 x 4 x 4 = 256 weights a view), so the two-camera visual actor
(``Gen3ReachAvoidTwoCam-v1``) has 316,217 parameters and its critic 316,468. ``obstacle_dim`` is the width of the
auxiliary label (the task's ``obstacle_label_dim``; 3, the obstacle position, by default, 27 for the clutter variant),
which is both Fc2's output and the scalar model's leading observation values; checkpoints written before it was stored
load with 3. A task with ``camera_depth`` adds its depth image's channels (one a camera) to Conv1's input, after the
segmentation's (``depth_channels``, stored only where it is not 0): 256 weights more a camera again, 316,217 for the
visual actor of ``Gen3ReachAvoidDepth-v1``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
import torch.nn as nn
import torch.nn.functional as F

from ms_visavoid.spec import STATE_DIM, TASK_ID, task_config

OBSTACLE_DIM = task_config(TASK_ID).label_layout.dim
"""The dissertation's label width (the obstacle position): the auxiliary head's output unless a checkpoint says."""
Obs = torch.Tensor | dict[str, torch.Tensor]


def net_kwargs(observation_space: gym.Space, action_space: gym.Space, hidden_dim: int = 256,
               feature_dim: int = 128, obstacle_dim: int = OBSTACLE_DIM) -> dict[str, Any]:
    """The sizes of ``Actor`` / ``Critic`` for one environment's observation and action spaces (single, unbatched).

    A ``Dict(image=Box(C, H, W), state=Box(S))`` space gives a visual network, a ``Box(S)`` a scalar one whose first
    ``obstacle_dim`` values are the obstacle label (the task's ``obstacle_label_dim``, also the auxiliary head's output;
    3, the obstacle position, by default). Plain Python values, so that they go into a checkpoint.
    """
    depth_channels = 0
    if isinstance(observation_space, gym.spaces.Dict):
        image_shape = [int(x) for x in observation_space["image"].shape]
        state_dim = int(observation_space["state"].shape[-1])
        if "depth" in observation_space.spaces:
            depth_channels = int(observation_space["depth"].shape[0])
    else:
        image_shape, state_dim = None, int(observation_space.shape[-1])
    sizes = dict(state_dim=state_dim, action_dim=int(action_space.shape[-1]), image_shape=image_shape,
                 hidden_dim=hidden_dim, feature_dim=feature_dim, obstacle_dim=int(obstacle_dim))
    return {**sizes, "depth_channels": depth_channels} if depth_channels else sizes


def legacy_net_kwargs(saved: dict[str, Any]) -> dict[str, Any]:
    """``net_kwargs`` of a checkpoint written before the sizes were stored (it holds ``model`` instead), or before
    ``obstacle_dim`` was (the dissertation's 3)."""
    if "model" not in saved:
        return {"obstacle_dim": OBSTACLE_DIM, **saved}
    visual = saved["model"] == "visual"
    return dict(state_dim=STATE_DIM + (0 if visual else OBSTACLE_DIM), action_dim=6,
                image_shape=[1, 64, 64] if visual else None,
                hidden_dim=saved.get("hidden_dim", 256), feature_dim=saved.get("feature_dim", 128),
                obstacle_dim=OBSTACLE_DIM)


class ObstacleEncoder(nn.Module):
    """uint8 images (N, C, H, W) to features (N, feature_dim); scaled to [0, 1] inside."""

    def __init__(self, image_shape: tuple[int, int, int] | list[int] = (1, 64, 64), feature_dim: int = 128):
        super().__init__()
        channels, height, width = image_shape
        self.conv1 = nn.Conv2d(channels, 16, kernel_size=4, stride=4)  # 64 -> 16
        self.conv2 = nn.Conv2d(16, 32, kernel_size=4, stride=2)  # 16 -> 7
        with torch.no_grad():
            flat = self.conv2(self.conv1(torch.zeros(1, channels, height, width))).numel()
        self.fc1 = nn.Linear(flat, feature_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.float() / 255.0
        x = F.leaky_relu(self._conv1(x))
        x = F.leaky_relu(self.conv2(x))
        return self.fc1(x.flatten(1))

    def _conv1(self, x: torch.Tensor) -> torch.Tensor:
        """Conv1: its 4x4 stride-4 windows do not overlap, so on the CPU it is one matrix product over the image's
        4x4 patches (the same weights and result; the convolution's backward pass is about 6x slower there)."""
        n, c, h, w = x.shape
        if x.is_cuda or h % 4 or w % 4:
            return self.conv1(x)
        patches = x.view(n, c, h // 4, 4, w // 4, 4).permute(0, 2, 4, 1, 3, 5).reshape(n, h // 4, w // 4, c * 16)
        out = F.linear(patches, self.conv1.weight.flatten(1), self.conv1.bias)
        return out.permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)


class _ObsNet(nn.Module):
    """What actor and critic share in shape: the observation as Fc3's input, and the auxiliary head Fc2."""

    def __init__(self, state_dim: int, image_shape: list[int] | None, feature_dim: int, obstacle_dim: int = OBSTACLE_DIM,
                 depth_channels: int = 0):
        super().__init__()
        self.model = "visual" if image_shape is not None else "scalar"
        self.obstacle_dim, self.state_dim = obstacle_dim, state_dim
        self.image_shape = list(image_shape) if image_shape is not None else None
        self.depth_channels = depth_channels if image_shape is not None else 0
        if image_shape is not None:
            channels, height, width = image_shape
            self.encoder = ObstacleEncoder([channels + self.depth_channels, height, width], feature_dim)
            self.aux_head = nn.Linear(feature_dim, obstacle_dim)  # Fc2
            self.obs_dim = feature_dim + state_dim
        else:
            self.encoder = self.aux_head = None
            self.obs_dim = state_dim

    def pixels(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The encoder's input (N, C, H, W) uint8: the segmentation image, and the depth image's channels after it
        where the network reads depth (``depth_channels``)."""
        if not self.depth_channels:
            return obs["image"]
        if "depth" not in obs:
            raise ValueError("this network reads depth images (it was trained on a task with camera_depth): the "
                             "observation has no 'depth'; use that task (e.g. Gen3ReachAvoidDepth-v1)")
        return torch.cat([obs["image"], obs["depth"]], dim=1)

    def embed(self, obs: Obs) -> torch.Tensor:
        if self.encoder is None:
            return obs
        return torch.cat([self.encoder(self.pixels(obs)), obs["state"]], dim=1)

    def predict_obstacle(self, obs: Obs) -> torch.Tensor:
        """Fc2's estimate of the obstacle label (the position by default); the scalar model reads it from its input."""
        if self.encoder is None:
            return obs[:, : self.obstacle_dim]
        return self.aux_head(self.encoder(self.pixels(obs)))

    def aux_parameters(self) -> list[nn.Parameter]:
        """Encoder and auxiliary head: what the auxiliary MSE step updates."""
        if self.encoder is None:
            return []
        return [*self.encoder.parameters(), *self.aux_head.parameters()]

    def rl_parameters(self) -> list[nn.Parameter]:
        """Everything but the auxiliary head: what the RL loss updates."""
        aux_head = {id(p) for p in self.aux_head.parameters()} if self.aux_head is not None else set()
        return [p for p in self.parameters() if id(p) not in aux_head]


class Actor(_ObsNet):
    """[Fc1(image), state] -> Fc3 -> Fc4 -> Fc5 (tanh); the scalar model starts at Fc3 on its state vector."""

    def __init__(self, state_dim: int, action_dim: int, image_shape: list[int] | None = None, hidden_dim: int = 256,
                 feature_dim: int = 128, obstacle_dim: int = OBSTACLE_DIM, depth_channels: int = 0):
        super().__init__(state_dim, image_shape, feature_dim, obstacle_dim, depth_channels)
        self.fc3 = nn.Linear(self.obs_dim, hidden_dim)
        self.fc4 = nn.Linear(hidden_dim, hidden_dim)
        self.fc5 = nn.Linear(hidden_dim, action_dim)

    def forward(self, obs: Obs) -> torch.Tensor:
        return self._head(self.embed(obs))

    def preactivation(self, obs: Obs) -> torch.Tensor:
        """Fc5's output before the tanh (N, actions): ``self(obs)`` is its tanh."""
        return self._linear_head(self.embed(obs))

    def _linear_head(self, x: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(self.fc3(x))
        x = F.leaky_relu(self.fc4(x))
        return self.fc5(x)

    def _head(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self._linear_head(x))

    def act_and_predict(self, obs: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        """``(self(obs), self.predict_obstacle(obs))`` with one pass of the encoder (what a supervised step needs)."""
        if self.encoder is None:
            return self(obs), obs[:, : self.obstacle_dim]
        features = self.encoder(self.pixels(obs))
        return self._head(torch.cat([features, obs["state"]], dim=1)), self.aux_head(features)


class Critic(_ObsNet):
    """[Fc1(image), state, action] -> Fc3 -> Fc4 -> Fc5 (1, linear): Q(s, a) of shape (N,). With ``layer_norm``, a
    LayerNorm after Fc3 and Fc4 (before the activation; the critic of RLPD, Ball et al. 2023), which keeps Q bounded at
    high replay ratios; the dissertation's critic has none."""

    def __init__(self, state_dim: int, action_dim: int, image_shape: list[int] | None = None, hidden_dim: int = 256,
                 feature_dim: int = 128, obstacle_dim: int = OBSTACLE_DIM, layer_norm: bool = False,
                 depth_channels: int = 0):
        super().__init__(state_dim, image_shape, feature_dim, obstacle_dim, depth_channels)
        self.fc3 = nn.Linear(self.obs_dim + action_dim, hidden_dim)
        self.fc4 = nn.Linear(hidden_dim, hidden_dim)
        self.fc5 = nn.Linear(hidden_dim, 1)
        self.norm3, self.norm4 = ((nn.LayerNorm(hidden_dim), nn.LayerNorm(hidden_dim)) if layer_norm
                                  else (nn.Identity(), nn.Identity()))

    def forward(self, obs: Obs, action: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(self.norm3(self.fc3(torch.cat([self.embed(obs), action], dim=1))))
        x = F.leaky_relu(self.norm4(self.fc4(x)))
        return self.fc5(x).squeeze(-1)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def obs_to(obs: Any, device: torch.device | str) -> Obs:
    """An observation (tensor, array, or dict of them) as tensors on ``device``."""
    if isinstance(obs, dict):
        return {k: torch.as_tensor(v, device=device) for k, v in obs.items()}
    return torch.as_tensor(obs, device=device)
