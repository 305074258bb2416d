"""TD3 checkpoints and shipped policies: reading them, and exporting a training checkpoint's actor to ship it.

A checkpoint (``latest.pt``, ``best.pt`` of a ``baselines/td3.py`` run) and a shipped policy (``baselines/policies/*.pt``,
written by ``export_policy``) are both dicts with ``format`` ``CHECKPOINT_FORMAT``, ``net_kwargs`` (the actor's sizes,
``ms_visavoid.policies.networks.net_kwargs``) and ``actor`` (its state dict); a shipped policy keeps only those and the
provenance (``POLICY_KEYS``). Both load with ``torch.load(weights_only=True)``: tensors and plain Python only.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ms_visavoid.policies.networks import Actor, legacy_net_kwargs

CHECKPOINT_FORMAT = "ms_visavoid.td3/1"
POLICY_KEYS = ("format", "args", "model", "net_kwargs", "actor", "global_step", "wall_time", "num_updates",
               "eval_history", "segments")
"""What ``export_policy`` keeps of a checkpoint: the actor and its provenance (no critics, optimisers or RNG)."""


def atomic_save(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary name, then rename: a kill never leaves a half-written file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint or shipped policy, loaded with ``weights_only``; a clear error for anything else."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint; pass a shipped policy (baselines/policies/*.pt) or a "
                                "latest.pt / best.pt written by baselines/td3.py")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        reason = str(e).strip().split("\n")[0].split(". ")[0][:120]
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__}: {reason}). The file is damaged or not "
                         "a torch checkpoint: use the run's other checkpoint (best.pt / latest.pt) or train again.") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a TD3 checkpoint of baselines/td3.py (format {found!r}, expected "
                         f"{CHECKPOINT_FORMAT!r}); pass a latest.pt or best.pt from a td3.py run directory.")
    return ckpt


def load_actor(path: str | Path) -> Actor:
    """The actor of a checkpoint or shipped policy, in eval mode on the CPU."""
    return rebuild_actor(load_checkpoint(path), path)


def rebuild_actor(ckpt: dict[str, Any], path: str | Path) -> Actor:
    """The actor of a loaded checkpoint (``load_checkpoint``) read from ``path``, in eval mode on the CPU."""
    try:
        actor = Actor(**legacy_net_kwargs(ckpt["net_kwargs"]))
        actor.load_state_dict(ckpt["actor"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: the actor cannot be rebuilt from this checkpoint ({type(e).__name__}: {e}); "
                         "it was written by an incompatible version of baselines/td3.py: train again.") from e
    return actor.eval()


def export_policy(checkpoint: str | Path, out: str | Path, segments: list[dict] | None = None) -> dict[str, Any]:
    """Write the actor of a training checkpoint (and how it was trained) to ``out``, small enough to ship.

    The file loads like the checkpoint itself (``ms_visavoid.policies.load_policy``); it cannot resume training.
    ``segments``: the provenance to store where the checkpoint has none (one written before td3.py recorded it), so
    that exporting the shipped file again keeps it. Returns what was written.
    """
    ckpt = load_checkpoint(checkpoint)
    missing = [k for k in POLICY_KEYS if k not in ckpt and k != "segments"]
    if missing:
        raise ValueError(f"{checkpoint}: not a training checkpoint of baselines/td3.py (missing {missing})")
    policy = {k: ckpt[k] for k in POLICY_KEYS if k in ckpt}
    policy["source"] = ckpt.get("source", str(checkpoint))  # re-exporting a shipped file keeps its origin
    if not policy.get("segments") and segments:
        policy["segments"] = segments
    atomic_save(policy, Path(out))
    return policy
