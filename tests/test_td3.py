"""baselines/td3.py: the TD3 update's parts, collection, and the training loop (with resume) on a toy vector
environment that follows ms_visavoid.vector's contract (tests/fakes.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ms_visavoid.baselines import common, td3
from ms_visavoid.baselines.replay import NStepReturns
from ms_visavoid.baselines.run_dir import Means, read_log
from ms_visavoid.policies import load_policy
from ms_visavoid.policies.checkpoint import load_checkpoint
from tests.fakes import FakeVecEnv, make_batch, make_buffer, params, same, tiny_agent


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


# ---------------------------------------------------------------------------------------------- evaluation
def test_evaluate_policy_counts_a_fixed_set_of_episodes_once_each():
    envs = FakeVecEnv(3, "scalar", lengths=[2, 3, 4], max_steps=100)
    result = common.evaluate_policy(lambda obs: torch.zeros(obs.shape[0], 6), envs, episodes=7, seed=0)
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
        buffer, agent = make_buffer(20, "visual"), tiny_agent("visual")
        obs, info = envs.reset(seed=0)
        label, stats = info["obstacle_pos"], Means()
        for step in range(3):
            first_label = label.clone()
            obs, label = td3.collect_step(envs, obs, label, agent, buffer, NStepReturns(1, 0.99), args,
                                          step * 2, stats)
        # the 3rd step truncates both rows: stored next_obs is the terminal one, the returned obs a new episode's
        assert buffer.data["next_obs_state"][4:6, 3].tolist() == [1.0, 1.0]  # t / max_steps at the end
        assert obs["state"][:, 3].tolist() == [0.0, 0.0]
        assert buffer.data["done"][4:6].tolist() == [not bootstrap] * 2
        assert np.array_equal(buffer.data["next_obstacle_pos"][4:6], first_label.numpy())
        assert not torch.equal(label, first_label)
        assert "train_return" in stats.pop()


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
    for name in ("latest.pt", "best.pt", "replay.npz", "log.jsonl"):
        assert (run_dir / name).stat().st_size > 0, name
    log = read_log(run_dir / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"] == [80, 160, 200]
    train = [r for r in log if r["kind"] == "train"]
    assert [r["step"] for r in train] == [40, 80, 120, 160, 200]
    assert {"critic_loss", "actor_loss", "aux_loss", "q1_mean"} <= train[-1].keys()
    best = load_checkpoint(run_dir / "best.pt")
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
    log = read_log(run_dir / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"] == [80, 160, 200, 240, 320]
    latest = load_checkpoint(run_dir / "latest.pt")
    assert latest["global_step"] == 320
    assert [seg["step"] for seg in latest["segments"]] == [0, 200]  # the start and the resume, for the model card
    assert all(seg["commit"] and "cores" in seg["machine"] for seg in latest["segments"])
    assert all(json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines())


def test_resume_after_a_kill_continues_from_the_last_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(RuntimeError, match="simulated kill"):
        td3.main(loop_args(run_dir, total_timesteps=1000), env_fn=env_fn(crash_after=37))  # killed at step 148
    ckpt = load_checkpoint(run_dir / "latest.pt")
    assert ckpt["global_step"] == 100 and ckpt["num_updates"] == 16
    assert max(r["step"] for r in read_log(run_dir / "log.jsonl")) == 120  # written after the checkpoint

    summary = td3.main(loop_args(run_dir, total_timesteps=320, resume=True), env_fn=env_fn())
    assert summary["global_step"] == 320 and summary["num_updates"] == 16 + 55 and summary["buffer_size"] == 320
    log = read_log(run_dir / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"] == [80, 160, 240, 320]
    assert [r["step"] for r in log if r["kind"] == "train"] == [40, 80, 120, 160, 200, 240, 280, 320]  # 120 written once


def test_time_budget_stops_the_run_evaluates_and_saves_and_a_resume_may_extend_it(tmp_path, monkeypatch):
    clock = iter(range(0, 10**6, 1))  # a fake wall clock: one second per reading
    monkeypatch.setattr(td3.time, "time", lambda: float(next(clock)))
    run_dir = tmp_path / "budget"
    summary = td3.main(loop_args(run_dir, model="scalar", total_timesteps=10_000, time_budget=30.0), env_fn=env_fn())
    stopped = summary["global_step"]
    assert 0 < stopped < 10_000
    ckpt = load_checkpoint(run_dir / "latest.pt")
    assert ckpt["global_step"] == stopped and 30.0 <= ckpt["wall_time"] < 40.0
    log = read_log(run_dir / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"][-1] == stopped  # the step it reached is evaluated

    summary = td3.main(loop_args(run_dir, model="scalar", total_timesteps=10_000, time_budget=60.0, resume=True),
                       env_fn=env_fn())
    assert stopped < summary["global_step"] < 10_000
    assert 60.0 <= load_checkpoint(run_dir / "latest.pt")["wall_time"] < 70.0  # the budget sums the segments
    with pytest.raises(ValueError, match="--time-budget"):
        td3.resolve_args(td3.Args(time_budget=0.0))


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
    assert load_policy(tmp_path / "scalar" / "best.pt").model == "scalar"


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


# ---------------------------------------------------------------------------------------------- levers beyond the dissertation
def test_privileged_critics_see_the_label_and_the_state_not_the_image():
    agent = tiny_agent("visual", critic_input="privileged")
    assert agent.qf1.encoder is None and agent.qf1.fc3.in_features == 3 + 23 + 6
    assert set(agent.aux_optimizers) == {"actor"}  # only the actor has an encoder to train
    batch = make_batch("visual")
    q = agent.qf1(agent.critic_obs(batch.obs, batch.obstacle_pos), batch.action)
    blank = {"image": torch.zeros_like(batch.obs["image"]), "state": batch.obs["state"]}
    torch.testing.assert_close(agent.qf1(agent.critic_obs(blank, batch.obstacle_pos), batch.action), q)
    moved = agent.qf1(agent.critic_obs(batch.obs, batch.obstacle_pos + 1.0), batch.action)
    assert not torch.allclose(moved, q)
    target = agent.critic_target(batch)  # the target's critics read the next label
    assert not torch.allclose(agent.critic_target(batch._replace(next_obstacle_pos=batch.next_obstacle_pos + 1.0)),
                              target)
    actor0 = params(agent.actor)
    assert {"critic_loss", "aux_loss_actor"} <= agent.update(batch).keys()
    assert "actor_loss" in agent.update(batch) and not same(params(agent.actor), actor0)
    with pytest.raises(ValueError, match="privileged"):
        td3.resolve_args(td3.Args(model="scalar", critic_input="privileged"))


def test_layer_norm_critic_is_invariant_to_the_scale_of_its_hidden_layers():
    agent = tiny_agent("scalar", critic_layer_norm=True)
    batch = make_batch("scalar")
    q = agent.qf1(batch.obs, batch.action)
    with torch.no_grad():
        agent.qf1.fc3.weight.mul_(10.0)
        agent.qf1.fc3.bias.mul_(10.0)
    torch.testing.assert_close(agent.qf1(batch.obs, batch.action), q, rtol=1e-4, atol=1e-4)
    plain = tiny_agent("scalar")
    assert sum(p.numel() for p in agent.qf1.parameters()) == sum(p.numel() for p in plain.qf1.parameters()) + 4 * 16


def test_fine_tuning_starts_from_the_policy_holds_the_actor_during_the_delay_and_anchors_it():
    student = tiny_agent("visual").actor
    with torch.no_grad():
        for p in student.parameters():  # a policy of its own, not the fresh agent's initialisation
            p.add_(0.05 * torch.randn_like(p))
    agent = tiny_agent("visual", critic_input="privileged", anchor_weight=1.0, actor_delay=4, actor_lr=1e-2)
    agent.start_from(student)
    assert same(params(agent.actor), params(student)) and same(params(agent.actor_target), params(student))
    batch = make_batch("visual")
    for _ in range(4):
        losses = agent.update(batch)
        assert "actor_loss" not in losses and "aux_loss_actor" not in losses
    assert same(params(agent.actor), params(student)) and same(params(agent.anchor), params(student))
    losses = agent.update(batch)  # update 5: the actor's auxiliary step resumes; its RL step waits for update 6
    assert "aux_loss_actor" in losses and "actor_loss" not in losses
    losses = agent.update(batch)
    assert {"actor_loss", "anchor_loss"} <= losses.keys() and not same(params(agent.actor), params(student))
    for _ in range(6):  # to update 12, an actor step
        losses = agent.update(batch)
    assert losses["anchor_loss"] > 0
    assert same(params(agent.anchor), params(student))  # the anchor stays the initial policy

    restored = tiny_agent("visual", critic_input="privileged", anchor_weight=1.0, actor_delay=4)
    restored.load_state_dict(agent.state_dict())
    assert same(params(restored.anchor), params(student)) and same(params(restored.actor), params(agent.actor))


def test_fine_tuning_run_evaluates_the_initial_policy_first_and_warms_up_with_it(tmp_path):
    td3.main(loop_args(tmp_path / "scratch", model="scalar", total_timesteps=80, eval_freq=80), env_fn=env_fn())
    args = loop_args(tmp_path / "tuned", model="scalar", total_timesteps=80, eval_freq=80, exploration_noise=0.0,
                     init_actor=tmp_path / "scratch" / "latest.pt", anchor_weight=0.5)
    td3.main(td3.resolve_args(args), env_fn=env_fn())
    log = read_log(tmp_path / "tuned" / "log.jsonl")
    assert [r["step"] for r in log if r["kind"] == "eval"] == [0, 80]
    initial = load_policy(tmp_path / "scratch" / "latest.pt").actor
    with np.load(tmp_path / "tuned" / "replay.npz") as f:  # warm-up (40 steps) by the initial actor, noise 0
        warm = slice(0, 40)
        expected = initial(torch.as_tensor(f["obs_state"][warm])).detach().numpy()
        np.testing.assert_allclose(f["action"][warm], expected, atol=1e-5)
    with pytest.raises(ValueError, match="init-actor"):
        td3.main(loop_args(tmp_path / "bad", init_actor=tmp_path / "scratch" / "latest.pt"), env_fn=env_fn())
    with pytest.raises(ValueError, match="--init-actor"):
        td3.resolve_args(td3.Args(anchor_weight=1.0))
    with pytest.raises(FileNotFoundError, match="no such file"):
        td3.resolve_args(td3.Args(init_actor=tmp_path / "missing.pt"))


def record_fake_demos(path: Path, seeds, model="scalar") -> list[int]:
    """Episodes of FakeVecEnv(1) under fixed actions, written as ms_visavoid.tools.demos writes them; their lengths."""
    import h5py

    lengths, episodes = [], []
    with h5py.File(path, "w") as f:
        for k, seed in enumerate(seeds):
            env = FakeVecEnv(1, model, seed)
            env.reset(seed=seed)
            actions, rewards, terminated = [], [], []
            while True:
                action = torch.full((1, 6), 0.3 * (-1) ** k)
                _, reward, term, trunc, _ = env.step(action)
                actions.append(action[0].numpy()), rewards.append(float(reward[0])), terminated.append(bool(term[0]))
                if term[0] or trunc[0]:
                    break
            group = f.create_group(f"traj_{k}")
            group["actions"], group["rewards"] = np.stack(actions), np.array(rewards, np.float32)
            group["terminated"] = np.array(terminated)
            lengths.append(len(actions))
            episodes.append({"episode_id": k, "episode_seed": seed, "reset_kwargs": {"seed": seed}})
    meta = {"env_info": {"env_id": "Gen3ReachAvoid-v1"}, "episodes": episodes}
    path.with_suffix(".json").write_text(json.dumps(meta))
    return lengths


def test_demonstrations_replay_into_a_buffer_and_fill_half_of_every_batch(tmp_path):
    from ms_visavoid.baselines.demonstrations import load_demonstrations

    lengths = record_fake_demos(tmp_path / "expert.h5", [3, 4, 5])
    demos = load_demonstrations(tmp_path / "expert.h5", "scalar", lambda seed: FakeVecEnv(1, "scalar", seed), n_step=3)
    assert demos.size == sum(lengths)  # n-step windows flushed at each episode's end: every step once
    assert set(demos.data["n_steps"].tolist()) <= {1, 2, 3} and demos.data["done"].sum() <= 3
    np.testing.assert_allclose(np.abs(demos.data["action"]), 0.3)

    summary = td3.main(loop_args(tmp_path / "run", model="scalar", total_timesteps=80, demos=tmp_path / "expert.h5",
                                 demo_ratio=0.5), env_fn=env_fn())
    assert summary["num_updates"] > 0
    batch = td3.sample_batch(make_buffer_with_rows(), demos, loop_args(tmp_path, batch_size=16, demo_ratio=0.25),
                             np.random.default_rng(0), torch.device("cpu"))
    assert len(batch.reward) == 16 and (batch.action[:12] == 7.0).all() and (batch.action[12:].abs() == 0.3).all()

    bad = tmp_path / "other.h5"
    record_fake_demos(bad, [3])
    import h5py

    with h5py.File(bad, "a") as f:
        f["traj_0"]["rewards"][1] += 1.0
    with pytest.raises(ValueError, match="episode 0 .*step 1 gives reward"):
        load_demonstrations(bad, "scalar", lambda seed: FakeVecEnv(1, "scalar", seed))
    with pytest.raises(FileNotFoundError, match="ms_visavoid.tools.demos"):
        load_demonstrations(tmp_path / "none.h5", "scalar", lambda seed: FakeVecEnv(1, "scalar", seed))
    with pytest.raises(ValueError, match="demo-ratio"):
        td3.resolve_args(td3.Args(demo_ratio=1.0))


def make_buffer_with_rows():
    buffer = make_buffer(64, "scalar")
    batch = make_batch("scalar", n=64)
    buffer.add(batch.obs, torch.full((64, 6), 7.0), batch.reward, batch.next_obs, batch.done, batch.obstacle_pos,
               batch.next_obstacle_pos)
    return buffer


def test_overlap_steps_the_workers_during_the_updates_and_owes_nothing_at_a_checkpoint(tmp_path):
    plain = td3.main(loop_args(tmp_path / "plain", model="scalar"), env_fn=env_fn())
    overlapped = td3.main(loop_args(tmp_path / "overlap", model="scalar", overlap=True), env_fn=env_fn())
    assert overlapped["num_updates"] == plain["num_updates"] == 41  # every update owed is made before each save
    assert overlapped["global_step"] == plain["global_step"] == 200
    ckpt = load_checkpoint(tmp_path / "overlap" / "latest.pt")
    assert ckpt["num_updates"] == 41



def test_reward_weights_train_on_a_weighted_sum_of_the_tasks_terms(scalar_envs):
    """--reward-weights: 1 1 1 1 stores the task's reward itself; other weights the weighted sum of its four terms
    (which add up to the reward); a weight that is not finite, or demonstrations with their recorded rewards, refused."""
    scalar_envs.reset(seed=4)
    for _ in range(3):
        _, reward, _, _, info = scalar_envs.step(torch.zeros(scalar_envs.num_envs, 6))
    final = info["final_info"]
    assert td3.learner_reward(reward, final, td3.TASK_REWARD) is reward
    torch.testing.assert_close(td3.learner_reward(reward, final, (0.5, 0.5, 0.5, 0.5)), reward / 2)
    torch.testing.assert_close(td3.learner_reward(reward, final, (0.0, 2.0, 0.0, 0.0)), 2 * final["reward_obstacle"])
    assert (final["reward_obstacle"] != 0).any()
    with pytest.raises(ValueError, match="--reward-weights must be 4 finite numbers"):
        td3.resolve_args(td3.Args(reward_weights=(1.0, float("nan"), 1.0, 1.0)))
    with pytest.raises(ValueError, match="--demos replays the recorded rewards"):
        td3.resolve_args(td3.Args(reward_weights=(0.0, 0.0, 0.0, 1.0), demos=Path("demos/expert.h5")))


def test_collision_weight_prices_a_contact_apart_from_success():
    """--collision-weight scales the outcome term's collision penalty and leaves its success reward: on steps that end
    in a success, a collision or neither, the learner's outcome is +20, -15 * w or 0 (the task's own at w = 1)."""
    outcome = torch.tensor([20.0, -15.0, 0.0])
    final = {"reward_target": torch.tensor([0.0, -1.0, -2.0]), "reward_obstacle": torch.tensor([0.0, -0.5, -0.1]),
             "reward_decoupling": torch.zeros(3), "reward_outcome": outcome}
    reward = sum(final.values())
    assert td3.learner_reward(reward, final, td3.TASK_REWARD, 1.0) is reward
    torch.testing.assert_close(td3.learner_reward(reward, final, (0.0, 0.0, 0.0, 1.0), 5.0),
                               torch.tensor([20.0, -75.0, 0.0]))
    torch.testing.assert_close(td3.learner_reward(reward, final, td3.TASK_REWARD, 2.0),
                               reward + torch.tensor([0.0, -15.0, 0.0]))
    for bad in (-1.0, float("inf")):
        with pytest.raises(ValueError, match="--collision-weight must be a finite number >= 0"):
            td3.resolve_args(td3.Args(collision_weight=bad))
    with pytest.raises(ValueError, match="--demos replays the recorded rewards"):
        td3.resolve_args(td3.Args(collision_weight=5.0, demos=Path("demos/expert.h5")))


def test_a_saturated_actor_comes_back_only_with_the_preactivation_penalty():
    torch.manual_seed(0)
    batch = make_batch("scalar")

    def saturated(penalty):
        agent = tiny_agent("scalar", policy_frequency=1, actor_lr=1e-2, preactivation_penalty=penalty)
        with torch.no_grad():  # every action at +-1 whatever the state: a constant bang action, as a collapsed run's
            agent.actor.fc5.bias.copy_(torch.tensor([20.0, 20.0, -20.0, -20.0, -20.0, -20.0]))
        return agent

    plain, penalised = saturated(0.0), saturated(1e-2)
    torch.testing.assert_close(plain.actor.preactivation(batch.obs).tanh(), plain.actor(batch.obs))
    for _ in range(300):
        plain.actor_step(batch, batch.obs)
        losses = penalised.actor_step(batch, batch.obs)
    assert "preactivation_sq" in losses
    assert (plain.actor(batch.obs).abs() > 0.999).all()  # no gradient through the flat tanh: it stays saturated
    assert penalised.actor.preactivation(batch.obs).abs().max() < 5 and (penalised.actor(batch.obs).abs() < 0.999).any()
    with pytest.raises(ValueError, match="--preactivation-penalty must be >= 0"):
        td3.resolve_args(td3.Args(preactivation_penalty=-1.0))


class _PeakedQ(torch.nn.Module):
    """A critic whose value peaks at the action ``best`` (every dimension), whatever the state."""

    def __init__(self, best: float):
        super().__init__()
        self.best = best

    def forward(self, obs, action):
        return -((action - self.best) ** 2).sum(1, keepdim=True)


@pytest.mark.parametrize("update", ["dpg", "crr"])
def test_crr_moves_the_actor_only_towards_the_tried_actions_the_critic_rates_above_its_own(update):
    """The critic prefers 0.8; half the batch tried 0.3 (better than where the actor starts, near 0), half -0.5
    (worse). TD3's gradient follows the critic to 0.8; CRR's filtered regression goes to about the tried 0.3 (once past
    it a row's tried action rates below the actor's and drops out; Adam's momentum carries a little further) and
    ignores the rows that tried -0.5, which a plain regression onto the batch's actions would fit too."""
    agent = tiny_agent("scalar", actor_update=update, actor_lr=1e-3)
    agent.qf1 = _PeakedQ(0.8)
    batch = make_batch("scalar", n=64)
    tried = torch.where(torch.arange(64)[:, None] % 2 == 0, 0.3, -0.5).expand_as(batch.action).contiguous()
    batch = batch._replace(action=tried)
    assert agent.actor(batch.obs).abs().mean() < 0.2
    for _ in range(1000):
        losses = agent.actor_step(batch, agent.critic_obs(batch.obs, batch.obstacle_pos))
    action = agent.actor(batch.obs).detach()
    good, bad = action[0::2].mean().item(), action[1::2].mean().item()
    if update == "dpg":
        assert good == pytest.approx(0.8, abs=0.06) and bad == pytest.approx(0.8, abs=0.06)
    else:
        assert 0.25 < good < 0.5 and 0.0 < bad < 0.5 and "crr_better_share" in losses
    with pytest.raises(ValueError, match="actor_update must be 'dpg' or 'crr'"):
        tiny_agent("scalar", actor_update="awac")


def test_failed_scenes_are_replayed_until_solved_and_survive_a_resume(tmp_path, monkeypatch):
    """--replay-failed-scenes: an episode that fails (once the actor acts) puts its seed on the list the environments
    replay from, a replayed scene that is then solved leaves it; the list is saved with the run and given back to
    the environments of a resumed one."""
    stats, envs, scenes = Means(), FakeVecEnv(3, "scalar"), []
    replay = common.SceneReplay(envs, 0.5, scenes)

    def ended(seeds, success):
        final = {"episode_seed": torch.tensor(seeds), "success": torch.tensor(success)}
        return None, None, torch.ones(3, dtype=torch.bool), torch.zeros(3, dtype=torch.bool), {"final_info": final}

    replay.track(ended([5, 6, 7], [False, True, False]), stats)
    assert scenes == [5, 7] and envs.replay_calls == [([5, 7], 0.5)]  # the run state's list, updated in place
    replay.track(ended([7, 8, 5], [True, False, False]), stats)
    assert scenes == [5, 8] and envs.replay_calls[-1] == ([5, 8], 0.5)
    assert stats.pop()["train_replayed"] == pytest.approx(2 / 6)
    replay.track(ended([9, 10, 11], [False] * 3), stats, active=False)  # td3.py's warm-up: uniform actions
    assert len(envs.replay_calls) == 2 and scenes == [5, 8]
    monkeypatch.setattr(common, "FAILED_SCENES_KEPT", 3)
    replay.track(ended([9, 10, 11], [False] * 3), stats)
    assert scenes == [9, 10, 11]  # the latest kept
    common.SceneReplay(envs, 0.5, scenes)
    assert envs.replay_calls[-1] == ([9, 10, 11], 0.5)  # a resumed run's list goes back to the environments
    with pytest.raises(ValueError, match="--replay-failed-scenes"):
        td3.resolve_args(td3.Args(replay_failed_scenes=1.5))

    run_dir = tmp_path / "replay"
    fn = env_fn()
    td3.main(loop_args(run_dir, model="scalar", replay_failed_scenes=0.5), env_fn=fn)
    saved = load_checkpoint(run_dir / "latest.pt")["failed_scenes"]
    assert saved and fn.made[0].replay_calls[-1] == (saved, 0.5)
    train_lines = [r for r in read_log(run_dir / "log.jsonl") if r["kind"] == "train"]
    assert any({"failed_scenes", "train_replayed"} <= r.keys() for r in train_lines)
    fn = env_fn()
    td3.main(loop_args(run_dir, model="scalar", replay_failed_scenes=0.5, total_timesteps=240, resume=True), env_fn=fn)
    assert fn.made[0].replay_calls[0] == (saved, 0.5)
