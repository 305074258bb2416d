"""The trained policies in baselines/policies/ are what the README says: small, documented, and they replay the
first episodes of their recorded evaluation (results/*.json, results/variants/*.json for a variant's model)
on this machine. One model of each kind replays by default; ``pytest -m slow`` replays all of them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from ms_visavoid.policies import load_policy
from ms_visavoid.policies.checkpoint import load_checkpoint, written_by
from ms_visavoid.spec import TASK_ID
from ms_visavoid.tools.evaluation import evaluate
from ms_visavoid.vector import make_vec_env

REPO = Path(__file__).resolve().parents[1]
POLICIES = sorted((REPO / "baselines" / "policies").glob("*.pt"))
DEFAULT_REPLAYS = ("dagger_visual_s1.pt", "scalar_s0.pt")
"""One model of each kind replays in the default run (the demo's visual model, a scalar one); ``-m slow`` replays
every shipped model."""
REPLAYED_EPISODES = 3
EVALUATIONS = [*sorted((REPO / "results").glob("*.json")),
               *sorted((REPO / "results" / "variants").glob("*.json"))]
"""Where a shipped model's evaluation is (superseded/ holds evaluations of models no longer shipped)."""


def test_the_demo_policy_ships():
    readme = (REPO / "README.md").read_text()
    demo = re.search(r"--policy (baselines/policies/\S+\.pt)", readme.split("```bash")[1])
    assert demo is not None, "the README's first command should evaluate a shipped policy"
    assert (REPO / demo.group(1)) in POLICIES


@pytest.mark.parametrize("path", [p if p.name in DEFAULT_REPLAYS else pytest.param(p, marks=pytest.mark.slow)
                                  for p in POLICIES], ids=[p.stem for p in POLICIES])
def test_shipped_policy_is_small_documented_and_replays_its_evaluation(path):
    assert path.stat().st_size < 2_000_000
    card = path.with_suffix(".md").read_text()
    assert f"python {written_by(load_checkpoint(path))} " in card and "## Evaluation" in card  # the script that trained it
    policy = load_policy(path)
    rows = [(result, r) for result in map(json.loads, map(Path.read_text, EVALUATIONS))
            for r in result.get("per_seed", []) if Path(r.get("policy", "")).name == path.name
            and not r["policy"].startswith("expert:")]  # the modular baseline's perception is not the model's own row
    assert len(rows) == 1, (f"{path.name} should have exactly one evaluation in results/*.json or "
                             "results/variants/*.json")
    result, row = rows[0]
    assert f"| {row['episodes']} | {100 * row['success_rate']:.1f} |" in card  # the card quotes that evaluation

    # as many environments as the evaluation had: the policy then sees the same batches, and the CPU kernels (whose
    # rounding depends on the batch size) give the same actions to the last digit
    envs = make_vec_env(result["num_envs"], policy.model, seed=row["first_episode_seed"], num_workers=0,
                        env_id=result.get("env_id", TASK_ID))
    try:
        replay = evaluate(policy, envs, REPLAYED_EPISODES, seed=row["first_episode_seed"])
    finally:
        envs.close()
    for ours, recorded in zip(replay["records"], row["records"][:REPLAYED_EPISODES], strict=True):
        assert (ours["seed"], ours["success"], ours["fail"], ours["length"]) == (
            recorded["seed"], recorded["success"], recorded["fail"], recorded["length"])
        assert ours["return"] == pytest.approx(recorded["return"], abs=1e-3)
