"""The observation spec: what a task is and what it observes, known without a simulator.

``variants`` (the registered ids and ``TaskConfig``, every task argument with its default and check), ``state`` (the
23-value agent state by name, the image's grey levels) and ``label`` (the obstacle label's layout, encoding and
parsing, the obstacle record). Imports numpy, torch, gymnasium and ``ms_visavoid.robot.constants`` only; everything
else in the package reads states, labels and task arguments through it.
"""

from ms_visavoid.spec.label import OBSTACLE_SHAPES, SPHERE_RADIUS, LabelLayout, Obstacles, label_order, match_obstacles
from ms_visavoid.spec.state import (
    DEPTH_UNIT_MM,
    GREY,
    MODELS,
    REQUIRED_OBS_MODE,
    STATE_DIM,
    STATE_FIELDS,
    STATE_JOINTS,
    STATE_SLICES,
    AgentState,
    canonical_quaternion,
    encode_depth,
    obstacle_levels,
    obstacle_pixels,
    state_from_poses,
    state_of,
)
from ms_visavoid.spec.variants import (
    CAMERA_POSES,
    CAMERAS,
    CLUTTER_DEPTH_TASK_ID,
    CLUTTER_INSTANCE_DEPTH_TASK_ID,
    CLUTTER_TASK_ID,
    CLUTTER_TWO_CAMERA_TASK_ID,
    DEPTH_TASK_ID,
    MAX_EPISODE_STEPS,
    RANDOMIZED_DEPTH_TASK_ID,
    RANDOMIZED_TASK_ID,
    SUPPORTED_ROBOTS,
    TASK_ID,
    TWO_CAMERA_TASK_ID,
    VARIANTS,
    TaskConfig,
    check_task_id,
    single_observation_space,
    task_config,
)

__all__ = [
    "OBSTACLE_SHAPES", "SPHERE_RADIUS", "LabelLayout", "Obstacles", "label_order", "match_obstacles", "DEPTH_UNIT_MM",
    "GREY", "MODELS", "REQUIRED_OBS_MODE", "STATE_DIM", "STATE_FIELDS", "STATE_JOINTS", "STATE_SLICES", "AgentState",
    "canonical_quaternion", "encode_depth", "obstacle_levels", "obstacle_pixels", "state_from_poses", "state_of",
    "CAMERA_POSES", "CAMERAS", "CLUTTER_DEPTH_TASK_ID", "CLUTTER_INSTANCE_DEPTH_TASK_ID", "CLUTTER_TASK_ID",
    "CLUTTER_TWO_CAMERA_TASK_ID", "DEPTH_TASK_ID", "MAX_EPISODE_STEPS", "RANDOMIZED_DEPTH_TASK_ID",
    "RANDOMIZED_TASK_ID", "SUPPORTED_ROBOTS", "TASK_ID", "TWO_CAMERA_TASK_ID", "VARIANTS", "TaskConfig",
    "check_task_id", "single_observation_space", "task_config",
]
