"""Training curves as the dissertation's Figures 24 and 25, from run directories or shipped policies.

    python eval/plot.py runs/td3_visual_s* runs/td3_scalar_s* --random results/random.json --naive results/naive.json \
        --out figures

(installed: ``ms-visavoid-plot ...``).

Reads each run's ``log.jsonl`` (baselines/td3.py or baselines/dagger.py: ``kind: eval`` lines with step, wall_time,
success_rate, episodic_reward, episode_length; ``kind: train`` lines with TD3's aux_loss or DAgger's obstacle_loss), or
a shipped policy's ``eval_history`` (a .pt in baselines/policies/, whose run directory is gone), groups the runs by
model (the checkpoint's, else "visual" / "scalar" in the directory name, else the directory name; ``--labels``
overrides) and plots per group the mean over runs with a min-max band (``--band std``: mean +- std). Runs are
interpolated onto the steps of the group's runs where they overlap. Random and naive are horizontal lines (mean,
with a +-std band over seeds) read from eval/evaluate.py JSON files. Writes success_rate.png, episodic_reward.png,
episode_length.png, figure24.png (the three side by side) and aux_loss.png (Figure 25) into ``--out``.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

from ms_visavoid.policies.checkpoint import load_checkpoint  # noqa: E402
from ms_visavoid.tools.cli import run_command_line

PANELS = [("success_rate", "success rate (%)", 100.0), ("episodic_reward", "episodic reward", 1.0),
          ("episode_length", "episode length", 1.0)]


@dataclass
class Args:
    runs: tyro.conf.Positional[list[Path]]
    """run directories (each with a log.jsonl) or shipped policies (.pt, their in-training evaluations)"""
    out: Path = Path("figures")
    """output directory for the PNGs"""
    random: Path | None = None
    """eval/evaluate.py JSON of the random policy (a horizontal baseline)"""
    naive: Path | None = None
    """eval/evaluate.py JSON of the naive policy (a horizontal baseline)"""
    labels: list[str] = field(default_factory=list)
    """one group label per run directory (default: the run's model)"""
    band: Literal["minmax", "std"] = "minmax"
    """the band around the mean over runs"""
    x: Literal["step", "wall_time"] = "step"
    """horizontal axis: environment steps, or the training loop's wall time in hours (what a setting buys per hour)"""
    max_x: float | None = None
    """drop points past this x (steps, or hours with --x wall_time): compare runs of different lengths at one budget"""


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def read_run(run: Path) -> list[dict]:
    """A run directory's log, or a shipped policy's in-training evaluations (as ``kind: eval`` records)."""
    if run.suffix == ".pt":
        return [dict(r, kind="eval") for r in load_checkpoint(run)["eval_history"]]
    log = run / "log.jsonl"
    if not log.is_file():
        raise FileNotFoundError(f"{log}: no such training log; pass run directories written by baselines/td3.py or "
                                "baselines/dagger.py, or shipped policies (.pt)")
    return read_log(log)


def run_model(run_dir: Path) -> str:
    """The model a run trained: its checkpoint's, else guessed from the directory name."""
    for path in ([run_dir] if run_dir.suffix == ".pt" else [run_dir / "latest.pt", run_dir / "best.pt"]):
        if path.is_file():
            try:
                model = load_checkpoint(path).get("model")
            except ValueError:
                model = None
            if model:
                return str(model)
    for model in ("visual", "scalar"):
        if model in run_dir.name:
            return model
    return run_dir.name


X_LABELS = {"step": "environment steps", "wall_time": "wall time (hours)"}
X_SCALE = {"step": 1.0, "wall_time": 1 / 3600}


def series(records: list[dict], kind: str, key: str, x: str = "step",
           max_x: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    rows = sorted((r[x] * X_SCALE[x], r[key]) for r in records if r.get("kind") == kind and r.get(key) is not None
                  and (max_x is None or r[x] * X_SCALE[x] <= max_x))
    if not rows:
        return np.zeros(0), np.zeros(0)
    steps, values = (np.array(x, dtype=np.float64) for x in zip(*rows, strict=True))
    return steps, values


def aggregate(curves: list[tuple[np.ndarray, np.ndarray]], band: str) -> tuple[np.ndarray, ...] | None:
    """Mean and band of several (steps, values) curves on the steps where all of them are defined."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return None
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    grid = np.unique(np.concatenate([c[0] for c in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    if len(grid) == 0:
        return None
    values = np.stack([np.interp(grid, s, v) for s, v in curves])
    mean = values.mean(0)
    if band == "std":
        return grid, mean, mean - values.std(0), mean + values.std(0)
    return grid, mean, values.min(0), values.max(0)


def baseline(path: Path | None, key: str, scale: float) -> tuple[float, float] | None:
    if path is None:
        return None
    value = json.loads(path.read_text())[key]
    return scale * value["mean"], scale * value["std"]


def draw_panel(ax, groups: dict[str, list[list[dict]]], key: str, title: str, scale: float, args: Args) -> None:
    for label, logs in sorted(groups.items()):
        agg = aggregate([(s, v * scale) for s, v in (series(log, "eval", key, args.x, args.max_x) for log in logs)], args.band)
        if agg is None:
            continue
        grid, mean, low, high = agg
        (line,) = ax.plot(grid, mean, label=f"{label} ({len(logs)} run{'s' * (len(logs) > 1)})")
        ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.25, linewidth=0)
    for name, path, color in (("random", args.random, "tab:gray"), ("naive", args.naive, "tab:red")):
        ref = baseline(path, key, scale)
        if ref is not None:
            ax.axhline(ref[0], color=color, linestyle="--", label=name)
            ax.axhspan(ref[0] - ref[1], ref[0] + ref[1], color=color, alpha=0.12, linewidth=0)
    ax.set_title(title)
    ax.set_xlabel(X_LABELS[args.x])
    ax.grid(alpha=0.3)


def save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: Args) -> list[Path]:
    if args.labels and len(args.labels) != len(args.runs):
        raise ValueError(f"--labels needs one label per run directory ({len(args.runs)}), got {len(args.labels)}")
    groups: dict[str, list[list[dict]]] = defaultdict(list)
    for k, run in enumerate(args.runs):
        groups[args.labels[k] if args.labels else run_model(run)].append(read_run(run))
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    for key, title, scale in PANELS:
        fig, ax = plt.subplots(figsize=(6, 4))
        draw_panel(ax, groups, key, title, scale, args)
        ax.legend(fontsize=8)
        save(fig, args.out / f"{key}.png")
        written.append(args.out / f"{key}.png")
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    for ax, (key, title, scale) in zip(axes, PANELS, strict=True):
        draw_panel(ax, groups, key, title, scale, args)
    axes[0].legend(fontsize=8)
    save(fig, args.out / "figure24.png")
    written.append(args.out / "figure24.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    drawn = False
    for label, logs in sorted(groups.items()):
        key = "aux_loss" if any("aux_loss" in r for log in logs for r in log) else "obstacle_loss"  # TD3's or DAgger's
        agg = aggregate([series(log, "train", key, args.x, args.max_x) for log in logs], args.band)
        if agg is None:
            continue
        grid, mean, low, high = agg
        (line,) = ax.plot(grid, mean, label=label)
        ax.fill_between(grid, np.maximum(low, 1e-12), high, color=line.get_color(), alpha=0.25, linewidth=0)
        drawn = True
    if drawn:
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no auxiliary loss in these logs (scalar runs)", ha="center", va="center", transform=ax.transAxes)
    ax.set_title("auxiliary loss (obstacle position MSE)")
    ax.set_xlabel(X_LABELS[args.x])
    ax.grid(alpha=0.3)
    save(fig, args.out / "aux_loss.png")
    written.append(args.out / "aux_loss.png")
    for path in written:
        print(path)
    return written


def cli() -> None:
    """``python eval/plot.py`` and the console script ``ms-visavoid-plot``."""
    run_command_line(lambda: main(tyro.cli(Args)), "eval/plot.py")


if __name__ == "__main__":
    cli()
