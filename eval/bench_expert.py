"""The expert's cost per step, planning included: the time of its calls against the environment's step; and, with
``--driver``, its cost per label as a DAgger teacher on another policy's states.

    python eval/bench_expert.py [--episodes 100] [--num-envs 10] [--json results/bench_expert.json]
    python eval/bench_expert.py --policy field --env-id Gen3ReachAvoidClutter-v1 --json results/bench_field_clutter.json
    python eval/bench_expert.py --driver baselines/policies/dagger_clutter_s0.pt --env-id Gen3ReachAvoidClutter-v1 \
        --steps 4000 --json results/bench_teacher_clutter.json

Without ``--driver``: ``--policy`` (the expert by default, or any policy on the scalar observation, e.g. ``field``) plays
``--episodes`` evaluation-style episodes (seeds 10^9 + 0 ..) of ``--env-id`` on in-process environments
(one process, so the two clocks do not overlap) and times every call of the policy and every batched environment step.
Prints and saves the mean time per environment step of each (a call's time divided by the rows it acted for), the
median and the slowest call.

With ``--driver POLICY``: POLICY acts (deterministic, plus N(0, ``--noise``) on its actions, as a DAgger round's
student) for ``--steps`` transitions of ``--env-id``, and every state it visits is labelled by each teacher of
``TEACHERS`` (the expert as ``baselines/dagger.py --teacher expert`` builds it: tracking within 5 cm, each with its own
plan cache), all on the same states. Per teacher: ms per label, plans and rows planned, and the way-around switches
(``way_around``): consecutive plans of one episode whose waypoints go around the obstacle nearest to them on opposite
sides (more than 90 degrees apart as seen from its centre), per episode.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from ms_visavoid.baselines import dagger
from ms_visavoid.eval.figures import command_line, save_figures
from ms_visavoid.policies import load_policy
from ms_visavoid.spec import TASK_ID, LabelLayout
from ms_visavoid.tools.evaluation import evaluate
from ms_visavoid.vector import make_vec_env

TEACHERS = {"expert (replans from scratch)": {}, "expert, same way around (--same-way)": dict(same_way=True)}
"""The labelling benchmark's teachers: ``baselines/dagger.py`` arguments beside ``--teacher expert`` (its
``make_teacher`` builds each, tracking within its default ``--track-tolerance``)."""


@dataclass
class Args:
    policy: str = "expert"
    """a policy that reads the scalar observation"""
    episodes: int = 100
    num_envs: int = 10
    json: Path = Path("results/bench_expert.json")
    driver: str | None = None
    """the labelling benchmark: the policy whose states the teachers label (a .pt, or a policy name)"""
    env_id: str = TASK_ID
    """the task (of both benchmarks)"""
    steps: int = 4000
    """the labelling benchmark's transitions, all environments together"""
    noise: float = 0.1
    """std of the Gaussian noise on the driver's actions (baselines/dagger.py's --noise)"""
    seed: int = 0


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


def way_around(plan, obstacles) -> np.ndarray | None:
    """The unit direction from the obstacle nearest to ``plan``'s last waypoint to that waypoint (None: a straight
    plan)."""
    if len(plan.vertices) < 2:
        return None
    waypoint = plan.vertices[-2]
    centre = obstacles[np.argmin(np.linalg.norm(obstacles - waypoint, axis=1))]
    d = waypoint - centre
    return d / max(np.linalg.norm(d), 1e-9)


def label_benchmark(args: Args) -> dict:
    """Teachers labelling the states of ``args.driver`` (see the module docstring)."""
    torch.manual_seed(args.seed)
    layout = LabelLayout.of(args.env_id)
    driver = load_policy(args.driver, env_id=args.env_id)
    envs = make_vec_env(args.num_envs, driver.model, seed=args.seed, num_workers=0, env_id=args.env_id)
    teachers = {name: dagger.make_teacher(dagger.Args(teacher="expert", env_id=args.env_id, **kw))
                for name, kw in TEACHERS.items()}
    times = {name: 0.0 for name in teachers}
    switches = {name: 0 for name in teachers}
    last_way: dict[str, dict[int, np.ndarray | None]] = {name: {} for name in teachers}
    obs, info = envs.reset(seed=args.seed)
    steps, episodes = 0, 0
    while steps < args.steps:
        scalar = dagger.expert_input(obs, info["obstacle_label"])
        centres = layout.parse(layout.split(scalar.double().numpy())[0]).centre  # (N, K, 3)
        for name, teacher in teachers.items():
            start = time.perf_counter()
            teacher(scalar)
            times[name] += time.perf_counter() - start
            for i in range(args.num_envs):
                way = way_around(teacher.plans[i], centres[i])
                before = last_way[name].get(i)
                if way is not None and before is not None and float(way @ before) < 0.0:
                    switches[name] += 1
                if way is not None:
                    last_way[name][i] = way
        action = driver(obs)
        action = (action + args.noise * torch.randn_like(action)).clamp(-1.0, 1.0)
        obs, _, terminated, truncated, info = envs.step(action)
        ended = (terminated | truncated).nonzero().flatten().tolist()
        for name in teachers:
            for i in ended:
                last_way[name].pop(i, None)
        episodes += len(ended)
        steps += args.num_envs
    envs.close()
    out = {"command": command_line("eval/bench_expert.py"),
           "driver": args.driver, "env_id": args.env_id, "labels": steps, "episodes_ended": episodes,
           "teachers": {name: {"ms_per_label": 1000 * times[name] / steps,
                               "plans": teacher.stats["replans"], "rows_planned": teacher.stats["plan_rows"],
                               "rows_planned_same_way": teacher.stats["same_way_rows"],
                               "rows_tracked": teacher.stats["tracked_rows"],
                               "way_around_switches": switches[name],
                               "way_around_switches_per_episode": switches[name] / max(episodes, 1)}
                        for name, teacher in teachers.items()}}
    return out


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    out = label_benchmark(args) if args.driver is not None else cost_benchmark(args)
    return save_figures(args.json, out)


def cost_benchmark(args: Args) -> dict:
    """The expert (or ``args.policy``) acting on ``args.env_id``, its calls and the environment steps timed (see the
    module docstring)."""
    policy = Timed(load_policy(args.policy, model="scalar", env_id=args.env_id))
    envs = make_vec_env(args.num_envs, "scalar", seed=1_000_000_000, num_workers=0, env_id=args.env_id)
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
    out = {"command": command_line("eval/bench_expert.py"), "policy": args.policy, "env_id": args.env_id,
           "episodes": args.episodes, "num_envs": args.num_envs, "success_rate": result["success_rate"],
           "env_steps": policy.rows, "wall_time_s": wall,
           "policy_ms_per_step": 1000 * calls.sum() / policy.rows,
           "env_ms_per_step": 1000 * float(np.sum(env_time)) / policy.rows,
           "policy_ms_per_call_median": 1000 * float(np.median(calls)),
           "policy_ms_per_call_max": 1000 * float(calls.max()), "calls": len(calls)}
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
