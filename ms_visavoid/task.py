"""Gen3ReachAvoid-v1: reach a random target with a Kinova Gen3 while avoiding a random sphere.

A ManiSkill3 rebuild of the task of Sanches & Romero (2021), "End-to-End Visual Obstacle Avoidance
for a Robotic Manipulator using Deep Reinforcement Learning"; numbers are the dissertation's unless
marked *project choice*. The full tables (observation, action, reward, arguments) are in README.md.
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import numpy as np
import pytorch_kinematics as pk
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose
from mani_skill.utils.structs.types import SimConfig

from ms_visavoid.collision import ArmCapsules, point_segment_distance, segment_segment_distance
from ms_visavoid.render_check import CAMERA_OBS_MODES, renderer_available, require_renderer
from ms_visavoid.robot import ARM_LINKS, KINEMATICS_URDF_PATH, START_QPOS, URDF_PATH, KinovaGen3

TASK_ID = "Gen3ReachAvoid-v1"
START_TCP = (-0.029, -0.015, 0.473)
"""The tool point at the start configuration, in the base frame (m)."""

# Capsule pairs checked for self-collision: links at least three apart in the chain. Closer pairs
# share a joint housing and overlap by construction (project choice).
SELF_COLLISION_PAIRS = [(i, j) for i in range(len(ARM_LINKS)) for j in range(i + 3, len(ARM_LINKS))]


def huber(x: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber loss: x^2/2 for |x| <= delta, else delta * (|x| - delta/2)."""
    ax = x.abs()
    return torch.where(ax <= delta, 0.5 * x * x, delta * (ax - 0.5 * delta))


@register_env(TASK_ID, max_episode_steps=250)
class Gen3ReachAvoidEnv(BaseEnv):
    """
    **Task Description:**
    A 7-DOF Kinova Gen3 (no gripper) at the centre of the floor of a 2 m cube moves its tool point to
    a target while avoiding a sphere. The policy moves the *agent*, a virtual pose that the arm
    follows through inverse kinematics; where the IK fails, the arm holds its last valid
    configuration and the agent is *decoupled* from it. A fixed top-down 64x64 camera sees the
    floor, the walls, the obstacle and the arm, never the target.

    **Randomizations:**
    - the target is uniform in spherical coordinates around the start tool point, polar axis +x:
      r in [0.45, 0.625] m, inclination in [0, 100] deg, azimuth in [0, 180] deg (never below the start)
    - each obstacle's pivot is uniform on the start-target segment, from 0.30 m after the start to
      0.15 m before the target; its centre is offset from the pivot by a radius uniform in
      [0, 0.30] m at a uniform angle in the plane perpendicular to the segment. Obstacles that
      would touch the arm or the agent at the start are resampled.
    - ``env.reset(options=dict(target_pos=..., obstacle_pos=...))`` fixes either instead (tests, demos).

    **Success Conditions:**
    - the tool point is within ``success_distance`` (0.10 m) of the target and nothing collides.

    **Failure Conditions:**
    - an arm link or the agent touches an obstacle, a link touches the floor or a wall, or two
      links at least three apart in the chain touch (capsule envelopes).
    """

    SUPPORTED_ROBOTS = ["kinova_gen3"]
    SUPPORTED_OBS_MODES = ("none", "state", "state_dict", "sensor_data", "rgb", "segmentation", "rgb+segmentation",
                           "rgb+depth", "depth", "rgb+depth+segmentation")
    agent: KinovaGen3

    def __init__(
        self,
        *args,
        robot_uids: str = "kinova_gen3",
        num_obstacles: int = 1,
        obstacle_radius: float = 0.075,
        success_distance: float = 0.10,
        max_decoupling: float = 0.3,
        decoupling_deadband: float = 0.02,
        c_target: float = 10.0,
        c_obstacle: float = 1.0,
        c_decoupling: float = 1.0,
        huber_delta: float = 0.5,
        d_ref: float = 0.2,
        obstacle_power: float = 8.0,
        success_reward: float = 20.0,
        collision_reward: float = -15.0,
        camera_size: int = 64,
        **kwargs,
    ):
        base_args = set(inspect.signature(BaseEnv.__init__).parameters) - {"self"}
        unknown = set(kwargs) - base_args
        if unknown or args:
            own = [p for p in inspect.signature(type(self).__init__).parameters if p not in ("self", "args", "kwargs")]
            raise TypeError(
                f"{TASK_ID}: unknown argument(s) {sorted(unknown) or list(args)}. Task arguments: {own}; "
                f"ManiSkill arguments: {sorted(base_args)}."
            )
        if num_obstacles < 0 or obstacle_radius <= 0 or success_distance <= 0 or max_decoupling <= 0:
            raise ValueError(
                f"{TASK_ID}: num_obstacles must be >= 0 and obstacle_radius, success_distance, max_decoupling > 0; "
                f"got {num_obstacles}, {obstacle_radius}, {success_distance}, {max_decoupling}."
            )
        self.num_obstacles = int(num_obstacles)
        self.obstacle_radius = float(obstacle_radius)
        self.success_distance = float(success_distance)
        self.max_decoupling = float(max_decoupling)
        self.decoupling_deadband = float(decoupling_deadband)
        self.c_target, self.c_obstacle, self.c_decoupling = float(c_target), float(c_obstacle), float(c_decoupling)
        self.huber_delta, self.d_ref, self.obstacle_power = float(huber_delta), float(d_ref), float(obstacle_power)
        self.success_reward, self.collision_reward = float(success_reward), float(collision_reward)
        self.camera_size = int(camera_size)

        obs_mode = kwargs.get("obs_mode") or "state"
        needs_camera = any(m in CAMERA_OBS_MODES for m in obs_mode.split("+")) or kwargs.get("render_mode") is not None
        if needs_camera:
            require_renderer(kwargs.get("render_backend"))
        kwargs.setdefault("reward_mode", "dense")  # the dissertation's reward; ManiSkill's default is normalized
        if kwargs.get("render_backend") is None:
            # Without a renderer, state-only use still works: SAPIEN then gets no render system at all.
            kwargs["render_backend"] = ("gpu" if torch.cuda.is_available() else "cpu") if renderer_available() else "none"
        super().__init__(robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=20)

    @property
    def _default_sensor_configs(self):
        # 2 m above the base, looking straight down; image up is +x (the robot's forward).
        pose = sapien_utils.look_at(eye=[0, 0, 2.0], target=[0, 0, 0], up=[1, 0, 0])
        return [CameraConfig("policy_camera", pose, self.camera_size, self.camera_size, math.radians(60), 0.01, 2.5)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.9, -0.9, 1.3], target=[0.0, 0.0, 0.45])
        return CameraConfig("render_camera", pose, 512, 512, math.radians(70), 0.01, 10)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())
        for controller in self.agent.controllers.values():
            if hasattr(controller.config, "max_decoupling"):
                controller.config.max_decoupling = self.max_decoupling

    def _build(self, name: str, color, body_type: str, pose, *, half_size=None, radius=None, collision: bool = True):
        """A box (``half_size``) or sphere (``radius``) actor; visuals only where a renderer exists."""
        builder = self.scene.create_actor_builder()
        if collision:
            builder.add_box_collision(half_size=half_size) if radius is None else builder.add_sphere_collision(radius=radius)
        if self.scene.can_render():
            material = sapien.render.RenderMaterial(base_color=color)
            if radius is None:
                builder.add_box_visual(half_size=half_size, material=material)
            else:
                builder.add_sphere_visual(radius=radius, material=material)
        builder.initial_pose = pose
        return builder.build_kinematic(name) if body_type == "kinematic" else builder.build_static(name)

    def _load_scene(self, options: dict):
        half = 1.0
        floor = self._build("floor", [0.55, 0.55, 0.55, 1], "static", sapien.Pose([0, 0, -0.05]), half_size=[half, half, 0.05])
        walls = [
            self._build(f"wall_{i}", [0.8, 0.8, 0.8, 1], "static", sapien.Pose(p), half_size=size)
            for i, (size, p) in enumerate([
                ([0.025, half, half], [half + 0.025, 0, half]),
                ([0.025, half, half], [-half - 0.025, 0, half]),
                ([half, 0.025, half], [0, half + 0.025, half]),
                ([half, 0.025, half], [0, -half - 0.025, half]),
            ])
        ]
        self.workspace = [floor, *walls]
        # Obstacles carry no physics shape: contact is decided analytically on the same capsules
        # (project choice: the episode ends at the first touch, so no contact response is needed).
        self.obstacles = [
            self._build(f"obstacle_{i}", [0.85, 0.15, 0.1, 1], "kinematic", sapien.Pose([0, 0, 3 + i]),
                        radius=self.obstacle_radius, collision=False)
            for i in range(self.num_obstacles)
        ]
        self.target = self._build("target", [0.1, 0.8, 0.2, 1], "kinematic", sapien.Pose([0, 0, 3]), radius=0.02,
                                  collision=False)
        self._hidden_objects.append(self.target)
        self.arm = ArmCapsules(self.agent.robot, URDF_PATH, ARM_LINKS)
        pairs = torch.tensor(SELF_COLLISION_PAIRS, device=self.device).T
        self._self_pair_i, self._self_pair_j = pairs[0], pairs[1]

    # ------------------------------------------------------------------ episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            n = len(env_idx)
            qpos = torch.as_tensor(START_QPOS, dtype=torch.float32).repeat(n, 1)
            self.agent.robot.set_qpos(qpos)
            self.agent.robot.set_qvel(torch.zeros_like(qpos))
            start = torch.tensor(START_TCP).expand(n, 3)
            target = self.sample_target(start)
            if "target_pos" in options:  # a fixed scene, for tests and demos
                target = torch.as_tensor(options["target_pos"], dtype=torch.float32).reshape(-1, 3).expand(n, 3)
            self.target.set_pose(Pose.create_from_pq(target))
            self._target_pos = getattr(self, "_target_pos", torch.zeros(self.num_envs, 3))
            self._target_pos[env_idx] = target
            if self.num_obstacles:
                centres = self.sample_obstacles(start, target, self._start_segments(n))
                if "obstacle_pos" in options:
                    shape = (n, self.num_obstacles, 3)
                    centres = torch.as_tensor(options["obstacle_pos"], dtype=torch.float32).reshape(-1, 3).expand(shape)
                obstacle_pos = getattr(self, "_obstacle_pos", torch.zeros(self.num_envs, self.num_obstacles, 3))
                obstacle_pos[env_idx] = centres
                self._obstacle_pos = obstacle_pos
                for k, obstacle in enumerate(self.obstacles):
                    obstacle.set_pose(Pose.create_from_pq(centres[:, k]))
            else:
                self._obstacle_pos = torch.zeros(self.num_envs, 0, 3)

    def _start_segments(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The arm's capsule segments at the start configuration, by forward kinematics of the URDF (the
        simulated link poses are not updated yet at reset on a GPU backend)."""
        if not hasattr(self, "_start_capsules"):
            chain = pk.build_chain_from_urdf(KINEMATICS_URDF_PATH.read_bytes())
            frames = chain.forward_kinematics(torch.as_tensor(START_QPOS, dtype=torch.float32)[None])
            mats = torch.stack([frames[name].get_matrix()[0] for name in ARM_LINKS]).to(self.device)
            a = mats[:, :3, 3] + torch.einsum("lij,lj->li", mats[:, :3, :3], self.arm.a)
            b = mats[:, :3, 3] + torch.einsum("lij,lj->li", mats[:, :3, :3], self.arm.b)
            self._start_capsules = (a[None], b[None])
        return tuple(s.expand(n, -1, -1) for s in self._start_capsules)

    @staticmethod
    def sample_target(start: torch.Tensor) -> torch.Tensor:
        """Targets around ``start`` (N, 3): polar axis +x, azimuth from -y over the top to +y."""
        n = len(start)
        r = 0.45 + 0.175 * torch.rand(n)
        theta = torch.deg2rad(100 * torch.rand(n))
        phi = torch.deg2rad(180 * torch.rand(n))
        direction = torch.stack([torch.cos(theta), -torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi)], 1)
        return start + r[:, None] * direction

    def sample_obstacles(self, start, target, arm_segments, max_tries: int = 100) -> torch.Tensor:
        """Obstacle centres (N, K, 3) around the start-target segment; resampled where they touch the arm."""
        n, k = len(start), self.num_obstacles
        seg = target - start
        length = torch.linalg.norm(seg, dim=1, keepdim=True)
        axis = seg / length
        # An orthonormal basis (u, v) of the plane perpendicular to the segment.
        helper = torch.where(axis[:, 2:3].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0]))
        u = torch.linalg.cross(axis, helper)
        u = u / torch.linalg.norm(u, dim=1, keepdim=True)
        v = torch.linalg.cross(axis, u)
        centres = torch.zeros(n, k, 3)
        todo = torch.ones(n, k, dtype=torch.bool)
        a, b = arm_segments
        clearance = self.obstacle_radius + self.arm.radii
        for _ in range(max_tries):
            d = 0.30 + (length - 0.45) * torch.rand(n, k)
            r_off = 0.30 * torch.rand(n, k)
            angle = 2 * math.pi * torch.rand(n, k)
            offset = r_off[..., None] * (torch.cos(angle)[..., None] * u[:, None] + torch.sin(angle)[..., None] * v[:, None])
            candidate = start[:, None] + d[..., None] * axis[:, None] + offset
            centres = torch.where(todo[..., None], candidate, centres)
            dist_arm = point_segment_distance(centres[:, :, None], a[:, None], b[:, None])  # (N, K, L)
            touching = (dist_arm <= clearance).any(-1)
            touching |= torch.linalg.norm(centres - start[:, None], dim=-1) <= self.obstacle_radius
            todo = touching
            if not todo.any():
                break
        else:
            raise RuntimeError(f"{TASK_ID}: could not place an obstacle clear of the arm in {max_tries} tries")
        return centres

    # ------------------------------------------------------------------ task state
    @property
    def agent_pose(self) -> Pose:
        """The agent: the controller's target pose (base frame, which is the sub-scene frame)."""
        controller = self.agent.controller
        return controller._target_pose if getattr(controller, "_target_pose", None) is not None else self.agent.tcp_pose

    def collisions(self, agent_pos: torch.Tensor) -> dict[str, torch.Tensor]:
        a, b = self.arm.segments()
        radii = self.arm.radii
        if self.num_obstacles:
            obs = self._obstacle_pos
            dist = point_segment_distance(obs[:, :, None], a[:, None], b[:, None]) - radii  # (N, K, L)
            obstacle = (dist <= self.obstacle_radius).any(-1).any(-1)
            obstacle |= (torch.linalg.norm(obs - agent_pos[:, None], dim=-1) <= self.obstacle_radius).any(-1)
        else:
            obstacle = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        ends = torch.cat([a[:, 1:], b[:, 1:]], dim=1)  # every link but the fixed base
        r = radii[1:].repeat(2)
        floor_or_wall = ((ends[..., 2] - r) <= 0).any(-1) | ((ends[..., :2].abs() + r[:, None]) >= 1.0).any(-1).any(-1)
        i, j = self._self_pair_i, self._self_pair_j
        gap = segment_segment_distance(a[:, i], b[:, i], a[:, j], b[:, j]) - radii[i] - radii[j]
        self_collision = (gap <= 0).any(-1)
        return dict(collision_obstacle=obstacle, collision_workspace=floor_or_wall, collision_self=self_collision,
                    arm_segments=torch.stack([a, b], dim=2))

    def evaluate(self) -> dict[str, Any]:
        tcp_pos = self.agent.tcp_pose.p
        agent_pos = self.agent_pose.p
        target_pos = self._target_pos
        d_target = torch.linalg.norm(tcp_pos - target_pos, dim=1)
        if self.num_obstacles:
            d_obstacle = torch.linalg.norm(self._obstacle_pos - tcp_pos[:, None], dim=-1).min(dim=1).values
        else:
            d_obstacle = torch.full_like(d_target, float("inf"))
        d_decoupling = torch.linalg.norm(agent_pos - tcp_pos, dim=1)
        collisions = self.collisions(agent_pos)
        arm_segments = collisions.pop("arm_segments")
        fail = collisions["collision_obstacle"] | collisions["collision_workspace"] | collisions["collision_self"]
        success = (d_target <= self.success_distance) & ~fail
        info = dict(
            success=success,
            fail=fail,
            **collisions,
            target_pos=target_pos.clone(),
            obstacle_pos=self._obstacle_pos[:, 0].clone() if self.num_obstacles else torch.zeros_like(tcp_pos),
            tcp_pos=tcp_pos,
            agent_pos=agent_pos.clone(),
            d_target=d_target,
            d_obstacle=d_obstacle,
            d_decoupling=d_decoupling,
            arm_segments=arm_segments,
            ik_success=getattr(self.agent.controller, "ik_success", torch.ones_like(success)).clone(),
        )
        if self.num_obstacles > 1:
            info["obstacles_pos"] = self._obstacle_pos.clone()
        info.update(self.reward_terms(info))
        return info

    def reward_terms(self, info: dict) -> dict[str, torch.Tensor]:
        """The reward's signed terms; their sum is the reward at every step.

        Shaping: -c_target*Huber(d_target) - c_obstacle*(d_ref/(d_obstacle+d_ref))^p - c_decoupling*d_decoupling
        (d_decoupling counted as 0 below ``decoupling_deadband``). On success the shaping terms are
        0 and ``reward_outcome`` is +20; on a collision ``reward_outcome`` is -15, added to the shaping.
        """
        success, fail = info["success"], info["fail"]
        r_target = -self.c_target * huber(info["d_target"], self.huber_delta)
        r_obstacle = -self.c_obstacle * (self.d_ref / (info["d_obstacle"] + self.d_ref)) ** self.obstacle_power
        d_dec = info["d_decoupling"]
        r_decoupling = -self.c_decoupling * torch.where(d_dec < self.decoupling_deadband, torch.zeros_like(d_dec), d_dec)
        zero = torch.zeros_like(r_target)
        outcome = torch.where(success, zero + self.success_reward, torch.where(fail, zero + self.collision_reward, zero))
        return dict(
            reward_target=torch.where(success, zero, r_target),
            reward_obstacle=torch.where(success, zero, r_obstacle),
            reward_decoupling=torch.where(success, zero, r_decoupling),
            reward_outcome=outcome,
        )

    def _get_obs_extra(self, info: dict):
        agent = self.agent_pose
        obs = dict(
            tcp_pose=self.agent.tcp_pose.raw_pose,
            agent_pose=agent.raw_pose.clone(),
            target_pos=self._target_pos.clone(),
        )
        if self.obs_mode_struct.use_state and self.num_obstacles:
            obs["obstacle_pos"] = self._obstacle_pos.reshape(self.num_envs, -1).clone()
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return info["reward_target"] + info["reward_obstacle"] + info["reward_decoupling"] + info["reward_outcome"]

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / self.success_reward

    def step(self, action):
        if action is not None and not isinstance(action, dict):
            values = torch.as_tensor(np.asarray(action) if not isinstance(action, torch.Tensor) else action)
            if not torch.isfinite(values).all():
                bad = (~torch.isfinite(values.reshape(-1, values.shape[-1]))).any(-1).nonzero().flatten().tolist()
                raise ValueError(
                    f"{TASK_ID}: the action has NaN or infinite values (rows {bad}); nothing was applied. "
                    "Check the policy's output (e.g. torch.nan_to_num or an assertion upstream)."
                )
        return super().step(action)
