"""How well a DAgger student fits its teacher: per action dimension, the MSE of a run's actor on its own labels.

    python eval/label_fit.py runs/dagger_smooth_scalar_s0 [RUN ...] [--last 40000] [--checkpoint latest.pt]

Reads RUN/replay.npz (the aggregate dataset baselines/dagger.py saves: every visited state with the teacher's
action) and RUN/CHECKPOINT, and prints for the last ``--last`` states: the MSE of each action dimension
(dx, dy, dz, droll, dpitch, dyaw) and the share of rotation labels at the bound (|a| > 0.99, a bang-bang teacher).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ms_visavoid.policies.checkpoint import load_actor

DIMS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")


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
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--last", type=int, default=40_000)
    parser.add_argument("--checkpoint", default="latest.pt")
    args = parser.parse_args(argv)
    rows = []
    for run in args.runs:
        row = label_fit(run, args.last, args.checkpoint)
        rows.append(row)
        mse = ", ".join(f"{k} {v:.4f}" for k, v in row["mse"].items())
        print(f"{run}: MSE on its last {row['states']:,} labels: {mse}; rotation labels at the bound "
              f"{row['rotation_at_bound']:.0%}")
    return rows


if __name__ == "__main__":
    main()
