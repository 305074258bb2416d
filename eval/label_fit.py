"""How well a DAgger student fits its teacher: per action dimension, the MSE of a run's actor on its own labels.

    python eval/label_fit.py runs/dagger_smooth_scalar_s0 [RUN ...] [--last 40000] [--checkpoint latest.pt]

Reads RUN/replay.npz (the aggregate dataset baselines/dagger.py saves: every visited state with the teacher's
action) and RUN/CHECKPOINT, and prints for the last ``--last`` states: the MSE of each action dimension
(dx, dy, dz, droll, dpitch, dyaw) and the share of rotation labels at the bound (|a| > 0.99, a bang-bang teacher).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from ms_visavoid.policies.checkpoint import load_actor

DIMS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")


@dataclass
class Args:
    runs: tyro.conf.Positional[list[Path]]
    """run directories of baselines/dagger.py (each with replay.npz and the checkpoint)"""
    last: int = 40_000
    """how many of the dataset's last states to score"""
    checkpoint: str = "latest.pt"
    """the checkpoint in each run directory whose actor is scored"""


def label_fit(run: Path, last: int, checkpoint: str) -> dict:
    data = np.load(run / "replay.npz")
    actor = load_actor(run / checkpoint)
    labels = torch.as_tensor(data["action"][-last:])
    obs = {k[len("obs_"):]: torch.as_tensor(data[k][-last:]) for k in data.files if k.startswith("obs_")}
    with torch.no_grad():
        actions = torch.cat([actor({k: v[i:i + 1024] for k, v in obs.items()} if actor.model == "visual"
                                   else obs["state"][i:i + 1024]) for i in range(0, len(labels), 1024)])
    mse = ((actions - labels) ** 2).mean(0)
    return {"run": str(run), "states": len(labels), "mse": dict(zip(DIMS, mse.tolist(), strict=True)),
            "rotation_at_bound": (labels[:, 3:].abs() > 0.99).float().mean().item()}


def main(argv: list[str] | None = None) -> list[dict]:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if not args.runs or args.last < 1:
        raise ValueError(f"give one or more run directories and --last >= 1, got {args.runs} and --last {args.last}")
    rows = []
    for run in args.runs:
        row = label_fit(run, args.last, args.checkpoint)
        rows.append(row)
        mse = ", ".join(f"{k} {v:.4f}" for k, v in row["mse"].items())
        print(f"{run}: MSE on its last {row['states']:,} labels: {mse}; rotation labels at the bound "
              f"{row['rotation_at_bound']:.0%}")
    return rows


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as e:  # bad input: say what was wrong, without a traceback
        raise SystemExit(f"eval/label_fit.py: error: {e}") from None
