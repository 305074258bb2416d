"""What the depth image costs a camera step: Gen3ReachAvoid-v1 against Gen3ReachAvoidDepth-v1, one process each.

    python eval/bench_depth.py --json results/bench_depth.json

The two tasks alternate ``--repeats`` blocks of ``--steps`` zero-action steps at one torch thread (the vector workers'
setting), and ``get_obs`` of the depth task is timed at one and at two torch threads (ManiSkill's depth slicing runs on
torch's thread pool).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from ms_visavoid.eval.figures import command_line, save_figures
from ms_visavoid.spec import DEPTH_TASK_ID, TASK_ID
from ms_visavoid.vector import make_task


@dataclass
class Args:
    steps: int = 50
    """steps per block"""
    repeats: int = 6
    """blocks per task, alternating"""
    json: Path = Path("results/bench_depth.json")
    """where the figures go"""


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    envs = {env_id: make_task("visual", env_id=env_id) for env_id in (TASK_ID, DEPTH_TASK_ID)}
    seconds = dict.fromkeys(envs, 0.0)
    for env in envs.values():
        env.reset(seed=0)
    for _ in range(args.repeats):
        for env_id, env in envs.items():
            start = time.perf_counter()
            for _ in range(args.steps):
                env.step(torch.zeros(1, 6))
            seconds[env_id] += time.perf_counter() - start
    step_ms = {env_id: 1000 * s / (args.steps * args.repeats) for env_id, s in seconds.items()}
    base = envs[DEPTH_TASK_ID].unwrapped
    get_obs_ms = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        base.get_obs()
        start = time.perf_counter()
        for _ in range(args.steps):
            base.get_obs()
        get_obs_ms[threads] = 1000 * (time.perf_counter() - start) / args.steps
    for env in envs.values():
        env.close()
    return save_figures(args.json, {"command": command_line("eval/bench_depth.py"), "step_ms": step_ms,
                                    "depth_over_plain": step_ms[DEPTH_TASK_ID] / step_ms[TASK_ID],
                                    "depth_get_obs_ms_by_torch_threads": get_obs_ms})


if __name__ == "__main__":
    main(tyro.cli(Args))
