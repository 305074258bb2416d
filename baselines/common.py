"""What baselines/td3.py and baselines/dagger.py share around their algorithm: the environments, the in-training
evaluation (logged, best.pt when it scores best) and the frame of ``main`` (the command line's errors:
``ms_visavoid.tools.cli``).

The run directory itself (checkpoints, resume, provenance, the log file): ``ms_visavoid.baselines.run_dir``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from ms_visavoid.baselines.run_dir import Means, TrainState, log_line, read_log, save_best
from ms_visavoid.policies import TrainedPolicy
from ms_visavoid.policies.networks import Obs
from ms_visavoid.spec import TASK_ID, LabelLayout
from ms_visavoid.tools.evaluation import PERCEPTION_KEYS, evaluate

EVAL_KEYS = ("success_rate", "episodic_reward", "episodic_reward_std", "episode_length", "fail_rate", "timeout_rate",
             "collision_obstacle_rate", "collision_workspace_rate", "collision_self_rate", "episodes", *PERCEPTION_KEYS)
"""What an in-training evaluation writes to log.jsonl (``evaluate``'s summary, without the per-episode records)."""


def make_envs(args: Any, num_envs: int, seed: int):
    """The training (or in-training evaluation) environments of a td3.py or dagger.py run: a ``VisAvoidVecEnv`` of
    ``args.model`` stepped by ``args.num_workers`` processes, with ``args.num_obstacles``, ``args.gap_probability`` and
    ``args.obstacle_size_per_episode`` where given (None, False or absent: the task's own) on ``args.env_id``."""
    from ms_visavoid.vector import make_vec_env  # the simulator loads only when environments are made

    task_kwargs = {name: getattr(args, name) for name in ("num_obstacles", "gap_probability", "obstacle_size_per_episode")
                   if getattr(args, name, None) not in (None, False)}
    return make_vec_env(num_envs, args.model, seed=seed, num_workers=args.num_workers, task_kwargs=task_kwargs or None,
                        env_id=getattr(args, "env_id", TASK_ID))


def label_layout(args: Any) -> LabelLayout:
    """How a run's task lays out its obstacle label (``args.env_id``, ``args.num_obstacles``; None: the task's own):
    the privileged input of a teacher or critic, and the auxiliary head's output. A ValueError for an unknown task."""
    layout = LabelLayout.of(getattr(args, "env_id", TASK_ID))
    if args.num_obstacles is None or args.num_obstacles == layout.num_obstacles:
        return layout
    return dataclasses.replace(layout, num_obstacles=args.num_obstacles)


FAILED_SCENES_KEPT = 2000
"""``--replay-failed-scenes``: how many of the latest failed scenes (episode seeds) are kept for replay."""


class SceneReplay:
    """``--replay-failed-scenes`` of td3.py and dagger.py: the scenes the learner failed, replayed by the training
    environments (``VisAvoidVecEnv.set_replay_scenes``) with ``probability``. An ended episode that failed (a contact
    or a time-out) adds its seed to ``scenes`` (the run state's list, updated in place, so it is checkpointed; the
    latest ``FAILED_SCENES_KEPT``), a replayed one that succeeded takes it out; the environments get the list when it
    changes, and at the start (a resumed run's list). Probability 0: nothing is tracked or replayed."""

    def __init__(self, envs: Any, probability: float, scenes: list[int]):
        self.envs, self.probability, self.scenes = envs, probability, scenes
        if probability > 0 and scenes:
            envs.set_replay_scenes(scenes, probability)

    def track(self, result: tuple, stats: Means, active: bool = True) -> None:
        """One vector-env step's ``result`` (obs, reward, terminated, truncated, info); ``active``: whether its
        episodes count (td3.py: once the actor acts). Logs the share of ended episodes that were replays
        (``train_replayed``) and the number of scenes kept (``failed_scenes``)."""
        if self.probability == 0 or not active:
            return
        _, _, terminated, truncated, info = result
        ended = torch.as_tensor(terminated | truncated).nonzero().flatten().tolist()
        if ended:  # most steps end no episode: the list is rebuilt only at a step where one did
            self._record(ended, info["final_info"], stats)
        stats.add({"failed_scenes": len(self.scenes)})

    def _record(self, rows: list[int], final: dict, stats: Means) -> None:
        """The ended ``rows``' outcomes (``final``: the step's final_info) on the list; the environments get it when
        it changed."""
        scenes = dict.fromkeys(self.scenes)  # an ordered set, oldest first
        changed = False
        for i in rows:
            seed, success = int(final["episode_seed"][i]), bool(final["success"][i])
            stats.add({"train_replayed": float(seed in scenes)})
            if success and seed in scenes:
                del scenes[seed]
                changed = True
            elif not success and seed not in scenes:
                scenes[seed] = None
                changed = True
        if changed:
            self.scenes[:] = list(scenes)[-FAILED_SCENES_KEPT:]
            self.envs.set_replay_scenes(self.scenes, self.probability)


EnvFn = Callable[[Any, int, int], Any]
"""``env_fn(args, num_envs, seed)``: how ``main`` makes a vector env (``make_envs``; tests pass a fake)."""


@contextmanager
def training_envs(args: Any, env_fn: EnvFn, train_seed: int) -> Iterator[tuple[Any, Any]]:
    """The training environments (``args.num_envs``, seeded ``train_seed``) and the in-training evaluation's
    (min(eval_episodes, num_envs), seeded seed + eval_seed_offset), both closed however the run ends."""
    envs = env_fn(args, args.num_envs, train_seed)
    try:
        eval_envs = env_fn(args, min(args.eval_episodes, args.num_envs), args.seed + args.eval_seed_offset)
        try:
            yield envs, eval_envs
        finally:
            eval_envs.close()
    finally:
        envs.close()


def evaluate_policy(policy_fn: Callable[[Obs], Any], envs: Any, episodes: int, seed: int | None = None) -> dict:
    """``ms_visavoid.tools.evaluation.evaluate`` (the project's one evaluation path: exactly ``episodes`` fixed episodes,
    seeded ``seed .. seed + episodes - 1``) without the per-episode records: what goes into log.jsonl."""
    result = evaluate(policy_fn, envs, episodes, seed=seed)
    return {k: result[k] for k in EVAL_KEYS if k in result}


def evaluate_and_log(args: Any, learner: Any, state: TrainState, rng: np.random.Generator, eval_envs: Any,
                     clock: Callable[[], float] | None = None, **extra: Any) -> dict[str, Any]:
    """The in-training evaluation: ``learner.actor``, deterministic, on ``args.eval_episodes`` fixed episodes (seeded
    seed + eval_seed_offset: the same each time, apart from eval/evaluate.py's), written to log.jsonl as an ``eval``
    line (with ``extra``) and to ``state.eval_history``; best.pt is saved when its mean return is the best so far.
    ``clock()``, where given, is the run's wall time: ``state.wall_time`` is set from it after the evaluation."""
    policy = TrainedPolicy(learner.actor, learner.device, getattr(args, "env_id", TASK_ID))
    result = evaluate_policy(policy, eval_envs, args.eval_episodes,
                             seed=args.seed + args.eval_seed_offset)
    if clock is not None:
        state.wall_time = clock()
    record = {"kind": "eval", "step": state.global_step, "wall_time": state.wall_time, "time": time.time(), **extra,
              **result}
    state.eval_history.append(record)
    state.last_eval_step = state.global_step
    log_line(args.run_dir / "log.jsonl", record)
    if result["episodic_reward"] > state.best_return:
        state.best_return = result["episodic_reward"]
        save_best(args.run_dir, args, learner, state, rng)
    return result


def run_summary(args: Any, learner: Any, state: TrainState) -> dict[str, Any]:
    """What ``main`` returns: the counters, the best return, every evaluation and the log."""
    return {"global_step": state.global_step, "num_updates": learner.num_updates, "best_return": state.best_return,
            "eval_history": state.eval_history, "run_dir": args.run_dir, "log": read_log(args.run_dir / "log.jsonl")}

