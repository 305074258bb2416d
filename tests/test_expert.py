"""The privileged whole-arm expert (ms_visavoid.policies.expert): detours where the straight line collides, rotation
where it is needed, determinism, labels from arbitrary states, and its kinematic model against SAPIEN."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import ms_visavoid  # noqa: F401
from ms_visavoid.geometry import point_segment_distance
from ms_visavoid.policies import NaivePolicy, RandomPolicy
from ms_visavoid.policies.expert import ExpertPolicy
from ms_visavoid.robot.kinematics import Gen3Model
from ms_visavoid.task.wrappers import VisAvoidObservation

# Scenes (target, obstacle centre; m, base frame) drawn from the task's own sampler (seeds 40000-40029),
# where the naive straight line hits the obstacle.
DETOUR_SCENES = {
    "forearm-side": ([0.13003, -0.51882, 0.80372], [-0.02593, -0.30200, 0.66785]),  # seed 40004
    "hold-orientation": ([0.07069, -0.55460, 0.54114], [0.07730, -0.32409, 0.46813]),  # seed 40020
    "high-target": ([0.03100, 0.05740, 0.96412], [0.01241, 0.11996, 0.76615]),  # seed 40011
    "low-front": ([0.47210, 0.14814, 0.71002], [0.25384, 0.12554, 0.56296]),  # seed 40014
}
# Seed 40022's scene: without turning the tool (expert restricted to its hold-orientation mode) the arm hits
# the obstacle; the full expert turns the tool and passes.
ROTATION_SCENE = ([0.19923, 0.28158, 0.73095], [-0.03577, 0.27993, 0.67375])


@pytest.fixture(scope="module")
def env():
    e = VisAvoidObservation(gym.make("Gen3ReachAvoid-v1", obs_mode="state_dict"), "scalar")
    yield e
    e.close()


def play(env, policy, scene, steps=250):
    target, obstacle = scene
    obs, info = env.reset(options=dict(target_pos=target, obstacle_pos=obstacle))
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if terminated.any() or truncated.any():
            break
    return {k: bool(info[k][0]) for k in ("success", "collision_obstacle", "collision_self", "collision_workspace")}


@pytest.mark.parametrize("name", sorted(DETOUR_SCENES))
def test_expert_goes_around_where_naive_collides(env, name):
    scene = DETOUR_SCENES[name]
    naive = play(env, NaivePolicy("scalar"), scene)
    assert not naive["success"] and naive["collision_obstacle"], naive
    expert = play(env, ExpertPolicy(), scene)
    assert expert["success"], expert


def test_expert_turns_the_tool_where_holding_it_collides(env):
    hold = ExpertPolicy(modes=(0,))
    assert not play(env, hold, ROTATION_SCENE)["success"]
    expert = ExpertPolicy()
    result = play(env, expert, ROTATION_SCENE)
    assert result["success"], result
    assert expert.plans[0].mode != 0  # the chosen plan rotates the agent


def test_expert_is_deterministic(env):
    obs, _ = env.reset(options=dict(target_pos=ROTATION_SCENE[0], obstacle_pos=ROTATION_SCENE[1]))
    expert = ExpertPolicy()
    a1 = expert(obs)
    a2 = expert(obs)  # same observation again (the cached plan is matched at the same point)
    a3 = ExpertPolicy()(obs)  # a fresh expert
    a4 = expert({"state": obs})  # dict observations
    assert torch.equal(a1, a2) and torch.equal(a1, a3) and torch.equal(a1, a4)


def test_expert_labels_an_arbitrary_state(env):
    obs, _ = env.reset(seed=123)
    random = RandomPolicy("scalar", seed=5)
    for _ in range(40):
        obs, _, terminated, truncated, info = env.step(random(obs))
        if terminated.any() or truncated.any():
            obs, _ = env.reset(seed=124)
    batch = torch.cat([obs, obs.clone()])
    batch[1, 6:9] += torch.tensor([0.05, -0.05, 0.05])  # a decoupled agent in the second row
    action = ExpertPolicy()(batch)
    assert action.shape == (2, 6) and action.dtype == torch.float32
    assert torch.isfinite(action).all() and action.abs().max() <= 1.0


def test_same_way_replans_keep_the_way_around_after_a_push_and_still_succeed(env):
    """A push off the plan (6 steps straight up mid-detour): with ``same_way`` the replans go on around the obstacle
    the way the first plan went (the later plans' vertices a suffix of its vertices) and reach the target."""
    target, obstacle = DETOUR_SCENES["forearm-side"]
    obs, info = env.reset(options=dict(target_pos=target, obstacle_pos=obstacle))
    expert = ExpertPolicy(same_way=True)
    first, waypoints = None, []
    for t in range(250):
        action = expert(obs)
        first = expert.plans[0].vertices.copy() if first is None else first
        waypoints.append(expert.plans[0].vertices)
        if 8 <= t < 14:
            action[0] = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        obs, _, terminated, truncated, info = env.step(action)
        if terminated.any() or truncated.any():
            break
    assert len(first) == 2  # one waypoint around the obstacle, then the target
    assert info["success"][0] and not info["collision_obstacle"][0]
    assert expert.stats["same_way_rows"] >= 1 and expert.stats["plan_rows"] > 1
    for vertices in waypoints:  # every plan went the first plan's way: a suffix of its vertices
        assert np.allclose(vertices, first[len(first) - len(vertices):])


def test_kinematic_model_matches_the_simulated_arm(env):
    """Joint 3 (not observed) is recovered from the tool pose; FK then gives the task's capsules."""
    base = env.unwrapped
    base.reset(seed=0)
    kin = Gen3Model()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.clip(base.agent.robot.get_qpos()[0].numpy() + rng.uniform(-1, 1, 7), kin.lower, kin.upper)
        base.agent.robot.set_qpos(torch.tensor(q, dtype=torch.float32)[None])
        a, b = base.arm.segments()
        tcp = base.agent.tcp_pose
        q6 = q[[0, 1, 3, 4, 5, 6]]
        full = kin.full_q(q6[None], tcp.q[0].numpy().astype(np.float64)[None])[0]
        assert abs((full[2] - q[2] + math.pi) % (2 * math.pi) - math.pi) < 1e-4
        state = kin.fk(full[None])
        ka, kb = kin.capsules(state)
        np.testing.assert_allclose(ka[0], a[0].numpy(), atol=1e-4)
        np.testing.assert_allclose(kb[0], b[0].numpy(), atol=1e-4)
        # The arm-obstacle clearance is the task's check (capsule distance minus radii).
        centre = rng.uniform([-0.4, -0.4, 0.2], [0.4, 0.4, 0.9])
        task = point_segment_distance(torch.tensor(centre, dtype=torch.float32), a[0], b[0]) - base.arm.radii
        arm, *_ = kin.clearances(state, centre[None], centre[None])
        assert abs(arm[0] - (task.min().item() - base.obstacle_radius)) < 1e-4


# ------------------------------------------------------------------------------------ several obstacles, each shape
FAR_OBSTACLES = [[-0.5, -0.6, 0.3], [-0.5, 0.6, 0.3]]
"""Two clutter obstacles behind the robot, out of every path to the scenes' targets."""


@pytest.fixture(scope="module")
def clutter_env():
    e = VisAvoidObservation(gym.make("Gen3ReachAvoidClutter-v1", obs_mode="state_dict"), "scalar")
    e.reset(seed=0)  # the obstacle sizes of this build (drawn per reconfiguration)
    yield e
    e.close()


def play_clutter(env, policy, scene, shapes, steps=250):
    target, obstacle = scene
    obs, info = env.reset(options=dict(target_pos=target, obstacle_pos=[obstacle, *FAR_OBSTACLES], obstacle_shapes=shapes))
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if terminated.any() or truncated.any():
            break
    return {k: bool(info[k][0]) for k in ("success", "collision_obstacle", "collision_self", "collision_workspace")}


@pytest.mark.parametrize("shape", ["box", "capsule"])
def test_expert_goes_around_a_box_or_capsule_where_naive_collides(clutter_env, shape):
    scene, shapes = DETOUR_SCENES["low-front"], [shape, "sphere", "sphere"]
    naive = play_clutter(clutter_env, NaivePolicy("scalar"), scene, shapes)
    assert not naive["success"] and naive["collision_obstacle"], naive
    expert = ExpertPolicy()
    result = play_clutter(clutter_env, expert, scene, shapes)
    assert result["success"], result
    assert expert.plans[0].key.shape == (27 + 3,)  # the plan is keyed on every obstacle and the target


def test_kinematic_model_checks_every_obstacle_with_the_exact_shape_distance():
    """Gen3Model.clearances on several obstacles of each shape: the least of collision.py's exact distances (spheres
    alone take the point-segment path, to the same numbers)."""
    from ms_visavoid.geometry import point_obstacle_distance, segment_obstacle_distance
    from ms_visavoid.spec import Obstacles

    kin = Gen3Model()
    rng = np.random.default_rng(1)
    state = kin.fk(rng.uniform(kin.lower / 2, kin.upper / 2, (4, 7)))
    a, b = kin.capsules(state)
    agent = rng.uniform(-0.5, 0.5, (4, 3))
    centre = rng.uniform([-0.4, -0.4, 0.2], [0.4, 0.4, 0.9], (4, 3, 3))
    mixed = Obstacles(centre, np.tile([0, 1, 2], (4, 1)),
                      np.tile([[0.06, 0.06, 0.06], [0.05, 0.08, 0.1], [0.07, 0.07, 0.15]], (4, 1, 1)))
    spheres = Obstacles(centre, np.zeros((4, 3), dtype=np.int64), np.full((4, 3, 3), 0.075))
    for obstacles in (mixed, spheres):
        arm, agent_gap, *_ = kin.clearances(state, agent, obstacles)
        for i in range(4):
            one = [Obstacles(*(x[i, k] for x in obstacles)) for k in range(3)]
            exact = min((segment_obstacle_distance(a[i], b[i], *o) - kin.radii).min() for o in one)
            assert arm[i] == pytest.approx(exact, abs=1e-9)
            assert agent_gap[i] == pytest.approx(min(point_obstacle_distance(agent[i], *o) for o in one), abs=1e-9)
