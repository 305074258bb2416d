"""What a new scene costs on a task with obstacle sizes: a full reset that rebuilds the scene (a reconfiguration, what
``ms_visavoid.vector`` does at every full reset of such a task) against a reset that draws the sizes and swaps the
obstacles' render bodies (``obstacle_size_per_episode=True``), and a plain reset that keeps the sizes.

    python eval/bench_reset.py [--env-id Gen3ReachAvoidClutter-v1] [--resets 20] [--repeats 3] \
        [--json results/bench_reset.json]

In one process, both observation kinds a run uses (``state_dict`` for the scalar model and the teacher's reset scenes,
``segmentation`` for the visual model, whose reset renders the first image); each way is timed ``--repeats`` times
round-robin over ``--resets`` resets seeded 0, 1, ...: the figure is the median ms per reset, with the range beside it
(the machine is shared). Run it alone: on 2 cores anything beside it moves the figures.
"""

from __future__ import annotations

import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import tyro

import ms_visavoid  # noqa: F401  (registers the tasks)
from ms_visavoid.eval.figures import command_line, save_figures
from ms_visavoid.spec import CLUTTER_TASK_ID, check_task_id
from ms_visavoid.tools.evaluation import git_commit

WAYS = {
    "rebuild": (dict(), dict(reconfigure=True)),
    "per_episode": (dict(obstacle_size_per_episode=True), None),
    "keep_sizes": (dict(), None),
}
"""way -> (task arguments, reset options)."""


@dataclass
class Args:
    env_id: str = CLUTTER_TASK_ID
    """a task with an obstacle size range"""
    resets: int = 20
    """resets per sample"""
    repeats: int = 3
    """samples per way and observation mode (round-robin)"""
    json: Path | None = None
    """write the figures as JSON here"""


def sample(env, options, resets: int) -> float:
    began = time.perf_counter()
    for seed in range(resets):
        env.reset(seed=seed, options=options)
    return (time.perf_counter() - began) / resets * 1e3


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv, description=__doc__)
    check_task_id(args.env_id, "--env-id")
    if args.resets < 1 or args.repeats < 1:
        raise ValueError(f"--resets and --repeats must be >= 1, got {args.resets} and {args.repeats}")
    figures = {}
    for obs_mode in ("state_dict", "segmentation"):
        envs = {way: gym.make(args.env_id, obs_mode=obs_mode, **kwargs) for way, (kwargs, _) in WAYS.items()}
        samples = {way: [] for way in WAYS}
        for _ in range(args.repeats):
            for way, (_, options) in WAYS.items():
                samples[way].append(sample(envs[way], options, args.resets))
        for env in envs.values():
            env.close()
        figures[obs_mode] = {way: dict(ms_per_reset=statistics.median(s), range=[min(s), max(s)])
                             for way, s in samples.items()}
        rebuild = figures[obs_mode]["rebuild"]["ms_per_reset"]
        for way in WAYS:
            ms = figures[obs_mode][way]["ms_per_reset"]
            lo, hi = figures[obs_mode][way]["range"]
            print(f"{obs_mode:>12} {way:>11}: {ms:8.1f} ms a reset (range {lo:.1f}-{hi:.1f}), "
                  f"rebuild / this {rebuild / ms:6.1f}")
    out = dict(command=command_line("eval/bench_reset.py"), git_commit=git_commit(), machine=platform.node(),
               env_id=args.env_id, resets=args.resets, repeats=args.repeats, figures=figures)
    return save_figures(args.json, out, echo=False) if args.json is not None else out


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as e:  # bad input: say what was wrong, without a traceback
        raise SystemExit(f"eval/bench_reset.py: error: {e}") from None
