"""Demonstrations of a policy (the expert by default) in ManiSkill's trajectory format.

    python -m ms_visavoid.tools.demos --policy expert --episodes 1000 --seed 0 --out demos
    python -m ms_visavoid.tools.replay_trajectory --traj-path demos/expert.h5 --use-env-states -o segmentation --save-traj

(installed: ``ms-visavoid-demos ...``, ``ms-visavoid-replay ...``).

The first writes ``OUT/expert.h5`` and ``OUT/expert.json`` with ManiSkill's ``RecordEpisode`` (state-based:
``obs_mode="state_dict"``, environment states recorded), keeping the successful episodes only unless
``--keep-failures``. Attempt k is reset with seed ``seed + k``, so the scenes are the task's own and a replay
resets them again from the seed (on a variant whose obstacle sizes are drawn, every attempt is a full reset, a
reconfiguration, as ``ms_visavoid.vector``'s first reset of a row: the sizes come from the seed too). The second is
ManiSkill's own ``replay_trajectory`` with this package's task
registered: it converts the file into any observation mode, the segmentation camera included.

The files, as ManiSkill writes them (its documentation: "Demonstrations"):

- ``expert.h5``: one group ``traj_{id}`` per kept episode, with ``actions`` (T, 6) float32 (the
  ``pd_ee_target_delta_pose`` actions in [-1, 1]), ``env_states`` (T + 1 states: the arm's joint positions and
  velocities, the obstacle's and the target's poses), ``obs`` (T + 1 observations of ``state_dict``),
  ``rewards`` (T,), ``terminated``, ``truncated``, ``success``, ``fail`` (T,) bool;
- ``expert.json``: ``env_info`` (``env_id``: "Gen3ReachAvoid-v1" or ``--env-id``'s variant, ``env_kwargs``,
  ``max_episode_steps`` 250),
  ``source_type``, ``source_desc``, and ``episodes``: per episode ``episode_id``, ``episode_seed``, ``reset_kwargs``,
  ``control_mode``, ``elapsed_steps``, ``success``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import torch
import tyro
from mani_skill.utils.wrappers.record import RecordEpisode
from tqdm import tqdm

from ms_visavoid.policies import load_policy
from ms_visavoid.spec import TASK_ID, check_task_id
from ms_visavoid.task.wrappers import VisAvoidObservation
from ms_visavoid.tools.cli import run_command_line


@dataclass
class Args:
    policy: str = "expert"
    """the policy that acts: expert, naive, naive-align, random, or a scalar model's .pt (it reads the scalar
    observation; the file is named after it: OUT/{policy}.h5)"""
    episodes: int = 100
    """episodes to keep (successful ones unless --keep-failures)"""
    seed: int = 0
    """attempt k is reset with seed + k"""
    out: Path = Path("demos")
    """the folder of the .h5 and .json files"""
    keep_failures: bool = False
    """keep every episode, failed ones included"""
    max_attempts: int | None = None
    """stop after this many episodes even if fewer were kept (default: 2 * episodes + 10)"""
    env_id: str = TASK_ID
    """the task: Gen3ReachAvoid-v1 or a registered variant (ms_visavoid.spec.VARIANTS); the policy reads its scalar
    observation (the expert: every obstacle of the variant's label)"""


def record(args: Args) -> dict:
    """Play and record until ``args.episodes`` are kept; returns counts, the files and the wall time."""
    if args.episodes < 1 or args.seed < 0:
        raise ValueError(f"--episodes must be >= 1 and --seed >= 0, got {args.episodes} and {args.seed}")
    check_task_id(args.env_id, "--env-id")
    policy = load_policy(args.policy, model="scalar", seed=args.seed, env_id=args.env_id)
    if policy.model != "scalar":
        raise ValueError(f"{args.policy} reads the {policy.model} observation; demonstrations are recorded from the "
                         "scalar one (the expert, naive, random or a scalar model)")
    name = "expert" if args.policy == "expert" else Path(args.policy).stem
    max_attempts = args.max_attempts or 2 * args.episodes + 10
    # no render_backend given: the file's env_kwargs must let replay_trajectory render the camera modes
    env = gym.make(args.env_id, obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")
    reset_options = dict(reconfigure=True) if env.unwrapped.obstacle_size_range is not None else None
    env = RecordEpisode(env, str(args.out), trajectory_name=name, save_video=False, save_on_reset=False,
                        source_type="motionplanning" if args.policy == "expert" else "rl",
                        source_desc=f"ms_visavoid.tools.demos --policy {args.policy} --seed {args.seed}: "
                                    f"{'every episode' if args.keep_failures else 'successful episodes only'}")
    scalar = VisAvoidObservation(env, "scalar")
    kept = attempts = successes = 0
    start = time.time()
    try:
        with tqdm(total=args.episodes, unit="episode", desc=f"recording {name}") as bar:
            while kept < args.episodes and attempts < max_attempts:
                obs, _ = scalar.reset(seed=args.seed + attempts, options=reset_options)
                attempts += 1
                done = False
                while not done:
                    with torch.no_grad():
                        action = policy(obs)
                    obs, _, terminated, truncated, info = scalar.step(action)
                    done = bool(terminated[0] | truncated[0])
                success = bool(info["success"][0])
                successes += success
                keep = success or args.keep_failures
                env.flush_trajectory(save=keep)
                kept += keep
                bar.update(int(keep))
                bar.set_postfix(attempts=attempts, success=f"{successes / attempts:.1%}")
    finally:
        scalar.close()
    out = {"kept": kept, "attempts": attempts, "successes": successes, "h5": str(args.out / f"{name}.h5"),
           "json": str(args.out / f"{name}.json"), "wall_time_s": time.time() - start}
    size = sum(Path(out[k]).stat().st_size for k in ("h5", "json")) / 1e6
    print(f"kept {kept} of {attempts} episodes ({successes} successful) in {out['wall_time_s']:.0f} s: "
          f"{out['h5']}, {out['json']} ({size:.2f} MB)")
    if kept < args.episodes:
        print(f"warning: only {kept} of the {args.episodes} episodes asked for were kept in {attempts} attempts "
              "(--max-attempts)")
    return out


def cli() -> None:
    """``python -m ms_visavoid.tools.demos`` and the console script ``ms-visavoid-demos``."""
    run_command_line(lambda: record(tyro.cli(Args)), "ms_visavoid.tools.demos")


if __name__ == "__main__":
    cli()
