"""The deployment's time per action on one core, against the task's 50 ms control period.

    python eval/bench_deploy.py [--policy baselines/policies/dagger_visual_s0.pt] [--calls 2000] [--mask-sizes 64 480]

Records one seeded episode of the task (the policy acting; the raw segmentation ids, joints, tool pose and target of
every frame), then times ``DeployedPolicy.act`` over those frames in a loop, ``--calls`` times per mask size (each
64x64 frame sampled up to the size by nearest neighbour first, outside the clock), on one torch thread pinned to one
core. Prints and saves the median, p95 and max per call, the parts (the image from the mask, the policy's forward
pass), the share of the control period, and the machine's load average (other processes stretch the tail).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro

from ms_visavoid.deploy import DeployedPolicy, pixel_centres
from ms_visavoid.eval.figures import command_line, save_figures
from ms_visavoid.policies import load_policy
from ms_visavoid.robot.constants import CONTROL_DT
from ms_visavoid.task.wrappers import VisAvoidObservation


@dataclass
class Args:
    policy: str = "baselines/policies/dagger_visual_s0.pt"
    """a visual policy of the default task (one top camera)"""
    calls: int = 2000
    """timed ``act`` calls per mask size"""
    warmup: int = 50
    """untimed calls before each size's timing"""
    mask_sizes: list[int] = field(default_factory=lambda: [64, 480])
    """mask resolutions (square) the recorded frames are given at"""
    seed: int = 0
    json: Path = Path("results/bench_deploy.json")


def record_frames(policy, seed: int) -> tuple[list[dict], dict]:
    """One episode's frames as the deployment reads them, and the task's class map (arm links, obstacles)."""
    env = gym.make("Gen3ReachAvoid-v1", obs_mode="segmentation")
    wrapper = VisAvoidObservation(env)
    base = env.unwrapped
    class_map = dict(arm=[i for i, obj in base.segmentation_id_map.items() if type(obj).__name__ == "Link"],
                     obstacle=[i for i, obj in base.segmentation_id_map.items() if obj.name.startswith("obstacle_")])
    raw, _ = env.reset(seed=seed)
    frames = []
    while True:
        frames.append(dict(mask=raw["sensor_data"]["policy_camera"]["segmentation"][0, ..., 0].numpy().copy(),
                           joints=raw["agent"]["qpos"][0].numpy().copy(),
                           tool_pose=raw["extra"]["tcp_pose"][0].numpy().copy(),
                           target_pos=raw["extra"]["target_pos"][0].numpy().copy()))
        raw, _, terminated, truncated, _ = env.step(policy(wrapper.observation(raw)))
        if terminated or truncated:
            break
    env.close()
    return frames, class_map


def stats_ms(seconds: list[float]) -> dict:
    ms = 1000 * np.asarray(seconds)
    return dict(median=float(np.median(ms)), p95=float(np.percentile(ms, 95)), max=float(ms.max()))


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    policy = load_policy(args.policy)
    frames, class_map = record_frames(policy, args.seed)
    deployed = DeployedPolicy(policy, class_map)
    load_before = os.getloadavg()
    results = {}
    for size in args.mask_sizes:
        index = pixel_centres(64, size)
        masks = [f["mask"][np.ix_(index, index)] for f in frames]
        totals, images, forwards = [], [], []
        for call in range(args.warmup + args.calls):
            i = call % len(frames)
            if i == 0:
                deployed.reset(frames[0]["tool_pose"])
            frame = frames[i]
            start = time.perf_counter()
            deployed.act(masks[i], frame["joints"], frame["tool_pose"], frame["target_pos"])
            total = time.perf_counter() - start
            start = time.perf_counter()
            image = deployed.image(masks[i])
            image_time = time.perf_counter() - start
            obs = dict(image=torch.from_numpy(image[None]),
                       state=torch.from_numpy(deployed.state(frame["joints"], frame["tool_pose"], frame["target_pos"])[None]))
            start = time.perf_counter()
            policy(obs)
            forward = time.perf_counter() - start
            if call >= args.warmup:
                totals.append(total), images.append(image_time), forwards.append(forward)
        act = stats_ms(totals)
        results[f"{size}x{size}"] = dict(act_ms=act, image_ms=stats_ms(images), policy_forward_ms=stats_ms(forwards),
                                         share_of_control_period_p95=act["p95"] / (1000 * CONTROL_DT))
    out = {"command": command_line("eval/bench_deploy.py"),
           "policy": args.policy, "calls": args.calls, "episode_frames": len(frames), "torch_threads": 1,
           "control_period_ms": 1000 * CONTROL_DT, "torch": torch.__version__, "cpu": os.cpu_count(),
           "load_average_1min_before_after": [load_before[0], os.getloadavg()[0]],
           "mask_sizes": results}
    return save_figures(args.json, out)


if __name__ == "__main__":
    main(tyro.cli(Args))
