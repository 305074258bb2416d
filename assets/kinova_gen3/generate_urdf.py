"""Write ``gen3.urdf``: the 7-DOF Kinova Gen3 (spherical wrist, no gripper) from published numbers.

Every number below is copied from Kinova's public robot description (``kortex_description``,
BSD-3-Clause), tabulated with their sources in PROVENANCE.md beside this file.
Geometry is primitive: visuals are the two-cylinder envelopes of each link's mesh, collisions the
single capsule from a link's origin to its child joint's origin (what the task's analytic collision
check uses too); ``gen3_kinematics.urdf`` is the same chain without geometry, for the IK
solvers, whose URDF parsers know no capsules. Run ``python assets/kinova_gen3/generate_urdf.py`` to regenerate both files.
"""

from __future__ import annotations

import math
from pathlib import Path

PI = math.pi

# name, parent, child, origin xyz, origin rpy, lower, upper, velocity, effort.
# "Continuous" joints get +-2 pi so that the IK and the PD targets stay bounded.
JOINTS = [
    ("joint_1", "base_link", "shoulder_link", (0, 0, 0.15643), (PI, 0, 0), -2 * PI, 2 * PI, 1.3963, 39),
    ("joint_2", "shoulder_link", "half_arm_1_link", (0, 0.005375, -0.12838), (PI / 2, 0, 0), -2.24, 2.24, 1.3963, 39),
    ("joint_3", "half_arm_1_link", "half_arm_2_link", (0, -0.21038, -0.006375), (-PI / 2, 0, 0), -2 * PI, 2 * PI, 1.3963, 39),
    ("joint_4", "half_arm_2_link", "forearm_link", (0, 0.006375, -0.21038), (PI / 2, 0, 0), -2.57, 2.57, 1.3963, 39),
    ("joint_5", "forearm_link", "spherical_wrist_1_link", (0, -0.20843, -0.006375), (-PI / 2, 0, 0), -2 * PI, 2 * PI,
     1.2218, 9),
    ("joint_6", "spherical_wrist_1_link", "spherical_wrist_2_link", (0, 0.00017505, -0.10593), (PI / 2, 0, 0), -2.09, 2.09,
     1.2218, 9),
    ("joint_7", "spherical_wrist_2_link", "bracelet_link", (0, -0.10593, -0.00017505), (-PI / 2, 0, 0), -2 * PI, 2 * PI,
     1.2218, 9),
]
# Fixed frames: the flange (Kinova's end_effector_link) and the tool point 6.46 cm beyond it along
# its axis, where the original task measures the end-effector position (project's tool_frame).
FIXED = [
    ("end_effector", "bracelet_link", "end_effector_link", (0, 0, -0.061525), (PI, 0, 0)),
    ("tool_frame_joint", "end_effector_link", "tool_frame", (0, 0, 0.0646), (0, 0, 0)),
]

# mass (kg), centre of mass (m), inertia at the COM (ixx, ixy, ixz, iyy, iyz, izz)
INERTIALS = {
    "base_link": (1.697, (-0.000648, -0.000166, 0.084487), (0.004622, 9e-6, 6e-5, 0.004495, 9e-6, 0.002079)),
    "shoulder_link": (1.3773, (-2.3e-5, -0.010364, -0.07336), (0.00457, 1e-6, 2e-6, 0.004831, 0.000448, 0.001409)),
    "half_arm_1_link": (1.1636, (-4.4e-5, -0.09958, -0.013278), (0.011088, 5e-6, 0, 0.001072, -0.000691, 0.011255)),
    "half_arm_2_link": (1.1636, (-4.4e-5, -0.006641, -0.117892), (0.010932, 0, -7e-6, 0.011127, 0.000606, 0.001043)),
    "forearm_link": (0.9302, (-1.8e-5, -0.075478, -0.015006), (0.008147, -1e-6, 0, 0.000631, -0.0005, 0.008316)),
    "spherical_wrist_1_link": (0.6781, (1e-6, -0.009432, -0.063883), (0.001596, 0, 0, 0.001607, 0.000256, 0.000399)),
    "spherical_wrist_2_link": (0.6781, (1e-6, -0.045483, -0.00965), (0.001641, 0, 0, 0.00041, -0.000278, 0.001641)),
    "bracelet_link": (0.364, (-9.3e-5, 0.000132, -0.022905), (0.000214, 0, 1e-6, 0.000223, -2e-6, 0.00024)),
}

# Visual envelopes: (centre, axis "z" or "y", radius, length); every mesh vertex lies within 1 mm.
VISUALS = {
    "base_link": [((0, 0, 0.0854), "z", 0.055, 0.1708)],
    "shoulder_link": [((0, 0, -0.0654), "z", 0.056, 0.126), ((0, -0.0013, -0.12838), "y", 0.046, 0.095)],
    "half_arm_1_link": [((0, 0, -0.0079), "z", 0.048, 0.095), ((0, -0.1124, -0.006375), "y", 0.052, 0.2248)],
    "half_arm_2_link": [((0, 0, -0.1064), "z", 0.053, 0.208), ((0, -0.0015, -0.21038), "y", 0.045, 0.095)],
    "forearm_link": [((0, 0, -0.0136), "z", 0.050, 0.0846), ((0, -0.1104, -0.006375), "y", 0.050, 0.221)],
    "spherical_wrist_1_link": [((0, 0, -0.0542), "z", 0.050, 0.1034), ((0, -0.009, -0.10593), "y", 0.035, 0.088)],
    "spherical_wrist_2_link": [((0, 0, -0.0093), "z", 0.035, 0.0882), ((0, -0.0592, -0.000175), "y", 0.049, 0.1184)],
    "bracelet_link": [((0, 0, -0.0322), "z", 0.0386, 0.0644)],
}

# Collision capsule radius per link; the segment runs from the link origin to its child joint origin.
CAPSULE_RADII = {
    "base_link": 0.0543,
    "shoulder_link": 0.0622,
    "half_arm_1_link": 0.0631,
    "half_arm_2_link": 0.0631,
    "forearm_link": 0.0631,
    "spherical_wrist_1_link": 0.0541,
    "spherical_wrist_2_link": 0.0541,
    "bracelet_link": 0.0386,
}

COLORS = {"grey": (0.75, 0.75, 0.78, 1.0), "dark": (0.2, 0.2, 0.22, 1.0)}


def capsule_segment(link: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The collision capsule's segment (start, end) in the link's frame."""
    for _, parent, _, xyz, *_ in JOINTS:
        if parent == link:
            return (0.0, 0.0, 0.0), tuple(float(v) for v in xyz)
    for _, parent, _, xyz, _ in FIXED:
        if parent == link:
            return (0.0, 0.0, 0.0), tuple(float(v) for v in xyz)
    raise KeyError(link)


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def _capsule(link: str) -> str:
    (_, _, _), (x, y, z) = capsule_segment(link)
    length = math.sqrt(x * x + y * y + z * z)
    assert abs(x) < 1e-12, "all capsule segments lie in the link's y-z plane"
    roll = math.atan2(-y, z)  # rotates the capsule's local z onto the segment direction
    centre = (x / 2, y / 2, z / 2)
    return (
        f'    <collision>\n      <origin xyz="{_fmt(centre)}" rpy="{roll:.9g} 0 0"/>\n'
        f'      <geometry><capsule radius="{CAPSULE_RADII[link]}" length="{length:.9g}"/></geometry>\n    </collision>\n'
    )


def _visuals(link: str) -> str:
    out = []
    for i, (centre, axis, radius, length) in enumerate(VISUALS[link]):
        rpy = (PI / 2, 0, 0) if axis == "y" else (0, 0, 0)
        color = "dark" if i == 1 or link == "bracelet_link" else "grey"
        out.append(
            f'    <visual>\n      <origin xyz="{_fmt(centre)}" rpy="{_fmt(rpy)}"/>\n'
            f'      <geometry><cylinder radius="{radius}" length="{length}"/></geometry>\n'
            f'      <material name="{color}"/>\n    </visual>\n'
        )
    return "".join(out)


def urdf(geometry: bool = True) -> str:
    """The URDF text; ``geometry=False`` leaves out visuals and collisions (the IK solvers' copy)."""
    parts = ['<?xml version="1.0"?>\n<!-- Generated by generate_urdf.py; do not edit by hand. -->\n',
             '<robot name="kinova_gen3">\n']
    for name, rgba in COLORS.items():
        parts.append(f'  <material name="{name}"><color rgba="{_fmt(rgba)}"/></material>\n')
    for link, (mass, com, (ixx, ixy, ixz, iyy, iyz, izz)) in INERTIALS.items():
        parts.append(
            f'  <link name="{link}">\n    <inertial>\n      <origin xyz="{_fmt(com)}" rpy="0 0 0"/>\n'
            f'      <mass value="{mass}"/>\n'
            f'      <inertia ixx="{ixx}" ixy="{ixy}" ixz="{ixz}" iyy="{iyy}" iyz="{iyz}" izz="{izz}"/>\n    </inertial>\n'
            + (_visuals(link) + _capsule(link) if geometry else "") + "  </link>\n"
        )
    for name in ("end_effector_link", "tool_frame"):
        parts.append(f'  <link name="{name}"/>\n')
    for name, parent, child, xyz, rpy, lo, hi, vel, effort in JOINTS:
        parts.append(
            f'  <joint name="{name}" type="revolute">\n    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
            f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{lo:.9g}" upper="{hi:.9g}" velocity="{vel}" effort="{effort}"/>\n  </joint>\n'
        )
    for name, parent, child, xyz, rpy in FIXED:
        parts.append(
            f'  <joint name="{name}" type="fixed">\n    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
            f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n  </joint>\n'
        )
    parts.append("</robot>\n")
    return "".join(parts)


if __name__ == "__main__":
    # pinocchio's URDF parser (the CPU IK) knows no capsules: it gets a copy without geometry.
    for name, geometry in (("gen3.urdf", True), ("gen3_kinematics.urdf", False)):
        out = Path(__file__).with_name(name)
        out.write_text(urdf(geometry))
        print(f"wrote {out}")
