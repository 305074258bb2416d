"""The registered tasks and their arguments: ``TaskConfig`` owns every task argument (its default, its check) and
``VARIANTS`` names the registered ids, each a set of arguments over the defaults. What a task observes (the label's
layout, the cameras, the observation spaces) follows from its config, so it is known without building the task.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from ms_visavoid.spec.label import OBSTACLE_SHAPES, SPHERE_RADIUS, LabelLayout
from ms_visavoid.spec.state import REQUIRED_OBS_MODE, STATE_DIM

TASK_ID = "Gen3ReachAvoid-v1"
CLUTTER_TASK_ID = "Gen3ReachAvoidClutter-v1"
TWO_CAMERA_TASK_ID = "Gen3ReachAvoidTwoCam-v1"
RANDOMIZED_TASK_ID = "Gen3ReachAvoidRandomized-v1"
RANDOMIZED_DEPTH_TASK_ID = "Gen3ReachAvoidRandomizedDepth-v1"
CLUTTER_TWO_CAMERA_TASK_ID = "Gen3ReachAvoidClutterTwoCam-v1"
DEPTH_TASK_ID = "Gen3ReachAvoidDepth-v1"
CLUTTER_DEPTH_TASK_ID = "Gen3ReachAvoidClutterDepth-v1"
CLUTTER_INSTANCE_DEPTH_TASK_ID = "Gen3ReachAvoidClutterInstanceDepth-v1"
MAX_EPISODE_STEPS = 250
SUPPORTED_ROBOTS = ("kinova_gen3",)

CAMERAS = {"top": "policy_camera", "side": "side_camera"}
"""``camera_views`` entry -> ManiSkill sensor name (``obs["sensor_data"][name]``)."""
CAMERA_POSES = {
    "top": dict(eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0), up=(1.0, 0.0, 0.0), fov_deg=60.0),
    "side": dict(eye=(0.25, -0.98, 0.55), target=(0.25, 0.0, 0.55), up=(0.0, 0.0, 1.0), fov_deg=90.0),
}
"""Each view's camera (sub-scene frame, m; vertical field of view in degrees): top, 2 m above the base looking straight
down, image up +x (the dissertation's); side, just inside the -y wall at mid height looking along +y, image up +z."""
CAMERA_NEAR, CAMERA_FAR = 0.01, 2.5


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Every argument of the task beyond ManiSkill's, with its default (the dissertation's task) and its check; see the
    Arguments table of ``Gen3ReachAvoidEnv``. Sequences are stored as tuples, sizes as floats."""

    robot_uids: str = "kinova_gen3"
    num_obstacles: int = 1
    obstacle_radius: float = SPHERE_RADIUS
    obstacle_shapes: tuple[str, ...] = ("sphere",)
    obstacle_size_range: tuple[float, float] | None = None
    obstacle_size_per_episode: bool = False
    camera_views: tuple[str, ...] = ("top",)
    camera_depth: bool = False
    instance_segmentation: bool = False
    success_distance: float = 0.10
    max_decoupling: float = 0.3
    decoupling_deadband: float = 0.02
    c_target: float = 10.0
    c_obstacle: float = 1.0
    c_decoupling: float = 1.0
    huber_delta: float = 0.5
    d_ref: float = 0.2
    obstacle_power: float = 8.0
    success_reward: float = 20.0
    collision_reward: float = -15.0
    camera_size: int = 64
    camera_offset_cm: tuple[float, float] = (0.0, 0.0)
    camera_tilt_deg: tuple[float, float] = (0.0, 0.0)
    camera_fov_deg: tuple[float, float] = (0.0, 0.0)
    segmentation_boundary_px: tuple[int, int] = (0, 0)
    segmentation_speckle: float = 0.0
    segmentation_drop: float = 0.0
    segmentation_patch: float = 0.0
    joint_noise_deg: float = 0.0
    tool_noise_mm: float = 0.0
    depth_noise_cm: float = 0.0
    depth_hole: float = 0.0
    action_latency: tuple[int, int] = (0, 0)
    gap_probability: float = 1.0

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        if self.robot_uids not in SUPPORTED_ROBOTS:
            raise ValueError(f"{TASK_ID}: robot_uids={self.robot_uids!r} is not supported; the task is built for "
                             f"{' or '.join(map(repr, SUPPORTED_ROBOTS))} (leave robot_uids out).")
        if (self.num_obstacles < 0 or self.obstacle_radius <= 0 or self.success_distance <= 0
                or self.max_decoupling <= 0):
            raise ValueError(
                f"{TASK_ID}: num_obstacles must be >= 0 and obstacle_radius, success_distance, max_decoupling > 0; "
                f"got {self.num_obstacles}, {self.obstacle_radius}, {self.success_distance}, {self.max_decoupling}."
            )
        shapes = (self.obstacle_shapes,) if isinstance(self.obstacle_shapes, str) else tuple(self.obstacle_shapes)
        if not shapes or len(set(shapes)) != len(shapes) or not set(shapes) <= set(OBSTACLE_SHAPES):
            raise ValueError(f"{TASK_ID}: obstacle_shapes must be distinct names of {OBSTACLE_SHAPES}, "
                             f"got {self.obstacle_shapes!r}.")
        put("obstacle_shapes", shapes)
        if self.obstacle_size_range is not None:
            lo, hi = (float(v) for v in self.obstacle_size_range)
            if not 0 < lo <= hi:
                raise ValueError(f"{TASK_ID}: obstacle_size_range must be (lo, hi) with 0 < lo <= hi, "
                                 f"got {self.obstacle_size_range!r}.")
            put("obstacle_size_range", (lo, hi))
        views = (self.camera_views,) if isinstance(self.camera_views, str) else tuple(self.camera_views)
        if not views or len(set(views)) != len(views) or not set(views) <= set(CAMERAS):
            raise ValueError(f"{TASK_ID}: camera_views must be distinct names of {tuple(CAMERAS)}, "
                             f"got {self.camera_views!r}.")
        put("camera_views", views)
        if not isinstance(self.camera_depth, (bool, np.bool_)):
            raise ValueError(f"{TASK_ID}: camera_depth must be True or False, got {self.camera_depth!r}.")
        put("camera_depth", bool(self.camera_depth))
        if not isinstance(self.instance_segmentation, (bool, np.bool_)):
            raise ValueError(f"{TASK_ID}: instance_segmentation must be True or False, "
                             f"got {self.instance_segmentation!r}.")
        put("instance_segmentation", bool(self.instance_segmentation))
        if not isinstance(self.obstacle_size_per_episode, (bool, np.bool_)):
            raise ValueError(f"{TASK_ID}: obstacle_size_per_episode must be True or False, "
                             f"got {self.obstacle_size_per_episode!r}.")
        put("obstacle_size_per_episode", bool(self.obstacle_size_per_episode))
        check_reality_gap(self, put)
        put("num_obstacles", int(self.num_obstacles))
        put("camera_size", int(self.camera_size))
        for f in dataclasses.fields(self):
            if f.type == "float":
                put(f.name, float(getattr(self, f.name)))

    @classmethod
    def partition(cls, kwargs: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """``kwargs`` split into the task's own arguments and the rest (ManiSkill's), unchecked."""
        own = {f.name for f in dataclasses.fields(cls)}
        return {k: v for k, v in kwargs.items() if k in own}, {k: v for k, v in kwargs.items() if k not in own}

    @classmethod
    def split(cls, kwargs: dict[str, Any]) -> tuple[TaskConfig, dict[str, Any]]:
        """The task's own arguments of ``kwargs`` as a config, and the rest (ManiSkill's)."""
        own, rest = cls.partition(kwargs)
        return cls(**own), rest

    @property
    def sizes_per_episode(self) -> bool:
        """Whether every reset draws the obstacle sizes (``obstacle_size_per_episode`` with a size range)."""
        return self.obstacle_size_per_episode and self.obstacle_size_range is not None

    @property
    def label_layout(self) -> LabelLayout:
        """The layout of ``obstacle_label``."""
        return LabelLayout(self.num_obstacles, self.obstacle_shapes,
                           self.obstacle_size_range is not None or len(self.obstacle_shapes) > 1, self.obstacle_radius)

    @property
    def spheres_only(self) -> bool:
        """Every obstacle is a sphere (the dissertation's shape)."""
        return self.obstacle_shapes == ("sphere",)

    @property
    def dissertation_obstacles(self) -> bool:
        """Every obstacle is a sphere of ``obstacle_radius``: d_obstacle is then computed as the centre distance."""
        return self.spheres_only and self.obstacle_size_range is None

    @property
    def camera_randomized(self) -> bool:
        """Whether the cameras' poses are drawn per episode (``camera_offset_cm`` or ``camera_tilt_deg`` not 0)."""
        return self.camera_offset_cm[1] > 0 or self.camera_tilt_deg[1] > 0

    @property
    def observation_noise(self) -> bool:
        """Whether the policy's observation is disturbed (a segmentation, proprioception or depth argument not 0)."""
        return (self.segmentation_boundary_px != (0, 0) or self.joint_noise_deg > 0 or self.tool_noise_mm > 0
                or max(self.segmentation_speckle, self.segmentation_drop, self.segmentation_patch) > 0
                or self.depth_noise)

    @property
    def depth_noise(self) -> bool:
        """Whether the depth image is disturbed (``depth_noise_cm`` or ``depth_hole`` not 0)."""
        return self.depth_noise_cm > 0 or self.depth_hole > 0

    @property
    def camera_names(self) -> list[str]:
        """The ManiSkill sensor names of ``camera_views``, in image channel order."""
        return [CAMERAS[view] for view in self.camera_views]

    def obs_mode(self, model: str) -> str:
        """The ManiSkill ``obs_mode`` the ``model`` kind of observation is made from (``VisAvoidObservation``)."""
        if model not in REQUIRED_OBS_MODE:
            raise ValueError(f"model must be 'visual' or 'scalar', got {model!r}.")
        return "depth+segmentation" if model == "visual" and self.camera_depth else REQUIRED_OBS_MODE[model]

    def observation_space(self, model: str) -> gym.Space:
        """One environment's observation space of the ``model`` kind ("visual": image (+ depth) + 23 values; "scalar":
        label + 23 values)."""
        return single_observation_space(model, self.camera_size, len(self.camera_views), self.label_layout.dim,
                                        depth=self.camera_depth)


GAP_RANGES = {"camera_offset_cm": (0.0, float), "camera_tilt_deg": (0.0, float), "camera_fov_deg": (-30.0, float),
              "segmentation_boundary_px": (-16, int), "action_latency": (0, int)}
"""The reality-gap arguments that are (lo, hi) ranges: the least lo each admits, and the type of its values."""
GAP_PROBABILITIES = ("segmentation_speckle", "segmentation_drop", "segmentation_patch", "depth_hole")


def check_reality_gap(config: TaskConfig, put) -> None:
    """Check and normalise the reality-gap arguments (``ms_visavoid.task.reality_gap``): one ValueError line naming the
    argument and what it admits."""
    for name, (least, kind) in GAP_RANGES.items():
        value = getattr(config, name)
        try:
            lo, hi = (kind(v) for v in value)
            exact = all(kind(v) == v for v in value)
        except (TypeError, ValueError):
            lo, hi, exact = 0, -1, False
        if not exact or not least <= lo <= hi:
            raise ValueError(f"{TASK_ID}: {name} must be a range (lo, hi) of {kind.__name__}s with {least} <= lo <= hi, "
                             f"got {value!r}.")
        put(name, (lo, hi))
    for name in GAP_PROBABILITIES:
        if not 0 <= getattr(config, name) <= 1:
            raise ValueError(f"{TASK_ID}: {name} is a probability per step, in [0, 1]; got {getattr(config, name)!r}.")
    if not 0 <= config.gap_probability <= 1:
        raise ValueError(f"{TASK_ID}: gap_probability is a probability per episode, in [0, 1]; "
                         f"got {config.gap_probability!r}.")
    for name in ("joint_noise_deg", "tool_noise_mm", "depth_noise_cm"):
        if not getattr(config, name) >= 0:
            raise ValueError(f"{TASK_ID}: {name} is a standard deviation, >= 0; got {getattr(config, name)!r}.")
    if config.instance_segmentation and (config.segmentation_boundary_px != (0, 0) or config.segmentation_speckle > 0
                                         or config.segmentation_patch > 0):
        raise ValueError(f"{TASK_ID}: segmentation_boundary_px, segmentation_speckle and segmentation_patch disturb the "
                         f"image's three classes and do not model an instance segmenter's errors; leave them 0 with "
                         f"instance_segmentation=True (segmentation_drop works with it).")
    if config.depth_noise and not config.camera_depth:
        raise ValueError(f"{TASK_ID}: depth_noise_cm and depth_hole disturb the depth image, which only camera_depth=True "
                         f"gives; got them without it.")


def single_observation_space(model: str, camera_size: int = 64, num_views: int = 1, obstacle_dim: int = 3,
                             depth: bool = False) -> gym.Space:
    """One environment's observation space for ``model`` ("visual": image of ``num_views`` channels, with ``depth`` a
    depth image of as many, + state; "scalar": ``obstacle_dim`` label values + the 23 state values, 26 by default)."""
    if model == "visual":
        pixels = gym.spaces.Box(0, 255, (num_views, camera_size, camera_size), np.uint8)
        return gym.spaces.Dict(
            image=pixels, **({"depth": pixels} if depth else {}),
            state=gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
        )
    if model == "scalar":
        return gym.spaces.Box(-np.inf, np.inf, (obstacle_dim + STATE_DIM,), np.float32)
    raise ValueError(f"model must be 'visual' or 'scalar', got {model!r}.")


VARIANTS: dict[str, dict[str, Any]] = {
    TASK_ID: {},
    CLUTTER_TASK_ID: dict(num_obstacles=3, obstacle_shapes=("sphere", "box", "capsule"), obstacle_size_range=(0.05, 0.1)),
    TWO_CAMERA_TASK_ID: dict(camera_views=("top", "side")),
}
"""Registered task id -> its arguments beyond ``Gen3ReachAvoid-v1``'s defaults (ManiSkill's ``register_env`` keyword
arguments: ``gym.make(id, ...)`` takes the same arguments, and these as its defaults)."""
VARIANTS[CLUTTER_TWO_CAMERA_TASK_ID] = dict(VARIANTS[CLUTTER_TASK_ID], **VARIANTS[TWO_CAMERA_TASK_ID])
VARIANTS[DEPTH_TASK_ID] = dict(camera_depth=True)
VARIANTS[CLUTTER_DEPTH_TASK_ID] = dict(VARIANTS[CLUTTER_TASK_ID], camera_depth=True)
VARIANTS[CLUTTER_INSTANCE_DEPTH_TASK_ID] = dict(VARIANTS[CLUTTER_DEPTH_TASK_ID], instance_segmentation=True)
"""The clutter scenes seen as an instance segmenter with a depth camera would: each obstacle its own grey level."""
VARIANTS[RANDOMIZED_TASK_ID] = dict(
    camera_offset_cm=(0.0, 2.0), camera_tilt_deg=(0.0, 3.0), camera_fov_deg=(-1.0, 1.0), segmentation_boundary_px=(-1, 1),
    segmentation_speckle=0.001, segmentation_drop=0.02, segmentation_patch=0.02, joint_noise_deg=0.1, tool_noise_mm=1.0,
    action_latency=(0, 1),
)
"""The dissertation's task with a real setup's gap (the ranges are justified in ``ms_visavoid.task.reality_gap``)."""
VARIANTS[RANDOMIZED_DEPTH_TASK_ID] = dict(VARIANTS[RANDOMIZED_TASK_ID], camera_depth=True, depth_noise_cm=1.0,
                                          depth_hole=0.01)
"""The Randomized variant with the top camera's depth, and a stereo depth camera's error on it."""


def check_task_id(env_id: str, option: str = "") -> str:
    """``env_id`` when it is a registered task of this package; otherwise a ValueError that names ``option`` (the
    command-line flag that gave it, e.g. ``--env-id``) and the ids to use."""
    if env_id not in VARIANTS:
        given = f"{option} {env_id!r}" if option else repr(env_id)
        raise ValueError(f"{given} is not a task of this package: use one of {', '.join(VARIANTS)}")
    return env_id


def task_config(env_id: str = TASK_ID, **overrides) -> TaskConfig:
    """The config of the registered task ``env_id`` (with ``overrides``); a ValueError naming the ids otherwise."""
    check_task_id(env_id)
    return TaskConfig(**{**VARIANTS[env_id], **overrides})
