"""Can an image encoder carry every obstacle's position? The auxiliary head's regression alone, offline, on a DAgger
run's stored images and labels, for the dissertation's encoder and for wider ones.

    python eval/head_fit.py runs/dagger_clutter_depth_set_s0 --env-id Gen3ReachAvoidClutterDepth-v1 \
        --json results/variants/head_fit_clutter_depth.json

Reads RUN/replay.npz (``baselines/dagger.py``'s aggregate dataset: every stored state's image, depth where the task
has it, and obstacle label), holds out its last ``--holdout`` states (the last round's: scenes the rest did not see),
and trains each encoder of ``--encoders`` with its own linear head on the rest for ``--steps`` Adam steps on the
order-free loss (``LabelLayout.set_mse``, as ``baselines/dagger.py --aux-loss set``). Prints and saves, per encoder,
its parameters, the loss on its training batches and on the held-out states, and the held-out matched error of the
obstacles' centres (cm, per obstacle and in all). The encoders:

- ``dissertation``: ``networks.ObstacleEncoder`` (Conv1 16 4x4/4, Conv2 32 4x4/2, Fc1 128), the students' own;
- ``wide``: four 3x3 convolutions (32, 64, 64, 64; strides 2, 2, 2, 1) and a 256-unit layer;
- ``coord``: ``wide`` with the pixel's two image coordinates as two more input channels (CoordConv, Liu et al. 2018).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import tyro

from ms_visavoid.eval.figures import command_line, save_figures
from ms_visavoid.policies.networks import ObstacleEncoder
from ms_visavoid.spec import LabelLayout

ENCODERS = ("dissertation", "wide", "coord")


class Wide(nn.Module):
    """Four 3x3 convolutions and a 256-unit layer; with ``coords`` two coordinate channels are appended first."""

    def __init__(self, channels: int, coords: bool = False, feature_dim: int = 256):
        super().__init__()
        self.coords = coords
        c = channels + 2 * coords
        self.conv = nn.Sequential(nn.Conv2d(c, 32, 3, 2, 1), nn.LeakyReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.LeakyReLU(),
                                  nn.Conv2d(64, 64, 3, 2, 1), nn.LeakyReLU(), nn.Conv2d(64, 64, 3, 1, 1), nn.LeakyReLU())
        self.fc = nn.Linear(64 * 8 * 8, feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.coords:
            n, _, h, w = x.shape
            ys = torch.linspace(-1, 1, h).view(1, 1, h, 1).expand(n, 1, h, w)
            xs = torch.linspace(-1, 1, w).view(1, 1, 1, w).expand(n, 1, h, w)
            x = torch.cat([x, ys, xs], 1)
        return self.fc(self.conv(x).flatten(1))


def make_encoder(name: str, channels: int) -> tuple[nn.Module, int]:
    if name == "dissertation":
        return ObstacleEncoder((channels, 64, 64)), 128
    return Wide(channels, coords=name == "coord"), 256


@dataclass
class Args:
    run: tyro.conf.Positional[Path]
    """a baselines/dagger.py run directory with replay.npz (a visual model's)"""
    env_id: str = "Gen3ReachAvoidClutterDepth-v1"
    """the run's task (its label layout)"""
    encoders: list[str] = field(default_factory=lambda: list(ENCODERS))
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    holdout: int = 8000
    """the dataset's last states, held out"""
    seed: int = 0
    json: Path | None = None


def images(data, rows) -> torch.Tensor:
    """The stored image (and depth) of ``rows`` as floats in [0, 1] (N, C, 64, 64)."""
    parts = [data["obs_image"][rows]] + ([data["obs_depth"][rows]] if "obs_depth" in data else [])
    return torch.as_tensor(np.concatenate(parts, 1)).float() / 255.0


def centre_error(layout: LabelLayout, pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """(N, K) the distance (m) between each obstacle's centre and the estimate matched to it."""
    _, squared = layout.match(pred, label)
    return squared[..., :3].sum(-1).sqrt()


def fit(name: str, data, train: np.ndarray, held: np.ndarray, layout: LabelLayout, args: Args) -> dict:
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    channels = data["obs_image"].shape[1] + (data["obs_depth"].shape[1] if "obs_depth" in data else 0)
    encoder, width = make_encoder(name, channels)
    model = nn.Sequential(encoder, nn.LeakyReLU(), nn.Linear(width, layout.dim))
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    labels = torch.as_tensor(data["obstacle_pos"])
    start, losses = time.perf_counter(), []
    for _ in range(args.steps):
        rows = np.sort(rng.choice(train, args.batch_size, replace=False))
        loss = layout.set_mse(model(images(data, rows)), labels[rows])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        preds = torch.cat([model(images(data, held[i:i + 1024])) for i in range(0, len(held), 1024)])
    held_labels = labels[held]
    error = centre_error(layout, preds, held_labels)
    return {"encoder": name, "parameters": sum(p.numel() for p in model.parameters()),
            "train_loss_last_100": float(np.mean(losses[-100:])), "held_out_loss": float(layout.set_mse(preds, held_labels)),
            "held_out_error_cm": 100 * float(error.mean()), "held_out_error_each_cm": (100 * error.mean(0)).tolist(),
            "seconds": time.perf_counter() - start}


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv, description=__doc__)
    unknown = set(args.encoders) - set(ENCODERS)
    if unknown or not args.encoders:
        raise ValueError(f"--encoders must name some of {', '.join(ENCODERS)}, got {args.encoders}")
    torch.set_num_threads(1)
    layout = LabelLayout.of(args.env_id)
    data = np.load(args.run / "replay.npz")
    data = {k: data[k] for k in data.files if k.startswith("obs_") or k == "obstacle_pos"}
    if "obs_image" not in data or data["obstacle_pos"].shape[1] != layout.dim:
        raise ValueError(f"{args.run}/replay.npz needs a visual run's images and {layout.dim} label values of "
                         f"{args.env_id}; it has {sorted(data)} with {data['obstacle_pos'].shape[1]} label values")
    n = len(data["obstacle_pos"])
    if not 0 < args.holdout < n - args.batch_size:
        raise ValueError(f"--holdout must leave at least one batch of the {n:,} states to train on, got {args.holdout}")
    train, held = np.arange(n - args.holdout), np.arange(n - args.holdout, n)
    rows = []
    for name in args.encoders:
        row = fit(name, data, train, held, layout, args)
        rows.append(row)
        print(f"{name}: {row['parameters']:,} parameters; set MSE train {row['train_loss_last_100']:.4f}, held out "
              f"{row['held_out_loss']:.4f}; held-out centre error {row['held_out_error_cm']:.1f} cm "
              f"({', '.join(f'{e:.1f}' for e in row['held_out_error_each_cm'])}); {row['seconds']:.0f} s")
    out = {"command": command_line("eval/head_fit.py"), "run": str(args.run), "env_id": args.env_id, "states": n,
           "held_out": args.holdout, "steps": args.steps, "batch_size": args.batch_size, "encoders": rows}
    return save_figures(args.json, out) if args.json is not None else out


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as e:  # bad input: say what was wrong, without a traceback
        raise SystemExit(f"eval/head_fit.py: error: {e}") from None
