"""How a policy's success falls as one piece of the reality gap grows: one factor at a time, each at a few levels.

    python eval/sensitivity.py --policies 'baselines/policies/dagger_visual_s{seed}.pt' \
        baselines/policies/visual_long_s1.pt@1 --episodes 200 --json results/sensitivity.json --plot results/sensitivity.png

(installed: ``ms-visavoid-sensitivity ...``).

A factor is one argument of ``ms_visavoid.task.reality_gap`` set to one level, every other argument at its default (the
dissertation's task, or ``--env-id``'s):

| factor | task argument | level X means |
|---|---|---|
| ``camera_offset`` | ``camera_offset_cm=(X, X)`` | every camera moves X cm in a direction uniform on the sphere, per episode |
| ``camera_tilt`` | ``camera_tilt_deg=(X, X)`` | every camera's optical axis tilts X degrees, towards a direction uniform |
| | | around it, per episode |
| ``erosion`` | ``segmentation_boundary_px=(-X, -X)`` | the obstacle and arm classes of the policy's image lose X px at |
| | | their boundaries |
| ``dilation`` | ``segmentation_boundary_px=(X, X)`` | the obstacle and arm classes grow by X px |
| ``latency`` | ``action_latency=(X, X)`` | each step applies the action given X control steps (X / 20 s) earlier |

The directions are drawn from each episode's seed (ManiSkill's episode RNG), so every policy meets the same camera in
the same episode. Level 0 is the task itself: played once per policy and seed, and reported as level 0 of every factor
that lists it. Each (policy, factor, level) plays the episodes of eval/evaluate.py's seeds (seed s: the episodes
seeded 10^9 + s * 100000 + 0 .. episodes - 1) through ``ms_visavoid.tools.evaluation.evaluate``; figures are the mean
and std over seeds, as there. A policy is given as eval/evaluate.py's ``--policy`` (a ``{seed}`` path names one model
per seed), optionally followed by ``@SEEDS`` (comma-separated) for its own evaluation seeds; ``--seeds`` otherwise.

The JSON (written after every level, so a run cut short keeps what it measured) holds per policy, factor and level the
metrics of eval/evaluate.py, the per-seed results without episode records, the wall time, the command and the commit;
the plot shows the success rate against the level, one panel per factor, one line per policy.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from ms_visavoid.eval.evaluate import EVAL_SEED_BASE, MAX_SEED, METRICS, SEED_STRIDE
from ms_visavoid.policies import PolicySpec
from ms_visavoid.spec import TASK_ID, check_task_id
from ms_visavoid.tools.cli import run_command_line
from ms_visavoid.tools.evaluation import evaluate, git_commit, mean_std
from ms_visavoid.vector import make_vec_env

FACTORS: dict[str, tuple[str, str, int, tuple[float, ...]]] = {
    "camera_offset": ("camera_offset_cm", "cm", 1, (0, 1, 2, 5)),
    "camera_tilt": ("camera_tilt_deg", "degrees", 1, (0, 1, 3, 5)),
    "erosion": ("segmentation_boundary_px", "px", -1, (1, 2)),
    "dilation": ("segmentation_boundary_px", "px", 1, (1, 2)),
    "latency": ("action_latency", "control steps", 1, (1, 2, 3)),
}
"""factor -> (task argument, unit of a level, sign of the argument's value, the default levels)."""


@dataclass
class Args:
    policies: list[str] = field(default_factory=lambda: [
        "baselines/policies/dagger_visual_s{seed}.pt", "baselines/policies/visual_long_s1.pt@1"])
    """policies as eval/evaluate.py's --policy, each optionally with @SEEDS (e.g. expert:baselines/policies/x.pt@1)"""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """evaluation seeds of a policy without @SEEDS"""
    factors: list[str] = field(default_factory=lambda: list(FACTORS))
    """the factors, in the order they are played: camera_offset, camera_tilt, erosion, dilation, latency"""
    levels: list[str] = field(default_factory=list)
    """other levels for a factor, FACTOR=X,Y,... (e.g. latency=1,2); the others keep FACTORS' defaults"""
    episodes: int = 200
    """episodes per seed and level"""
    env_id: str = TASK_ID
    """the task the factors are applied to"""
    num_envs: int = 10
    """parallel environments (at most --episodes)"""
    num_workers: int = 2
    """worker processes stepping the environments"""
    json_path: Annotated[Path, tyro.conf.arg(name="json")] = Path("results/sensitivity.json")
    """the results, written after every level"""
    plot: Path | None = Path("results/sensitivity.png")
    """the plot of success rate against level (None: no plot)"""
    md: Path | None = None
    """also write the table (success per factor, level and policy) as Markdown here"""
    replot: list[Path] = field(default_factory=list)
    """play nothing: merge these JSON files (written by this script) into --json, and plot them together into --plot"""
    stop_at: str | None = None
    """machine-clock time HH:MM (today) after which no new evaluation starts: the JSON keeps what was measured, with
    "complete": false"""


def parse_policy(text: str, default_seeds: list[int]) -> tuple[str, list[int]]:
    """``POLICY[@S1,S2,...]`` -> (policy, its evaluation seeds)."""
    policy, at, seeds = text.rpartition("@")
    if not at or not seeds.replace(",", "").isdigit():
        return text, list(default_seeds)
    return policy, [int(s) for s in seeds.split(",")]


def plan(args: Args) -> dict[str, list[float]]:
    """factor -> its levels, checked (one clear ValueError for an unknown factor, a bad level or bad seeds)."""
    check_task_id(args.env_id, "--env-id")
    if not 1 <= args.episodes <= SEED_STRIDE:
        raise ValueError(f"--episodes must be in 1 .. {SEED_STRIDE}, got {args.episodes}")
    unknown = [f for f in args.factors if f not in FACTORS]
    if unknown or not args.factors:
        raise ValueError(f"--factors {' '.join(unknown)}: unknown; the factors are {', '.join(FACTORS)}")
    levels = {f: list(FACTORS[f][3]) for f in args.factors}
    for item in args.levels:
        name, eq, values = item.partition("=")
        if not eq or name not in levels:
            raise ValueError(f"--levels {item!r}: write FACTOR=X,Y,... with FACTOR one of --factors ({', '.join(levels)})")
        try:
            levels[name] = [float(v) for v in values.split(",")]
        except ValueError:
            raise ValueError(f"--levels {item!r}: the levels must be numbers") from None
    for name, values in levels.items():
        integer = FACTORS[name][0] != "camera_offset_cm" and FACTORS[name][0] != "camera_tilt_deg"
        if any(v < 0 or (integer and v != int(v)) for v in values) or not values:
            raise ValueError(f"{name}: levels must be >= 0{' and whole numbers' if integer else ''}, got {values}")
    for policy in args.policies:
        _, seeds = parse_policy(policy, args.seeds)
        if not seeds or any(not 0 <= s <= MAX_SEED for s in seeds):
            raise ValueError(f"{policy}: evaluation seeds must be in 0 .. {MAX_SEED}, got {seeds}")
    return levels


def deadline(stop_at: str | None) -> float:
    """``--stop-at HH:MM`` as a time.time() value today (inf without one)."""
    if stop_at is None:
        return math.inf
    hours, colon, minutes = stop_at.partition(":")
    if not colon or not (hours.isdigit() and minutes.isdigit()) or int(hours) > 23 or int(minutes) > 59:
        raise ValueError(f"--stop-at {stop_at!r}: write HH:MM (24 h, the machine's clock)")
    now = time.localtime()
    return time.mktime((now.tm_year, now.tm_mon, now.tm_mday, int(hours), int(minutes), 0, 0, 0, -1))


def task_kwargs(factor: str, level: float) -> dict[str, Any]:
    """The task arguments of ``factor`` at ``level`` ({} at level 0: the task itself)."""
    if level == 0:
        return {}
    name, _, sign, _ = FACTORS[factor]
    value = sign * (level if name in ("camera_offset_cm", "camera_tilt_deg") else int(level))
    return {name: (value, value)}


def play(policy_text: str, seeds: list[int], kwargs: dict, args: Args, envs_for) -> dict[str, Any]:
    """One policy on one level: every seed's evaluate(), and their mean and std."""
    spec, per_seed = PolicySpec.parse(policy_text), []
    for seed in seeds:
        policy = spec.load(seed=seed, env_id=args.env_id)
        first = EVAL_SEED_BASE + seed * SEED_STRIDE
        t0 = time.time()
        result = evaluate(policy, envs_for(policy.model), args.episodes, seed=first)
        result.pop("records")
        per_seed.append({"seed": seed, "policy": policy_text.replace("{seed}", str(seed)), "first_episode_seed": first,
                         **result, "wall_time_s": time.time() - t0})
    return {**{k: mean_std([s[k] for s in per_seed]) for k in METRICS}, "per_seed": per_seed,
            "wall_time_s": sum(s["wall_time_s"] for s in per_seed)}


def run(args: Args, argv: list[str] | None = None) -> dict[str, Any]:
    levels, stop = plan(args), deadline(args.stop_at)
    t0, commit = time.time(), git_commit()
    argv = sys.argv[1:] if argv is None else argv
    out: dict[str, Any] = {
        "env_id": args.env_id, "episodes_per_seed": args.episodes, "levels": levels,
        "units": {f: FACTORS[f][1] for f in levels}, "arguments": {f: FACTORS[f][0] for f in levels},
        "policies": {parse_policy(p, args.seeds)[0]: {"seeds": parse_policy(p, args.seeds)[1], "results": {}}
                     for p in args.policies},
        "command": shlex.join(["python", "eval/sensitivity.py", *argv]), "git_commit": commit, "complete": False,
    }
    num_envs = max(1, min(args.num_envs, args.episodes))
    baseline: dict[str, dict] = {}  # policy -> its level-0 result, shared by the factors that list 0
    for factor, values in levels.items():
        for level in values:
            kwargs, envs = task_kwargs(factor, level), {}

            def envs_for(model: str, kwargs=kwargs, envs=envs):
                if model not in envs:
                    envs[model] = make_vec_env(num_envs, model, seed=EVAL_SEED_BASE, num_workers=args.num_workers,
                                               task_kwargs=kwargs, env_id=args.env_id)
                return envs[model]

            try:
                for text in args.policies:
                    policy, seeds = parse_policy(text, args.seeds)
                    if time.time() >= stop and not (level == 0 and policy in baseline):
                        print(f"--stop-at {args.stop_at}: no new evaluation starts; the JSON holds what was measured")
                        write(out, args, t0)
                        return out
                    if level == 0 and policy in baseline:
                        result = baseline[policy]
                    else:
                        result = play(policy, seeds, kwargs, args, envs_for)
                    if level == 0:
                        baseline[policy] = result
                    out["policies"][policy]["results"].setdefault(factor, {})[f"{level:g}"] = {
                        "task_kwargs": {k: list(v) for k, v in kwargs.items()}, **result}
                    print(f"{policy} {factor}={level:g} {FACTORS[factor][1]}: success "
                          f"{result['success_rate']['mean']:.1%} ± {result['success_rate']['std']:.1%} "
                          f"({result['wall_time_s']:.0f} s)", flush=True)
                    write(out, args, t0)
            finally:
                for e in envs.values():
                    e.close()
    out["complete"] = True
    write(out, args, t0)
    return out


def write(out: dict[str, Any], args: Args, t0: float) -> None:
    out["wall_time_s"] = time.time() - t0
    args.json_path.parent.mkdir(parents=True, exist_ok=True)
    args.json_path.write_text(json.dumps(out, indent=1) + "\n")
    if args.plot is not None:
        plot(out, args.plot)
    if args.md is not None:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(markdown(out))


def policy_label(policy: str, seeds: list[int]) -> str:
    """A column or legend name and the seeds: a file's stem, with the kind before it for a policy built on a file
    (``expert:X.pt``, the modular baseline on X's estimate); a rule or the expert by its spec."""
    if not policy.endswith(".pt"):  # a rule or the expert, named by its spec
        name = policy
    else:
        kind, _, path = policy.rpartition(":")
        name = f"{kind}:{Path(path).stem}" if kind else Path(path).stem
    return f"{name} (seed{'s' * (len(seeds) > 1)} {','.join(map(str, seeds))})"


def markdown(out: dict[str, Any]) -> str:
    """One row per factor and level, one column per policy: success rate (%, mean ± std over its seeds), collisions
    with the obstacle (%), and the evaluation's wall time; "-" where a level was not measured."""
    policies = list(out["policies"])
    names = [policy_label(p, out["policies"][p]["seeds"]) for p in policies]
    lines = ["| factor | level | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(policies)]
    for factor, values in out["levels"].items():
        for level in values:
            cells = []
            for p in policies:
                r = out["policies"][p]["results"].get(factor, {}).get(f"{level:g}")
                cells.append("-" if r is None else
                             f"{100 * r['success_rate']['mean']:.1f} ± {100 * r['success_rate']['std']:.1f} "
                             f"(obstacle {100 * r['collision_obstacle_rate']['mean']:.1f}; {r['wall_time_s']:.0f} s)")
            lines.append(f"| {factor} | {level:g} {out['units'][factor]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(out: dict[str, Any], path: Path) -> None:
    """Success rate (%, mean ± std over seeds) against level: one panel per factor, one line per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    factors = list(out["levels"])
    fig, axes = plt.subplots(1, len(factors), figsize=(3.2 * len(factors), 3.0), sharey=True, squeeze=False)
    for ax, factor in zip(axes[0], factors, strict=True):
        for policy, entry in out["policies"].items():
            measured = entry["results"].get(factor, {})
            if not measured:
                continue
            xs = sorted(measured, key=float)
            means = [100 * measured[x]["success_rate"]["mean"] for x in xs]
            stds = [100 * measured[x]["success_rate"]["std"] for x in xs]
            label = policy_label(policy, entry["seeds"])
            ax.errorbar([float(x) for x in xs], means, yerr=stds, marker="o", capsize=3, label=label)
        ax.set_title(factor)
        ax.set_xlabel(f"level ({out['units'][factor]})")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate (%)")
    axes[0][0].set_ylim(0, 100)
    handles, labels = [], []
    for ax in axes[0]:
        for h, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(h)
                labels.append(label)
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12 if handles else 0, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def merged(paths: list[Path]) -> dict[str, Any]:
    """The runs of ``paths`` as one: every policy's levels of every factor (a later file's level replaces an earlier
    one's), each factor's levels in increasing order, and the files' commands and commits."""
    runs = [json.loads(Path(p).read_text()) for p in paths]
    out: dict[str, Any] = {"levels": {}, "units": {}, "policies": {}, "runs": []}
    for r in runs:
        for factor, values in r["levels"].items():
            out["levels"][factor] = sorted(set(out["levels"].get(factor, [])) | set(values))
            out["units"][factor] = r["units"][factor]
        for policy, entry in r["policies"].items():
            mine = out["policies"].setdefault(policy, {"seeds": entry["seeds"], "results": {}})
            if mine["seeds"] != entry["seeds"]:
                raise ValueError(f"{policy}: played on seeds {mine['seeds']} in one file and {entry['seeds']} in another")
            for factor, levels in entry["results"].items():
                mine["results"].setdefault(factor, {}).update(levels)
        out["runs"].append({k: r.get(k) for k in ("command", "git_commit", "env_id", "episodes_per_seed", "levels",
                                                  "wall_time_s", "complete")})
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = tyro.cli(Args, args=argv)
    if args.replot:
        if args.plot is None:
            raise ValueError("--replot needs --plot (where to write the figure)")
        out = merged(args.replot)
        args.json_path.parent.mkdir(parents=True, exist_ok=True)
        args.json_path.write_text(json.dumps(out, indent=1) + "\n")
        plot(out, args.plot)
        if args.md is not None:
            args.md.parent.mkdir(parents=True, exist_ok=True)
            args.md.write_text(markdown(out))
        return out
    return run(args, argv)


def cli() -> None:
    """``python eval/sensitivity.py`` and the console script ``ms-visavoid-sensitivity``."""
    run_command_line(main, "eval/sensitivity.py")


if __name__ == "__main__":
    cli()
