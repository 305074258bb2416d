"""ms_visavoid.policies: the one loader (names and files) and the named policies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from baselines import td3
from baselines.run_dir import TrainState, checkpoint_payload
from ms_visavoid.checkpoint import atomic_save
from ms_visavoid.policies import DetourPolicy, NaivePolicy, RandomPolicy, load_policy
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

    assert isinstance(load_policy("detour"), DetourPolicy) and load_policy("detour").model == "scalar"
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


def _scalar_obs(obstacle, target, agent) -> torch.Tensor:
    """Scalar observations (N, 26) with the agent's tool axis pointing down (quaternion of a half-turn about x)."""
    n = len(obstacle)
    quat = torch.tensor([[0.0, 1.0, 0.0, 0.0]]).expand(n, 4)
    rest = torch.zeros(n, 13)
    return torch.cat([torch.as_tensor(obstacle), torch.as_tensor(target), torch.as_tensor(agent), quat, rest], 1).float()


def test_detour_goes_straight_when_clear_and_beside_the_obstacle_when_blocked():
    agent, target = [0.0, -0.3, 0.6], [0.0, 0.3, 0.6]
    obs = _scalar_obs([[0.5, 0.0, 0.6],  # far from the line: straight, as naive-align
                       [0.05, 0.0, 0.6],  # 5 cm beside the line: around it, away from the obstacle and upwards
                       [0.0, 0.0, 0.6]], [target] * 3, [agent] * 3)  # on the line: over it
    action = DetourPolicy()(obs)
    naive = NaivePolicy(model="scalar", align=True)(obs)
    assert action.shape == (3, 6) and action.dtype == torch.float32 and action.abs().max() <= 1.0
    assert torch.allclose(action[0, :3], naive[0, :3])  # the same step; the rotation proportional, not bang-bang
    assert torch.allclose(DetourPolicy(band=0.0, rot_gain=1.0)(obs)[0], naive[0])
    for row in (1, 2):
        step = action[row, :3]
        assert torch.linalg.norm(step) == pytest.approx(1.0, abs=1e-5)  # one whole 1 cm step
        assert step[2] > 0.3 and step[1] > 0  # up, and still towards the target
    assert action[1, 0] < -0.1 and action[2, 0].abs() < 1e-6  # away from the obstacle's side; on the line, just up
    # a function of the state alone: the same rows in another order and batch give the same actions
    again = DetourPolicy()(obs[[2, 0, 1]])
    assert torch.equal(again, action[[2, 0, 1]])


def test_detour_action_is_continuous_across_the_trigger_where_the_switching_rule_jumps():
    agent, target = [0.0, -0.3, 0.6], [0.0, 0.3, 0.6]
    # the obstacle moved 1 mm at a time through the trigger distance (0.175 m from the agent-target line)
    offsets = torch.arange(0.15, 0.20, 0.001, dtype=torch.float64)
    obstacles = torch.stack([offsets, torch.zeros_like(offsets), torch.full_like(offsets, 0.6)], 1)
    obs = _scalar_obs(obstacles, [target] * len(offsets), [agent] * len(offsets))
    smooth = DetourPolicy()(obs)
    switching = DetourPolicy(band=0.0, rot_gain=1.0)(obs)
    assert (smooth[1:] - smooth[:-1]).abs().max() < 0.05  # 1 mm changes the action by < 0.05 of its range
    assert (switching[1:] - switching[:-1]).abs().max() > 0.3  # the learning notes' rule jumps at the trigger
    with pytest.raises(ValueError, match="band >= 0 and rot_gain > 0"):
        DetourPolicy(rot_gain=0.0)


def test_the_one_sphere_teachers_refuse_a_several_obstacle_observation():
    from ms_visavoid.expert import ExpertPolicy

    clutter = torch.zeros(2, 50)  # Gen3ReachAvoidClutter-v1's scalar observation: a 27-value label + 23
    for teacher in (DetourPolicy(), ExpertPolicy()):
        with pytest.raises(ValueError, match="26-value scalar observation.*got 50 values"):
            teacher(clutter)
