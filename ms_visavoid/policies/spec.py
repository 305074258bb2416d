"""A policy named on a command line, parsed once: ``PolicySpec``, the grammar every script takes (evaluation,
comparison, demonstrations, the DAgger teacher), and ``load_policy``, the one way to get a policy by name or file.

    random | naive | naive-align          rules (any observation; random is seeded)
    detour | detour:NAME=VALUE,...        the privileged detour rule, default or with other settings
    field | field:NAME=VALUE,...          the privileged navigation-field rule (several obstacles), default or other
    expert                                the privileged whole-arm planner
    expert:FILE.pt                        the modular baseline: the expert on FILE's obstacle estimate
    expert:FILE.pt,hold=M                 the same, replanning only where an estimated centre moved > M metres
    FILE.pt                               a checkpoint or shipped policy (baselines/td3.py, dagger.py)

A file may hold ``{seed}``: one model per seed (``for_seed``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import torch

from ms_visavoid.policies.expert import ExpertPolicy
from ms_visavoid.policies.field import FieldPolicy
from ms_visavoid.policies.rules import DetourPolicy, NaivePolicy, RandomPolicy
from ms_visavoid.policies.trained import ModularPolicy, TrainedPolicy
from ms_visavoid.spec import LabelLayout

POLICY_NAMES = ("random", "naive", "naive-align", "detour", "field", "expert")
"""Policies known by name; ``detour:...``, ``field:...`` and ``expert:FILE.pt`` take arguments; anything else is a .pt
file."""
DETOUR_SETTINGS = ("trigger", "clearance", "lift", "band", "rot_gain", "height_weight")
"""The ``DetourPolicy`` arguments that "detour:NAME=VALUE,..." may set."""
FIELD_SETTINGS = ("resolution", "pad", "block", "safe", "slow", "floor", "up", "lookahead", "rot_gain")
"""The ``FieldPolicy`` arguments that "field:NAME=VALUE,..." may set."""
MODULAR_SETTINGS = ("hold",)
"""The ``ModularPolicy`` arguments that "expert:FILE.pt,NAME=VALUE,..." may set."""
RULES = {"detour": (DetourPolicy, DETOUR_SETTINGS), "field": (FieldPolicy, FIELD_SETTINGS)}
"""The privileged rules that take settings: kind -> (class, the arguments "KIND:NAME=VALUE,..." may set)."""
PRIVILEGED = ("detour", "field", "expert")
"""Kinds that read the scalar observation's obstacle label (the true obstacles)."""


def _rule_settings(kind: str, text: str, names: tuple[str, ...] | None = None) -> tuple[tuple[str, float], ...]:
    """("detour", "clearance=0.35,lift=0.5") -> (("clearance", 0.35), ("lift", 0.5)), with a clear error for anything
    else (a name the rule ``kind`` does not take, or not one of ``names`` where given; a value that is not a finite
    number)."""
    names = RULES[kind][1] if names is None else names
    settings: dict[str, float] = {}
    for item in filter(None, text.split(",")):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise ValueError(f"{kind}:{text}: {item!r} is not NAME=VALUE with NAME one of {', '.join(names)}")
        try:
            settings[name] = float(value)
        except ValueError:
            settings[name] = math.nan
        if not math.isfinite(settings[name]):
            raise ValueError(f"{kind}:{text}: the value of {name} must be a finite number, got {value!r}")
    if not settings:
        raise ValueError(f"{kind}:{text}: give at least one NAME=VALUE (NAME one of {', '.join(names)})")
    return tuple(settings.items())


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """A parsed policy name: its ``kind`` (one of ``POLICY_NAMES``, "modular" or "checkpoint"), a rule's
    ``settings`` (detour, field), and the ``path`` of a checkpoint (a modular policy's perception).
    ``PolicySpec.parse(text)`` checks everything that can be checked without loading a file (a rule is built once to
    check its settings)."""

    text: str
    kind: str
    settings: tuple[tuple[str, float], ...] = ()
    path: str | None = None

    @classmethod
    def parse(cls, text: str | Path) -> PolicySpec:
        text = str(text)
        if text in POLICY_NAMES:
            return cls(text, text)
        kind, sep, rest = text.partition(":")
        if sep and kind in RULES:
            spec = cls(text, kind, _rule_settings(kind, rest))
            RULES[kind][0](**dict(spec.settings))  # its own checks (band >= 0, ...), now rather than later
            return spec
        if text.startswith("expert:"):
            path, sep, rest = text[len("expert:"):].partition(".pt,")
            if not sep:
                return cls(text, "modular", path=path)
            spec = cls(text, "modular", _rule_settings("expert:FILE.pt", rest, MODULAR_SETTINGS), path=path + ".pt")
            ModularPolicy.check_hold(dict(spec.settings)["hold"])  # its own check, now rather than at load
            return spec
        if Path(text).suffix != ".pt" and not Path(text).exists():
            raise ValueError(f"unknown policy {text!r}: use one of {', '.join(POLICY_NAMES)}, detour:NAME=VALUE,..., "
                             "field:NAME=VALUE,..., expert:FILE.pt or a policy file (.pt)")
        return cls(text, "checkpoint", path=text)

    @property
    def privileged(self) -> bool:
        """Whether it reads the true obstacles (the scalar observation's label): the detour and field rules, the expert."""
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
        of a ``{seed}`` file); ``env_id``: the task whose scalar observation the rules and the expert parse (None:
        the registered task its width names)."""
        spec = self.for_seed(seed)
        layout = LabelLayout.of(env_id) if env_id is not None else None
        if spec.kind == "random":
            return RandomPolicy(model, seed)
        if spec.kind in ("naive", "naive-align"):
            return NaivePolicy(model, align=spec.kind == "naive-align")
        if spec.kind in RULES:
            return RULES[spec.kind][0](layout=layout, **dict(spec.settings))
        if spec.kind == "expert":
            return ExpertPolicy(layout=layout)
        if spec.kind == "modular":
            return ModularPolicy(TrainedPolicy.load(spec.path, device), ExpertPolicy(layout=layout), **dict(spec.settings))
        return TrainedPolicy.load(spec.path, device)


def load_policy(spec: str | Path | PolicySpec, model: str = "visual", seed: int = 0, device: torch.device | str = "cpu",
                env_id: str | None = None):
    """A policy by name or file (the grammar of ``PolicySpec``; see this module's docstring): ``PolicySpec.parse(spec)
    .load(model, seed, device, env_id)``."""
    return (spec if isinstance(spec, PolicySpec) else PolicySpec.parse(spec)).load(model, seed, device, env_id)
