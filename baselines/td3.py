"""TD3 with feature augmentation for Gen3ReachAvoid-v1: the dissertation's agent, in one file (CleanRL style).

Read top to bottom: arguments, networks, replay buffer, the TD3 update, evaluation, checkpoints, the training loop.

- TD3 (Fujimoto et al., 2018): twin critics and the clipped double-Q target r + gamma (1 - done) min(Q1', Q2');
  target policy smoothing (noise N(0, policy_noise) clipped to +-noise_clip, action clamped to [-1, 1]); the
  actor and the three target networks are updated every ``policy_frequency`` critic updates, targets by Polyak
  averaging with ``tau``. ``--n-step n`` (default 1) bootstraps after n discounted rewards instead of one.
- Feature augmentation (visual model): before every RL update, each network (actor, critic 1, critic 2) takes one
  Adam step on MSE(Fc2(Fc1(image)), obstacle position) over the sampled observations. That step changes only the
  network's encoder (Conv1, Conv2, Fc1) and auxiliary head (Fc2); each network has its own auxiliary optimiser
  (lr ``aux_lr``), separate from its RL optimiser, which trains the encoder and Fc3-Fc5 (never Fc2).
- Warm-up: ``learning_starts`` transitions with uniform random actions; then the actor plus N(0,
  exploration_noise), clipped to [-1, 1]. ``replay_ratio`` updates per collected transition, fractions carried.

Deliberate differences from the original code (fpadula/visualcollisionarm):

- time limits bootstrap (``--bootstrap-on-truncation``, on by default); the original marks them terminal;
- Adam 1e-4 for actor and critic (the dissertation's table); the original code's configs used 3e-4;
- evaluation scores a fixed set of episodes (see ``evaluate_policy``), not the first ones to finish.

Run directory (``--run-dir``, default ``runs/td3_{model}_s{seed}``): ``latest.pt`` (every ``checkpoint_freq``
steps and at the end), ``replay.npz`` (the replay buffer, saved beside latest.pt), ``best.pt`` (best evaluation mean
return), ``log.jsonl`` (one line per evaluation and every ``log_freq`` steps), ``curves.png`` (at the end). All files
are written to a temporary name and renamed, so a kill never leaves a half-written one. Every checkpoint lists the
run's segments (start and each resume: step, commit, machine, command line). ``export_policy`` (CLI:
baselines/export_policy.py) keeps only the actor and that provenance: the small file shipped in baselines/policies/.

Resume: ``--resume`` loads latest.pt and replay.npz and continues with the saved hyper-parameters, except those
given again on the command line (e.g. a larger ``--total-timesteps``). The environments are reset, so the episodes
in flight at the kill are dropped, as is everything collected after the last checkpoint; log lines past the
checkpoint's step are removed. Without a latest.pt, ``--resume`` starts a fresh run.

    python baselines/td3.py --model scalar --total-timesteps 2000000 --seed 0
    python baselines/td3.py --model visual --run-dir runs/visual_s0 --resume
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import json
import math
import os
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from tqdm import tqdm

STATE_DIM = {"visual": 23, "scalar": 26}
"""State-vector length: 23 values beside the image (visual); 26 with the obstacle position first (scalar). A copy of
ms_visavoid.wrappers.STATE_DIM, so that this file loads without ManiSkill; tests/test_td3_smoke.py checks they agree."""
IMAGE_SHAPE = (1, 64, 64)
ACTION_DIM = 6
OBSTACLE_DIM = 3
CHECKPOINT_FORMAT = "ms_visavoid.td3/1"
Obs = torch.Tensor | dict[str, torch.Tensor]


@dataclass
class Args:
    model: Literal["visual", "scalar"] = "visual"
    """visual: segmented 64x64 image + 23-value state, CNN with auxiliary head; scalar: 26 values, obstacle position first"""
    seed: int = 0
    """seed of torch, numpy, python random and the training environments (the dissertation used 0-4)"""
    total_timesteps: int = 5_000_000
    """environment transitions to collect, all environments together"""
    num_envs: int = 25
    """parallel training environments, one shared policy"""
    num_workers: int = 2
    """CPU worker processes stepping the environments, independent of num_envs (0: this process)"""
    run_dir: Path | None = None
    """checkpoints and logs; default runs/td3_{model}_s{seed}"""
    resume: bool = False
    """continue from run_dir/latest.pt and replay.npz, with the saved hyper-parameters unless given again"""
    checkpoint_freq: int = 250_000
    """steps between saves of latest.pt and replay.npz (also saved at the end)"""
    eval_freq: int = 50_000
    """steps between evaluations (one more at the end if the last step was not evaluated)"""
    eval_episodes: int = 100
    """episodes per evaluation, deterministic actions, on min(eval_episodes, num_envs) separate environments"""
    eval_seed_offset: int = 1_500_000_000
    """every evaluation resets its environments with seed + eval_seed_offset: the same episodes each time, far from
    the training seeds and from eval/evaluate.py's (10^9 + ...), so best.pt is not chosen on the reported episodes"""
    num_obstacles: int = 1
    """obstacles per scene (0: the easy variant used by the learning test)"""
    log_freq: int = 10_000
    """steps between loss lines in log.jsonl"""
    buffer_size: int = 200_000
    """replay buffer capacity in transitions"""
    learning_starts: int = 25_000
    """transitions collected with uniform random actions before the first update"""
    replay_ratio: float = 0.04
    """gradient updates per collected transition (0.04: one per 25); fractions carry over"""
    batch_size: int = 128
    """transitions per gradient update"""
    gamma: float = 0.99
    """discount factor"""
    n_step: int = 1
    """n-step returns: the critic's target sums n discounted rewards before bootstrapping, cut at episode ends
    (1: one-step TD3, the dissertation's)"""
    tau: float = 0.005
    """Polyak factor of the target networks: target <- tau * online + (1 - tau) * target"""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor (the dissertation's table; the original code's configs used 3e-4)"""
    critic_lr: float = 1e-4
    """Adam learning rate of the twin critics (the dissertation's table; the original code's configs used 3e-4)"""
    aux_lr: float | None = None
    """Adam learning rate of the auxiliary obstacle-position steps; None: critic_lr"""
    exploration_noise: float = 0.2
    """std of the Gaussian noise added to the actor's actions while collecting"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.5
    """the target policy smoothing noise is clipped to +-noise_clip"""
    policy_frequency: int = 2
    """critic updates per actor (and target) update"""
    bootstrap_on_truncation: bool = True
    """bootstrap at time limits (done = terminated); False: done = terminated | truncated, as the original code"""
    device: str = "auto"
    """torch device of the networks: auto (cuda if available), cpu, cuda, cuda:1, ..."""
    torch_threads: int = 0
    """torch CPU threads in this process (0: PyTorch's default)"""


def resolve_args(args: Args) -> Args:
    """Fill in the default run directory and reject values the loop cannot run with."""
    run_dir = args.run_dir if args.run_dir is not None else Path(f"runs/td3_{args.model}_s{args.seed}")
    args = dataclasses.replace(args, run_dir=Path(run_dir))
    positive = ("total_timesteps", "num_envs", "checkpoint_freq", "eval_freq", "eval_episodes", "log_freq",
                "buffer_size", "batch_size", "policy_frequency", "n_step")
    for name in positive:
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.n_step > 255:
        raise ValueError(f"--n-step must be <= 255 (the replay buffer stores it as uint8), got {args.n_step}")
    if args.replay_ratio <= 0 or args.num_envs > args.buffer_size or args.model not in STATE_DIM:
        raise ValueError(f"need replay_ratio > 0, num_envs <= buffer_size and model in {list(STATE_DIM)}: {args}")
    return args


def args_to_dict(args: Args) -> dict[str, Any]:
    return {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(args).items()}


def args_from_dict(saved: dict[str, Any]) -> Args:
    names = {f.name for f in dataclasses.fields(Args)}
    kwargs = {k: v for k, v in saved.items() if k in names}
    if kwargs.get("run_dir") is not None:
        kwargs["run_dir"] = Path(kwargs["run_dir"])
    return Args(**kwargs)


# ------------------------------------------------------------------------------------------------ networks
class ObstacleEncoder(nn.Module):
    """Conv1 (16, 4x4, stride 4) -> Conv2 (32, 4x4, stride 2) -> Fc1 (linear): uint8 (N, 1, 64, 64) to (N, feature_dim)."""

    def __init__(self, feature_dim: int = 128):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 16, kernel_size=4, stride=4)  # 64 -> 16
        self.conv2 = nn.Conv2d(16, 32, kernel_size=4, stride=2)  # 16 -> 7
        self.fc1 = nn.Linear(32 * 7 * 7, feature_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.float() / 255.0
        x = F.leaky_relu(self.conv1(x))
        x = F.leaky_relu(self.conv2(x))
        return self.fc1(x.flatten(1))


class _ObsNet(nn.Module):
    """What actor and critic share in shape: the observation as Fc3's input, and the auxiliary head Fc2."""

    def __init__(self, model: str, feature_dim: int):
        super().__init__()
        if model not in STATE_DIM:
            raise ValueError(f"model must be 'visual' or 'scalar', got {model!r}")
        self.model = model
        if model == "visual":
            self.encoder = ObstacleEncoder(feature_dim)
            self.aux_head = nn.Linear(feature_dim, OBSTACLE_DIM)  # Fc2
            self.obs_dim = feature_dim + STATE_DIM["visual"]
        else:
            self.encoder = self.aux_head = None
            self.obs_dim = STATE_DIM["scalar"]

    def embed(self, obs: Obs) -> torch.Tensor:
        if self.encoder is None:
            return obs
        return torch.cat([self.encoder(obs["image"]), obs["state"]], dim=1)

    def predict_obstacle(self, obs: Obs) -> torch.Tensor:
        """Fc2's estimate of the obstacle position; the scalar model reads it from its input."""
        if self.encoder is None:
            return obs[:, :OBSTACLE_DIM]
        return self.aux_head(self.encoder(obs["image"]))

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
    """[Fc1(image), state] -> Fc3 -> Fc4 -> Fc5 (6, tanh); the scalar model starts at Fc3 on its 26 values."""

    def __init__(self, model: str = "visual", hidden_dim: int = 256, feature_dim: int = 128):
        super().__init__(model, feature_dim)
        self.fc3 = nn.Linear(self.obs_dim, hidden_dim)
        self.fc4 = nn.Linear(hidden_dim, hidden_dim)
        self.fc5 = nn.Linear(hidden_dim, ACTION_DIM)

    def forward(self, obs: Obs) -> torch.Tensor:
        x = F.leaky_relu(self.fc3(self.embed(obs)))
        x = F.leaky_relu(self.fc4(x))
        return torch.tanh(self.fc5(x))


class Critic(_ObsNet):
    """[Fc1(image), state, action] -> Fc3 -> Fc4 -> Fc5 (1, linear): Q(s, a) of shape (N,)."""

    def __init__(self, model: str = "visual", hidden_dim: int = 256, feature_dim: int = 128):
        super().__init__(model, feature_dim)
        self.fc3 = nn.Linear(self.obs_dim + ACTION_DIM, hidden_dim)
        self.fc4 = nn.Linear(hidden_dim, hidden_dim)
        self.fc5 = nn.Linear(hidden_dim, 1)

    def forward(self, obs: Obs, action: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(self.fc3(torch.cat([self.embed(obs), action], dim=1)))
        x = F.leaky_relu(self.fc4(x))
        return self.fc5(x).squeeze(-1)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def obs_to(obs: Any, device: torch.device | str) -> Obs:
    """An observation (tensor, array, or dict of them) as tensors on ``device``."""
    if isinstance(obs, dict):
        return {k: torch.as_tensor(v, device=device) for k, v in obs.items()}
    return torch.as_tensor(obs, device=device)


# ------------------------------------------------------------------------------------------------ replay buffer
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


def replay_fields(model: str) -> dict[str, tuple[tuple[int, ...], type]]:
    """Name -> (per-transition shape, dtype) of every replay array; images stay uint8."""
    obs = {"image": (IMAGE_SHAPE, np.uint8), "state": ((STATE_DIM["visual"],), np.float32)}
    if model == "scalar":
        obs = {"state": ((STATE_DIM["scalar"],), np.float32)}
    fields = {f"{prefix}_{k}": spec for prefix in ("obs", "next_obs") for k, spec in obs.items()}
    fields.update(action=((ACTION_DIM,), np.float32), reward=((), np.float32), done=((), np.bool_),
                  obstacle_pos=((OBSTACLE_DIM,), np.float32), next_obstacle_pos=((OBSTACLE_DIM,), np.float32),
                  n_steps=((), np.uint8))
    return fields


def replay_memory_bytes(buffer_size: int, model: str) -> int:
    """Bytes of a full replay buffer (visual: 8,430 per transition; scalar: 262)."""
    per_row = sum(math.prod(shape) * np.dtype(dtype).itemsize for shape, dtype in replay_fields(model).values())
    return buffer_size * per_row


def _numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class ReplayBuffer:
    """Preallocated ring of transitions; the oldest are overwritten once ``capacity`` is reached."""

    def __init__(self, capacity: int, model: str):
        self.capacity, self.model = capacity, model
        self.data = {k: np.zeros((capacity, *shape), dtype=dtype) for k, (shape, dtype) in replay_fields(model).items()}
        self.pos = 0
        self.size = 0

    def _split(self, prefix: str, obs: Obs) -> dict[str, Any]:
        parts = obs if isinstance(obs, dict) else {"state": obs}
        return {f"{prefix}_{k}": v for k, v in parts.items()}

    def _join(self, prefix: str, t: dict[str, torch.Tensor]) -> Obs:
        if self.model == "scalar":
            return t[f"{prefix}_state"]
        return {"image": t[f"{prefix}_image"], "state": t[f"{prefix}_state"]}

    def add(self, obs: Obs, action, reward, next_obs: Obs, done, obstacle_pos, next_obstacle_pos, n_steps=None) -> None:
        n = len(reward)
        rows = {**self._split("obs", obs), **self._split("next_obs", next_obs), "action": action, "reward": reward,
                "done": done, "obstacle_pos": obstacle_pos, "next_obstacle_pos": next_obstacle_pos,
                "n_steps": np.ones(n, np.uint8) if n_steps is None else n_steps}
        if n > self.capacity:
            raise ValueError(f"cannot add {n} transitions at once to a buffer of {self.capacity}")
        idx = (self.pos + np.arange(n)) % self.capacity
        for k, v in rows.items():
            self.data[k][idx] = _numpy(v)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: np.random.Generator, device: torch.device | str = "cpu") -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = generator.integers(0, self.size, size=batch_size)
        t = {k: torch.from_numpy(v[idx]).to(device) for k, v in self.data.items()}
        return Batch(self._join("obs", t), t["action"], t["reward"], self._join("next_obs", t), t["done"].float(),
                     t["obstacle_pos"], t["next_obstacle_pos"], t["n_steps"])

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
                    raise ValueError(f"it holds a {model} buffer of {capacity}; this run needs {self.model}, {self.capacity}")
                for k in self.data:
                    if k == "n_steps" and k not in f:  # saved before n-step returns: all one-step
                        self.data[k][:size] = 1
                    else:
                        self.data[k][:size] = f[k]
        except Exception as e:
            raise ValueError(f"{path}: cannot restore the replay buffer ({e}); delete the file to resume with an "
                             "empty buffer") from e
        self.pos, self.size = pos, size
        return step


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


def replace_rows(obs: Obs, final_obs: Obs, rows: torch.Tensor) -> Obs:
    """``obs`` with the rows ``rows`` (bool) replaced by those of ``final_obs``."""
    if isinstance(obs, dict):
        return {k: replace_rows(v, final_obs[k], rows) for k, v in obs.items()}
    out = obs.clone()
    out[rows] = final_obs[rows]
    return out


# ------------------------------------------------------------------------------------------------ TD3
def smoothed_target_action(action: torch.Tensor, policy_noise: float, noise_clip: float) -> torch.Tensor:
    """Target policy smoothing: a + clip(N(0, policy_noise), -noise_clip, noise_clip), clamped to [-1, 1]."""
    noise = (torch.randn_like(action) * policy_noise).clamp(-noise_clip, noise_clip)
    return (action + noise).clamp(-1.0, 1.0)


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Polyak averaging: target <- tau * online + (1 - tau) * target."""
    with torch.no_grad():
        for t, p in zip(target.parameters(), online.parameters(), strict=True):
            t.mul_(1.0 - tau).add_(p, alpha=tau)


class TD3:
    """Actor, twin critics, their targets and optimisers; ``update(batch)`` is one TD3 + auxiliary step."""

    def __init__(self, model: str = "visual", *, gamma: float = 0.99, tau: float = 0.005, policy_noise: float = 0.2,
                 noise_clip: float = 0.5, policy_frequency: int = 2, exploration_noise: float = 0.2,
                 actor_lr: float = 1e-4, critic_lr: float = 1e-4, aux_lr: float | None = None,
                 hidden_dim: int = 256, feature_dim: int = 128, device: torch.device | str = "cpu"):
        self.model, self.device = model, torch.device(device)
        self.gamma, self.tau, self.policy_noise, self.noise_clip = gamma, tau, policy_noise, noise_clip
        self.policy_frequency, self.exploration_noise = policy_frequency, exploration_noise
        self.net_kwargs = dict(model=model, hidden_dim=hidden_dim, feature_dim=feature_dim)
        self.actor = Actor(**self.net_kwargs).to(self.device)
        self.qf1 = Critic(**self.net_kwargs).to(self.device)
        self.qf2 = Critic(**self.net_kwargs).to(self.device)
        self.actor_target, self.qf1_target, self.qf2_target = (copy.deepcopy(n) for n in (self.actor, self.qf1, self.qf2))
        for net in (self.actor_target, self.qf1_target, self.qf2_target):
            net.requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.rl_parameters(), lr=actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.qf1.rl_parameters() + self.qf2.rl_parameters(), lr=critic_lr)
        aux_lr = critic_lr if aux_lr is None else aux_lr
        self.aux_optimizers = {name: torch.optim.Adam(getattr(self, name).aux_parameters(), lr=aux_lr)
                               for name in ("actor", "qf1", "qf2") if model == "visual"}
        self.num_updates = 0

    @classmethod
    def from_args(cls, args: Args, device: torch.device | str = "cpu") -> TD3:
        return cls(args.model, gamma=args.gamma, tau=args.tau, policy_noise=args.policy_noise, noise_clip=args.noise_clip,
                   policy_frequency=args.policy_frequency, exploration_noise=args.exploration_noise,
                   actor_lr=args.actor_lr, critic_lr=args.critic_lr, aux_lr=args.aux_lr, device=device)

    def networks(self) -> dict[str, nn.Module]:
        names = ("actor", "qf1", "qf2", "actor_target", "qf1_target", "qf2_target")
        return {name: getattr(self, name) for name in names}

    @torch.no_grad()
    def act(self, obs: Obs, deterministic: bool = False) -> torch.Tensor:
        """Actions (N, 6) in [-1, 1]; with exploration noise unless ``deterministic``."""
        action = self.actor(obs_to(obs, self.device))
        if not deterministic:
            action = (action + torch.randn_like(action) * self.exploration_noise).clamp(-1.0, 1.0)
        return action

    def aux_step(self, batch: Batch) -> dict[str, float]:
        """One MSE step per network between Fc2's output and the obstacle position (encoder and Fc2 only)."""
        losses = {}
        for name, optimizer in self.aux_optimizers.items():
            loss = F.mse_loss(getattr(self, name).predict_obstacle(batch.obs), batch.obstacle_pos)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses[f"aux_loss_{name}"] = loss.item()
        if losses:
            losses["aux_loss"] = sum(losses.values()) / len(losses)
        return losses

    @torch.no_grad()
    def critic_target(self, batch: Batch) -> torch.Tensor:
        """r + gamma^m (1 - done) min(Q1', Q2')(s', smoothed pi'(s')); m = batch.n_steps (1 unless n-step returns)."""
        next_action = smoothed_target_action(self.actor_target(batch.next_obs), self.policy_noise, self.noise_clip)
        q_next = torch.min(self.qf1_target(batch.next_obs, next_action), self.qf2_target(batch.next_obs, next_action))
        discount = self.gamma if batch.n_steps is None else self.gamma ** batch.n_steps.to(q_next.dtype)
        return batch.reward + discount * (1.0 - batch.done) * q_next

    def update(self, batch: Batch) -> dict[str, float]:
        self.num_updates += 1
        losses = self.aux_step(batch)
        target = self.critic_target(batch)
        q1, q2 = self.qf1(batch.obs, batch.action), self.qf2(batch.obs, batch.action)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        losses.update(critic_loss=critic_loss.item(), q1_mean=q1.mean().item(), q2_mean=q2.mean().item())

        if self.num_updates % self.policy_frequency == 0:
            self.qf1.requires_grad_(False)  # the actor's loss needs no critic gradients (a visual critic's are costly)
            actor_loss = -self.qf1(batch.obs, self.actor(batch.obs)).mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            self.qf1.requires_grad_(True)
            for online, target_net in ((self.actor, self.actor_target), (self.qf1, self.qf1_target),
                                       (self.qf2, self.qf2_target)):
                soft_update(target_net, online, self.tau)
            losses["actor_loss"] = actor_loss.item()
        return losses

    def state_dict(self) -> dict[str, Any]:
        return {**{name: net.state_dict() for name, net in self.networks().items()},
                "actor_optimizer": self.actor_optimizer.state_dict(), "critic_optimizer": self.critic_optimizer.state_dict(),
                "aux_optimizers": {k: o.state_dict() for k, o in self.aux_optimizers.items()},
                "num_updates": self.num_updates, "net_kwargs": dict(self.net_kwargs)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name, net in self.networks().items():
            net.load_state_dict(state[name])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        for k, optimizer in self.aux_optimizers.items():
            optimizer.load_state_dict(state["aux_optimizers"][k])
        self.num_updates = int(state["num_updates"])


# ------------------------------------------------------------------------------------------------ evaluation
def evaluate_policy(policy_fn: Callable[[Obs], torch.Tensor], envs: Any, episodes: int, seed: int | None = None) -> dict:
    """Play exactly ``episodes`` episodes with ``policy_fn`` (obs -> actions (N, 6); a ``Policy`` also scores its
    obstacle estimate: ``obstacle_error``, ``obstacle_error_xyz``), each counted once.

    The one evaluation path of the project, ``ms_visavoid.evaluation.evaluate``: row i of the ``n`` environments
    counts its first ceil((episodes - i) / n) episodes, which with ms_visavoid.vector's seeding are exactly the
    episodes seeded ``seed .. seed + episodes - 1``, whatever the policy. Rates are fractions in [0, 1]; the
    per-episode records are left out (this goes into log.jsonl).
    """
    from ms_visavoid.evaluation import PERCEPTION_KEYS, evaluate

    result = evaluate(policy_fn, envs, episodes, seed=seed)
    keys = ("success_rate", "episodic_reward", "episodic_reward_std", "episode_length", "fail_rate", "timeout_rate",
            "collision_obstacle_rate", "collision_workspace_rate", "collision_self_rate", "episodes", *PERCEPTION_KEYS)
    return {k: result[k] for k in keys if k in result}


# ------------------------------------------------------------------------------------------------ checkpoints
def atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint written by this file, loaded with ``weights_only`` (tensors and plain Python only)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint; pass a latest.pt or best.pt written by baselines/td3.py")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        reason = str(e).strip().split("\n")[0].split(". ")[0][:120]
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__}: {reason}). The file is damaged or not "
                         "a torch checkpoint: use the run's other checkpoint (best.pt / latest.pt) or train again.") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a TD3 checkpoint of baselines/td3.py (format {found!r}, expected "
                         f"{CHECKPOINT_FORMAT!r}); pass a latest.pt or best.pt from a td3.py run directory.")
    return ckpt


class Policy:
    """An actor's deterministic actions and obstacle estimate, without gradients (a loaded checkpoint's, or the
    training actor's in the in-training evaluation)."""

    def __init__(self, actor: Actor, device: torch.device | str = "cpu"):
        self.actor, self.device, self.model = actor, torch.device(device), actor.model

    @torch.no_grad()
    def __call__(self, obs: Any) -> torch.Tensor:
        return self.actor(obs_to(obs, self.device))

    @torch.no_grad()
    def predict_obstacle(self, obs: Any) -> torch.Tensor:
        """(N, 3): the actor's auxiliary head (visual), or the obstacle position the scalar observation holds."""
        return self.actor.predict_obstacle(obs_to(obs, self.device))


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> Policy:
    ckpt = load_checkpoint(path)
    try:
        actor = Actor(**ckpt["net_kwargs"])
        actor.load_state_dict(ckpt["actor"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: the actor cannot be rebuilt from this checkpoint ({type(e).__name__}: {e}); "
                         "it was written by an incompatible version of baselines/td3.py: train again.") from e
    return Policy(actor.eval().to(device), device)


POLICY_KEYS = ("format", "args", "model", "net_kwargs", "actor", "global_step", "wall_time", "num_updates",
               "eval_history", "segments")
"""What ``export_policy`` keeps of a checkpoint: the actor and its provenance (no critics, optimisers or RNG)."""


def export_policy(checkpoint: str | Path, out: str | Path, segments: list[dict] | None = None) -> dict[str, Any]:
    """Write the actor of a training checkpoint (and how it was trained) to ``out``, small enough to ship.

    The file is read by ``load_policy`` (and so by eval/evaluate.py) like the checkpoint itself; it cannot resume
    training. ``segments``: the provenance to store where the checkpoint has none (one written before this file
    recorded it), so that exporting the shipped file again keeps it. Returns what was written.
    """
    ckpt = load_checkpoint(checkpoint)
    missing = [k for k in POLICY_KEYS if k not in ckpt and k != "segments"]
    if missing:
        raise ValueError(f"{checkpoint}: not a training checkpoint of baselines/td3.py (missing {missing})")
    policy = {k: ckpt[k] for k in POLICY_KEYS if k in ckpt}
    policy["source"] = ckpt.get("source", str(checkpoint))  # re-exporting a shipped file keeps its origin
    if not policy.get("segments") and segments:
        policy["segments"] = segments
    atomic_torch_save(policy, Path(out))
    return policy


@dataclass
class TrainState:
    """The loop's counters, saved in every checkpoint."""

    global_step: int = 0
    update_fraction: float = 0.0
    wall_time: float = 0.0
    best_return: float = -math.inf
    last_eval_step: int = -1
    eval_history: list[dict] = field(default_factory=list)
    segments: list[dict] = field(default_factory=list)
    """one entry per start or resume: step, commit, command, machine (what a model card needs)"""


def machine_info(device: torch.device) -> str:
    """CPU model and core count (and the GPU, if training on one), torch version."""
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = f"{cpu}, {os.cpu_count()} cores"
    if device.type == "cuda":
        info += f", {torch.cuda.get_device_name(device)}"
    return f"{info}; torch {torch.__version__}"


def rng_state(replay_rng: np.random.Generator) -> dict[str, Any]:
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "numpy": (kind, keys.tolist(), pos, has_gauss, gauss),
             "python": random.getstate(), "replay": replay_rng.bit_generator.state}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any], replay_rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, gauss))
    random.setstate(state["python"])
    replay_rng.bit_generator.state = state["replay"]
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_payload(args: Args, agent: TD3, state: TrainState, replay_rng: np.random.Generator) -> dict[str, Any]:
    return {"format": CHECKPOINT_FORMAT, "args": args_to_dict(args), "model": args.model, **agent.state_dict(),
            **dataclasses.asdict(state), "rng": rng_state(replay_rng), "replay_file": "replay.npz"}


def save_latest(run_dir: Path, args: Args, agent: TD3, state: TrainState, buffer: ReplayBuffer, rng: np.random.Generator):
    """replay.npz first, then latest.pt (a kill between the two leaves a buffer a little ahead: harmless)."""
    buffer.save(run_dir / "replay.npz", state.global_step)
    atomic_torch_save(checkpoint_payload(args, agent, state, rng), run_dir / "latest.pt")


def restore(run_dir: Path, args: Args, agent: TD3, buffer: ReplayBuffer, rng: np.random.Generator) -> TrainState:
    path = run_dir / "latest.pt"
    ckpt = load_checkpoint(path)
    saved = ckpt["args"]
    for name in ("model", "buffer_size"):
        if saved[name] != getattr(args, name):
            raise ValueError(f"{path} was trained with --{name.replace('_', '-')} {saved[name]}, not {getattr(args, name)}; "
                             "resume with the same value or choose another --run-dir.")
    changed = {k: (saved[k], v) for k, v in args_to_dict(args).items() if k in saved and saved[k] != v and k != "resume"}
    if changed:
        print(f"resume: changed since the checkpoint (saved, now): {changed}")
    agent.load_state_dict(ckpt)
    set_rng_state(ckpt["rng"], rng)
    defaults = TrainState()
    state = TrainState(**{f.name: ckpt.get(f.name, getattr(defaults, f.name)) for f in dataclasses.fields(TrainState)})
    replay = run_dir / ckpt["replay_file"]
    if replay.is_file():
        step = buffer.load(replay)
        if step != state.global_step:
            print(f"resume: {replay} was saved at step {step}, latest.pt at {state.global_step}; using it anyway")
    else:
        print(f"resume: no {replay}; continuing with an empty replay buffer")
    print(f"resume: step {state.global_step:,}, {agent.num_updates:,} updates, {buffer.size:,} transitions")
    return state


# ------------------------------------------------------------------------------------------------ logging
def log_line(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def read_log(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_log(path: Path, step: int) -> None:
    """Drop the lines written after the checkpoint at ``step`` (they will be written again)."""
    records = [r for r in read_log(path) if r["step"] <= step]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    os.replace(tmp, path)


def plot_curves(log_path: Path, png_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_log(log_path)
    evals = [r for r in records if r["kind"] == "eval"]
    train = [r for r in records if r["kind"] == "train" and r.get("aux_loss") is not None]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    panels = [("success_rate", "success rate (%)", 100.0), ("episodic_reward", "episodic reward", 1.0),
              ("episode_length", "episode length", 1.0)]
    for ax, (key, title, scale) in zip(axes.flat, panels, strict=False):
        ax.plot([r["step"] for r in evals], [r[key] * scale for r in evals], marker=".")
        ax.set_title(title)
    ax = axes.flat[3]
    if train:
        ax.plot([r["step"] for r in train], [r["aux_loss"] for r in train])
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no auxiliary head (scalar model)", ha="center", va="center", transform=ax.transAxes)
    ax.set_title("auxiliary loss (obstacle position MSE)")
    for ax in axes[1]:
        ax.set_xlabel("environment steps")
    fig.tight_layout()
    tmp = png_path.with_name(f".{png_path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, png_path)


class Means:
    """Running means of logged values since the last ``pop``."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, values: dict[str, float]) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
            self.counts[k] = self.counts.get(k, 0) + 1

    def pop(self) -> dict[str, float]:
        means = {k: self.sums[k] / self.counts[k] for k in self.sums}
        self.sums, self.counts = {}, {}
        return means


# ------------------------------------------------------------------------------------------------ training loop
EnvFn = Callable[[Args, int, int], Any]


def make_envs(args: Args, num_envs: int, seed: int):
    from ms_visavoid.vector import make_vec_env

    return make_vec_env(num_envs, args.model, seed=seed, num_workers=args.num_workers,
                        task_kwargs=dict(num_obstacles=args.num_obstacles))


def collect_step(envs, obs: Obs, label: torch.Tensor, agent: TD3, buffer: ReplayBuffer, nstep: NStepReturns,
                 args: Args, global_step: int, stats: Means) -> tuple[Obs, torch.Tensor]:
    """One step of every environment, stored in the buffer (through ``nstep``); returns the next observation and its
    label."""
    if global_step < args.learning_starts:
        action = torch.rand((envs.num_envs, ACTION_DIM)) * 2.0 - 1.0
    else:
        action = agent.act(obs).cpu()
    next_obs, reward, terminated, truncated, info = envs.step(action)
    ended = terminated | truncated
    final = info["final_info"]
    real_next_obs = replace_rows(next_obs, info["final_observation"], ended)
    next_label = torch.where(ended[:, None], final["obstacle_pos"], info["obstacle_pos"])
    done = terminated if args.bootstrap_on_truncation else ended
    transitions = nstep.push(obs, action, reward, real_next_obs, done, ended, label, next_label)
    if transitions is not None:
        buffer.add(*transitions)
    for i in ended.nonzero().flatten().tolist():
        stats.add({"train_return": final["episode_return"][i], "train_success": final["success"][i]})
    return next_obs, info["obstacle_pos"]


def next_after(step: int, freq: int) -> int:
    """The first multiple of ``freq`` after ``step``."""
    return (step // freq + 1) * freq


def train_loop(args: Args, agent: TD3, buffer: ReplayBuffer, rng: np.random.Generator, state: TrainState,
               envs, eval_envs, train_seed: int) -> None:
    run_dir, log_path, n = args.run_dir, args.run_dir / "log.jsonl", envs.num_envs
    next_log, next_eval, next_ckpt = (next_after(state.global_step, freq)
                                      for freq in (args.log_freq, args.eval_freq, args.checkpoint_freq))
    stats, start, wall0, step0 = Means(), time.time(), state.wall_time, state.global_step
    nstep = NStepReturns(args.n_step, args.gamma)

    def evaluate() -> None:
        result = evaluate_policy(Policy(agent.actor, agent.device), eval_envs, args.eval_episodes,
                                 seed=args.seed + args.eval_seed_offset)
        record = {"kind": "eval", "step": state.global_step, "wall_time": state.wall_time, "time": time.time(), **result}
        state.eval_history.append(record)
        state.last_eval_step = state.global_step
        log_line(log_path, record)
        if result["episodic_reward"] > state.best_return:
            state.best_return = result["episodic_reward"]
            atomic_torch_save(checkpoint_payload(args, agent, state, rng), run_dir / "best.pt")
        pbar.write(f"step {state.global_step:,}: success {result['success_rate']:.0%}, "
                   f"return {result['episodic_reward']:.2f}, length {result['episode_length']:.1f}")

    pbar = tqdm(total=args.total_timesteps, initial=state.global_step, unit="step", dynamic_ncols=True)
    obs, info = envs.reset(seed=train_seed)
    label = info["obstacle_pos"]
    while state.global_step < args.total_timesteps:
        obs, label = collect_step(envs, obs, label, agent, buffer, nstep, args, state.global_step, stats)
        state.global_step += n
        if state.global_step >= args.learning_starts and buffer.size >= args.batch_size:
            state.update_fraction += args.replay_ratio * n
            while state.update_fraction >= 1.0:
                stats.add(agent.update(buffer.sample(args.batch_size, rng, agent.device)))
                state.update_fraction -= 1.0
        state.wall_time = wall0 + time.time() - start
        sps = (state.global_step - step0) / max(time.time() - start, 1e-9)
        if state.global_step >= next_log:
            log_line(log_path, {"kind": "train", "step": state.global_step, "wall_time": state.wall_time, "sps": sps,
                                "num_updates": agent.num_updates, **stats.pop()})
            next_log = next_after(state.global_step, args.log_freq)
        if state.global_step >= next_eval:
            evaluate()
            next_eval = next_after(state.global_step, args.eval_freq)
        if state.global_step >= next_ckpt:
            save_latest(run_dir, args, agent, state, buffer, rng)
            next_ckpt = next_after(state.global_step, args.checkpoint_freq)
        last = state.eval_history[-1]["success_rate"] if state.eval_history else float("nan")
        pbar.set_postfix(sps=f"{sps:.0f}", success=f"{last:.0%}", refresh=False)
        pbar.update(n)
    if state.last_eval_step != state.global_step:
        evaluate()
    save_latest(run_dir, args, agent, state, buffer, rng)
    pbar.close()


def main(args: Args | None = None, env_fn: EnvFn = make_envs) -> dict[str, Any]:
    """Train (or resume) one run; returns a summary. ``env_fn(args, num_envs, seed)`` makes a vector env."""
    args = resolve_args(parse_args() if args is None else args)
    run_dir = args.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    auto_device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(auto_device if args.device == "auto" else args.device)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    agent = TD3.from_args(args, device)
    buffer = ReplayBuffer(args.buffer_size, args.model)
    replay_gb = replay_memory_bytes(args.buffer_size, args.model) / 1e9
    print(f"td3 {args.model}: actor {count_parameters(agent.actor):,} params, critics 2 x {count_parameters(agent.qf1):,}, "
          f"replay buffer {args.buffer_size:,} transitions = {replay_gb:.2f} GB; device {device}; run dir {run_dir}")
    latest, log_path = run_dir / "latest.pt", run_dir / "log.jsonl"
    if args.resume and latest.is_file():
        state = restore(run_dir, args, agent, buffer, rng)
        truncate_log(log_path, state.global_step)
        # Seeds past any the earlier segments can have used (row i's k-th episode: seed + i + k * num_envs).
        train_seed = args.seed + state.global_step + args.num_envs
    else:
        if latest.exists():
            raise ValueError(f"{latest} exists: pass --resume to continue that run, or choose another --run-dir")
        if args.resume:
            print(f"resume: no {latest}; starting a fresh run")
        log_path.unlink(missing_ok=True)
        state, train_seed = TrainState(), args.seed

    from ms_visavoid.evaluation import git_commit

    state.segments.append({"step": state.global_step, "commit": git_commit(), "machine": machine_info(device),
                           "argv": list(sys.argv), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    envs = env_fn(args, args.num_envs, train_seed)
    try:
        eval_envs = env_fn(args, min(args.eval_episodes, args.num_envs), args.seed + args.eval_seed_offset)
        try:
            train_loop(args, agent, buffer, rng, state, envs, eval_envs, train_seed)
        finally:
            eval_envs.close()
    finally:
        envs.close()
    plot_curves(log_path, run_dir / "curves.png")
    return {"global_step": state.global_step, "num_updates": agent.num_updates, "buffer_size": buffer.size,
            "best_return": state.best_return, "eval_history": state.eval_history, "run_dir": run_dir}


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """tyro's CLI; with ``--resume`` and an existing latest.pt, the saved arguments become the defaults."""
    args = tyro.cli(Args, args=argv)
    latest = resolve_args(args).run_dir / "latest.pt"
    if args.resume and latest.is_file():
        saved = dataclasses.replace(args_from_dict(load_checkpoint(latest)["args"]), resume=True)
        args = tyro.cli(Args, args=argv, default=saved)
    return args


if __name__ == "__main__":
    main()
