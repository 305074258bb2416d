"""What several test files share: a toy vector environment with the task's contract, batches, small agents."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from ms_visavoid.baselines.replay import Batch, ReplayBuffer
from ms_visavoid.baselines.td3 import TD3
from ms_visavoid.policies.networks import Actor, Critic, net_kwargs
from ms_visavoid.spec import single_observation_space

ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)


def spaces(model: str) -> tuple[gym.Space, gym.Space]:
    """One environment's observation and action spaces for ``model``, as the task's."""
    return single_observation_space(model), ACTION_SPACE


class FakeVecEnv:
    """ms_visavoid.vector's interface on a toy task: move a point towards (0.5, 0.5, 0.5).

    Auto-resets; ``info["final_observation"]`` / ``info["final_info"]`` hold every row's terminal step; the image
    shows the obstacle as a grey square. With ``lengths``, row i's episodes end (terminated) after lengths[i] steps,
    successes on even rows only; otherwise they terminate near the goal or are truncated after ``max_steps``.
    """

    def __init__(self, num_envs, model, seed=0, max_steps=6, lengths=None, crash_after=None):
        self.num_envs, self.model, self.seed, self.max_steps = num_envs, model, seed, max_steps
        self.single_observation_space, self.single_action_space = spaces(model)
        self.lengths = None if lengths is None else torch.as_tensor(lengths)
        self.crash_after, self.steps, self.closed = crash_after, 0, False
        self.replay_calls: list[tuple[list[int], float]] = []
        """``set_replay_scenes``' arguments, in order (the fake plays fresh scenes whatever it is given)"""

    def _new(self, rows):
        k = int(rows.sum())
        self.obstacle[rows] = torch.rand(k, 3, generator=self.gen)
        self.pos[rows] = torch.rand(k, 3, generator=self.gen)
        self.t[rows], self.ret[rows] = 0, 0.0

    def _obs(self):
        state = torch.zeros(self.num_envs, 23)
        state[:, :3], state[:, 3] = self.pos, self.t.float() / self.max_steps
        if self.model == "scalar":
            return torch.cat([self.obstacle, state], dim=1)
        image = torch.zeros(self.num_envs, 1, 64, 64, dtype=torch.uint8)
        for i, (x, y) in enumerate((self.obstacle[:, :2] * 60).long().tolist()):
            image[i, 0, y : y + 4, x : x + 4] = 85
        return {"image": image, "state": state}

    def reset(self, seed=None):
        self.seed = self.seed if seed is None else seed
        self.gen = torch.Generator().manual_seed(self.seed)
        n = self.num_envs
        self.obstacle, self.pos = torch.zeros(n, 3), torch.zeros(n, 3)
        self.t, self.ret = torch.zeros(n, dtype=torch.int64), torch.zeros(n)
        self.episode_seed = self.seed + torch.arange(n)  # row i's k-th episode: seed + i + k * n, as ms_visavoid.vector
        self._new(torch.ones(n, dtype=torch.bool))
        return self._obs(), {"obstacle_pos": self.obstacle.clone(), "obstacle_label": self.obstacle.clone()}

    def step(self, action):
        assert action.shape == (self.num_envs, 6) and action.dtype == torch.float32
        assert action.abs().max() <= 1.0
        self.steps += 1
        if self.crash_after is not None and self.steps > self.crash_after:
            raise RuntimeError("simulated kill")
        self.pos = self.pos + 0.1 * action[:, :3]
        self.t += 1
        dist = torch.linalg.norm(self.pos - 0.5, dim=1)
        reward = -dist
        self.ret += reward
        if self.lengths is not None:
            terminated = self.t >= self.lengths
            success = terminated & (torch.arange(self.num_envs) % 2 == 0)
        else:
            terminated = success = dist < 0.15
        truncated = (self.t >= self.max_steps) & ~terminated
        final_info = {"success": success, "fail": terminated & ~success, "obstacle_pos": self.obstacle.clone(),
                      "obstacle_label": self.obstacle.clone(),
                      "episode_return": self.ret.clone(), "episode_length": self.t.clone(),
                      "episode_seed": self.episode_seed.clone()}
        final_obs = self._obs()
        self._new(terminated | truncated)
        self.episode_seed[terminated | truncated] += self.num_envs
        info = {"final_observation": final_obs, "final_info": final_info, "obstacle_pos": self.obstacle.clone(),
                "obstacle_label": self.obstacle.clone()}
        return self._obs(), reward, terminated, truncated, info

    def set_replay_scenes(self, seeds, probability):
        self.replay_calls.append(([int(s) for s in seeds], probability))

    def step_async(self, action):
        self.pending = action

    def step_wait(self):
        action, self.pending = self.pending, None
        return self.step(action)

    def close(self):
        self.closed = True


def make_batch(model, n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obstacle = torch.rand(n, 3, generator=g)

    def obs():
        state = torch.randn(n, 23, generator=g)
        if model == "scalar":
            return torch.cat([obstacle, state], dim=1)
        image = torch.zeros(n, 1, 64, 64, dtype=torch.uint8)
        for i, (x, y) in enumerate((obstacle[:, :2] * 56).long().tolist()):
            image[i, 0, y : y + 8, x : x + 8] = 85
        return {"image": image, "state": state}

    done = (torch.arange(n) % 3 == 0).float()
    return Batch(obs(), torch.rand(n, 6, generator=g) * 2 - 1, torch.randn(n, generator=g), obs(), done,
                     obstacle, obstacle.clone())


def tiny_agent(model, **kwargs):
    torch.manual_seed(0)
    return TD3(*spaces(model), hidden_dim=16, feature_dim=8, **kwargs)


def make_actor(model, **kwargs) -> Actor:
    """The dissertation's actor for ``model``'s spaces."""
    return Actor(**net_kwargs(*spaces(model), **kwargs))


def make_critic(model, **kwargs) -> Critic:
    return Critic(**net_kwargs(*spaces(model), **kwargs))


def make_buffer(capacity, model) -> ReplayBuffer:
    return ReplayBuffer(capacity, *spaces(model))


def params(net):
    return [p.detach().clone() for p in net.parameters()]


def same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
