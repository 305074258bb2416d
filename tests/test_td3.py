"""Tests of baselines/td3.py: network sizes, the TD3 update's parts, the replay buffer, checkpoints, and the
training loop (with resume) on a toy vector environment that follows ms_visavoid.vector's contract."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

_PATH = Path(__file__).resolve().parents[1] / "baselines" / "td3.py"
_spec = importlib.util.spec_from_file_location("td3", _PATH)
td3 = importlib.util.module_from_spec(_spec)
sys.modules["td3"] = td3
_spec.loader.exec_module(td3)


class FakeVecEnv:
    """ms_visavoid.vector's interface on a toy task: move a point towards (0.5, 0.5, 0.5).

    Auto-resets; ``info["final_observation"]`` / ``info["final_info"]`` hold every row's terminal step; the image
    shows the obstacle as a grey square. With ``lengths``, row i's episodes end (terminated) after lengths[i] steps,
    successes on even rows only; otherwise they terminate near the goal or are truncated after ``max_steps``.
    """

    def __init__(self, num_envs, model, seed=0, max_steps=6, lengths=None, crash_after=None):
        self.num_envs, self.model, self.seed, self.max_steps = num_envs, model, seed, max_steps
        self.lengths = None if lengths is None else torch.as_tensor(lengths)
        self.crash_after, self.steps, self.closed = crash_after, 0, False

    def _new(self, rows):
        k = int(rows.sum())
        self.obstacle[rows] = torch.rand(k, 3, generator=self.gen)
        self.pos[rows] = torch.rand(k, 3, generator=self.gen)
        self.t[rows], self.ret[rows] = 0, 0.0

    def _obs(self):
        state = torch.zeros(self.num_envs, 23)
        state[:, :3], state[:, 3] = self.pos, self.t.float() / self.max_steps
        if self.model == "scalar":
            return torch.cat([self.obstacle, state], dim=1)
        image = torch.zeros(self.num_envs, 1, 64, 64, dtype=torch.uint8)
        for i, (x, y) in enumerate((self.obstacle[:, :2] * 60).long().tolist()):
            image[i, 0, y : y + 4, x : x + 4] = 85
        return {"image": image, "state": state}

    def reset(self, seed=None):
        self.seed = self.seed if seed is None else seed
        self.gen = torch.Generator().manual_seed(self.seed)
        n = self.num_envs
        self.obstacle, self.pos = torch.zeros(n, 3), torch.zeros(n, 3)
        self.t, self.ret = torch.zeros(n, dtype=torch.int64), torch.zeros(n)
        self._new(torch.ones(n, dtype=torch.bool))
        return self._obs(), {"obstacle_pos": self.obstacle.clone()}

    def step(self, action):
        assert action.shape == (self.num_envs, 6) and action.dtype == torch.float32
        assert action.abs().max() <= 1.0
        self.steps += 1
        if self.crash_after is not None and self.steps > self.crash_after:
            raise RuntimeError("simulated kill")
        self.pos = self.pos + 0.1 * action[:, :3]
        self.t += 1
        dist = torch.linalg.norm(self.pos - 0.5, dim=1)
        reward = -dist
        self.ret += reward
        if self.lengths is not None:
            terminated = self.t >= self.lengths
            success = terminated & (torch.arange(self.num_envs) % 2 == 0)
        else:
            terminated = success = dist < 0.15
        truncated = (self.t >= self.max_steps) & ~terminated
        final_info = {"success": success, "fail": terminated & ~success, "obstacle_pos": self.obstacle.clone(),
                      "episode_return": self.ret.clone(), "episode_length": self.t.clone()}
        final_obs = self._obs()
        self._new(terminated | truncated)
        info = {"final_observation": final_obs, "final_info": final_info, "obstacle_pos": self.obstacle.clone()}
        return self._obs(), reward, terminated, truncated, info

    def close(self):
        self.closed = True


def make_batch(model, n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obstacle = torch.rand(n, 3, generator=g)

    def obs():
        state = torch.randn(n, 23, generator=g)
        if model == "scalar":
            return torch.cat([obstacle, state], dim=1)
        image = torch.zeros(n, 1, 64, 64, dtype=torch.uint8)
        for i, (x, y) in enumerate((obstacle[:, :2] * 56).long().tolist()):
            image[i, 0, y : y + 8, x : x + 8] = 85
        return {"image": image, "state": state}

    done = (torch.arange(n) % 3 == 0).float()
    return td3.Batch(obs(), torch.rand(n, 6, generator=g) * 2 - 1, torch.randn(n, generator=g), obs(), done,
                     obstacle, obstacle.clone())


def tiny_agent(model, **kwargs):
    torch.manual_seed(0)
    return td3.TD3(model, hidden_dim=16, feature_dim=8, **kwargs)


def params(net):
    return [p.detach().clone() for p in net.parameters()]


def same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ---------------------------------------------------------------------------------------------- networks
def test_parameter_counts_match_the_dissertation():
    count = td3.count_parameters
    assert count(td3.Actor("visual")) == 315_961
    assert count(td3.Critic("visual")) == 316_212
    assert count(td3.Actor("scalar")) == 74_246
    assert count(td3.Critic("scalar")) == 74_497
    actor, critic = td3.Actor("visual"), td3.Critic("visual")
    layers = {"conv1": 272, "conv2": 8_224, "fc1": 200_832}
    assert {k: count(getattr(actor.encoder, k)) for k in layers} == layers
    assert count(actor.aux_head) == 387
    assert (count(actor.fc3), count(actor.fc4), count(actor.fc5)) == (151 * 256 + 256, 65_792, 1_542)
    assert (count(critic.fc3), count(critic.fc5)) == (157 * 256 + 256, 257)
    assert td3.Actor("scalar").aux_parameters() == []


def test_forward_shapes_ranges_and_image_scaling():
    batch = make_batch("visual", n=5)
    actor, critic = td3.Actor("visual"), td3.Critic("visual")
    action = actor(batch.obs)
    assert action.shape == (5, 6) and action.abs().max() <= 1
    assert critic(batch.obs, action).shape == (5,)
    assert actor.predict_obstacle(batch.obs).shape == (5, 3)
    # uint8 images are scaled to [0, 1] inside the network: a float copy in [0, 1] gives the same features
    as_float = batch.obs["image"].float() / 255.0
    torch.testing.assert_close(actor.encoder(batch.obs["image"]), actor.encoder(as_float * 255.0))
    x = torch.nn.functional.leaky_relu(actor.encoder.conv1(as_float))
    x = torch.nn.functional.leaky_relu(actor.encoder.conv2(x))
    torch.testing.assert_close(actor.encoder(batch.obs["image"]), actor.encoder.fc1(x.flatten(1)))


# ---------------------------------------------------------------------------------------------- TD3 parts
def test_target_policy_smoothing_noise_is_clipped():
    torch.manual_seed(0)
    zero = torch.zeros(2000, 6)
    out = td3.smoothed_target_action(zero, policy_noise=100.0, noise_clip=0.5)
    assert out.abs().max().item() == pytest.approx(0.5)
    assert (out.abs() == 0.5).float().mean() > 0.95  # huge noise: nearly all clipped to exactly +-0.5
    near_edge = td3.smoothed_target_action(torch.full((2000, 6), 0.9), policy_noise=100.0, noise_clip=0.5)
    assert near_edge.max().item() == 1.0 and near_edge.min().item() == pytest.approx(0.4)
    small = td3.smoothed_target_action(zero, policy_noise=0.01, noise_clip=0.5)
    assert 0 < small.abs().max() < 0.1


@pytest.mark.parametrize("q1, q2", [(5.0, 3.0), (3.0, 5.0)])
def test_critic_target_uses_the_minimum_of_the_twin_targets(q1, q2):
    agent = tiny_agent("scalar")
    for net, value in ((agent.qf1_target, q1), (agent.qf2_target, q2)):
        net.fc5.weight.data.zero_()
        net.fc5.bias.data.fill_(value)
    batch = make_batch("scalar")
    expected = batch.reward + 0.99 * (1 - batch.done) * min(q1, q2)
    torch.testing.assert_close(agent.critic_target(batch), expected)
    assert batch.done.sum() > 0  # terminal rows do not bootstrap


def test_actor_and_targets_update_only_every_policy_frequency_updates():
    agent = tiny_agent("scalar", policy_frequency=2, actor_lr=1e-2, critic_lr=1e-2)
    batch = make_batch("scalar")
    actor0, target0, critic0 = params(agent.actor), params(agent.actor_target), params(agent.qf1)
    losses = agent.update(batch)
    assert "actor_loss" not in losses and "aux_loss" not in losses
    assert same(params(agent.actor), actor0) and same(params(agent.actor_target), target0)
    assert not same(params(agent.qf1), critic0)
    losses = agent.update(batch)
    assert "actor_loss" in losses
    assert not same(params(agent.actor), actor0) and not same(params(agent.actor_target), target0)


def test_visual_actor_head_waits_for_the_policy_update_but_its_encoder_gets_the_aux_step():
    agent = tiny_agent("visual", policy_frequency=2)
    head = lambda: [*params(agent.actor.fc3), *params(agent.actor.fc4), *params(agent.actor.fc5)]  # noqa: E731
    head0, encoder0, aux0 = head(), params(agent.actor.encoder), params(agent.actor.aux_head)
    losses = agent.update(make_batch("visual"))
    assert {"aux_loss", "aux_loss_actor", "aux_loss_qf1", "aux_loss_qf2"} <= losses.keys()
    assert same(head(), head0)
    assert not same(params(agent.actor.encoder), encoder0) and not same(params(agent.actor.aux_head), aux0)
    agent.update(make_batch("visual"))
    assert not same(head(), head0)


def test_targets_move_by_tau():
    online, target = torch.nn.Linear(4, 3), torch.nn.Linear(4, 3)
    old = params(target)
    td3.soft_update(target, online, 0.3)
    for t, o, p in zip(target.parameters(), old, online.parameters(), strict=True):
        torch.testing.assert_close(t, 0.3 * p + 0.7 * o)

    agent = tiny_agent("scalar", tau=0.05, actor_lr=1e-2, critic_lr=1e-2)
    batch = make_batch("scalar")
    agent.update(batch)
    old = {name: params(getattr(agent, f"{name}_target")) for name in ("actor", "qf1", "qf2")}
    agent.update(batch)  # the policy update: targets <- tau * online + (1 - tau) * old
    for name, before in old.items():
        pairs = zip(getattr(agent, f"{name}_target").parameters(), getattr(agent, name).parameters(), before, strict=True)
        for t, p, o in pairs:
            torch.testing.assert_close(t, 0.05 * p + 0.95 * o)
            assert not torch.equal(t, o)


def test_aux_step_lowers_the_aux_loss_and_touches_only_encoder_and_aux_head():
    agent = tiny_agent("visual", aux_lr=1e-3)
    batch = make_batch("visual", n=64)
    heads = {name: [*params(getattr(agent, name).fc3), *params(getattr(agent, name).fc5)] for name in ("actor", "qf1", "qf2")}
    first = agent.aux_step(batch)
    for _ in range(30):
        last = agent.aux_step(batch)
    for name in ("actor", "qf1", "qf2"):
        assert last[f"aux_loss_{name}"] < 0.5 * first[f"aux_loss_{name}"]
        assert same([*params(getattr(agent, name).fc3), *params(getattr(agent, name).fc5)], heads[name])
    assert last["aux_loss"] == pytest.approx(np.mean([last[f"aux_loss_{n}"] for n in ("actor", "qf1", "qf2")]))
    assert tiny_agent("scalar").aux_step(make_batch("scalar")) == {}


def test_rl_optimisers_train_encoders_and_heads_but_not_the_aux_head():
    agent = tiny_agent("visual")
    rl = {id(p) for group in agent.critic_optimizer.param_groups for p in group["params"]}
    for critic in (agent.qf1, agent.qf2):
        assert {id(p) for p in critic.encoder.parameters()} <= rl and {id(p) for p in critic.fc3.parameters()} <= rl
        assert not {id(p) for p in critic.aux_head.parameters()} & rl
    actor_rl = {id(p) for group in agent.actor_optimizer.param_groups for p in group["params"]}
    assert actor_rl == {id(p) for p in agent.actor.parameters()} - {id(p) for p in agent.actor.aux_head.parameters()}


def test_act_adds_clipped_exploration_noise_only_when_not_deterministic():
    agent = tiny_agent("scalar", exploration_noise=5.0)
    obs = make_batch("scalar", n=64).obs
    torch.testing.assert_close(agent.act(obs, deterministic=True), agent.actor(obs).detach())
    noisy = agent.act(obs)
    assert noisy.abs().max() == 1.0 and not torch.allclose(noisy, agent.act(obs, deterministic=True))


# ---------------------------------------------------------------------------------------------- replay buffer
def rows(model, ids):
    n = len(ids)
    ids_f = torch.as_tensor(ids, dtype=torch.float32)
    state = ids_f[:, None].repeat(1, td3.STATE_DIM[model])
    image = torch.as_tensor(ids, dtype=torch.uint8)[:, None, None, None].repeat(1, 1, 64, 64)
    obs = state if model == "scalar" else {"image": image, "state": state}
    next_obs = state + 0.5 if model == "scalar" else {"image": image + 100, "state": state + 0.5}
    label = ids_f[:, None].repeat(1, 3)
    return obs, torch.zeros(n, 6), ids_f, next_obs, torch.zeros(n, dtype=torch.bool), label, label


def test_replay_buffer_stores_uint8_images_and_wraps_around(tmp_path):
    buffer = td3.ReplayBuffer(5, "visual")
    buffer.add(*rows("visual", [0, 1, 2]))
    buffer.add(*rows("visual", [3, 4, 5, 6]))
    assert buffer.size == 5 and buffer.pos == 2
    assert buffer.data["obs_image"].dtype == np.uint8 and buffer.data["obs_image"].shape == (5, 1, 64, 64)
    assert buffer.data["reward"].tolist() == [5, 6, 2, 3, 4]  # 0 and 1, the oldest, overwritten
    assert buffer.data["obs_image"][:, 0, 0, 0].tolist() == [5, 6, 2, 3, 4]
    assert sum(v.nbytes for v in buffer.data.values()) == td3.replay_memory_bytes(5, "visual")

    batch = buffer.sample(64, np.random.default_rng(0))
    assert batch.obs["image"].dtype == torch.uint8 and batch.done.dtype == torch.float32
    ids = batch.reward
    assert set(ids.tolist()) <= {2.0, 3.0, 4.0, 5.0, 6.0}
    torch.testing.assert_close(batch.obs["state"][:, 0], ids)
    torch.testing.assert_close(batch.next_obs["state"][:, 0], ids + 0.5)
    torch.testing.assert_close(batch.obs["image"][:, 0, 0, 0].float(), ids)
    torch.testing.assert_close(batch.obstacle_pos[:, 0], ids)

    buffer.save(tmp_path / "replay.npz", step=7)
    restored = td3.ReplayBuffer(5, "visual")
    assert restored.load(tmp_path / "replay.npz") == 7
    assert (restored.pos, restored.size) == (2, 5)
    assert all(np.array_equal(restored.data[k], v) for k, v in buffer.data.items())
    with pytest.raises(ValueError, match="replay.npz"):
        td3.ReplayBuffer(6, "visual").load(tmp_path / "replay.npz")


def test_replay_memory_figures():
    assert td3.replay_memory_bytes(200_000, "visual") == 200_000 * 8_430  # 1.69 GB: two 4,096-byte images
    assert td3.replay_memory_bytes(200_000, "scalar") == 200_000 * 262
    scalar = td3.ReplayBuffer(3, "scalar")
    scalar.add(*rows("scalar", [1, 2]))
    batch = scalar.sample(4, np.random.default_rng(0))
    assert batch.obs.shape == (4, 26) and batch.next_obs.shape == (4, 26)


def test_replay_buffer_reads_files_saved_before_n_step_returns(tmp_path):
    buffer = td3.ReplayBuffer(4, "scalar")
    buffer.add(*rows("scalar", [1, 2, 3]))
    buffer.save(tmp_path / "replay.npz", step=3)
    with np.load(tmp_path / "replay.npz") as f:
        old = {k: f[k] for k in f.files if k != "n_steps"}
    np.savez(tmp_path / "old.npz", **old)
    restored = td3.ReplayBuffer(4, "scalar")
    assert restored.load(tmp_path / "old.npz") == 3
    assert restored.data["n_steps"][:3].tolist() == [1, 1, 1]


def step_rows(t, n=2):
    """One step of ``n`` scalar environments whose values name the step t: obs t, action -t, next obs t + 0.5, reward 10^t."""
    obs = torch.full((n, 26), float(t))
    label = torch.full((n, 3), float(t))
    return obs, torch.full((n, 6), -float(t)), torch.full((n,), 10.0**t), obs + 0.5, label + 0.5


def test_n_step_returns_sum_discounted_rewards_and_stop_at_episode_ends():
    gamma, nstep = 0.5, td3.NStepReturns(3, 0.5)
    # row 0 terminates at step 1 (done), row 1 is truncated at step 2 (ended, bootstraps: not done)
    ended = {1: [True, False], 2: [False, True]}
    done = {1: [True, False]}
    out = []
    for t in range(5):
        obs, action, reward, next_obs, next_label = step_rows(t)
        e = torch.tensor(ended.get(t, [False, False]))
        d = torch.tensor(done.get(t, [False, False]))
        out.append(nstep.push(obs, action, reward, next_obs, d, e, obs[:, :3].clone(), next_label))
    assert out[0] is None and out[1] is None  # n - 1 steps late
    for t0, transitions in zip(range(3), out[2:], strict=True):
        obs, action, ret, next_obs, d, label, next_label, steps = transitions
        assert obs[:, 0].tolist() == [t0, t0] and action[:, 0].tolist() == [-t0] * 2
        assert label[:, 0].tolist() == [t0, t0]
        # the episode of each row's transition t0 ends at its first ended step >= t0, else after 3 steps
        for row, ends in ((0, [1]), (1, [2])):
            last = min([e for e in ends if e >= t0] + [t0 + 2])
            m = last - t0 + 1
            assert steps[row] == m
            assert ret[row] == pytest.approx(sum(gamma**k * 10.0 ** (t0 + k) for k in range(m)))
            assert next_obs[row, 0] == last + 0.5 and next_label[row, 0] == last + 0.5
            assert d[row] == (row == 0 and last == 1)


def test_one_step_returns_pass_transitions_through():
    obs, action, reward, next_obs, next_label = step_rows(3)
    d, e = torch.tensor([True, False]), torch.tensor([True, True])
    out = td3.NStepReturns(1, 0.99).push(obs, action, reward, next_obs, d, e, obs[:, :3], next_label)
    for got, want in zip(out, (obs, action, reward, next_obs, d, obs[:, :3], next_label, torch.ones(2)), strict=True):
        assert torch.equal(got.to(want.dtype), want)


def test_critic_target_discounts_n_step_returns_by_gamma_to_the_n():
    agent = tiny_agent("scalar")
    for net in (agent.qf1_target, agent.qf2_target):
        net.fc5.weight.data.zero_()
        net.fc5.bias.data.fill_(2.0)
    batch = make_batch("scalar")._replace(n_steps=torch.full((32,), 3, dtype=torch.uint8))
    torch.testing.assert_close(agent.critic_target(batch), batch.reward + 0.99**3 * (1 - batch.done) * 2.0)


# ---------------------------------------------------------------------------------------------- evaluation
def test_evaluate_policy_counts_a_fixed_set_of_episodes_once_each():
    envs = FakeVecEnv(3, "scalar", lengths=[2, 3, 4], max_steps=100)
    result = td3.evaluate_policy(lambda obs: torch.zeros(obs.shape[0], 6), envs, episodes=7, seed=0)
    # quotas 3, 2, 2 episodes of lengths 2, 3, 4 (the first 7 to finish would be 2,3,2,4,2,3,2)
    assert result["episodes"] == 7
    assert result["episode_length"] == pytest.approx((3 * 2 + 2 * 3 + 2 * 4) / 7)
    assert result["success_rate"] == pytest.approx(5 / 7)  # rows 0 and 2 succeed
    assert result["fail_rate"] == pytest.approx(2 / 7)
    assert set(result) >= {"success_rate", "episodic_reward", "episode_length", "fail_rate"}


def test_collection_stores_terminal_observations_and_done_flags():
    for bootstrap in (True, False):
        args = td3.Args(model="visual", num_envs=2, learning_starts=10**6, bootstrap_on_truncation=bootstrap)
        envs = FakeVecEnv(2, "visual", max_steps=3, lengths=[100, 100])
        buffer, agent = td3.ReplayBuffer(20, "visual"), tiny_agent("visual")
        obs, info = envs.reset(seed=0)
        label, stats = info["obstacle_pos"], td3.Means()
        for step in range(3):
            first_label = label.clone()
            obs, label = td3.collect_step(envs, obs, label, agent, buffer, td3.NStepReturns(1, 0.99), args,
                                          step * 2, stats)
        # the 3rd step truncates both rows: stored next_obs is the terminal one, the returned obs a new episode's
        assert buffer.data["next_obs_state"][4:6, 3].tolist() == [1.0, 1.0]  # t / max_steps at the end
        assert obs["state"][:, 3].tolist() == [0.0, 0.0]
        assert buffer.data["done"][4:6].tolist() == [not bootstrap] * 2
        assert np.array_equal(buffer.data["next_obstacle_pos"][4:6], first_label.numpy())
        assert not torch.equal(label, first_label)
        assert "train_return" in stats.pop()


# ---------------------------------------------------------------------------------------------- checkpoints
def test_checkpoint_roundtrip_and_clear_errors(tmp_path):
    agent = tiny_agent("visual")
    for _ in range(2):
        agent.update(make_batch("visual"))
    rng = np.random.default_rng(0)
    state = td3.TrainState(global_step=123, update_fraction=0.5, best_return=-3.0, eval_history=[{"step": 100}])
    path = tmp_path / "best.pt"
    td3.atomic_torch_save(td3.checkpoint_payload(td3.Args(), agent, state, rng), path)
    assert not list(tmp_path.glob(".*tmp"))

    ckpt = td3.load_checkpoint(path)
    assert ckpt["global_step"] == 123 and ckpt["num_updates"] == 2 and ckpt["eval_history"] == [{"step": 100}]
    clone = td3.TD3("visual", hidden_dim=16, feature_dim=8)
    clone.load_state_dict(ckpt)
    for name, net in agent.networks().items():
        assert same(params(net), params(getattr(clone, name))), name
    exp_avg = lambda opt: [s["exp_avg"] for s in opt.state_dict()["state"].values()]  # noqa: E731
    assert same(exp_avg(clone.critic_optimizer), exp_avg(agent.critic_optimizer))
    assert same(exp_avg(clone.aux_optimizers["qf2"]), exp_avg(agent.aux_optimizers["qf2"]))

    policy = td3.load_policy(path)
    obs = make_batch("visual", n=4).obs
    assert policy.model == "visual"
    torch.testing.assert_close(policy(obs), agent.act(obs, deterministic=True))
    torch.testing.assert_close(policy.predict_obstacle(obs), agent.actor.predict_obstacle(obs).detach())

    garbage, truncated, foreign = tmp_path / "garbage.pt", tmp_path / "truncated.pt", tmp_path / "foreign.pt"
    garbage.write_bytes(b"definitely not a checkpoint")
    truncated.write_bytes(path.read_bytes()[:5000])
    torch.save({"state_dict": {}}, foreign)
    for bad in (garbage, truncated):
        with pytest.raises(ValueError, match=rf"{bad.name} is not a readable checkpoint.*train again"):
            td3.load_policy(bad)
    with pytest.raises(ValueError, match=r"foreign.pt is not a TD3 checkpoint"):
        td3.load_policy(foreign)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        td3.load_policy(tmp_path / "missing.pt")


def test_scalar_policy_predicts_the_obstacle_from_its_input(tmp_path):
    agent = tiny_agent("scalar")
    td3.atomic_torch_save(td3.checkpoint_payload(td3.Args(model="scalar"), agent, td3.TrainState(),
                                                 np.random.default_rng(0)), tmp_path / "s.pt")
    policy = td3.load_policy(tmp_path / "s.pt")
    obs = make_batch("scalar", n=3).obs
    assert policy(obs).shape == (3, 6)
    torch.testing.assert_close(policy.predict_obstacle(obs), obs[:, :3])


# ---------------------------------------------------------------------------------------------- training loop
def loop_args(run_dir, **kw):
    base = dict(model="visual", total_timesteps=200, num_envs=4, num_workers=0, run_dir=run_dir, learning_starts=40,
                eval_freq=80, eval_episodes=4, checkpoint_freq=100, log_freq=40, buffer_size=1000, batch_size=16,
                replay_ratio=0.25, device="cpu")
    return td3.Args(**{**base, **kw})


def env_fn(crash_after=None):
    made = []

    def make(args, num_envs, seed):
        made.append(FakeVecEnv(num_envs, args.model, seed, crash_after=crash_after if not made else None))
        return made[-1]

    make.made = made
    return make


def test_training_loop_writes_its_files_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    fn = env_fn()
    summary = td3.main(loop_args(run_dir), env_fn=fn)
    assert all(env.closed for env in fn.made) and [e.num_envs for e in fn.made] == [4, 4]
    assert summary["global_step"] == 200 and summary["buffer_size"] == 200
    assert summary["num_updates"] == 41  # one per 4-transition step from step 40 to 200
    for name in ("latest.pt", "best.pt", "replay.npz", "log.jsonl", "curves.png"):
        assert (run_dir / name).stat().st_size > 0, name
    log = td3.read_log(run_dir / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"] == [80, 160, 200]
    train = [r for r in log if r["kind"] == "train"]
    assert [r["step"] for r in train] == [40, 80, 120, 160, 200]
    assert {"critic_loss", "actor_loss", "aux_loss", "q1_mean"} <= train[-1].keys()
    best = td3.load_checkpoint(run_dir / "best.pt")
    assert best["best_return"] == max(r["episodic_reward"] for r in log if r["kind"] == "eval")

    with pytest.raises(ValueError, match="pass --resume"):
        td3.main(loop_args(run_dir), env_fn=env_fn())
    with pytest.raises(ValueError, match="--model visual"):
        td3.main(loop_args(run_dir, model="scalar", resume=True), env_fn=env_fn())

    cli = td3.parse_args(["--run-dir", str(run_dir), "--resume", "--total-timesteps", "320"])
    assert (cli.total_timesteps, cli.batch_size, cli.num_envs, cli.resume) == (320, 16, 4, True)  # saved values
    summary = td3.main(loop_args(run_dir, total_timesteps=320, resume=True), env_fn=env_fn())
    assert summary["global_step"] == 320 and summary["num_updates"] == 41 + 30
    assert summary["buffer_size"] == 320  # the saved buffer was restored
    log = td3.read_log(run_dir / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"] == [80, 160, 200, 240, 320]
    latest = td3.load_checkpoint(run_dir / "latest.pt")
    assert latest["global_step"] == 320
    assert [seg["step"] for seg in latest["segments"]] == [0, 200]  # the start and the resume, for the model card
    assert all(seg["commit"] and "cores" in seg["machine"] for seg in latest["segments"])
    assert all(json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines())


def test_resume_after_a_kill_continues_from_the_last_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(RuntimeError, match="simulated kill"):
        td3.main(loop_args(run_dir, total_timesteps=1000), env_fn=env_fn(crash_after=37))  # killed at step 148
    ckpt = td3.load_checkpoint(run_dir / "latest.pt")
    assert ckpt["global_step"] == 100 and ckpt["num_updates"] == 16
    assert max(r["step"] for r in td3.read_log(run_dir / "log.jsonl")) == 120  # written after the checkpoint

    summary = td3.main(loop_args(run_dir, total_timesteps=320, resume=True), env_fn=env_fn())
    assert summary["global_step"] == 320 and summary["num_updates"] == 16 + 55 and summary["buffer_size"] == 320
    log = td3.read_log(run_dir / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"] == [80, 160, 240, 320]
    assert [r["step"] for r in log if r["kind"] == "train"] == [40, 80, 120, 160, 200, 240, 280, 320]  # 120 written once


def test_n_step_run_stores_each_transition_once_but_the_last_n_minus_1_steps(tmp_path):
    run_dir = tmp_path / "n3"
    args = loop_args(run_dir, model="scalar", n_step=3, total_timesteps=80, eval_freq=80, eval_episodes=4)
    summary = td3.main(args, env_fn=env_fn())
    assert summary["buffer_size"] == 80 - 2 * 4
    with np.load(run_dir / "replay.npz") as f:
        # episodes of at most 6 steps: their last two transitions have 1 and 2 steps before the end
        assert set(f["n_steps"].tolist()) == {1, 2, 3}
        t, next_t = (np.round(f[k][:, 6] * 6) for k in ("obs_state", "next_obs_state"))  # time step (t / 6)
        assert np.array_equal(next_t, t + f["n_steps"])  # the observation n_steps later (the terminal one at an end)
    with pytest.raises(ValueError, match="n-step"):
        td3.resolve_args(td3.Args(n_step=0))


def test_scalar_run_carries_fractional_updates(tmp_path):
    args = loop_args(tmp_path / "scalar", model="scalar", total_timesteps=80, replay_ratio=0.3, eval_freq=40,
                     eval_episodes=3)
    fn = env_fn()
    summary = td3.main(args, env_fn=fn)
    assert [e.num_envs for e in fn.made] == [4, 3]
    assert summary["num_updates"] == 13  # 11 steps of 4 transitions from step 40, 1.2 updates each: 13.2
    assert (tmp_path / "scalar" / "curves.png").is_file()
    assert td3.load_policy(tmp_path / "scalar" / "best.pt").model == "scalar"


def test_cli_flags():
    args = td3.parse_args(["--model", "scalar", "--total-timesteps", "1000", "--num-envs", "3", "--seed", "2",
                           "--no-bootstrap-on-truncation", "--aux-lr", "0.001"])
    assert (args.model, args.total_timesteps, args.num_envs, args.seed) == ("scalar", 1000, 3, 2)
    assert args.bootstrap_on_truncation is False and args.aux_lr == 0.001
    assert td3.resolve_args(args).run_dir == Path("runs/td3_scalar_s2")
    table2 = dict(total_timesteps=5_000_000, num_envs=25, eval_freq=50_000, eval_episodes=100, replay_ratio=0.04,
                  exploration_noise=0.2, policy_noise=0.2, noise_clip=0.5, batch_size=128, gamma=0.99, policy_frequency=2,
                  actor_lr=1e-4, critic_lr=1e-4, tau=0.005, buffer_size=200_000, learning_starts=25_000, seed=0)
    defaults = td3.Args()
    assert {k: getattr(defaults, k) for k in table2} == table2
    assert (defaults.bootstrap_on_truncation, defaults.aux_lr, defaults.num_workers) == (True, None, 2)
    with pytest.raises(ValueError, match="--batch-size"):
        td3.resolve_args(td3.Args(batch_size=0))
