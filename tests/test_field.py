"""The navigation-field rule (ms_visavoid.policies.FieldPolicy): straight where the way is clear, over an obstacle on the
line, a function of the observation (one field per scene, rows independent), around a clutter scene where the straight
line collides, and its settings checked where it is named."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import ms_visavoid  # noqa: F401
from ms_visavoid.baselines import dagger
from ms_visavoid.policies import FieldPolicy, NaivePolicy, PolicySpec, load_policy
from ms_visavoid.task.wrappers import VisAvoidObservation
from tests.test_expert import DETOUR_SCENES, play_clutter
from tests.test_policies import FAR, _clutter_obs

AGENT, TARGET = [0.0, -0.3, 0.6], [0.0, 0.3, 0.6]


def test_field_goes_straight_where_clear_and_over_an_obstacle_on_the_line():
    clear = [([0.6, 0.0, 0.3], "sphere", [0.05] * 3), *FAR]
    straight = NaivePolicy(model="scalar", align=True)(_clutter_obs(clear, TARGET, AGENT))
    level = FieldPolicy(up=0.0)(_clutter_obs(clear, TARGET, AGENT))
    assert torch.allclose(level[:, :3], straight[:, :3], atol=0.05)  # 1 cm towards the target, to grid accuracy
    arc = FieldPolicy()(_clutter_obs(clear, TARGET, AGENT))
    assert arc[0, 1] > 0.8 and 0.1 < arc[0, 2] < 0.6  # the default's preference for height: on, in an arc upwards
    blocked = [([0.0, 0.0, 0.6], "box", [0.08] * 3), *FAR]
    over = FieldPolicy()(_clutter_obs(blocked, TARGET, AGENT))
    assert over[0, 2] > 0.5 and over[0, 1] > 0  # up and on: over the box, towards the target
    assert FieldPolicy(up=0.0)(_clutter_obs(blocked, TARGET, AGENT))[0, 2] < over[0, 2]  # the preference for over


def test_field_is_a_function_of_the_observation_with_one_field_per_scene():
    scenes = [[([0.0, 0.0, 0.6], "sphere", [0.07] * 3), *FAR], [([0.05, 0.02, 0.55], "capsule", [0.06, 0.06, 0.1]), *FAR]]
    obs = torch.cat([_clutter_obs(s, TARGET, AGENT) for s in scenes])
    policy = FieldPolicy()
    first, again = policy(obs), policy(obs)
    assert torch.equal(first, again) and policy.stats["builds"] == 2  # cached: one field per row's scene
    assert torch.equal(FieldPolicy()(obs.flip(0)), first.flip(0))  # rows do not share a field
    assert first.dtype == torch.float32 and first.shape == (2, 6) and first.abs().max() <= 1.0
    moved = obs.clone()
    moved[:, 30:33] += torch.tensor([0.0, 0.05, 0.0], dtype=obs.dtype)  # the agent 5 cm on: the same field
    policy(moved)
    assert policy.stats["builds"] == 2


@pytest.fixture(scope="module")
def clutter_env():
    e = VisAvoidObservation(gym.make("Gen3ReachAvoidClutter-v1", obs_mode="state_dict"), "scalar")
    e.reset(seed=0)
    yield e
    e.close()


def test_field_goes_around_a_clutter_scene_where_naive_collides(clutter_env):
    scene, shapes = DETOUR_SCENES["low-front"], ["box", "sphere", "sphere"]
    naive = play_clutter(clutter_env, NaivePolicy("scalar"), scene, shapes)
    assert not naive["success"] and naive["collision_obstacle"], naive
    policy = load_policy("field", env_id="Gen3ReachAvoidClutter-v1")
    assert play_clutter(clutter_env, policy, scene, shapes)["success"]
    assert policy.stats["builds"] == 1 and policy.stats["labels"] > 20  # one field for the whole episode


def test_field_settings_are_checked_where_it_is_named():
    spec = PolicySpec.parse("field:up=2,lookahead=0.25")
    assert spec.kind == "field" and spec.privileged and dict(spec.settings) == {"up": 2.0, "lookahead": 0.25}
    assert isinstance(spec.load(env_id="Gen3ReachAvoidClutter-v1"), FieldPolicy)
    teacher = dagger.make_teacher(dagger.Args(teacher="field:up=2", env_id="Gen3ReachAvoidClutter-v1"))
    assert isinstance(teacher, FieldPolicy) and teacher.up == 2.0 and teacher.layout.num_obstacles == 3  # DAgger's
    with pytest.raises(ValueError, match="0 <= block < safe"):
        PolicySpec.parse("field:block=0.3")
    with pytest.raises(ValueError, match="'clearance=0.3' is not NAME=VALUE with NAME one of resolution"):
        PolicySpec.parse("field:clearance=0.3")
    with pytest.raises(ValueError, match="30 values fits no registered task"):
        FieldPolicy()(torch.zeros(2, 30))
    one_sphere = torch.tensor([[0.0, 0.0, 0.6, *TARGET, *AGENT, 0.0, 1.0, 0.0, 0.0, *[0.0] * 13]])  # 26 values
    assert np.isfinite(FieldPolicy(layout="Gen3ReachAvoid-v1")(one_sphere).numpy()).all()
