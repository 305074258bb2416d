"""TD3 with feature augmentation for Gen3ReachAvoid-v1: the dissertation's agent (CleanRL style).

Read top to bottom: arguments, the TD3 update, collecting a step, the training loop. The networks are
``ms_visavoid.policies.networks`` (sized from the environments' spaces), the replay buffer and n-step returns
``ms_visavoid.baselines.replay``, checkpoints / resume / provenance / log ``ms_visavoid.baselines.run_dir``, the
environments and the in-training evaluation (shared with dagger.py) ``ms_visavoid.baselines.common``.

- TD3 (Fujimoto et al., 2018): twin critics and the clipped double-Q target r + gamma (1 - done) min(Q1', Q2');
  target policy smoothing (noise N(0, policy_noise) clipped to +-noise_clip, action clamped to [-1, 1]); the
  actor and the three target networks are updated every ``policy_frequency`` critic updates, targets by Polyak
  averaging with ``tau``. ``--n-step n`` (default 1) bootstraps after n discounted rewards instead of one.
- Feature augmentation (visual model): before every RL update, each network (actor, critic 1, critic 2) takes one
  Adam step on MSE(Fc2(Fc1(image)), obstacle position) over the sampled observations. That step changes only the
  network's encoder (Conv1, Conv2, Fc1) and auxiliary head (Fc2); each network has its own auxiliary optimiser
  (lr ``aux_lr``), separate from its RL optimiser, which trains the encoder and Fc3-Fc5 (never Fc2).
- Warm-up: ``learning_starts`` transitions with uniform random actions; then the actor plus N(0,
  exploration_noise), clipped to [-1, 1]. ``replay_ratio`` updates per collected transition, fractions carried.

Levers beyond the dissertation, off by default (the defaults are its Table 2; eval/bench_td3.py times each learner):

- ``--critic-input privileged``: the twin critics are MLPs on the obstacle label and the 23 state values (the scalar
  model's observation) instead of the actor's image: an asymmetric actor-critic (Pinto et al., 2018). Privileged
  information only in training, as the auxiliary label already is; the visual actor, its auxiliary step and what it
  sees are unchanged, and the critics' CNNs and auxiliary steps are gone.
- ``--critic-layer-norm``: a LayerNorm after each hidden layer of the critics (RLPD's critic), for higher replay ratios.
- RL fine-tuning of a trained policy (e.g. a DAgger student): ``--init-actor`` starts the actor and its target from
  it (its warm-up transitions are then its own, with exploration noise, and it is evaluated at step 0);
  ``--actor-delay N`` holds the actor for the first N critic updates, so the critics first learn its values; and
  ``--anchor-weight w`` makes the actor's loss -Q / mean|Q| + w * MSE(pi(s), pi_init(s)) (TD3+BC's form, Fujimoto
  and Gu 2021, anchored to the frozen initial policy instead of dataset actions).
- ``--overlap``: the learner's updates run while the workers step the next transitions (``step_async`` /
  ``step_wait`` of ``ms_visavoid.vector``); the actions come from the actor one step's updates earlier.
- ``--actor-update crr``: the actor regresses onto the batch's own actions where the critic rates them above its own,
  MSE(pi(s), a) over the rows with Q1(s, a) > Q1(s, pi(s)) (Critic Regularized Regression's binary filter, Wang et
  al. 2020), instead of TD3's gradient of -Q1(s, pi(s)): it moves only towards actions the buffer has tried (with
  exploration noise around a fine-tuned student: its perturbations that did better), never along a direction the
  critic extrapolates. ``--anchor-weight`` adds to it as to TD3's.
- ``--replay-failed-scenes p``: a training row whose episode ended replays, with probability p, a scene the learner
  failed instead of a fresh one (``ms_visavoid.baselines.common.SceneReplay``: the latest episodes that ended in a
  contact or a time-out once the actor acts; a replayed scene it then solves leaves them): a fine-tuned student's
  rare failures made a large share of what the critics learn from, as Prioritized Level Replay (Jiang et al. 2021)
  revisits the levels with the most to learn. The failed scenes are saved with the run.
- ``--preactivation-penalty w``: the actor's loss adds w * mean(Fc5's output before the tanh, squared), which keeps
  the actor off the tanh's flat ends: a saturated actor (every action at +-1, whatever it sees) gets no gradient
  through the tanh and never comes back (a run of the privileged visual recipe did, docs/results.md); the penalty's
  gradient does not vanish there. The actor network is unchanged.
- ``--reward-weights T O D S``: the learner's reward weighs the task's four terms (target, obstacle, decoupling,
  outcome: success or collision); 1 1 1 1 is the task's reward. What the run reports is always the task's reward.
- Demonstrations: ``--demos FILE.h5`` (``python -m ms_visavoid.tools.demos``'s ManiSkill-format file) is replayed
  into a buffer of its own at the start (``ms_visavoid.baselines.demonstrations``), and every batch draws
  ``--demo-ratio`` (0.5) of its rows from it: RLPD's symmetric sampling (Ball et al., 2023).

Deliberate differences from the original code (fpadula/visualcollisionarm):

- time limits bootstrap (``--bootstrap-on-truncation``, on by default); the original marks them terminal;
- Adam 1e-4 for actor and critic (the dissertation's table); the original code's configs used 3e-4;
- evaluation scores a fixed set of episodes (``ms_visavoid.tools.evaluation.evaluate``), not the first ones to finish.

Resume: ``--resume`` loads latest.pt and replay.npz and continues with the saved hyper-parameters, except those
given again on the command line (e.g. a larger ``--total-timesteps``). The environments are reset, so the episodes
in flight at the kill are dropped, as is everything collected after the last checkpoint; log lines past the
checkpoint's step are removed. Without a latest.pt, ``--resume`` starts a fresh run.

    python baselines/td3.py --model scalar --total-timesteps 2000000 --seed 0
    python baselines/td3.py --model visual --run-dir runs/visual_s0 --resume
    python eval/plot.py runs/visual_s0 --out runs/visual_s0/curves

(installed: ``ms-visavoid-train-td3 ...``, ``ms-visavoid-plot ...``).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from ms_visavoid.baselines.common import (
    EnvFn,
    SceneReplay,
    evaluate_and_log,
    label_layout,
    make_envs,
    run_summary,
    training_envs,
)
from ms_visavoid.baselines.demonstrations import load_demonstrations
from ms_visavoid.baselines.replay import (
    Batch,
    NStepReturns,
    ReplayBuffer,
    concat_batches,
    replace_rows,
    replay_memory_bytes,
)
from ms_visavoid.baselines.run_dir import Means, TrainState, begin_run, log_line, parse_resumable, save_latest, start_state
from ms_visavoid.policies.checkpoint import load_actor
from ms_visavoid.policies.networks import OBSTACLE_DIM, Actor, Critic, Obs, count_parameters, net_kwargs, obs_to
from ms_visavoid.spec import MODELS, TASK_ID
from ms_visavoid.tools.cli import run_command_line

TASK_REWARD = (1.0, 1.0, 1.0, 1.0)
"""``--reward-weights`` of the task's own reward."""
REWARD_TERMS = ("reward_target", "reward_obstacle", "reward_decoupling", "reward_outcome")
"""The task's reward terms (step info), in ``--reward-weights``' order; they sum to the reward."""


@dataclass
class Args:
    SCRIPT: ClassVar[str] = "baselines/td3.py"
    """the script, as its checkpoints name it"""
    model: Literal["visual", "scalar"] = "visual"
    """visual: segmented 64x64 image + 23-value state, CNN with auxiliary head; scalar: 26 values, obstacle position first"""
    seed: int = 0
    """seed of torch, numpy, python random and the training environments (the dissertation used 0-4)"""
    total_timesteps: int = 5_000_000
    """environment transitions to collect, all environments together"""
    time_budget: float | None = None
    """wall-clock seconds of training (the loop, environments included, summed over resumed segments) after which the
    run stops early: it evaluates at the step it reached and saves, as at total_timesteps; None: no limit"""
    num_envs: int = 25
    """parallel training environments, one shared policy"""
    num_workers: int = 2
    """CPU worker processes stepping the environments, independent of num_envs (0: this process)"""
    run_dir: Path | None = None
    """checkpoints and logs; default runs/td3_{model}_s{seed}"""
    resume: bool = False
    """continue from run_dir/latest.pt and replay.npz, with the saved hyper-parameters unless given again"""
    checkpoint_freq: int = 250_000
    """steps between saves of latest.pt and replay.npz (also saved at the end)"""
    eval_freq: int = 50_000
    """steps between evaluations (one more at the end if the last step was not evaluated)"""
    eval_episodes: int = 100
    """episodes per evaluation, deterministic actions, on min(eval_episodes, num_envs) separate environments"""
    eval_seed_offset: int = 1_500_000_000
    """every evaluation resets its environments with seed + eval_seed_offset: the same episodes each time, far from
    the training seeds and from eval/evaluate.py's (10^9 + ...), so best.pt is not chosen on the reported episodes"""
    env_id: str = TASK_ID
    """the task: Gen3ReachAvoid-v1 or a registered variant (ms_visavoid.spec.VARIANTS), e.g. Gen3ReachAvoidClutter-v1:
    the auxiliary label, the privileged critics' input and --demos are that task's (its obstacle label)"""
    num_obstacles: int | None = None
    """obstacles per scene (None: the task's own; 0: the easy variant used by the learning test)"""
    log_freq: int = 10_000
    """steps between loss lines in log.jsonl"""
    buffer_size: int = 200_000
    """replay buffer capacity in transitions"""
    learning_starts: int = 25_000
    """transitions collected with uniform random actions before the first update"""
    replay_ratio: float = 0.04
    """gradient updates per collected transition (0.04: one per 25); fractions carry over"""
    batch_size: int = 128
    """transitions per gradient update"""
    gamma: float = 0.99
    """discount factor"""
    n_step: int = 1
    """n-step returns: the critic's target sums n discounted rewards before bootstrapping, cut at episode ends
    (1: one-step TD3, the dissertation's)"""
    tau: float = 0.005
    """Polyak factor of the target networks: target <- tau * online + (1 - tau) * target"""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor (the dissertation's table; the original code's configs used 3e-4)"""
    critic_lr: float = 1e-4
    """Adam learning rate of the twin critics (the dissertation's table; the original code's configs used 3e-4)"""
    aux_lr: float | None = None
    """Adam learning rate of the auxiliary obstacle-position steps; None: critic_lr"""
    exploration_noise: float = 0.2
    """std of the Gaussian noise added to the actor's actions while collecting"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.5
    """the target policy smoothing noise is clipped to +-noise_clip"""
    policy_frequency: int = 2
    """critic updates per actor (and target) update"""
    bootstrap_on_truncation: bool = True
    """bootstrap at time limits (done = terminated); False: done = terminated | truncated, as the original code"""
    reward_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """T O D S: the learner's reward is T reward_target + O reward_obstacle + D reward_decoupling + S reward_outcome
    (the task's four terms, its docstring's Rewards); 1 1 1 1, the default, is the task's reward. Evaluations, logs and
    best.pt always score the task's reward"""
    collision_weight: float = 1.0
    """the outcome term's collision penalty is weighted by S * collision_weight, its success reward by S alone (1: as
    --reward-weights says): a learner that prices a contact above what a closer or quicker path earns"""
    device: str = "auto"
    """torch device of the networks: auto (cuda if available), cpu, cuda, cuda:1, ..."""
    torch_threads: int = 0
    """torch CPU threads in this process (0: PyTorch's default)"""

    # Levers beyond the dissertation (all off by default: the defaults are its Table 2)
    critic_input: Literal["observation", "privileged"] = "observation"
    """what the twin critics see: observation (the dissertation's: the actor's own input, a visual critic with its own
    CNN and auxiliary step) or privileged (visual model: the obstacle label and the 23 state values, an MLP; an
    asymmetric actor-critic, Pinto et al. 2018: privileged only in training, the actor and what it sees unchanged)"""
    critic_layer_norm: bool = False
    """a LayerNorm after each hidden layer of the critics (RLPD's critic; for higher replay ratios)"""
    init_actor: Path | None = None
    """RL fine-tuning: start the actor and its target from this trained policy (a shipped .pt or a run's checkpoint,
    same model and spaces); the warm-up transitions are then the actor's with exploration noise, not uniform ones, and
    the first evaluation is at step 0"""
    anchor_weight: float = 0.0
    """with --init-actor: the actor's loss is -Q / mean|Q| + anchor_weight * MSE(pi(s), pi_init(s)), pi_init the
    frozen initial actor (TD3+BC's form, Fujimoto and Gu 2021, anchored to the initial policy); 0: TD3's -Q"""
    actor_update: Literal["dpg", "crr"] = "dpg"
    """the actor's loss: dpg (TD3's, -Q1(s, pi(s))) or crr (MSE(pi(s), a) over the batch rows whose action the critic
    rates above pi(s)'s: Critic Regularized Regression's binary filter, Wang et al. 2020)"""
    preactivation_penalty: float = 0.0
    """the actor's loss adds this weight * mean(pre-tanh output ** 2): keeps the tanh from saturating (0: TD3's loss)"""
    actor_delay: int = 0
    """critic updates before the first actor update (the actor and its target frozen until then): with --init-actor,
    the critics first learn the initial actor's values instead of steering it with untrained ones"""
    demos: Path | None = None
    """demonstrations (a ManiSkill-format .h5 of python -m ms_visavoid.tools.demos, its .json beside it), replayed into
    their own buffer at the start (ms_visavoid.baselines.demonstrations); each batch then draws --demo-ratio of its
    rows from them (RLPD's symmetric sampling, Ball et al. 2023)"""
    demo_ratio: float = 0.5
    """with --demos: the share of every batch drawn from the demonstrations (the rest from the replay buffer)"""
    replay_failed_scenes: float = 0.0
    """the probability that a training row whose episode ended replays a scene the learner failed instead of a fresh
    one (the module docstring; 0: every episode fresh, the seed schedule of ms_visavoid.vector)"""
    overlap: bool = False
    """the learner updates while the workers step the next transitions (VisAvoidVecEnv.step_async / step_wait):
    each step's actions come from the actor before the previous step's updates, one step staler than without"""


def resolve_args(args: Args) -> Args:
    """Fill in the default run directory and reject values the loop cannot run with."""
    run_dir = args.run_dir if args.run_dir is not None else Path(f"runs/td3_{args.model}_s{args.seed}")
    args = dataclasses.replace(args, run_dir=Path(run_dir))
    positive = ("total_timesteps", "num_envs", "checkpoint_freq", "eval_freq", "eval_episodes", "log_freq",
                "buffer_size", "batch_size", "policy_frequency", "n_step")
    for name in positive:
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.n_step > 255:
        raise ValueError(f"--n-step must be <= 255 (the replay buffer stores it as uint8), got {args.n_step}")
    if args.time_budget is not None and not args.time_budget > 0:
        raise ValueError(f"--time-budget must be > 0 seconds (or left out), got {args.time_budget}")
    if args.replay_ratio <= 0 or args.num_envs > args.buffer_size or args.model not in MODELS:
        raise ValueError(f"need replay_ratio > 0, num_envs <= buffer_size and model in {list(MODELS)}: {args}")
    label_layout(args)  # refuses an unknown --env-id
    if args.critic_input == "privileged" and args.model != "visual":
        raise ValueError("--critic-input privileged gives a visual actor's critics the obstacle label and the state; "
                         "the scalar model's critics see them already: leave it out with --model scalar")
    if args.anchor_weight < 0 or args.actor_delay < 0 or args.preactivation_penalty < 0:
        raise ValueError(f"--anchor-weight, --actor-delay and --preactivation-penalty must be >= 0, got "
                         f"{args.anchor_weight}, {args.actor_delay}, {args.preactivation_penalty}")
    if args.anchor_weight > 0 and args.init_actor is None:
        raise ValueError("--anchor-weight anchors the actor to its initial policy: give that policy with --init-actor")
    if not all(np.isfinite(args.reward_weights)):
        raise ValueError(f"--reward-weights must be 4 finite numbers (target, obstacle, decoupling, outcome), got "
                         f"{args.reward_weights}")
    if not (np.isfinite(args.collision_weight) and args.collision_weight >= 0):
        raise ValueError(f"--collision-weight must be a finite number >= 0, got {args.collision_weight}")
    if args.demos is not None and (tuple(args.reward_weights) != TASK_REWARD or args.collision_weight != 1.0):
        raise ValueError("--demos replays the recorded rewards of the task; --reward-weights and --collision-weight "
                         "would train on others: use --demos or those")
    if not 0.0 <= args.replay_failed_scenes <= 1.0:
        raise ValueError(f"--replay-failed-scenes is a probability in [0, 1], got {args.replay_failed_scenes}")
    if not 0.0 < args.demo_ratio < 1.0:
        raise ValueError(f"--demo-ratio must be in (0, 1), got {args.demo_ratio}")
    if args.init_actor is not None and not Path(args.init_actor).is_file():
        raise FileNotFoundError(f"--init-actor {args.init_actor}: no such file; pass a shipped policy "
                                "(baselines/policies/*.pt) or a run's best.pt / latest.pt")
    return args


# ------------------------------------------------------------------------------------------------ TD3
def smoothed_target_action(action: torch.Tensor, policy_noise: float, noise_clip: float) -> torch.Tensor:
    """Target policy smoothing: a + clip(N(0, policy_noise), -noise_clip, noise_clip), clamped to [-1, 1]."""
    noise = (torch.randn_like(action) * policy_noise).clamp(-noise_clip, noise_clip)
    return (action + noise).clamp(-1.0, 1.0)


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Polyak averaging: target <- tau * online + (1 - tau) * target."""
    with torch.no_grad():
        for t, p in zip(target.parameters(), online.parameters(), strict=True):
            t.mul_(1.0 - tau).add_(p, alpha=tau)


def critic_kwargs(actor_kwargs: dict[str, Any], critic_input: str, layer_norm: bool) -> dict[str, Any]:
    """The critics' sizes: the actor's (``critic_input`` observation), or an MLP on the obstacle label and the state
    values (privileged: the scalar model's observation, label first)."""
    kwargs = dict(actor_kwargs, layer_norm=layer_norm)
    if critic_input == "privileged":
        kwargs.update(state_dim=actor_kwargs["obstacle_dim"] + actor_kwargs["state_dim"], image_shape=None)
    return kwargs


class TD3:
    """Actor, twin critics, their targets and optimisers; ``update(batch)`` is one TD3 + auxiliary step."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, *, gamma: float = 0.99, tau: float = 0.005,
                 policy_noise: float = 0.2, noise_clip: float = 0.5, policy_frequency: int = 2,
                 exploration_noise: float = 0.2, actor_lr: float = 1e-4, critic_lr: float = 1e-4,
                 aux_lr: float | None = None, hidden_dim: int = 256, feature_dim: int = 128,
                 critic_input: str = "observation", critic_layer_norm: bool = False, anchor_weight: float = 0.0,
                 actor_delay: int = 0, obstacle_dim: int = OBSTACLE_DIM, preactivation_penalty: float = 0.0,
                 actor_update: str = "dpg", device: torch.device | str = "cpu"):
        if actor_update not in ("dpg", "crr"):
            raise ValueError(f"actor_update must be 'dpg' or 'crr', got {actor_update!r}")
        self.device = torch.device(device)
        self.gamma, self.tau, self.policy_noise, self.noise_clip = gamma, tau, policy_noise, noise_clip
        self.policy_frequency, self.exploration_noise = policy_frequency, exploration_noise
        self.critic_input, self.anchor_weight, self.actor_delay = critic_input, anchor_weight, actor_delay
        self.preactivation_penalty, self.actor_update = preactivation_penalty, actor_update
        self.net_kwargs = net_kwargs(observation_space, action_space, hidden_dim, feature_dim, obstacle_dim)
        self.critic_kwargs = critic_kwargs(self.net_kwargs, critic_input, critic_layer_norm)
        self.actor = Actor(**self.net_kwargs).to(self.device)
        self.model = self.actor.model
        self.qf1 = Critic(**self.critic_kwargs).to(self.device)
        self.qf2 = Critic(**self.critic_kwargs).to(self.device)
        self.actor_target, self.qf1_target, self.qf2_target = (copy.deepcopy(n) for n in (self.actor, self.qf1, self.qf2))
        for net in (self.actor_target, self.qf1_target, self.qf2_target):
            net.requires_grad_(False)
        self.anchor: Actor | None = None
        """the frozen initial actor of a fine-tuning run with an anchor (``start_from``)"""
        self.actor_optimizer = torch.optim.Adam(self.actor.rl_parameters(), lr=actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.qf1.rl_parameters() + self.qf2.rl_parameters(), lr=critic_lr)
        aux_lr = critic_lr if aux_lr is None else aux_lr
        self.aux_optimizers = {name: torch.optim.Adam(getattr(self, name).aux_parameters(), lr=aux_lr)
                               for name in ("actor", "qf1", "qf2") if getattr(self, name).encoder is not None}
        self.num_updates = 0

    @classmethod
    def from_args(cls, args: Args, observation_space: gym.Space, action_space: gym.Space,
                  device: torch.device | str = "cpu") -> TD3:
        return cls(observation_space, action_space, gamma=args.gamma, tau=args.tau, policy_noise=args.policy_noise,
                   noise_clip=args.noise_clip, policy_frequency=args.policy_frequency,
                   exploration_noise=args.exploration_noise, actor_lr=args.actor_lr, critic_lr=args.critic_lr,
                   aux_lr=args.aux_lr, critic_input=args.critic_input, critic_layer_norm=args.critic_layer_norm,
                   anchor_weight=args.anchor_weight, actor_delay=args.actor_delay,
                   obstacle_dim=label_layout(args).dim, preactivation_penalty=args.preactivation_penalty,
                   actor_update=args.actor_update, device=device)

    def start_from(self, actor: Actor) -> None:
        """RL fine-tuning: the actor and its target become a copy of ``actor`` (same sizes), and the anchor too where
        ``anchor_weight`` > 0."""
        self.actor.load_state_dict(actor.state_dict())
        self.actor_target.load_state_dict(actor.state_dict())
        if self.anchor_weight > 0:
            self.anchor = copy.deepcopy(self.actor).requires_grad_(False)

    def critic_obs(self, obs: Obs, label: torch.Tensor) -> Obs:
        """What the critics see of a state: the observation, or (privileged) the obstacle label and the state values."""
        if self.critic_input == "privileged":
            return torch.cat([label, obs["state"]], dim=1)
        return obs

    def actor_learns(self) -> bool:
        """Whether this update moves the actor: every ``policy_frequency``-th, after the first ``actor_delay``."""
        return self.num_updates > self.actor_delay and self.num_updates % self.policy_frequency == 0

    def networks(self) -> dict[str, nn.Module]:
        names = ("actor", "qf1", "qf2", "actor_target", "qf1_target", "qf2_target")
        return {name: getattr(self, name) for name in names}

    @torch.no_grad()
    def act(self, obs: Obs, deterministic: bool = False) -> torch.Tensor:
        """Actions (N, 6) in [-1, 1]; with exploration noise unless ``deterministic``."""
        action = self.actor(obs_to(obs, self.device))
        if not deterministic:
            action = (action + torch.randn_like(action) * self.exploration_noise).clamp(-1.0, 1.0)
        return action

    def aux_step(self, batch: Batch) -> dict[str, float]:
        """One MSE step per visual network between Fc2's output and the obstacle position (encoder and Fc2 only); the
        actor's waits for the end of ``actor_delay``, so that a delayed actor does not move at all."""
        losses = {}
        for name, optimizer in self.aux_optimizers.items():
            if name == "actor" and self.num_updates <= self.actor_delay and self.actor_delay > 0:
                continue
            loss = F.mse_loss(getattr(self, name).predict_obstacle(batch.obs), batch.obstacle_pos)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses[f"aux_loss_{name}"] = loss.item()
        if losses:
            losses["aux_loss"] = sum(losses.values()) / len(losses)
        return losses

    @torch.no_grad()
    def critic_target(self, batch: Batch) -> torch.Tensor:
        """r + gamma^m (1 - done) min(Q1', Q2')(s', smoothed pi'(s')); m = batch.n_steps (1 unless n-step returns)."""
        next_action = smoothed_target_action(self.actor_target(batch.next_obs), self.policy_noise, self.noise_clip)
        next_obs = self.critic_obs(batch.next_obs, batch.next_obstacle_pos)
        q_next = torch.min(self.qf1_target(next_obs, next_action), self.qf2_target(next_obs, next_action))
        discount = self.gamma if batch.n_steps is None else self.gamma ** batch.n_steps.to(q_next.dtype)
        return batch.reward + discount * (1.0 - batch.done) * q_next

    def update(self, batch: Batch) -> dict[str, float]:
        self.num_updates += 1
        losses = self.aux_step(batch)
        target = self.critic_target(batch)
        critic_obs = self.critic_obs(batch.obs, batch.obstacle_pos)
        q1, q2 = self.qf1(critic_obs, batch.action), self.qf2(critic_obs, batch.action)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        losses.update(critic_loss=critic_loss.item(), q1_mean=q1.mean().item(), q2_mean=q2.mean().item())

        if self.num_updates % self.policy_frequency == 0:
            if self.actor_learns():
                losses.update(self.actor_step(batch, critic_obs))
            for online, target_net in ((self.actor, self.actor_target), (self.qf1, self.qf1_target),
                                       (self.qf2, self.qf2_target)):
                soft_update(target_net, online, self.tau)
        return losses

    def actor_step(self, batch: Batch, critic_obs: Obs) -> dict[str, float]:
        """One Adam step of the actor on -Q1(s, pi(s)), or with an anchor on -Q1 / mean|Q1| + anchor_weight * MSE(pi(s),
        pi_init(s)); with ``actor_update`` "crr" the first term is MSE(pi(s), a) over the rows where Q1(s, a) >
        Q1(s, pi(s)) instead; plus preactivation_penalty * mean(pre-tanh ** 2) where it is > 0."""
        self.qf1.requires_grad_(False)  # the actor's loss needs no critic gradients (a visual critic's are costly)
        preactivation = self.actor.preactivation(batch.obs)
        action = torch.tanh(preactivation)  # = self.actor(batch.obs)
        losses = {}
        if self.actor_update == "crr":
            with torch.no_grad():
                better = (self.qf1(critic_obs, batch.action) > self.qf1(critic_obs, action)).flatten().to(action.dtype)
            actor_loss = (better * ((action - batch.action) ** 2).mean(1)).sum() / better.sum().clamp_min(1.0)
            losses["crr_better_share"] = better.mean().item()
        else:
            q = self.qf1(critic_obs, action)
            actor_loss = -q.mean() if self.anchor is None else -q.mean() / q.abs().mean().detach().clamp_min(1e-6)
        if self.anchor is not None:
            with torch.no_grad():
                initial_action = self.anchor(batch.obs)
            anchor_loss = F.mse_loss(action, initial_action)
            actor_loss = actor_loss + self.anchor_weight * anchor_loss
            losses["anchor_loss"] = anchor_loss.item()
        if self.preactivation_penalty > 0:
            penalty = preactivation.pow(2).mean()
            actor_loss = actor_loss + self.preactivation_penalty * penalty
            losses["preactivation_sq"] = penalty.item()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        self.qf1.requires_grad_(True)
        losses["actor_loss"] = actor_loss.item()
        return losses

    def state_dict(self) -> dict[str, Any]:
        return {**{name: net.state_dict() for name, net in self.networks().items()},
                "actor_optimizer": self.actor_optimizer.state_dict(), "critic_optimizer": self.critic_optimizer.state_dict(),
                "aux_optimizers": {k: o.state_dict() for k, o in self.aux_optimizers.items()},
                "num_updates": self.num_updates, "net_kwargs": dict(self.net_kwargs),
                "critic_kwargs": dict(self.critic_kwargs),
                **({"anchor": self.anchor.state_dict()} if self.anchor is not None else {})}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name, net in self.networks().items():
            net.load_state_dict(state[name])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        for k, optimizer in self.aux_optimizers.items():
            optimizer.load_state_dict(state["aux_optimizers"][k])
        self.num_updates = int(state["num_updates"])
        if "anchor" in state:
            self.anchor = copy.deepcopy(self.actor).requires_grad_(False)
            self.anchor.load_state_dict(state["anchor"])


# ------------------------------------------------------------------------------------------------ training loop
def actor_acts(args: Args, global_step: int) -> bool:
    """Whether the actor chooses the actions: after the warm-up, or from the start when fine-tuning."""
    return global_step >= args.learning_starts or args.init_actor is not None


def choose_action(envs, obs: Obs, agent: TD3, args: Args, global_step: int) -> torch.Tensor:
    """Uniform random actions during the warm-up (unless fine-tuning), else the actor's with exploration noise."""
    if not actor_acts(args, global_step):
        return torch.rand((envs.num_envs, *envs.single_action_space.shape)) * 2.0 - 1.0
    return agent.act(obs).cpu()


def collect_step(envs, obs: Obs, label: torch.Tensor, agent: TD3, buffer: ReplayBuffer, nstep: NStepReturns,
                 args: Args, global_step: int, stats: Means) -> tuple[Obs, torch.Tensor]:
    """One step of every environment, stored in the buffer (through ``nstep``); returns the next observation and its
    label."""
    action = choose_action(envs, obs, agent, args, global_step)
    return store_step(obs, label, action, envs.step(action), buffer, nstep, args, stats)


def store_step(obs: Obs, label: torch.Tensor, action: torch.Tensor, result: tuple, buffer: ReplayBuffer,
               nstep: NStepReturns, args: Args, stats: Means) -> tuple[Obs, torch.Tensor]:
    """Store the transitions of one step (``result``: the vector env's step) and the ended episodes' statistics."""
    next_obs, reward, terminated, truncated, info = result
    ended = terminated | truncated
    final = info["final_info"]
    reward = learner_reward(reward, final, args.reward_weights, args.collision_weight)
    real_next_obs = replace_rows(next_obs, info["final_observation"], ended)
    next_label = torch.where(ended[:, None], final["obstacle_label"], info["obstacle_label"])
    done = terminated if args.bootstrap_on_truncation else ended
    transitions = nstep.push(obs, action, reward, real_next_obs, done, ended, label, next_label)
    if transitions is not None:
        buffer.add(*transitions)
    for i in ended.nonzero().flatten().tolist():
        stats.add({"train_return": final["episode_return"][i], "train_success": final["success"][i]})
    return next_obs, info["obstacle_label"]


def learner_reward(reward: torch.Tensor, final: dict, weights, collision_weight: float = 1.0) -> torch.Tensor:
    """The reward the learner stores: the task's (``weights`` 1 1 1 1, ``collision_weight`` 1), else the weighted sum
    of its terms, the outcome's collision penalty (its negative values) weighted by ``collision_weight`` more."""
    if tuple(weights) == TASK_REWARD and collision_weight == 1.0:
        return reward
    terms = {term: final[term].to(reward.dtype) for term in REWARD_TERMS}
    outcome = terms["reward_outcome"]
    terms["reward_outcome"] = torch.where(outcome < 0, collision_weight * outcome, outcome)
    return sum(w * terms[term] for w, term in zip(weights, REWARD_TERMS, strict=True))


def sample_batch(buffer: ReplayBuffer, demos: ReplayBuffer | None, args: Args, rng: np.random.Generator,
                 device: torch.device) -> Batch:
    """``batch_size`` transitions from the replay buffer, or with demonstrations ``demo_ratio`` of them from those."""
    if demos is None:
        return buffer.sample(args.batch_size, rng, device)
    k = round(args.batch_size * args.demo_ratio)
    return concat_batches(buffer.sample(args.batch_size - k, rng, device), demos.sample(k, rng, device))


def over_budget(args: Args, state: TrainState) -> bool:
    """Whether the run has used its ``time_budget`` of wall-clock seconds."""
    return args.time_budget is not None and state.wall_time >= args.time_budget


def next_after(step: int, freq: int) -> int:
    """The first multiple of ``freq`` after ``step``."""
    return (step // freq + 1) * freq


def train_loop(args: Args, agent: TD3, buffer: ReplayBuffer, rng: np.random.Generator, state: TrainState,
               envs, eval_envs, train_seed: int, demos: ReplayBuffer | None = None) -> None:
    run_dir, log_path, n = args.run_dir, args.run_dir / "log.jsonl", envs.num_envs
    next_log, next_eval, next_ckpt = (next_after(state.global_step, freq)
                                      for freq in (args.log_freq, args.eval_freq, args.checkpoint_freq))
    stats, start, wall0, step0 = Means(), time.time(), state.wall_time, state.global_step
    nstep = NStepReturns(args.n_step, args.gamma)

    def evaluate() -> None:
        result = evaluate_and_log(args, agent, state, rng, eval_envs)
        pbar.write(f"step {state.global_step:,}: success {result['success_rate']:.0%}, "
                   f"return {result['episodic_reward']:.2f}, length {result['episode_length']:.1f}")

    pbar = tqdm(total=args.total_timesteps, initial=state.global_step, unit="step", dynamic_ncols=True)
    obs, info = envs.reset(seed=train_seed)
    label = info["obstacle_label"]
    replay = SceneReplay(envs, args.replay_failed_scenes, state.failed_scenes)
    if args.init_actor is not None and state.global_step == 0:
        evaluate()  # the initial policy's own score, the curve's first point

    def learn() -> None:
        """The updates owed for the transitions collected so far (replay_ratio per transition, fractions carried)."""
        if state.global_step >= args.learning_starts and buffer.size >= args.batch_size:
            state.update_fraction += args.replay_ratio * n
            while state.update_fraction >= 1.0:
                stats.add(agent.update(sample_batch(buffer, demos, args, rng, agent.device)))
                state.update_fraction -= 1.0

    learned = True  # the updates of the steps so far are done (with --overlap they run during the next step)
    while state.global_step < args.total_timesteps and not over_budget(args, state):
        action = choose_action(envs, obs, agent, args, state.global_step)
        if args.overlap:
            envs.step_async(action)
            if not learned:
                learn()
            result = envs.step_wait()
        else:
            result = envs.step(action)
        obs, label = store_step(obs, label, action, result, buffer, nstep, args, stats)
        replay.track(result, stats, active=actor_acts(args, state.global_step))
        state.global_step += n
        state.wall_time = wall0 + time.time() - start
        boundary = state.global_step >= min(next_eval, next_ckpt, args.total_timesteps) or over_budget(args, state)
        learned = not args.overlap or boundary  # before an evaluation, a checkpoint or the end, nothing is owed
        if learned:
            learn()
        state.wall_time = wall0 + time.time() - start
        sps = (state.global_step - step0) / max(time.time() - start, 1e-9)
        if state.global_step >= next_log:
            log_line(log_path, {"kind": "train", "step": state.global_step, "wall_time": state.wall_time, "sps": sps,
                                "num_updates": agent.num_updates, **stats.pop()})
            next_log = next_after(state.global_step, args.log_freq)
        if state.global_step >= next_eval:
            evaluate()
            next_eval = next_after(state.global_step, args.eval_freq)
        if state.global_step >= next_ckpt:
            save_latest(run_dir, args, agent, state, buffer, rng)
            next_ckpt = next_after(state.global_step, args.checkpoint_freq)
        last = state.eval_history[-1]["success_rate"] if state.eval_history else float("nan")
        pbar.set_postfix(sps=f"{sps:.0f}", success=f"{last:.0%}", refresh=False)
        pbar.update(n)
    if state.global_step < args.total_timesteps:
        pbar.write(f"time budget {args.time_budget:,.0f} s reached at step {state.global_step:,}")
    if state.last_eval_step != state.global_step:
        evaluate()
    save_latest(run_dir, args, agent, state, buffer, rng)
    pbar.close()


def initial_actor(path: Path, agent: TD3) -> Actor:
    """The actor of a trained policy, checked to have the sizes of ``agent``'s."""
    actor = load_actor(path)
    shapes = {k: tuple(v.shape) for k, v in actor.state_dict().items()}
    if shapes != {k: tuple(v.shape) for k, v in agent.actor.state_dict().items()}:
        raise ValueError(f"--init-actor {path}: its actor ({actor.model}, {count_parameters(actor):,} parameters) does "
                         f"not fit this run's spaces ({agent.model}, {count_parameters(agent.actor):,}); pass a policy "
                         f"trained on the same task with --model {agent.model}")
    return actor


def main(args: Args | None = None, env_fn: EnvFn = make_envs) -> dict[str, Any]:
    """Train (or resume) one run; returns a summary. ``env_fn(args, num_envs, seed)`` makes a vector env."""
    args = resolve_args(parse_args() if args is None else args)
    resuming, device, rng, train_seed = begin_run(args)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    with training_envs(args, env_fn, train_seed) as (envs, eval_envs):
        obs_space, act_space = envs.single_observation_space, envs.single_action_space
        agent = TD3.from_args(args, obs_space, act_space, device)
        if args.init_actor is not None:
            agent.start_from(initial_actor(args.init_actor, agent))
        label_dim = label_layout(args).dim
        buffer = ReplayBuffer(args.buffer_size, obs_space, act_space, label_dim=label_dim)
        replay_gb = replay_memory_bytes(args.buffer_size, obs_space, act_space, label_dim) / 1e9
        print(f"td3 {args.model}: actor {count_parameters(agent.actor):,} params, critics ({args.critic_input}) 2 x "
              f"{count_parameters(agent.qf1):,}, replay buffer {args.buffer_size:,} transitions = {replay_gb:.2f} GB; "
              f"device {device}; run dir {args.run_dir}")
        state = start_state(args, agent, buffer, rng, resuming, device)
        demos = None
        if args.demos is not None:
            one_env = dataclasses.replace(args, num_workers=0)
            demos = load_demonstrations(args.demos, args.model, lambda seed: env_fn(one_env, 1, seed), args.gamma,
                                        args.n_step, args.bootstrap_on_truncation, env_id=args.env_id)
            print(f"demonstrations: {demos.size:,} transitions of {args.demos}, {args.demo_ratio:.0%} of every batch")
        train_loop(args, agent, buffer, rng, state, envs, eval_envs, train_seed, demos)
    return {**run_summary(args, agent, state), "buffer_size": buffer.size}


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """tyro's CLI; with ``--resume`` and an existing latest.pt, the saved arguments become the defaults."""
    return parse_resumable(Args, resolve_args, argv)


def cli() -> None:
    """``python baselines/td3.py`` and the console script ``ms-visavoid-train-td3``."""
    run_command_line(main, Args.SCRIPT)


if __name__ == "__main__":
    cli()
