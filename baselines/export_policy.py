"""Ship a trained policy (baselines/td3.py or baselines/dagger.py): the actor of a run's checkpoint as a small .pt, and
its model card (.md).

    python baselines/export_policy.py runs/visual_s0/best.pt baselines/policies/visual_s0
    python eval/evaluate.py --policy 'baselines/policies/visual_s{seed}.pt' --seeds 0 1 2 --episodes 100 \
        --json results/visual.json --md results/visual.md
    python baselines/export_policy.py runs/visual_s0/best.pt baselines/policies/visual_s0 --eval results/visual.json

(installed: ``ms-visavoid-export-policy ...``).

The card holds what a user needs to trust or redo the model: the training command (rebuilt from the checkpoint's
arguments), the commit and machine of every training segment (start and each resume), steps, updates, wall time,
the in-training evaluations, and, with ``--eval``, the final evaluation of this model from eval/evaluate.py's JSON
(the per-seed row whose evaluation seed is the model's training seed). The weights do not depend on ``--eval``:
exporting twice writes the same actor.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tyro

from ms_visavoid.baselines import dagger, td3
from ms_visavoid.baselines.run_dir import args_to_dict
from ms_visavoid.policies.checkpoint import export_policy, written_by
from ms_visavoid.spec import TASK_ID
from ms_visavoid.tools.cli import run_command_line


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[Path]
    """best.pt or latest.pt of a baselines/td3.py or baselines/dagger.py run"""
    out: tyro.conf.Positional[Path]
    """output path without suffix: writes OUT.pt and OUT.md"""
    eval: Path | None = None
    """eval/evaluate.py JSON that evaluated OUT.pt (its row for the training seed goes into the card)"""
    commit: str | None = None
    """the training commit, for checkpoints written before td3.py recorded it (ignored when recorded)"""
    machine: str | None = None
    """the training machine, for checkpoints written before td3.py recorded it (ignored when recorded)"""
    note: str | None = None
    """a remark for the card's training section (e.g. what else ran on the machine and inflated the wall time)"""


TRAINERS = {td3.Args.SCRIPT: ("TD3", td3.Args), dagger.Args.SCRIPT: ("DAgger", dagger.Args)}
"""The training scripts a checkpoint can come from: their path -> (the algorithm's name, their arguments)."""


def training_command(policy: dict[str, Any]) -> str:
    """``python baselines/td3.py`` (or dagger.py: the script that wrote the checkpoint) with every argument of the
    checkpoint that differs from that script's defaults."""
    script = written_by(policy)
    defaults = args_to_dict(TRAINERS[script][1]())
    words = ["python", script]
    saved_args = policy["args"]
    for key, value in saved_args.items():
        if key == "resume" or defaults.get(key) == value:
            continue
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            words.append(flag if value else f"--no-{key.replace('_', '-')}")
        else:
            words += [flag, str(value)]
    return shlex.join(words)


def hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600} h {s % 3600 // 60:02d} min {s % 60:02d} s"


def eval_row(eval_json: Path, seed: int, policy_path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    result = json.loads(eval_json.read_text())
    rows = [r for r in result["per_seed"] if r["seed"] == seed]
    if not rows:
        raise ValueError(f"{eval_json} has no evaluation seed {seed} (it has {result['seeds']}): evaluate this model "
                         f"with --seeds {seed}")
    expected = result["policy"].replace("{seed}", str(seed))
    if Path(expected).resolve() != policy_path.resolve():
        raise ValueError(f"{eval_json} evaluated {expected}, not {policy_path}")
    return result, rows[0]


def given_provenance(args: Args) -> list[dict[str, Any]]:
    """The one training segment that --commit / --machine describe, for a checkpoint that predates their recording."""
    return [{"step": 0, "commit": args.commit or "unknown", "machine": args.machine or "unknown", "argv": None,
             "started": None}]


def model_card(policy: dict[str, Any], out: Path, args: Args) -> str:
    saved = policy["args"]
    segments = policy.get("segments") or given_provenance(args)
    evals = policy["eval_history"]
    name = out.name
    algo = TRAINERS[written_by(policy)][0]
    if algo == "DAgger":
        teacher = saved.get("teacher", "expert")  # runs before --teacher existed were labelled by the planner
        if teacher == "detour" and "detour_clearance" in saved:
            teacher += (f" (trigger {saved['detour_trigger']} m, clearance {saved['detour_clearance']} m, lift "
                        f"{saved.get('detour_lift', 0.7)}, height weight {saved.get('detour_height_weight', 1.0)})")
        settings = (f"| teacher, rounds | {teacher}; {saved.get('reset_scenes', 0):,} labelled reset scenes, "
                    f"{saved['expert_steps']:,} teacher steps, then {saved['round_steps']:,} per round with the "
                    f"teacher's share beta^round, beta {saved['beta']}; {saved['updates']:,} Adam steps per round, batch "
                    f"{saved['batch_size']}, lr {saved['lr']:g}, auxiliary weight {saved['aux_weight']:g} |")
    else:
        settings = (f"| replay ratio, batch, learning rates | {saved['replay_ratio']}, {saved['batch_size']}, actor "
                    f"{saved['actor_lr']:g}, critic {saved['critic_lr']:g} |")
    episodes = evals[0].get("episodes", saved.get("eval_episodes")) if evals else saved.get("eval_episodes")
    lines = [f"# {name}: {algo} {saved['model']} policy for {saved.get('env_id', TASK_ID)}", "",
             f"Actor of `{policy['source']}` (training seed {saved['seed']}), exported by `baselines/export_policy.py`. "
             f"Load with `ms_visavoid.policies.load_policy('{out.with_suffix('.pt')}')` or pass the path to "
             "`eval/evaluate.py --policy`.", "",
             "## Training", "",
             "```", training_command(policy), "```", "",
             "| | |", "|---|---|",
             f"| checkpoint step | {policy['global_step']:,} environment steps ({policy['num_updates']:,} updates) |",
             f"| planned steps | {saved['total_timesteps']:,} |",
             f"| wall time to this checkpoint | {hms(policy['wall_time'])} (training loop, environments included) |",
             settings]
    for i, seg in enumerate(segments):
        what = "start" if i == 0 else "resume"
        lines.append(f"| {what} at step {seg['step']:,} | commit `{seg['commit']}`; {seg['machine']} |")
    if args.note:
        lines += ["", args.note]
    lines += ["", f"In-training evaluations ({episodes} fixed episodes, seeds 1.5e9 + training seed + ..., "
              "disjoint from the final evaluation; best.pt is the best mean return):", "",
              "| step | success (%) | return | length |", "|---|---|---|---|"]
    lines += [f"| {r['step']:,}{' (final fit)' if r.get('final_fit') else ''} | {100 * r['success_rate']:.0f} | "
              f"{r['episodic_reward']:.2f} | {r['episode_length']:.1f} |" for r in evals]
    lines.append("")
    if args.eval is not None:
        result, row = eval_row(args.eval, saved["seed"], out.with_suffix(".pt"))
        lines += ["## Evaluation", "",
                  f"`{result['command']}` (commit `{result['git_commit']}`), evaluation seed {row['seed']}: episodes "
                  f"seeded {row['first_episode_seed']:,} + 0 .. {result['episodes_per_seed'] - 1}.", "",
                  "| episodes | success (%) | collision (%) | timeout (%) | return | length |", "|---|---|---|---|---|---|",
                  f"| {row['episodes']} | {100 * row['success_rate']:.1f} | {100 * row['fail_rate']:.1f} | "
                  f"{100 * row['timeout_rate']:.1f} | {row['episodic_reward']:.2f} | {row['episode_length']:.2f} |", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> Path:
    args = tyro.cli(Args, args=argv)
    out = args.out.with_suffix("") if args.out.suffix in (".pt", ".md") else args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    # kept in the shipped file only when given, so that a later re-export with --commit can still fill in an "unknown"
    given = given_provenance(args) if args.commit or args.machine else None
    policy = export_policy(args.checkpoint, out.with_suffix(".pt"), segments=given)
    card = model_card(policy, out, dataclasses.replace(args, out=out))
    out.with_suffix(".md").write_text(card)
    size = out.with_suffix(".pt").stat().st_size
    print(f"wrote {out.with_suffix('.pt')} ({size / 1e6:.2f} MB) and {out.with_suffix('.md')}")
    return out


def cli() -> None:
    """``python baselines/export_policy.py`` and the console script ``ms-visavoid-export-policy``."""
    run_command_line(main, "baselines/export_policy.py")


if __name__ == "__main__":
    cli()
