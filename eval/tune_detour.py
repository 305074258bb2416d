"""Choose the detour rule's smoothing on tuning scenes: success of ``DetourPolicy`` for each (band, rot_gain).

    python eval/tune_detour.py --json eval/results/tune_detour.json

The scenes are seeded from ``--first-seed`` (7 * 10^8), apart from training (0 .. ~10^7), the reset scenes of
baselines/dagger.py (5 * 10^8 ..), the final evaluation (10^9 ..) and the in-training evaluations (1.5 * 10^9 ..), so
nothing is tuned on the scenes a result is reported on. Every configuration plays the same ``--episodes`` scenes through
``ms_visavoid.evaluation.evaluate``. ``band`` = 0 and ``rot_gain`` = 1 is the learning notes' switching rule.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from ms_visavoid.evaluation import evaluate, git_commit
from ms_visavoid.policies import DetourPolicy
from ms_visavoid.vector import make_vec_env


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bands", type=float, nargs="+", default=[0.0, 0.05])
    parser.add_argument("--rot-gains", type=float, nargs="+", default=[1.0, 5.0, 10.0, 15.0])
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--first-seed", type=int, default=700_000_000)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    t0, commit = time.time(), git_commit()
    envs = make_vec_env(10, "scalar", seed=args.first_seed, num_workers=2)
    rows = []
    try:
        for band in args.bands:
            for rot_gain in args.rot_gains:
                t = time.time()
                r = evaluate(DetourPolicy(band=band, rot_gain=rot_gain), envs, args.episodes, seed=args.first_seed)
                row = {"band": band, "rot_gain": rot_gain,
                       **{k: r[k] for k in ("success_rate", "collision_obstacle_rate", "collision_self_rate",
                                            "collision_workspace_rate", "timeout_rate", "episode_length")},
                       "wall_time_s": time.time() - t}
                rows.append(row)
                print(f"band {band:.2f}, rot_gain {rot_gain:5.1f}: success {row['success_rate']:.1%} (obstacle "
                      f"{row['collision_obstacle_rate']:.1%}, self {row['collision_self_rate']:.1%}, workspace "
                      f"{row['collision_workspace_rate']:.1%}, timeout {row['timeout_rate']:.1%}), length "
                      f"{row['episode_length']:.1f} ({row['wall_time_s']:.0f} s)", flush=True)
    finally:
        envs.close()
    out = {"episodes": args.episodes, "first_seed": args.first_seed, "rows": rows, "git_commit": commit,
           "command": shlex.join(["python", "eval/tune_detour.py", *(sys.argv[1:] if argv is None else argv)]),
           "wall_time_s": time.time() - t0}
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
