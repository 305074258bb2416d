"""A policy named on a command line, parsed once: ``PolicySpec``, the grammar every script takes (evaluation,
comparison, demonstrations, the DAgger teacher), and ``load_policy``, the one way to get a policy by name or file.

    random | naive | naive-align          rules (any observation; random is seeded)
    detour | detour:NAME=VALUE,...        the privileged detour rule, default or with other settings
    expert                                the privileged whole-arm planner
    expert:FILE.pt                        the modular baseline: the expert on FILE's obstacle estimate
    FILE.pt                               a checkpoint or shipped policy (baselines/td3.py, dagger.py)

A file may hold ``{seed}``: one model per seed (``for_seed``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import torch

from ms_visavoid.policies.expert import ExpertPolicy
from ms_visavoid.policies.rules import DetourPolicy, NaivePolicy, RandomPolicy
from ms_visavoid.policies.trained import ModularPolicy, TrainedPolicy
from ms_visavoid.spec import LabelLayout

POLICY_NAMES = ("random", "naive", "naive-align", "detour", "expert")
"""Policies known by name; ``detour:...`` and ``expert:FILE.pt`` take arguments; anything else is a .pt file."""
DETOUR_SETTINGS = ("trigger", "clearance", "lift", "band", "rot_gain", "height_weight")
"""The ``DetourPolicy`` arguments that "detour:NAME=VALUE,..." may set."""
PRIVILEGED = ("detour", "expert")
"""Kinds that read the scalar observation's obstacle label (the true obstacles)."""


def _detour_settings(text: str) -> tuple[tuple[str, float], ...]:
    """"clearance=0.35,lift=0.5" -> (("clearance", 0.35), ("lift", 0.5)), with a clear error for anything else."""
    settings: dict[str, float] = {}
    for item in filter(None, text.split(",")):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in DETOUR_SETTINGS:
            raise ValueError(f"detour:{text}: {item!r} is not NAME=VALUE with NAME one of {', '.join(DETOUR_SETTINGS)}")
        try:
            settings[name] = float(value)
        except ValueError:
            settings[name] = math.nan
        if not math.isfinite(settings[name]):
            raise ValueError(f"detour:{text}: the value of {name} must be a finite number, got {value!r}")
    if not settings:
        raise ValueError(f"detour:{text}: give at least one NAME=VALUE (NAME one of {', '.join(DETOUR_SETTINGS)})")
    return tuple(settings.items())


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """A parsed policy name: its ``kind`` (one of ``POLICY_NAMES``, "modular" or "checkpoint"), the detour rule's
    ``settings``, and the ``path`` of a checkpoint (a modular policy's perception). ``PolicySpec.parse(text)`` checks
    everything that can be checked without loading a file (a DetourPolicy is built once to check its settings)."""

    text: str
    kind: str
    settings: tuple[tuple[str, float], ...] = ()
    path: str | None = None

    @classmethod
    def parse(cls, text: str | Path) -> PolicySpec:
        text = str(text)
        if text in POLICY_NAMES:
            return cls(text, text)
        if text.startswith("detour:"):
            spec = cls(text, "detour", _detour_settings(text[len("detour:"):]))
            DetourPolicy(**dict(spec.settings))  # its own checks (band >= 0, ...), now rather than later
            return spec
        if text.startswith("expert:"):
            return cls(text, "modular", path=text[len("expert:"):])
        if Path(text).suffix != ".pt" and not Path(text).exists():
            raise ValueError(f"unknown policy {text!r}: use one of {', '.join(POLICY_NAMES)}, detour:NAME=VALUE,..., "
                             "expert:FILE.pt or a policy file (.pt)")
        return cls(text, "checkpoint", path=text)

    @property
    def privileged(self) -> bool:
        """Whether it reads the true obstacles (the scalar observation's label): the detour rule and the expert."""
        return self.kind in PRIVILEGED

    @property
    def trained(self) -> bool:
        """Whether it plays a trained model (a checkpoint, or the modular baseline's perception)."""
        return self.kind in ("checkpoint", "modular")

    @property
    def per_seed(self) -> bool:
        """Whether its file names one model per seed (``{seed}`` in it)."""
        return self.path is not None and "{seed}" in self.path

    def for_seed(self, seed: int) -> PolicySpec:
        """The spec of seed ``seed``'s model (itself where there is one model)."""
        if not self.per_seed:
            return self
        return PolicySpec(self.text.replace("{seed}", str(seed)), self.kind, self.settings,
                          self.path.replace("{seed}", str(seed)))

    def model(self, default: str = "visual") -> str | None:
        """The observation it reads: "scalar" for the privileged rules, ``default`` for random and naive (their actions do
        not depend on it), None for a trained model (its file says: load it)."""
        return "scalar" if self.privileged else None if self.trained else default

    def load(self, model: str = "visual", seed: int = 0, device: torch.device | str = "cpu", env_id: str | None = None):
        """The policy. ``model``: the observation random and naive read; ``seed``: random's generator (and the model
        of a ``{seed}`` file); ``env_id``: the task whose scalar observation the detour rule and the expert parse (None:
        the registered task its width names)."""
        spec = self.for_seed(seed)
        layout = LabelLayout.of(env_id) if env_id is not None else None
        if spec.kind == "random":
            return RandomPolicy(model, seed)
        if spec.kind in ("naive", "naive-align"):
            return NaivePolicy(model, align=spec.kind == "naive-align")
        if spec.kind == "detour":
            return DetourPolicy(layout=layout, **dict(spec.settings))
        if spec.kind == "expert":
            return ExpertPolicy(layout=layout)
        if spec.kind == "modular":
            return ModularPolicy(TrainedPolicy.load(spec.path, device))
        return TrainedPolicy.load(spec.path, device)


def load_policy(spec: str | Path | PolicySpec, model: str = "visual", seed: int = 0, device: torch.device | str = "cpu",
                env_id: str | None = None):
    """A policy by name or file (the grammar of ``PolicySpec``; see this module's docstring): ``PolicySpec.parse(spec)
    .load(model, seed, device, env_id)``."""
    return (spec if isinstance(spec, PolicySpec) else PolicySpec.parse(spec)).load(model, seed, device, env_id)
