"""Issue 17: obstacle shapes and sizes, several obstacles, a side camera, and the registered variants that use them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ms_visavoid  # noqa: F401
from ms_visavoid.geometry import point_obstacle_distance, point_segment_distance, segment_obstacle_distance
from ms_visavoid.policies import NaivePolicy
from ms_visavoid.robot.constants import START_TCP
from ms_visavoid.spec import (
    CAMERAS,
    CLUTTER_TASK_ID,
    CLUTTER_TWO_CAMERA_TASK_ID,
    GREY,
    OBSTACLE_SHAPES,
    TASK_ID,
    TWO_CAMERA_TASK_ID,
    VARIANTS,
    LabelLayout,
    TaskConfig,
    label_order,
    obstacle_levels,
    obstacle_pixels,
)
from ms_visavoid.task import Gen3ReachAvoidEnv, scene
from ms_visavoid.task.wrappers import VisAvoidObservation
from tests.test_collision import surface_points

K, D = 3, 27  # the clutter variant: three obstacles, a label of 9 values each
LO, HI = VARIANTS[CLUTTER_TASK_ID]["obstacle_size_range"]
OPEN_VIEW = dict(target_pos=[0.35, -0.35, 0.6])


@pytest.fixture(scope="module")
def clutter():
    env = gym.make(CLUTTER_TASK_ID, obs_mode="state_dict")
    yield env
    env.close()


@pytest.fixture(scope="module")
def clutter_cameras():
    """The clutter scene seen by both cameras. While one camera task is open, making another costs a fraction of a
    second instead of ~11 s (SAPIEN's CPU renderer starts once)."""
    env = gym.make(CLUTTER_TASK_ID, obs_mode="segmentation", camera_views=("top", "side"))
    yield env
    env.close()


def test_variants_are_registered_beside_the_original():
    from mani_skill.utils.registration import REGISTERED_ENVS

    assert VARIANTS[TASK_ID] == {} and {CLUTTER_TASK_ID, TWO_CAMERA_TASK_ID} <= set(VARIANTS)
    for env_id, defaults in VARIANTS.items():
        spec = gym.spec(env_id)
        assert spec.kwargs == defaults and spec.max_episode_steps == 250
        assert REGISTERED_ENVS[env_id].cls is Gen3ReachAvoidEnv
    assert VARIANTS[CLUTTER_TASK_ID]["num_obstacles"] == 3
    assert set(VARIANTS[CLUTTER_TASK_ID]["obstacle_shapes"]) == set(OBSTACLE_SHAPES)
    assert VARIANTS[TWO_CAMERA_TASK_ID] == dict(camera_views=("top", "side"))
    assert VARIANTS[CLUTTER_TWO_CAMERA_TASK_ID] == {**VARIANTS[CLUTTER_TASK_ID], "camera_views": ("top", "side")}


@pytest.mark.parametrize("kwargs,match", [(dict(obstacle_shapes=("sphere", "cone")), "obstacle_shapes"),
                                          (dict(obstacle_shapes=()), "obstacle_shapes"),
                                          (dict(obstacle_size_range=(0.1, 0.05)), "obstacle_size_range"),
                                          (dict(obstacle_size_range=(0.0, 0.05)), "obstacle_size_range"),
                                          (dict(camera_views=("top", "front")), "camera_views")])
def test_bad_shape_size_or_camera_arguments_fail_clearly(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(TASK_ID, obs_mode="state", **kwargs)


@pytest.mark.parametrize("env_id,obs_mode", [(i, m) for i in (CLUTTER_TASK_ID, TWO_CAMERA_TASK_ID, CLUTTER_TWO_CAMERA_TASK_ID)
                                             for m in ("state", "state_dict", "segmentation")])
def test_each_variant_in_every_observation_mode(env_id, obs_mode, clutter_cameras):
    obstacles_label_views = {CLUTTER_TASK_ID: (K, D, 1), TWO_CAMERA_TASK_ID: (1, 3, 2), CLUTTER_TWO_CAMERA_TASK_ID: (K, D, 2)}
    k, label, views = obstacles_label_views[env_id]
    env = gym.make(env_id, obs_mode=obs_mode)
    try:
        wrapped = {"state_dict": "scalar", "segmentation": "visual"}.get(obs_mode)
        env = VisAvoidObservation(env, wrapped) if wrapped else env
        obs, info = env.reset(seed=0)
        assert info["obstacle_pos"].shape == ((1, k, 3) if k > 1 else (1, 3))
        assert info["obstacle_shape"].shape == (1, k) and info["obstacle_shape"].dtype == torch.int64
        assert info["obstacle_half_extents"].shape == (1, k, 3) and info["obstacle_label"].shape == (1, label)
        if obs_mode == "state":  # 38 + 3K, and the label where it is more than the positions
            assert obs.shape == (1, 38 + 3 * k + (label if k > 1 else 0)) and obs.dtype == torch.float32
        elif obs_mode == "state_dict":
            assert obs.shape == (1, label + 23) and obs.dtype == torch.float32
            torch.testing.assert_close(obs[:, :label], info["obstacle_label"])
            assert env.single_observation_space.shape == (label + 23,)
        else:
            assert obs["image"].shape == (1, views, 64, 64) and obs["image"].dtype == torch.uint8
            assert obs["state"].shape == (1, 23) and obs["state"].dtype == torch.float32
            assert env.single_observation_space["image"].shape == (views, 64, 64)
            assert set(torch.unique(obs["image"]).tolist()) <= set(GREY.values())
            for view in range(views):  # every camera sees the arm and the obstacle(s)
                image = obs["image"][0, view]
                assert (image == GREY["arm"]).sum() > 10 and (image == GREY["obstacle"]).sum() > 3
        obs, reward, terminated, truncated, info = env.step(torch.zeros(1, 6))
        assert reward.shape == (1,) and reward.dtype == torch.float32 and terminated.dtype == torch.bool
    finally:
        env.close()


def test_seeded_scenes_are_deterministic_and_draw_every_shape(clutter):
    def scene(seed):
        _, info = clutter.reset(seed=seed)
        out = [info[k].clone() for k in ("target_pos", "obstacle_pos", "obstacle_shape", "obstacle_half_extents")]
        gen = torch.Generator().manual_seed(1)
        for _ in range(10):
            _, reward, *_ = clutter.step(torch.rand(1, 6, generator=gen) * 2 - 1)
            out.append(reward.clone())
        return out

    a, b, c = scene(5), scene(5), scene(6)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not torch.equal(a[1], c[1])
    base = clutter.unwrapped
    shapes = []
    for seed in range(12):
        _, info = clutter.reset(seed=seed)
        shape, half = info["obstacle_shape"][0], info["obstacle_half_extents"][0]
        shapes += shape.tolist()
        for k, s in enumerate(shape.tolist()):  # the size in info is the built size of the drawn shape
            slot = base.obstacle_shapes.index(OBSTACLE_SHAPES[s])
            torch.testing.assert_close(half[k], base._built_half_extents[0, k, slot])
            r, top = float(half[k, 0]), float(half[k, 2])
            assert LO <= r <= HI and (2 * LO <= top <= 2 * HI if OBSTACLE_SHAPES[s] == "capsule" else LO <= top <= HI)
            if OBSTACLE_SHAPES[s] != "box":
                assert half[k, 0] == half[k, 1] and (OBSTACLE_SHAPES[s] == "capsule" or half[k, 0] == half[k, 2])
        assert not bool(info["fail"][0])  # nothing touches at reset
    assert set(shapes) == {0, 1, 2}


def test_sizes_are_drawn_at_each_reconfiguration(clutter):
    built = clutter.unwrapped._built_half_extents.clone()
    clutter.reset(seed=3)
    assert torch.equal(clutter.unwrapped._built_half_extents, built)  # a plain reset keeps the sizes
    _, info = clutter.reset(seed=3, options=dict(reconfigure=True))
    redrawn = clutter.unwrapped._built_half_extents.clone()
    assert not torch.equal(redrawn, built)
    _, again = clutter.reset(seed=3, options=dict(reconfigure=True))
    assert torch.equal(clutter.unwrapped._built_half_extents, redrawn)  # from the seed: the same sizes again
    for key in ("obstacle_pos", "obstacle_shape", "obstacle_half_extents"):
        assert torch.equal(info[key], again[key])


def test_sizes_per_episode_follow_the_reset_seed_and_draw_what_a_rebuilt_scene_draws():
    """obstacle_size_per_episode: every reset draws the sizes from its seed without a rebuild, whatever the env played
    before; its image is a rebuilt scene's with those sizes, pixel for pixel; a state restores its sizes."""
    per_episode = VisAvoidObservation(gym.make(CLUTTER_TASK_ID, obs_mode="segmentation", obstacle_size_per_episode=True))
    rebuilt = VisAvoidObservation(gym.make(CLUTTER_TASK_ID, obs_mode="segmentation"))
    base = per_episode.unwrapped
    first, info5 = per_episode.reset(seed=5)
    _, info6 = per_episode.reset(seed=6)
    assert not torch.equal(info5["obstacle_half_extents"], info6["obstacle_half_extents"])
    state6 = base.get_state_dict()
    again, info = per_episode.reset(seed=5)  # after another episode: seed 5's sizes and image again
    assert torch.equal(info["obstacle_half_extents"], info5["obstacle_half_extents"])
    assert torch.equal(again["image"], first["image"])
    obs, ref = rebuilt.reset(seed=5, options=dict(reconfigure=True))
    assert torch.equal(ref["obstacle_half_extents"], info5["obstacle_half_extents"])
    assert torch.equal(obs["image"], first["image"])
    base.set_state_dict(state6)  # seed 6's sizes come back with its state (no rebuild, no refusal)
    restored = per_episode.observation(base.get_obs())
    obs, _ = rebuilt.reset(seed=6, options=dict(reconfigure=True))
    assert torch.equal(restored["image"], obs["image"])
    per_episode.close()
    rebuilt.close()
    with pytest.raises(ValueError, match="obstacle_size_per_episode=True resizes"):
        gym.make(CLUTTER_TASK_ID, num_envs=2, obstacle_size_per_episode=True, sim_backend="physx_cuda")


def test_the_label_lists_every_obstacle_nearest_to_the_start_first(clutter):
    """Label and scalar observation: per obstacle its centre, half extents and a one-hot of its shape over
    ("sphere", "box", "capsule"), ordered by the centre's distance to the start tool point."""
    scalar = VisAvoidObservation(clutter, "scalar")
    assert clutter.unwrapped.label_layout.feature_names == ["x", "y", "z", "half_x", "half_y", "half_z",
                                                         "is_sphere", "is_box", "is_capsule"]
    for seed in range(4):
        obs, info = scalar.reset(seed=seed)
        pos, shape, half = info["obstacle_pos"][0], info["obstacle_shape"][0], info["obstacle_half_extents"][0]
        order = torch.linalg.norm(pos - torch.tensor(START_TCP), dim=1).argsort()
        expected = torch.cat([pos, half, torch.nn.functional.one_hot(shape, 3).float()], 1)[order].reshape(-1)
        torch.testing.assert_close(info["obstacle_label"][0], expected)
        torch.testing.assert_close(obs[0, :D], expected)
        assert obs.shape == (1, D + 23)
        parsed = LabelLayout.of(CLUTTER_TASK_ID).parse(obs[:, :D])  # what the privileged policies read
        np.testing.assert_allclose(parsed.centre[0], pos[order].numpy(), atol=1e-6)
        np.testing.assert_allclose(parsed.half[0], half[order].numpy(), atol=1e-6)
        assert parsed.shape[0].tolist() == shape[order].tolist()
    assert clutter.unwrapped.label_layout == LabelLayout.of(CLUTTER_TASK_ID) == LabelLayout.for_width(D + 23)


def test_the_set_loss_does_not_depend_on_the_order_of_the_obstacles():
    """LabelLayout.match / set_mse: a prediction listing the obstacles in another order has no set error, each obstacle
    is matched to its own, and where the order is the label's the set loss is the plain MSE."""
    layout = LabelLayout.of("Gen3ReachAvoidClutter-v1")
    k, f = layout.num_obstacles, len(layout.feature_names)
    label = torch.randn(5, k * f)
    shuffled = label.reshape(5, k, f)[:, [2, 0, 1]].reshape(5, -1)
    perm, squared = layout.match(shuffled, label)
    assert squared.shape == (5, k, f) and float(squared.max()) == 0.0
    assert torch.equal(perm, torch.tensor([[1, 2, 0]] * 5))  # label obstacle j is predicted by slot perm[j]
    assert float(layout.set_mse(shuffled, label)) == 0.0 < float(torch.nn.functional.mse_loss(shuffled, label))
    near = label + 0.01 * torch.randn_like(label)
    assert torch.isclose(layout.set_mse(near, label), torch.nn.functional.mse_loss(near, label))
    pred = torch.randn(5, k * f, requires_grad=True)
    layout.set_mse(pred, label).backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_reset_sampling_never_touches_the_arm_or_the_agent_nor_holds_the_target(clutter):
    """Over thousands of scenes of random shapes and sizes: clear of the start arm and the agent, target outside,
    and the dissertation's placement rules for every obstacle."""
    base = clutter.unwrapped
    n = 2000
    torch.manual_seed(0)
    start = torch.tensor(START_TCP).expand(n, 3)
    target = scene.sample_target(start)
    a, b = scene.start_segments(n)
    shape = torch.randint(3, (n, K))
    draw = LO + (HI - LO) * torch.rand(n, K, 3)
    half = torch.where((shape == 0)[..., None], draw[..., :1].expand(n, K, 3), draw)
    capsule = torch.stack([draw[..., 0], draw[..., 0], draw[..., 0] + draw[..., 2]], -1)
    half = torch.where((shape == 2)[..., None], capsule, half)
    centre = scene.sample_obstacles(start, target, (a, b), base.arm.radii, shape, half)
    gap = segment_obstacle_distance(a[:, None], b[:, None], centre[:, :, None], shape[..., None], half[:, :, None])
    assert (gap > base.arm.radii).all()  # (N, K, L): every link clear of every obstacle
    assert (point_obstacle_distance(start[:, None], centre, shape, half) > 0).all()
    assert (point_obstacle_distance(target[:, None], centre, shape, half) > 0).all()
    r = torch.linalg.norm(target - start, dim=1, keepdim=True)
    axis = (target - start) / r
    along = ((centre - start[:, None]) * axis[:, None]).sum(-1)
    off = torch.linalg.norm(centre - start[:, None] - along[..., None] * axis[:, None], dim=-1)
    assert along.min() >= 0.30 - 1e-5 and (along <= r - 0.15 + 1e-5).all() and off.max() <= 0.30 + 1e-5


def naive(scalar_obs: torch.Tensor) -> torch.Tensor:
    """The naive policy on a scalar observation of any label width (its last 23 values are the shared state)."""
    return NaivePolicy("visual")({"state": scalar_obs[:, -23:]})


@pytest.mark.parametrize("shape,centre", [("box", [0.22, -0.12, 0.62]), ("capsule", [0.22, -0.008, 0.7])])
def test_touching_a_box_or_a_capsule_ends_the_episode(shape, centre):
    """Where the naive policy passes the dissertation's sphere, it touches a cube's corner or an upright capsule's
    lower end of the same 7.5 cm half size: the episode ends with a collision, at the first step where the arm's
    capsules reach the obstacle's (densely sampled) surface."""
    env = VisAvoidObservation(gym.make(TASK_ID, obs_mode="state_dict", obstacle_shapes=("sphere", "box", "capsule")),
                              "scalar")
    scene = dict(target_pos=[0.45, 0.0, 0.5], obstacle_pos=centre)
    radii = env.unwrapped.arm.radii.numpy()
    try:
        ends = {}
        for name in ("sphere", shape):
            obs, info = env.reset(seed=0, options=dict(scene, obstacle_shapes=name))
            assert OBSTACLE_SHAPES[int(info["obstacle_shape"][0, 0])] == name
            points = surface_points(np.array(centre), OBSTACLE_SHAPES.index(name), info["obstacle_half_extents"][0, 0].numpy())
            gaps = []
            for _ in range(80):
                obs, reward, terminated, truncated, info = env.step(naive(obs))
                if name == shape:
                    seg = info["arm_segments"][0].numpy()  # (L, 2, 3)
                    gaps.append(min((point_segment_distance(points, s[0], s[1]) - r).min()
                                    for s, r in zip(seg, radii, strict=True)))
                if terminated.any():
                    break
            ends[name] = info
            if name == shape:
                assert bool(info["collision_obstacle"][0]) and bool(info["fail"][0])
                assert float(reward[0]) < -15
                assert gaps[-1] <= 2e-3 and min(gaps[:-1]) > 0  # touching now, never before
        assert bool(ends["sphere"]["success"][0])
    finally:
        env.close()


def test_numpy_and_torch_paths_agree_on_the_clutter_task(clutter, monkeypatch):
    """The CPU backend's numpy arithmetic and the batched torch path (the GPU's) give the same steps."""
    def run(env):
        _, info = env.reset(seed=4, options=dict(reconfigure=True))  # the sizes of seed 4 in both
        gen = torch.Generator().manual_seed(0)
        out = [info]
        for _ in range(15):
            out.append(env.step(torch.rand(1, 6, generator=gen) * 2 - 1)[4])
        return out

    numpy_run = run(clutter)
    monkeypatch.setattr(Gen3ReachAvoidEnv, "numpy_on_cpu", False)
    env = gym.make(CLUTTER_TASK_ID, obs_mode="state_dict")
    try:
        assert not env.unwrapped.numpy_path
        torch_run = run(env)
    finally:
        env.close()
    for a, b in zip(numpy_run, torch_run, strict=True):
        for key in ("obstacle_pos", "obstacle_label", "d_obstacle", "d_obstacle_surface", "collision_obstacle",
                    "reward_obstacle", "tcp_pos"):
            torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=1e-5)


def test_the_side_camera_sees_height_and_every_shape_is_drawn(clutter_cameras):
    env = VisAvoidObservation(clutter_cameras, "visual")
    base = env.unwrapped
    assert base.camera_names == [CAMERAS["top"], CAMERAS["side"]]
    spread = [[0.3, 0.35, 0.55], [0.35, -0.4, 0.5], [-0.3, 0.4, 0.6]]
    rows = {}
    for z in (0.45, 0.85):
        options = dict(OPEN_VIEW, obstacle_pos=[[x, y, z] for x, y, _ in spread], obstacle_shapes=OBSTACLE_SHAPES)
        obs, info = env.reset(seed=0, options=options)
        raw = obs_raw = base.get_obs(unflattened=True)["sensor_data"]
        for view in (0, 1):
            image = obs["image"][0, view]
            assert (image == GREY["arm"]).sum() > 10
            seg = raw[base.camera_names[view]]["segmentation"][0, ..., 0]
            for k, slot in enumerate(base.obstacle_actors):  # slot k draws OBSTACLE_SHAPES[k]; the others are parked
                for name, actor in slot.items():
                    seen = int((seg == int(actor.per_scene_id[0])).sum())
                    if name == OBSTACLE_SHAPES[k] and view == 0:
                        assert seen > 3, (k, name)
                    elif name != OBSTACLE_SHAPES[k]:
                        assert seen == 0, (k, name)
        side = obs["image"][0, 1] == GREY["obstacle"]
        rows[z] = side.nonzero()[:, 0].float().mean()
        del obs_raw
    assert rows[0.85] < rows[0.45] - 5  # image up is +z: higher obstacles higher in the side view
    # a reconfiguration (new sizes, new actors) keeps the segmentation's grey levels
    obs, _ = env.reset(seed=1, options=dict(options, reconfigure=True))
    assert all((obs["image"][0, view] == GREY["obstacle"]).sum() > 3 for view in (0, 1))


def test_each_obstacles_visible_pixels_are_reported_over_every_camera(clutter_cameras):
    """info["obstacle_visible_px"]: each obstacle's own pixels over both cameras (what occlusion is measured by); they
    add up to the obstacle class's pixels of the image; an obstacle under the floor shows none."""
    env = VisAvoidObservation(clutter_cameras, "visual")
    base = env.unwrapped
    centres = [[0.3, 0.35, 0.55], [0.35, -0.4, 0.5], [-0.3, 0.4, -0.5]]
    obs, info = env.reset(seed=0, options=dict(OPEN_VIEW, obstacle_pos=centres, obstacle_shapes=OBSTACLE_SHAPES))
    raw = base.get_obs(unflattened=True)["sensor_data"]
    own = [sum(int((raw[camera]["segmentation"][0, ..., 0] == int(slot[OBSTACLE_SHAPES[k]].per_scene_id[0])).sum())
               for camera in base.camera_names) for k, slot in enumerate(base.obstacle_actors)]
    assert info["obstacle_visible_px"].tolist() == [own] and own[0] > 3 and own[1] > 3 and own[2] == 0
    assert int(info["obstacle_visible_px"].sum()) == int((obs["image"] == GREY["obstacle"]).sum())
    for _ in range(3):  # each step's info describes the observation it returns
        obs, _, _, _, info = env.step(torch.zeros(1, 6))
        assert int(info["obstacle_visible_px"].sum()) == int((obs["image"] == GREY["obstacle"]).sum())


def test_instance_segmentation_gives_each_obstacle_its_level_in_the_label_order(clutter_cameras):
    """With instance_segmentation every obstacle's pixels carry its own level (spec.obstacle_levels), the first of the
    label's order (nearest to the start tool point) 85; the pixels drawn are the class image's, the arm's unchanged."""
    base = clutter_cameras.unwrapped
    classes = VisAvoidObservation(clutter_cameras, "visual")
    instances = VisAvoidObservation(gym.make(CLUTTER_TASK_ID, obs_mode="segmentation", camera_views=("top", "side"),
                                             instance_segmentation=True), "visual")
    try:
        centres = [[0.3, 0.35, 0.55], [0.35, -0.4, 0.5], [-0.3, 0.4, 0.6]]
        # reconfigure: both scenes draw their sizes from the seed (the shared fixture's may have been redrawn before)
        options = dict(OPEN_VIEW, obstacle_pos=centres, obstacle_shapes=OBSTACLE_SHAPES, reconfigure=True)
        for order in ([0, 1, 2], [2, 0, 1]):  # the same obstacles, their slots in another order
            options["obstacle_pos"] = [centres[k] for k in order]
            a = classes.reset(seed=0, options=options)[0]["image"]
            b, info = instances.reset(seed=0, options=options)
            image = b["image"]
            assert torch.equal(image == GREY["arm"], a == GREY["arm"]) and torch.equal(image > 0, a > 0)
            inst = instances.unwrapped
            rank = label_order(inst._obstacle_pos)[0].argsort().tolist()
            for slot, px in enumerate(info["obstacle_visible_px"][0].tolist()):
                assert px > 3 and int((image == obstacle_levels(K)[rank[slot]]).sum()) == px
            assert obstacle_levels(K) == (GREY["obstacle"], 130, 175)
            assert int(obstacle_pixels(image).sum()) == int(info["obstacle_visible_px"].sum())  # what evaluation counts
        assert base.config.instance_segmentation is False
    finally:
        instances.close()
    with pytest.raises(ValueError, match="leave them 0 with instance_segmentation=True"):
        TaskConfig(instance_segmentation=True, segmentation_speckle=0.01)


def test_the_batch_carries_a_variant():
    """make_vec_env(env_id=...): the task's own spaces; each row's sizes come from its own first seed."""
    from ms_visavoid.vector import make_vec_env

    envs = make_vec_env(2, "scalar", seed=3, env_id=CLUTTER_TASK_ID)
    try:
        assert envs.single_observation_space.shape == (D + 23,)
        obs, info = envs.reset()
        assert obs.shape == (2, D + 23) and info["obstacle_pos"].shape == (2, K, 3)
        sizes = [env.unwrapped._built_half_extents for env in envs.local.envs]
        assert not torch.equal(sizes[0], sizes[1])
        for _ in range(30):
            obs, _, _, _, info = envs.step(torch.rand(2, 6) * 2 - 1)
            torch.testing.assert_close(info["obstacle_label"], obs[:, :D])  # the label of the returned observation
        assert info["final_info"]["obstacle_label"].shape == (2, D)
    finally:
        envs.close()


def test_review_shows_every_obstacle_with_its_shape_and_every_camera(tmp_path, clutter_cameras):
    from ms_visavoid.tools.evaluation import evaluate
    from ms_visavoid.tools.viz import EpisodeRecorder
    from ms_visavoid.vector import make_vec_env
    from tests.test_viz import read_rrd

    views = ("top", "side")
    envs = make_vec_env(1, "visual", seed=0, env_id=CLUTTER_TASK_ID, task_kwargs=dict(camera_views=views))
    path = tmp_path / "clutter.rrd"
    try:
        with EpisodeRecorder(path, camera_views=views) as recorder:
            result = evaluate(NaivePolicy("visual"), envs, 2, recorder=recorder, seed=0)
    finally:
        envs.close()
    data = read_rrd(path)
    lengths = [r["length"] for r in result["records"]]
    for entity in ("/camera/segmentation", "/camera/segmentation_side"):
        images = np.array([r["SegmentationImage:buffer"][0] for r in data[entity]], dtype=np.uint8)
        assert images.shape == (sum(lengths), 64 * 64) and {85, 255} <= set(np.unique(images))
    fields = {"/world/obstacle": "Ellipsoids3D:centers", "/world/obstacle_box": "Boxes3D:centers",
              "/world/obstacle_capsule": "Capsules3D:translations"}
    assert set(fields) <= set(data)  # seeds 0 and 1 draw every shape between them
    for start in (0, lengths[0]):  # each episode's three obstacles, at its first step, over the shapes' entities
        counts = [len(r[field] or []) for entity, field in fields.items() for r in data[entity] if r["step"] == start]
        assert sum(counts) == K
    for r in data["/world/obstacle_capsule"]:
        for length, radius in zip(r["Capsules3D:lengths"] or [], r["Capsules3D:radii"] or [], strict=True):
            assert 2 * LO - 1e-6 <= length <= 2 * HI + 1e-6 and LO - 1e-6 <= radius <= HI + 1e-6


@pytest.mark.slow
def test_workers_carry_a_variant_as_in_process():
    """The clutter task through worker processes: the workers' observation space, the same rollout as in-process."""
    from ms_visavoid.vector import make_vec_env

    def run(envs):
        obs, _ = envs.reset()
        trace = [obs.clone()]
        gen = torch.Generator().manual_seed(0)
        for _ in range(40):
            obs, reward, _, _, info = envs.step(torch.rand(3, 6, generator=gen) * 2 - 1)
            trace += [obs.clone(), reward.clone(), info["obstacle_label"].clone()]
        envs.close()
        return envs.single_observation_space, trace

    space_a, a = run(make_vec_env(3, "scalar", seed=11, env_id=CLUTTER_TASK_ID))
    space_b, b = run(make_vec_env(3, "scalar", seed=11, num_workers=2, env_id=CLUTTER_TASK_ID))
    assert space_a == space_b and space_a.shape == (D + 23,)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)


def test_the_two_camera_clutter_variant_plays_the_clutter_scenes(clutter, clutter_cameras):
    """Its cameras draw nothing from the scene's random numbers: a seed gives the clutter variant's scene, so the
    privileged baselines (random, naive, detour, expert) of one are the other's, and the students of both play the same
    episodes. (``clutter_cameras`` keeps the renderer started.)"""
    both = gym.make(CLUTTER_TWO_CAMERA_TASK_ID, obs_mode="segmentation")
    try:
        for seed in (0, 7, 1_000_000_000):
            _, ours = both.reset(seed=seed, options=dict(reconfigure=True))
            _, theirs = clutter.reset(seed=seed, options=dict(reconfigure=True))
            for key in ("obstacle_label", "obstacle_half_extents", "target_pos"):
                torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=0)
    finally:
        both.close()
