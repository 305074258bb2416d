"""``ms_visavoid.deploy`` against the task: recorded simulator frames (raw segmentation ids, joints, tool pose, target)
fed through the deployment give the policy's own actions on the task's observation, the controller's own agent pose at
every step and the same episode outcome; masks at other resolutions sample as the simulator's camera does; it runs
without the simulator; malformed input is refused with one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from ms_visavoid.deploy import (
    ClassMap,
    DeployedPolicy,
    DeployInputError,
    pixel_centres,
    resize_mask,
    tool_pose_from_joints,
)
from ms_visavoid.policies import load_policy
from ms_visavoid.robot.constants import START_QPOS, START_TCP
from ms_visavoid.spec import GREY, MAX_EPISODE_STEPS, TASK_ID, TaskConfig, canonical_quaternion
from ms_visavoid.task.wrappers import VisAvoidObservation

REPO = Path(__file__).resolve().parents[1]
STUDENT = REPO / "baselines" / "policies" / "dagger_visual_s0.pt"
TOLERANCE = dict(rtol=0, atol=1e-5)
MAX_DECOUPLING = TaskConfig.max_decoupling
TOOL = np.array([*START_TCP, 0.70710677, 0.0, 0.70710677, 0.0], dtype=np.float32)
"""The start pose's tool point, tool axis along +x."""


def class_map_of(base) -> ClassMap:
    """The class map a segmenter would give, from the task's ``segmentation_id_map``: the arm's links, the obstacles;
    every other named id (floor, walls, the unseen target) and 0 (nothing hit) the workspace."""
    arm = [i for i, obj in base.segmentation_id_map.items() if type(obj).__name__ == "Link"]
    obstacle = [i for i, obj in base.segmentation_id_map.items() if obj.name.startswith("obstacle_")]
    workspace = [0, *(i for i in base.segmentation_id_map if i not in (*arm, *obstacle))]
    return ClassMap.of(dict(arm=arm, obstacle=obstacle, workspace=workspace))


def play(env, wrapper, seed: int, policy, deployed: DeployedPolicy | None = None, upscale: int = 1):
    """One seeded episode; acting with ``deployed``'s actions (checked at every frame against the policy on the task's
    observation and the controller's agent) where given, with the policy's own otherwise. Returns (success, steps)."""
    raw, _ = env.reset(seed=seed)
    if deployed is not None:
        np.testing.assert_allclose(deployed.reset(raw["extra"]["tcp_pose"][0].numpy()),
                                   raw["extra"]["agent_pose"][0].numpy(), **TOLERANCE)
    for step in range(1, MAX_EPISODE_STEPS + 2):
        obs = wrapper.observation(raw)
        action = policy(obs)
        if deployed is not None:
            mask = raw["sensor_data"]["policy_camera"]["segmentation"][0, ..., 0].numpy()
            mask = np.repeat(np.repeat(mask, upscale, axis=0), upscale, axis=1)
            frame = dict(joints=raw["agent"]["qpos"][0].numpy(), tool_pose=raw["extra"]["tcp_pose"][0].numpy(),
                         target_pos=raw["extra"]["target_pos"][0].numpy())
            np.testing.assert_array_equal(deployed.image(mask), obs["image"][0].numpy())
            tool = frame["tool_pose"].copy()
            tool[3:] = canonical_quaternion(tool[None, 3:])[0]
            np.testing.assert_allclose(tool_pose_from_joints(frame["joints"]), tool, **TOLERANCE)
            np.testing.assert_allclose(deployed.state(**frame), obs["state"][0].numpy(), **TOLERANCE)
            out = deployed.act(mask, **frame)
            np.testing.assert_allclose(out.action, action[0].numpy(), **TOLERANCE, err_msg=f"step {step}")
            action = torch.from_numpy(out.action[None])
        raw, _, terminated, truncated, info = env.step(action)
        if deployed is not None:
            np.testing.assert_allclose(out.agent_pose, raw["extra"]["agent_pose"][0].numpy(), **TOLERANCE,
                                       err_msg=f"step {step}: the deployment's agent is not the controller's")
            agent_to_tool = out.agent_pose[:3] - raw["extra"]["tcp_pose"][0, :3].numpy()
            assert out.decoupling <= deployed.max_decoupling + 1e-6 and np.linalg.norm(agent_to_tool) < 0.5
            if not info["ik_success"]:  # where the task's IK failed, the model's flag says so (348 of 348 measured)
                assert not out.reachable, f"step {step}"
        if terminated or truncated:
            return bool(info["success"]), step
    raise AssertionError("the episode did not end")


@pytest.fixture(scope="module")
def tasks():
    """The task (raw segmentation observation) and its visual wrapper, one per ``max_decoupling``, made once."""
    made = {}

    def task(max_decoupling: float = MAX_DECOUPLING):
        if max_decoupling not in made:
            env = gym.make(TASK_ID, obs_mode="segmentation", max_decoupling=max_decoupling)
            made[max_decoupling] = env, VisAvoidObservation(env)
        return made[max_decoupling]

    yield task
    for env, _ in made.values():
        env.close()


@pytest.mark.parametrize("seed,upscale,max_decoupling", [
    (0, 1, MAX_DECOUPLING),
    (3, 2, MAX_DECOUPLING),  # decouples: 21 IK failures, the agent up to 0.21 m from the tool
    pytest.param(3, 1, 0.1, marks=pytest.mark.slow),  # the same, held at 0.1 m
    pytest.param(5, 3, MAX_DECOUPLING, marks=pytest.mark.slow),
    *(pytest.param(seed, 1, MAX_DECOUPLING, marks=pytest.mark.slow) for seed in range(6, 16)),
])
def test_deploy_replays_the_task(tasks, seed, upscale, max_decoupling):
    """Every frame of a seeded episode through the deployment: the image and the 23 values the task's wrapper makes,
    the policy's actions, the controller's agent pose (decoupled, and held at ``max_decoupling``); acting on them ends
    the episode as the policy's own actions do (upscale 2: the 128x128 mask np.repeat makes samples back to the 64x64
    frame)."""
    env, wrapper = tasks(max_decoupling)
    policy = load_policy(STUDENT)
    deployed = DeployedPolicy(policy, class_map_of(env.unwrapped), max_decoupling=max_decoupling)
    assert deployed.max_decoupling == env.unwrapped.agent.controller.config.max_decoupling
    assert play(env, wrapper, seed, policy, deployed, upscale) == play(env, wrapper, seed, policy)


def segmentation_pair(size: int, seeds: range, steps: int):
    """(the 64x64 task's segmentation, the ``size`` x ``size`` task's) of the same scenes, the student acting."""
    policy = load_policy(STUDENT)
    small = gym.make(TASK_ID, obs_mode="segmentation")
    large = gym.make(TASK_ID, obs_mode="segmentation", camera_size=size)
    wrapper = VisAvoidObservation(small)
    pairs = []
    for seed in seeds:
        a, _ = small.reset(seed=seed)
        b, _ = large.reset(seed=seed)
        for _ in range(steps):
            pairs.append(tuple(o["sensor_data"]["policy_camera"]["segmentation"][0, ..., 0].numpy() for o in (a, b)))
            action = policy(wrapper.observation(a))
            a, *_ = small.step(action)
            b, *_ = large.step(action)
    grey = wrapper.grey_numpy
    small.close(), large.close()
    return pairs, grey


@pytest.mark.parametrize("size,ids,greys", [(192, 0.9995, 0.9999), pytest.param(128, 0.96, 0.995, marks=pytest.mark.slow),
                                            pytest.param(100, 0.99, 0.995, marks=pytest.mark.slow)])
def test_resized_mask_samples_as_the_camera(size, ids, greys):
    """A larger render of the same scene, sampled by ``resize_mask``, is the 64x64 render: at 192 px every 64 px centre
    is a 192 px centre (measured: 99.995% of ids); at 128 and 100 px the centres fall between pixels and only the edges
    differ (measured 96.8% of ids and 99.69% of grey levels at 128, 99.58% and 99.76% at 100; 6 episodes x 40 steps)."""
    pairs, grey = segmentation_pair(size, range(2) if size == 192 else range(6), 20 if size == 192 else 40)
    sampled = [(small, resize_mask(large, 64)) for small, large in pairs]
    same_ids = np.mean([(s == r).mean() for s, r in sampled])
    same_grey = np.mean([(grey[s] == grey[r]).mean() for s, r in sampled])
    assert same_ids >= ids and same_grey >= greys, (same_ids, same_grey)
    assert (grey[np.stack([s for s, _ in sampled])] == GREY["obstacle"]).any()


def test_pixel_centres():
    np.testing.assert_array_equal(pixel_centres(128, 64), 2 * np.arange(64) + 1)
    np.testing.assert_array_equal(pixel_centres(192, 64), 3 * np.arange(64) + 1)
    np.testing.assert_array_equal(pixel_centres(64, 64), np.arange(64))
    np.testing.assert_array_equal(pixel_centres(32, 64), np.arange(64) // 2)
    assert pixel_centres(480, 64).max() < 480 and np.all(np.diff(pixel_centres(481, 64)) > 0)


def test_decoupling_and_workspace_limits():
    """The naive rule pulls the agent towards a far target while the tool stays put: the agent stops at
    ``max_decoupling`` from the tool, as the task's controller holds it; below the floor target the box stops it."""
    deployed = DeployedPolicy("naive", dict(arm=[1], obstacle=[2]))
    deployed.reset(TOOL)
    mask = np.zeros((64, 64), dtype=np.int32)
    steps = [deployed.act(mask, START_QPOS, TOOL, (1.0, 0.0, TOOL[2])) for _ in range(40)]
    distances = [np.linalg.norm(s.agent_pose[:3] - TOOL[:3]) for s in steps]
    assert distances[0] == pytest.approx(0.01, abs=1e-4)
    assert distances[-1] == pytest.approx(MAX_DECOUPLING, abs=1e-5) and max(distances) <= MAX_DECOUPLING + 1e-6
    assert steps[-1].decoupling == pytest.approx(distances[-1])
    np.testing.assert_allclose(np.linalg.norm(steps[-1].agent_pose[3:]), 1, atol=1e-6)
    np.testing.assert_allclose(steps[0].delta, steps[0].action * np.repeat([0.01, np.deg2rad(2)], 3), atol=1e-7)
    low_tool = np.array([0.3, 0.0, 0.02, *TOOL[3:]], dtype=np.float32)
    deployed.reset(low_tool)
    for _ in range(10):
        step = deployed.act(mask, START_QPOS, low_tool, (0.3, 0.0, -1.0))
    assert step.agent_pose[2] == 0.0


def test_runs_without_the_simulator():
    """With SAPIEN and ManiSkill unimportable, a shipped student loads and acts on a 480x480 mask and the tool pose from
    the joints, and neither is ever imported."""
    code = f"""
import sys
sys.modules["sapien"] = sys.modules["mani_skill"] = None
import numpy as np
from ms_visavoid.deploy import DeployedPolicy, tool_pose_from_joints
deployed = DeployedPolicy({str(STUDENT)!r}, dict(arm=range(1, 11), obstacle=[16]))
joints = np.array({START_QPOS.tolist()})
tool = tool_pose_from_joints(joints)
assert np.abs(tool[:3] - {list(START_TCP)}).max() < 1e-3, tool
deployed.reset(tool)
mask = np.zeros((480, 480), dtype=np.int16); mask[200:260, 300:360] = 16; mask[220:260, :240] = 3
step = deployed.act(mask, joints, tool, (0.4, 0.3, 0.3))
assert np.isfinite(step.agent_pose).all() and step.decoupling < 0.02
loaded = sorted(name for name, module in sys.modules.items()
                if module is not None and name.split(".")[0] in ("sapien", "mani_skill"))
assert not loaded, loaded
print("ok")
"""
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-2000:]


@pytest.fixture(scope="module")
def deployed() -> DeployedPolicy:
    return DeployedPolicy(STUDENT, dict(arm=range(1, 11), obstacle=[16], workspace=[0, *range(11, 16), 17]))


MASK = np.zeros((64, 64), dtype=np.int16)
GOOD = dict(masks=MASK, joints=START_QPOS, tool_pose=TOOL, target_pos=(0.4, 0.3, 0.3))


@pytest.mark.parametrize("change,words", [
    (dict(joints=np.zeros(6)), "joints.*shape \\(7,\\)"),
    (dict(joints=np.degrees(START_QPOS)), "radians.*degrees"),
    (dict(joints=[0, np.nan, 0, 0, 0, 0, 0]), "joints.*NaN"),
    (dict(tool_pose=TOOL[:3]), "tool_pose.*shape \\(7,\\)"),
    (dict(tool_pose=np.array([*START_TCP, 1, 0, 1, 0])), "quaternion.*unit"),
    (dict(target_pos=(0.4, np.inf, 0.3)), "target_pos.*NaN or infinite"),
    (dict(target_pos="far"), "target_pos"),
    (dict(masks=MASK.astype(np.float32)), "integer array"),
    (dict(masks=np.zeros((2, 64, 64), dtype=np.int16)), "1 camera.*2 mask"),
    (dict(masks=np.zeros(64, dtype=np.int16)), "masks"),
    (dict(masks=MASK - 1), "ids must be >= 0"),
    (dict(masks=MASK + 42), "ids \\[42\\] are in no class"),
])
def test_refuses_malformed_input(deployed, change, words):
    deployed.reset(TOOL)
    with pytest.raises(DeployInputError, match=words) as error:
        deployed.act(**{**GOOD, **change})
    assert "\n" not in str(error.value)
    np.testing.assert_array_equal(deployed.agent_pose[0], TOOL)  # nothing moved


def test_refuses_wrong_policy_class_map_and_order():
    with pytest.raises(DeployInputError, match="scalar observation.*visual policy"):
        DeployedPolicy(REPO / "baselines" / "policies" / "scalar_s0.pt", dict(arm=[1], obstacle=[2]))
    with pytest.raises(DeployInputError, match="more than one class"):
        DeployedPolicy(STUDENT, dict(arm=[1, 2], obstacle=[2]))
    with pytest.raises(DeployInputError, match="obstacle must be a list of integer ids"):
        DeployedPolicy(STUDENT, dict(arm=[1], obstacle=3))
    with pytest.raises(DeployInputError, match="arm must be a list of integer ids"):
        DeployedPolicy(STUDENT, dict(arm=[1.5], obstacle=[2]))
    with pytest.raises(DeployInputError, match="give \\{'arm': ids"):
        DeployedPolicy(STUDENT, dict(robot=[1], obstacle=[2]))
    with pytest.raises(DeployInputError, match="sees 2 camera view.*Gen3ReachAvoid-v1 gives 1"):
        DeployedPolicy(REPO / "baselines" / "policies" / "dagger_twocam_s0.pt", dict(arm=[1], obstacle=[2]),
                       env_id=TASK_ID)
    with pytest.raises(DeployInputError, match="each obstacle its own grey level .instance_segmentation.; this "
                                               "interface maps a segmenter's classes to the three levels"):
        DeployedPolicy(REPO / "baselines" / "policies" / "dagger_clutter_field_depth_s0.pt", dict(arm=[1], obstacle=[2]),
                       env_id="Gen3ReachAvoidClutterInstanceDepth-v1")
    with pytest.raises(DeployInputError, match="before reset"):
        DeployedPolicy(STUDENT, dict(arm=[1], obstacle=[2])).act(**GOOD)


def test_two_cameras_in_view_order():
    """A two-camera student takes one mask per view, in its task's order (top, side), each at its own resolution."""
    deployed = DeployedPolicy(REPO / "baselines" / "policies" / "dagger_twocam_s0.pt", dict(arm=[1], obstacle=[2]))
    assert deployed.camera_views == ("top", "side")
    top, side = np.zeros((64, 64), dtype=np.int16), np.zeros((96, 96), dtype=np.int16)
    top[10:20, 10:20], side[0:48, :] = 2, 1
    image = deployed.image([top, side])
    assert image.shape == (2, 64, 64) and image.dtype == np.uint8
    assert (image[0, 10:20, 10:20] == GREY["obstacle"]).all() and (image[0] != GREY["arm"]).all()
    assert (image[1, :32] == GREY["arm"]).all() and (image[1, 32:] == GREY["workspace"]).all()
    deployed.reset(TOOL)
    assert deployed.act([top, side], START_QPOS, TOOL, (0.4, 0.3, 0.3)).action.shape == (6,)
