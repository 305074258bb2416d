"""Demonstrations for baselines/td3.py: a ManiSkill-format trajectory file replayed into a replay buffer of the run's
observation kind (RLPD's offline half, Ball et al. 2023).

    python -m ms_visavoid.tools.demos --policy expert --episodes 200 --seed 0 --out demos
    python baselines/td3.py --model visual --demos demos/expert.h5 ...

The file (``ms_visavoid.tools.demos``'s: ``expert.h5`` with ``expert.json`` beside it) records actions, rewards and the
state-based observation; the visual model needs the camera, so each episode is played again: reset from its recorded
seed, its actions applied in order, in an environment of the run's model (``env_fn``), and its transitions stored as
training stores them (the terminal observation at an episode's end, done = terminated, n-step returns where asked).
The replay must reproduce the recording: every reward equal to the recorded one (to 1e-4) and the episode ending where
it ended; a file recorded on another version of the task, or of another task, is refused with the episode that differs.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from ms_visavoid.baselines.replay import NStepReturns, ReplayBuffer, replace_rows
from ms_visavoid.spec import TASK_ID, LabelLayout

REWARD_TOLERANCE = 1e-4
"""How far a replayed reward may be from the recorded one (float32 physics; the task's rewards are O(1) to O(10))."""


def read_episodes(path: Path, env_id: str = TASK_ID) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The file's ``env_info`` and, per episode, its seed, actions (T, 6) and rewards (T,); clear errors for a missing
    file or one recorded on another task than ``env_id``."""
    path = Path(path)
    meta_path = path.with_suffix(".json")
    if not path.is_file() or not meta_path.is_file():
        raise FileNotFoundError(f"--demos {path}: need the .h5 and its .json beside it (missing "
                                f"{path if not path.is_file() else meta_path}); write them with python -m "
                                "ms_visavoid.tools.demos --out DIR")
    meta = json.loads(meta_path.read_text())
    env_info = meta.get("env_info", {})
    if env_info.get("env_id") != env_id:
        raise ValueError(f"--demos {path}: recorded on {env_info.get('env_id')!r}, but this run trains on {env_id}: "
                         f"record them there (python -m ms_visavoid.tools.demos --env-id {env_id}) or pass --env-id "
                         f"{env_info.get('env_id')}")
    episodes = []
    with h5py.File(path, "r") as f:
        for episode in meta["episodes"]:
            group = f[f"traj_{episode['episode_id']}"]
            seed = episode.get("reset_kwargs", {}).get("seed", episode.get("episode_seed"))
            episodes.append(dict(seed=int(seed), actions=np.asarray(group["actions"], np.float32),
                                 rewards=np.asarray(group["rewards"], np.float32),
                                 terminated=np.asarray(group["terminated"], bool)))
    if not episodes:
        raise ValueError(f"--demos {path}: the file holds no episode")
    return env_info, episodes


def load_demonstrations(path: Path, model: str, env_fn: Callable[[int], Any], gamma: float = 0.99, n_step: int = 1,
                        bootstrap_on_truncation: bool = True, env_id: str = TASK_ID) -> ReplayBuffer:
    """Every episode of ``path`` as transitions of ``model`` in a ``ReplayBuffer`` of exactly their number (minus
    nothing: n-step windows are flushed at each episode's end). ``env_fn(seed)`` makes one environment of ``model``
    (a vector env of 1 of ``env_id``, ``ms_visavoid.vector.make_vec_env``'s contract: a reset with an episode's seed
    draws its scene, sizes included); the labels are the task's ``obstacle_label``."""
    _, episodes = read_episodes(path, env_id)
    env = env_fn(0)
    try:
        buffer = ReplayBuffer(sum(len(e["actions"]) for e in episodes), env.single_observation_space,
                              env.single_action_space, label_dim=LabelLayout.of(env_id).dim)
        for k, episode in enumerate(episodes):
            replay_episode(env, episode, buffer, NStepReturns(n_step, gamma), bootstrap_on_truncation,
                           where=f"{path} episode {k} (seed {episode['seed']})")
    finally:
        env.close()
    return buffer


def replay_episode(env: Any, episode: dict[str, Any], buffer: ReplayBuffer, nstep: NStepReturns,
                   bootstrap_on_truncation: bool, where: str) -> None:
    obs, info = env.reset(seed=episode["seed"])
    label = info["obstacle_label"]
    steps = len(episode["actions"])
    for t, action in enumerate(torch.as_tensor(episode["actions"])):
        next_obs, reward, terminated, truncated, info = env.step(action[None])
        ended = terminated | truncated
        recorded = float(episode["rewards"][t])
        if abs(float(reward[0]) - recorded) > REWARD_TOLERANCE * max(1.0, abs(recorded)):
            raise ValueError(f"{where}: step {t} gives reward {float(reward[0]):.6f} where the file recorded "
                             f"{recorded:.6f}; it was recorded on another version of the task: record it again")
        if bool(ended[0]) != (t == steps - 1):
            raise ValueError(f"{where}: the episode ends at step {t} in the replay and at step {steps - 1} in the file; "
                             "it was recorded on another version of the task: record it again")
        real_next_obs = replace_rows(next_obs, info["final_observation"], ended) if ended[0] else next_obs
        next_label = info["final_info"]["obstacle_label"] if ended[0] else info["obstacle_label"]
        done = terminated if bootstrap_on_truncation else ended
        transitions = nstep.push(obs, action[None], reward, real_next_obs, done, ended, label, next_label)
        if ended[0]:
            for _ in range(nstep.n - 1):  # flush: steps after an end add nothing to the windows still held
                if transitions is not None:
                    buffer.add(*transitions)
                transitions = nstep.push(obs, action[None], reward, real_next_obs, done, ended, label, next_label)
        if transitions is not None:
            buffer.add(*transitions)
        obs, label = next_obs, info["obstacle_label"]
