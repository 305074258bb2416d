"""The visual TD3 on the real task: a short run writes its files, resumes, and its checkpoint evaluates."""

import importlib.util
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("td3", ROOT / "baselines" / "td3.py")
td3 = importlib.util.module_from_spec(_spec)
sys.modules["td3"] = td3
_spec.loader.exec_module(td3)


def test_visual_smoke_run_checkpoints_resumes_and_evaluates(tmp_path):
    run = tmp_path / "visual"
    common = dict(model="visual", seed=0, num_envs=2, num_workers=0, learning_starts=400, replay_ratio=0.04,
                  buffer_size=3000, eval_freq=1000, eval_episodes=2, checkpoint_freq=1000, log_freq=500, run_dir=run)
    first = td3.main(td3.Args(total_timesteps=1000, **common))
    assert first["global_step"] == 1000 and first["num_updates"] == round((1000 - 400) * 0.04)
    for name in ("latest.pt", "best.pt", "replay.npz", "log.jsonl", "curves.png"):
        assert (run / name).is_file(), name
    second = td3.main(td3.Args(total_timesteps=2000, resume=True, **common))
    assert second["global_step"] == 2000 and second["buffer_size"] == 2000
    assert second["num_updates"] == round((2000 - 400) * 0.04)
    evals = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if '"eval"' in line]
    assert [e["step"] for e in evals] == [1000, 2000]
    # the in-training evaluation scores the actor's obstacle estimate and what its camera showed
    assert all(e["obstacle_error"] > 0 and 0 <= e["obstacle_hidden"] <= 1 for e in evals)
    losses = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if '"aux_loss"' in line]
    assert losses and all(line["aux_loss"] > 0 for line in losses)

    policy = td3.load_policy(run / "best.pt")
    obs = {"image": torch.zeros(3, 1, 64, 64, dtype=torch.uint8), "state": torch.zeros(3, 23)}
    assert policy(obs).shape == (3, 6) and policy.predict_obstacle(obs).shape == (3, 3)


def test_td3_layout_constants_match_the_observation_wrapper():
    """td3.py keeps its own copy of the observation layout (it loads without ManiSkill); the copy must agree."""
    from ms_visavoid.wrappers import STATE_DIM

    assert td3.STATE_DIM == STATE_DIM
