"""The arm's capsule envelope and the batched distances the task's collision check is made of.

Each arm link's collision geometry in ``gen3.urdf`` is one capsule; reading them from the URDF keeps
the physics, the rendering and this analytic check on the same numbers. Everything is batched and
written once for torch (thousands of GPU sub-scenes) and numpy (the CPU backend's one scene, where
numpy is several times faster on arrays this small); see ``ms_visavoid.arrays``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import torch
from transforms3d.euler import euler2mat

from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix
from mani_skill.utils.structs import Articulation
from ms_visavoid.arrays import namespace, norm


def read_capsules(urdf_path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Per link with a capsule collision: its segment ends ``(a, b)`` in the link frame and its radius."""
    capsules = {}
    for link in ET.parse(urdf_path).getroot().iter("link"):
        for collision in link.iter("collision"):
            capsule = collision.find("geometry/capsule")
            if capsule is None:
                continue
            origin = collision.find("origin")
            xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
            rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
            axis = euler2mat(*rpy, axes="sxyz")[:, 2]
            half = float(capsule.get("length")) / 2
            capsules[link.get("name")] = (xyz - axis * half, xyz + axis * half, float(capsule.get("radius")))
    return capsules


def point_segment_distance(p, a, b):
    """Distance from points ``p`` to segments ``ab``; all (..., 3), broadcast; numpy or torch."""
    ab = b - a
    t = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clip(1e-12, None)
    closest = a + t.clip(0, 1)[..., None] * ab
    return norm(p - closest)


def segment_segment_distance(a1, b1, a2, b2):
    """Distance between segments ``a1b1`` and ``a2b2``; all (..., 3), broadcast; numpy or torch (Ericson, RTCD 5.1.9)."""
    xp = namespace(a1, b1, a2, b2)
    d1, d2, r = b1 - a1, b2 - a2, a1 - a2
    a = (d1 * d1).sum(-1).clip(1e-12, None)
    e = (d2 * d2).sum(-1).clip(1e-12, None)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    denom = (a * e - b * b).clip(1e-12, None)
    s = ((b * f - c * e) / denom).clip(0, 1)
    t = (b * s + f) / e
    # Where t leaves [0, 1], clamp it and recompute s for that end of the second segment.
    t_clamped = t.clip(0, 1)
    s = xp.where(t != t_clamped, ((b * t_clamped - c) / a).clip(0, 1), s)
    p1 = a1 + s[..., None] * d1
    p2 = a2 + t_clamped[..., None] * d2
    return norm(p1 - p2)


class ArmCapsules:
    """World-frame capsules of an articulation's links, batched over sub-scenes."""

    def __init__(self, robot: Articulation, urdf_path: str | Path, link_names: list[str]):
        capsules = read_capsules(urdf_path)
        self.link_names = link_names
        self.links = [robot.links_map[name] for name in link_names]
        device = robot.device
        self.gpu = device.type == "cuda"
        self.a = torch.tensor(np.stack([capsules[n][0] for n in link_names]), dtype=torch.float32, device=device)
        self.b = torch.tensor(np.stack([capsules[n][1] for n in link_names]), dtype=torch.float32, device=device)
        self.radii = torch.tensor([capsules[n][2] for n in link_names], dtype=torch.float32, device=device)

    def segments(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Segment ends in the sub-scene frame, each (N, L, 3)."""
        if not self.gpu:
            return tuple(torch.from_numpy(ends) for ends in self.segments_numpy())
        p = torch.stack([link.pose.p for link in self.links], dim=1)
        rot = quaternion_to_matrix(torch.stack([link.pose.q for link in self.links], dim=1))
        a = p + torch.einsum("nlij,lj->nli", rot, self.a)
        b = p + torch.einsum("nlij,lj->nli", rot, self.b)
        return a, b

    def segments_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        """``segments`` as numpy arrays, on a CPU backend: one array from the scenes' SAPIEN link poses
        (ManiSkill's batched ``Link.pose`` costs ~35 us a call here)."""
        poses = [obj.entity_pose.to_transformation_matrix() for link in self.links for obj in link._objs]
        mats = np.array(poses, dtype=np.float32).reshape(len(self.links), -1, 4, 4).transpose(1, 0, 2, 3)
        p, rot = mats[..., :3, 3], mats[..., :3, :3]
        return tuple(p + (rot @ ends.numpy()[:, :, None])[..., 0] for ends in (self.a, self.b))
