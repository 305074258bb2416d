"""Evaluate a policy over several seeds, as the dissertation's Table 3: JSON, Markdown, and an optional Rerun review.

    python eval/evaluate.py --policy naive --episodes 1000 --seeds 0 1 2 3 4 --json results/naive.json --md results/naive.md
    python eval/evaluate.py --policy runs/td3_visual_s0/best.pt --episodes 100 --seeds 0 --rerun review.rrd --rerun-episodes 5
    python eval/evaluate.py --policy 'baselines/policies/visual_s{seed}.pt' --episodes 100 --seeds 0 1 2

(installed: ``ms-visavoid-evaluate ...``).

Seed ``s`` plays the episodes seeded ``EVAL_SEED_BASE + s * 100_000 + (0 .. episodes - 1)`` (disjoint across seeds,
and from the seeds training uses: training draws from 0 .. ~10^7, in-training evaluation from 1.5 * 10^9), each
exactly once, through ``ms_visavoid.tools.evaluation.evaluate``. Overall figures are the mean and std (ddof=0) over seeds
of the per-seed figures; rates in the JSON are fractions, in the Markdown percentages. Works offline.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from ms_visavoid.policies import PolicySpec
from ms_visavoid.spec import TASK_ID, check_task_id, obstacle_levels, task_config
from ms_visavoid.tools.cli import run_command_line
from ms_visavoid.tools.evaluation import PERCEPTION_KEYS, evaluate, git_commit, mean_std, record_outcome
from ms_visavoid.vector import make_vec_env

SEED_STRIDE = 100_000
"""Seed s starts its episodes at EVAL_SEED_BASE + s * SEED_STRIDE; at most this many episodes per seed."""
EVAL_SEED_BASE = 1_000_000_000
"""Final-evaluation episode seeds start here, far from the training seeds (no scene is trained on and scored)."""
MAX_SEED = 4_999
"""The largest evaluation seed: seed 5000 would start at 1.5 * 10^9, where the in-training evaluations play."""
METRICS = ("success_rate", "fail_rate", "timeout_rate", "collision_obstacle_rate", "collision_workspace_rate",
           "collision_self_rate", "episodic_reward", "episode_length")
DISSERTATION = {
    key: {"label": label, "success_rate": sr, "episodic_reward": er, "episode_length": el}
    for key, label, sr, er, el in [
        ("random", "Random", (0.0, 0.0), (-370.45, 3.08), (248.15, 0.75)),
        ("naive", "Naive", (48.48, 1.6), (-41.49, 0.62), (44.82, 0.76)),
        ("scalar", "Scalar", (84.4, 6.58), (-15.12, 4.92), (53.02, 10.61)),
        ("visual", "Visual", (83.2, 3.56), (-12.06, 3.01), (44.22, 4.9)),
    ]
}
"""Table 3 of the dissertation: mean and std over 5 seeds (success rate in %)."""


@dataclass
class Args:
    policy: str = "naive"
    """random, naive, naive-align, detour and expert (both privileged), detour:NAME=VALUE,... (the detour rule with
    other settings, e.g. detour:clearance=0.35,lift=0.5,height_weight=0), expert:VISUAL.pt (the expert on that visual
    model's obstacle estimate), or a checkpoint (.pt) written by baselines/td3.py or dagger.py; a path with {seed} in it
    names one model per seed (seed s evaluates the model trained with seed s, as Table 3). A trained model played on
    another task than its own prints one line saying so (that measures transfer)"""
    episodes: int = 100
    """episodes per seed"""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    """evaluation seeds (0 .. 4999); seed s plays the episodes seeded 10^9 + s * 100000 + (0 .. episodes - 1)"""
    json_path: Annotated[Path | None, tyro.conf.arg(name="json")] = None
    """write the results as JSON here"""
    md: Path | None = None
    """write a Markdown table (Table 3 layout, the dissertation's numbers beside ours) here"""
    rerun: Path | None = None
    """write a Rerun recording (.rrd) of the first --rerun-episodes episodes of the first seed here"""
    rerun_episodes: int = 5
    """episodes to record with --rerun"""
    rerun_outcomes: list[Literal["success", "collision", "timeout"]] | None = None
    """record only episodes that ended so (the first --rerun-episodes of them), e.g. collision timeout: the failures"""
    rerun_rgb: bool = False
    """also record the 512x512 render camera (needs --num-workers 0; it costs a render per recorded step: docs/results.md,
    "Benchmarks")"""
    print_episodes: bool = False
    """print every episode's outcome (success, hit obstacle / workspace / self, timeout), return and length"""
    num_envs: int = 10
    """parallel environments (at most --episodes)"""
    num_workers: int | None = None
    """worker processes stepping the environments; default 0 when recording, else 2"""
    env_id: str = TASK_ID
    """the task: Gen3ReachAvoid-v1 (the dissertation's) or a registered variant (Gen3ReachAvoidClutter-v1,
    Gen3ReachAvoidTwoCam-v1, Gen3ReachAvoidClutterTwoCam-v1)"""
    obstacle_size_per_episode: bool = False
    """the task's obstacle_size_per_episode (a task with a size range): every episode's obstacle sizes drawn from its own
    seed, not from its row's first (the task's docstring); False: the task's default"""
    model: Literal["auto", "visual", "scalar"] = "auto"
    """observation for random / naive (their actions do not depend on it): auto = visual when recording
    (the camera image), else scalar (no rendering, faster); a checkpoint always uses its own model"""


def reference_key(policy: str, model: str) -> str:
    """The Table 3 row a policy is compared with."""
    if policy == "random":
        return "random"
    if policy.startswith("naive"):
        return "naive"
    return model


def fmt(mean: float, std: float, digits: int = 2) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def perception(r: dict[str, Any], model: str = "visual") -> str:
    """", obstacle estimate off by X cm (x, y, z ...), hidden Y% of steps" for an episode record or a seed's result;
    the scalar model is given the obstacle position, which its line says instead."""
    text = ""
    if model == "scalar" and "obstacle_error" in r:
        text = ", given the obstacle position"
    elif "obstacle_error" in r:
        x, y, z = (100 * e for e in r["obstacle_error_xyz"])
        text = f", obstacle estimate off by {100 * r['obstacle_error']:.1f} cm (x {x:.1f}, y {y:.1f}, z {z:.1f})"
        each = r.get("obstacle_error_each", [])
        if len(each) > 1:  # several obstacles, in the label's order
            text += "; per obstacle, nearest to the start first: " + ", ".join(f"{100 * e:.1f}" for e in each) + " cm"
    return text + (f", obstacle hidden {r['obstacle_hidden']:.0%} of steps" if "obstacle_hidden" in r else "")


def markdown(result: dict[str, Any]) -> str:
    """Table 3's layout: our row, then the dissertation's row for the same kind of policy."""
    ref = DISSERTATION[result["reference"]]

    def rate(key: str) -> str:
        return fmt(100 * result[key]["mean"], 100 * result[key]["std"])

    n_seeds, episodes = len(result["seeds"]), result["episodes_per_seed"]
    ours = [f"{result['policy']} (ours, {n_seeds} seed{'s' * (n_seeds > 1)} × {episodes} episodes)",
            rate("success_rate"),
            fmt(result["episodic_reward"]["mean"], result["episodic_reward"]["std"]),
            fmt(result["episode_length"]["mean"], result["episode_length"]["std"])]
    theirs = [f"{ref['label']} (dissertation, 5 seeds)", *(fmt(*ref[k]) for k in ("success_rate", "episodic_reward",
                                                                                    "episode_length"))]
    estimate = ""
    if "obstacle_error" in result:
        error = result["obstacle_error"]
        axes = ", ".join(f"{axis} {fmt(100 * m, 100 * sd, 1)}" for axis, m, sd in
                         zip("xyz", result["obstacle_error_xyz"]["mean"], result["obstacle_error_xyz"]["std"], strict=True))
        given = result["model"] == "scalar"  # its "estimate" is the obstacle position its observation holds
        whose = ("The scalar actor is given the obstacle's position; its estimate (that position)" if given
                 else "The actor's obstacle estimate")
        estimate = (f"{whose} is off by {fmt(100 * error['mean'], 100 * error['std'], 1)} cm "
                    "(the distance to the sphere's centre, averaged over each episode's steps and then over episodes; "
                    f"the sphere's radius is 7.5 cm); along each axis by {axes} cm (z: height, the camera's depth). ")
    if "obstacle_hidden" in result:
        pixels = result["obstacle_pixels"]
        estimate += (f"The obstacle shows in the policy's image as {fmt(pixels['mean'], pixels['std'], 1)} pixels a step "
                     f"and is hidden (out of the picture or behind the arm) on {rate('obstacle_hidden')} % of the steps. ")
    lines = ["| policy | success rate (%) | episodic reward | episode length |", "|---|---|---|---|",
             "| " + " | ".join(ours) + " |", "| " + " | ".join(theirs) + " |", "",
             f"Mean ± std over seeds (ddof=0). Failure rate {rate('fail_rate')} % (collisions with the obstacle "
             f"{rate('collision_obstacle_rate')}, floor or walls {rate('collision_workspace_rate')}, itself "
             f"{rate('collision_self_rate')}), timeout rate {rate('timeout_rate')} %. "
             + estimate +
             f"Commit `{result['git_commit']}`; `{result['command']}`."]
    return "\n".join(lines) + "\n"


def validate(args: Args) -> None:
    """Refuse what the seeding scheme cannot play, before anything starts."""
    if not 1 <= args.episodes <= SEED_STRIDE:
        raise ValueError(f"--episodes must be in 1 .. {SEED_STRIDE}, got {args.episodes}")
    if not args.seeds:
        raise ValueError("--seeds needs at least one seed")
    check_task_id(args.env_id, "--env-id")
    bad = [s for s in args.seeds if not 0 <= s <= MAX_SEED]
    if bad:
        raise ValueError(f"--seeds {' '.join(map(str, bad))}: evaluation seeds must be in 0 .. {MAX_SEED} (seed s plays "
                         f"the episodes seeded {EVAL_SEED_BASE:,} + s * {SEED_STRIDE:,} + k, below the in-training "
                         "evaluation's 1.5 * 10^9)")


def run(args: Args, argv: list[str] | None = None) -> dict[str, Any]:
    validate(args)
    t0, commit = time.time(), git_commit()  # the code that runs, not what HEAD is when it ends
    recording = args.rerun is not None
    num_workers = args.num_workers if args.num_workers is not None else (0 if recording else 2)
    spec = PolicySpec.parse(args.policy)
    if spec.privileged and args.model == "visual":
        raise ValueError(f"--policy {args.policy} reads the scalar observation (the obstacle position); use --model auto "
                         "or scalar, or --policy expert:VISUAL.pt for the expert on a visual model's estimate")
    policies: dict[int, Any] = {}  # seed -> trained policy, each file loaded once
    if spec.trained:
        for seed in args.seeds if spec.per_seed else args.seeds[:1]:
            policies[seed] = spec.load(seed=seed, env_id=args.env_id)
            note = policies[seed].check_task(args.env_id)
            if note:
                print(note)
        models = {p.model for p in policies.values()}
        if len(models) > 1:
            raise ValueError(f"{args.policy} names models of different kinds ({sorted(models)}): evaluate them apart")
        model = models.pop()
    else:
        model = spec.model(("visual" if recording else "scalar") if args.model == "auto" else args.model)
    num_envs = max(1, min(args.num_envs, args.episodes))
    recorder = None
    if recording:
        from ms_visavoid.tools.viz import EpisodeRecorder

        config = task_config(args.env_id)
        recorder = EpisodeRecorder(args.rerun, max_episodes=args.rerun_episodes, rgb=args.rerun_rgb,
                                   outcomes=args.rerun_outcomes, camera_views=config.camera_views,
                                   instance_levels=obstacle_levels(config.num_obstacles)
                                   if config.instance_segmentation else ())
    per_seed = []
    envs = make_vec_env(num_envs, model, seed=EVAL_SEED_BASE + args.seeds[0] * SEED_STRIDE, num_workers=num_workers,
                        env_id=args.env_id, task_kwargs=dict(obstacle_size_per_episode=True)
                        if args.obstacle_size_per_episode else None)
    try:
        for seed in args.seeds:
            if spec.trained:
                policy = policies[seed if spec.per_seed else args.seeds[0]]
            else:  # a rule or the planner: a fresh one per seed (random seeded with it)
                policy = spec.load(model=model, seed=seed, env_id=args.env_id)
            t_seed = time.time()
            result = evaluate(policy, envs, args.episodes, recorder=recorder, seed=EVAL_SEED_BASE + seed * SEED_STRIDE)
            per_seed.append({"seed": seed, "policy": args.policy.replace("{seed}", str(seed)),
                             "first_episode_seed": EVAL_SEED_BASE + seed * SEED_STRIDE, **result,
                             "wall_time_s": time.time() - t_seed})
            if args.print_episodes:
                for r in result["records"]:
                    print(f"  episode {r['episode']:4d} (seed {r['seed']}): {record_outcome(r):19s} return "
                          f"{r['return']:8.2f}, length {r['length']:3d}{perception(r, model)}")
            print(f"seed {seed}: success {result['success_rate']:.1%}, fail {result['fail_rate']:.1%} (obstacle "
                  f"{result['collision_obstacle_rate']:.1%}, workspace {result['collision_workspace_rate']:.1%}, self "
                  f"{result['collision_self_rate']:.1%}), "
                  f"timeout {result['timeout_rate']:.1%}, return {result['episodic_reward']:.2f}, "
                  f"length {result['episode_length']:.2f}{perception(result, model)} ({time.time() - t_seed:.1f} s)")
    finally:
        envs.close()
        if recorder is not None:
            recorder.close()
    argv = sys.argv[1:] if argv is None else argv
    out = {
        "policy": args.policy, "env_id": args.env_id, "model": model, "seeds": list(args.seeds),
        "episodes_per_seed": args.episodes,
        **{k: mean_std([s[k] for s in per_seed]) for k in METRICS},
        **{k: mean_std([s[k] for s in per_seed]) for k in PERCEPTION_KEYS if all(k in s for s in per_seed)},
        "per_seed": per_seed,
        "reference": reference_key(args.policy, model),
        "dissertation": DISSERTATION[reference_key(args.policy, model)],
        "num_envs": num_envs, "num_workers": num_workers, "rerun": str(args.rerun) if recording else None,
        "command": shlex.join(["python", "eval/evaluate.py", *argv]), "git_commit": commit,
        "wall_time_s": time.time() - t0,
    }
    summary = {k: out[k] for k in METRICS}
    print(json.dumps({"policy": args.policy, **summary, "wall_time_s": round(out["wall_time_s"], 1)}, indent=1))
    if args.json_path is not None:
        args.json_path.parent.mkdir(parents=True, exist_ok=True)
        args.json_path.write_text(json.dumps(out, indent=1) + "\n")
    if args.md is not None:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(markdown(out))
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return run(tyro.cli(Args, args=argv), argv)


def cli() -> None:
    """``python eval/evaluate.py`` and the console script ``ms-visavoid-evaluate``."""
    run_command_line(main, "eval/evaluate.py")


if __name__ == "__main__":
    cli()
