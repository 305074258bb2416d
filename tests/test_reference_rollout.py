"""The task's numbers stay put: a fixed seeded rollout replays to the recorded reference.

The reference (``tests/data/reference_rollout.npz``, made by ``scripts/record_reference_rollout.py``)
holds successes, every kind of collision, a timeout, decoupling and resets, in the state, scalar and
visual (64x64 segmentation camera) configurations. Speed work must leave all of it equal, to float
tolerance; the images exactly. The CPU backend's numpy path and the batched torch path (the GPU's,
run on CPU) are both checked.
"""

from __future__ import annotations

import numpy as np
import pytest

from ms_visavoid.task import Gen3ReachAvoidEnv
from scripts.record_reference_rollout import CONFIGS, EPISODES, REFERENCE_PATH, is_trajectory_key, make_env, replay

FLOAT_TOLERANCE = dict(rtol=1e-5, atol=1e-5)
ADDED_INFO_KEYS = ("obstacle_shape", "obstacle_half_extents", "obstacle_label", "d_obstacle_surface")
"""Info keys added after the reference was recorded (issue 17): the default task's values follow from the recorded
ones (``assert_added_keys``), so the reference needs no re-recording."""


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE_PATH) as data:
        return dict(data)


def reference_actions(reference) -> list[np.ndarray]:
    return [reference[f"actions/{i}"] for i in range(len(EPISODES))]


def assert_added_keys(played: dict[str, np.ndarray]) -> None:
    """The keys of ``ADDED_INFO_KEYS`` for the dissertation's one sphere: a sphere (shape 0) of radius 0.075, the label
    its centre, the surface distance the centre distance less the radius."""
    for prefix in ("info/", "reset_info/"):
        shape, half = played.pop(prefix + "obstacle_shape"), played.pop(prefix + "obstacle_half_extents")
        assert shape.shape == (len(shape), 1) and (shape == 0).all()
        np.testing.assert_array_equal(half, np.full((len(half), 1, 3), 0.075, dtype=np.float32))
        np.testing.assert_array_equal(played.pop(prefix + "obstacle_label"), played[prefix + "obstacle_pos"])
        np.testing.assert_allclose(played.pop(prefix + "d_obstacle_surface"),
                                   np.maximum(played[prefix + "d_obstacle"] - 0.075, 0), atol=1e-6)


def assert_matches(played: dict[str, np.ndarray], reference: dict[str, np.ndarray], config: str) -> None:
    """Every key of ``played`` equals the reference's: booleans and integers exactly, floats to tolerance; the keys
    added since the recording follow from the recorded ones."""
    played = dict(played)
    assert_added_keys(played)
    for key, value in played.items():
        expected = reference[key if is_trajectory_key(key) else f"{config}/{key}"]
        assert value.shape == expected.shape, f"{config}: {key} has shape {value.shape}, reference {expected.shape}"
        if np.issubdtype(expected.dtype, np.floating):
            np.testing.assert_allclose(value, expected, **FLOAT_TOLERANCE, err_msg=f"{config}: {key}")
        else:
            np.testing.assert_array_equal(value, expected, err_msg=f"{config}: {key}")


def test_reference_covers_every_outcome(reference):
    """The reference is worth testing against: each way an episode ends, decoupling and resets are in it."""
    terminated, truncated = reference["terminated"], reference["truncated"]
    for key in ("success", "collision_obstacle", "collision_workspace", "collision_self"):
        assert (reference[f"info/{key}"] & terminated).any(), key
    assert (truncated & ~terminated).any()
    assert not reference["info/ik_success"].all()
    assert len(reference["reset_info/target_pos"]) == len(EPISODES) > 1


@pytest.mark.parametrize("config,numpy_on_cpu", [(config, True) for config in CONFIGS] + [("scalar", False)])
def test_rollout_equals_reference(config, numpy_on_cpu, reference, monkeypatch):
    """The numpy path of the CPU backend in every configuration, and the batched torch path (the GPU's) on CPU."""
    monkeypatch.setattr(Gen3ReachAvoidEnv, "numpy_on_cpu", numpy_on_cpu)
    env = make_env(config)
    try:
        assert env.unwrapped.numpy_path == numpy_on_cpu
        assert env.unwrapped.agent.controller.numpy_path == numpy_on_cpu
        played = replay(env, reference_actions(reference))
    finally:
        env.close()
    assert_matches(played, reference, config)
