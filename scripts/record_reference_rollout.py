"""Record a fixed, seeded rollout of Gen3ReachAvoid-v1: the reference that speed work on the task is tested against.

    python scripts/record_reference_rollout.py [--out tests/data/reference_rollout.npz]

The same action sequence is played in three configurations: ``obs_mode="state"`` (ManiSkill's flat
observation), ``"state_dict"`` through ``VisAvoidObservation(model="scalar")`` and the 64x64
``"segmentation"`` camera through ``VisAvoidObservation(model="visual")``. The actions come from a
scripted mix of episodes (the naive policy, with and without noise, uniform random actions, straight
pushes down, forward and down while rolling) chosen so that the rollout holds successes, collisions, timeouts, decoupling
and resets. The trajectory (rewards, every reward term, terminated/truncated and every
``INFO_SCHEMA`` key) is the same in the three configurations, so it is stored once, with each
configuration's observations. ``tests/test_reference_rollout.py`` replays the stored actions.

Re-record only for a change that is meant to change the task's numbers, and say so in the commit.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro

import ms_visavoid  # noqa: F401  (registers the task)
from ms_visavoid.policies import NaivePolicy
from ms_visavoid.spec import TASK_ID
from ms_visavoid.task import INFO_KEYS
from ms_visavoid.task.wrappers import VisAvoidObservation

REFERENCE_PATH = Path(__file__).resolve().parents[1] / "tests" / "data" / "reference_rollout.npz"
CONFIGS = {"state": ("state", None), "scalar": ("state_dict", "scalar"), "visual": ("segmentation", "visual")}
"""Configuration name -> (obs_mode, ``VisAvoidObservation`` model or None for ManiSkill's own observation)."""
EPISODES = [  # (reset seed, how the actions are made, at most this many steps)
    (0, "naive", 250),
    (1, "random", 250),
    (2, "naive_noisy", 250),
    (3, "down", 120),
    (4, "forward", 60),
    (10, "down_roll", 60),
    (5, "naive", 250),
    (6, "naive_noisy", 250),
]
ACTION_SEED = 0
PUSHES = {"down": [0, 0, -1, 0, 0, 0], "forward": [1, 0, 0, 0, 0, 0], "down_roll": [0, 0, -1, 1, 0, 0]}
"""Constant actions: down to the floor, forward into decoupling, down while rolling into a self-collision."""


def make_env(config: str) -> gym.Env:
    """The task in ``config`` (a key of ``CONFIGS``), one CPU scene."""
    obs_mode, model = CONFIGS[config]
    env = gym.make(TASK_ID, obs_mode=obs_mode)
    return VisAvoidObservation(env, model) if model else env


def scripted_action(style: str, scalar_obs: torch.Tensor, rng: np.random.Generator) -> np.ndarray:
    """One (1, 6) action of an episode's ``style``, from the scalar observation where the style needs it."""
    noise = rng.uniform(-1, 1, (1, 6)).astype(np.float32)
    if style == "random":
        return noise
    if style in PUSHES:
        return np.array([PUSHES[style]], dtype=np.float32)
    naive = NaivePolicy("scalar")(scalar_obs).numpy()
    return np.clip(naive + 0.6 * noise, -1, 1) if style == "naive_noisy" else naive


def record_actions() -> list[np.ndarray]:
    """The reference action sequence, one (T, 6) array per episode of ``EPISODES``, made on the scalar configuration."""
    env = make_env("scalar")
    rng = np.random.default_rng(ACTION_SEED)
    episodes = []
    for seed, style, max_steps in EPISODES:
        obs, _ = env.reset(seed=seed)
        actions = []
        for _ in range(max_steps):
            action = scripted_action(style, obs, rng)
            actions.append(action[0])
            obs, _, terminated, truncated, _ = env.step(torch.from_numpy(action))
            if bool(terminated[0]) or bool(truncated[0]):
                break
        episodes.append(np.array(actions, dtype=np.float32))
    env.close()
    return episodes


def _flat(obs, prefix: str) -> dict[str, np.ndarray]:
    """An observation (tensor or dict of tensors, batch of one) as named numpy arrays."""
    if isinstance(obs, dict):
        return {f"{prefix}/{k}": v[0].cpu().numpy() for k, v in obs.items()}
    return {prefix: obs[0].cpu().numpy()}


def replay(env: gym.Env, actions: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Play the episodes' ``actions`` on ``env``: observations, rewards, episode ends and task info, stacked.

    Keys: ``obs[/k]`` and ``reset_obs[/k]`` (the observation after each step / reset), ``reward``,
    ``terminated``, ``truncated``, ``info/<key>`` and ``reset_info/<key>`` for every ``INFO_SCHEMA`` key.
    """
    out = defaultdict(list)
    for (seed, _, _), episode in zip(EPISODES, actions, strict=True):
        obs, info = env.reset(seed=seed)
        for k, v in _flat(obs, "reset_obs").items():
            out[k].append(v)
        for k in INFO_KEYS:
            out[f"reset_info/{k}"].append(info[k][0].cpu().numpy())
        for action in episode:
            obs, reward, terminated, truncated, info = env.step(torch.from_numpy(action[None]))
            for k, v in _flat(obs, "obs").items():
                out[k].append(v)
            out["reward"].append(float(reward[0]))
            out["terminated"].append(bool(terminated[0]))
            out["truncated"].append(bool(truncated[0]))
            for k in INFO_KEYS:
                out[f"info/{k}"].append(info[k][0].cpu().numpy())
    return {k: np.stack(v) for k, v in out.items()}


TRAJECTORY_PREFIXES = ("reward", "terminated", "truncated", "info/", "reset_info/")
"""The keys of ``replay`` that are the same in every configuration (stored once)."""


def is_trajectory_key(key: str) -> bool:
    return key.startswith(TRAJECTORY_PREFIXES)


def record(path: Path = REFERENCE_PATH) -> dict[str, np.ndarray]:
    """Record the reference rollout to ``path`` (compressed npz) and return what was stored."""
    actions = record_actions()
    stored = {f"actions/{i}": a for i, a in enumerate(actions)}
    for config in CONFIGS:
        env = make_env(config)
        played = replay(env, actions)
        env.close()
        for key, value in played.items():
            if not is_trajectory_key(key):
                stored[f"{config}/{key}"] = value
            elif key in stored:  # the trajectory must not depend on the observation mode
                np.testing.assert_array_equal(value, stored[key], err_msg=f"{config}: {key}")
            else:
                stored[key] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **stored)
    return stored


def summary(stored: dict[str, np.ndarray]) -> str:
    """What the rollout holds: steps, episode ends by kind, decoupled steps."""
    terminated, truncated = stored["terminated"], stored["truncated"]
    lines = [f"{len(terminated)} steps in {len(EPISODES)} episodes"]
    for key in ("success", "collision_obstacle", "collision_workspace", "collision_self"):
        lines.append(f"  {key}: {int((stored[f'info/{key}'] & terminated).sum())} episode ends")
    lines.append(f"  timeout: {int((truncated & ~terminated).sum())} episode ends")
    lines.append(f"  decoupled steps (ik_success False): {int((~stored['info/ik_success']).sum())}")
    lines.append(f"  steps with d_decoupling > deadband: {int((stored['info/d_decoupling'] > 0.02).sum())}")
    return "\n".join(lines)


@dataclass
class Args:
    out: Path = REFERENCE_PATH
    """where the rollout goes (tests/test_reference_rollout.py reads tests/data/reference_rollout.npz)"""


def main(args: Args) -> None:
    torch.set_num_threads(1)
    stored = record(args.out)
    print(summary(stored))
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__))
