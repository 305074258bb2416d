"""The replay buffer of baselines/td3.py, the n-step returns that feed it, and the labelled states of baselines/dagger.py.

``ReplayBuffer`` is a preallocated ring of transitions sized from the environment's spaces (images stay uint8:
8,430 bytes per visual transition, 262 per scalar one); it saves to and restores from an uncompressed ``.npz`` for
resuming. ``NStepReturns`` turns the one-step transitions of N environments into n-step ones, each exactly once.
``LabelledStates`` is the same kind of ring for DAgger's aggregate dataset: observations with the expert's action and
the obstacle position (4,213 bytes per visual state).
"""

from __future__ import annotations

import collections
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from ms_visavoid.policies.networks import OBSTACLE_DIM, Obs


class Batch(NamedTuple):
    obs: Obs
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: Obs
    done: torch.Tensor
    """1.0 where the target must not bootstrap"""
    obstacle_pos: torch.Tensor
    """the auxiliary label of obs"""
    next_obstacle_pos: torch.Tensor
    n_steps: torch.Tensor | None = None
    """rewards summed in ``reward`` (the target discounts by gamma^n_steps); None: 1"""


def space_model(observation_space: gym.Space) -> str:
    """"visual" for the image + state dict observation, "scalar" for the state vector."""
    return "visual" if isinstance(observation_space, gym.spaces.Dict) else "scalar"


def replay_fields(observation_space: gym.Space, action_space: gym.Space,
                  label_dim: int = OBSTACLE_DIM) -> dict[str, tuple[tuple[int, ...], type]]:
    """Name -> (per-transition shape, dtype) of every replay array; images stay uint8; the obstacle label has
    ``label_dim`` values (the obstacle position by default)."""
    if isinstance(observation_space, gym.spaces.Dict):
        obs = {k: (tuple(space.shape), space.dtype) for k, space in observation_space.items()}
    else:
        obs = {"state": (tuple(observation_space.shape), np.float32)}
    fields = {f"{prefix}_{k}": spec for prefix in ("obs", "next_obs") for k, spec in obs.items()}
    fields.update(action=(tuple(action_space.shape), np.float32), reward=((), np.float32), done=((), np.bool_),
                  obstacle_pos=((label_dim,), np.float32), next_obstacle_pos=((label_dim,), np.float32),
                  n_steps=((), np.uint8))
    return fields


def replay_memory_bytes(buffer_size: int, observation_space: gym.Space, action_space: gym.Space,
                        label_dim: int = OBSTACLE_DIM) -> int:
    """Bytes of a full replay buffer (labels of ``label_dim`` values)."""
    fields = replay_fields(observation_space, action_space, label_dim).values()
    return buffer_size * sum(math.prod(shape) * np.dtype(dtype).itemsize for shape, dtype in fields)


def _numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class _Ring:
    """Preallocated named arrays of ``capacity`` rows, filled as a ring (the oldest overwritten once full), saved to and
    restored from an uncompressed ``.npz``."""

    def __init__(self, capacity: int, model: str, fields: dict[str, tuple[tuple[int, ...], type]]):
        self.capacity, self.model = capacity, model
        self.data = {k: np.zeros((capacity, *shape), dtype=dtype) for k, (shape, dtype) in fields.items()}
        self.pos = 0
        self.size = 0

    def _split(self, prefix: str, obs: Obs) -> dict[str, Any]:
        parts = obs if isinstance(obs, dict) else {"state": obs}
        return {f"{prefix}_{k}": v for k, v in parts.items()}

    def _join(self, prefix: str, t: dict[str, torch.Tensor]) -> Obs:
        if self.model == "scalar":
            return t[f"{prefix}_state"]
        start = f"{prefix}_"
        return {k[len(start):]: v for k, v in t.items() if k.startswith(start)}  # image (, depth), state

    def _put(self, rows: dict[str, Any]) -> None:
        n = len(next(iter(rows.values())))
        if n > self.capacity:
            raise ValueError(f"cannot add {n} rows at once to a store of {self.capacity}")
        idx = (self.pos + np.arange(n)) % self.capacity
        for k, v in rows.items():
            self.data[k][idx] = _numpy(v)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def _draw(self, batch_size: int, generator: np.random.Generator, device: torch.device | str) -> dict[str, torch.Tensor]:
        if self.size == 0:
            raise ValueError(f"cannot sample from an empty {type(self).__name__}")
        idx = generator.integers(0, self.size, size=batch_size)
        return {k: torch.from_numpy(v[idx]).to(device) for k, v in self.data.items()}

    def save(self, path: Path, step: int) -> None:
        """Write the filled part to ``path`` (an .npz, uncompressed), atomically."""
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array([self.capacity, self.pos, self.size, step]), model=np.array(self.model),
                     **{k: v[: self.size] for k, v in self.data.items()})
        os.replace(tmp, path)

    def load(self, path: Path) -> int:
        """Restore from ``save``'s file; returns the global step it was saved at."""
        try:
            with np.load(path) as f:
                capacity, pos, size, step = (int(x) for x in f["meta"])
                model = str(f["model"])
                if (model, capacity) != (self.model, self.capacity):
                    raise ValueError(f"it holds a {model} store of {capacity}; this run needs {self.model}, {self.capacity}")
                for k in self.data:
                    if k == "n_steps" and k not in f:  # saved before n-step returns: all one-step
                        self.data[k][:size] = 1
                    else:
                        self.data[k][:size] = f[k]
        except Exception as e:
            raise ValueError(f"{path}: cannot restore the {type(self).__name__} ({e}); delete the file to resume with "
                             "an empty one") from e
        self.pos, self.size = pos, size
        return step


class ReplayBuffer(_Ring):
    """Preallocated ring of transitions; the oldest are overwritten once ``capacity`` is reached. Each keeps the
    obstacle label of its state and of the next (``label_dim`` values: the obstacle position by default; the task's
    ``obstacle_label``), stored as ``obstacle_pos`` / ``next_obstacle_pos``."""

    def __init__(self, capacity: int, observation_space: gym.Space, action_space: gym.Space,
                 label_dim: int = OBSTACLE_DIM):
        super().__init__(capacity, space_model(observation_space),
                         replay_fields(observation_space, action_space, label_dim))

    def add(self, obs: Obs, action, reward, next_obs: Obs, done, obstacle_pos, next_obstacle_pos, n_steps=None) -> None:
        n = len(reward)
        self._put({**self._split("obs", obs), **self._split("next_obs", next_obs), "action": action, "reward": reward,
                   "done": done, "obstacle_pos": obstacle_pos, "next_obstacle_pos": next_obstacle_pos,
                   "n_steps": np.ones(n, np.uint8) if n_steps is None else n_steps})

    def sample(self, batch_size: int, generator: np.random.Generator, device: torch.device | str = "cpu") -> Batch:
        t = self._draw(batch_size, generator, device)
        return Batch(self._join("obs", t), t["action"], t["reward"], self._join("next_obs", t), t["done"].float(),
                     t["obstacle_pos"], t["next_obstacle_pos"], t["n_steps"])


class LabelledStates(_Ring):
    """DAgger's aggregate dataset: visited observations, each with the teacher's action for it and the obstacle label
    (the auxiliary head's target, ``label_dim`` values: the obstacle position by default), stored as ``obstacle_pos``."""

    def __init__(self, capacity: int, observation_space: gym.Space, action_space: gym.Space,
                 label_dim: int = OBSTACLE_DIM):
        fields = {k: v for k, v in replay_fields(observation_space, action_space, label_dim).items()
                  if k.startswith("obs_") or k in ("action", "obstacle_pos")}
        super().__init__(capacity, space_model(observation_space), fields)

    def add(self, obs: Obs, expert_action, obstacle_pos) -> None:
        self._put({**self._split("obs", obs), "action": expert_action, "obstacle_pos": obstacle_pos})

    def sample(self, batch_size: int, generator: np.random.Generator,
               device: torch.device | str = "cpu") -> tuple[Obs, torch.Tensor, torch.Tensor]:
        """(observations, teacher actions, obstacle labels) of ``batch_size`` rows drawn uniformly."""
        t = self._draw(batch_size, generator, device)
        return self._join("obs", t), t["action"], t["obstacle_pos"]


class NStepReturns:
    """Turns the one-step transitions of N environments into n-step ones, each exactly once, n - 1 steps late.

    The transition from step t gets R = sum_{k<m} gamma^k r_{t+k}, the observation (and done flag) after step
    t + m - 1 and ``n_steps`` m, where m = n unless the episode ends first (then m counts the steps to its end).
    n = 1 passes transitions through unchanged. The last n - 1 steps of a run (or of a segment, on resume) are not
    stored.
    """

    def __init__(self, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.window: collections.deque = collections.deque(maxlen=n)

    def push(self, obs: Obs, action, reward, next_obs: Obs, done, ended, label, next_label) -> tuple | None:
        """One step of every environment (``ended``: terminated or truncated); returns ``ReplayBuffer.add``'s
        arguments for the transitions of step t - n + 1, or None while fewer than n steps are held."""
        self.window.append((obs, action, reward, next_obs, done, ended, label, next_label))
        if len(self.window) < self.n:
            return None
        obs0, action0, _, last_obs, last_done, _, label0, last_label = self.window[0]
        ret, steps = torch.zeros_like(reward), torch.zeros(len(reward), dtype=torch.uint8)
        alive = torch.ones(len(reward), dtype=torch.bool)
        for k, (_, _, r, n_obs, d, e, _, n_label) in enumerate(self.window):
            ret = ret + alive * self.gamma**k * r
            steps += alive
            last_obs = replace_rows(last_obs, n_obs, alive)
            last_done = torch.where(alive, d, last_done)
            last_label = torch.where(alive[:, None], n_label, last_label)
            alive = alive & ~e
        return obs0, action0, ret, last_obs, last_done, label0, last_label, steps


def concat_batches(*batches: Batch) -> Batch:
    """One batch of the rows of ``batches``, in order (a batch drawn from two buffers: RLPD's symmetric sampling)."""
    def cat(values: list) -> Any:
        if isinstance(values[0], dict):
            return {k: torch.cat([v[k] for v in values]) for k in values[0]}
        return torch.cat(values)

    return Batch(*(cat(list(values)) for values in zip(*batches, strict=True)))


def replace_rows(obs: Obs, final_obs: Obs, rows: torch.Tensor) -> Obs:
    """``obs`` with the rows ``rows`` (bool) replaced by those of ``final_obs``."""
    if isinstance(obs, dict):
        return {k: replace_rows(v, final_obs[k], rows) for k, v in obs.items()}
    out = obs.clone()
    out[rows] = final_obs[rows]
    return out
