"""DAgger from a privileged teacher into the dissertation's actor: the fast recipe for Gen3ReachAvoid-v1.

Read top to bottom: arguments, the learner (one supervised step), collecting a round, the training loop. The
environments, the in-training evaluation and the frame of ``main`` are td3.py's (``ms_visavoid.baselines.common``),
the checkpoints and resume ``ms_visavoid.baselines.run_dir``.

The student is the dissertation's actor (``ms_visavoid.policies.networks.Actor``; visual: 315,961 parameters, the 64x64
segmentation image and the 23 values; scalar: 74,246 on the 26 values), the same class and checkpoint format as
``baselines/td3.py``, so it loads, evaluates and ships like every policy. At test time it sees only its observation.
While training, every state it visits is labelled by a teacher that reads the true obstacle position
(``info["obstacle_label"]``: the obstacle position, or on a several-obstacle variant every obstacle's position, size
and shape): DAgger (Ross, Gordon and Bagnell, AISTATS 2011). Three teachers (``--teacher``):

- ``detour`` (default): ``ms_visavoid.policies.DetourPolicy``, a closed-loop rule whose action is a continuous
  function of the observed state alone (one detour waypoint beside the obstacle), so equal states get equal labels
  and near states near ones (the switching version's bang-bang labels left its students under it: docs/results.md).
- ``expert``: ``ms_visavoid.policies.expert.ExpertPolicy``, the whole-arm planner, in tracking mode (``track_tolerance``): an
  agent that left the plan cached for its episode by at most that much is steered back onto it, a larger departure is
  replanned. Its labels depend on that plan, not only on the state; with ``same_way`` a replan keeps the way around
  of the scene's plan while that stays safe (one way around per scene, and cheaper labels).

The rounds:

- Before round 0 (``reset_scenes`` > 0): the first observation of that many scenes (environment resets, no steps),
  labelled by the teacher: many obstacle placements for the auxiliary head at the cost of a reset each.
- Round 0: the teacher drives for ``expert_steps`` transitions (all environments together); with ``teacher_noise``
  its executed actions carry N(0, ``teacher_noise``) noise while the stored label stays its clean action (DART).
- Round r >= 1: at every step each environment executes the teacher's action with probability ``beta ** r``, else the
  student's (deterministic, plus N(0, ``noise``); the teacher's with its ``teacher_noise``), for ``round_steps``
  transitions. Every visited observation is
  stored with the teacher's action for it and the obstacle label, in one aggregate dataset (``LabelledStates``).
  With ``replay_failed_scenes`` p > 0, from round 1 a row whose episode ended replays with probability p a scene
  the mixture failed (``ms_visavoid.baselines.common.SceneReplay``), so more of the labels come from those scenes.
- After each round: ``updates`` Adam steps on batches of ``batch_size`` drawn uniformly from everything gathered;
  loss = MSE(actor(obs), expert action) + ``aux_weight`` * MSE(Fc2(Fc1(image)), obstacle label) (visual model:
  the auxiliary head of the dissertation, trained on the true position as in TD3's feature augmentation); the
  learning rate is ``lr``, or with ``lr_final`` falls on a cosine from ``lr`` to it over the run's steps. With
  ``detour_focus`` the action MSE weighs the states where the detour teacher goes around more (``focus_weights``).
- Then an in-training evaluation on ``eval_episodes`` fixed episodes (seeds far from eval/evaluate.py's);
  best.pt keeps the best mean return, latest.pt and replay.npz (the dataset) are written after every round.
- With ``final_updates`` > 0, after the last round: a final fit of that many Adam steps on the whole dataset, the
  learning rate falling on a cosine from ``lr`` to ``final_lr``, evaluated and checkpointed like a round
  (``"final_fit": true`` in its log lines).

Resume: ``--resume`` continues after the last completed round with the saved arguments (a larger
``--total-timesteps`` may be given); the round in flight at a kill is collected again.

    python baselines/dagger.py --model visual --seed 0
    python baselines/dagger.py --model scalar --seed 0 --num-workers 0 --reset-scenes 0
    python eval/evaluate.py --policy runs/dagger_visual_s0/best.pt --episodes 200 --seeds 0

(installed: ``ms-visavoid-dagger ...``, ``ms-visavoid-evaluate ...``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

from ms_visavoid.baselines.common import (
    SceneReplay,
    evaluate_and_log,
    label_layout,
    make_envs,
    run_summary,
    training_envs,
)
from ms_visavoid.baselines.replay import LabelledStates
from ms_visavoid.baselines.run_dir import Means, TrainState, begin_run, log_line, parse_resumable, save_latest, start_state
from ms_visavoid.policies import DetourPolicy, PolicySpec
from ms_visavoid.policies.expert import ExpertPolicy
from ms_visavoid.policies.networks import Actor, Obs, count_parameters, net_kwargs, obs_to
from ms_visavoid.policies.spec import RULES
from ms_visavoid.spec import TASK_ID, LabelLayout, task_config
from ms_visavoid.tools.cli import run_command_line


@dataclass
class Args:
    SCRIPT: ClassVar[str] = "baselines/dagger.py"
    """the script, as its checkpoints name it"""
    model: Literal["visual", "scalar"] = "visual"
    """visual: segmented 64x64 image + 23-value state (the dissertation's CNN actor); scalar: the 26 values"""
    seed: int = 0
    """seed of torch, numpy, python random and the training environments"""
    total_timesteps: int = 160_000
    """labelled transitions to collect, all rounds and environments together"""
    teacher: str = "detour"
    """who labels every state, in the policy grammar of evaluation (ms_visavoid.policies.PolicySpec): "detour" (the detour
    rule, a function of the state), "detour:NAME=VALUE,..." (with other settings: trigger, clearance, lift, band,
    rot_gain, height_weight; the visual recipe's is detour:clearance=0.35,lift=0.5,height_weight=0), "field" or
    "field:NAME=VALUE,..." (the navigation-field rule for several obstacles, a function of the state too) or "expert"
    (the whole-arm planner, tracking its plan)"""
    reset_scenes: int = 20_000
    """scenes whose first observation is labelled before round 0 (a reset each, no steps; 0: none)"""
    expert_steps: int = 16_000
    """transitions of round 0, driven by the teacher alone"""
    round_steps: int = 8_000
    """transitions per later round, driven by the mixture"""
    beta: float = 0.5
    """round r executes the teacher's action with probability beta ** r (round 0: 1)"""
    noise: float = 0.1
    """std of the Gaussian noise on the student's actions while collecting (not on the teacher's)"""
    track_tolerance: float = 0.05
    """teacher expert: it steers an agent back onto its plan within this distance (m), else replans"""
    same_way: bool = False
    """teacher expert: a replan of a scene it has planned goes on around the obstacles the way its plan went while that
    stays safe (``ExpertPolicy(same_way=True)``): one way around per scene, and a few candidates instead of all"""
    teacher_noise: float = 0.0
    """std of Gaussian noise on the teacher's executed actions (its label stays the clean action): the teacher's own
    paths widened into a tube of states it has to recover from (DART, Laskey et al. 2017); 0: none"""
    updates: int = 2_000
    """Adam steps after each round, on the whole aggregate dataset"""
    batch_size: int = 256
    """states per Adam step"""
    lr: float = 1e-3
    """Adam learning rate of the actor (its encoder and auxiliary head included)"""
    lr_final: float | None = None
    """None: a constant --lr; else the learning rate falls from --lr to this on a cosine over the run's Adam steps
    (every round's --updates, as many rounds as --total-timesteps makes)"""
    final_updates: int = 0
    """Adam steps of a final fit after the last round, on the whole aggregate dataset, the learning rate falling on a
    cosine from --lr to --final-lr (0: none); evaluated like a round, so best.pt keeps it only if it scores best"""
    final_lr: float = 1e-5
    """the learning rate at the end of the final fit (--final-updates)"""
    aux_weight: float = 10.0
    """weight of the auxiliary obstacle-position MSE beside the action MSE (visual model)"""
    aux_loss: Literal["ordered", "set"] = "ordered"
    """the auxiliary loss on a several-obstacle label: ordered (MSE against the label's order, nearest to the start
    tool point first) or set (MSE under the best order of the predicted obstacles, ``LabelLayout.set_mse``: the loss
    does not depend on an order the image may not show)"""
    replay_failed_scenes: float = 0.0
    """from round 1: the probability that a training row whose episode ended replays a scene the mixture failed (a
    contact or a time-out; solved there later, it leaves the list) instead of a fresh one, so that the rounds label
    more states of the scenes the student gets wrong (``ms_visavoid.baselines.common.SceneReplay``; 0: all fresh)"""
    detour_focus: float = 0.0
    """teacher detour: the action MSE weighs each state 1 + detour_focus * the teacher's detour weight there (0: going
    straight, 1: to its detour point; DetourPolicy.detour_weight), the weights scaled to mean 1 in each batch (0: every
    state alike): more of the fit where the student has to go around"""
    num_envs: int = 8
    """parallel training environments"""
    num_workers: int = 2
    """CPU worker processes stepping the environments (0: this process)"""
    run_dir: Path | None = None
    """checkpoints and logs; default runs/dagger_{model}_s{seed}"""
    resume: bool = False
    """continue from run_dir/latest.pt and replay.npz, with the saved arguments unless given again"""
    eval_episodes: int = 50
    """episodes per in-training evaluation (after every round)"""
    eval_seed_offset: int = 1_500_000_000
    """evaluations reset with seed + eval_seed_offset: the same episodes each time, not eval/evaluate.py's"""
    scene_seed_offset: int = 500_000_000
    """the reset scenes are seeded seed + scene_seed_offset + k: apart from training's and both evaluations' seeds"""
    buffer_size: int = 200_000
    """capacity of the aggregate dataset in states (the oldest are dropped beyond it)"""
    env_id: str = TASK_ID
    """the task: Gen3ReachAvoid-v1 or a registered variant (ms_visavoid.spec.VARIANTS): Gen3ReachAvoidTwoCam-v1 (the
    visual student sees the top and the side camera), Gen3ReachAvoidClutter-v1 (its auxiliary head and the teacher read
    the label of all three obstacles), Gen3ReachAvoidClutterTwoCam-v1 (both)"""
    num_obstacles: int | None = None
    """obstacles per scene (None: the task's own)"""
    obstacle_size_per_episode: bool = False
    """the task's obstacle_size_per_episode (a task with a size range): every episode and reset scene draws its obstacle
    sizes (no rebuild: reset scenes cost a reset, not a reconfiguration), not each environment once"""
    gap_probability: float | None = None
    """the task's gap_probability (None: the task's own, 1): the share of episodes, in training and in the in-training
    evaluation, with the reality gap of --env-id's Randomized variant; the rest are the nominal task's"""
    device: str = "auto"
    """torch device of the actor: auto (cuda if available), cpu, cuda, ..."""
    torch_threads: int = 2
    """torch CPU threads while learning (collection uses one: the workers hold the cores then)"""


LEGACY_TEACHER_FLAGS = ("trigger", "clearance", "lift", "height_weight")
"""The --detour-NAME flags of runs before --teacher took the policy grammar (their checkpoints still resume)."""


def upgrade_saved_args(saved: dict[str, Any]) -> dict[str, Any]:
    """A run's saved arguments in today's names: the old --detour-NAME flags become --teacher detour:NAME=VALUE,..."""
    saved = dict(saved)
    old = {name: saved.pop(f"detour_{name}") for name in LEGACY_TEACHER_FLAGS if f"detour_{name}" in saved}
    if old and saved.get("teacher", "detour") == "detour":
        saved["teacher"] = "detour:" + ",".join(f"{name}={value}" for name, value in old.items())
    return saved


def resolve_args(args: Args) -> Args:
    """Fill in the default run directory and reject values the loop cannot run with."""
    run_dir = args.run_dir if args.run_dir is not None else Path(f"runs/dagger_{args.model}_s{args.seed}")
    args = dataclasses.replace(args, run_dir=Path(run_dir))
    for name in ("total_timesteps", "expert_steps", "round_steps", "updates", "batch_size", "num_envs",
                 "eval_episodes", "buffer_size"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.final_updates < 0 or not 0 < args.final_lr <= args.lr:
        raise ValueError(f"need --final-updates >= 0 and 0 < --final-lr <= --lr, got {args.final_updates} and "
                         f"{args.final_lr} (--lr {args.lr})")
    if args.reset_scenes < 0:
        raise ValueError(f"--reset-scenes must be >= 0, got {args.reset_scenes}")
    for name in ("expert_steps", "round_steps"):
        if getattr(args, name) % args.num_envs:
            raise ValueError(f"--{name.replace('_', '-')} ({getattr(args, name)}) must be a multiple of --num-envs "
                             f"({args.num_envs}): rounds end on whole steps of every environment")
    if not 0.0 <= args.replay_failed_scenes <= 1.0:
        raise ValueError(f"--replay-failed-scenes is a probability in [0, 1], got {args.replay_failed_scenes}")
    if (not 0.0 <= args.beta <= 1.0 or args.noise < 0 or args.teacher_noise < 0 or args.track_tolerance < 0
            or args.aux_weight < 0):
        raise ValueError(f"need 0 <= beta <= 1 and noise, teacher_noise, track_tolerance, aux_weight >= 0: {args}")
    teacher = PolicySpec.parse(args.teacher)  # a clear error for a bad name or setting
    if not teacher.privileged:
        raise ValueError(f"--teacher {args.teacher}: the teacher reads the true obstacles; use detour, "
                         "detour:NAME=VALUE,... or expert")
    if args.same_way and teacher.kind != "expert":
        raise ValueError(f"--same-way is the expert's way of replanning: it needs --teacher expert, got {args.teacher}")
    if args.detour_focus < 0 or (args.detour_focus > 0 and teacher.kind != "detour"):
        raise ValueError(f"--detour-focus must be >= 0 and needs --teacher detour (it weighs states by that rule's "
                         f"detour weight), got {args.detour_focus} with --teacher {args.teacher}")
    if args.lr <= 0 or (args.lr_final is not None and not 0 < args.lr_final <= args.lr):
        raise ValueError(f"need --lr > 0 and 0 < --lr-final <= --lr, got {args.lr} and {args.lr_final}")
    if args.num_obstacles is not None and args.num_obstacles < 1:
        raise ValueError(f"--num-obstacles must be >= 1 (the teacher goes around an obstacle), got {args.num_obstacles}")
    if args.gap_probability is not None:
        task_config(args.env_id, gap_probability=args.gap_probability)  # one clear line for a bad value
    label_layout(args)  # refuses an unknown --env-id
    return args


def round_of(step: int, args: Args) -> int:
    """The round that collects the transitions after ``step``."""
    return 0 if step < args.expert_steps else 1 + (step - args.expert_steps) // args.round_steps


# ------------------------------------------------------------------------------------------------ the learner
def cosine(start: float, end: float, progress: float) -> float:
    """From ``start`` at progress 0 to ``end`` at progress 1 (and after) on half a cosine."""
    return end + 0.5 * (start - end) * (1.0 + math.cos(math.pi * min(progress, 1.0)))


class DAgger:
    """The student actor, its optimiser and ``update``: one supervised step on labelled states."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, *, lr: float = 1e-3,
                 aux_weight: float = 10.0, device: torch.device | str = "cpu", lr_final: float | None = None,
                 total_updates: int = 1, obstacle_dim: int = 3, label_layout: LabelLayout | None = None):
        self.device = torch.device(device)
        self.lr, self.lr_final, self.total_updates = lr, lr_final, max(1, total_updates)
        self.net_kwargs = net_kwargs(observation_space, action_space, obstacle_dim=obstacle_dim)
        self.actor = Actor(**self.net_kwargs).to(self.device)
        self.model = self.actor.model
        self.optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.aux_weight = aux_weight
        self.label_layout = label_layout
        """with a layout: the auxiliary loss is its order-free ``set_mse`` (--aux-loss set), else the plain MSE"""
        self.num_updates = 0

    @torch.no_grad()
    def act(self, obs: Obs, noise: float = 0.0) -> torch.Tensor:
        action = self.actor(obs_to(obs, self.device))
        if noise > 0:
            action = (action + noise * torch.randn_like(action)).clamp(-1.0, 1.0)
        return action

    def learning_rate(self) -> float:
        """The learning rate of the next round's Adam step: --lr, or on the cosine from --lr to --lr-final."""
        if self.lr_final is None:
            return self.lr
        return cosine(self.lr, self.lr_final, self.num_updates / self.total_updates)

    def update(self, obs: Obs, expert_action: torch.Tensor, obstacle_label: torch.Tensor,
               weight: torch.Tensor | None = None, lr: float | None = None) -> dict[str, float]:
        """One Adam step at ``lr`` (None: ``learning_rate()``); ``weight`` (N, 1), if given, weighs each state's
        action error (mean 1 keeps the scale)."""
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate() if lr is None else lr
        action, obstacle = self.actor.act_and_predict(obs)
        if weight is None:
            action_loss = F.mse_loss(action, expert_action)
        else:
            action_loss = (weight.to(action) * (action - expert_action).square()).mean()
        loss, out = action_loss, {"action_loss": action_loss.item()}
        if self.model == "visual":
            obstacle_loss = (F.mse_loss(obstacle, obstacle_label) if self.label_layout is None
                             else self.label_layout.set_mse(obstacle, obstacle_label))
            loss = loss + self.aux_weight * obstacle_loss
            out["obstacle_loss"] = obstacle_loss.item()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.num_updates += 1
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "actor_optimizer": self.optimizer.state_dict(),
                "num_updates": self.num_updates, "net_kwargs": dict(self.net_kwargs)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.optimizer.load_state_dict(state["actor_optimizer"])
        self.num_updates = state["num_updates"]


# ------------------------------------------------------------------------------------------------ collection
def expert_input(obs: Obs, obstacle_label: torch.Tensor) -> torch.Tensor:
    """The teacher's scalar observation: the obstacle label and the 23 values (the scalar model's own obs)."""
    return torch.cat([obstacle_label, obs["state"]], dim=1) if isinstance(obs, dict) else obs


def make_teacher(args: Args):
    """The labelling policy on the scalar observation: ``DetourPolicy``, ``FieldPolicy`` or ``ExpertPolicy`` in tracking
    mode."""
    spec = PolicySpec.parse(args.teacher)
    if spec.kind in RULES:  # the rule of the policy grammar, on this run's label layout (--num-obstacles)
        return RULES[spec.kind][0](layout=label_layout(args), **dict(spec.settings))
    return ExpertPolicy(track_tolerance=args.track_tolerance, layout=label_layout(args), same_way=args.same_way)


def focus_weights(teacher: DetourPolicy, obs: Obs, obstacle_label: torch.Tensor, focus: float) -> torch.Tensor:
    """(N, 1): 1 + ``focus`` * the teacher's detour weight in each state, scaled to mean 1 (--detour-focus)."""
    weight = 1.0 + focus * teacher.detour_weight(expert_input(obs, obstacle_label).cpu())
    return weight / weight.mean()


def label_reset_scenes(envs, teacher, dataset: LabelledStates, scenes: int, seed: int) -> None:
    """The first observation of ``scenes`` scenes seeded ``seed ..``, each stored with the teacher's action for it."""
    n = envs.num_envs
    for start in range(0, scenes - scenes % n, n):
        obs, info = envs.reset(seed=seed + start)
        dataset.add(obs, teacher(expert_input(obs, info["obstacle_label"])), info["obstacle_label"])


def collect_round(envs, obs: Obs, obstacle_label: torch.Tensor, student: DAgger, teacher,
                  dataset: LabelledStates, steps: int, beta: float, noise: float, generator: torch.Generator,
                  stats: Means, teacher_noise: float = 0.0, replay: SceneReplay | None = None) -> tuple[Obs, torch.Tensor]:
    """``steps`` transitions under the mixture (teacher with probability ``beta``, its action plus N(0,
    ``teacher_noise``)), every observation stored with the teacher's clean action; returns the observation (and
    obstacle label) to continue from. ``replay``: the ended episodes' failed scenes tracked for replay."""
    n = envs.num_envs
    for _ in range(steps // n):
        label = teacher(expert_input(obs, obstacle_label))
        action = label
        if teacher_noise > 0:
            action = (label + teacher_noise * torch.randn(label.shape, generator=generator)).clamp(-1.0, 1.0)
        if beta < 1.0:
            student_action = student.act(obs, noise).cpu()
            use_expert = torch.rand(n, 1, generator=generator) < beta
            action = torch.where(use_expert, action, student_action)
            stats.add({"label_gap": (student_action - label).abs().mean().item()})
        dataset.add(obs, label, obstacle_label)
        result = envs.step(action)
        obs, _, terminated, truncated, info = result
        if replay is not None:
            replay.track(result, stats)
        final = info["final_info"]
        for i in (terminated | truncated).nonzero().flatten().tolist():
            stats.add({"train_return": final["episode_return"][i], "train_success": final["success"][i]})
        obstacle_label = info["obstacle_label"]
    return obs, obstacle_label


# ------------------------------------------------------------------------------------------------ training loop
def train_loop(args: Args, student: DAgger, dataset: LabelledStates, rng: np.random.Generator, state: TrainState,
               envs, eval_envs, train_seed: int) -> None:
    log_path = args.run_dir / "log.jsonl"
    teacher = make_teacher(args)
    generator = torch.Generator().manual_seed(train_seed)
    start, wall0 = time.time(), state.wall_time
    torch.set_num_threads(1)
    if state.global_step == 0 and args.reset_scenes:
        label_reset_scenes(envs, teacher, dataset, args.reset_scenes, args.seed + args.scene_seed_offset)
        print(f"labelled {dataset.size:,} reset scenes in {time.time() - start:.0f} s", flush=True)
    obs, info = envs.reset(seed=train_seed)
    obstacle_label = info["obstacle_label"]
    replay = SceneReplay(envs, args.replay_failed_scenes, state.failed_scenes)
    while state.global_step < args.total_timesteps:
        r = round_of(state.global_step, args)
        steps = args.expert_steps if r == 0 else min(args.round_steps, args.total_timesteps - state.global_step)
        steps -= steps % envs.num_envs
        if steps == 0:
            break
        beta = args.beta**r
        stats, round_start = Means(), time.time()
        torch.set_num_threads(1)
        obs, obstacle_label = collect_round(envs, obs, obstacle_label, student, teacher, dataset, steps, beta, args.noise,
                                          generator, stats, args.teacher_noise, replay if r >= 1 else None)
        collect_time = time.time() - round_start
        state.global_step += steps
        torch.set_num_threads(args.torch_threads)
        learn_start = time.time()
        for _ in range(args.updates):
            stats.add(fit_step(args, student, teacher, dataset, rng))
        learn_time = time.time() - learn_start
        state.wall_time = wall0 + time.time() - start
        log_line(log_path, {"kind": "train", "step": state.global_step, "wall_time": state.wall_time, "round": r,
                            "beta": beta, "dataset": dataset.size, "num_updates": student.num_updates,
                            "lr": student.learning_rate(),
                            "collect_time": collect_time, "learn_time": learn_time, "sps": steps / collect_time,
                            **stats.pop()})
        result = evaluate_and_save(args, student, dataset, rng, state, eval_envs, r, start, wall0)
        error = f", obstacle error {result['obstacle_error'] * 100:.1f} cm" if student.model == "visual" else ""
        print(f"round {r} (beta {beta:.3f}): step {state.global_step:,}, dataset {dataset.size:,}, "
              f"success {result['success_rate']:.0%}{error}, return {result['episodic_reward']:.2f}; "
              f"collect {collect_time:.0f} s, learn {learn_time:.0f} s, {state.wall_time / 60:.1f} min", flush=True)
    if args.final_updates and not (state.eval_history and state.eval_history[-1].get("final_fit")):
        final_fit(args, student, teacher, dataset, rng, state, eval_envs, start, wall0)


def fit_step(args: Args, student: DAgger, teacher, dataset: LabelledStates, rng: np.random.Generator,
             lr: float | None = None) -> dict[str, float]:
    """One Adam step on a batch drawn uniformly from the aggregate dataset (weighted with --detour-focus)."""
    obs_batch, action_batch, label_batch = dataset.sample(args.batch_size, rng, student.device)
    weight = focus_weights(teacher, obs_batch, label_batch, args.detour_focus) if args.detour_focus else None
    return student.update(obs_batch, action_batch, label_batch, weight, lr=lr)


def evaluate_and_save(args: Args, student: DAgger, dataset: LabelledStates, rng: np.random.Generator,
                      state: TrainState, eval_envs, r: int, start: float, wall0: float, **extra) -> dict[str, Any]:
    """The in-training evaluation after a round (or the final fit), logged; best.pt if it scores best, latest.pt."""
    torch.set_num_threads(1)
    result = evaluate_and_log(args, student, state, rng, eval_envs, clock=lambda: wall0 + time.time() - start, round=r,
                              **extra)
    save_latest(args.run_dir, args, student, state, dataset, rng)
    return result


def final_fit(args: Args, student: DAgger, teacher, dataset: LabelledStates, rng: np.random.Generator,
              state: TrainState, eval_envs, start: float, wall0: float) -> None:
    """--final-updates Adam steps on everything gathered, the learning rate on a cosine from --lr to --final-lr
    (a fit to convergence of the last dataset, which the rounds' constant rate leaves short), then evaluated."""
    torch.set_num_threads(args.torch_threads)
    stats, learn_start, r = Means(), time.time(), round_of(state.global_step - 1, args) + 1
    for i in range(args.final_updates):
        stats.add(fit_step(args, student, teacher, dataset, rng, lr=cosine(args.lr, args.final_lr, i / args.final_updates)))
    learn_time = time.time() - learn_start
    state.wall_time = wall0 + time.time() - start
    log_line(args.run_dir / "log.jsonl", {"kind": "train", "step": state.global_step, "wall_time": state.wall_time,
                                          "round": r, "final_fit": True, "dataset": dataset.size,
                                          "num_updates": student.num_updates, "lr": args.final_lr,
                                          "learn_time": learn_time, **stats.pop()})
    result = evaluate_and_save(args, student, dataset, rng, state, eval_envs, r, start, wall0, final_fit=True)
    error = f", obstacle error {result['obstacle_error'] * 100:.1f} cm" if student.model == "visual" else ""
    print(f"final fit ({args.final_updates:,} Adam steps): success {result['success_rate']:.0%}{error}, return "
          f"{result['episodic_reward']:.2f}; learn {learn_time:.0f} s, {state.wall_time / 60:.1f} min", flush=True)


def main(args: Args | None = None, env_fn=make_envs) -> dict[str, Any]:
    """Train (or resume) one run; returns a summary. ``env_fn(args, num_envs, seed)`` makes a vector env."""
    args = resolve_args(parse_args() if args is None else args)
    resuming, device, rng, train_seed = begin_run(args)
    with training_envs(args, env_fn, train_seed) as (envs, eval_envs):
        obs_space, act_space = envs.single_observation_space, envs.single_action_space
        rounds = round_of(args.total_timesteps - 1, args) + 1
        student = DAgger(obs_space, act_space, lr=args.lr, aux_weight=args.aux_weight, device=device,
                         lr_final=args.lr_final, total_updates=args.updates * rounds, obstacle_dim=label_layout(args).dim,
                         label_layout=label_layout(args) if args.aux_loss == "set" else None)
        dataset = LabelledStates(args.buffer_size, obs_space, act_space, label_dim=label_layout(args).dim)
        gb = sum(v.nbytes for v in dataset.data.values()) / 1e9
        print(f"dagger {args.model}: actor {count_parameters(student.actor):,} params, dataset up to "
              f"{args.buffer_size:,} states ({gb:.2f} GB); device {device}; run dir {args.run_dir}")
        state = start_state(args, student, dataset, rng, resuming, device)
        train_loop(args, student, dataset, rng, state, envs, eval_envs, train_seed)
    return {**run_summary(args, student, state), "dataset_size": dataset.size}


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """tyro's CLI; with ``--resume`` and an existing latest.pt, the saved arguments become the defaults."""
    return parse_resumable(Args, resolve_args, argv, upgrade_saved_args)


def cli() -> None:
    """``python baselines/dagger.py`` and the console script ``ms-visavoid-dagger``."""
    run_command_line(main, Args.SCRIPT)


if __name__ == "__main__":
    cli()
