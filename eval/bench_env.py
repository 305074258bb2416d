"""Environment throughput on this machine: steps/s with random actions, and where a step's time goes.

    python eval/bench_env.py [--steps 1000] [--json eval/results/bench_env.json]

Measures, in one run (so the ratios are comparable on a shared, noisy machine):
- Gen3ReachAvoid-v1 in one process, obs_mode "state" and the 64x64 "segmentation" camera;
- the same through ``VisAvoidVecEnv`` with 2 worker processes (1 and 2 environments per worker);
- ManiSkill's PushCube-v1 at the same settings (pd_ee_delta_pose, 64x64 camera) as a reference;
- a profile of the one-process camera step split into render / physics / controller / task.
Episode resets are inside the timed loop: they are part of what a training run pays.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import multiprocessing as mp
import os
import platform
import pstats
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import ms_visavoid  # noqa: F401
from ms_visavoid.vector import make_vec_env
from ms_visavoid.wrappers import VisAvoidObservation


def run_single(env, steps: int, seed: int = 0) -> float:
    """Steps/s of one ManiSkill env (num_envs=1) with uniform random actions."""
    gen = torch.Generator().manual_seed(seed)
    env.reset(seed=seed)
    shape = env.action_space.shape

    def loop(n):
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(torch.rand(shape, generator=gen) * 2 - 1)
            if bool(terminated.any()) or bool(truncated.any()):
                env.reset()

    loop(20)
    start = time.perf_counter()
    loop(steps)
    return steps / (time.perf_counter() - start)


def run_vec(envs, steps: int, seed: int = 0) -> float:
    """Environment steps/s (all environments together) of a batched auto-resetting env."""
    gen = torch.Generator().manual_seed(seed)
    envs.reset(seed=seed)
    n = envs.num_envs
    for _ in range(10):
        envs.step(torch.rand(n, 6, generator=gen) * 2 - 1)
    iters = max(1, steps // n)
    start = time.perf_counter()
    for _ in range(iters):
        envs.step(torch.rand(n, 6, generator=gen) * 2 - 1)
    return iters * n / (time.perf_counter() - start)


def _push_cube_worker(seed: int):
    return gym.make("PushCube-v1", obs_mode="segmentation", control_mode="pd_ee_delta_pose", render_backend="cpu",
                    sensor_configs=dict(width=64, height=64))


def run_push_cube_async(steps: int, workers: int = 2) -> float:
    """PushCube-v1 with the camera in ``workers`` spawn processes (gymnasium AsyncVectorEnv), LP_NUM_THREADS=1."""
    os.environ["LP_NUM_THREADS"] = "1"
    try:
        envs = gym.vector.AsyncVectorEnv([lambda i=i: _PushCubeNumpy(i) for i in range(workers)], context="spawn")
    finally:
        del os.environ["LP_NUM_THREADS"]
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        envs.step(rng.uniform(-1, 1, (workers, 7)).astype(np.float32))
    iters = max(1, steps // workers)
    start = time.perf_counter()
    for _ in range(iters):
        envs.step(rng.uniform(-1, 1, (workers, 7)).astype(np.float32))
    rate = iters * workers / (time.perf_counter() - start)
    envs.close()
    return rate


class _PushCubeNumpy(gym.Wrapper):
    """PushCube-v1 (one CPU scene) with numpy in and out, as AsyncVectorEnv expects."""

    def __init__(self, seed: int):
        torch.set_num_threads(1)
        from mani_skill.utils.wrappers import CPUGymWrapper

        super().__init__(CPUGymWrapper(_push_cube_worker(seed)))


def profile_step(steps: int) -> dict[str, float]:
    """Milliseconds per step of the one-process camera step, by component (cProfile cumulative times)."""
    env = VisAvoidObservation(gym.make("Gen3ReachAvoid-v1", obs_mode="segmentation"), "visual")
    profiler = cProfile.Profile()
    profiler.enable()
    run_single(env, steps)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    env.close()

    def cum(suffix: str, name: str) -> float:
        return sum(v[3] for (file, _, func), v in stats.items() if file.endswith(suffix) and func == name)

    total = cum("ms_visavoid/task.py", "step")
    parts = {
        "render (take_picture + get_picture)": cum("render_camera.py", "take_picture")
        + cum("render_camera.py", "get_picture"),
        "physics (scene.step)": cum("mani_skill/envs/scene.py", "step"),
        "controller (agent pose + IK)": cum("ms_visavoid/robot.py", "set_action"),
        "task (evaluate: collisions, reward terms)": cum("ms_visavoid/task.py", "evaluate"),
    }
    parts["other (observation assembly, wrappers, resets)"] = total - sum(parts.values())
    return {k: 1000 * v / steps for k, v in parts.items()} | {"total (profiled)": 1000 * total / steps}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="timed steps per configuration")
    parser.add_argument("--json", type=Path, default=Path("eval/results/bench_env.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)

    results: dict[str, float] = {}

    def record(name, value):
        results[name] = round(value, 1)
        print(f"{name:<60s} {value:8.1f} steps/s", flush=True)

    for obs_mode in ("state", "segmentation"):
        env = gym.make("Gen3ReachAvoid-v1", obs_mode=obs_mode)
        record(f"Gen3ReachAvoid-v1, 1 process, {obs_mode}", run_single(env, args.steps))
        env.close()
    for per_worker in (1, 2, 4):
        envs = make_vec_env(2 * per_worker, "visual", seed=0, num_workers=2)
        record(f"Gen3ReachAvoid-v1, 2 workers x {per_worker} envs, segmentation", run_vec(envs, args.steps))
        envs.close()
    for obs_mode in ("state", "segmentation"):
        kwargs = dict(sensor_configs=dict(width=64, height=64)) if obs_mode != "state" else {}
        env = gym.make("PushCube-v1", obs_mode=obs_mode, control_mode="pd_ee_delta_pose", render_backend="cpu", **kwargs)
        record(f"PushCube-v1, 1 process, {obs_mode}", run_single(env, args.steps))
        env.close()
    record("PushCube-v1, 2 workers x 1 env (AsyncVectorEnv), segmentation", run_push_cube_async(args.steps))

    profile = profile_step(min(args.steps, 500))
    print("\nOne-process camera step, ms per step (under cProfile, which adds overhead):")
    for k, v in profile.items():
        print(f"  {k:<50s} {v:6.2f}")
    out = dict(
        steps_per_s=results,
        profile_ms_per_step={k: round(v, 3) for k, v in profile.items()},
        machine=dict(cpus=os.cpu_count(), processor=platform.processor() or platform.machine(),
                     python=platform.python_version(),
                     torch=torch.__version__),
        command=" ".join(sys.argv),
    )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    mp.set_start_method("spawn", force=True)
    main()
