"""ms_visavoid.tools.viz: Rerun recordings of evaluated episodes, read back from the file."""

from __future__ import annotations

import io
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from ms_visavoid.policies import NaivePolicy
from ms_visavoid.tools.evaluation import evaluate

RERUN = Path(sys.executable).parent / "rerun"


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
    from ms_visavoid.tools.viz import EpisodeRecorder, arm_radii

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
    outcome = [r["outcome"] for r in result["records"][:2]]  # the labels of ms_visavoid.tools.evaluation.outcome
    assert len(events) == 4
    assert events[0] == "episode 0 (seed 0): start" and events[2] == "episode 1 (seed 1): start"
    for e, text in enumerate(events[1::2]):
        ret = result["records"][e]["return"]
        assert re.fullmatch(rf"episode {e} \(seed {e}\): {outcome[e]} after {lengths[e]} steps, return {ret:.2f}", text), text


def test_recording_render_camera_on_in_process_envs(tmp_path, visual_envs):
    from PIL import Image

    from ms_visavoid.tools.viz import EpisodeRecorder

    path = tmp_path / "rgb.rrd"
    with EpisodeRecorder(path, max_episodes=1, rgb=True) as recorder:
        result = evaluate(NaivePolicy("visual"), visual_envs, 1, recorder=recorder, seed=7)
    assert visual_envs.local.render_hook is None  # the render hook is removed at the end
    data = read_rrd(path)
    rgb = data["/camera/rgb"]
    assert len(rgb) == result["records"][0]["length"] == len(data["/camera/segmentation"])
    assert rgb[0]["EncodedImage:media_type"] == ["image/jpeg"]
    first, last = (Image.open(io.BytesIO(bytes(r["EncodedImage:blob"][0]))) for r in (rgb[0], rgb[-1]))
    assert first.size == (512, 512) and first.mode == "RGB"
    assert not np.array_equal(np.asarray(first), np.asarray(last))  # the arm moved
    assert "/world/obstacle_predicted" not in data  # the naive policy has no estimate


def test_recording_only_the_failures(tmp_path, visual_envs):
    """outcomes=("collision",) keeps the first failed episodes, under their evaluation index, and nothing else."""
    from ms_visavoid.tools.viz import EpisodeRecorder

    path = tmp_path / "failures.rrd"
    with EpisodeRecorder(path, max_episodes=2, outcomes=("collision",)) as recorder:
        result = evaluate(NaivePolicy("visual"), visual_envs, 8, recorder=recorder, seed=0)
    failed = [r for r in result["records"] if r["fail"]]
    assert len(failed) >= 3 and any(r["success"] for r in result["records"])  # a mix, so the filter has work
    events = [r["TextLog:text"][0] for r in read_rrd(path)["/events"]]
    assert len(events) == 4
    for text, r in zip(events[1::2], failed[:2], strict=True):
        assert text.startswith(f"episode {r['episode']} (seed {r['seed']}): {r['outcome']} after {r['length']} steps")
    with pytest.raises(ValueError, match="unknown outcomes"):
        EpisodeRecorder(tmp_path / "x.rrd", outcomes=("crash",))


def test_the_recorder_reads_only_keys_the_task_declares():
    from ms_visavoid.task import INFO_KEYS
    from ms_visavoid.tools import viz

    assert set(viz._STEP_KEYS) <= set(INFO_KEYS)
    assert {k for k in viz.REWARD_TERMS.values() if k} | set(viz.DISTANCES.values()) <= set(INFO_KEYS)
