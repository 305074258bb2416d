"""Training checkpoints and shipped policies: reading them, and exporting a training checkpoint's actor to ship it.

A checkpoint (``latest.pt``, ``best.pt`` of a ``baselines/td3.py`` or ``baselines/dagger.py`` run) and a shipped policy
(``baselines/policies/*.pt``, written by ``export_policy``) are both dicts with ``format`` ``CHECKPOINT_FORMAT``,
``net_kwargs`` (the actor's sizes, ``ms_visavoid.policies.networks.net_kwargs``), ``actor`` (its state dict) and
``script`` (the training script that wrote it; ``written_by`` reads it, or infers it for a file from before the field);
a shipped policy keeps only those and the provenance (``POLICY_KEYS``). Both load with ``torch.load(weights_only=True)``:
tensors and plain Python only.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ms_visavoid.policies.networks import Actor, legacy_net_kwargs

CHECKPOINT_FORMAT = "ms_visavoid.td3/1"
"""The format of every checkpoint and shipped policy, TD3's and DAgger's alike (the name predates DAgger)."""
TRAINING_SCRIPTS = ("baselines/td3.py", "baselines/dagger.py")
"""The scripts that write checkpoints (their ``Args.SCRIPT``, stored in each checkpoint's ``script``)."""
POLICY_KEYS = ("format", "script", "args", "model", "net_kwargs", "actor", "global_step", "wall_time", "num_updates",
               "eval_history", "segments")
"""What ``export_policy`` keeps of a checkpoint: the actor and its provenance (no critics, optimisers or RNG)."""
OPTIONAL_KEYS = ("script", "segments")
"""Keys of ``POLICY_KEYS`` that files written before they were recorded lack."""


def written_by(ckpt: dict[str, Any]) -> str:
    """The training script that wrote a checkpoint (or the training checkpoint a shipped policy was exported from): its
    ``script``, or for a file from before that field, the script whose arguments it holds (only dagger.py's have
    ``expert_steps``)."""
    if ckpt.get("script"):
        return ckpt["script"]
    return "baselines/dagger.py" if "expert_steps" in (ckpt.get("args") or {}) else "baselines/td3.py"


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
                                "latest.pt / best.pt written by baselines/td3.py or baselines/dagger.py")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        reason = str(e).strip().split("\n")[0].split(". ")[0][:120]
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__}: {reason}). The file is damaged or not "
                         "a torch checkpoint: use the run's other checkpoint (best.pt / latest.pt) or train again.") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a checkpoint of baselines/td3.py or baselines/dagger.py (format {found!r}, "
                         f"expected {CHECKPOINT_FORMAT!r}); pass a latest.pt or best.pt from a td3.py or dagger.py run "
                         "directory, or a shipped policy (baselines/policies/*.pt).")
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
                         f"it was written by an incompatible version of {written_by(ckpt)}: train again.") from e
    return actor.eval()


def export_policy(checkpoint: str | Path, out: str | Path, segments: list[dict] | None = None) -> dict[str, Any]:
    """Write the actor of a training checkpoint (and how it was trained) to ``out``, small enough to ship.

    The file loads like the checkpoint itself (``ms_visavoid.policies.load_policy``); it cannot resume training.
    ``segments``: the provenance to store where the checkpoint has none (one written before the training scripts
    recorded it), so that exporting the shipped file again keeps it. Returns what was written.
    """
    ckpt = load_checkpoint(checkpoint)
    missing = [k for k in POLICY_KEYS if k not in ckpt and k not in OPTIONAL_KEYS]
    if missing:
        raise ValueError(f"{checkpoint}: not a training checkpoint of {written_by(ckpt)} (missing {missing})")
    policy = {k: ckpt[k] for k in POLICY_KEYS if k in ckpt}
    policy["script"] = written_by(ckpt)
    policy["source"] = ckpt.get("source", str(checkpoint))  # re-exporting a shipped file keeps its origin
    if not policy.get("segments") and segments:
        policy["segments"] = segments
    atomic_save(policy, Path(out))
    return policy
