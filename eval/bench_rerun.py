"""What Rerun recording costs evaluation: the naive policy on one in-process env, with and without an EpisodeRecorder.

    python eval/bench_rerun.py --episodes 20 --repeats 3 --json results/bench_rerun.json

Runs alternate (plain, recorded, plain, ...) after a warm-up, so drifting load on a shared machine hits both;
the overhead is median(recorded) / median(plain) - 1, the recorded time including the recorder's start and close.
``--rgb-episodes`` also times the optional render-camera stream on that many episodes (costly: a render and a
JPEG per step). Prints the figures and writes them as JSON.
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from ms_visavoid.eval.figures import command_line, save_figures


@dataclass
class Args:
    episodes: int = 20
    """episodes per timed run"""
    repeats: int = 3
    """timed runs with and without recording (alternating)"""
    seed: int = 0
    """the episodes are seeded seed .. seed + episodes - 1"""
    rgb_episodes: int = 0
    """if > 0, also time recording with the render camera on this many episodes"""
    json: Path = Path("results/bench_rerun.json")
    """where to write the figures"""


def timed(policy, envs, episodes: int, seed: int, path: Path | None = None, rgb: bool = False) -> tuple[float, dict]:
    from ms_visavoid.tools.evaluation import evaluate
    from ms_visavoid.tools.viz import EpisodeRecorder

    t0 = time.perf_counter()
    if path is None:
        result = evaluate(policy, envs, episodes, seed=seed)
    else:
        with EpisodeRecorder(path, max_episodes=None, rgb=rgb) as recorder:
            result = evaluate(policy, envs, episodes, recorder=recorder, seed=seed)
    return time.perf_counter() - t0, result


def main(args: Args) -> dict:
    import torch

    from ms_visavoid.policies import NaivePolicy
    from ms_visavoid.vector import make_vec_env

    torch.set_num_threads(1)
    policy = NaivePolicy("visual")
    envs = make_vec_env(1, "visual", seed=args.seed, num_workers=0)
    plain, recorded, sizes = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            timed(policy, envs, 2, args.seed)  # warm-up
            for r in range(args.repeats):
                dt, result = timed(policy, envs, args.episodes, args.seed)
                plain.append(dt)
                path = Path(tmp) / f"bench_{r}.rrd"
                dt_rec, result_rec = timed(policy, envs, args.episodes, args.seed, path)
                recorded.append(dt_rec)
                sizes.append(path.stat().st_size)
                assert result_rec["records"] == result["records"], "recording changed the episodes"
            steps = sum(r["length"] for r in result["records"])
            rgb = None
            if args.rgb_episodes > 0:
                n = args.rgb_episodes
                dt_plain, res = timed(policy, envs, n, args.seed)
                path = Path(tmp) / "bench_rgb.rrd"
                dt_rgb, _ = timed(policy, envs, n, args.seed, path, rgb=True)
                rgb_steps = sum(r["length"] for r in res["records"])
                rgb = {"episodes": n, "steps": rgb_steps, "plain_s": dt_plain, "recorded_s": dt_rgb,
                       "overhead": dt_rgb / dt_plain - 1, "ms_per_step": 1000 * (dt_rgb - dt_plain) / rgb_steps,
                       "file_bytes": path.stat().st_size}
        finally:
            envs.close()
    p, r = statistics.median(plain), statistics.median(recorded)
    out = {
        "policy": "naive", "num_envs": 1, "num_workers": 0, "episodes": args.episodes, "steps": steps,
        "plain_s": plain, "recorded_s": recorded, "overhead": r / p - 1,
        "ms_per_step_plain": 1000 * p / steps, "ms_per_step_logging": 1000 * (r - p) / steps,
        "file_bytes": statistics.median(sizes), "bytes_per_step": statistics.median(sizes) / steps,
        "rgb": rgb,
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "command": command_line("eval/bench_rerun.py"),
    }
    print(f"naive, 1 env, {args.episodes} episodes ({steps} steps), median of {args.repeats}: plain {p:.2f} s, "
          f"recorded {r:.2f} s -> overhead {out['overhead']:+.1%} ({out['ms_per_step_logging']:.3f} ms per step); "
          f"file {out['file_bytes'] / 1e6:.2f} MB ({out['bytes_per_step']:.0f} B per step)")
    if rgb:
        print(f"with the render camera, {rgb['episodes']} episodes: overhead {rgb['overhead']:+.1%} "
              f"({rgb['ms_per_step']:.1f} ms per step), file {rgb['file_bytes'] / 1e6:.2f} MB")
    return save_figures(args.json, out, echo=False)


if __name__ == "__main__":
    main(tyro.cli(Args))
