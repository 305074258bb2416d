"""A plain (non-editable) install, used from another directory, loads a shipped visual policy and plays an episode
with nothing from the source checkout on its path but the policy file itself."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PLAY = """
import json, sys
import ms_visavoid, baselines
from ms_visavoid.tools.evaluation import evaluate
from ms_visavoid.policies import load_policy
from ms_visavoid.vector import make_vec_env

policy = load_policy(sys.argv[1])
envs = make_vec_env(1, policy.model, seed=0, num_workers=0)
result = evaluate(policy, envs, 1, seed=1_000_100_000)
envs.close()
print(json.dumps({"package": ms_visavoid.__file__, "baselines": baselines.__file__, "model": policy.model,
                  "outcome": result["records"][0]["outcome"], "length": result["records"][0]["length"]}))
"""


def test_non_editable_install_loads_and_plays_a_shipped_policy(tmp_path):
    site = tmp_path / "site"
    build = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                            "--target", str(site), str(REPO)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    assert "warning" not in build.stderr.lower(), build.stderr  # package data declared the way setuptools expects
    assert (site / "ms_visavoid" / "assets" / "kinova_gen3" / "gen3.urdf").is_file()

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    play = subprocess.run([sys.executable, "-c", PLAY, str(REPO / "baselines" / "policies" / "visual_long_s1.pt")],
                          cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert play.returncode == 0, play.stderr[-3000:]
    import json

    out = json.loads(play.stdout.strip().splitlines()[-1])
    assert out["package"].startswith(str(site)) and out["baselines"].startswith(str(site))
    assert out["model"] == "visual" and out["length"] > 0
