"""The scripts: eval/evaluate.py, eval/plot.py, eval/compare.py and baselines/export_policy.py; the command lines of
eval/tune_detour.py, label_fit.py and the benchmarks."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch
import tyro

from ms_visavoid.baselines import export_policy as export
from ms_visavoid.baselines import td3
from ms_visavoid.baselines.run_dir import TrainState, checkpoint_payload
from ms_visavoid.eval import bench_env, bench_reset, bench_td3, compare, head_fit, label_fit, plot, sensitivity, tune_detour
from ms_visavoid.eval import evaluate as cli
from ms_visavoid.policies import DetourPolicy, load_policy
from ms_visavoid.policies.checkpoint import CHECKPOINT_FORMAT, atomic_save
from ms_visavoid.policies.checkpoint import export_policy as export_checkpoint
from ms_visavoid.robot.constants import START_TCP
from tests.fakes import spaces

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- eval/evaluate.py
def test_evaluate_cli_writes_every_field(tmp_path):
    out, md = tmp_path / "naive.json", tmp_path / "naive.md"
    argv = ["--policy", "naive", "--episodes", "2", "--seeds", "3", "5", "--num-envs", "2", "--num-workers", "0",
            "--json", str(out), "--md", str(md)]
    cli.main(argv)
    result = json.loads(out.read_text())
    for key in ("policy", "model", "seeds", "episodes_per_seed", "per_seed", "command", "git_commit", "wall_time_s",
                "num_envs", "num_workers", "dissertation"):
        assert key in result, key
    assert result["command"] == "python eval/evaluate.py " + " ".join(argv)
    assert re.fullmatch(r"unknown|[0-9a-f]{40}(\+dirty)?", result["git_commit"])
    assert [s["seed"] for s in result["per_seed"]] == [3, 5]
    for metric in ("success_rate", "fail_rate", "timeout_rate", "episodic_reward", "episode_length"):
        values = [s[metric] for s in result["per_seed"]]
        assert result[metric] == pytest.approx({"mean": np.mean(values), "std": np.std(values)})
    for s in result["per_seed"]:
        first = 1_000_000_000 + s["seed"] * 100_000
        assert [r["seed"] for r in s["records"]] == [first, first + 1]
        assert s["success_rate"] + s["fail_rate"] + s["timeout_rate"] == pytest.approx(1.0)
        assert all((r["collision"] in ("obstacle", "workspace", "self")) == r["fail"] for r in s["records"])
        kinds = sum(s[f"collision_{k}_rate"] for k in ("obstacle", "workspace", "self"))
        assert kinds == pytest.approx(s["fail_rate"])
        assert s["episodic_reward"] == pytest.approx(np.mean([r["return"] for r in s["records"]]))
    assert result["per_seed"][0]["records"] != result["per_seed"][1]["records"]
    text = md.read_text()
    assert "| policy | success rate (%) | episodic reward | episode length |" in text
    assert "| Naive (dissertation, 5 seeds) | 48.48 ± 1.60 | -41.49 ± 0.62 | 44.82 ± 0.76 |" in text
    sr = result["success_rate"]
    assert f"| naive (ours, 2 seeds × 2 episodes) | {100 * sr['mean']:.2f} ± {100 * sr['std']:.2f} |" in text
    assert "obstacle_hidden" not in result and "hidden" not in text  # the scalar observation has no image
    # on the camera image: how much of the obstacle the policy saw, per seed and over seeds
    visual = cli.main(["--policy", "naive", "--model", "visual", "--episodes", "1", "--seeds", "3", "--num-envs", "1",
                       "--num-workers", "0", "--md", str(md)])
    hidden = visual["per_seed"][0]["obstacle_hidden"]
    assert visual["obstacle_hidden"] == {"mean": hidden, "std": 0.0} and visual["obstacle_pixels"]["mean"] > 0
    assert f"is hidden (out of the picture or behind the arm) on {100 * hidden:.2f} ± 0.00 % of the steps" in md.read_text()


# ---------------------------------------------------------------------------------------------- eval/plot.py
def test_plot_aggregates_runs_and_writes_the_figures(tmp_path):
    grid, mean, low, high = plot.aggregate([(np.array([0, 10, 20]), np.array([0.0, 1.0, 2.0])),
                                            (np.array([0, 20, 30]), np.array([2.0, 4.0, 9.0]))], "minmax")
    assert grid.tolist() == [0, 10, 20]  # where both runs are defined
    assert mean.tolist() == [1.0, 2.0, 3.0] and low.tolist() == [0.0, 1.0, 2.0] and high.tolist() == [2.0, 3.0, 4.0]
    runs = []
    for k, model in enumerate(["visual", "visual", "scalar"]):
        run = tmp_path / f"td3_{model}_s{k}"
        run.mkdir()
        lines = [{"kind": "eval", "step": s, "success_rate": s / 400 + k / 10, "episodic_reward": -50 + s / 10,
                  "episode_length": 100 - s / 10} for s in (100, 200, 300)]
        lines += [{"kind": "train", "step": s, "aux_loss": 1.0 / s if model == "visual" else None} for s in (50, 150, 250)]
        (run / "log.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
        runs.append(run)
    baseline = {m: {"mean": v, "std": 0.01} for m, v in
                (("success_rate", 0.48), ("episodic_reward", -41.0), ("episode_length", 44.0))}
    (tmp_path / "naive.json").write_text(json.dumps(baseline))
    out = tmp_path / "figs"
    written = plot.main(plot.Args(runs=runs, out=out, naive=tmp_path / "naive.json"))
    names = {p.name for p in written}
    assert names == {"success_rate.png", "episodic_reward.png", "episode_length.png", "figure24.png", "aux_loss.png"}
    assert all((out / n).stat().st_size > 5000 for n in names)
    assert plot.run_model(runs[2]) == "scalar"
    with pytest.raises(ValueError, match="one label per run"):
        plot.main(plot.Args(runs=runs, out=out, labels=["a"]))
    timed = [{"kind": "eval", "step": 100, "wall_time": 1800.0, "success_rate": 0.5}]
    assert [a.tolist() for a in plot.series(timed, "eval", "success_rate", "wall_time")] == [[0.5], [0.5]]  # hours
    assert [a.tolist() for a in plot.series(timed, "eval", "success_rate", "wall_time", max_x=0.25)] == [[], []]


def test_plot_reads_a_shipped_policys_in_training_evaluations():
    shipped = REPO / "baselines" / "policies" / "visual_long_s1.pt"
    records = plot.read_run(shipped)
    steps, success = plot.series(records, "eval", "success_rate")
    assert len(steps) == 20 and steps[-1] == 1_000_000 and 0 <= success.min() <= success.max() <= 1
    assert plot.run_model(shipped) == "visual"
    with pytest.raises(FileNotFoundError, match="dagger.py"):
        plot.read_run(REPO / "no_such_run")


# ---------------------------------------------------------------------------------------------- shipped policies
def test_exported_policies_evaluate_per_seed_and_carry_a_model_card(tmp_path):
    """export_policy keeps the actor only (same actions, a fraction of the bytes); eval/evaluate.py's {seed}
    template evaluates model s on evaluation seed s; the card quotes the training command and that row."""
    obs = torch.randn(4, 26)
    for seed in (0, 1):
        torch.manual_seed(seed)
        agent = td3.TD3(*spaces("scalar"), hidden_dim=16)
        args = td3.Args(model="scalar", seed=seed, replay_ratio=0.25, run_dir=tmp_path / f"run{seed}")
        state = TrainState(global_step=1000 * (seed + 1), wall_time=61.0,
                               segments=[{"step": 0, "commit": "abc123", "machine": "test cpu", "argv": [], "started": ""}])
        atomic_save(checkpoint_payload(args, agent, state, np.random.default_rng(0)), tmp_path / f"c{seed}.pt")
        export.main([str(tmp_path / f"c{seed}.pt"), str(tmp_path / "policies" / f"scalar_s{seed}")])
        shipped = tmp_path / "policies" / f"scalar_s{seed}.pt"
        assert shipped.stat().st_size < (tmp_path / f"c{seed}.pt").stat().st_size / 3
        torch.testing.assert_close(load_policy(shipped)(obs), agent.actor(obs))
    template = str(tmp_path / "policies" / "scalar_s{seed}.pt")
    out = tmp_path / "scalar.json"
    result = cli.main(["--policy", template, "--episodes", "1", "--seeds", "0", "1", "--num-envs", "1", "--num-workers",
                       "0", "--json", str(out), "--md", str(tmp_path / "scalar.md")])
    assert result["model"] == "scalar" and result["reference"] == "scalar"
    # the scalar model's "estimate" is the obstacle position its observation holds: off by nothing
    assert result["obstacle_error"] == {"mean": 0.0, "std": 0.0}
    assert result["obstacle_error_xyz"] == {"mean": [0.0] * 3, "std": [0.0] * 3}
    assert ("The scalar actor is given the obstacle's position; its estimate (that position) is off by 0.0 ± 0.0 cm"
            in (tmp_path / "scalar.md").read_text())
    assert "along each axis by x 0.0 ± 0.0, y 0.0 ± 0.0, z 0.0 ± 0.0 cm" in (tmp_path / "scalar.md").read_text()
    assert [r["policy"] for r in result["per_seed"]] == [template.format(seed=s) for s in (0, 1)]

    export.main([str(tmp_path / "c1.pt"), str(tmp_path / "policies" / "scalar_s1"), "--eval", str(out)])
    card = (tmp_path / "policies" / "scalar_s1.md").read_text()
    assert f"python baselines/td3.py --model scalar --seed 1 --run-dir {tmp_path / 'run1'} --replay-ratio 0.25\n" in card
    assert "commit `abc123`; test cpu" in card and "0 h 01 min 01 s" in card
    row = result["per_seed"][1]
    assert f"| 1 | {100 * row['success_rate']:.1f} | {100 * row['fail_rate']:.1f} |" in card
    # a shipped file exported again onto itself (its training checkpoint gone) keeps its card and weights
    export.main([str(shipped), str(tmp_path / "policies" / "scalar_s1"), "--eval", str(out)])
    assert (tmp_path / "policies" / "scalar_s1.md").read_text() == card
    torch.testing.assert_close(load_policy(shipped)(obs), agent.actor(obs))
    # a checkpoint from before td3.py recorded its commit: --commit / --machine reach the card and stay in the shipped
    # file, so exporting that file again keeps them
    atomic_save(checkpoint_payload(td3.Args(model="scalar", seed=1), agent, TrainState(segments=[]),
                                                 np.random.default_rng(0)), tmp_path / "old.pt")
    export.main([str(tmp_path / "old.pt"), str(tmp_path / "old_s1"), "--commit", "def456", "--machine", "old cpu"])
    assert "commit `def456`; old cpu" in (tmp_path / "old_s1.md").read_text()
    export.main([str(tmp_path / "old_s1.pt"), str(tmp_path / "old_s1")])
    assert "commit `def456`; old cpu" in (tmp_path / "old_s1.md").read_text()
    with pytest.raises(ValueError, match="no evaluation seed 2"):
        export.eval_row(out, 2, tmp_path / "policies" / "scalar_s2.pt")
    mixed = td3.TD3(*spaces("visual"), hidden_dim=16, feature_dim=8)
    atomic_save(checkpoint_payload(td3.Args(), mixed, TrainState(), np.random.default_rng(0)),
                          tmp_path / "policies" / "scalar_s2.pt")
    with pytest.raises(ValueError, match="models of different kinds"):
        cli.main(["--policy", template, "--episodes", "1", "--seeds", "0", "1", "2", "--num-workers", "0"])
    torch.save({"format": CHECKPOINT_FORMAT, "actor": {}}, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match="not a training checkpoint"):
        export_checkpoint(tmp_path / "partial.pt", tmp_path / "x.pt")


def test_compare_pairs_episodes_by_seed(tmp_path):
    """eval/compare.py pairs two evaluations on the episodes both played and profiles how each one's episodes end."""

    def result(outcomes):  # seed -> (success, collision or None, length)
        records = [{"seed": seed, "success": ok, "fail": hit is not None, "collision": hit, "length": length}
                   for seed, (ok, hit, length) in outcomes.items()]
        return {"per_seed": [{"records": records}]}

    a = {1: (True, None, 40), 2: (False, "obstacle", 20), 3: (False, "obstacle", 30), 4: (True, None, 50)}
    b = {2: (True, None, 45), 3: (False, None, 250), 4: (True, None, 44), 5: (True, None, 41)}
    for name, outcomes in (("a", a), ("b", b)):
        (tmp_path / f"{name}.json").write_text(json.dumps(result(outcomes)))
    out = compare.main(compare.Args(results=[tmp_path / "a.json", tmp_path / "b.json"], json_path=tmp_path / "c.json"))
    assert out["profiles"][str(tmp_path / "a.json")] == {
        "episodes": 4, "outcomes": {"collision_obstacle": 2, "success": 2},
        "median_length_collision_obstacle": 25.0, "median_length_success": 45.0}
    assert out["profiles"][str(tmp_path / "b.json")]["outcomes"] == {"success": 3, "timeout": 1}
    pair = out["pairs"][0]
    assert (pair["shared_episodes"], pair["both"], pair["first_only"], pair["second_only"], pair["neither"]) == (3, 1, 0, 1, 1)
    assert pair["mcnemar_p"] == 1.0  # one discordant episode: no evidence either way
    # McNemar's exact test per evaluation seed (episode seeds 10^9 + 100,000 s + k): seed 0 splits 6 / 0, seed 1 1 / 1
    base = 1_000_000_000
    first = {base + k: (True, None, 40) for k in range(8)} | {base + 100_000: (False, "obstacle", 20),
                                                             base + 100_001: (True, None, 40)}
    second = {base + k: (k >= 6, None if k >= 6 else "obstacle", 40) for k in range(8)} | {
        base + 100_000: (True, None, 40), base + 100_001: (False, "obstacle", 20)}
    for name, outcomes in (("f", first), ("s", second)):
        (tmp_path / f"{name}.json").write_text(json.dumps(result(outcomes)))
    pair = compare.main(compare.Args(results=[tmp_path / "f.json", tmp_path / "s.json"]))["pairs"][0]
    assert (pair["first_only"], pair["second_only"]) == (7, 1)
    assert pair["mcnemar_p"] == pytest.approx(2 * (1 + 8) / 2 ** 8)  # P(<= 1 of 8) + P(>= 7 of 8)
    assert {ev: (c["first_only"], c["second_only"], c["mcnemar_p"]) for ev, c in pair["by_evaluation_seed"].items()} == {
        "0": (6, 0, pytest.approx(2 / 2 ** 6)), "1": (1, 1, 1.0)}
    assert json.loads((tmp_path / "c.json").read_text()) == out
    # with obstacle estimates: their mean error for each outcome
    estimated = result(a)
    for record, error in zip(estimated["per_seed"][0]["records"], (0.01, 0.10, 0.20, 0.03), strict=True):
        record["obstacle_error"], record["obstacle_error_xyz"] = error, [0.0, 0.0, error]
    (tmp_path / "e.json").write_text(json.dumps(estimated))
    errors = compare.main(compare.Args(results=[tmp_path / "e.json"]))["profiles"][str(tmp_path / "e.json")]
    assert errors["mean_obstacle_error_by_outcome"] == pytest.approx({"collision_obstacle": 0.15, "success": 0.02})
    assert errors["mean_obstacle_error_xyz_by_outcome"]["collision_obstacle"] == pytest.approx([0.0, 0.0, 0.15])
    assert "mean_obstacle_hidden_by_outcome" not in errors
    for record, hidden in zip(estimated["per_seed"][0]["records"], (0.0, 0.5, 0.3, 0.1), strict=True):
        record["obstacle_hidden"] = hidden
        record["target_pos"], record["obstacle_pos"] = [0.0, 0.0, 10 * hidden], [0.0, 0.0, hidden]
    (tmp_path / "h.json").write_text(json.dumps(estimated))
    seen = compare.main(compare.Args(results=[tmp_path / "h.json"]))["profiles"][str(tmp_path / "h.json")]
    assert seen["mean_obstacle_hidden_by_outcome"] == pytest.approx({"collision_obstacle": 0.4, "success": 0.05})
    assert seen["mean_target_pos_by_outcome"]["collision_obstacle"] == pytest.approx([0.0, 0.0, 4.0])
    assert seen["mean_obstacle_pos_by_outcome"]["success"] == pytest.approx([0.0, 0.0, 0.05])
    # the obstacle's offset from the straight path from the start tool point to the target, and success by it
    start = np.array(START_TCP)
    for record, (side, up) in zip(estimated["per_seed"][0]["records"], ((0.01, 0.0), (0.03, 0.05), (0.15, 0.0),
                                                                         (0.5, -0.1)), strict=True):
        record["target_pos"] = (start + [0.4, 0.0, 0.0]).tolist()  # the path runs along +x
        record["obstacle_pos"] = (start + [0.2, side, up]).tolist()
    (tmp_path / "p.json").write_text(json.dumps(estimated))
    path = compare.main(compare.Args(results=[tmp_path / "p.json"]))["profiles"][str(tmp_path / "p.json")]
    assert path["mean_path_offset_by_outcome"]["collision_obstacle"] == pytest.approx([0.09, 0.025])
    bins = {(b["from_m"], b["to_m"]): (b["episodes"], b["success_rate"]) for b in path["success_by_path_offset"]}
    assert bins[(0.0, 0.02)] == (1, 1.0) and bins[(0.02, 0.04)] == (1, 0.0) and bins[(0.04, 0.06)] == (0, None)
    with pytest.raises(ValueError, match="not an eval/evaluate.py result"):
        compare.episodes(tmp_path / "c.json")


def test_compare_reports_success_by_how_long_each_obstacle_was_hidden():
    """compare.occlusion: success by the episode's most hidden obstacle, and per shape by the obstacle of that shape."""
    def record(success, hidden, shape):
        return {"success": success, "obstacle_hidden_each": hidden, "obstacle_shape": shape}

    records = [record(True, [0.0, 0.0, 0.0], [0, 1, 2]), record(True, [0.05, 0.0, 0.0], [0, 1, 2]),
               record(False, [0.0, 0.6, 0.2], [0, 1, 2]), record(False, [0.3, 0.0, 0.0], [1, 1, 1])]
    occ = compare.occlusion(records)
    assert occ["mean_hidden_each"] == pytest.approx(1.15 / 12)
    bins = {(b["from"], b["to"]): (b["episodes"], b["success_rate"]) for b in occ["most_hidden"]}
    assert bins == {(0.0, 0.0): (1, 1.0), (0.0, 0.1): (1, 1.0), (0.1, 0.25): (0, None), (0.25, 0.5): (1, 0.0),
                    (0.5, 1.0): (1, 0.0)}
    assert sorted(occ["by_shape"]) == ["box", "capsule", "sphere"]
    box = {(b["from"], b["to"]): b["episodes"] for b in occ["by_shape"]["box"]["success_by_hidden"]}
    assert occ["by_shape"]["box"]["obstacles"] == 6 and box[(0.0, 0.0)] == 2 and box[(0.5, 1.0)] == 1
    assert box[(0.25, 0.5)] == 1  # the all-box scene: its most hidden box
    assert occ["by_shape"]["capsule"]["success_by_hidden"][2]["episodes"] == 1  # hidden 20%: (0.1, 0.25]
    assert "hidden on 9.6% of steps" in compare.occlusion_text(occ)


def test_compare_reads_an_evaluation_of_several_obstacles(tmp_path, capsys):
    """A clutter evaluation's records (K obstacle centres each) print and carry the occlusion profile."""
    base = 1_000_000_000
    records = [{"episode": k, "seed": base + k, "success": k % 2 == 0, "fail": k % 2 == 1, "timeout": False,
                "collision": None if k % 2 == 0 else "obstacle", "return": 1.0, "length": 40,
                "target_pos": [0.3, 0.0, 0.6], "obstacle_pos": [[0.2, 0.0, 0.5], [0.2, 0.1, 0.4], [0.1, 0.0, 0.7]],
                "obstacle_hidden_each": [0.0, 0.5 * (k % 2), 0.0], "obstacle_shape": [0, 1, 2]} for k in range(4)]
    (tmp_path / "clutter.json").write_text(json.dumps({"per_seed": [{"records": records}]}))
    profile = compare.main(compare.Args(results=[tmp_path / "clutter.json"]))["profiles"][str(tmp_path / "clutter.json")]
    assert "mean_path_offset_by_outcome" not in profile  # one obstacle's offset from the path only
    assert profile["occlusion"]["by_shape"]["box"]["success_by_hidden"][0] == {"from": 0.0, "to": 0.0, "episodes": 2,
                                                                              "success_rate": 1.0}
    assert "the obstacle(s): collision_obstacle 0.60, 0.53, success 0.60, 0.53" in capsys.readouterr().out  # their mean


def test_evaluate_refuses_seeds_outside_its_scheme_before_starting_anything(tmp_path):
    with pytest.raises(ValueError, match=r"--seeds 90001: evaluation seeds must be in 0 \.\. 4999"):
        cli.main(["--policy", "naive", "--episodes", "1", "--seeds", "0", "90001", "--num-workers", "0"])
    for bad in (-1, 5000):
        with pytest.raises(ValueError, match=rf"--seeds {bad}: evaluation seeds must be in 0 \.\. 4999"):
            cli.run(cli.Args(policy="naive", episodes=1, seeds=[0, bad], num_workers=0))
    with pytest.raises(ValueError, match=r"--env-id 'Gen3Reach-v9' is not a task of this package: use one of "
                                         r"Gen3ReachAvoid-v1, Gen3ReachAvoidClutter-v1, Gen3ReachAvoidTwoCam-v1"):
        cli.run(cli.Args(policy="naive", episodes=1, seeds=[0], num_workers=0, env_id="Gen3Reach-v9"))
    # the largest valid seed plays its episodes below the in-training evaluation's seeds and below 2^32 - 1
    last = cli.EVAL_SEED_BASE + cli.MAX_SEED * cli.SEED_STRIDE + cli.SEED_STRIDE - 1
    assert last < td3.Args().eval_seed_offset < 2**32 - 1


def test_the_scalar_models_line_says_it_is_given_the_obstacle_position():
    given = {"obstacle_error": 0.0, "obstacle_error_xyz": [0.0] * 3}
    assert cli.perception(given, "scalar") == ", given the obstacle position"
    assert cli.perception({"obstacle_error": 0.05, "obstacle_error_xyz": [0.01, 0.02, 0.03]}, "visual") == (
        ", obstacle estimate off by 5.0 cm (x 1.0, y 2.0, z 3.0)")


def test_evaluate_refuses_a_policy_trained_for_another_variant_before_starting_anything():
    for spec in ("baselines/policies/dagger_visual_s0.pt", "expert:baselines/policies/dagger_visual_s0.pt"):
        with pytest.raises(ValueError, match=r"sees 1 camera view.*TwoCam-v1 gives 2 \(top, side\): use the task it"):
            cli.main(["--policy", spec, "--env-id", "Gen3ReachAvoidTwoCam-v1", "--episodes", "1", "--seeds", "0"])
    with pytest.raises(ValueError, match="reads 26 scalar values, but Gen3ReachAvoidClutter-v1 gives 50"):
        cli.main(["--policy", "baselines/policies/dagger_scalar_s0.pt", "--env-id", "Gen3ReachAvoidClutter-v1",
                  "--episodes", "1", "--seeds", "0"])


@pytest.mark.slow  # about 9 s of a research script's episodes
def test_tune_detour_plays_every_setting_on_the_true_and_the_estimated_obstacle(tmp_path):
    out = tune_detour.main(["--bands", "0.05", "--rot-gains", "10", "--height-weights", "1", "0", "--episodes", "2",
                            "--num-envs", "2", "--num-workers", "0", "--perception", "baselines/policies/dagger_visual_s0.pt",
                            "--json", str(tmp_path / "tune.json")])
    rows = json.loads((tmp_path / "tune.json").read_text())["rows"]
    assert rows == json.loads(json.dumps(out["rows"]))
    assert [(r["height_weight"], r["obstacle_seen"]) for r in rows] == [(1.0, "exact"), (1.0, "estimate"),
                                                                         (0.0, "exact"), (0.0, "estimate")]
    assert all(0.0 <= r["success_rate"] <= 1.0 and r["episode_length"] > 0 for r in rows)
    with pytest.raises(ValueError, match="--perception needs a visual policy"):  # a scalar one has no image
        tune_detour.main(["--perception", "baselines/policies/dagger_scalar_s0.pt", "--episodes", "2"])
    with pytest.raises(ValueError, match="--average K needs --noise"):  # the spread to average over
        tune_detour.main(["--average", "4", "--episodes", "2"])
    for bad in (["0.3,0.2"], ["0.175"], ["a,b"]):
        with pytest.raises(ValueError, match="--margins takes trigger,clearance pairs"):
            tune_detour.main(["--margins", *bad, "--episodes", "2"])


RESEARCH_SCRIPTS = {"eval/tune_detour.py": tune_detour, "eval/label_fit.py": label_fit, "eval/bench_env.py": bench_env,
                    "eval/bench_td3.py": bench_td3, "eval/sensitivity.py": sensitivity}
"""Scripts run from a checkout, whose command lines the docs quote (argparse before, tyro now)."""


def documented_command_lines() -> list[tuple[str, list[str]]]:
    """(script, arguments) of every command line of ``RESEARCH_SCRIPTS`` in the README, docs/ and their docstrings."""
    pattern = re.compile(r"python (eval/(?:tune_detour|label_fit|bench_env|bench_td3|sensitivity)\.py)([^`#|&\n\\\[]*)")
    texts = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), *(REPO / s for s in RESEARCH_SCRIPTS)]
    return [(m.group(1), shlex.split(m.group(2))) for path in texts for m in pattern.finditer(path.read_text())]


def test_the_research_scripts_command_lines_in_the_docs_parse_to_what_they_meant():
    lines = documented_command_lines()
    assert {script for script, _ in lines} == set(RESEARCH_SCRIPTS), lines
    for script, argv in lines:
        tyro.cli(RESEARCH_SCRIPTS[script].Args, args=argv)  # exits (a usage error) on a flag it does not take
    args = tyro.cli(tune_detour.Args, args=shlex.split(
        "--bands 0.05 --rot-gains 10 --height-weights 0 --lifts 0.5 0.7 --margins 0.175,0.25 0.175,0.35 "
        "--noise 0.02 0.02 0.04 --average 16 --episodes 300 --num-workers 1 --json out.json"))
    assert (args.bands, args.rot_gains, args.height_weights, args.lifts) == ([0.05], [10.0], [0.0], [0.5, 0.7])
    assert tune_detour.parse_margins(args.margins) == [(0.175, 0.25), (0.175, 0.35)]
    assert (args.noise, args.average, args.episodes, args.num_workers, args.json_path) == (
        (0.02, 0.02, 0.04), 16, 300, 1, Path("out.json"))
    assert tyro.cli(tune_detour.Args, args=[]) == tune_detour.Args(bands=[0.0, 0.05], rot_gains=[1.0, 10.0])
    args = tyro.cli(label_fit.Args, args=["runs/a", "runs/b", "--last", "100", "--checkpoint", "best.pt"])
    assert (args.runs, args.last, args.checkpoint) == ([Path("runs/a"), Path("runs/b")], 100, "best.pt")
    with pytest.raises(ValueError, match="give one or more run directories"):
        label_fit.main([])
    # bench_env.py runs itself with --parts-only on a baseline tree (baseline_parts)
    args = tyro.cli(bench_env.Args, args=["--parts-only", "--steps", "500", "--json", "parts.json"])
    assert (args.parts_only, args.steps, args.repeats, args.json_path, args.baseline) == (
        True, 500, 3, Path("parts.json"), None)
    args = tyro.cli(bench_td3.Args, args=["--batch-sizes", "--num-envs", "4"])
    assert (args.batch_sizes, args.num_envs, args.steps) == ([], 4, 2500)
    with pytest.raises(ValueError, match="--steps must be >= 50"):
        bench_env.main(bench_env.Args(steps=10))
    with pytest.raises(ValueError, match="--resets and --repeats must be >= 1"):
        bench_reset.main(["--resets", "0"])
    with pytest.raises(ValueError, match="is not a task of this package"):
        bench_reset.main(["--env-id", "PushCube-v1"])


def test_the_mean_over_no_spread_is_the_rule_and_a_spread_blurs_the_way_around():
    AveragedOverNoise = tune_detour.AveragedOverNoise
    rule = DetourPolicy(height_weight=0.0, lift=0.5)
    obs = torch.zeros(2, 26, dtype=torch.float64)
    obs[:, 0:3] = torch.tensor([0.5, 0.01, 0.5])  # the obstacle 1 cm left of the path (row 0), 8 cm (row 1)
    obs[1, 1] = 0.08
    obs[:, 3:6], obs[:, 6:9] = torch.tensor([0.8, 0.0, 0.5]), torch.tensor([0.2, 0.0, 0.5])  # target, agent
    obs[:, 9] = 1.0
    torch.testing.assert_close(AveragedOverNoise(rule, (0.0, 0.0, 0.0), 8)(obs), rule(obs))
    exact, blurred = rule(obs)[:, 1], AveragedOverNoise(rule, (0.02, 0.02, 0.04), 64)(obs)[:, 1]
    # both go right (-y); 1 cm off the path, 2 cm of error leaves under half of that side in the mean, 8 cm off nearly all
    assert exact[0] < -0.4 and blurred[0] > 0.5 * exact[0] and blurred[1] < 0.9 * exact[1]


def test_head_fit_trains_each_encoder_on_the_stored_images_and_scores_the_held_out_states(tmp_path):
    """eval/head_fit.py on a small stored dataset: every encoder named is fitted (its loss on held-out states finite,
    its centre error per obstacle), a label whose position is drawn in the image is learned below its spread, and a
    wrong encoder name or a label of another task's width is refused saying what fits."""
    rng = np.random.default_rng(0)
    n = 700
    label = np.zeros((n, 27), np.float32)  # three obstacles' x, y; the rest 0
    for k in range(3):
        label[:, 9 * k: 9 * k + 2] = rng.uniform(-0.3, 0.3, (n, 2))
    image = np.zeros((n, 1, 64, 64), np.uint8)
    for i in range(n):  # each obstacle's x, y as a bright square: the images carry the label's centres
        for k in range(3):
            r, c = (32 + label[i, 9 * k: 9 * k + 2] * 90).astype(int)
            image[i, 0, r - 2:r + 2, c - 2:c + 2] = 85
    run = tmp_path / "run"
    run.mkdir()
    np.savez(run / "replay.npz", obs_image=image, obs_state=np.zeros((n, 23), np.float32), obstacle_pos=label)
    out = head_fit.main([str(run), "--env-id", "Gen3ReachAvoidClutter-v1", "--encoders", "dissertation", "wide",
                         "--steps", "100", "--batch-size", "32", "--holdout", "100", "--json", str(tmp_path / "fit.json")])
    rows = {row["encoder"]: row for row in out["encoders"]}
    assert set(rows) == {"dissertation", "wide"} and json.loads((tmp_path / "fit.json").read_text())["states"] == n
    blank = head_fit.centre_error(head_fit.LabelLayout.of("Gen3ReachAvoidClutter-v1"), torch.zeros(100, 27),
                                  torch.as_tensor(label[-100:])).mean().item()  # the estimate at the centres' mean
    for row in rows.values():
        assert np.isfinite(row["held_out_loss"]) and len(row["held_out_error_each_cm"]) == 3
    assert rows["wide"]["held_out_error_cm"] < 0.8 * 100 * blank  # it read the squares' places from the images
    with pytest.raises(ValueError, match="--encoders must name some of dissertation, wide, coord"):
        head_fit.main([str(run), "--env-id", "Gen3ReachAvoidClutter-v1", "--encoders", "resnet"])
    with pytest.raises(ValueError, match="needs a visual run's images and 3 label values of Gen3ReachAvoid-v1"):
        head_fit.main([str(run), "--env-id", "Gen3ReachAvoid-v1"])
