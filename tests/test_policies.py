"""ms_visavoid.policies: the one loader (names and files) and the named policies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from baselines import td3
from baselines.run_dir import TrainState, checkpoint_payload
from ms_visavoid.checkpoint import atomic_save
from ms_visavoid.policies import NaivePolicy, RandomPolicy, load_policy
from tests.fakes import spaces

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- policies
def test_load_policy_names_checkpoints_and_errors(tmp_path):
    assert isinstance(load_policy("random"), RandomPolicy)
    naive, aligned = load_policy("naive", model="scalar"), load_policy("naive-align")
    assert isinstance(naive, NaivePolicy) and not naive.align and naive.model == "scalar"
    assert aligned.align and aligned.model == "visual"

    torch.manual_seed(0)
    agent = td3.TD3(*spaces("visual"), hidden_dim=16, feature_dim=8)
    path = tmp_path / "tiny.pt"
    atomic_save(checkpoint_payload(td3.Args(), agent, TrainState(), np.random.default_rng(0)), path)
    policy = load_policy(str(path))
    obs = {"image": torch.zeros(2, 1, 64, 64, dtype=torch.uint8), "state": torch.zeros(2, 23)}
    assert policy.model == "visual" and policy(obs).shape == (2, 6) and policy.predict_obstacle(obs).shape == (2, 3)

    with pytest.raises(ValueError, match="unknown policy 'nave'"):
        load_policy("nave")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_policy(str(tmp_path / "missing.pt"))


def test_every_shipped_policy_loads_with_the_dissertation_actor():
    """Old files (sizes stored as the model's name) and new ones load through the one loader, with the sizes of the
    dissertation's actor."""
    from ms_visavoid.networks import count_parameters

    expected = {"visual": 315_961, "scalar": 74_246}
    for path in sorted((REPO / "baselines" / "policies").glob("*.pt")):
        policy = load_policy(path)
        assert count_parameters(policy.actor) == expected[policy.model], path.name
