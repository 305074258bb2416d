"""A policy that learns: TD3's scalar model on the easy variant (no obstacle). Slow: run with `pytest -m slow`.

Budget: 120,000 environment steps (8 environments in 2 workers, replay ratio 0.5, Adam 1e-3, batch 256,
gamma 0.98: faster-learning settings than the dissertation's), about 9.5 minutes on this project's 2-core CPU
machines. Success is the deterministic policy's rate over 40 evaluation episodes, evaluated every 20,000 steps;
the test asks that it reaches 90% within the budget. Measured here: 7.5%, 57.5%, 55%, 90% at 20k-80k steps.
"""

import pytest

from ms_visavoid.baselines import td3


@pytest.mark.slow
def test_scalar_td3_learns_to_reach_without_obstacle(tmp_path):
    args = td3.Args(
        model="scalar", seed=0, total_timesteps=120_000, num_envs=8, num_workers=2, num_obstacles=0,
        learning_starts=5_000, replay_ratio=0.5, actor_lr=1e-3, critic_lr=1e-3, batch_size=256, gamma=0.98,
        eval_freq=20_000, eval_episodes=40, checkpoint_freq=120_000, log_freq=10_000, run_dir=tmp_path / "run",
    )
    summary = td3.main(args)
    rates = [e["success_rate"] for e in summary["eval_history"]]
    assert max(rates) >= 0.9, rates
