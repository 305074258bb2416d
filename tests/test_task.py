"""Gen3ReachAvoid-v1: the contract a user relies on."""

import gymnasium as gym
import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from mani_skill.render.shaders import PREBUILT_SHADER_CONFIGS
from mani_skill.utils.structs import Pose

import ms_visavoid  # noqa: F401
from ms_visavoid.policies import NaivePolicy
from ms_visavoid.robot.agent import dls_ik
from ms_visavoid.robot.constants import KINEMATICS_URDF_PATH, START_QPOS, START_TCP, TCP_LINK
from ms_visavoid.spec import GREY, TASK_ID
from ms_visavoid.task import scene
from ms_visavoid.task.wrappers import VisAvoidObservation

# A scene where the straight path is clear, and one with the obstacle on it.
CLEAR = dict(target_pos=[0.35, -0.35, 0.6], obstacle_pos=[-0.35, 0.35, 0.7])
BLOCKED = dict(target_pos=[0.45, 0.0, 0.5], obstacle_pos=[0.22, -0.008, 0.488])


def make(obs_mode="state_dict", **kwargs):
    return gym.make(TASK_ID, obs_mode=obs_mode, **kwargs)


def rollout(env, options, policy, steps=250):
    """Run ``policy`` on the scene ``options``; returns the per-step (reward, info) list."""
    wrapped = VisAvoidObservation(env, "scalar")
    obs, _ = wrapped.reset(seed=0, options=options)
    history = []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = wrapped.step(policy(obs))
        history.append((float(reward[0]), info, bool(terminated[0]), bool(truncated[0])))
        if terminated.any() or truncated.any():
            break
    return history


@pytest.fixture(scope="module")
def state_env():
    env = make("state_dict")
    yield env
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "state_dict", "segmentation", pytest.param("rgb", marks=pytest.mark.slow),
                                      pytest.param("rgb+segmentation", marks=pytest.mark.slow)])
def test_obs_modes_shapes_and_dtypes(obs_mode):
    env = make(obs_mode)
    obs, info = env.reset(seed=0)
    if obs_mode == "state":
        assert obs.shape == (1, env.unwrapped.single_observation_space.shape[0]) and obs.dtype == torch.float32
    else:
        assert obs["extra"]["tcp_pose"].shape == (1, 7)
        assert obs["extra"]["agent_pose"].shape == (1, 7)
        assert obs["extra"]["target_pos"].shape == (1, 3)
        assert ("obstacle_pos" in obs["extra"]) == (obs_mode == "state_dict")
        assert obs["agent"]["qpos"].shape == (1, 7)
    if "segmentation" in obs_mode:
        assert obs["sensor_data"]["policy_camera"]["segmentation"].shape == (1, 64, 64, 1)
    if "rgb" in obs_mode:
        rgb = obs["sensor_data"]["policy_camera"]["rgb"]
        assert rgb.shape == (1, 64, 64, 3) and rgb.dtype == torch.uint8
    assert env.action_space.shape == (6,)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward.shape == (1,) and reward.dtype == torch.float32
    assert terminated.dtype == torch.bool and truncated.dtype == torch.bool
    env.close()


def test_gym_make_with_module_prefix_needs_no_import():
    import subprocess
    import sys

    code = ("import gymnasium as gym; e = gym.make('ms_visavoid:Gen3ReachAvoid-v1', obs_mode='state'); "
            "e.reset(seed=0); print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip().endswith("ok"), out.stderr[-2000:]


@pytest.fixture(scope="module")
def segmentation_env():
    env = make("segmentation")
    yield env
    env.close()


def test_visual_wrapper_layout(segmentation_env):
    env = VisAvoidObservation(segmentation_env, "visual")
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (1, 1, 64, 64) and obs["image"].dtype == torch.uint8
    assert obs["state"].shape == (1, 23) and obs["state"].dtype == torch.float32
    assert set(torch.unique(obs["image"]).tolist()) <= set(GREY.values())
    s = obs["state"][0]
    np.testing.assert_allclose(s[0:3], info["target_pos"][0], atol=1e-6)
    np.testing.assert_allclose(s[3:6], START_TCP, atol=2e-3)  # the agent starts at the tool point
    np.testing.assert_allclose(s[10:16], np.delete(START_QPOS, 2) / np.pi, atol=2e-3)
    np.testing.assert_allclose(s[16:19], info["tcp_pos"][0], atol=1e-6)
    assert s[6] >= 0 and s[19] >= 0  # canonical quaternions
    assert env.single_observation_space["image"].shape == (1, 64, 64)


def test_scalar_wrapper_puts_obstacle_first():
    env = VisAvoidObservation(make("state_dict"), "scalar")
    obs, info = env.reset(seed=3)
    assert obs.shape == (1, 26) and obs.dtype == torch.float32
    np.testing.assert_allclose(obs[0, :3], info["obstacle_pos"][0], atol=1e-6)
    with pytest.raises(ValueError, match="obs_mode='segmentation'"):
        VisAvoidObservation(make("state_dict"), "visual")
    env.close()


def test_the_camera_fetches_only_what_the_observation_holds():
    """Segmentation modes cut ManiSkill's combined texture to the segmentation (the same image as its own transform
    gives), and the camera's matrices leave the observation once VisAvoidObservation, which reads none, wraps it."""
    env = make("segmentation")
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"agent", "extra", "sensor_param", "sensor_data"}
    picture = env.unwrapped.scene.sensors["policy_camera"].camera.get_picture("PositionSegmentation")[0]
    full = PREBUILT_SHADER_CONFIGS["minimal"].texture_transforms["PositionSegmentation"](picture)
    assert set(full) > set(obs["sensor_data"]["policy_camera"]) == {"segmentation"}
    torch.testing.assert_close(obs["sensor_data"]["policy_camera"]["segmentation"], full["segmentation"])
    VisAvoidObservation(env, "visual")
    assert set(env.unwrapped.get_obs(unflattened=True)) == {"agent", "extra", "sensor_data"}
    env.close()
    depth = make("rgb+depth+segmentation", sensor_configs=dict(width=16, height=16))
    assert set(depth.reset(seed=0)[0]["sensor_data"]["policy_camera"]) == {"rgb", "depth", "segmentation"}
    depth.close()


def test_obstacle_visible_and_target_hidden_in_policy_camera(segmentation_env):
    env = segmentation_env
    base = env.unwrapped
    # Target in open view, far from the arm; the obstacle elsewhere in view.
    obs, _ = env.reset(seed=0, options=CLEAR)
    seg = obs["sensor_data"]["policy_camera"]["segmentation"]
    ids = {obj.name: i for i, obj in base.segmentation_id_map.items()}
    assert (seg == ids["obstacle_0"]).sum() > 10
    assert (seg == ids["target"]).sum() == 0
    image = VisAvoidObservation(env, "visual").observation(obs)["image"]
    assert (image == GREY["obstacle"]).sum() > 10 and (image == GREY["arm"]).sum() > 10


def test_seeded_reset_and_rollout_are_deterministic(state_env):
    def run(seed):
        obs, info = state_env.reset(seed=seed)
        out = [info["target_pos"].clone(), info["obstacle_pos"].clone()]
        gen = torch.Generator().manual_seed(1)
        for _ in range(20):
            obs, reward, *_ = state_env.step(torch.rand(1, 6, generator=gen) * 2 - 1)
            out += [obs["extra"]["tcp_pose"].clone(), reward.clone()]
        return out

    a, b, c = run(5), run(5), run(6)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not torch.equal(a[0], c[0])


def test_reward_is_the_sum_of_its_terms(state_env):
    state_env.reset(seed=2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(30):
        _, reward, terminated, truncated, info = state_env.step(torch.rand(1, 6, generator=gen) * 2 - 1)
        terms = info["reward_target"] + info["reward_obstacle"] + info["reward_decoupling"] + info["reward_outcome"]
        torch.testing.assert_close(reward, terms)
        expected = -10 * torch.where(info["d_target"] <= 0.5, info["d_target"] ** 2 / 2, 0.5 * (info["d_target"] - 0.25))
        torch.testing.assert_close(info["reward_target"], expected)
        torch.testing.assert_close(info["reward_obstacle"], -(0.2 / (info["d_obstacle"] + 0.2)) ** 8)
        if terminated.any():
            break


def test_reaching_the_target_ends_with_success_and_plus_20(state_env):
    history = rollout(state_env, CLEAR, NaivePolicy("scalar"))
    reward, info, terminated, _ = history[-1]
    assert terminated and bool(info["success"][0]) and not bool(info["fail"][0])
    assert reward == 20.0 and float(info["reward_outcome"][0]) == 20.0
    assert float(info["d_target"][0]) <= 0.10
    assert all(r < 0 for r, *_ in history[:-1])


def test_driving_into_the_obstacle_ends_with_fail_and_minus_15(state_env):
    history = rollout(state_env, BLOCKED, NaivePolicy("scalar"))
    reward, info, terminated, _ = history[-1]
    assert terminated and bool(info["fail"][0]) and bool(info["collision_obstacle"][0])
    assert not bool(info["success"][0])
    shaping = float(info["reward_target"][0] + info["reward_obstacle"][0] + info["reward_decoupling"][0])
    assert reward == pytest.approx(shaping - 15.0, abs=1e-5)
    assert len(history) < 40


def test_time_limit_truncates_at_250():
    env = make("state")
    env.reset(seed=0)
    for step in range(250):
        _, _, terminated, truncated, _ = env.step(torch.zeros(1, 6))
        assert not terminated.any()
        assert bool(truncated[0]) == (step == 249)
    env.close()


def test_unreachable_agent_decouples_and_is_capped(state_env):
    state_env.reset(seed=0, options=CLEAR)
    up = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    for _ in range(120):
        _, _, terminated, _, info = state_env.step(up)
        if terminated.any():
            break
    assert not bool(info["ik_success"][0])
    d = float(info["d_decoupling"][0])
    assert 0.25 < d <= 0.3 + 1e-5  # decoupled, capped at max_decoupling
    assert float(info["reward_decoupling"][0]) == pytest.approx(-d, abs=1e-5)
    assert float(info["agent_pos"][0, 2]) <= 2.0


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_action_raises_and_changes_nothing(state_env, bad):
    state_env.reset(seed=0)
    before = state_env.unwrapped.agent_pose.raw_pose.clone()
    action = torch.zeros(1, 6)
    action[0, 2] = bad
    with pytest.raises(ValueError, match="NaN or infinite"):
        state_env.step(action)
    assert torch.equal(state_env.unwrapped.agent_pose.raw_pose, before)


def test_unknown_task_argument_fails_clearly():
    with pytest.raises(TypeError, match="unknown argument.*obstacle_radiuss.*Task arguments"):
        make("state", obstacle_radiuss=0.1)
    with pytest.raises(ValueError, match="obstacle_radius"):
        make("state", obstacle_radius=-1)


def test_obstacle_count_and_radius_are_arguments():
    env = make("state_dict", num_obstacles=3, obstacle_radius=0.05)
    obs, info = env.reset(seed=0)
    assert obs["extra"]["obstacle_pos"].shape == (1, 9)
    assert info["obstacle_pos"].shape == (1, 3, 3)
    assert obs["extra"]["obstacle_label"].shape == (1, 9)  # positions, nearest to the start first
    assert len(env.unwrapped.obstacles) == 3
    env.close()


def _sample_scenes(env, n, seed=0):
    base = env.unwrapped
    torch.manual_seed(seed)
    start = torch.tensor(START_TCP).expand(n, 3)
    target = scene.sample_target(start)
    segments = scene.start_segments(n)
    shape, half = torch.zeros(n, 1, dtype=torch.int64), torch.full((n, 1, 3), base.obstacle_radius)
    obstacles = scene.sample_obstacles(start, target, segments, base.arm.radii, shape, half)[:, 0]
    return start, target, obstacles, segments


def test_sampled_scenes_follow_the_spec_and_never_overlap(state_env):
    from ms_visavoid.geometry import point_segment_distance

    base = state_env.unwrapped
    start, target, obstacle, (a, b) = _sample_scenes(state_env, 5000)
    r = torch.linalg.norm(target - start, dim=1)
    assert r.min() >= 0.45 - 1e-6 and r.max() <= 0.625 + 1e-6
    assert (target[:, 2] >= start[:, 2] - 1e-6).all()  # never below the start
    # the obstacle never contains the target nor touches the arm or the agent at reset
    assert (torch.linalg.norm(obstacle - target, dim=1) > base.obstacle_radius).all()
    clearance = point_segment_distance(obstacle[:, None], a, b) - base.arm.radii
    assert (clearance > base.obstacle_radius).all()
    assert (torch.linalg.norm(obstacle - start, dim=1) > base.obstacle_radius).all()
    # pivot on the segment between 0.30 m after the start and 0.15 m before the target, offset <= 0.30 m
    axis = (target - start) / r[:, None]
    along = ((obstacle - start) * axis).sum(1)
    off = torch.linalg.norm(obstacle - start - along[:, None] * axis, dim=1)
    assert along.min() >= 0.30 - 1e-5 and (along <= r - 0.15 + 1e-5).all()
    assert off.max() <= 0.30 + 1e-5
    # the whole scene is inside the 2 m box
    assert (obstacle.abs()[:, :2] < 1).all() and (obstacle[:, 2] > 0).all()


@pytest.mark.slow
def test_every_sampled_target_is_reachable(state_env):
    """Position IK (any orientation) from the start configuration converges for every target."""
    n = 3000
    _, target, _, _ = _sample_scenes(state_env, n, seed=1)
    chain = pk.build_serial_chain_from_urdf(KINEMATICS_URDF_PATH.read_bytes(), end_link_name=TCP_LINK)
    low, high = (torch.tensor(v, dtype=torch.float32) for v in chain.get_joint_limits())
    q0 = torch.tensor(START_QPOS, dtype=torch.float32).repeat(n, 1)
    goal = Pose.create_from_pq(target, torch.tensor([1.0, 0, 0, 0]).expand(n, 4))
    _, ok = dls_ik(chain, goal, q0, low, high, iterations=200, damping=1e-2, position_only=True)
    assert ok.all(), target[~ok]


def test_missing_renderer_is_a_clear_error_and_state_still_works():
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, ms_visavoid\n"
        "from ms_visavoid.task.render_check import RendererUnavailableError\n"
        "e = gym.make('Gen3ReachAvoid-v1', obs_mode='state'); e.reset(seed=0); e.step(e.action_space.sample())\n"
        "try:\n    gym.make('Gen3ReachAvoid-v1', obs_mode='segmentation')\n"
        "except RendererUnavailableError as err:\n    print('RAISED', err)\n"
    )
    env = dict(__import__("os").environ, VK_ICD_FILENAMES="/nonexistent.json", VK_DRIVER_FILES="/nonexistent.json")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert "RAISED" in out.stdout, out.stderr[-2000:]
    assert "mesa-vulkan-drivers" in out.stdout and "scripts/setup.sh" in out.stdout


def test_start_capsules_from_kinematics_match_the_simulated_arm(state_env):
    base = state_env.unwrapped
    state_env.reset(seed=0)
    a, b = base.arm.segments()
    a0, b0 = scene.start_segments(1)
    torch.testing.assert_close(a0, a, atol=1e-4, rtol=0)
    torch.testing.assert_close(b0, b, atol=1e-4, rtol=0)


def test_arm_tracks_the_agent_without_oscillation(state_env):
    env = VisAvoidObservation(state_env, "scalar")
    obs, _ = env.reset(seed=0, options=CLEAR)
    naive, lags = NaivePolicy("scalar"), []
    for _ in range(20):  # full speed towards the target (1 cm a step)
        obs, _, _, _, info = env.step(naive(obs))
        assert bool(info["ik_success"][0])
        lags.append(float(info["d_decoupling"][0]))
    assert max(lags) < 0.02  # within the dead band while moving at full speed
    settle = []
    for _ in range(15):
        _, _, _, _, info = env.step(torch.zeros(1, 6))
        settle.append(float(info["d_decoupling"][0]))
    assert all(b <= a + 1e-4 for a, b in zip(settle, settle[1:], strict=False))  # no overshoot back and forth
    assert settle[-1] < 2e-3
    assert state_env.unwrapped.agent.robot.get_qvel().abs().max() < 0.05
