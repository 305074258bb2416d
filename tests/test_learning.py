"""A policy that learns: TD3's scalar model on the easy variant (no obstacle). Slow: run with `pytest -m slow`.

Budget: 60,000 environment steps (4 environments in 2 workers, replay ratio 0.25), about 10-15
minutes on this project's 2-core CPU machines. The run directory is kept under pytest's tmp_path.
"""

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_td3():
    spec = importlib.util.spec_from_file_location("td3", ROOT / "baselines" / "td3.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["td3"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_scalar_td3_learns_to_reach_without_obstacle(tmp_path):
    td3 = load_td3()
    args = td3.Args(
        model="scalar", seed=0, total_timesteps=60_000, num_envs=4, num_workers=2, num_obstacles=0,
        learning_starts=5_000, replay_ratio=0.25, actor_lr=3e-4, critic_lr=3e-4,
        eval_freq=20_000, eval_episodes=40, checkpoint_freq=60_000, log_freq=5_000, run_dir=tmp_path / "run",
    )
    summary = td3.main(args)
    final = summary["eval_history"][-1]
    assert final["success_rate"] >= 0.9, summary["eval_history"]
