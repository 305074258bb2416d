"""eval/sensitivity.py: a tiny run writes its JSON and plot, level 0 is played once and shared, bad input is one line."""

from __future__ import annotations

import json
import re

import pytest

from ms_visavoid.eval import sensitivity


@pytest.mark.slow  # about 14 s (six evaluations with cameras); the script's checks and table rows stay in the default run
def test_a_tiny_run_writes_the_json_and_the_plot(tmp_path):
    out = sensitivity.main(["--policies", "naive", "baselines/policies/dagger_visual_s{seed}.pt@1", "--seeds", "0",
                            "--episodes", "2", "--num-envs", "2", "--num-workers", "0",
                            "--factors", "camera_tilt", "latency", "--levels", "camera_tilt=0,5", "latency=2",
                            "--json", str(tmp_path / "s.json"), "--plot", str(tmp_path / "s.png")])
    saved = json.loads((tmp_path / "s.json").read_text())
    assert saved["complete"] and saved["levels"] == {"camera_tilt": [0.0, 5.0], "latency": [2.0]}
    assert "eval/sensitivity.py" in saved["command"] and saved["git_commit"]
    student = saved["policies"]["baselines/policies/dagger_visual_s{seed}.pt"]
    assert student["seeds"] == [1] and saved["policies"]["naive"]["seeds"] == [0]
    tilted = student["results"]["camera_tilt"]["5"]
    assert tilted["task_kwargs"] == {"camera_tilt_deg": [5.0, 5.0]} and tilted["per_seed"][0]["episodes"] == 2
    assert student["results"]["latency"]["2"]["task_kwargs"] == {"action_latency": [2, 2]}
    assert student["results"]["camera_tilt"]["0"]["task_kwargs"] == {}
    assert 0 <= tilted["success_rate"]["mean"] <= 1 and out["policies"].keys() == saved["policies"].keys()
    assert (tmp_path / "s.png").stat().st_size > 10_000
    both = sensitivity.main(["--replot", str(tmp_path / "s.json"), str(tmp_path / "s.json"),
                             "--json", str(tmp_path / "both.json"), "--plot", str(tmp_path / "both.png"),
                             "--md", str(tmp_path / "both.md")])
    assert json.loads((tmp_path / "both.json").read_text())["policies"] == both["policies"]
    assert both["policies"].keys() == saved["policies"].keys() and (tmp_path / "both.png").stat().st_size > 10_000
    assert both["runs"][0]["command"] == saved["command"] and len(both["runs"]) == 2
    rows = (tmp_path / "both.md").read_text().splitlines()
    assert rows[0] == "| factor | level | naive (seed 0) | dagger_visual_s{seed} (seed 1) |" and len(rows) == 5
    assert rows[3].startswith("| camera_tilt | 5 degrees | ") and rows[4].startswith("| latency | 2 control steps | ")


def test_no_evaluation_starts_after_stop_at(tmp_path):
    out = sensitivity.main(["--policies", "naive", "--seeds", "0", "--episodes", "1", "--num-envs", "1",
                            "--num-workers", "0", "--factors", "latency", "--stop-at", "00:00",
                            "--json", str(tmp_path / "s.json"), "--plot", str(tmp_path / "s.png")])
    saved = json.loads((tmp_path / "s.json").read_text())
    assert not out["complete"] and not saved["complete"] and saved["policies"]["naive"]["results"] == {}


@pytest.mark.parametrize("argv, needle", [
    (["--factors", "blur"], "--factors blur: unknown"),
    (["--levels", "latency=-1"], "latency: levels must be >= 0 and whole numbers"),
    (["--levels", "erosion=1.5"], "erosion: levels must be >= 0 and whole numbers"),
    (["--levels", "tilt=1"], "--levels 'tilt=1': write FACTOR=X,Y,..."),
    (["--policies", "naive@9999"], "naive@9999: evaluation seeds must be in 0 .. 4999"),
    (["--stop-at", "25:00"], "--stop-at '25:00': write HH:MM"),
])
def test_bad_input_is_one_clear_error(argv, needle, tmp_path):
    with pytest.raises(ValueError, match="^" + re.escape(needle)) as e:
        sensitivity.main([*argv, "--json", str(tmp_path / "s.json")])
    assert "\n" not in str(e.value) and not (tmp_path / "s.json").exists()


def test_a_modular_baseline_and_a_rule_keep_their_kind_in_the_table():
    from ms_visavoid.eval.sensitivity import policy_label

    assert policy_label("expert:baselines/policies/dagger_visual_s1.pt", [1]) == "expert:dagger_visual_s1 (seed 1)"
    assert policy_label("baselines/policies/dagger_visual_s{seed}.pt", [0, 1]) == "dagger_visual_s{seed} (seeds 0,1)"
    assert policy_label("detour:clearance=0.35", [0]) == "detour:clearance=0.35 (seed 0)"
