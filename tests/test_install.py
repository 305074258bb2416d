"""A plain (non-editable) install puts one package, ``ms_visavoid``, into site-packages (baselines/ and eval/ inside it,
every module of the checkout's packages with them) and the ``ms-visavoid-*`` console scripts beside it; used from
another directory it loads a shipped visual policy and plays an episode with nothing from the source checkout on its
path but the policy file itself. From the checkout, the scripts still run as files."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONSOLE_SCRIPTS = {
    "ms-visavoid-train-td3": "ms_visavoid.baselines.td3:cli",
    "ms-visavoid-dagger": "ms_visavoid.baselines.dagger:cli",
    "ms-visavoid-export-policy": "ms_visavoid.baselines.export_policy:cli",
    "ms-visavoid-evaluate": "ms_visavoid.eval.evaluate:cli",
    "ms-visavoid-compare": "ms_visavoid.eval.compare:cli",
    "ms-visavoid-plot": "ms_visavoid.eval.plot:cli",
    "ms-visavoid-sensitivity": "ms_visavoid.eval.sensitivity:cli",
    "ms-visavoid-demos": "ms_visavoid.tools.demos:cli",
    "ms-visavoid-replay": "ms_visavoid.tools.replay_trajectory:cli",
}
"""The console scripts an install offers: training, DAgger, export, evaluation, comparison, plots, the sensitivity
evaluation, demonstrations and their replay (pyproject's [project.scripts])."""
INSTALLED_AS = {"ms_visavoid": "ms_visavoid", "baselines": "ms_visavoid/baselines", "eval": "ms_visavoid/eval",
                "assets": "ms_visavoid/assets"}
"""Each source folder of the checkout and where it lands in site-packages."""

PLAY = """
import importlib, importlib.util, json, sys
import ms_visavoid, ms_visavoid.baselines, ms_visavoid.eval
from ms_visavoid.tools.evaluation import evaluate
from ms_visavoid.policies import load_policy
from ms_visavoid.vector import make_vec_env

entry_points = {}
for name, target in json.loads(sys.argv[2]).items():
    module, attr = target.split(":")
    entry_points[name] = callable(getattr(importlib.import_module(module), attr))
policy = load_policy(sys.argv[1])
envs = make_vec_env(1, policy.model, seed=0, num_workers=0)
result = evaluate(policy, envs, 1, seed=1_000_100_000)
envs.close()
print(json.dumps({"package": ms_visavoid.__file__, "baselines": ms_visavoid.baselines.__file__,
                  "eval": ms_visavoid.eval.__file__, "entry_points": entry_points,
                  "top_level_baselines": importlib.util.find_spec("baselines") is not None,
                  "top_level_eval": importlib.util.find_spec("eval") is not None, "model": policy.model,
                  "outcome": result["records"][0]["outcome"], "length": result["records"][0]["length"]}))
"""


def source_files(folder: str) -> set[str]:
    """The modules of a source folder, as paths under site-packages."""
    root = REPO / folder
    return {f"{INSTALLED_AS[folder]}/{p.relative_to(root).as_posix()}" for p in root.rglob("*.py")
            if "__pycache__" not in p.parts}


@pytest.mark.slow  # a pip install (about 25 s); the checkout's own scripts run in the default run (below)
def test_non_editable_install_is_one_package_with_console_scripts_and_plays_a_shipped_policy(tmp_path):
    # built from a copy of the checkout's sources: setuptools builds in the source tree, and a build/ left there by an
    # older layout would otherwise be packed into the wheel
    source = tmp_path / "source"
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(".git", ".venv", "build", "runs", "results", "*.egg-info",
                                                                "__pycache__", "*.pt", "*.npz", "*.h5"))
    site = tmp_path / "site"
    build = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                            "--target", str(site), str(source)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    assert "warning" not in build.stderr.lower(), build.stderr  # package data declared the way setuptools expects

    # one top-level package and its metadata (pip --target puts the console scripts in bin/)
    top_level = {p.name for p in site.iterdir()}
    assert top_level == {"ms_visavoid", "ms_visavoid-0.1.0.dist-info", "bin"}, top_level
    installed = {p.relative_to(site).as_posix() for p in (site / "ms_visavoid").rglob("*.py")}
    missing = set().union(*(source_files(folder) for folder in INSTALLED_AS)) - installed
    assert not missing, f"modules of the checkout that the install leaves out: {sorted(missing)}"
    assert (site / "ms_visavoid" / "assets" / "kinova_gen3" / "gen3.urdf").is_file()
    assert {p.name for p in (site / "bin").iterdir()} == set(CONSOLE_SCRIPTS)
    entry_points = (site / "ms_visavoid-0.1.0.dist-info" / "entry_points.txt").read_text().split("\n\n")
    assert sorted(entry_points[0].strip().splitlines()[1:]) == sorted(
        f"{name} = {target}" for name, target in CONSOLE_SCRIPTS.items())

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    play = subprocess.run([sys.executable, "-c", PLAY, str(REPO / "baselines" / "policies" / "visual_long_s1.pt"),
                           json.dumps(CONSOLE_SCRIPTS)], cwd=elsewhere, env=env, capture_output=True, text=True,
                          timeout=300)
    assert play.returncode == 0, play.stderr[-3000:]
    out = json.loads(play.stdout.strip().splitlines()[-1])
    assert all(out[k].startswith(str(site)) for k in ("package", "baselines", "eval")), out
    assert out["entry_points"] == {name: True for name in CONSOLE_SCRIPTS}  # each names a function that exists
    assert not out["top_level_baselines"] and not out["top_level_eval"]  # no generic names
    assert out["model"] == "visual" and out["length"] > 0

    # a console script runs from the install: its help, and a clear one-line error for bad input
    evaluate = site / "bin" / "ms-visavoid-evaluate"
    usage = subprocess.run([sys.executable, str(evaluate), "--help"], cwd=elsewhere, env=env, capture_output=True,
                           text=True, timeout=300)
    assert usage.returncode == 0 and "--policy" in usage.stdout, usage.stderr[-3000:]
    bad = subprocess.run([sys.executable, str(evaluate), "--policy", "missing.pt", "--episodes", "1", "--seeds", "0"],
                         cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1 and bad.stderr.strip().splitlines()[-1].startswith(
        "eval/evaluate.py: error: missing.pt: no such checkpoint"), bad.stderr[-3000:]


def test_the_scripts_still_run_as_files_from_the_checkout():
    for script in ("baselines/td3.py", "eval/evaluate.py"):
        usage = subprocess.run([sys.executable, script, "--help"], cwd=REPO, capture_output=True, text=True, timeout=300)
        assert usage.returncode == 0 and usage.stdout.startswith(f"usage: {script}"), usage.stderr[-3000:]
