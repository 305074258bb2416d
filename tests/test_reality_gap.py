"""The reality gap's task arguments (``ms_visavoid.task.reality_gap``): off by default, checked, seeded, applied to the
policy's observation only, carried by the state; and DAgger trains on the Randomized variant unchanged."""

from __future__ import annotations

import math
import types

import gymnasium as gym
import numpy as np
import pytest
import torch
from transforms3d.quaternions import quat2mat

from ms_visavoid.baselines import dagger
from ms_visavoid.spec import (
    DEPTH_TASK_ID,
    GREY,
    RANDOMIZED_DEPTH_TASK_ID,
    RANDOMIZED_TASK_ID,
    TASK_ID,
    TaskConfig,
    task_config,
)
from ms_visavoid.task import reality_gap
from ms_visavoid.task.sim_state import TASK_KEYS
from ms_visavoid.task.wrappers import VisAvoidObservation

OBSTACLE, ARM = GREY["obstacle"], GREY["arm"]


def make(env_id=TASK_ID, **kwargs):
    return VisAvoidObservation(gym.make(env_id, obs_mode="segmentation", **kwargs))


def rollout(env, seed=3, steps=6, action=0.5):
    obs, info = env.reset(seed=seed)
    frames, infos = [obs], [info]
    for _ in range(steps):
        obs, _, _, _, info = env.step(torch.full((1, 6), action))
        frames.append(obs)
        infos.append(info)
    return frames, infos


@pytest.mark.parametrize("bad, needle", [
    (dict(camera_offset_cm=(-1.0, 2.0)), "camera_offset_cm must be a range"),
    (dict(camera_tilt_deg=(3.0, 1.0)), "camera_tilt_deg must be a range"),
    (dict(segmentation_boundary_px=(0.5, 1)), "segmentation_boundary_px must be a range (lo, hi) of ints"),
    (dict(action_latency=(-1, 0)), "action_latency must be a range"),
    (dict(camera_fov_deg=3.0), "camera_fov_deg must be a range"),
    (dict(segmentation_drop=1.5), "segmentation_drop is a probability"),
    (dict(joint_noise_deg=-0.1), "joint_noise_deg is a standard deviation"),
    (dict(gap_probability=1.5), "gap_probability is a probability per episode"),
])
def test_bad_gap_arguments_are_refused_in_one_line(bad, needle):
    with pytest.raises(ValueError, match=r"^Gen3ReachAvoid-v1: ") as e:
        TaskConfig(**bad)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_the_defaults_build_and_draw_nothing():
    config = TaskConfig()
    assert not config.camera_randomized and not config.observation_noise
    env = make()
    base = env.unwrapped
    env.reset(seed=0)
    assert base.camera_mounts == {} and env.noise is None
    assert all(getattr(base, name, None) is None for name in reality_gap.STATE_ATTRIBUTES.values())
    assert set(base.get_state_dict()["task"]) == set(TASK_KEYS)
    env.close()


def test_the_randomized_variant_is_the_task_with_every_gap_argument_on():
    config = task_config(RANDOMIZED_TASK_ID)
    assert config.camera_randomized and config.observation_noise and config.action_latency == (0, 1)
    assert config.num_obstacles == 1 and config.camera_views == ("top",)


def test_seeded_episodes_replay_the_same_gap_and_other_seeds_another():
    first, again, other = (rollout(make(RANDOMIZED_TASK_ID), seed=s)[0] for s in (3, 3, 4))
    for a, b in zip(first, again, strict=True):
        assert torch.equal(a["image"], b["image"]) and torch.equal(a["state"], b["state"])
    assert not torch.equal(first[0]["state"], other[0]["state"])


def test_the_gap_disturbs_the_policys_observation_not_the_scene_or_the_info():
    plain, plain_info = rollout(make(), steps=0)
    noisy, noisy_info = rollout(make(joint_noise_deg=1.0, tool_noise_mm=5.0, segmentation_speckle=0.05), steps=0)
    for key in ("obstacle_label", "target_pos", "obstacle_pos"):  # the privileged label and the scene: exact
        assert torch.equal(plain_info[0][key], noisy_info[0][key])
    delta = (noisy[0]["state"] - plain[0]["state"])[0]
    assert torch.equal(delta[:10], torch.zeros(10))  # target and agent: not proprioception
    assert 0 < delta[10:16].abs().max() * math.pi < math.radians(5)  # joints (values / pi)
    assert 0 < delta[16:19].abs().max() < 0.03 and torch.equal(delta[19:], torch.zeros(4))
    changed = (noisy[0]["image"] != plain[0]["image"]).float().mean().item()
    assert 0.01 < changed < 0.06  # a speckle of 5 % draws the pixel's own class a third of the time


def test_boundaries_dilate_and_erode_by_k_pixels_in_numpy_and_torch():
    image = np.zeros((1, 1, 9, 9), np.uint8)
    image[0, 0, 2:5, 2:5] = OBSTACLE
    image[0, 0, 7, 7] = ARM
    grown = reality_gap.shift_boundaries(image, 1)
    assert (grown == OBSTACLE).sum() == 25 and (grown == ARM).sum() == 9
    shrunk = reality_gap.shift_boundaries(image, -1)
    assert (shrunk == OBSTACLE).sum() == 1 and shrunk[0, 0, 3, 3] == OBSTACLE and (shrunk == ARM).sum() == 0
    assert np.array_equal(reality_gap.shift_boundaries(torch.from_numpy(image), 2).numpy(),
                          reality_gap.shift_boundaries(image, 2))
    full = np.full((1, 1, 4, 4), OBSTACLE, np.uint8)  # beyond the border counts as the class: nothing erodes
    assert np.array_equal(reality_gap.shift_boundaries(full, -1), full)


def test_the_batched_torch_path_draws_what_the_numpy_path_draws():
    # the GPU path's arithmetic (torch images, several sub-scenes, per-row boundary errors) on CPU tensors
    config = TaskConfig(segmentation_boundary_px=(-1, 1), segmentation_speckle=0.01, segmentation_drop=0.5,
                        segmentation_patch=0.5, joint_noise_deg=0.1, tool_noise_mm=1.0)

    def fake_task():
        rng = types.SimpleNamespace(rngs=[np.random.RandomState(i) for i in range(3)])
        return types.SimpleNamespace(config=config, num_envs=3, _batched_episode_rng=rng,
                                     _segmentation_boundary_px=torch.tensor([1, -1, 0]),
                                     _gap_fresh=torch.ones(3, dtype=torch.bool))

    image = np.zeros((3, 1, 64, 64), np.uint8)
    image[:, :, 10:20, 10:20], image[:, :, 30:40, 30:34] = OBSTACLE, ARM
    on_numpy, on_torch = reality_gap.ObservationNoise(fake_task()), reality_gap.ObservationNoise(fake_task())
    for _ in range(5):
        (a, sa), (b, sb) = on_numpy(image, torch.zeros(3, 23)), on_torch(torch.from_numpy(image), torch.zeros(3, 23))
        assert isinstance(a, np.ndarray) and isinstance(b, torch.Tensor)
        assert np.array_equal(a, b.numpy()) and torch.equal(sa, sb)
    assert (a[0] == OBSTACLE).sum() > (a[2] == OBSTACLE).sum() > (a[1] == OBSTACLE).sum()


def test_the_task_image_shows_the_boundary_error():
    plain = rollout(make(), steps=0)[0][0]["image"]
    grown = rollout(make(segmentation_boundary_px=(1, 1)), steps=0)[0][0]["image"]
    shrunk = rollout(make(segmentation_boundary_px=(-1, -1)), steps=0)[0][0]["image"]
    for grey in (OBSTACLE, ARM):
        assert (shrunk == grey).sum() < (plain == grey).sum() < (grown == grey).sum()


def test_a_dropped_frame_repeats_the_last_image_never_the_first_frame_of_an_episode():
    frames, _ = rollout(make(segmentation_drop=1.0), steps=4)
    moving, _ = rollout(make(), steps=4)
    assert not torch.equal(moving[0]["image"], moving[4]["image"])  # the arm moves
    assert all(torch.equal(f["image"], frames[0]["image"]) for f in frames)
    env = make(segmentation_drop=1.0)
    rollout(env, seed=3, steps=2)
    obs, _ = env.reset(seed=5)
    assert torch.equal(obs["image"], rollout(make(), seed=5, steps=0)[0][0]["image"])


def test_patches_and_speckle_draw_the_three_classes():
    patched = rollout(make(segmentation_patch=1.0), steps=3)[0]
    plain = rollout(make(), steps=3)[0]
    assert any(not torch.equal(a["image"], b["image"]) for a, b in zip(patched[1:], plain[1:], strict=True))
    speckled = rollout(make(segmentation_speckle=1.0), steps=0)[0][0]["image"]
    counts = [(speckled == grey).float().mean().item() for grey in (0, OBSTACLE, ARM)]
    assert all(abs(c - 1 / 3) < 0.05 for c in counts)


def test_latency_applies_the_action_given_k_steps_before():
    env = make(action_latency=(2, 2))
    env.reset(seed=3)
    start = env.unwrapped.agent_pose.p.clone()
    moves = []
    for _ in range(4):
        env.step(torch.full((1, 6), 1.0))
        moves.append((env.unwrapped.agent_pose.p - start).norm().item())
    assert moves[0] == moves[1] == 0 and 0 < moves[2] < moves[3]
    state = env.unwrapped.get_state_dict()
    assert state["task"]["action_latency"].tolist() == [[2.0]] and state["task"]["action_queue"].shape == (1, 18)


def test_camera_offset_and_tilt_move_the_camera_by_their_level():
    env = make(camera_offset_cm=(5.0, 5.0), camera_tilt_deg=(3.0, 3.0))
    base = env.unwrapped
    nominal = reality_gap.nominal_pose("top").sp
    for seed in (1, 2):
        env.reset(seed=seed)
        pose = base._sensors["policy_camera"].camera.get_global_pose()
        assert np.linalg.norm(pose.p.numpy()[0] - nominal.p) == pytest.approx(0.05, abs=1e-5)
        forward = quat2mat(pose.q.numpy()[0])[:, 0]
        angle = math.degrees(math.acos(np.clip(forward @ quat2mat(nominal.q)[:, 0], -1, 1)))
        assert angle == pytest.approx(3.0, abs=1e-3)
    env.close()


def test_the_state_carries_the_episodes_draws_and_restores_them():
    kwargs = dict(camera_fov_deg=(-5.0, 5.0), action_latency=(1, 1), segmentation_boundary_px=(-1, 1))
    env = make(**kwargs)
    env.reset(seed=7)
    for _ in range(3):
        env.step(torch.full((1, 6), 0.7))
    state = env.unwrapped.get_state_dict()
    assert {"camera_fovy", "segmentation_boundary_px", "action_latency", "action_queue"} <= set(state["task"])
    after = [env.step(torch.full((1, 6), -0.4))[0] for _ in range(2)]
    other = make(**kwargs)
    other.reset(seed=8)  # other draws, then the state of seed 7's episode
    other.unwrapped.set_state_dict(state)
    base = other.unwrapped
    fovy = base._sensors["policy_camera"].camera._render_cameras[0].fovy
    assert fovy == pytest.approx(float(state["task"]["camera_fovy"][0, 0]))
    replay = [other.step(torch.full((1, 6), -0.4))[0] for _ in range(2)]
    for a, b in zip(after, replay, strict=True):  # as ManiSkill's own check (tests/test_maniskill_suite.py)
        np.testing.assert_allclose(a["state"].numpy(), b["state"].numpy(), atol=1e-5, rtol=0)
        assert (a["image"] != b["image"]).float().mean() <= 0.002


def test_an_episode_without_the_gap_is_the_nominal_tasks_episode():
    """gap_probability 0.5: some seeds' episodes have the gap and differ from the nominal task's, the others are the
    nominal task's to the pixel and the bit (image, depth, the 23 values, the latency); the state carries which."""
    mixed_env, nominal_env = (VisAvoidObservation(gym.make(env_id, obs_mode="depth+segmentation", **kwargs))
                              for env_id, kwargs in ((RANDOMIZED_DEPTH_TASK_ID, dict(gap_probability=0.5)),
                                                     (DEPTH_TASK_ID, {})))
    seen = set()
    for seed in range(4):
        mixed, _ = rollout(mixed_env, seed=seed, steps=3)
        nominal, _ = rollout(nominal_env, seed=seed, steps=3)
        same = all(torch.equal(torch.as_tensor(a[k]), torch.as_tensor(b[k]))
                   for a, b in zip(mixed, nominal, strict=True) for k in a)
        on = bool(mixed_env.unwrapped.get_state_dict()["task"]["gap_on"].item())
        assert same != on, (seed, on)
        seen.add(on)
    mixed_env.close()
    nominal_env.close()
    assert seen == {True, False}


@pytest.mark.slow  # about 10 s; DAgger on a variant's id stays in the default run (tests/test_dagger.py, clutter)
def test_dagger_trains_on_the_randomized_variant_unchanged(tmp_path):
    args = dagger.Args(model="visual", env_id=RANDOMIZED_TASK_ID, num_envs=2, num_workers=0, expert_steps=8,
                       round_steps=8, total_timesteps=16, updates=2, batch_size=4, eval_episodes=1, buffer_size=100,
                       reset_scenes=2, torch_threads=1, run_dir=tmp_path / "randomized")
    out = dagger.main(args)
    assert out["dataset_size"] == 18 and out["global_step"] == 16 and (tmp_path / "randomized" / "latest.pt").is_file()
