"""ms_visavoid.tools.demos: demonstrations in ManiSkill's format, replayed into the segmentation camera by ManiSkill's own
replay tool through the documented command, with the same outcomes, env states and rewards."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from ms_visavoid.tools.demos import Args, record

ATOL = 1e-5  # float32 physics after a restored state (tests/test_maniskill_suite.py)


def datasets(group: h5py.Group, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for key, value in group.items():
        out |= datasets(value, f"{prefix}{key}/") if isinstance(value, h5py.Group) else {prefix + key: value[()]}
    return out


@pytest.mark.slow  # about 15 s; a variant's demonstrations replay in the default run (below)
def test_record_then_replay_into_segmentation_keeps_the_outcomes(tmp_path):
    out = record(Args(policy="expert", episodes=2, seed=7, out=tmp_path))
    check_td3_replays_them(tmp_path / "expert.h5")
    assert out["kept"] == 2 and out["successes"] >= 2  # only successful episodes are kept
    meta = json.loads((tmp_path / "expert.json").read_text())
    assert meta["env_info"]["env_id"] == "Gen3ReachAvoid-v1" and meta["source_type"] == "motionplanning"
    assert [e["success"] for e in meta["episodes"]] == [True, True]
    with h5py.File(tmp_path / "expert.h5") as f:
        actions = [f[f"traj_{i}"]["actions"][()] for i in range(2)]
        assert all(a.dtype == np.float32 and a.shape[1] == 6 and np.abs(a).max() <= 1 for a in actions)
        assert "env_states" in f["traj_0"]

    replay = subprocess.run([sys.executable, "-m", "ms_visavoid.tools.replay_trajectory", "--traj-path",
                             str(tmp_path / "expert.h5"), "--use-env-states", "-o", "segmentation", "--save-traj"],
                            capture_output=True, text=True, timeout=600)
    assert replay.returncode == 0, replay.stderr[-3000:]
    converted = tmp_path / "expert.segmentation.pd_ee_target_delta_pose.physx_cpu"  # ManiSkill's naming
    replayed = json.loads(converted.with_name(converted.name + ".json").read_text())
    assert [e["success"] for e in replayed["episodes"]] == [True, True]
    assert [e["episode_seed"] for e in replayed["episodes"]] == [e["episode_seed"] for e in meta["episodes"]]
    with h5py.File(converted.with_name(converted.name + ".h5")) as f, h5py.File(tmp_path / "expert.h5") as recorded:
        for i, a in enumerate(actions):
            seg = f[f"traj_{i}"]["obs"]["sensor_data"]["policy_camera"]["segmentation"]
            assert seg.shape == (len(a) + 1, 64, 64, 1)
            np.testing.assert_array_equal(f[f"traj_{i}"]["actions"][()], a)
            states, original = datasets(f[f"traj_{i}"]["env_states"]), datasets(recorded[f"traj_{i}"]["env_states"])
            assert states.keys() == original.keys() and "task/target_pos" in states
            for key, value in original.items():  # every step, the first included
                np.testing.assert_allclose(states[key], value, atol=ATOL, rtol=0, err_msg=f"traj_{i} {key}")
            np.testing.assert_allclose(f[f"traj_{i}"]["rewards"][()], recorded[f"traj_{i}"]["rewards"][()],
                                       atol=ATOL, rtol=0)


def check_td3_replays_them(path):
    """baselines/td3.py --demos: the recorded actions, played again from each episode's seed in the visual training
    environment, give the recorded rewards (checked inside) and one transition per step, the last one terminal."""
    from ms_visavoid.baselines.demonstrations import load_demonstrations
    from ms_visavoid.vector import make_vec_env

    with h5py.File(path) as f:
        lengths = [len(f[f"traj_{i}"]["actions"]) for i in range(2)]
        actions = np.concatenate([f[f"traj_{i}"]["actions"][()] for i in range(2)])
    demos = load_demonstrations(path, "visual", lambda seed: make_vec_env(1, "visual", seed=seed))
    assert demos.size == sum(lengths)
    np.testing.assert_array_equal(demos.data["action"], actions)
    assert demos.data["done"].nonzero()[0].tolist() == [lengths[0] - 1, sum(lengths) - 1]  # successes terminate
    assert demos.data["obs_image"].dtype == np.uint8 and demos.data["obs_image"].max() > 0


@pytest.mark.slow  # about 8 s; recording and replaying the one-sphere task's demonstrations stays in the default run
def test_demonstrations_of_a_variant_replay_into_its_own_training_environment(tmp_path):
    """--env-id: the expert's clutter episodes (full resets: the sizes come from each seed) replay with the recorded
    rewards into td3.py's buffer of that task, its 27-value label per transition; another task's run refuses them."""
    import pytest

    from ms_visavoid.baselines.demonstrations import load_demonstrations
    from ms_visavoid.spec import CLUTTER_TASK_ID
    from ms_visavoid.vector import make_vec_env

    out = record(Args(policy="expert", episodes=2, seed=3, out=tmp_path, env_id=CLUTTER_TASK_ID))
    assert out["kept"] == 2
    meta = json.loads((tmp_path / "expert.json").read_text())
    assert meta["env_info"]["env_id"] == CLUTTER_TASK_ID
    demos = load_demonstrations(tmp_path / "expert.h5", "scalar",
                                lambda seed: make_vec_env(1, "scalar", seed=seed, env_id=CLUTTER_TASK_ID),
                                env_id=CLUTTER_TASK_ID)
    assert demos.size == sum(e["elapsed_steps"] for e in meta["episodes"])
    assert demos.data["obstacle_pos"].shape == (demos.size, 27)
    np.testing.assert_array_equal(demos.data["obstacle_pos"], demos.data["obs_state"][:, :27])  # the label it saw
    with pytest.raises(ValueError, match="recorded on 'Gen3ReachAvoidClutter-v1', but this run trains on "
                                         "Gen3ReachAvoid-v1"):
        load_demonstrations(tmp_path / "expert.h5", "scalar", lambda seed: make_vec_env(1, "scalar", seed=seed))
