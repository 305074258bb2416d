"""The task: ``Gen3ReachAvoidEnv`` (``env``: the ManiSkill hooks), its scene and draws (``scene``), a step's collisions,
info and reward (``checks``), the dissertation's observation as a wrapper (``wrappers``), the constructor's argument
checks (``arguments``) and the renderer check (``render_check``). May import ``ms_visavoid.spec``,
``ms_visavoid.robot``, ``ms_visavoid.geometry`` and ManiSkill; never the policies or the tools.
"""

from ms_visavoid.spec.variants import (
    CAMERAS,
    CLUTTER_DEPTH_TASK_ID,
    CLUTTER_TASK_ID,
    CLUTTER_TWO_CAMERA_TASK_ID,
    DEPTH_TASK_ID,
    RANDOMIZED_DEPTH_TASK_ID,
    RANDOMIZED_TASK_ID,
    TASK_ID,
    TWO_CAMERA_TASK_ID,
    VARIANTS,
)
from ms_visavoid.task.checks import INFO_KEYS, INFO_SCHEMA
from ms_visavoid.task.env import Gen3ReachAvoidEnv

__all__ = ["CAMERAS", "CLUTTER_DEPTH_TASK_ID", "CLUTTER_TASK_ID", "CLUTTER_TWO_CAMERA_TASK_ID", "DEPTH_TASK_ID",
           "RANDOMIZED_DEPTH_TASK_ID", "RANDOMIZED_TASK_ID",
           "TASK_ID", "TWO_CAMERA_TASK_ID", "VARIANTS",
           "INFO_KEYS", "INFO_SCHEMA", "Gen3ReachAvoidEnv"]
