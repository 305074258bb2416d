"""ManiSkill's ``replay_trajectory`` with this package's task registered (ManiSkill's own calls ``gym.make`` of the
file's env id without importing ms_visavoid). Same arguments as ManiSkill's:

    python -m ms_visavoid.tools.replay_trajectory --traj-path demos/expert.h5 --use-env-states -o segmentation --save-traj
    ms-visavoid-replay --traj-path demos/expert.h5 --use-env-states -o segmentation --save-traj   # installed

writes ``demos/expert.state_dict.pd_ee_target_delta_pose.physx_cpu.h5``-style files next to the input, with the
observations of the chosen mode (``-o segmentation``: the policy camera's segmentation, as the visual model sees it).
The replayed rewards are saved too (``--record-rewards`` is on unless ``--no-record-rewards``), in the task's default
reward (``"dense"``, as recorded) unless ``--reward-mode`` says otherwise.

With ``--use-env-states --save-traj`` on a CPU backend, ManiSkill 3.0.1 saves the recording's second state in place
of the first (``replay_cpu_sim`` drops the first state before it writes "the first" over the reset's); this tool writes
the first state back, the one the replay set, so that every saved state is the recorded one.
"""

import multiprocessing as mp
import sys

import h5py
import numpy as np
from mani_skill.trajectory import replay_trajectory as maniskill_replay

import ms_visavoid  # noqa: F401  (registers Gen3ReachAvoid-v1 and kinova_gen3, here and in spawned workers)

_maniskill_main = maniskill_replay._main


def restore_first_states(traj_path: str, replayed_path: str) -> int:
    """Write each replayed trajectory's first env state from the recording it replays (matched by its actions);
    returns how many were written."""
    fixed = 0
    with h5py.File(traj_path, "r") as source, h5py.File(replayed_path, "r+") as replayed:
        recordings = [source[name] for name in source if "env_states" in source[name]]
        for name in replayed:
            group = replayed[name]
            if "env_states" not in group:
                continue
            actions = group["actions"][()]
            match = next((r for r in recordings if r["actions"].shape == actions.shape
                          and np.array_equal(r["actions"][()], actions)), None)
            if match is None:
                continue

            def copy_first(src, dst):
                for key in dst:
                    if isinstance(dst[key], h5py.Group):
                        copy_first(src[key], dst[key])
                    else:
                        dst[key][0] = src[key][0]

            copy_first(match["env_states"], group["env_states"])
            fixed += 1
    return fixed


def _main(args, use_cpu_backend=True, *rest, **kwargs):
    output_h5_path, result = _maniskill_main(args, use_cpu_backend, *rest, **kwargs)
    if output_h5_path is not None and use_cpu_backend and args.use_env_states and args.save_traj:
        restore_first_states(args.traj_path, output_h5_path)
    return output_h5_path, result


maniskill_replay._main = _main  # ManiSkill's main (and its worker processes, which import this module) call it


def cli(argv: list[str] | None = None) -> None:
    """``python -m ms_visavoid.tools.replay_trajectory`` and the console script ``ms-visavoid-replay``."""
    mp.set_start_method("spawn")
    argv = sys.argv[1:] if argv is None else list(argv)
    if not any(a in ("--record-rewards", "--no-record-rewards") or a.startswith("--record-rewards=") for a in argv):
        argv.append("--record-rewards")
    maniskill_replay.main(maniskill_replay.parse_args(argv))


if __name__ == "__main__":
    cli()
