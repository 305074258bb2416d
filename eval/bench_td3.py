"""TD3 throughput on this machine: collection steps/s and gradient updates/s, and which one bounds training.

    python eval/bench_td3.py [--json results/bench_td3.json]

Measures in one run: (1) collection with the actor in the loop (25 environments in 2 CPU worker
processes, as `baselines/td3.py` defaults), per model; (2) gradient updates/s of the full TD3 step
(auxiliary steps + critic update, actor and targets every 2nd) at batch 128 from a filled buffer, per
model; (3) from those, the share of a training second spent in the learner at replay ratio 0.04; (4) updates/s
at each of ``--batch-sizes`` (what a larger batch costs per update: the input to "what it buys per hour"); (5) beside
them, the supervised step of ``baselines/dagger.py`` (the same actor; action MSE + auxiliary MSE) at its batch of 256;
(6) the update rate at batch 128 of every learner variant of ``LEARNERS`` (td3.py's levers beside the dissertation's);
(7) training steps/s of the loop itself (collect, then the updates owed) for the settings of ``LOOPS``, with and without
``--overlap`` (the learner updating while the workers step): what an hour of training collects; (8) the learners of
(6) again with one torch thread (``td3.py --torch-threads 1``, the setting of runs side by side), and the visual
learner with privileged LayerNorm critics on the depth variants' observation (segmentation + depth).
Collection and updates run one after the other in the training loop, so
time per 25 transitions = 25 / collection rate + 1 / update rate.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import gymnasium as gym
import numpy as np
import torch
import tyro

from ms_visavoid.baselines import dagger, td3
from ms_visavoid.baselines.replay import LabelledStates, ReplayBuffer
from ms_visavoid.eval.figures import command_line, save_figures
from ms_visavoid.spec import single_observation_space
from ms_visavoid.vector import make_vec_env

ROOT = Path(__file__).resolve().parents[1]
ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
LEARNERS = {
    "visual": {
        "dissertation (critics on the observation, each with its CNN)": {},
        "privileged critics (--critic-input privileged)": dict(critic_input="privileged"),
        "privileged critics + LayerNorm": dict(critic_input="privileged", critic_layer_norm=True),
        "fine-tuning (privileged critics, anchor to the initial actor)": dict(critic_input="privileged",
                                                                              anchor_weight=1.0),
    },
    "scalar": {
        "dissertation": {},
        "LayerNorm critics (--critic-layer-norm)": dict(critic_layer_norm=True),
    },
}
"""model -> learner variant -> ``td3.TD3`` keyword arguments (``baselines/td3.py``'s flags of the same names)."""
LOOPS = {
    "visual": {
        "dissertation, replay ratio 0.04": (0.04, {}),
        "privileged critics, replay ratio 0.04": (0.04, dict(critic_input="privileged")),
        "privileged critics, replay ratio 0.25": (0.25, dict(critic_input="privileged")),
    },
    "scalar": {
        "replay ratio 0.25": (0.25, {}),
        "replay ratio 1.0, LayerNorm critics": (1.0, dict(critic_layer_norm=True)),
    },
}
"""model -> loop setting -> (replay ratio, ``td3.TD3`` keyword arguments) timed by ``training_rate``."""


@dataclass
class Args:
    steps: int = 2500
    """collected transitions per model"""
    updates: int = 100
    """timed gradient updates per model"""
    num_envs: int = 25
    """environments collecting (baselines/td3.py's default)"""
    num_workers: int = 2
    """worker processes stepping them"""
    batch_sizes: list[int] = field(default_factory=lambda: [256, 512])
    """further batch sizes whose update rate is measured (beside 128)"""
    json_path: Annotated[Path, tyro.conf.arg(name="json")] = ROOT / "results" / "bench_td3.json"
    """where the results go"""


def collection_rate(model: str, num_envs: int, num_workers: int, steps: int) -> float:
    envs = make_vec_env(num_envs, model, seed=0, num_workers=num_workers)
    agent = td3.TD3(envs.single_observation_space, envs.single_action_space)
    obs, _ = envs.reset()
    for _ in range(5):
        obs, *_ = envs.step(agent.act(obs))
    iters = max(1, steps // num_envs)
    start = time.perf_counter()
    for _ in range(iters):
        with torch.no_grad():
            action = agent.act(obs)
        obs, *_ = envs.step(action)
    rate = iters * num_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def filled_buffer(model: str, n: int = 4096, depth: bool = False) -> ReplayBuffer:
    """A replay buffer of ``n`` random transitions of ``model`` (``depth``: with the depth variants' depth image)."""
    buffer = ReplayBuffer(n, single_observation_space(model, depth=depth), ACTION_SPACE)
    if model == "visual":
        def pixels() -> dict[str, torch.Tensor]:
            return {key: torch.randint(0, 256, (n, 1, 64, 64), dtype=torch.uint8)
                    for key in ("image", "depth")[: 2 if depth else 1]}
        obs, next_obs = ({**pixels(), "state": torch.randn(n, 23)} for _ in range(2))
    else:
        obs, next_obs = torch.randn(n, 26), torch.randn(n, 26)
    buffer.add(obs, torch.rand(n, 6) * 2 - 1, torch.randn(n), next_obs, torch.zeros(n), torch.randn(n, 3), torch.randn(n, 3))
    return buffer


def training_rate(model: str, num_envs: int, num_workers: int, steps: int, replay_ratio: float, overlap: bool,
                  **learner) -> float:
    """Environment steps/s of td3.py's loop: the actor acts, the workers step, the updates owed are made (during the
    step with ``overlap``), from a buffer of random transitions."""
    rng = np.random.default_rng(0)
    envs = make_vec_env(num_envs, model, seed=0, num_workers=num_workers)
    agent = td3.TD3(envs.single_observation_space, envs.single_action_space, **learner)
    buffer = filled_buffer(model)
    obs, _ = envs.reset()
    owed = 0.0

    def learn() -> None:
        nonlocal owed
        owed += replay_ratio * num_envs
        while owed >= 1.0:
            agent.update(buffer.sample(128, rng))
            owed -= 1.0

    for _ in range(3):
        obs, *_ = envs.step(agent.act(obs))
    iters = max(1, steps // num_envs)
    start = time.perf_counter()
    for _ in range(iters):
        action = agent.act(obs)
        if overlap:
            envs.step_async(action)
            learn()
            obs, *_ = envs.step_wait()
        else:
            obs, *_ = envs.step(action)
            learn()
    rate = iters * num_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def update_rate(model: str, batch_size: int, updates: int, depth: bool = False, **learner) -> float:
    rng = np.random.default_rng(0)
    buffer = filled_buffer(model, depth=depth)
    agent = td3.TD3(single_observation_space(model, depth=depth), ACTION_SPACE, **learner)
    if learner.get("anchor_weight"):
        agent.start_from(agent.actor)
    for _ in range(5):
        agent.update(buffer.sample(batch_size, rng))
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(batch_size, rng))
    return updates / (time.perf_counter() - start)


def dagger_update_rate(model: str, batch_size: int, updates: int) -> float:
    """Supervised steps/s of baselines/dagger.py's learner, from a filled dataset."""
    rng = np.random.default_rng(0)
    n = 4096
    dataset = LabelledStates(n, single_observation_space(model), ACTION_SPACE)
    if model == "visual":
        obs = {"image": torch.randint(0, 256, (n, 1, 64, 64), dtype=torch.uint8), "state": torch.randn(n, 23)}
    else:
        obs = torch.randn(n, 26)
    dataset.add(obs, torch.rand(n, 6) * 2 - 1, torch.randn(n, 3))
    student = dagger.DAgger(single_observation_space(model), ACTION_SPACE)
    for _ in range(5):
        student.update(*dataset.sample(batch_size, rng))
    start = time.perf_counter()
    for _ in range(updates):
        student.update(*dataset.sample(batch_size, rng))
    return updates / (time.perf_counter() - start)


def main(args: Args) -> None:
    out = {"command": command_line("eval/bench_td3.py"), "torch_threads": torch.get_num_threads(), "models": {}}
    for model in ("scalar", "visual"):
        collect = collection_rate(model, args.num_envs, args.num_workers, args.steps)
        updates = update_rate(model, 128, args.updates)
        seconds_per_25 = 25 / collect + 1 / updates
        row = {
            "collection_steps_per_s": round(collect, 1),
            "updates_per_s_batch128": round(updates, 1),
            "training_steps_per_s_at_replay_ratio_0.04": round(25 / seconds_per_25, 1),
            "learner_share_at_replay_ratio_0.04": round((1 / updates) / seconds_per_25, 3),
            "updates_per_s_by_batch": {128: round(updates, 1)},
        }
        for batch in args.batch_sizes:
            row["updates_per_s_by_batch"][batch] = round(update_rate(model, batch, max(args.updates * 128 // batch, 10)), 1)
        row["dagger_updates_per_s_batch256"] = round(dagger_update_rate(model, 256, max(args.updates // 2, 10)), 1)
        row["updates_per_s_batch128_by_learner"] = {
            name: round(update_rate(model, 128, args.updates, **learner), 1) for name, learner in LEARNERS[model].items()}
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # td3.py --torch-threads 1: the setting of runs side by side
        row["updates_per_s_batch128_by_learner_one_torch_thread"] = {
            name: round(update_rate(model, 128, args.updates, **learner), 1) for name, learner in LEARNERS[model].items()}
        torch.set_num_threads(threads)
        if model == "visual":  # the depth variants' encoder reads one more channel
            row["updates_per_s_batch128_with_depth_privileged_critics"] = round(update_rate(
                model, 128, args.updates, depth=True, critic_input="privileged", critic_layer_norm=True), 1)
        row["training_steps_per_s_by_loop"] = {
            f"{name}{', --overlap' if overlap else ''}": round(training_rate(
                model, args.num_envs, args.num_workers, args.steps, ratio, overlap, **learner), 1)
            for name, (ratio, learner) in LOOPS[model].items() for overlap in (False, True)}
        out["models"][model] = row
        print(model, row, flush=True)
    save_figures(args.json_path, out, echo=False)


if __name__ == "__main__":
    mp.set_start_method("spawn", force=True)
    main(tyro.cli(Args, description=__doc__))
