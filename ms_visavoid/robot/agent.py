"""The Kinova Gen3 7-DOF arm (no gripper) as a ManiSkill agent, and the "agent pose" controller.

The dissertation's *agent* is a virtual pose that the policy moves; the arm follows it through
inverse kinematics. ``AgentPoseController`` is ManiSkill's end-effector delta-pose controller with
three additions that make that mechanism explicit:

- the agent is clamped to an axis-aligned box (the 2 m workspace) and kept within
  ``max_decoupling`` metres of the tool point;
- when the IK has no solution (or one outside the joint limits) the arm holds its last valid
  joint target while the agent keeps moving: the arm and the agent are *decoupled*;
- on a GPU backend the IK is a batched damped-least-squares solve (``dls_ik``), iterated to
  convergence, so that failure is detected there too (ManiSkill's own GPU IK is a single step).
"""

from __future__ import annotations

import functools
import os
import tempfile
import xml.etree.ElementTree as ET
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sapien
import torch
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import PDJointPosControllerConfig
from mani_skill.agents.controllers.pd_ee_pose import PDEEPoseController, PDEEPoseControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.utils.geometry.rotation_conversions import (
    matrix_to_quaternion,
    quaternion_to_axis_angle,
    quaternion_to_matrix,
)
from mani_skill.utils.structs import Articulation, Pose

from ms_visavoid.arrays import namespace, to_numpy, to_torch
from ms_visavoid.robot import agent_pose
from ms_visavoid.robot.constants import (
    AGENT_HIGH,
    AGENT_LOW,
    ARM_DAMPING,
    ARM_FORCE_LIMIT,
    ARM_JOINTS,
    ARM_STIFFNESS,
    KINEMATICS_URDF_PATH,
    POS_STEP,
    ROT_STEP,
    START_QPOS,
    TCP_LINK,
    URDF_PATH,
)
from ms_visavoid.robot.kinematics import read_capsules
from ms_visavoid.spec.variants import TaskConfig


@functools.cache
def collision_only_urdf() -> str:
    """``gen3.urdf`` without its visuals, for scenes with no renderer (SAPIEN's loader needs one for materials)."""
    root = ET.parse(URDF_PATH).getroot()
    for link in root.iter("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    path = Path(tempfile.gettempdir()) / f"ms_visavoid_gen3_no_visuals_{os.getpid()}.urdf"
    ET.ElementTree(root).write(path)
    return str(path)


def dls_ik(
    chain,
    target: Pose,
    q0: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    iterations: int = 20,
    damping: float = 1e-3,
    pos_tol: float = 1e-3,
    rot_tol: float = 1e-2,
    position_only: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched damped-least-squares IK on a pytorch_kinematics ``chain``.

    Returns ``(qpos, success)``: joint values clamped to ``[lower, upper]`` after at most
    ``iterations`` Gauss-Newton steps, and whether each row reached ``target`` within
    ``pos_tol`` metres and ``rot_tol`` radians (``position_only``: the orientation is free).
    """
    q = q0.clone()
    target_rot = quaternion_to_matrix(target.q)
    for _ in range(iterations):
        m = chain.forward_kinematics(q).get_matrix()
        pos_err = target.p - m[:, :3, 3]
        rot_err = quaternion_to_axis_angle(matrix_to_quaternion(target_rot @ m[:, :3, :3].transpose(1, 2)))
        err = pos_err if position_only else torch.cat([pos_err, rot_err], dim=1)
        j = chain.jacobian(q)[:, : err.shape[1]]
        jt = j.transpose(1, 2)
        eye = torch.eye(err.shape[1], device=q.device, dtype=q.dtype)
        dq = jt @ torch.linalg.solve(j @ jt + damping * eye, err.unsqueeze(-1))
        q = torch.clamp(q + dq.squeeze(-1), lower, upper)
    m = chain.forward_kinematics(q).get_matrix()
    pos_err = torch.linalg.norm(target.p - m[:, :3, 3], dim=1)
    rot_err = torch.linalg.norm(
        quaternion_to_axis_angle(matrix_to_quaternion(target_rot @ m[:, :3, :3].transpose(1, 2))), dim=1
    )
    return q, (pos_err < pos_tol) & ((rot_err < rot_tol) | position_only)


class AgentPoseController(PDEEPoseController):
    """End-effector delta-pose control of a virtual *agent* pose, with decoupling on IK failure.

    Action (normalized to [-1, 1]): ``(dx, dy, dz, droll, dpitch, dyaw)``; translation scaled to
    ``pos_upper`` metres, each rotation component to ``rot_upper`` radians (XYZ Euler angles in the
    root frame). With ``use_target=True`` the controller's target pose is the agent.

    Poses inside ``set_action`` are raw (N, 7) arrays (position, quaternion wxyz in the base frame):
    torch tensors, or numpy arrays where ``numpy_path`` is set (the task sets it on a CPU backend, where
    the same arithmetic in numpy is several times faster on one scene).
    """

    config: AgentPoseControllerConfig
    numpy_path = False
    """Run ``set_action`` in numpy (one CPU scene; the task's ``numpy_on_cpu``)."""

    def _initialize_joints(self):
        super()._initialize_joints()
        limits = self.articulation.get_qlimits()[0, self.active_joint_indices].to(self.device)
        self._qlow, self._qhigh = limits[:, 0], limits[:, 1]
        self.ik_success = torch.ones(self.scene.num_envs, dtype=torch.bool, device=self.device)
        if not self.kinematics.use_gpu_ik:  # pinocchio's index arrays and limits, converted once
            kin = self.kinematics
            self._pinocchio = {name: index.cpu().numpy() for name, index in dict(
                model_joints=kin.pmodel_active_joint_indices, arm_joints=self.active_joint_indices,
                controlled=kin.pmodel_controlled_joint_indices, qmask=kin.qmask, low=self._qlow, high=self._qhigh,
            ).items()}

    def reset(self):
        super().reset()
        self.ik_success[self.scene._reset_mask] = True

    @property
    def moves_in_base_frame(self) -> bool:
        """The task's action: deltas of position and XYZ Euler rotation, both in the base frame."""
        return self.config.frame == "root_translation:root_aligned_body_rotation" and self.config.use_delta

    @property
    def ee_pose_at_base(self) -> Pose:
        if self.scene.gpu_sim_enabled:
            return super().ee_pose_at_base
        return Pose.create(torch.from_numpy(self.ee_raw_pose_at_base()).to(self.device))

    def ee_raw_pose_at_base(self) -> np.ndarray:
        """The tool pose in the base frame (N, 7) on a CPU backend, by SAPIEN's own pose algebra, cheaper on one
        scene than ManiSkill's batched Pose inverse and product."""
        pairs = zip(self.root_link._objs, self.ee_link._objs, strict=True)
        poses = [root.entity_pose.inv() * ee.entity_pose for root, ee in pairs]
        return np.array([np.concatenate([p.p, p.q]) for p in poses], dtype=np.float32)

    def _clip_and_scale_action(self, action):
        return agent_pose.scale_action(action, self.config.pos_upper, self.config.rot_upper)

    def move_agent(self, previous, action):
        """The agent (N, 7) after ``action`` (scaled) from the ``previous`` agent (N, 7)."""
        if not self.moves_in_base_frame:
            return super().compute_target_pose(Pose.create(previous), action).raw_pose
        return agent_pose.move_agent(previous, action)

    def limit_agent(self, agent, tcp):
        """Clamp the agent (N, 7) to the workspace box and to ``max_decoupling`` metres from the tool point ``tcp``."""
        config = self.config
        return agent_pose.limit_agent(agent, tcp, config.agent_low, config.agent_high, config.max_decoupling)

    def solve_ik(self, target, qpos_all):
        """Joint targets for ``target`` (N, 7, base frame) from the articulation's ``qpos_all``, and a success
        mask; failures keep the current qpos. numpy or torch, as ``target``.

        A solution is a failure too when it leaves the joint limits or lies more than
        ``max_joint_step`` from the current configuration."""
        kin = self.kinematics
        if kin.use_gpu_ik:
            q0 = qpos_all[:, kin.active_ancestor_joint_idxs]
            q, ok = dls_ik(kin.pk_chain, Pose.create(target), q0, self._qlow, self._qhigh)
            return q, ok & ((q - q0).abs().amax(dim=1) <= self.config.max_joint_step)
        if isinstance(target, torch.Tensor):  # the torch path on a CPU backend: pinocchio takes numpy
            return to_torch(self.solve_ik(*to_numpy((target, qpos_all))), self.device)
        pin = self._pinocchio
        q0 = qpos_all[:, pin["model_joints"]]
        qpos = qpos_all[:, pin["arm_joints"]].copy()
        success = np.zeros(len(q0), dtype=bool)
        for i in range(len(q0)):
            result, ok, _ = kin.pmodel.compute_inverse_kinematics(
                kin.end_link_idx,
                sapien.Pose(target[i, :3], target[i, 3:]),
                initial_qpos=q0[i],
                active_qmask=pin["qmask"],
                eps=self.config.ik_eps,
                max_iterations=self.config.ik_iterations,
                dt=self.config.ik_step,
            )
            q = result[pin["controlled"]]
            near = np.abs(q - qpos[i]).max() <= self.config.max_joint_step
            if ok and near and np.all(q >= pin["low"]) and np.all(q <= pin["high"]):
                qpos[i] = q
                success[i] = True
        return qpos, success

    def set_action(self, action):
        numpy = self.numpy_path and self.moves_in_base_frame
        action = self._preprocess_action(action.cpu().numpy() if numpy else action)
        if numpy:
            qpos_all, tcp = self.articulation._objs[0].qpos[None], self.ee_raw_pose_at_base()
            previous_agent = self._target_pose.raw_pose.numpy() if self.config.use_target else tcp
            previous_qpos = self._target_qpos.numpy()
        else:
            qpos_all, tcp = self.articulation.get_qpos(), self.ee_pose_at_base.raw_pose
            previous_agent = self._target_pose.raw_pose if self.config.use_target else tcp
            previous_qpos = self._target_qpos
        agent = self.move_agent(previous_agent, action)
        if self.config.use_target:
            agent = self.limit_agent(agent, tcp)
        qpos, ik_success = self.solve_ik(agent, qpos_all)
        # Decoupling: where the IK fails the arm holds its last valid joint target.
        target_qpos = namespace(agent).where(ik_success[:, None], qpos, previous_qpos)
        self._target_pose = Pose.create(to_torch(agent, self.device))
        self.ik_success, self._target_qpos = to_torch((ik_success, target_qpos), self.device)
        self.set_drive_targets(target_qpos)

    def set_drive_targets(self, targets):
        if isinstance(targets, np.ndarray):  # one CPU scene: SAPIEN's joints directly, no tensor per joint
            for joint, target in zip(self.joints, targets[0], strict=True):
                joint._objs[0].set_drive_target(float(target))
        else:
            super().set_drive_targets(targets)


@dataclass
class AgentPoseControllerConfig(PDEEPoseControllerConfig):
    agent_low: tuple[float, float, float] = AGENT_LOW
    """Lower corner of the box the agent is clamped to, in the robot's base frame (m)."""
    agent_high: tuple[float, float, float] = AGENT_HIGH
    """Upper corner of that box (m)."""
    max_decoupling: float = TaskConfig.max_decoupling
    """Largest distance (m) the agent may be from the tool point."""
    max_joint_step: float = float("inf")
    """Largest joint change (rad) accepted from one IK solve (off by default, as the original, whose arm goes to
    any IK solution and fails if it collides on the way; 0.25 would keep the arm on one IK branch, at the cost
    of about a quarter of the naive policy's successes, measured)."""
    ik_iterations: int = 100
    """CPU IK (pinocchio CLIK) iteration cap; GPU IK uses ``dls_ik``'s defaults."""
    ik_step: float = 0.5
    """CPU IK step size (pinocchio's ``dt``)."""
    ik_eps: float = 1e-4
    """CPU IK convergence tolerance on the SE(3) error norm."""
    controller_cls = AgentPoseController


@register_agent()
class KinovaGen3(BaseAgent):
    """Kinova Gen3 7-DOF, spherical wrist, no gripper; primitive geometry (see ``assets/kinova_gen3``)."""

    uid = "kinova_gen3"
    urdf_path = str(URDF_PATH)
    disable_self_collisions = True  # self-collision is checked analytically by the task (capsules)

    keyframes = dict(
        start=Keyframe(qpos=START_QPOS, pose=sapien.Pose()),
        home=Keyframe(qpos=np.array([0.0, 0.26180, 3.14159, -2.26893, 0.0, 0.95993, 1.57080]), pose=sapien.Pose()),
        retract=Keyframe(qpos=np.array([0.0, -0.34907, 3.14159, -2.54818, 0.0, -0.87266, 1.57080]), pose=sapien.Pose()),
        zero=Keyframe(qpos=np.zeros(7), pose=sapien.Pose()),
    )

    arm_joint_names = ARM_JOINTS
    tcp_link_name = TCP_LINK
    # Critically damped for the links' inertia; gravity is compensated (ManiSkill disables it on the links).
    arm_stiffness = list(ARM_STIFFNESS)
    arm_damping = list(ARM_DAMPING)
    arm_force_limit = list(ARM_FORCE_LIMIT)

    pos_step = POS_STEP
    rot_step = ROT_STEP

    def _load_articulation(self, initial_pose=None):
        if not self.scene.can_render():
            self.urdf_path = collision_only_urdf()
        super()._load_articulation(initial_pose)

    def _after_init(self):
        self.tcp = self.robot.links_map[self.tcp_link_name]

    @property
    def tcp_pose(self) -> Pose:
        if self.scene.gpu_sim_enabled:
            return self.tcp.pose
        # CPU: one scene; ManiSkill's Link.pose builds the batch from a list of SAPIEN poses, which costs more.
        pose = self.tcp._objs[0].entity_pose
        return Pose.create(torch.from_numpy(np.concatenate([pose.p, pose.q])[None]).to(self.device))

    @property
    def _controller_configs(self):
        common_kwargs = dict(
            stiffness=self.arm_stiffness,
            damping=self.arm_damping,
            force_limit=self.arm_force_limit,
        )
        pd_ee_delta_pose = AgentPoseControllerConfig(
            joint_names=self.arm_joint_names,
            pos_lower=-self.pos_step,
            pos_upper=self.pos_step,
            rot_lower=-self.rot_step,
            rot_upper=self.rot_step,
            ee_link=self.tcp_link_name,
            urdf_path=str(KINEMATICS_URDF_PATH),
            **common_kwargs,
        )
        pd_ee_target_delta_pose = deepcopy(pd_ee_delta_pose)
        pd_ee_target_delta_pose.use_target = True
        pd_joint_delta_pos = PDJointPosControllerConfig(
            self.arm_joint_names, lower=-0.1, upper=0.1, use_delta=True, **common_kwargs
        )
        return dict(
            pd_ee_target_delta_pose=pd_ee_target_delta_pose,
            pd_ee_delta_pose=pd_ee_delta_pose,
            pd_joint_delta_pos=pd_joint_delta_pos,
        )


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
        (ManiSkill's batched ``Link.pose`` builds a batch at every call)."""
        poses = [obj.entity_pose.to_transformation_matrix() for link in self.links for obj in link._objs]
        mats = np.array(poses, dtype=np.float32).reshape(len(self.links), -1, 4, 4).transpose(1, 0, 2, 3)
        p, rot = mats[..., :3, 3], mats[..., :3, :3]
        return tuple(p + (rot @ ends.numpy()[:, :, None])[..., 0] for ends in (self.a, self.b))
