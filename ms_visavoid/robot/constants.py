"""The Kinova Gen3's facts, each written once: where its description lives, its joints and links, the start pose, the
agent's step sizes and box, the drives, the reach of the wrist and the self-collision pairs. numpy only (no
simulator): the task, the robot's agent, the kinematic model and the policies read them from here."""

from __future__ import annotations

from pathlib import Path

import numpy as np

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets" / "kinova_gen3"
if not ASSET_DIR.exists():  # a source checkout used without installing
    ASSET_DIR = Path(__file__).resolve().parents[2] / "assets" / "kinova_gen3"
URDF_PATH = ASSET_DIR / "gen3.urdf"
"""The robot description: visuals (cylinders) and collisions (one capsule per link)."""
KINEMATICS_URDF_PATH = ASSET_DIR / "gen3_kinematics.urdf"
"""The same kinematic chain without geometry, for the IK solvers."""

ARM_JOINTS = [f"joint_{i}" for i in range(1, 8)]
ARM_LINKS = [
    "base_link",
    "shoulder_link",
    "half_arm_1_link",
    "half_arm_2_link",
    "forearm_link",
    "spherical_wrist_1_link",
    "spherical_wrist_2_link",
    "bracelet_link",
]
"""The links with a capsule, base first: the arm's collision envelope, in chain order."""
TOOL_LINKS = ("end_effector_link", "tool_frame")
"""Links past the bracelet (no geometry of their own); the camera sees them as the arm."""
TCP_LINK = "tool_frame"
"""The tool point: 6.46 cm beyond the flange along its axis, where the task measures the end-effector."""

START_QPOS = np.array([0.03778069, -1.77997233, 0.0, 2.28200646, -0.04309277, 1.06915388, 0.0])
"""Joint values that put the tool point at ``START_TCP`` with the tool axis along +x (the dissertation's start
pose), joint 3 at 0 as there; solved by ``scripts/solve_start_pose.py`` for this URDF."""
START_TCP = (-0.029, -0.015, 0.473)
"""The tool point at the start configuration, in the base frame (m)."""

POS_STEP = 0.01
"""Largest agent translation per step (m): the dissertation's 1 cm."""
ROT_STEP = float(np.deg2rad(2.0))
"""Largest agent rotation per step and axis (rad): the dissertation's 2 degrees."""
WORKSPACE_HALF = 1.0
"""Half the side of the workspace cube around the base (m): floor at z = 0, walls at |x|, |y| = 1."""
AGENT_LOW = (-WORKSPACE_HALF, -WORKSPACE_HALF, 0.0)
"""Lower corner of the box the agent is clamped to, in the robot's base frame (m): the 2 m workspace."""
AGENT_HIGH = (WORKSPACE_HALF, WORKSPACE_HALF, 2 * WORKSPACE_HALF)
"""Upper corner of that box (m)."""

ARM_STIFFNESS = (2000, 2000, 2000, 1500, 500, 500, 300)
ARM_DAMPING = (200, 200, 200, 150, 40, 40, 25)
"""The joint drives, critically damped for the links' inertia; gravity is compensated (ManiSkill disables it)."""
ARM_FORCE_LIMIT = (39, 39, 39, 39, 9, 9, 9)
CONTROL_DT = 0.05
"""One control step (s): 20 Hz control over 100 Hz physics."""

REACH = (0.237, 0.7345)
"""Shoulder (joint 2) to wrist centre distances (m) the arm can make: elbow at its limit, stretched."""
SHOULDER = np.array([0.0, 0.0, 0.28481])
"""Joint 2's axis height on the base axis (m)."""

SELF_COLLISION_PAIRS = [(i, j) for i in range(len(ARM_LINKS)) for j in range(i + 3, len(ARM_LINKS))]
"""Capsule pairs checked for self-collision: links at least three apart in the chain. Closer pairs share a joint
housing and overlap by construction (*project choice*)."""

