"""Tests of ms_visavoid.evaluation (the one evaluation path), ms_visavoid.viz (Rerun review), eval/evaluate.py and
eval/plot.py. The task runs in this process (num_workers=0) on a few short episodes."""

from __future__ import annotations

import importlib.util
import io
import json
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from ms_visavoid import evaluation
from ms_visavoid.evaluation import episode_quotas, evaluate, load_any_policy
from ms_visavoid.policies import NaivePolicy, RandomPolicy
from ms_visavoid.vector import make_vec_env
from ms_visavoid.wrappers import GREY

REPO = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(f"eval_{name}", REPO / "eval" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def visual_envs():
    envs = make_vec_env(2, "visual", seed=0, num_workers=0)
    yield envs
    envs.close()


@pytest.fixture(scope="module")
def scalar_envs():
    envs = make_vec_env(2, "scalar", seed=0, num_workers=0)
    yield envs
    envs.close()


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
    perception = ("obstacle_pixels", "obstacle_hidden")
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
    # the estimate changes nothing else
    errors = ("obstacle_error", "obstacle_error_xyz")
    assert [{k: v for k, v in r.items() if k not in errors} for r in estimated["records"]] == plain["records"]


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
    assert "obstacle_hidden" not in evaluate(NaivePolicy("scalar"), scalar_envs, 1, seed=0)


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
    a = evaluate(load_any_policy("random", 3, model="scalar"), scalar_envs, 2, seed=0)
    b = evaluate(load_any_policy("random", 3, model="scalar"), scalar_envs, 2, seed=0)
    assert a == b
    c = evaluate(load_any_policy("random", 4, model="scalar"), scalar_envs, 2, seed=1000)
    assert [r["return"] for r in c["records"]] != [r["return"] for r in a["records"]]
    assert all(r["length"] > 0 for r in a["records"])


# ---------------------------------------------------------------------------------------------- policies
def test_load_any_policy_names_checkpoints_and_errors(tmp_path, monkeypatch):
    assert isinstance(load_any_policy("random", 0), RandomPolicy)
    naive, aligned = load_any_policy("naive", 0, model="scalar"), load_any_policy("naive-align", 0)
    assert isinstance(naive, NaivePolicy) and not naive.align and naive.model == "scalar"
    assert aligned.align and aligned.model == "visual"

    td3 = evaluation.load_td3()
    torch.manual_seed(0)
    agent = td3.TD3("visual", hidden_dim=16, feature_dim=8)
    path = tmp_path / "tiny.pt"
    td3.atomic_torch_save(td3.checkpoint_payload(td3.Args(), agent, td3.TrainState(), np.random.default_rng(0)), path)
    policy = load_any_policy(str(path), 0)
    obs = {"image": torch.zeros(2, 1, 64, 64, dtype=torch.uint8), "state": torch.zeros(2, 23)}
    assert policy.model == "visual" and policy(obs).shape == (2, 6) and policy.predict_obstacle(obs).shape == (2, 3)

    with pytest.raises(ValueError, match="unknown policy 'nave'"):
        load_any_policy("nave", 0)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_any_policy(str(tmp_path / "missing.pt"), 0)
    monkeypatch.setattr(evaluation, "__file__", str(tmp_path / "site" / "ms_visavoid" / "evaluation.py"))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"cannot find baselines/td3.py.*pip install -e"):
        evaluation.find_td3_file()


# ---------------------------------------------------------------------------------------------- eval/evaluate.py
def test_evaluate_cli_writes_every_field(tmp_path):
    cli = load_script("evaluate")
    out, md = tmp_path / "naive.json", tmp_path / "naive.md"
    argv = ["--policy", "naive", "--episodes", "2", "--seeds", "3", "5", "--num-envs", "2", "--num-workers", "0",
            "--json", str(out), "--md", str(md)]
    cli.main(argv)
    result = json.loads(out.read_text())
    for key in ("policy", "model", "seeds", "episodes_per_seed", "per_seed", "command", "git_commit", "wall_time_s",
                "num_envs", "num_workers", "dissertation"):
        assert key in result, key
    assert result["command"] == "python eval/evaluate.py " + " ".join(argv)
    assert re.fullmatch(r"unknown|[0-9a-f]{40}(\+dirty)?", result["git_commit"])
    assert [s["seed"] for s in result["per_seed"]] == [3, 5]
    for metric in ("success_rate", "fail_rate", "timeout_rate", "episodic_reward", "episode_length"):
        values = [s[metric] for s in result["per_seed"]]
        assert result[metric] == pytest.approx({"mean": np.mean(values), "std": np.std(values)})
    for s in result["per_seed"]:
        first = 1_000_000_000 + s["seed"] * 100_000
        assert [r["seed"] for r in s["records"]] == [first, first + 1]
        assert s["success_rate"] + s["fail_rate"] + s["timeout_rate"] == pytest.approx(1.0)
        assert all((r["collision"] in ("obstacle", "workspace", "self")) == r["fail"] for r in s["records"])
        kinds = sum(s[f"collision_{k}_rate"] for k in ("obstacle", "workspace", "self"))
        assert kinds == pytest.approx(s["fail_rate"])
        assert s["episodic_reward"] == pytest.approx(np.mean([r["return"] for r in s["records"]]))
    assert result["per_seed"][0]["records"] != result["per_seed"][1]["records"]
    text = md.read_text()
    assert "| policy | success rate (%) | episodic reward | episode length |" in text
    assert "| Naive (dissertation, 5 seeds) | 48.48 ± 1.60 | -41.49 ± 0.62 | 44.82 ± 0.76 |" in text
    sr = result["success_rate"]
    assert f"| naive (ours, 2 seeds × 2 episodes) | {100 * sr['mean']:.2f} ± {100 * sr['std']:.2f} |" in text
    assert "obstacle_hidden" not in result and "hidden" not in text  # the scalar observation has no image
    # on the camera image: how much of the obstacle the policy saw, per seed and over seeds
    visual = cli.main(["--policy", "naive", "--model", "visual", "--episodes", "1", "--seeds", "3", "--num-envs", "1",
                       "--num-workers", "0", "--md", str(md)])
    hidden = visual["per_seed"][0]["obstacle_hidden"]
    assert visual["obstacle_hidden"] == {"mean": hidden, "std": 0.0} and visual["obstacle_pixels"]["mean"] > 0
    assert f"is hidden (out of the picture or behind the arm) on {100 * hidden:.2f} ± 0.00 % of the steps" in md.read_text()


# ---------------------------------------------------------------------------------------------- Rerun recording
class PredictingNaive(NaivePolicy):
    """The naive policy with a stub obstacle estimate: 5 cm above the target."""

    def predict_obstacle(self, obs):
        return obs["state"][:, 0:3] + torch.tensor([0.0, 0.0, 0.05])


def read_rrd(path: Path) -> dict[str, list[dict]]:
    """Entity path -> its temporal rows (dicts of column values), sorted by the step timeline."""
    from rerun.chunk import RrdReader

    rows = defaultdict(list)
    for chunk in RrdReader(path).stream().filter(is_static=False):
        rows[chunk.entity_path].extend(chunk.to_record_batch().to_pylist())
    return {k: sorted(v, key=lambda r: r["step"]) for k, v in rows.items()}


def column(rows: list[dict], name: str) -> np.ndarray:
    return np.array([r[name] for r in rows], dtype=np.float64)


def test_recording_holds_the_episodes_and_reads_back(tmp_path, visual_envs):
    from ms_visavoid.viz import EpisodeRecorder, arm_radii

    path = tmp_path / "review.rrd"
    with EpisodeRecorder(path, max_episodes=2) as recorder:
        result = evaluate(PredictingNaive("visual"), visual_envs, 3, recorder=recorder, seed=0)
    assert result["records"] == evaluate(PredictingNaive("visual"), visual_envs, 3, seed=0)["records"]
    lengths = [r["length"] for r in result["records"][:2]]  # only the first 2 of 3 episodes are recorded
    total = sum(lengths)
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr

    data = read_rrd(path)
    reward = data["/metrics/reward/total"]
    assert [r["step"] for r in reward] == list(range(total))
    assert [r["episode"] for r in reward] == [0] * lengths[0] + [1] * lengths[1]
    assert [r["episode_step"] for r in reward] == [*range(lengths[0]), *range(lengths[1])]
    values = column(reward, "Scalars:scalars")[:, 0]
    assert values[: lengths[0]].sum() == pytest.approx(result["records"][0]["return"], abs=1e-4)
    assert values[lengths[0]:].sum() == pytest.approx(result["records"][1]["return"], abs=1e-4)
    terms = sum(column(data[f"/metrics/reward/{k}"], "Scalars:scalars")[:, 0]
                for k in ("target", "obstacle", "decoupling", "outcome"))
    np.testing.assert_allclose(terms, values, atol=1e-5)
    for name in ("distance/target", "distance/obstacle", "distance/decoupling", "distance/obstacle_prediction_error"):
        assert len(data[f"/metrics/{name}"]) == total, name
    assert np.array(data["/metrics/action"][0]["Scalars:scalars"]).shape == (6,)

    images = np.array([r["SegmentationImage:buffer"][0] for r in data["/camera/segmentation"]], dtype=np.uint8)
    assert images.shape == (total, 64 * 64)
    assert set(np.unique(images)) <= {0, 85, 255} and {85, 255} <= set(np.unique(images))

    # one target and one obstacle per episode, at its first step
    target, obstacle = data["/world/target"], data["/world/obstacle"]
    assert [r["step"] for r in target] == [r["step"] for r in obstacle] == [0, lengths[0]]
    assert all(r["Ellipsoids3D:half_sizes"] == [pytest.approx([0.075] * 3)] for r in obstacle)
    tool = np.array([r["Points3D:positions"][0] for r in data["/world/tool_point"]])
    assert tool.shape == (total, 3) and len(data["/world/agent"]) == total
    prediction = np.array([r["Ellipsoids3D:centers"][0] for r in data["/world/obstacle_predicted"]])
    d_target = column(data["/metrics/distance/target"], "Scalars:scalars")[:, 0]
    d_obstacle = column(data["/metrics/distance/obstacle"], "Scalars:scalars")[:, 0]
    error = column(data["/metrics/distance/obstacle_prediction_error"], "Scalars:scalars")[:, 0]
    for e, (start, length) in enumerate(zip([0, lengths[0]], lengths, strict=True)):
        sl = slice(start, start + length)
        goal = np.array(target[e]["Points3D:positions"][0])
        centre = np.array(obstacle[e]["Ellipsoids3D:centers"][0])
        np.testing.assert_allclose(prediction[sl] - goal, np.tile([0, 0, 0.05], (length, 1)), atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(tool[sl] - goal, axis=1), d_target[sl], atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(tool[sl] - centre, axis=1), d_obstacle[sl], atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(prediction[sl] - centre, axis=1), error[sl], atol=1e-4)
        # the trajectory: the episode's whole path once, at its first step
        strip = data["/world/trajectory/tool_point"][e]
        assert strip["step"] == start
        np.testing.assert_allclose(np.array(strip["LineStrips3D:strips"][0]), tool[sl], atol=1e-6)
        assert len(data["/world/trajectory/agent"][e]["LineStrips3D:strips"][0]) == length

    arm = data["/world/arm"]
    assert len(arm) == total and np.array(arm[0]["LineStrips3D:strips"]).shape == (8, 2, 3)
    np.testing.assert_allclose(arm[0]["LineStrips3D:radii"], arm_radii(), atol=1e-6)

    events = [r["TextLog:text"][0] for r in data["/events"]]
    outcome = ["success" if r["success"] else "collision" if r["fail"] else "timeout" for r in result["records"][:2]]
    assert len(events) == 4
    assert events[0] == "episode 0 (seed 0): start" and events[2] == "episode 1 (seed 1): start"
    for e, text in enumerate(events[1::2]):
        ret = result["records"][e]["return"]
        assert re.fullmatch(rf"episode {e} \(seed {e}\): {outcome[e]}( \(obstacle\)| \(workspace\)| \(self\))? after "
                            rf"{lengths[e]} steps, return {ret:.2f}", text), text


def test_recording_render_camera_on_in_process_envs(tmp_path, visual_envs):
    from PIL import Image

    from ms_visavoid.viz import EpisodeRecorder

    path = tmp_path / "rgb.rrd"
    with EpisodeRecorder(path, max_episodes=1, rgb=True) as recorder:
        result = evaluate(NaivePolicy("visual"), visual_envs, 1, recorder=recorder, seed=7)
    assert all("step" not in env.__dict__ for env in visual_envs.local.envs)  # the render tap is removed
    data = read_rrd(path)
    rgb = data["/camera/rgb"]
    assert len(rgb) == result["records"][0]["length"] == len(data["/camera/segmentation"])
    assert rgb[0]["EncodedImage:media_type"] == ["image/jpeg"]
    first, last = (Image.open(io.BytesIO(bytes(r["EncodedImage:blob"][0]))) for r in (rgb[0], rgb[-1]))
    assert first.size == (512, 512) and first.mode == "RGB"
    assert not np.array_equal(np.asarray(first), np.asarray(last))  # the arm moved
    assert "/world/obstacle_predicted" not in data  # the naive policy has no estimate


# ---------------------------------------------------------------------------------------------- eval/plot.py
def test_plot_aggregates_runs_and_writes_the_figures(tmp_path):
    plot = load_script("plot")
    grid, mean, low, high = plot.aggregate([(np.array([0, 10, 20]), np.array([0.0, 1.0, 2.0])),
                                            (np.array([0, 20, 30]), np.array([2.0, 4.0, 9.0]))], "minmax")
    assert grid.tolist() == [0, 10, 20]  # where both runs are defined
    assert mean.tolist() == [1.0, 2.0, 3.0] and low.tolist() == [0.0, 1.0, 2.0] and high.tolist() == [2.0, 3.0, 4.0]
    runs = []
    for k, model in enumerate(["visual", "visual", "scalar"]):
        run = tmp_path / f"td3_{model}_s{k}"
        run.mkdir()
        lines = [{"kind": "eval", "step": s, "success_rate": s / 400 + k / 10, "episodic_reward": -50 + s / 10,
                  "episode_length": 100 - s / 10} for s in (100, 200, 300)]
        lines += [{"kind": "train", "step": s, "aux_loss": 1.0 / s if model == "visual" else None} for s in (50, 150, 250)]
        (run / "log.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
        runs.append(run)
    baseline = {m: {"mean": v, "std": 0.01} for m, v in
                (("success_rate", 0.48), ("episodic_reward", -41.0), ("episode_length", 44.0))}
    (tmp_path / "naive.json").write_text(json.dumps(baseline))
    out = tmp_path / "figs"
    written = plot.main(plot.Args(runs=runs, out=out, naive=tmp_path / "naive.json"))
    names = {p.name for p in written}
    assert names == {"success_rate.png", "episodic_reward.png", "episode_length.png", "figure24.png", "aux_loss.png"}
    assert all((out / n).stat().st_size > 5000 for n in names)
    assert plot.run_model(runs[2]) == "scalar"
    with pytest.raises(ValueError, match="one label per run"):
        plot.main(plot.Args(runs=runs, out=out, labels=["a"]))
    timed = [{"kind": "eval", "step": 100, "wall_time": 1800.0, "success_rate": 0.5}]
    assert [a.tolist() for a in plot.series(timed, "eval", "success_rate", "wall_time")] == [[0.5], [0.5]]  # hours
    assert [a.tolist() for a in plot.series(timed, "eval", "success_rate", "wall_time", max_x=0.25)] == [[], []]


# ---------------------------------------------------------------------------------------------- shipped policies
def test_exported_policies_evaluate_per_seed_and_carry_a_model_card(tmp_path):
    """export_policy keeps the actor only (same actions, a fraction of the bytes); eval/evaluate.py's {seed}
    template evaluates model s on evaluation seed s; the card quotes the training command and that row."""
    td3, cli = evaluation.load_td3(), load_script("evaluate")
    spec = importlib.util.spec_from_file_location("export_policy", REPO / "baselines" / "export_policy.py")
    export = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = export
    spec.loader.exec_module(export)
    obs = torch.randn(4, 26)
    for seed in (0, 1):
        torch.manual_seed(seed)
        agent = td3.TD3("scalar", hidden_dim=16)
        args = td3.Args(model="scalar", seed=seed, replay_ratio=0.25, run_dir=tmp_path / f"run{seed}")
        state = td3.TrainState(global_step=1000 * (seed + 1), wall_time=61.0,
                               segments=[{"step": 0, "commit": "abc123", "machine": "test cpu", "argv": [], "started": ""}])
        td3.atomic_torch_save(td3.checkpoint_payload(args, agent, state, np.random.default_rng(0)), tmp_path / f"c{seed}.pt")
        export.main([str(tmp_path / f"c{seed}.pt"), str(tmp_path / "policies" / f"scalar_s{seed}")])
        shipped = tmp_path / "policies" / f"scalar_s{seed}.pt"
        assert shipped.stat().st_size < (tmp_path / f"c{seed}.pt").stat().st_size / 3
        torch.testing.assert_close(td3.load_policy(shipped)(obs), agent.actor(obs))
    template = str(tmp_path / "policies" / "scalar_s{seed}.pt")
    out = tmp_path / "scalar.json"
    result = cli.main(["--policy", template, "--episodes", "1", "--seeds", "0", "1", "--num-envs", "1", "--num-workers",
                       "0", "--json", str(out), "--md", str(tmp_path / "scalar.md")])
    assert result["model"] == "scalar" and result["reference"] == "scalar"
    # the scalar model's "estimate" is the obstacle position its observation holds: off by nothing
    assert result["obstacle_error"] == {"mean": 0.0, "std": 0.0}
    assert result["obstacle_error_xyz"] == {"mean": [0.0] * 3, "std": [0.0] * 3}
    assert ("The scalar actor is given the obstacle's position; its estimate (that position) is off by 0.0 ± 0.0 cm"
            in (tmp_path / "scalar.md").read_text())
    assert "along each axis by x 0.0 ± 0.0, y 0.0 ± 0.0, z 0.0 ± 0.0 cm" in (tmp_path / "scalar.md").read_text()
    assert [r["policy"] for r in result["per_seed"]] == [template.format(seed=s) for s in (0, 1)]

    export.main([str(tmp_path / "c1.pt"), str(tmp_path / "policies" / "scalar_s1"), "--eval", str(out)])
    card = (tmp_path / "policies" / "scalar_s1.md").read_text()
    assert f"python baselines/td3.py --model scalar --seed 1 --run-dir {tmp_path / 'run1'} --replay-ratio 0.25\n" in card
    assert "commit `abc123`; test cpu" in card and "0 h 01 min 01 s" in card
    row = result["per_seed"][1]
    assert f"| 1 | {100 * row['success_rate']:.1f} | {100 * row['fail_rate']:.1f} |" in card
    # a shipped file exported again onto itself (its training checkpoint gone) keeps its card and weights
    export.main([str(shipped), str(tmp_path / "policies" / "scalar_s1"), "--eval", str(out)])
    assert (tmp_path / "policies" / "scalar_s1.md").read_text() == card
    torch.testing.assert_close(td3.load_policy(shipped)(obs), agent.actor(obs))
    # a checkpoint from before td3.py recorded its commit: --commit / --machine reach the card and stay in the shipped
    # file, so exporting that file again keeps them
    td3.atomic_torch_save(td3.checkpoint_payload(td3.Args(model="scalar", seed=1), agent, td3.TrainState(segments=[]),
                                                 np.random.default_rng(0)), tmp_path / "old.pt")
    export.main([str(tmp_path / "old.pt"), str(tmp_path / "old_s1"), "--commit", "def456", "--machine", "old cpu"])
    assert "commit `def456`; old cpu" in (tmp_path / "old_s1.md").read_text()
    export.main([str(tmp_path / "old_s1.pt"), str(tmp_path / "old_s1")])
    assert "commit `def456`; old cpu" in (tmp_path / "old_s1.md").read_text()
    with pytest.raises(ValueError, match="no evaluation seed 2"):
        export.eval_row(out, 2, tmp_path / "policies" / "scalar_s2.pt")
    mixed = td3.TD3("visual", hidden_dim=16, feature_dim=8)
    td3.atomic_torch_save(td3.checkpoint_payload(td3.Args(), mixed, td3.TrainState(), np.random.default_rng(0)),
                          tmp_path / "policies" / "scalar_s2.pt")
    with pytest.raises(ValueError, match="models of different kinds"):
        cli.main(["--policy", template, "--episodes", "1", "--seeds", "0", "1", "2", "--num-workers", "0"])
    torch.save({"format": td3.CHECKPOINT_FORMAT, "actor": {}}, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match="not a training checkpoint"):
        td3.export_policy(tmp_path / "partial.pt", tmp_path / "x.pt")


def test_recording_only_the_failures(tmp_path, visual_envs):
    """outcomes=("collision",) keeps the first failed episodes, under their evaluation index, and nothing else."""
    from ms_visavoid.viz import EpisodeRecorder

    path = tmp_path / "failures.rrd"
    with EpisodeRecorder(path, max_episodes=2, outcomes=("collision",)) as recorder:
        result = evaluate(NaivePolicy("visual"), visual_envs, 8, recorder=recorder, seed=0)
    failed = [r for r in result["records"] if r["fail"]]
    assert len(failed) >= 3 and any(r["success"] for r in result["records"])  # a mix, so the filter has work
    events = [r["TextLog:text"][0] for r in read_rrd(path)["/events"]]
    assert len(events) == 4
    for text, r in zip(events[1::2], failed[:2], strict=True):
        assert text.startswith(f"episode {r['episode']} (seed {r['seed']}): collision (obstacle) after {r['length']} steps")
    with pytest.raises(ValueError, match="unknown outcomes"):
        EpisodeRecorder(tmp_path / "x.rrd", outcomes=("crash",))


def test_git_commit_names_the_code_and_says_when_it_was_edited(tmp_path):
    from ms_visavoid.evaluation import git_commit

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


def test_compare_pairs_episodes_by_seed(tmp_path):
    """eval/compare.py pairs two evaluations on the episodes both played and profiles how each one's episodes end."""
    compare = load_script("compare")

    def result(outcomes):  # seed -> (success, collision or None, length)
        records = [{"seed": seed, "success": ok, "fail": hit is not None, "collision": hit, "length": length}
                   for seed, (ok, hit, length) in outcomes.items()]
        return {"per_seed": [{"records": records}]}

    a = {1: (True, None, 40), 2: (False, "obstacle", 20), 3: (False, "obstacle", 30), 4: (True, None, 50)}
    b = {2: (True, None, 45), 3: (False, None, 250), 4: (True, None, 44), 5: (True, None, 41)}
    for name, outcomes in (("a", a), ("b", b)):
        (tmp_path / f"{name}.json").write_text(json.dumps(result(outcomes)))
    out = compare.main(compare.Args(results=[tmp_path / "a.json", tmp_path / "b.json"], json_path=tmp_path / "c.json"))
    assert out["profiles"][str(tmp_path / "a.json")] == {
        "episodes": 4, "outcomes": {"collision_obstacle": 2, "success": 2},
        "median_length_collision_obstacle": 25.0, "median_length_success": 45.0}
    assert out["profiles"][str(tmp_path / "b.json")]["outcomes"] == {"success": 3, "timeout": 1}
    pair = out["pairs"][0]
    assert (pair["shared_episodes"], pair["both"], pair["first_only"], pair["second_only"], pair["neither"]) == (3, 1, 0, 1, 1)
    assert json.loads((tmp_path / "c.json").read_text()) == out
    # with obstacle estimates: their mean error for each outcome
    estimated = result(a)
    for record, error in zip(estimated["per_seed"][0]["records"], (0.01, 0.10, 0.20, 0.03), strict=True):
        record["obstacle_error"], record["obstacle_error_xyz"] = error, [0.0, 0.0, error]
    (tmp_path / "e.json").write_text(json.dumps(estimated))
    errors = compare.main(compare.Args(results=[tmp_path / "e.json"]))["profiles"][str(tmp_path / "e.json")]
    assert errors["mean_obstacle_error_by_outcome"] == pytest.approx({"collision_obstacle": 0.15, "success": 0.02})
    assert errors["mean_obstacle_error_xyz_by_outcome"]["collision_obstacle"] == pytest.approx([0.0, 0.0, 0.15])
    assert "mean_obstacle_hidden_by_outcome" not in errors
    for record, hidden in zip(estimated["per_seed"][0]["records"], (0.0, 0.5, 0.3, 0.1), strict=True):
        record["obstacle_hidden"] = hidden
        record["target_pos"], record["obstacle_pos"] = [0.0, 0.0, 10 * hidden], [0.0, 0.0, hidden]
    (tmp_path / "h.json").write_text(json.dumps(estimated))
    seen = compare.main(compare.Args(results=[tmp_path / "h.json"]))["profiles"][str(tmp_path / "h.json")]
    assert seen["mean_obstacle_hidden_by_outcome"] == pytest.approx({"collision_obstacle": 0.4, "success": 0.05})
    assert seen["mean_target_pos_by_outcome"]["collision_obstacle"] == pytest.approx([0.0, 0.0, 4.0])
    assert seen["mean_obstacle_pos_by_outcome"]["success"] == pytest.approx([0.0, 0.0, 0.05])
    with pytest.raises(ValueError, match="not an eval/evaluate.py result"):
        compare.episodes(tmp_path / "c.json")
