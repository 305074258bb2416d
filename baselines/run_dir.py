"""A training run's directory: checkpoints, resume, provenance and the log, for baselines/td3.py and dagger.py
(what else the two share: ``ms_visavoid.baselines.common``).

    run_dir/latest.pt    every checkpoint_freq steps and at the end: networks, optimisers, counters, RNG states
    run_dir/replay.npz   the replay buffer, saved just before latest.pt
    run_dir/best.pt      the checkpoint of the best in-training evaluation (mean return)
    run_dir/log.jsonl    one line per evaluation ("kind": "eval") and every log_freq steps ("kind": "train")

Every file is written to a temporary name and renamed, so a kill never leaves a half-written one. Every checkpoint
lists the run's segments (its start and each resume: step, commit, machine, command line), which the model card of
a shipped policy quotes, and the script that wrote it (``script``: the arguments' ``Args.SCRIPT``), which resume
checks and error messages name. ``python eval/plot.py RUN_DIR --out RUN_DIR/curves`` draws the log.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from ms_visavoid.policies.checkpoint import CHECKPOINT_FORMAT, atomic_save, load_checkpoint, written_by
from ms_visavoid.tools.evaluation import git_commit


@dataclass
class TrainState:
    """The loop's counters, saved in every checkpoint."""

    global_step: int = 0
    update_fraction: float = 0.0
    wall_time: float = 0.0
    best_return: float = -float("inf")
    last_eval_step: int = -1
    eval_history: list[dict] = field(default_factory=list)
    segments: list[dict] = field(default_factory=list)
    """one entry per start or resume: step, commit, command, machine (what a model card needs)"""
    failed_scenes: list[int] = field(default_factory=list)
    """``--replay-failed-scenes`` (td3.py, dagger.py): the episode seeds of the scenes kept for replay, oldest first"""


def args_to_dict(args: Any) -> dict[str, Any]:
    """A dataclass of arguments as plain values (paths as strings), for a checkpoint."""
    return {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(args).items()}


def args_from_dict(cls: type, saved: dict[str, Any], upgrade: Any = None) -> Any:
    """``cls`` from ``args_to_dict``'s output, through ``upgrade`` (old names to today's) where given; unknown keys (from
    another version) are ignored."""
    saved = upgrade(saved) if upgrade is not None else saved
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {k: v for k, v in saved.items() if k in fields}
    for name, value in kwargs.items():  # paths were saved as strings (run_dir, td3.py's init_actor and demos)
        if value is not None and "Path" in str(fields[name].type):
            kwargs[name] = Path(value)
    return cls(**kwargs)


def machine_info(device: torch.device) -> str:
    """CPU model and core count (and the GPU, if training on one), torch version."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = f"{cpu}, {os.cpu_count()} cores"
    if device.type == "cuda":
        info += f", {torch.cuda.get_device_name(device)}"
    return f"{info}; torch {torch.__version__}"


def new_segment(step: int, device: torch.device) -> dict[str, Any]:
    """The provenance of a start or resume at ``step``: commit, machine, command line, time."""
    return {"step": step, "commit": git_commit(), "machine": machine_info(device), "argv": list(sys.argv),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def rng_state(replay_rng: np.random.Generator) -> dict[str, Any]:
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "numpy": (kind, keys.tolist(), pos, has_gauss, gauss),
             "python": random.getstate(), "replay": replay_rng.bit_generator.state}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any], replay_rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, gauss))
    random.setstate(state["python"])
    replay_rng.bit_generator.state = state["replay"]
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_payload(args: Any, agent: Any, state: TrainState, replay_rng: np.random.Generator) -> dict[str, Any]:
    return {"format": CHECKPOINT_FORMAT, "script": type(args).SCRIPT, "args": args_to_dict(args), "model": args.model,
            **agent.state_dict(), **dataclasses.asdict(state), "rng": rng_state(replay_rng), "replay_file": "replay.npz"}


def save_best(run_dir: Path, args: Any, agent: Any, state: TrainState, rng: np.random.Generator) -> None:
    atomic_save(checkpoint_payload(args, agent, state, rng), run_dir / "best.pt")


def save_latest(run_dir: Path, args: Any, agent: Any, state: TrainState, buffer: Any, rng: np.random.Generator) -> None:
    """replay.npz first, then latest.pt (a kill between the two leaves a buffer a little ahead: harmless)."""
    buffer.save(run_dir / "replay.npz", state.global_step)
    atomic_save(checkpoint_payload(args, agent, state, rng), run_dir / "latest.pt")


def restore(run_dir: Path, args: Any, agent: Any, buffer: Any, rng: np.random.Generator) -> TrainState:
    """Load latest.pt and replay.npz into ``agent``, ``buffer`` and ``rng``; returns the loop's counters."""
    path = run_dir / "latest.pt"
    ckpt = load_checkpoint(path)
    saved = ckpt["args"]
    for name in ("model", "buffer_size"):
        if saved[name] != getattr(args, name):
            raise ValueError(f"{path} ({written_by(ckpt)}) was trained with --{name.replace('_', '-')} {saved[name]}, not "
                             f"{getattr(args, name)}; resume with the same value or choose another --run-dir.")
    changed = {k: (saved[k], v) for k, v in args_to_dict(args).items() if k in saved and saved[k] != v and k != "resume"}
    if changed:
        print(f"resume: changed since the checkpoint (saved, now): {changed}")
    agent.load_state_dict(ckpt)
    set_rng_state(ckpt["rng"], rng)
    defaults = TrainState()
    state = TrainState(**{f.name: ckpt.get(f.name, getattr(defaults, f.name)) for f in dataclasses.fields(TrainState)})
    replay = run_dir / ckpt["replay_file"]
    if replay.is_file():
        step = buffer.load(replay)
        if step != state.global_step:
            print(f"resume: {replay} was saved at step {step}, latest.pt at {state.global_step}; using it anyway")
    else:
        print(f"resume: no {replay}; continuing with an empty replay buffer")
    print(f"resume: step {state.global_step:,}, {agent.num_updates:,} updates, {buffer.size:,} transitions")
    return state


def check_script(cls: type, latest: Path) -> dict[str, Any]:
    """The checkpoint ``latest``, if the script whose arguments are ``cls`` wrote it; else a clear error."""
    ckpt = load_checkpoint(latest)
    if written_by(ckpt) != cls.SCRIPT:
        raise ValueError(f"{latest} was written by {written_by(ckpt)}, not {cls.SCRIPT}: resume it with that script, "
                         "or choose another --run-dir")
    return ckpt


def begin_run(args: Any) -> tuple[bool, torch.device, np.random.Generator, int]:
    """Check ``args.run_dir``, pick the device and seed torch, numpy and python's random. Returns whether the run
    resumes, the device, the generator that samples batches, and the seed of the training environments."""
    run_dir, latest = args.run_dir, args.run_dir / "latest.pt"
    run_dir.mkdir(parents=True, exist_ok=True)
    resuming = args.resume and latest.is_file()
    if latest.exists() and not resuming:
        raise ValueError(f"{latest} exists: pass --resume to continue that run, or choose another --run-dir")
    saved = check_script(type(args), latest) if resuming else None
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    # On resume, seeds past any the earlier segments can have used (row i's k-th episode: seed + i + k * num_envs).
    train_seed = args.seed + (saved["global_step"] + args.num_envs if resuming else 0)
    return resuming, device, rng, train_seed


def start_state(args: Any, agent: Any, buffer: Any, rng: np.random.Generator, resuming: bool,
                device: torch.device) -> TrainState:
    """The loop's counters: restored from latest.pt (with ``agent``, ``buffer`` and ``rng``, the log cut back to the
    checkpoint) or fresh (the log emptied); either way with this segment's provenance appended."""
    run_dir, log_path = args.run_dir, args.run_dir / "log.jsonl"
    if resuming:
        state = restore(run_dir, args, agent, buffer, rng)
        truncate_log(log_path, state.global_step)
    else:
        if args.resume:
            print(f"resume: no {run_dir / 'latest.pt'}; starting a fresh run")
        log_path.unlink(missing_ok=True)
        state = TrainState()
    state.segments.append(new_segment(state.global_step, device))
    return state


def parse_resumable(cls: type, resolve: Any, argv: Any = None, upgrade: Any = None) -> Any:
    """tyro's CLI for the dataclass ``cls``; with ``--resume`` and an existing latest.pt (in the run directory
    ``resolve(args)`` fills in), the saved arguments become the defaults."""
    args = tyro.cli(cls, args=argv)
    latest = resolve(args).run_dir / "latest.pt"
    if args.resume and latest.is_file():
        saved = dataclasses.replace(args_from_dict(cls, check_script(cls, latest)["args"], upgrade), resume=True)
        args = tyro.cli(cls, args=argv, default=saved)
    return args


# ------------------------------------------------------------------------------------------------ log
def log_line(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def read_log(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_log(path: Path, step: int) -> None:
    """Drop the lines written after the checkpoint at ``step`` (they will be written again)."""
    records = [r for r in read_log(path) if r["step"] <= step]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    os.replace(tmp, path)


class Means:
    """Running means of logged values since the last ``pop``."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, values: dict[str, float]) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
            self.counts[k] = self.counts.get(k, 0) + 1

    def pop(self) -> dict[str, float]:
        means = {k: self.sums[k] / self.counts[k] for k in self.sums}
        self.sums, self.counts = {}, {}
        return means
