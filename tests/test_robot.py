"""The Gen3 description: forward kinematics against Kinova's DH table, named poses, asset files."""


import gymnasium as gym
import numpy as np
import pytest
import torch

import ms_visavoid  # noqa: F401
from ms_visavoid.robot.agent import KinovaGen3
from ms_visavoid.robot.constants import ASSET_DIR, START_QPOS

# Kinova Gen3 user guide, classical DH (a = 0): (alpha, d, theta offset) for base, 1..7.
DH = [
    (np.pi, 0.0, 0.0),
    (np.pi / 2, -(0.1564 + 0.1284), 0.0),
    (np.pi / 2, -(0.0054 + 0.0064), np.pi),
    (np.pi / 2, -(0.2104 + 0.2104), np.pi),
    (np.pi / 2, -(0.0064 + 0.0064), np.pi),
    (np.pi / 2, -(0.2084 + 0.1059), np.pi),
    (np.pi / 2, 0.0, np.pi),
    (np.pi, -(0.1059 + 0.0615), np.pi),
]


def dh_flange(q: np.ndarray) -> np.ndarray:
    """Flange (end_effector_link) position from the DH table."""
    t = np.eye(4)
    for i, (alpha, d, offset) in enumerate(DH):
        theta = offset + (q[i - 1] if i > 0 else 0.0)
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        t = t @ np.array([[ct, -st * ca, st * sa, 0], [st, ct * ca, -ct * sa, 0], [0, sa, ca, d], [0, 0, 0, 1]])
    return t[:3, 3]


@pytest.fixture(scope="module")
def env():
    e = gym.make("Gen3ReachAvoid-v1", obs_mode="state")
    e.reset(seed=0)
    yield e.unwrapped
    e.close()


def sapien_link_position(env, q: np.ndarray, link: str) -> np.ndarray:
    robot = env.agent.robot
    robot.set_qpos(torch.as_tensor(q, dtype=torch.float32)[None])
    return robot.links_map[link].pose.p[0].cpu().numpy().astype(np.float64)


def test_dh_table_reproduces_published_zero_pose():
    np.testing.assert_allclose(dh_flange(np.zeros(7)), [0, -0.0246, 1.1873], atol=2e-4)


@pytest.mark.parametrize("name", ["zero", "home", "retract", "start"])
def test_named_poses_match_dh(env, name):
    q = KinovaGen3.keyframes[name].qpos
    assert np.linalg.norm(sapien_link_position(env, q, "end_effector_link") - dh_flange(q)) < 1e-3


def test_published_flange_positions(env):
    expected = {"zero": (0, -0.0249, 1.1874), "home": (0.4567, 0.0014, 0.4337), "retract": (0.1221, 0.0014, 0.3284)}
    for name, pos in expected.items():
        got = sapien_link_position(env, KinovaGen3.keyframes[name].qpos, "end_effector_link")
        np.testing.assert_allclose(got, pos, atol=1e-3, err_msg=name)


def test_random_configurations_match_dh(env):
    rng = np.random.default_rng(0)
    low, high = env.agent.robot.get_qlimits()[0].cpu().numpy().T
    errors = []
    for _ in range(200):
        q = rng.uniform(np.maximum(low, -np.pi), np.minimum(high, np.pi))
        errors.append(np.linalg.norm(sapien_link_position(env, q, "end_effector_link") - dh_flange(q)))
    assert max(errors) < 1e-3, max(errors)


def test_start_configuration_is_the_dissertation_start_pose(env):
    robot = env.agent.robot
    robot.set_qpos(torch.as_tensor(START_QPOS, dtype=torch.float32)[None])
    tool = robot.links_map["tool_frame"].pose
    np.testing.assert_allclose(tool.p[0].numpy(), [-0.029, -0.015, 0.473], atol=1e-4)
    w, x, y, z = tool.q[0].numpy()
    tool_axis = [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]
    np.testing.assert_allclose(tool_axis, [1, 0, 0], atol=1e-4)
    assert START_QPOS[2] == 0.0


def test_asset_folder_has_provenance_and_generated_files_are_current():
    for name in ("README.md", "PROVENANCE.md", "LICENSE", "gen3.urdf", "gen3_kinematics.urdf"):
        assert (ASSET_DIR / name).is_file(), name
    from ms_visavoid.assets.kinova_gen3 import generate_urdf as gen

    assert gen.urdf(True) == (ASSET_DIR / "gen3.urdf").read_text()
    assert gen.urdf(False) == (ASSET_DIR / "gen3_kinematics.urdf").read_text()


def test_urdf_masses_and_limits(env):
    robot = env.agent.robot
    masses = {link.name: float(link.mass[0]) for link in robot.links if float(link.mass[0]) > 0.01}
    assert masses["base_link"] == pytest.approx(1.697, abs=1e-4)
    assert masses["bracelet_link"] == pytest.approx(0.364, abs=1e-4)
    limits = robot.get_qlimits()[0].cpu().numpy()
    np.testing.assert_allclose(limits[[1, 3, 5]], [[-2.24, 2.24], [-2.57, 2.57], [-2.09, 2.09]], atol=1e-5)


def _matrix(q) -> np.ndarray:
    from ms_visavoid.geometry import quat_to_matrix

    return quat_to_matrix(np.asarray(q, dtype=np.float64))


def test_numpy_model_link_poses_match_sapien(env):
    """The numpy model's forward kinematics (``Gen3Model.fk``) gives SAPIEN's pose of every capsule link and of the tool
    frame, at the named poses and at random configurations within the limits."""
    from ms_visavoid.robot.constants import ARM_LINKS, TCP_LINK
    from ms_visavoid.robot.kinematics import Gen3Model

    kin = Gen3Model()
    rng = np.random.default_rng(3)
    configs = [KinovaGen3.keyframes[name].qpos for name in ("zero", "home", "retract", "start")]
    configs += list(rng.uniform(np.maximum(kin.lower, -np.pi), np.minimum(kin.upper, np.pi), (6, 7)))
    robot = env.agent.robot
    for q in configs:
        robot.set_qpos(torch.as_tensor(q, dtype=torch.float32)[None])
        rot, pos, tool_rot, tool_pos = kin.fk(np.asarray(q, dtype=np.float32).astype(np.float64)[None])
        for i, name in enumerate(ARM_LINKS):
            pose = robot.links_map[name].pose
            np.testing.assert_allclose(pos[0, i], pose.p[0].numpy(), atol=1e-5, err_msg=name)
            np.testing.assert_allclose(rot[0, i], _matrix(pose.q[0].numpy()), atol=1e-5, err_msg=name)
        tool = robot.links_map[TCP_LINK].pose
        np.testing.assert_allclose(tool_pos[0], tool.p[0].numpy(), atol=1e-5)
        np.testing.assert_allclose(tool_rot[0], _matrix(tool.q[0].numpy()), atol=1e-5)


def test_numpy_model_jacobian_and_ik_step():
    """``Gen3Model.jacobian`` is the derivative of the tool pose (finite differences), and ``ik_step`` towards a pose
    a small move away lands on it to first order; a pose far beyond ``REACH`` fails."""
    from ms_visavoid.geometry import rotation_log
    from ms_visavoid.robot.constants import REACH, SHOULDER
    from ms_visavoid.robot.kinematics import Gen3Model

    kin = Gen3Model()
    rng = np.random.default_rng(4)
    q = START_QPOS + rng.uniform(-0.5, 0.5, (5, 7))
    q[:, 3] -= 0.8  # the elbow opened: within the limits and the reach, clear of singular configurations
    state = kin.fk(q)
    jac = kin.jacobian(state)
    h = 1e-6
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = h
        moved = kin.fk(q + dq)
        np.testing.assert_allclose((moved[3] - state[3]) / h, jac[:, :3, k], atol=1e-5)
        spin = rotation_log(moved[2] @ np.swapaxes(state[2], 1, 2)) / h
        np.testing.assert_allclose(spin, jac[:, 3:, k], atol=1e-5)
    goal_p = state[3] + rng.uniform(-0.002, 0.002, (5, 3))
    q_new, ok = kin.ik_step(q, state, goal_p, state[2])
    assert ok.all()
    after = kin.fk(q_new)
    assert np.abs(after[3] - goal_p).max() < 1e-4
    assert np.abs(rotation_log(after[2] @ np.swapaxes(state[2], 1, 2))).max() < 1e-3
    # The start pose's tool point, pushed out radially from the shoulder past the stretched arm's reach: no solution.
    start = kin.fk(START_QPOS[None])
    out = start[3] - SHOULDER
    far = SHOULDER + out / np.linalg.norm(out) * (REACH[1] + 0.3)
    _, ok = kin.ik_step(START_QPOS[None], start, far, start[2])
    assert not ok.any()
