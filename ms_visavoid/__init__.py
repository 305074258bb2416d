"""ms_visavoid: visual obstacle avoidance for a Kinova Gen3 arm, as a ManiSkill3 task.

``import ms_visavoid`` registers the robot ``kinova_gen3`` and the task ``Gen3ReachAvoid-v1``;
``gym.make("ms_visavoid:Gen3ReachAvoid-v1")`` imports this package first, so it works without it.
"""

from ms_visavoid.robot import KinovaGen3
from ms_visavoid.task import TASK_ID, Gen3ReachAvoidEnv

__all__ = ["KinovaGen3", "Gen3ReachAvoidEnv", "TASK_ID"]
__version__ = "0.1.0"
