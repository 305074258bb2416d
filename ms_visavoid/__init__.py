"""ms_visavoid: visual obstacle avoidance for a Kinova Gen3 arm, as a ManiSkill3 task.

``import ms_visavoid`` registers the robot ``kinova_gen3`` and every task of ``ms_visavoid.spec.VARIANTS``
(``Gen3ReachAvoid-v1`` and its variants); ``gym.make("ms_visavoid:Gen3ReachAvoid-v1")`` imports this package first, so
it works without it.

The package, by folder (imports run down this list; ``spec``, ``robot.constants`` and ``robot.kinematics`` import no
simulator, and ``policies`` imports no simulator either, so a trained policy runs without one):

- ``spec``: what a task is and observes, without a simulator: the task arguments and registered variants, the
  23-value agent state by name, the obstacle label's layout, encoding and parsing;
- ``robot``: the Gen3's constants, its numpy kinematic model, and the ManiSkill agent with its agent-pose controller;
- ``task``: the ManiSkill task (hooks, scene, collision checks, reward) and the dissertation's observation wrapper;
- ``vector``: many tasks in worker processes as one batch (the CPU path), or one GPU batch;
- ``policies``: the networks, checkpoints, the rules, the privileged expert, and ``load_policy`` for every policy;
- ``tools``: evaluation, Rerun review, demonstrations in ManiSkill's format, and their replay;
- ``deploy``: a visual policy beside a real arm (segmentation masks, joints, tool pose, target in; the agent's next pose
  out), with the task controller's own agent update; no simulator.

Without ManiSkill and SAPIEN installed, ``import ms_visavoid`` registers no task but ``spec``, ``robot.constants``,
``robot.kinematics``, ``robot.agent_pose``, ``policies`` and ``deploy`` all work.

Installed inside it from their own folders of the repository, and imported by none of the above: ``baselines``
(training: TD3, DAgger) and ``eval`` (evaluation scripts, comparison, plots, benchmarks; it may import ``baselines``).
"""

from ms_visavoid.spec import TASK_ID, VARIANTS

try:
    from ms_visavoid.robot.agent import KinovaGen3
    from ms_visavoid.task.env import Gen3ReachAvoidEnv
    from ms_visavoid.task.wrappers import VisAvoidObservation
except ModuleNotFoundError as error:  # no simulator installed: spec, policies and deploy still work
    if (error.name or "").partition(".")[0] not in ("sapien", "mani_skill"):
        raise
    _NO_SIMULATOR = f"ms_visavoid's task needs ManiSkill and SAPIEN, which are not installed here ({error})"

    def __getattr__(name: str):
        if name in ("KinovaGen3", "Gen3ReachAvoidEnv", "VisAvoidObservation"):
            raise ImportError(f"ms_visavoid.{name}: {_NO_SIMULATOR}")
        raise AttributeError(f"module 'ms_visavoid' has no attribute {name!r}")

__all__ = ["KinovaGen3", "Gen3ReachAvoidEnv", "TASK_ID", "VARIANTS", "VisAvoidObservation"]
__version__ = "0.1.0"
