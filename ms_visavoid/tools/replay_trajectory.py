"""ManiSkill's ``replay_trajectory`` with this package's task registered (ManiSkill's own calls ``gym.make`` of the
file's env id without importing ms_visavoid). Same arguments as ManiSkill's:

    python -m ms_visavoid.tools.replay_trajectory --traj-path demos/expert.h5 --use-env-states -o segmentation --save-traj

writes ``demos/expert.state_dict.pd_ee_target_delta_pose.physx_cpu.h5``-style files next to the input, with the
observations of the chosen mode (``-o segmentation``: the policy camera's segmentation, as the visual model sees it).
"""

import multiprocessing as mp

from mani_skill.trajectory.replay_trajectory import main, parse_args

import ms_visavoid  # noqa: F401  (registers Gen3ReachAvoid-v1 and kinova_gen3, here and in spawned workers)


def cli() -> None:
    """``python -m ms_visavoid.tools.replay_trajectory`` and the console script ``ms-visavoid-replay``."""
    mp.set_start_method("spawn")
    main(parse_args())


if __name__ == "__main__":
    cli()
