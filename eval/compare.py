"""Compare policies episode by episode from eval/evaluate.py JSON files: where each one fails, and which episodes
each one solves that another does not.

    python eval/compare.py results/visual.json results/scalar.json results/naive.json   # installed: ms-visavoid-compare

Every evaluation plays the same episodes for the same evaluation seed (episode seed 10^9 + 100,000 s + k), so two
files that share seeds can be paired episode by episode. Prints, per file, how its episodes ended and the median
length of its obstacle collisions and of its successes (when in an episode they happen), the mean height of the
target and the obstacle for each outcome (where the scene is recorded), the obstacle's mean offset from the straight
start-target path (horizontal distance and height above it, where the scene has one obstacle) and the success rate
by that horizontal distance and, for a policy that
estimates the obstacle, how far off its estimate was for each outcome, and for an image policy how often the obstacle
was hidden from its camera, per outcome, and (where the records hold each obstacle's visibility, ``evaluate``'s
``obstacle_hidden_each``) the success rate by how long the episode's most hidden obstacle was hidden and, per obstacle
shape, by how long the obstacle of that shape was hidden; then, for each pair,
on the episodes both played: solved by both, by the first only, by the second only, and the exact McNemar test
of the two success rates (two-sided binomial test on the episodes solved by one only: the chance of a split at
least that uneven if the two policies were equally good), over all shared episodes and per evaluation seed.
``--json`` writes the same.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
from scipy.stats import binomtest

from ms_visavoid.eval.evaluate import EVAL_SEED_BASE, SEED_STRIDE
from ms_visavoid.robot.constants import START_TCP
from ms_visavoid.spec import OBSTACLE_SHAPES
from ms_visavoid.tools.cli import run_command_line
from ms_visavoid.tools.evaluation import PERCEPTION_KEYS, SCENE_KEYS, record_outcome


@dataclass
class Args:
    results: tyro.conf.Positional[list[Path]]
    """eval/evaluate.py JSON files (with per-episode records)"""
    json_path: Annotated[Path | None, tyro.conf.arg(name="json")] = None
    """also write the comparison here"""


def episodes(path: Path) -> dict[int, dict[str, Any]]:
    """Episode seed -> record, over all evaluation seeds of one file."""
    result = json.loads(path.read_text())
    if "per_seed" not in result:
        raise ValueError(f"{path} is not an eval/evaluate.py result (no per_seed records)")
    return {r["seed"]: r for row in result["per_seed"] for r in row["records"]}


PATH_OFFSET_BINS = (0.0, 0.02, 0.04, 0.06, 0.1, 0.2, float("inf"))
"""Bins (m) of the obstacle's horizontal distance from the start-target path for ``success_by_path_offset``."""


def path_offset(target_pos, obstacle_pos) -> list[float]:
    """[horizontal distance, height above] (m) of the obstacle centre from the closest point of the straight segment
    from the start tool point (``START_TCP``) to the target."""
    start, target, obstacle = (np.asarray(v, dtype=np.float64) for v in (START_TCP, target_pos, obstacle_pos))
    segment = target - start
    t = np.clip(np.dot(obstacle - start, segment) / np.dot(segment, segment), 0.0, 1.0)
    offset = obstacle - (start + t * segment)
    return [float(np.linalg.norm(offset[:2])), float(offset[2])]


def profile(records: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Outcome counts and the median length of obstacle collisions and of successes; the mean target and obstacle
    positions for each outcome (where recorded); for a policy with an obstacle
    estimate, its mean error (m, and per axis where recorded) for each outcome; for image observations, the mean
    obstacle pixels and fraction of steps the obstacle was hidden, for each outcome (``mean_{key}_by_outcome`` for
    each of ms_visavoid.tools.evaluation's SCENE_KEYS and PERCEPTION_KEYS the records have)."""
    counts: dict[str, int] = {}
    for r in records.values():
        counts[record_outcome(r)] = counts.get(record_outcome(r), 0) + 1

    def median_length(kind: str) -> float | None:
        lengths = [r["length"] for r in records.values() if record_outcome(r) == kind]
        return float(np.median(lengths)) if lengths else None

    out = {"episodes": len(records), "outcomes": dict(sorted(counts.items())),
           "median_length_collision_obstacle": median_length("collision_obstacle"),
           "median_length_success": median_length("success")}
    for key in (*SCENE_KEYS, *PERCEPTION_KEYS):
        if all(key in r for r in records.values()):
            out[f"mean_{key}_by_outcome"] = {
                kind: np.mean([r[key] for r in records.values() if record_outcome(r) == kind], axis=0).tolist()
                for kind in out["outcomes"]}
    if all(np.shape(r.get("obstacle_pos")) == (3,) and "target_pos" in r for r in records.values()):
        offsets = {seed: path_offset(r["target_pos"], r["obstacle_pos"]) for seed, r in records.items()}
        out["mean_path_offset_by_outcome"] = {
            kind: np.mean([offsets[seed] for seed, r in records.items() if record_outcome(r) == kind], axis=0).tolist()
            for kind in out["outcomes"]}
        out["success_by_path_offset"] = []
        for low, high in itertools.pairwise(PATH_OFFSET_BINS):
            inside = [r["success"] for seed, r in records.items() if low <= offsets[seed][0] < high]
            out["success_by_path_offset"].append({"from_m": low, "to_m": high, "episodes": len(inside),
                                                  "success_rate": float(np.mean(inside)) if inside else None})
    if all("obstacle_hidden_each" in r and "obstacle_shape" in r for r in records.values()):
        out["occlusion"] = occlusion(list(records.values()))
    return out


HIDDEN_BINS = (0.0, 0.1, 0.25, 0.5, 1.0)
"""Bins of the fraction of an episode's steps an obstacle was hidden from every camera of the policy (0 pixels):
exactly 0 (always seen), then (0, 0.1], (0.1, 0.25], (0.25, 0.5], (0.5, 1]."""


def success_by_hidden(records: list[dict[str, Any]], hidden: list[float]) -> list[dict[str, Any]]:
    """Episodes and success rate in each of ``HIDDEN_BINS``, by one hidden fraction per record."""
    bins = [(0.0, 0.0), *itertools.pairwise(HIDDEN_BINS)]
    out = []
    for low, high in bins:
        inside = [r["success"] for r, h in zip(records, hidden, strict=True)
                  if (h == 0.0 if high == 0.0 else low < h <= high)]
        out.append({"from": low, "to": high, "episodes": len(inside),
                    "success_rate": float(np.mean(inside)) if inside else None})
    return out


def occlusion(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Success by occlusion, from records with ``obstacle_hidden_each`` and ``obstacle_shape``: by the fraction of
    steps the episode's most hidden obstacle was hidden (``most_hidden``), and per shape (``by_shape``: the obstacles of
    that shape, their mean hidden fraction, and the success rate by the most hidden one of that shape in the episode,
    over the episodes that have one)."""
    most = [max(r["obstacle_hidden_each"]) for r in records]
    by_shape = {}
    for index, name in enumerate(OBSTACLE_SHAPES):
        have = [(r, [h for h, s in zip(r["obstacle_hidden_each"], r["obstacle_shape"], strict=True) if s == index])
                for r in records]
        have = [(r, h) for r, h in have if h]
        if have:
            by_shape[name] = {"obstacles": sum(len(h) for _, h in have),
                              "mean_hidden": float(np.mean([x for _, h in have for x in h])),
                              "success_by_hidden": success_by_hidden([r for r, _ in have], [max(h) for _, h in have])}
    return {"mean_hidden_each": float(np.mean([x for r in records for x in r["obstacle_hidden_each"]])),
            "most_hidden": success_by_hidden(records, most), "by_shape": by_shape}


def occlusion_text(occ: dict[str, Any]) -> str:
    """``occlusion``'s figures as lines of text (hidden fractions and rates in %)."""
    def bins(rows: list[dict[str, Any]]) -> str:
        return ", ".join(("0" if b["to"] == 0 else f"{100 * b['from']:g}-{100 * b['to']:g}") + f": {b['episodes']} "
                         + (f"({100 * b['success_rate']:.1f}%)" if b["success_rate"] is not None else "(-)") for b in rows)

    lines = [f"  obstacles hidden on {100 * occ['mean_hidden_each']:.1f}% of steps on average; success by the most "
             f"hidden obstacle's % of steps hidden: " + bins(occ["most_hidden"])]
    for name, shape in occ["by_shape"].items():
        lines.append(f"  {name} ({shape['obstacles']} obstacles, hidden {100 * shape['mean_hidden']:.1f}% of steps): "
                     + bins(shape["success_by_hidden"]))
    return "\n".join(lines)


def mcnemar_p(first_only: int, second_only: int) -> float:
    """Exact McNemar p-value: two-sided binomial test of the discordant episodes against an even split."""
    n = first_only + second_only
    return 1.0 if n == 0 else float(binomtest(first_only, n, 0.5).pvalue)


def evaluation_seed(episode_seed: int) -> int:
    """The eval/evaluate.py seed whose episodes include this episode seed."""
    return (episode_seed - EVAL_SEED_BASE) // SEED_STRIDE


def paired(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Successes on the episodes both files played, with McNemar's test, over all of them and per evaluation seed."""

    def counts(shared: list[int]) -> dict[str, Any]:
        first_only = sum(a[s]["success"] and not b[s]["success"] for s in shared)
        second_only = sum(b[s]["success"] and not a[s]["success"] for s in shared)
        return {"shared_episodes": len(shared),
                "both": sum(a[s]["success"] and b[s]["success"] for s in shared),
                "first_only": first_only, "second_only": second_only,
                "neither": sum(not a[s]["success"] and not b[s]["success"] for s in shared),
                "mcnemar_p": mcnemar_p(first_only, second_only)}

    shared = sorted(a.keys() & b.keys())  # sorted, so each evaluation seed's episodes are consecutive
    return {**counts(shared), "by_evaluation_seed": {str(ev): counts(list(seeds))
                                                     for ev, seeds in itertools.groupby(shared, key=evaluation_seed)}}


def main(args: Args) -> dict[str, Any]:
    if not args.results:
        raise ValueError("pass at least one eval/evaluate.py JSON file")
    data = {str(p): episodes(p) for p in args.results}
    out = {"profiles": {name: profile(recs) for name, recs in data.items()},
           "pairs": [{"first": a, "second": b, **paired(data[a], data[b])} for a, b in itertools.combinations(data, 2)]}
    for name, p in out["profiles"].items():
        print(f"{name}: {p['episodes']} episodes, {p['outcomes']}; median length of obstacle collisions "
              f"{p['median_length_collision_obstacle']}, of successes {p['median_length_success']}")
        if "mean_target_pos_by_outcome" in p:
            print("  mean height (m) of the target, the obstacle(s): " + ", ".join(  # several: their mean height
                f"{kind} {target[2]:.2f}, {np.mean(np.asarray(p['mean_obstacle_pos_by_outcome'][kind])[..., 2]):.2f}"
                for kind, target in p["mean_target_pos_by_outcome"].items()))
        if "mean_path_offset_by_outcome" in p:
            print("  obstacle from the start-target path (cm; horizontal, height above): " + ", ".join(
                f"{kind} {100 * h:.1f}, {100 * z:.1f}" for kind, (h, z) in p["mean_path_offset_by_outcome"].items()))
            print("  success by the obstacle's horizontal distance from the path (cm): " + ", ".join(
                f"{100 * b['from_m']:g}-{100 * b['to_m']:g}: {b['episodes']} episodes, "
                + (f"{100 * b['success_rate']:.1f}%" if b["success_rate"] is not None else "-")
                for b in p["success_by_path_offset"]))
        if "mean_obstacle_error_by_outcome" in p:
            axes = p.get("mean_obstacle_error_xyz_by_outcome", {})
            print("  obstacle estimate off by (cm; x, y, z): " + ", ".join(
                f"{kind} {100 * e:.1f}" + (" ({:.1f}, {:.1f}, {:.1f})".format(*(100 * a for a in axes[kind])) if axes else "")
                for kind, e in p["mean_obstacle_error_by_outcome"].items()))
        if "mean_obstacle_hidden_by_outcome" in p:
            print("  obstacle hidden from the camera (% of steps): " + ", ".join(
                f"{kind} {100 * h:.0f}" for kind, h in p["mean_obstacle_hidden_by_outcome"].items()))
        if "occlusion" in p:
            print(occlusion_text(p["occlusion"]))
    for pair in out["pairs"]:
        print(f"{pair['first']} vs {pair['second']}: {pair['shared_episodes']} shared episodes, solved by both "
              f"{pair['both']}, first only {pair['first_only']}, second only {pair['second_only']} "
              f"(McNemar p {pair['mcnemar_p']:.3f})")
        if len(pair["by_evaluation_seed"]) > 1:
            print("  by evaluation seed: " + ", ".join(
                f"{ev}: {c['first_only']} / {c['second_only']} (p {c['mcnemar_p']:.2f})"
                for ev, c in pair["by_evaluation_seed"].items()))
    if args.json_path is not None:
        args.json_path.write_text(json.dumps(out, indent=1) + "\n")
    return out


def cli() -> None:
    """``python eval/compare.py`` and the console script ``ms-visavoid-compare``."""
    run_command_line(lambda: main(tyro.cli(Args)), "eval/compare.py")


if __name__ == "__main__":
    cli()
