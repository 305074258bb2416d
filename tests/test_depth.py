"""The depth variants: the top camera's depth image beside its segmentation (``camera_depth``), from the task's
observation through the networks, the replay buffer and the deployment."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ms_visavoid  # noqa: F401
from ms_visavoid.baselines.replay import ReplayBuffer
from ms_visavoid.deploy import DeployedPolicy, DeployInputError
from ms_visavoid.policies.networks import Actor, count_parameters, net_kwargs
from ms_visavoid.policies.trained import TrainedPolicy
from ms_visavoid.spec import (
    CAMERA_POSES,
    CLUTTER_DEPTH_TASK_ID,
    CLUTTER_TASK_ID,
    DEPTH_TASK_ID,
    GREY,
    TASK_ID,
    VARIANTS,
    encode_depth,
    task_config,
)
from ms_visavoid.task.wrappers import VisAvoidObservation
from ms_visavoid.vector import make_task, make_vec_env

ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
TOP_CM = 100 * CAMERA_POSES["top"]["eye"][2]  # the top camera's height above the floor, cm


@pytest.fixture(scope="module")
def depth_env():
    env = make_task("visual", env_id=DEPTH_TASK_ID)
    yield env
    env.close()


def test_the_depth_variants_add_depth_and_nothing_else():
    assert VARIANTS[DEPTH_TASK_ID] == dict(camera_depth=True)
    assert VARIANTS[CLUTTER_DEPTH_TASK_ID] == {**VARIANTS[CLUTTER_TASK_ID], "camera_depth": True}
    config = task_config(DEPTH_TASK_ID)
    assert config.obs_mode("visual") == "depth+segmentation" and config.obs_mode("scalar") == "state_dict"
    assert task_config(TASK_ID).obs_mode("visual") == "segmentation"
    assert "depth" not in task_config(TASK_ID).observation_space("visual").spaces
    space = config.observation_space("visual")
    assert space["depth"] == space["image"] == gym.spaces.Box(0, 255, (1, 64, 64), np.uint8)
    assert task_config(CLUTTER_DEPTH_TASK_ID).observation_space("visual")["depth"].shape == (1, 64, 64)
    with pytest.raises(ValueError, match="camera_depth must be True or False"):
        task_config(TASK_ID, camera_depth="yes")


def test_depth_is_encoded_in_centimetres_rounded_and_clipped():
    mm = np.array([0, 4, 5, 1994, 1996, 2549, 2550, 4000, -30], np.int16)
    expected = [0, 0, 1, 199, 200, 255, 255, 255, 0]
    assert encode_depth(mm).tolist() == expected and encode_depth(mm).dtype == np.uint8
    assert encode_depth(torch.from_numpy(mm)).tolist() == expected


def test_the_top_cameras_depth_gives_the_floor_and_the_obstacles_height(depth_env):
    obs, info = depth_env.reset(seed=3)
    assert obs["depth"].shape == obs["image"].shape == (1, 1, 64, 64) and obs["depth"].dtype == torch.uint8
    assert depth_env.single_observation_space["depth"].shape == (1, 64, 64)
    image, depth = obs["image"][0, 0], obs["depth"][0, 0].int()
    floor = depth[image == GREY["workspace"]]
    assert (floor == round(TOP_CM)).float().mean() > 0.5  # the floor 2 m below; the walls' pixels nearer
    top = 100 * (info["obstacle_pos"][0, 2].item() + depth_env.unwrapped.obstacle_radius)
    nearest = depth[image == GREY["obstacle"]].min().item()
    assert abs(nearest - (TOP_CM - top)) <= 2  # the sphere's top, to a level and a pixel's curvature
    assert depth[image == GREY["arm"]].min() < floor.min()  # the arm stands above the floor


def test_the_clutter_depth_variant_plays_the_clutter_scenes():
    plain = make_task("visual", env_id=CLUTTER_TASK_ID)
    depth = make_task("visual", env_id=CLUTTER_DEPTH_TASK_ID)
    try:
        a, info_a = plain.reset(seed=11)
        b, info_b = depth.reset(seed=11)
        torch.testing.assert_close(info_a["obstacle_label"], info_b["obstacle_label"])
        assert torch.equal(a["image"], b["image"]) and torch.equal(a["state"], b["state"])
        assert set(b) == {"image", "depth", "state"} and set(a) == {"image", "state"}
        for _ in range(3):
            a, *_ = plain.step(torch.zeros(1, 6))
            b, *_ = depth.step(torch.zeros(1, 6))
        assert torch.equal(a["image"], b["image"])
        obstacle = b["image"][0, 0] == GREY["obstacle"]
        assert b["depth"][0, 0][obstacle].max() < b["depth"][0, 0][b["image"][0, 0] == GREY["workspace"]].max()
    finally:
        plain.close(), depth.close()


def test_a_depth_policy_reads_both_images_and_refuses_a_task_without_depth(depth_env):
    kwargs = net_kwargs(depth_env.single_observation_space, ACTION_SPACE)
    assert kwargs["depth_channels"] == 1 and "depth_channels" not in net_kwargs(
        task_config(TASK_ID).observation_space("visual"), ACTION_SPACE)
    actor = Actor(**kwargs)
    assert count_parameters(actor) == 316_217  # the dissertation's 315,961 + Conv1's 256 weights for the depth channel
    obs, _ = depth_env.reset(seed=5)
    torch.manual_seed(0)
    assert actor(obs).shape == (1, 6)
    moved = dict(obs, depth=torch.full_like(obs["depth"], 50))
    assert not torch.allclose(actor(obs), actor(moved))  # the depth channel reaches the action
    with pytest.raises(ValueError, match="reads depth images"):
        actor({"image": obs["image"], "state": obs["state"]})
    policy = TrainedPolicy(actor, env_id=DEPTH_TASK_ID, name="depth actor")
    assert policy.check_task(DEPTH_TASK_ID) is None
    with pytest.raises(ValueError, match="reads depth images, but Gen3ReachAvoid-v1 has camera_depth=False"):
        policy.check_task(TASK_ID)


def test_the_replay_buffer_keeps_the_depth_image(depth_env):
    buffer = ReplayBuffer(8, depth_env.single_observation_space, ACTION_SPACE)
    obs, info = depth_env.reset(seed=7)
    nxt, reward, terminated, _, next_info = depth_env.step(torch.zeros(1, 6))
    buffer.add(obs, torch.zeros(1, 6), reward, nxt, terminated, info["obstacle_pos"], next_info["obstacle_pos"])
    batch = buffer.sample(2, np.random.default_rng(0))
    assert set(batch.obs) == {"image", "depth", "state"}
    assert torch.equal(batch.obs["depth"][0], obs["depth"][0]) and torch.equal(batch.next_obs["depth"][1], nxt["depth"][0])


def test_the_deployment_takes_depth_in_metres_for_a_depth_policy_only(depth_env):
    actor = Actor(**net_kwargs(depth_env.single_observation_space, ACTION_SPACE))
    raw_env = depth_env.unwrapped
    obs, _ = depth_env.reset(seed=9)
    deployed = DeployedPolicy(TrainedPolicy(actor, env_id=DEPTH_TASK_ID), {"arm": [1], "obstacle": [2]})
    depth_m = obs["depth"][0, 0].numpy().astype(np.float64) / 100.0  # the task's own depth, back in metres
    np.testing.assert_array_equal(deployed.depth(depth_m), obs["depth"][0].numpy())
    big = np.kron(depth_m, np.ones((3, 3)))  # a 192x192 sensor image of the same scene
    np.testing.assert_array_equal(deployed.depth(big), obs["depth"][0].numpy())
    tool = raw_env.agent.tcp_pose.raw_pose[0].numpy()
    joints = raw_env.agent.robot.get_qpos()[0].numpy()
    target = obs["state"][0, :3].numpy()
    mask = np.zeros((64, 64), np.int64)
    deployed.reset(tool)
    step = deployed.act(mask, joints, tool, target, depths=depth_m)
    assert step.action.shape == (6,) and np.isfinite(step.agent_pose).all()
    with pytest.raises(DeployInputError, match="reads depth images: give one per camera"):
        deployed.act(mask, joints, tool, target)
    with pytest.raises(DeployInputError, match="replace NaN"):
        deployed.act(mask, joints, tool, target, depths=np.full((64, 64), np.nan))
    plain = Actor(**net_kwargs(task_config(TASK_ID).observation_space("visual"), ACTION_SPACE))
    without = DeployedPolicy(TrainedPolicy(plain), {"arm": [1], "obstacle": [2]})
    without.reset(tool)
    with pytest.raises(DeployInputError, match="reads no depth; leave it out"):
        without.act(mask, joints, tool, target, depths=depth_m)
    with pytest.raises(DeployInputError, match="reads depth images, but Gen3ReachAvoid-v1 has camera_depth=False"):
        DeployedPolicy(TrainedPolicy(actor, env_id=DEPTH_TASK_ID), {"arm": [1], "obstacle": [2]}, env_id=TASK_ID)


def test_the_wrapper_refuses_a_depth_task_made_without_depth():
    env = gym.make(DEPTH_TASK_ID, obs_mode="segmentation")
    try:
        with pytest.raises(ValueError, match="depth\\+segmentation"):
            VisAvoidObservation(env, "visual")
    finally:
        env.close()


def test_a_recording_shows_the_depth_image_beside_the_segmentation(tmp_path):
    from ms_visavoid.policies import NaivePolicy
    from ms_visavoid.tools.evaluation import evaluate
    from ms_visavoid.tools.viz import EpisodeRecorder
    from tests.test_viz import read_rrd

    path = tmp_path / "depth.rrd"
    envs = make_vec_env(1, "visual", env_id=DEPTH_TASK_ID)
    try:
        with EpisodeRecorder(path, max_episodes=1) as recorder:
            result = evaluate(NaivePolicy("visual"), envs, 1, recorder=recorder, seed=0)
    finally:
        envs.close()
    data = read_rrd(path)
    length = result["records"][0]["length"]
    depth = np.array([r["DepthImage:buffer"][0] for r in data["/camera/depth"]], dtype=np.uint8)
    assert depth.shape == (length, 64 * 64) and len(data["/camera/segmentation"]) == length
    assert data["/camera/depth"][0]["DepthImage:meter"] == [100.0]
    assert np.bincount(depth[0]).argmax() == round(TOP_CM)  # mostly floor, 2 m below the camera


def test_the_depth_cameras_error_grows_with_depth_squared_and_replays_with_its_seed():
    from ms_visavoid.spec import RANDOMIZED_DEPTH_TASK_ID, RANDOMIZED_TASK_ID

    assert VARIANTS[RANDOMIZED_DEPTH_TASK_ID] == {**VARIANTS[RANDOMIZED_TASK_ID], "camera_depth": True,
                                                  "depth_noise_cm": 1.0, "depth_hole": 0.01}
    with pytest.raises(ValueError, match="only camera_depth=True gives"):
        task_config(TASK_ID, depth_noise_cm=1.0)
    with pytest.raises(ValueError, match="depth_hole is a probability"):
        task_config(DEPTH_TASK_ID, depth_hole=1.5)
    exact = make_task("visual", env_id=DEPTH_TASK_ID)
    noisy = make_task("visual", env_id=DEPTH_TASK_ID, task_kwargs=dict(depth_noise_cm=1.0, depth_hole=0.01))
    try:
        frames = []
        for seed in (21, 21, 22):
            a, _ = exact.reset(seed=seed)
            b, info = noisy.reset(seed=seed)
            for _ in range(2):
                a, *_ = exact.step(torch.zeros(1, 6))
                b, _, _, _, info = noisy.step(torch.zeros(1, 6))
            frames.append((a, b))
        (a, b), (_, b_again), _ = frames
        assert torch.equal(b["depth"], b_again["depth"])  # the same seed, the same error
        assert not torch.equal(frames[2][1]["depth"], b["depth"])
        assert torch.equal(a["image"], b["image"])  # the segmentation is not disturbed
        true, seen = a["depth"][0, 0].int(), b["depth"][0, 0].int()
        holes = (seen == 0) & (true > 0)
        assert 0.003 < holes.float().mean() < 0.02  # 1% of the pixels
        floor = (a["image"][0, 0] == GREY["workspace"]) & (true == round(TOP_CM)) & ~holes
        error = (seen - true)[floor].float()
        assert abs(error.mean()) < 0.5 and 3.4 < error.std() < 4.6  # 1 cm at 1 m: 4 cm at the floor, 2 m away
        near = (a["image"][0, 0] == GREY["arm"]) & (true < 150) & ~holes
        assert (seen - true)[near].float().std() < error.std()  # nearer pixels, smaller errors
    finally:
        exact.close(), noisy.close()


@pytest.mark.slow
def test_a_dagger_student_trains_on_depth_and_ships_reading_it(tmp_path):
    from ms_visavoid.baselines import dagger
    from ms_visavoid.policies import load_policy

    args = dagger.Args(model="visual", env_id=CLUTTER_DEPTH_TASK_ID, num_envs=2, num_workers=0, expert_steps=8,
                       round_steps=8, total_timesteps=16, updates=2, batch_size=4, eval_episodes=1, buffer_size=100,
                       reset_scenes=2, torch_threads=1, run_dir=tmp_path / "depth")
    out = dagger.main(args)
    assert out["dataset_size"] == 18
    policy = load_policy(tmp_path / "depth" / "latest.pt")
    assert policy.env_id == CLUTTER_DEPTH_TASK_ID and policy.actor.depth_channels == 1
    obs = {"image": torch.zeros(3, 1, 64, 64, dtype=torch.uint8), "depth": torch.zeros(3, 1, 64, 64, dtype=torch.uint8),
           "state": torch.zeros(3, 23)}
    assert policy(obs).shape == (3, 6) and policy.predict_obstacle(obs).shape == (3, 27)
    with pytest.raises(ValueError, match="camera_depth=False"):
        policy.check_task(CLUTTER_TASK_ID)


def test_the_depth_error_is_the_same_on_numpy_and_torch_arrays():
    from types import SimpleNamespace

    from ms_visavoid.task.reality_gap import ObservationNoise

    def noise():
        rngs = [np.random.default_rng(s) for s in (1, 2)]
        base = SimpleNamespace(config=task_config(DEPTH_TASK_ID, depth_noise_cm=1.0, depth_hole=0.05),
                               _batched_episode_rng=SimpleNamespace(rngs=rngs))
        return ObservationNoise(base)

    mm = np.random.default_rng(0).integers(0, 2500, size=(2, 1, 64, 64)).astype(np.int16)
    mm[0, 0, :4] = 0  # nothing hit: stays 0
    on_numpy = noise().depth(mm)
    on_torch = noise().depth(torch.from_numpy(mm))
    assert isinstance(on_torch, torch.Tensor) and on_numpy.dtype == np.float32
    np.testing.assert_array_equal(on_numpy, on_torch.numpy())
    assert (on_numpy[0, 0, :4] == 0).all() and 0.03 < (on_numpy == 0).mean() < 0.08
    assert torch.equal(encode_depth(on_torch), torch.from_numpy(encode_depth(on_numpy)))
