"""Choose the detour rule's settings on tuning scenes: success of ``DetourPolicy`` per setting, given the true
obstacle position or a perturbed one (what a student that sees the obstacle only in an image works from).

    python eval/tune_detour.py --json results/tune_detour.json                      # smoothing: band x rot_gain
    python eval/tune_detour.py --bands 0.05 --rot-gains 10 --margins 0.175,0.25 0.22,0.30 0.25,0.32 \
        --noise 0.02 0.02 0.045 --json results/tune_detour_margins.json            # margins, exact and perturbed
    python eval/tune_detour.py --bands 0.05 --rot-gains 10 --lifts 0.7 0.5 --height-weights 1 0.5 0 \
        --perception baselines/policies/dagger_visual_s0.pt --json results/tune_detour_height.json  # way around
    python eval/tune_detour.py --bands 0.05 --rot-gains 10 --height-weights 0 --lifts 0.5 0.7 1.0 \
        --margins 0.175,0.25 0.175,0.30 0.175,0.35 --noise 0.02 0.02 0.04 --average 16 --episodes 300 \
        --json results/tune_detour_imitable.json                                    # a mean that still succeeds

The scenes are seeded from ``--first-seed`` (7 * 10^8), apart from training (0 .. ~10^7), the reset scenes of
baselines/dagger.py (5 * 10^8 ..), the final evaluation (10^9 ..) and the in-training evaluations (1.5 * 10^9 ..), so
nothing is tuned on the scenes a result is reported on. Every setting plays the same ``--episodes`` scenes through
``ms_visavoid.tools.evaluation.evaluate``. ``--noise SX SY SZ``: each setting also plays them with the obstacle position the
rule reads offset by a bias drawn per episode from N(0, diag(SX, SY, SZ)^2) (m), like a perception error that is fixed
for a scene (the visual students' auxiliary heads are off mostly in height: docs/results.md). ``--average K`` (with
``--noise``): each setting also plays the mean of its actions over K obstacle positions drawn with that spread every
step, the answer an MSE student of that accuracy converges to. ``--perception FILE.pt``: each setting also plays them
on the visual observation with the obstacle position FILE's auxiliary head estimates from the image
(``ModularPolicy``): the errors a visual student really makes, scene by scene. ``band`` = 0, ``rot_gain`` = 1 is the
learning notes' switching rule; margins are ``trigger,clearance`` pairs (m); ``lift`` and ``height_weight`` shape the
detour direction (``DetourPolicy``).
"""

from __future__ import annotations

import itertools
import json
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import torch
import tyro

from ms_visavoid.eval.compare import path_offset
from ms_visavoid.policies import DetourPolicy, ModularPolicy, load_policy
from ms_visavoid.spec import TASK_ID, LabelLayout
from ms_visavoid.tools.evaluation import evaluate, git_commit
from ms_visavoid.vector import make_vec_env


@dataclass
class Args:
    bands: list[float] = field(default_factory=lambda: [0.0, 0.05])
    """DetourPolicy band values to try (m either side of the trigger over which the goal moves)"""
    rot_gains: list[float] = field(default_factory=lambda: [1.0, 10.0])
    """DetourPolicy rot_gain values to try"""
    margins: list[str] = field(default_factory=lambda: ["0.175,0.25"])
    """trigger,clearance pairs (m) to try, e.g. 0.175,0.25 0.175,0.35"""
    lifts: list[float] = field(default_factory=lambda: [0.7])
    """DetourPolicy lift values to try"""
    height_weights: list[float] = field(default_factory=lambda: [1.0])
    """DetourPolicy height_weight values to try"""
    noise: tuple[float, float, float] | None = None
    """SX SY SZ (m): also play every setting with the obstacle position offset by a per-episode bias ~ N(0, diag^2)"""
    average: int = 0
    """K: with --noise, also play every setting's mean action over K noisy obstacle positions drawn every step"""
    perception: str | None = None
    """FILE.pt: also play every setting on this visual policy's obstacle estimate (ModularPolicy)"""
    episodes: int = 200
    """tuning scenes every setting plays"""
    first_seed: int = 700_000_000
    """the first tuning scene's seed (apart from training's and every evaluation's)"""
    num_workers: int = 2
    """worker processes stepping the environments (0: this process)"""
    num_envs: int = 10
    """parallel environments"""
    json_path: Annotated[Path | None, tyro.conf.arg(name="json")] = None
    """where the rows, the command and the commit go"""


LABEL = LabelLayout.of(TASK_ID)
"""The one-sphere task's label (the obstacle position, 3 values): what the perturbations move."""


class PerturbedObstacle:
    """``rule`` reading the obstacle position plus a per-episode bias ~ N(0, diag(sd)^2): a new bias wherever a row's
    true obstacle position changes (a new episode; the obstacle does not move within one)."""

    def __init__(self, rule: DetourPolicy, sd, seed: int = 0):
        self.rule, self.model = rule, "scalar"
        self.sd = torch.as_tensor(sd, dtype=torch.float64)
        self.generator = torch.Generator().manual_seed(seed)
        self.last = self.bias = None

    def __call__(self, obs) -> torch.Tensor:
        obs = torch.as_tensor(obs["state"] if isinstance(obs, dict) else obs, dtype=torch.float64).clone()
        label = LABEL.split(obs)[0]  # a view: the obstacle position, moved in place below
        true = label.clone()
        new = (torch.ones(len(true), dtype=torch.bool) if self.last is None
               else (true != self.last).any(1))
        if self.bias is None:
            self.bias = torch.zeros_like(true)
        self.bias[new] = torch.randn(int(new.sum()), 3, generator=self.generator, dtype=torch.float64) * self.sd
        self.last = true
        label[:] = true + self.bias
        return self.rule(obs)


class AveragedOverNoise:
    """The mean of ``rule``'s actions over ``k`` obstacle positions drawn around the true one ~ N(0, diag(sd)^2),
    fresh every step: what a student trained by MSE converges to where its view leaves the obstacle that uncertain
    (it regresses the conditional mean of its teacher's labels). A rule whose mean answer still succeeds is one a
    student of that accuracy can imitate."""

    def __init__(self, rule: DetourPolicy, sd, k: int, seed: int = 0):
        self.rule, self.model, self.k = rule, "scalar", k
        self.sd = torch.as_tensor(sd, dtype=torch.float64)
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, obs) -> torch.Tensor:
        obs = torch.as_tensor(obs["state"] if isinstance(obs, dict) else obs, dtype=torch.float64)
        many = obs.repeat(self.k, 1)
        LABEL.split(many)[0].add_(torch.randn(len(many), 3, generator=self.generator, dtype=torch.float64) * self.sd)
        return self.rule(many).reshape(self.k, len(obs), -1).mean(0)


NEAR_PATH = 0.03
"""An obstacle within this horizontal distance (m) of the straight start-target path: where the side of the detour
flips, and where the visual students fail most (eval/compare.py's path offset)."""


BESIDE_PATH = (0.06, 0.2)
"""Obstacles this far (m) from the start-target path: up to about the rule's trigger distance (0.175 m from the centre,
its detour weight falling from 1 to 0 over +-``band``), where the 0.35 m students fail scenes that their teacher solves
(docs/results.md)."""


def by_path_offset(records) -> dict:
    """The episodes whose obstacle lies within ``NEAR_PATH`` of the start-target path, and those ``BESIDE_PATH`` from
    it: how many, and their success."""
    offsets = [path_offset(r["target_pos"], r["obstacle_pos"])[0] for r in records]
    near = [r["success"] for r, d in zip(records, offsets, strict=True) if d < NEAR_PATH]
    beside = [r["success"] for r, d in zip(records, offsets, strict=True) if BESIDE_PATH[0] <= d < BESIDE_PATH[1]]
    return {"near_path_episodes": len(near), "near_path_success_rate": sum(near) / len(near) if near else None,
            "beside_path_episodes": len(beside),
            "beside_path_success_rate": sum(beside) / len(beside) if beside else None}


def parse_margins(margins: list[str]) -> list[tuple[float, float]]:
    """``--margins`` "trigger,clearance" pairs as floats; a clear error for anything else."""
    try:
        pairs = [tuple(float(v) for v in m.split(",")) for m in margins]
    except ValueError:
        pairs = []
    if not pairs or any(len(m) != 2 or not 0 < m[0] < m[1] for m in pairs):
        raise ValueError(f"--margins takes trigger,clearance pairs with 0 < trigger < clearance, got {margins}")
    return pairs


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv, description=__doc__)
    margins = parse_margins(args.margins)
    if args.episodes < 1 or args.average < 0:
        raise ValueError(f"--episodes must be >= 1 and --average >= 0, got {args.episodes} and {args.average}")
    if args.average and not args.noise:
        raise ValueError("--average K needs --noise SX SY SZ (the spread it averages over)")
    perception = load_policy(args.perception) if args.perception else None
    if perception is not None and perception.model != "visual":
        raise ValueError(f"--perception needs a visual policy (its auxiliary head reads the image), got {args.perception}")
    t0, commit = time.time(), git_commit()
    envs = make_vec_env(args.num_envs, "scalar", seed=args.first_seed, num_workers=args.num_workers)
    visual_envs = (make_vec_env(args.num_envs, "visual", seed=args.first_seed, num_workers=args.num_workers)
                   if perception else None)
    seen_as = ([None] + ([tuple(args.noise)] if args.noise else []) + (["averaged"] if args.average else [])
               + (["estimate"] if perception else []))
    rows = []
    try:
        for band, rot_gain, (trigger, clearance), lift, height_weight, seen in itertools.product(
                args.bands, args.rot_gains, margins, args.lifts, args.height_weights, seen_as):
            rule = DetourPolicy(trigger=trigger, clearance=clearance, band=band, rot_gain=rot_gain, lift=lift,
                                height_weight=height_weight)
            t = time.time()
            if seen == "estimate":
                r = evaluate(ModularPolicy(perception, rule), visual_envs, args.episodes, seed=args.first_seed)
            elif seen == "averaged":
                r = evaluate(AveragedOverNoise(rule, args.noise, args.average), envs, args.episodes,
                             seed=args.first_seed)
            else:
                r = evaluate(rule if seen is None else PerturbedObstacle(rule, seen), envs, args.episodes,
                             seed=args.first_seed)
            row = {"band": band, "rot_gain": rot_gain, "trigger": trigger, "clearance": clearance, "lift": lift,
                   "height_weight": height_weight,
                   "noise_sd": seen if isinstance(seen, tuple) else args.noise if seen == "averaged" else None,
                   "average": args.average if seen == "averaged" else None,
                   "obstacle_seen": ("exact" if seen is None else "perturbed" if isinstance(seen, tuple) else seen),
                   **{k: r[k] for k in ("success_rate", "collision_obstacle_rate", "collision_self_rate",
                                        "collision_workspace_rate", "timeout_rate", "episode_length")},
                   **by_path_offset(r["records"]),
                   "wall_time_s": time.time() - t}
            rows.append(row)
            spread = "/".join(f"{v * 100:g}" for v in args.noise) if args.noise else ""
            label = ("exact" if seen is None else f"estimated by {args.perception}" if seen == "estimate"
                     else f"mean over {args.average} positions (sd {spread} cm)" if seen == "averaged"
                     else f"perturbed (sd {spread} cm)")
            print(f"band {band:.2f}, rot_gain {rot_gain:4.1f}, trigger {trigger:.3f}, clearance {clearance:.2f}, "
                  f"lift {lift:.2f}, height_weight {height_weight:.2f}, {label}: "
                  f"success {row['success_rate']:.1%} "
                  f"(obstacle {row['collision_obstacle_rate']:.1%}, "
                  f"self {row['collision_self_rate']:.1%}, workspace {row['collision_workspace_rate']:.1%}, "
                  f"timeout {row['timeout_rate']:.1%}), length {row['episode_length']:.1f}; obstacle within "
                  f"{NEAR_PATH * 100:g} cm of the path: {row['near_path_episodes']} episodes, success "
                  f"{row['near_path_success_rate'] or 0:.1%}; {BESIDE_PATH[0] * 100:g}-{BESIDE_PATH[1] * 100:g} cm: "
                  f"{row['beside_path_episodes']} episodes, success {row['beside_path_success_rate'] or 0:.1%} "
                  f"({row['wall_time_s']:.0f} s)", flush=True)
    finally:
        envs.close()
        if visual_envs is not None:
            visual_envs.close()
    out = {"perception": args.perception, "episodes": args.episodes, "first_seed": args.first_seed, "rows": rows,
           "git_commit": commit,
           "command": shlex.join(["python", "eval/tune_detour.py", *(sys.argv[1:] if argv is None else argv)]),
           "wall_time_s": time.time() - t0}
    if args.json_path is not None:
        args.json_path.parent.mkdir(parents=True, exist_ok=True)
        args.json_path.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as e:  # bad input: say what was wrong, without a traceback
        raise SystemExit(f"eval/tune_detour.py: error: {e}") from None
