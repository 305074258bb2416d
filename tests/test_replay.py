"""baselines.replay: the replay buffer and n-step returns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ms_visavoid.baselines.replay import NStepReturns, replay_memory_bytes
from ms_visavoid.spec import STATE_DIM
from tests.fakes import make_batch, make_buffer, spaces, tiny_agent


# ---------------------------------------------------------------------------------------------- replay buffer
def rows(model, ids):
    n = len(ids)
    ids_f = torch.as_tensor(ids, dtype=torch.float32)
    state = ids_f[:, None].repeat(1, STATE_DIM + (3 if model == "scalar" else 0))
    image = torch.as_tensor(ids, dtype=torch.uint8)[:, None, None, None].repeat(1, 1, 64, 64)
    obs = state if model == "scalar" else {"image": image, "state": state}
    next_obs = state + 0.5 if model == "scalar" else {"image": image + 100, "state": state + 0.5}
    label = ids_f[:, None].repeat(1, 3)
    return obs, torch.zeros(n, 6), ids_f, next_obs, torch.zeros(n, dtype=torch.bool), label, label


def test_replay_buffer_stores_uint8_images_and_wraps_around(tmp_path):
    buffer = make_buffer(5, "visual")
    buffer.add(*rows("visual", [0, 1, 2]))
    buffer.add(*rows("visual", [3, 4, 5, 6]))
    assert buffer.size == 5 and buffer.pos == 2
    assert buffer.data["obs_image"].dtype == np.uint8 and buffer.data["obs_image"].shape == (5, 1, 64, 64)
    assert buffer.data["reward"].tolist() == [5, 6, 2, 3, 4]  # 0 and 1, the oldest, overwritten
    assert buffer.data["obs_image"][:, 0, 0, 0].tolist() == [5, 6, 2, 3, 4]
    assert sum(v.nbytes for v in buffer.data.values()) == replay_memory_bytes(5, *spaces("visual"))

    batch = buffer.sample(64, np.random.default_rng(0))
    assert batch.obs["image"].dtype == torch.uint8 and batch.done.dtype == torch.float32
    ids = batch.reward
    assert set(ids.tolist()) <= {2.0, 3.0, 4.0, 5.0, 6.0}
    torch.testing.assert_close(batch.obs["state"][:, 0], ids)
    torch.testing.assert_close(batch.next_obs["state"][:, 0], ids + 0.5)
    torch.testing.assert_close(batch.obs["image"][:, 0, 0, 0].float(), ids)
    torch.testing.assert_close(batch.obstacle_pos[:, 0], ids)

    buffer.save(tmp_path / "replay.npz", step=7)
    restored = make_buffer(5, "visual")
    assert restored.load(tmp_path / "replay.npz") == 7
    assert (restored.pos, restored.size) == (2, 5)
    assert all(np.array_equal(restored.data[k], v) for k, v in buffer.data.items())
    with pytest.raises(ValueError, match="replay.npz"):
        make_buffer(6, "visual").load(tmp_path / "replay.npz")


def test_replay_memory_figures():
    assert replay_memory_bytes(200_000, *spaces("visual")) == 200_000 * 8_430  # 1.69 GB: two 4,096-byte images
    assert replay_memory_bytes(200_000, *spaces("scalar")) == 200_000 * 262
    scalar = make_buffer(3, "scalar")
    scalar.add(*rows("scalar", [1, 2]))
    batch = scalar.sample(4, np.random.default_rng(0))
    assert batch.obs.shape == (4, 26) and batch.next_obs.shape == (4, 26)


def test_replay_buffer_reads_files_saved_before_n_step_returns(tmp_path):
    buffer = make_buffer(4, "scalar")
    buffer.add(*rows("scalar", [1, 2, 3]))
    buffer.save(tmp_path / "replay.npz", step=3)
    with np.load(tmp_path / "replay.npz") as f:
        old = {k: f[k] for k in f.files if k != "n_steps"}
    np.savez(tmp_path / "old.npz", **old)
    restored = make_buffer(4, "scalar")
    assert restored.load(tmp_path / "old.npz") == 3
    assert restored.data["n_steps"][:3].tolist() == [1, 1, 1]


def step_rows(t, n=2):
    """One step of ``n`` scalar environments whose values name the step t: obs t, action -t, next obs t + 0.5, reward 10^t."""
    obs = torch.full((n, 26), float(t))
    label = torch.full((n, 3), float(t))
    return obs, torch.full((n, 6), -float(t)), torch.full((n,), 10.0**t), obs + 0.5, label + 0.5


def test_n_step_returns_sum_discounted_rewards_and_stop_at_episode_ends():
    gamma, nstep = 0.5, NStepReturns(3, 0.5)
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
    out = NStepReturns(1, 0.99).push(obs, action, reward, next_obs, d, e, obs[:, :3], next_label)
    for got, want in zip(out, (obs, action, reward, next_obs, d, obs[:, :3], next_label, torch.ones(2)), strict=True):
        assert torch.equal(got.to(want.dtype), want)


def test_critic_target_discounts_n_step_returns_by_gamma_to_the_n():
    agent = tiny_agent("scalar")
    for net in (agent.qf1_target, agent.qf2_target):
        net.fc5.weight.data.zero_()
        net.fc5.bias.data.fill_(2.0)
    batch = make_batch("scalar")._replace(n_steps=torch.full((32,), 3, dtype=torch.uint8))
    torch.testing.assert_close(agent.critic_target(batch), batch.reward + 0.99**3 * (1 - batch.done) * 2.0)
