"""ManiSkill's own env, sim-state and wrapper tests (its tests/test_envs.py, test_sim_state.py, test_wrappers.py),
adapted to this package's task ids and written for this CPU. A failure that is ManiSkill's own is an
``xfail(strict=True)`` with the same failure shown on ManiSkill's PickCube-v1 beside it.

States restore to float32 rounding, not bit for bit: SAPIEN's CPU PhysX places the links by forward kinematics of the
restored joint positions, a few 1e-8 m from where its integration had them, and the following steps carry that
(about 1e-6 after 20 steps, measured). ``ATOL`` is that, far below anything the task distinguishes; in a camera image it
can move an edge pixel from one link to the next (``PIXELS``: the share of an image's pixels that may differ).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env, data_equivalence
from mani_skill.utils import common
from mani_skill.utils.wrappers.flatten import FlattenObservationWrapper
from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

import ms_visavoid  # noqa: F401
from ms_visavoid.spec import VARIANTS, task_config
from ms_visavoid.task.wrappers import VisAvoidObservation

ENV_IDS = list(VARIANTS)
ATOL = 1e-5
PIXELS = 0.002
CAMERA_MODES = ["pointcloud", "rgbd", "depth+segmentation", "segmentation", "rgb", "depth", "sensor_data"]


@pytest.fixture(scope="module", autouse=True)
def renderer():
    """A camera env held for the module: SAPIEN frees its CPU renderer with the last env that renders, and building
    it again costs about 10 s on lavapipe (measured), once per camera test otherwise."""
    env = gym.make(ENV_IDS[0], obs_mode="segmentation")
    yield
    env.close()


def slow_unless(first: bool):
    return () if first else (pytest.mark.slow,)


def assert_obs_equal(a, b, atol=ATOL):
    """ManiSkill's check: equal observations (dicts of arrays or arrays), integer ones exactly."""
    a, b = common.to_numpy(a), common.to_numpy(b)
    a, b = (common.flatten_dict_keys(x) if isinstance(x, dict) else {"": x} for x in (a, b))
    assert a.keys() == b.keys()
    for key, value in a.items():
        if (np.issubdtype(value.dtype, np.integer) or value.dtype == bool) and value.ndim >= 3:  # images, clouds
            assert (value != b[key]).mean() <= PIXELS, f"{key}: {(value != b[key]).sum()} of {value.size} differ"
        elif np.issubdtype(value.dtype, np.integer) or value.dtype == bool:
            np.testing.assert_array_equal(value, b[key], err_msg=key)
        else:
            np.testing.assert_allclose(value, b[key], atol=atol, rtol=0, err_msg=key)


def actions(n, seed=0, dim=6):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, dim).astype(np.float32) for _ in range(n)]


def rollout(env, acts):
    return [tuple(common.to_numpy(x) for x in (obs, reward, terminated, truncated, info))
            for obs, reward, terminated, truncated, info in (env.step(a) for a in acts)]


# ---------------------------------------------------------------------------------------------- defaults
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_default_observation_is_a_state_and_reward_mode_none_is_dense(env_id):
    env = gym.make(env_id, reward_mode=None)
    obs, _ = env.reset(seed=0)
    base = env.unwrapped
    assert base.obs_mode == "state" and base.reward_mode == "dense"
    assert obs.shape == (1, base.single_observation_space.shape[0]) and obs.dtype == torch.float32
    env.close()


def test_unsupported_robot_gets_one_line_naming_the_supported_one():
    with pytest.raises(ValueError, match="robot_uids='panda' is not supported.*'kinova_gen3'") as error:
        gym.make(ENV_IDS[0], robot_uids="panda")
    assert "\n" not in str(error.value)


def test_seeded_reset_seeds_np_random():
    env = gym.make(ENV_IDS[0])
    env.reset(seed=5)
    first = env.unwrapped.np_random.random()
    env.reset(seed=5)
    assert env.unwrapped.np_random.random() == first and env.unwrapped.np_random_seed == 5
    env.close()


def test_env_raise_value_error_for_nan_actions():
    env = gym.make(ENV_IDS[0])
    env.reset(seed=2000)
    with pytest.raises(ValueError):
        env.step(env.action_space.sample() * np.nan)
    env.close()


# ---------------------------------------------------------------------------------------------- states
STATE_CASES = [(env_id, mode, control) for env_id in ENV_IDS for mode in ("state_dict", "state", "segmentation")
               for control in ("pd_ee_target_delta_pose", "pd_ee_delta_pose", "pd_joint_delta_pos")]
DEFAULT_STATE_CASES = {(ENV_IDS[0], "state_dict", "pd_ee_target_delta_pose"),
                       ("Gen3ReachAvoidClutter-v1", "state", "pd_ee_delta_pose"),
                       ("Gen3ReachAvoidClutterTwoCam-v1", "segmentation", "pd_ee_target_delta_pose")}


@pytest.mark.parametrize("env_id,obs_mode,control_mode", [
    pytest.param(*case, marks=slow_unless(case in DEFAULT_STATE_CASES)) for case in STATE_CASES])
def test_set_state_dict_after_another_episode_replays_the_original(env_id, obs_mode, control_mode):
    env = gym.make(env_id, obs_mode=obs_mode, control_mode=control_mode)
    base = env.unwrapped
    acts = actions(30, dim=env.action_space.shape[-1])
    env.reset(seed=1)
    rollout(env, acts[:8])
    state, obs, info = base.get_state_dict(), base.get_obs(), base.get_info()
    original = rollout(env, acts[8:])
    env.reset(seed=2)
    rollout(env, acts[:3])
    base.set_state_dict(state)
    assert_obs_equal(obs, base.get_obs())
    assert_obs_equal(info, base.get_info())
    for step, again in zip(original, rollout(env, acts[8:]), strict=True):
        for recorded, replayed in zip(step, again, strict=True):
            assert_obs_equal(recorded, replayed)
    env.close()


@pytest.mark.parametrize("env_id", [pytest.param(e, marks=slow_unless(i == 1)) for i, e in enumerate(ENV_IDS)])
def test_flat_get_state_and_set_state(env_id):
    env = gym.make(env_id)
    base = env.unwrapped
    env.reset(seed=1000)
    rollout(env, actions(5))
    state, obs = base.get_state(), base.get_obs()
    assert state.shape == (1, common.flatten_state_dict(base.get_state_dict(), use_torch=True).shape[-1])
    env.reset(seed=1001)
    rollout(env, actions(20, seed=1))
    base.set_state(state)
    assert_obs_equal(obs, base.get_obs())
    with pytest.raises(ValueError, match="values per env"):
        base.set_state(state[:, :-1])
    env.close()


def test_the_state_is_a_copy_and_carries_the_task():
    env = gym.make("Gen3ReachAvoidClutter-v1", obs_mode="state_dict")
    base = env.unwrapped
    env.reset(seed=3)
    state = base.get_state_dict()
    assert set(state) == {"actors", "articulations", "controller", "task"}
    assert set(state["controller"]) == {"target_pose", "target_qpos", "ik_success"}
    assert {k: tuple(v.shape) for k, v in state["task"].items()} == dict(
        target_pos=(1, 3), obstacle_pos=(1, 9), obstacle_shape=(1, 3), obstacle_half_extents=(1, 9),
        elapsed_steps=(1, 1))
    before = common.to_numpy(common.flatten_state_dict(state, use_torch=True)).copy()
    rollout(env, actions(3))
    env.reset(seed=4)  # ManiSkill's controller reset writes the live target pose in place
    np.testing.assert_array_equal(common.to_numpy(common.flatten_state_dict(state, use_torch=True)), before)
    env.close()


def test_reset_to_env_states_starts_an_episode_from_the_state():
    env = gym.make(ENV_IDS[0], obs_mode="state_dict")
    base = env.unwrapped
    env.reset(seed=1)
    rollout(env, actions(6))
    state, obs = base.get_state_dict(), base.get_obs()
    env.reset(seed=2)
    new_obs, info = env.reset(options=dict(reset_to_env_states=dict(env_states=state)))
    assert_obs_equal(obs, new_obs)
    assert int(info["elapsed_steps"][0]) == 0
    env.close()


def test_a_state_with_other_obstacle_sizes_is_refused_clearly():
    env = gym.make("Gen3ReachAvoidClutter-v1")
    base = env.unwrapped
    env.reset(seed=1)
    state = base.get_state_dict()
    env.reset(seed=9, options=dict(reconfigure=True))  # other sizes are built
    with pytest.raises(ValueError, match="obstacle sizes .* differ from the sizes this env built"):
        base.set_state_dict(state)
    env.reset(seed=1, options=dict(reconfigure=True))  # rebuilt from the construction's seed: sizes drawn again
    without_task = {k: v for k, v in state.items() if k != "task"}
    with pytest.raises(ValueError, match="no complete 'task' entry"):
        base.set_state_dict(without_task)
    env.close()


def test_sizes_redrawn_from_the_same_seed_restore():
    env = gym.make("Gen3ReachAvoidClutter-v1", obs_mode="state_dict")
    base = env.unwrapped
    env.reset(seed=9, options=dict(reconfigure=True))
    rollout(env, actions(4))
    state, obs = base.get_state_dict(), base.get_obs()
    env.reset(seed=10, options=dict(reconfigure=True))
    env.reset(seed=9, options=dict(reconfigure=True))
    base.set_state_dict(state)
    assert_obs_equal(obs, base.get_obs())
    env.close()


# ---------------------------------------------------------------------------------------------- observation modes
NEW_MODES = ("pointcloud", "rgbd", "depth+segmentation")


@pytest.mark.parametrize("env_id,obs_mode", [  # the default run: the new modes on the first and the last variant
    pytest.param(e, m, marks=slow_unless(m in NEW_MODES and e in (ENV_IDS[0], ENV_IDS[-1])))
    for e in ENV_IDS for m in CAMERA_MODES])
def test_envs_obs_modes(env_id, obs_mode):
    env = gym.make(env_id, obs_mode=obs_mode)
    base = env.unwrapped
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    assert base.single_observation_space.contains(common.to_numpy(common.index_dict_array(obs, 0, inplace=False)))
    views = len(base.camera_names)
    if obs_mode == "pointcloud":
        cloud = obs["pointcloud"]
        assert cloud["xyzw"].shape == (1, views * 64 * 64, 4) and cloud["segmentation"].shape == (1, views * 4096, 1)
        assert cloud["rgb"].shape == (1, views * 4096, 3) and cloud["rgb"].dtype == torch.uint8
    else:
        for name in base.camera_names:
            images = obs["sensor_data"][name]
            if obs_mode == "sensor_data":
                assert set(images) == {"Color", "PositionSegmentation"}
                continue
            expected = {"rgb": 3, "depth": 1, "segmentation": 1}
            wanted = {"rgbd": ("rgb", "depth")}.get(obs_mode, obs_mode.split("+"))
            assert {k: v.shape[-1] for k, v in images.items()} == {k: expected[k] for k in wanted}
    env.close()


@pytest.mark.parametrize("env_id", [ENV_IDS[0], pytest.param("Gen3ReachAvoidClutterTwoCam-v1", marks=pytest.mark.slow)])
def test_pointcloud_tells_obstacle_points_from_the_arm(env_id):
    """Points carry the task's segmentation ids: those of an obstacle lie on it, those of an arm link near the arm."""
    env = gym.make(env_id, obs_mode="pointcloud")
    base = env.unwrapped
    obs, info = env.reset(seed=0)
    cloud = obs["pointcloud"]
    xyz, seg = cloud["xyzw"][0, :, :3], cloud["segmentation"][0, :, 0].long()
    assert (cloud["xyzw"][0, :, 3] == (seg != 0)).all()  # w: 0 for the background
    centres, half = info["obstacle_pos"].reshape(-1, 3), info["obstacle_half_extents"].reshape(-1, 3)
    obstacle_ids = {int(actor.per_scene_id[0]) for actor in base.obstacles}
    on_obstacles = torch.tensor([int(s) in obstacle_ids for s in seg])
    assert on_obstacles.sum() > 20
    inside = ((xyz[on_obstacles, None] - centres[None]).abs() <= half[None] + 0.01).all(-1).any(-1)
    assert inside.all()
    arm_ids = {seg_id for seg_id, obj in base.segmentation_id_map.items() if obj.name in base.arm.link_names}
    arm = torch.tensor([int(s) in arm_ids for s in seg])
    assert arm.sum() > 20 and not (arm & on_obstacles).any()
    a, b = (end[0] for end in base.arm.segments())
    t = (((xyz[arm, None] - a[None]) * (b - a)[None]).sum(-1) / ((b - a) ** 2).sum(-1).clamp(min=1e-9)).clamp(0, 1)
    gap = (xyz[arm, None] - (a[None] + t[..., None] * (b - a)[None])).norm(dim=-1).min(-1).values
    assert (gap <= base.arm.radii.max() + 0.02).all()
    env.close()


# ---------------------------------------------------------------------------------------------- wrappers and check_env
@pytest.mark.parametrize("model", ["scalar", "visual"])
def test_wrapped_observation_space_holds_every_observation(model):
    obs_mode = task_config(ENV_IDS[-1]).obs_mode(model)  # the last variant's: with depth, "depth+segmentation"
    env = CPUGymWrapper(VisAvoidObservation(gym.make(ENV_IDS[-1], obs_mode=obs_mode), model))
    assert env.observation_space == env.unwrapped.single_observation_space
    obs, _ = env.reset(seed=0)
    assert obs in env.observation_space
    for a in actions(3):
        obs, *_ = env.step(a)
        assert obs in env.observation_space
    env.close()


CHECKED = {"state": lambda env_id: CPUGymWrapper(gym.make(env_id, obs_mode="state", enhanced_determinism=True)),
           "scalar": lambda env_id: CPUGymWrapper(VisAvoidObservation(
               gym.make(env_id, obs_mode="state_dict", enhanced_determinism=True), "scalar")),
           "visual": lambda env_id: CPUGymWrapper(VisAvoidObservation(
               gym.make(env_id, obs_mode=task_config(env_id).obs_mode("visual"), enhanced_determinism=True), "visual"))}


@pytest.mark.parametrize("env_id", [pytest.param(e, marks=slow_unless(i == 0)) for i, e in enumerate(ENV_IDS)])
@pytest.mark.parametrize("wrapped", list(CHECKED))
def test_gymnasium_check_env(env_id, wrapped):
    """gymnasium's checker on the single-env gymnasium interface ManiSkill offers (CPUGymWrapper). Made with
    ``enhanced_determinism`` and without the close check: both for ManiSkill's reasons, shown by the xfails below."""
    check_env(CHECKED[wrapped](env_id), skip_render_check=True, skip_close_check=True)


def pick_cube(**kwargs):
    return gym.make("PickCube-v1", num_envs=1, **kwargs)


@pytest.mark.xfail(strict=True, reason="ManiSkill: an unseeded reset draws the episode from torch's global generator "
                                       "unless enhanced_determinism, so reset(seed=123); reset() is not reproducible")
def test_check_env_without_enhanced_determinism():
    check_env(CPUGymWrapper(gym.make(ENV_IDS[0], obs_mode="state")), skip_render_check=True, skip_close_check=True)


def test_pick_cube_unseeded_reset_after_a_seeded_one_is_not_reproducible_either():
    env = pick_cube(obs_mode="state")
    firsts = []
    for _ in range(2):
        env.reset(seed=123)
        torch.rand(7)  # anything else that draws from torch's generator in between
        firsts.append(env.reset()[0])
    assert not torch.equal(*firsts)
    env.close()


@pytest.mark.xfail(strict=True, raises=ValueError, reason="ManiSkill's TimeLimitWrapper does not record its "
                                                           "constructor arguments, so gymnasium cannot remake the env")
def test_check_env_close_check_remakes_the_env():
    env = CPUGymWrapper(gym.make(ENV_IDS[0], obs_mode="state", enhanced_determinism=True))
    check_env(env, skip_render_check=True)


def test_pick_cube_cannot_be_remade_from_its_spec_either():
    with pytest.raises(ValueError, match="TimeLimitWrapper wrapper does not inherit"):
        pick_cube(obs_mode="state").spec.make()


@pytest.mark.xfail(strict=True, raises=RuntimeError, reason="ManiSkill's own interface is batched torch tensors, which "
                                                             "gymnasium's data_equivalence cannot compare")
def test_check_env_on_the_raw_batched_env():
    check_env(gym.make(ENV_IDS[0], obs_mode="state"), skip_render_check=True, skip_close_check=True)


def test_pick_cube_observations_are_batched_torch_tensors_too():
    env = pick_cube(obs_mode="state")
    obs, _ = env.reset(seed=0)
    with pytest.raises(RuntimeError, match="Boolean value of Tensor"):
        data_equivalence(obs, obs)
    env.close()


@pytest.mark.xfail(strict=True, raises=AttributeError, reason="ManiSkill 3.0.1's FlattenObservationWrapper calls "
                                                               "torch's nelement on numpy arrays")
def test_flatten_observation_wrapper():
    FlattenObservationWrapper(gym.make(ENV_IDS[0], obs_mode="state_dict")).reset(seed=0)


def test_pick_cube_flatten_observation_wrapper_fails_the_same_way():
    with pytest.raises(AttributeError, match="nelement"):
        FlattenObservationWrapper(pick_cube(obs_mode="state_dict")).reset(seed=0)
