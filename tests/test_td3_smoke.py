"""The visual TD3 on the real task: a short run writes its files, resumes, and its checkpoint evaluates."""

import json

import pytest
import torch

from ms_visavoid.baselines import td3
from ms_visavoid.policies import load_policy


@pytest.mark.slow  # about 12 s; a variant's run trains, checkpoints and names its task in the default run (below), and
# tests/test_td3.py resumes a killed loop
def test_visual_smoke_run_checkpoints_resumes_and_evaluates(tmp_path):
    run = tmp_path / "visual"
    common = dict(model="visual", seed=0, num_envs=2, num_workers=0, learning_starts=100, replay_ratio=0.04, batch_size=32,
                  buffer_size=3000, eval_freq=200, eval_episodes=1, checkpoint_freq=200, log_freq=100, run_dir=run)
    first = td3.main(td3.Args(total_timesteps=200, **common))
    assert first["global_step"] == 200 and first["num_updates"] == round((200 - 100) * 0.04)
    for name in ("latest.pt", "best.pt", "replay.npz", "log.jsonl"):
        assert (run / name).is_file(), name
    second = td3.main(td3.Args(total_timesteps=400, resume=True, **common))
    assert second["global_step"] == 400 and second["buffer_size"] == 400
    assert second["num_updates"] == round((400 - 100) * 0.04)
    evals = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if '"eval"' in line]
    assert [e["step"] for e in evals] == [200, 400]
    # the in-training evaluation scores the actor's obstacle estimate and what its camera showed
    assert all(e["obstacle_error"] > 0 and 0 <= e["obstacle_hidden"] <= 1 for e in evals)
    losses = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if '"aux_loss"' in line]
    assert losses and all(line["aux_loss"] > 0 for line in losses)

    policy = load_policy(run / "best.pt")
    obs = {"image": torch.zeros(3, 1, 64, 64, dtype=torch.uint8), "state": torch.zeros(3, 23)}
    assert policy(obs).shape == (3, 6) and policy.predict_obstacle(obs).shape == (3, 3)


def test_a_variant_trains_on_its_own_label_and_its_checkpoint_names_the_task(tmp_path):
    """--env-id Gen3ReachAvoidClutter-v1: the visual actor's auxiliary head and the privileged critics work on the
    27-value label of three obstacles; the checkpoint plays on that task and says so."""
    from ms_visavoid.spec import CLUTTER_TASK_ID

    run = tmp_path / "clutter"
    summary = td3.main(td3.Args(model="visual", env_id=CLUTTER_TASK_ID, critic_input="privileged", seed=0, num_envs=2,
                                num_workers=0, learning_starts=40, replay_ratio=0.25, batch_size=16, buffer_size=500,
                                total_timesteps=80, eval_freq=80, eval_episodes=1, checkpoint_freq=80, log_freq=40,
                                run_dir=run))
    assert summary["global_step"] == 80 and summary["num_updates"] == 10
    policy = load_policy(run / "latest.pt")
    assert policy.env_id == CLUTTER_TASK_ID and policy.check_task(CLUTTER_TASK_ID) is None
    obs = {"image": torch.zeros(2, 1, 64, 64, dtype=torch.uint8), "state": torch.zeros(2, 23)}
    assert policy.predict_obstacle(obs).shape == (2, 27)
    evals = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if '"eval"' in line]
    assert len(evals[-1]["obstacle_error_each"]) == 3 and len(evals[-1]["obstacle_hidden_each"]) == 3
