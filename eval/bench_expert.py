"""The expert's cost per step, planning included: the time of its calls against the environment's step.

    python eval/bench_expert.py [--episodes 100] [--num-envs 10] [--json results/bench_expert.json]

Plays ``--episodes`` evaluation-style episodes (seeds 10^9 + 0 ..) on in-process environments (one process, so the
two clocks do not overlap) and times every call of the policy and every batched environment step. Prints and saves
the mean time per environment step of each (a call's time divided by the rows it acted for), the median and the
slowest call.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from ms_visavoid.policies import load_policy
from ms_visavoid.tools.evaluation import evaluate
from ms_visavoid.vector import make_vec_env


@dataclass
class Args:
    policy: str = "expert"
    """a policy that reads the scalar observation"""
    episodes: int = 100
    num_envs: int = 10
    json: Path = Path("results/bench_expert.json")


class Timed:
    """A policy whose calls are timed."""

    def __init__(self, policy):
        self.policy, self.model, self.calls, self.rows = policy, policy.model, [], 0

    def __call__(self, obs):
        start = time.perf_counter()
        action = self.policy(obs)
        self.calls.append(time.perf_counter() - start)
        self.rows += len(action)
        return action


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    policy = Timed(load_policy(args.policy, model="scalar"))
    envs = make_vec_env(args.num_envs, "scalar", seed=1_000_000_000, num_workers=0)
    step, env_time = envs.step, []

    def timed_step(action):
        start = time.perf_counter()
        out = step(action)
        env_time.append(time.perf_counter() - start)
        return out

    envs.step = timed_step
    start = time.perf_counter()
    result = evaluate(policy, envs, args.episodes, seed=1_000_000_000)
    wall = time.perf_counter() - start
    envs.close()
    calls = np.array(policy.calls)
    out = {"command": f"python eval/bench_expert.py --policy {args.policy} --episodes {args.episodes} "
                      f"--num-envs {args.num_envs}",
           "episodes": args.episodes, "num_envs": args.num_envs, "success_rate": result["success_rate"],
           "env_steps": policy.rows, "wall_time_s": wall,
           "policy_ms_per_step": 1000 * calls.sum() / policy.rows,
           "env_ms_per_step": 1000 * float(np.sum(env_time)) / policy.rows,
           "policy_ms_per_call_median": 1000 * float(np.median(calls)),
           "policy_ms_per_call_max": 1000 * float(calls.max()), "calls": len(calls)}
    print(json.dumps(out, indent=1))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
