"""ms_visavoid.tools.evaluation, the one evaluation path: the count rule, determinism, and what each record holds."""

from __future__ import annotations

import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from ms_visavoid.policies import NaivePolicy, load_policy
from ms_visavoid.spec import GREY
from ms_visavoid.tools.evaluation import episode_quotas, evaluate, obstacle_position_error
from ms_visavoid.vector import make_vec_env

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- the count rule
class SeededFakeEnv:
    """ms_visavoid.vector's contract on a toy: row i's k-th episode has seed ``seed + i + k n``, lasts 2 + seed % 3
    steps (so rows finish at different rates) and succeeds when its seed is even."""

    def __init__(self, num_envs):
        self.num_envs, self.seed = num_envs, 0

    def reset(self, seed=None):
        self.seed = self.seed if seed is None else seed
        self.seeds = self.seed + torch.arange(self.num_envs)
        self.t = torch.zeros(self.num_envs, dtype=torch.int64)
        return self._obs(), {}

    def _obs(self):
        return torch.stack([self.seeds.float(), self.t.float()], 1)

    def step(self, action):
        self.t += 1
        terminated = self.t >= 2 + self.seeds % 3
        truncated = torch.zeros_like(terminated)
        success = terminated & (self.seeds % 2 == 0)
        final_info = {"success": success, "fail": terminated & ~success, "episode_seed": self.seeds.clone()}
        final_obs = self._obs()
        self.seeds = torch.where(terminated, self.seeds + self.num_envs, self.seeds)
        self.t[terminated] = 0
        reward = torch.ones(self.num_envs)
        return self._obs(), reward, terminated, truncated, {"final_observation": final_obs, "final_info": final_info}


class ListRecorder:
    """Records what evaluate hands a recorder; wants episodes 1 and 2 only."""

    def __init__(self):
        self.calls, self.steps = [], defaultdict(list)

    def begin(self, envs, policy, seed):
        self.calls.append(("begin", seed))

    def select(self, episode):
        return (episode == 1) | (episode == 2)

    def record_step(self, rows, episode, obs, action, reward, info, prediction, done):
        assert prediction is not None and prediction.shape == (len(rows), 3)
        for i in np.flatnonzero(rows):
            self.steps[int(episode[i])].append((int(info["episode_seed"][i]), int(obs[i, 1]), bool(done["terminated"][i])))

    def end(self):
        self.calls.append(("end", None))


class ZeroPolicy:
    def __call__(self, obs):
        return torch.zeros(len(obs), 6)

    def predict_obstacle(self, obs):
        return torch.zeros(len(obs), 3)


def test_quotas_and_fixed_episode_set_whatever_the_batch():
    assert episode_quotas(7, 3).tolist() == [3, 2, 2]
    assert episode_quotas(2, 4).tolist() == [1, 1, 0, 0]
    results = [evaluate(ZeroPolicy(), SeededFakeEnv(n), episodes=7, seed=100) for n in (1, 3, 4)]
    for result in results:
        # exactly the episodes seeded 100 .. 106 (the first 7 to finish on 3 rows would repeat the short ones)
        assert [r["seed"] for r in result["records"]] == list(range(100, 107))
        assert [r["length"] for r in result["records"]] == [2 + s % 3 for s in range(100, 107)]
        assert result["success_rate"] == pytest.approx(4 / 7) and result["fail_rate"] == pytest.approx(3 / 7)
        assert result["timeout_rate"] == 0 and result["episodes"] == 7
        assert result["episode_length"] == pytest.approx(np.mean([2 + s % 3 for s in range(100, 107)]))
        assert [r["return"] for r in result["records"]] == [float(r["length"]) for r in result["records"]]

    recorder = ListRecorder()
    evaluate(ZeroPolicy(), SeededFakeEnv(3), episodes=7, recorder=recorder, seed=100)
    assert recorder.calls == [("begin", 100), ("end", None)]
    assert sorted(recorder.steps) == [1, 2]
    for j, steps in recorder.steps.items():
        length = 2 + (100 + j) % 3
        # every step of the selected episode, with its post-step observation, the last one terminal
        assert steps == [(100 + j, t + 1, t + 1 == length) for t in range(length)]


# ---------------------------------------------------------------------------------------------- determinism
def test_naive_evaluation_is_deterministic_and_independent_of_batch_and_model(visual_envs, scalar_envs):
    a = evaluate(NaivePolicy("scalar"), scalar_envs, 3, seed=0)
    b = evaluate(NaivePolicy("scalar"), scalar_envs, 3, seed=0)
    assert a == b
    assert [r["seed"] for r in a["records"]] == [0, 1, 2]
    other = evaluate(NaivePolicy("scalar"), scalar_envs, 3, seed=500)
    assert [r["return"] for r in other["records"]] != [r["return"] for r in a["records"]]
    # the visual observation (rendered camera) gives the same episodes
    visual = evaluate(NaivePolicy("visual"), visual_envs, 3, seed=0)
    perception = ("obstacle_pixels", "obstacle_hidden", "obstacle_pixels_each", "obstacle_hidden_each", "obstacle_shape")
    assert [{k: v for k, v in r.items() if k not in perception} for r in visual["records"]] == a["records"]
    # one env instead of two: the same episodes, each once
    single = make_vec_env(1, "scalar", seed=0, num_workers=0)
    try:
        assert evaluate(NaivePolicy("scalar"), single, 3, seed=0)["records"] == a["records"]
    finally:
        single.close()


class OffsetEstimate(NaivePolicy):
    """The naive policy (scalar) with an obstacle estimate 3 cm off the true centre, which its observation holds."""

    def predict_obstacle(self, obs):
        return obs[:, 0:3] + torch.tensor([0.0, 0.03, 0.0])


def test_obstacle_estimate_error_is_recorded_per_episode(scalar_envs):
    plain = evaluate(NaivePolicy("scalar"), scalar_envs, 3, seed=0)
    estimated = evaluate(OffsetEstimate("scalar"), scalar_envs, 3, seed=0)
    assert "obstacle_error" not in plain and all("obstacle_error" not in r for r in plain["records"])
    assert [r["obstacle_error"] for r in estimated["records"]] == pytest.approx([0.03] * 3, abs=1e-5)
    assert estimated["obstacle_error"] == pytest.approx(0.03, abs=1e-5)
    # along each axis: all of it in y
    assert all(r["obstacle_error_xyz"] == pytest.approx([0.0, 0.03, 0.0], abs=1e-5) for r in estimated["records"])
    assert estimated["obstacle_error_xyz"] == pytest.approx([0.0, 0.03, 0.0], abs=1e-5)
    assert estimated["obstacle_error_each"] == pytest.approx([0.03], abs=1e-5)  # one obstacle
    # the estimate changes nothing else
    errors = ("obstacle_error", "obstacle_error_xyz", "obstacle_error_each")
    assert [{k: v for k, v in r.items() if k not in errors} for r in estimated["records"]] == plain["records"]


def test_the_estimate_of_several_obstacles_is_matched_to_them_whatever_its_order():
    """obstacle_position_error: an estimate listing three obstacles in another order than the label's is exact; one
    obstacle 5 cm off counts as that obstacle's error alone."""
    centres = torch.tensor([[[0.1, 0.2, 0.3], [0.4, -0.1, 0.5], [-0.2, 0.3, 0.6]]])
    label = torch.cat([centres, torch.ones(1, 3, 6)], -1).reshape(1, 27)  # centre, then 6 more values each
    info = {"obstacle_label": label, "obstacle_pos": centres}
    shuffled = label.reshape(1, 3, 9)[:, [1, 2, 0]].reshape(1, 27)
    assert torch.linalg.norm(obstacle_position_error(shuffled, info), dim=-1).max() < 1e-9
    off = shuffled.reshape(1, 3, 9).clone()
    off[0, 0, 2] += 0.05  # slot 0 holds the label's obstacle 1
    distance = torch.linalg.norm(obstacle_position_error(off.reshape(1, 27), info), dim=-1)[0]
    assert distance.tolist() == pytest.approx([0.0, 0.05, 0.0])


class SeededImageEnv(SeededFakeEnv):
    """SeededFakeEnv with a segmentation image: at an episode's step t the obstacle shows as t pixels (none at the
    first step) beside 5 arm pixels."""

    def _obs(self):
        image = torch.zeros(self.num_envs, 1, 64, 64, dtype=torch.uint8)
        for i, t in enumerate(self.t.tolist()):
            image[i, 0, 0, :t] = GREY["obstacle"]
            image[i, 0, 1, :5] = GREY["arm"]
        return {"image": image, "state": torch.stack([self.seeds.float(), self.t.float()], 1)}


class ImageZeroPolicy:
    def __call__(self, obs):
        return torch.zeros(len(obs["state"]), 6)


def test_obstacle_visibility_is_recorded_per_episode_for_image_observations(visual_envs, scalar_envs):
    result = evaluate(ImageZeroPolicy(), SeededImageEnv(3), episodes=7, seed=100)
    for r in result["records"]:
        steps = r["length"]  # it acted on images with 0, 1, .., steps - 1 obstacle pixels
        assert r["obstacle_pixels"] == pytest.approx((steps - 1) / 2) and r["obstacle_hidden"] == pytest.approx(1 / steps)
    assert result["obstacle_hidden"] == pytest.approx(np.mean([1 / r["length"] for r in result["records"]]))
    # on the task: the sphere shows in the naive policy's images, and a scalar observation has no such field
    visual = evaluate(NaivePolicy("visual"), visual_envs, 2, seed=0)
    assert all(r["obstacle_pixels"] > 0 and 0 <= r["obstacle_hidden"] < 1 for r in visual["records"])
    # one obstacle, no segmentation noise: its own pixels (the task's info, for the observation acted on) are the
    # obstacle class's pixels of the image, step by step
    for r in visual["records"]:
        assert r["obstacle_pixels_each"] == pytest.approx([r["obstacle_pixels"]])
        assert r["obstacle_hidden_each"] == pytest.approx([r["obstacle_hidden"]]) and r["obstacle_shape"] == [0]
    scalar = evaluate(NaivePolicy("scalar"), scalar_envs, 1, seed=0)
    assert not {"obstacle_hidden", "obstacle_hidden_each"} & set(scalar)


def test_records_keep_the_scene(scalar_envs):
    """Each record holds its episode's target and obstacle: the positions a reset with that seed draws."""
    records = evaluate(NaivePolicy("scalar"), scalar_envs, 3, seed=40)["records"]
    single = make_vec_env(1, "scalar", seed=0, num_workers=0)
    try:
        for r in records:
            _, info = single.reset(seed=r["seed"])
            assert r["target_pos"] == pytest.approx(info["target_pos"][0].tolist(), abs=1e-6)
            assert r["obstacle_pos"] == pytest.approx(info["obstacle_pos"][0].tolist(), abs=1e-6)
    finally:
        single.close()
    assert len({tuple(r["target_pos"]) for r in records}) == 3


def test_random_evaluation_is_deterministic_per_seed(scalar_envs):
    a = evaluate(load_policy("random", model="scalar", seed=3), scalar_envs, 2, seed=0)
    b = evaluate(load_policy("random", model="scalar", seed=3), scalar_envs, 2, seed=0)
    assert a == b
    c = evaluate(load_policy("random", model="scalar", seed=4), scalar_envs, 2, seed=1000)
    assert [r["return"] for r in c["records"]] != [r["return"] for r in a["records"]]
    assert all(r["length"] > 0 for r in a["records"])


def test_git_commit_names_the_code_and_says_when_it_was_edited(tmp_path):
    from ms_visavoid.tools.evaluation import git_commit

    assert git_commit(tmp_path) == "unknown"  # not a repository
    run = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)  # noqa: E731
    run("init", "-q")
    (tmp_path / "f.py").write_text("x = 1\n")
    run("add", "f.py")
    run("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    (tmp_path / "untracked.txt").write_text("ignored")
    assert git_commit(tmp_path) == head
    (tmp_path / "f.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == head + "+dirty"
