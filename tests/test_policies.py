"""ms_visavoid.policies: the one loader (names and files) and the named policies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ms_visavoid.baselines import td3
from ms_visavoid.baselines.run_dir import TrainState, checkpoint_payload
from ms_visavoid.policies import DetourPolicy, NaivePolicy, RandomPolicy, load_policy
from ms_visavoid.policies.checkpoint import atomic_save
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
    teacher = load_policy("detour:clearance=0.35,lift=0.5,height_weight=0", env_id="Gen3ReachAvoidClutter-v1")
    assert (teacher.clearance, teacher.lift, teacher.height_weight, teacher.trigger) == (0.35, 0.5, 0.0, 0.175)
    assert teacher.layout.num_obstacles == 3
    with pytest.raises(ValueError, match="'clearence=0.3' is not NAME=VALUE with NAME one of trigger, clearance"):
        load_policy("detour:clearence=0.3")
    with pytest.raises(ValueError, match="the value of lift must be a finite number, got 'high'"):
        load_policy("detour:lift=high")
    with pytest.raises(ValueError, match="the value of clearance must be a finite number, got 'nan'"):
        load_policy("detour:clearance=nan")
    with pytest.raises(ValueError, match="at least one NAME=VALUE"):
        load_policy("detour:")
    with pytest.raises(ValueError, match="unknown policy 'nave'"):
        load_policy("nave")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_policy(str(tmp_path / "missing.pt"))


def test_every_shipped_policy_loads_with_the_dissertation_actor():
    """Old files (sizes stored as the model's name) and new ones load through the one loader, with the sizes of the
    dissertation's actor (a two-camera variant's, or a depth camera's: one more input channel of its first
    convolution, 256 weights; the clutter variant's: an auxiliary head of 27 outputs instead of 3, 24 x 129 more)."""
    from ms_visavoid.policies.networks import count_parameters

    expected = {("visual", 1, 3): 315_961, ("visual", 2, 3): 316_217, ("visual", 1, 27): 319_057,
                ("visual", 2, 27): 319_313, ("scalar", None, 3): 74_246}
    for path in sorted((REPO / "baselines" / "policies").glob("*.pt")):
        policy = load_policy(path)
        channels = policy.actor.image_shape[0] + policy.actor.depth_channels if policy.model == "visual" else None
        key = policy.model, channels, policy.actor.obstacle_dim
        assert count_parameters(policy.actor) == expected[key], path.name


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
    with pytest.raises(ValueError, match="band >= 0, rot_gain > 0"):
        DetourPolicy(rot_gain=0.0)


def test_detour_with_height_weight_0_goes_the_same_way_around_whatever_the_obstacles_height():
    agent, target = [0.0, -0.3, 0.6], [0.0, 0.3, 0.6]
    # obstacles 1 cm to +x of the line, from 4 cm below it to 4 cm above: the rule's way around flips from over to
    # under with the height offset; height_weight=0 goes the same way (its detour point moves with the centre only)
    heights = torch.tensor([-0.04, -0.01, 0.01, 0.04], dtype=torch.float64)
    obstacles = torch.stack([torch.full_like(heights, 0.01), torch.zeros_like(heights), 0.6 + heights], 1)
    obs = _scalar_obs(obstacles, [target] * 4, [agent] * 4)
    level, default = DetourPolicy(height_weight=0.0, lift=0.5), DetourPolicy()

    def heading(rule):  # the step's direction (towards the detour point: d < trigger - band here)
        step = rule(obs)[:, :3]
        return step / step.norm(dim=1, keepdim=True)

    assert (heading(level)[:, 0] < -0.1).all() and (heading(level)[:, 2] > 0.1).all()  # to -x and over, every height
    assert (heading(default)[:, 2] < -0.1).any() and (heading(default)[:, 2] > 0.1).any()  # under some, over others
    with pytest.raises(ValueError, match="height_weight <= 1"):
        DetourPolicy(height_weight=1.5)


def test_the_teachers_read_each_registered_width_and_refuse_others_saying_what_fits():
    from ms_visavoid.policies.expert import ExpertPolicy

    for teacher in (DetourPolicy(), ExpertPolicy()):
        with pytest.raises(ValueError, match="30 values fits no registered task .*26 values: Gen3ReachAvoid-v1.*50 "
                                             "values: Gen3ReachAvoidClutter-v1.*env_id"):
            teacher(torch.zeros(2, 30))
    for teacher in (DetourPolicy(layout="Gen3ReachAvoid-v1"), load_policy("expert", env_id="Gen3ReachAvoid-v1")):
        with pytest.raises(ValueError, match="made for scalar observations of 26 values.*got 50 values"):
            teacher(torch.zeros(2, 50))
    assert load_policy("detour", env_id="Gen3ReachAvoidClutter-v1").layout.num_obstacles == 3


def test_the_teachers_act_on_the_26_value_observation_as_before():
    """Bit for bit the actions of the one-sphere teachers (commit 4014bc3) on recorded DAgger states: the detour rule
    is the teacher of running experiments."""
    from ms_visavoid.policies.expert import ExpertPolicy

    data = np.load(REPO / "tests" / "data" / "teachers_26.npz")
    obs = torch.as_tensor(data["obs"])
    assert np.array_equal(DetourPolicy()(obs).numpy(), data["detour"])
    assert np.array_equal(DetourPolicy(band=0.0, rot_gain=1.0)(obs).numpy(), data["detour_switching"])
    assert np.array_equal(ExpertPolicy()(obs[: len(data["expert"])]).numpy(), data["expert"])


CLUTTER_SHAPES = ("sphere", "box", "capsule")


def _clutter_obs(obstacles, target, agent) -> torch.Tensor:
    """One Gen3ReachAvoidClutter-v1 scalar observation (1, 50): obstacles as (centre, shape, half extents), the agent's
    tool axis pointing down."""
    label = [[*c, *h, *(float(shape == s) for s in CLUTTER_SHAPES)] for c, shape, h in obstacles]
    rest = [*target, *agent, 0.0, 1.0, 0.0, 0.0] + [0.0] * 13
    return torch.tensor([sum(label, []) + rest])


FAR = [([0.8, 0.8, 0.2], "sphere", [0.05] * 3), ([-0.8, 0.8, 0.2], "box", [0.05] * 3)]
"""Two obstacles far from every scene below."""


def test_detour_in_clutter_acts_as_the_one_sphere_rule_where_the_others_are_far():
    agent, target = [0.0, -0.3, 0.6], [0.0, 0.3, 0.6]
    for centre in ([0.05, 0.0, 0.6], [0.0, 0.0, 0.6], [0.19, 0.0, 0.6], [0.4, 0.0, 0.6]):
        one = DetourPolicy()(_scalar_obs([centre], [target], [agent]))
        clutter = DetourPolicy()(_clutter_obs([(centre, "sphere", [0.075] * 3), *FAR], target, agent))
        assert torch.allclose(one, clutter, atol=1e-5), centre


def test_detour_grows_with_the_obstacle_and_keeps_its_point_clear_of_the_others():
    agent, target = [0.0, -0.3, 0.6], [0.0, 0.3, 0.6]
    naive = NaivePolicy(model="scalar", align=True)(_scalar_obs([[0.0, 0.0, 0.0]], [target], [agent]))
    beside = [0.23, 0.0, 0.6]  # 23 cm from the line: the dissertation's sphere is clear of the trigger's band
    sphere = DetourPolicy()(_clutter_obs([(beside, "sphere", [0.075] * 3), *FAR], target, agent))
    box = DetourPolicy()(_clutter_obs([(beside, "box", [0.1] * 3), *FAR], target, agent))
    assert torch.allclose(sphere[:, :3], naive[:, :3], atol=1e-6)  # straight on
    assert box[0, 0] < -0.005 and box[0, 2] > 0.05  # a 10 cm box there (13 cm of clearance) bends the path away, up

    # A sphere on the line, a box where its detour point (25 cm straight up) would be: the detour turns aside.
    blocked = [([0.0, 0.0, 0.6], "sphere", [0.075] * 3), ([0.0, 0.0, 0.87], "box", [0.08] * 3), FAR[0]]
    alone = DetourPolicy()(_clutter_obs([blocked[0], *FAR], target, agent))
    action = DetourPolicy()(_clutter_obs(blocked, target, agent))
    assert alone[0, 0].abs() < 1e-6 and alone[0, 2] > 0.3  # over the sphere
    assert action[0, 0].abs() > 0.3 and action[0, 1] > 0 and action[0, 2] < alone[0, 2]  # around it, not over


def test_a_policy_spec_is_parsed_once_and_knows_its_observation_and_task():
    from ms_visavoid.policies import PolicySpec

    teacher = PolicySpec.parse("detour:clearance=0.35,lift=0.5,height_weight=0")
    assert teacher.kind == "detour" and teacher.privileged and teacher.model() == "scalar"
    assert dict(teacher.settings) == {"clearance": 0.35, "lift": 0.5, "height_weight": 0.0}
    assert PolicySpec.parse("naive").model("scalar") == "scalar" and not PolicySpec.parse("random").privileged
    per_seed = PolicySpec.parse("baselines/policies/dagger_visual_s{seed}.pt")
    assert per_seed.trained and per_seed.per_seed and per_seed.model() is None
    assert per_seed.for_seed(2).path == "baselines/policies/dagger_visual_s2.pt"
    with pytest.raises(ValueError, match="0 < trigger < clearance"):
        PolicySpec.parse("detour:trigger=0.4")  # the rule's own check, at parse time


def test_the_modular_baseline_holds_its_estimate_until_a_centre_moves_past_hold():
    """With ``hold`` the expert plans on a row's held estimate until an estimated centre moves more than ``hold`` m
    or the row's target changes (a new episode); without it, on every step's own estimate."""
    from ms_visavoid.policies import PolicySpec
    from ms_visavoid.policies.trained import ModularPolicy

    class Head:  # a visual perception whose estimate the test sets
        model, env_id, estimate = "visual", "Gen3ReachAvoid-v1", None

        def predict_obstacle(self, obs):
            return self.estimate.clone()

    class Planner:  # an expert that records the label it is given
        layout = None

        def __init__(self):
            self.seen = []

        def __call__(self, obs):
            self.seen.append(obs[:, :3].clone())
            return torch.zeros(len(obs), 6)

    state = torch.zeros(2, 23)
    state[:, :3] = torch.tensor([[0.4, 0.0, 0.3], [0.4, 0.1, 0.3]])
    head, planner = Head(), Planner()
    held = ModularPolicy(head, planner, hold=0.02)
    first = torch.tensor([[0.5, 0.0, 0.2], [0.5, 0.1, 0.2]])
    for estimate in (first, first + torch.tensor([0.01, 0.0, 0.0]), first + torch.tensor([[0.03, 0, 0], [0.01, 0, 0]])):
        head.estimate = estimate
        held({"image": None, "state": state})
    torch.testing.assert_close(planner.seen[1], first)  # 1 cm: both rows keep the first estimate
    torch.testing.assert_close(planner.seen[2], torch.stack([first[0] + torch.tensor([0.03, 0, 0]), first[1]]))
    state[1, :3] += 0.05  # a new episode in row 1: its new estimate is taken, however close
    head.estimate = planner.seen[2] + 0.005
    held({"image": None, "state": state})
    torch.testing.assert_close(planner.seen[3], torch.stack([planner.seen[2][0], planner.seen[2][1] + 0.005]))
    fresh = ModularPolicy(head, Planner())
    fresh({"image": None, "state": state})
    assert fresh.hold == 0 and torch.equal(fresh.expert.seen[-1], head.estimate)
    spec = PolicySpec.parse("expert:baselines/policies/dagger_visual_s{seed}.pt,hold=0.02")
    assert spec.kind == "modular" and dict(spec.settings) == {"hold": 0.02}
    assert spec.for_seed(1).path == "baselines/policies/dagger_visual_s1.pt" and spec.for_seed(1).settings == spec.settings
    assert PolicySpec.parse("expert:baselines/policies/dagger_visual_s1.pt").settings == ()
    with pytest.raises(ValueError, match="hold must be >= 0"):
        PolicySpec.parse("expert:x.pt,hold=-0.1")
    with pytest.raises(ValueError, match="NAME one of hold"):
        PolicySpec.parse("expert:x.pt,radius=0.1")


def test_a_student_on_another_task_says_so_or_is_refused_when_it_cannot_see_it():
    clutter = load_policy(REPO / "baselines/policies/dagger_clutter_s0.pt")
    assert clutter.env_id == "Gen3ReachAvoidClutter-v1" and clutter.check_task("Gen3ReachAvoidClutter-v1") is None
    assert "trained on Gen3ReachAvoidClutter-v1; playing it on Gen3ReachAvoid-v1 measures transfer" in \
        clutter.check_task("Gen3ReachAvoid-v1")
    with pytest.raises(ValueError, match="sees 2 camera view"):
        load_policy(REPO / "baselines/policies/dagger_twocam_s0.pt").check_task("Gen3ReachAvoid-v1")
    scalar = load_policy(REPO / "baselines/policies/dagger_scalar_s0.pt")
    with pytest.raises(ValueError, match="reads 26 scalar values, but Gen3ReachAvoidClutter-v1 gives 50"):
        scalar.check_task("Gen3ReachAvoidClutter-v1")
    import gymnasium as gym

    from ms_visavoid.policies.networks import Actor, net_kwargs
    from ms_visavoid.policies.trained import TrainedPolicy
    from ms_visavoid.spec import task_config

    kwargs = net_kwargs(task_config("Gen3ReachAvoid-v1").observation_space("visual"), gym.spaces.Box(-1.0, 1.0, (6,)))
    small = TrainedPolicy(Actor(**{**kwargs, "image_shape": [1, 32, 32]}), name="a 32x32 actor")
    with pytest.raises(ValueError, match=r"sees \(32, 32\) images, but Gen3ReachAvoid-v1's cameras give \(64, 64\)"):
        small.check_task("Gen3ReachAvoid-v1")
    with pytest.raises(ValueError, match="trained on images with one grey level for every obstacle, but "
                                         "Gen3ReachAvoidClutterInstanceDepth-v1 has instance_segmentation=True"):
        load_policy(REPO / "baselines/policies/dagger_clutter_field_depth_s0.pt").check_task(
            "Gen3ReachAvoidClutterInstanceDepth-v1")
