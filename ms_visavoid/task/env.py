"""Gen3ReachAvoid-v1 and its variants: the ManiSkill hooks; the specification is ``Gen3ReachAvoidEnv``'s docstring.

The arguments and variants are ``ms_visavoid.spec``'s, the scene and its draws ``scene``'s, the step's collisions, info
and reward ``checks``', the cameras and observation parts ``observations``', the complete state ``sim_state``'s.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import sapien
import torch
from gymnasium.utils import seeding
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose
from mani_skill.utils.structs.types import SimConfig

from ms_visavoid.arrays import to_torch
from ms_visavoid.robot.agent import ArmCapsules, KinovaGen3
from ms_visavoid.robot.constants import ARM_LINKS, SELF_COLLISION_PAIRS, START_QPOS, START_TCP, URDF_PATH
from ms_visavoid.spec.label import OBSTACLE_SHAPES, LabelLayout
from ms_visavoid.spec.variants import (
    MAX_EPISODE_STEPS,
    SUPPORTED_ROBOTS,
    TASK_ID,
    VARIANTS,
    TaskConfig,
)
from ms_visavoid.task import observations, reality_gap, scene, sim_state
from ms_visavoid.task.arguments import split_arguments
from ms_visavoid.task.checks import step_info


@register_env(TASK_ID, max_episode_steps=MAX_EPISODE_STEPS)
class Gen3ReachAvoidEnv(BaseEnv):
    """
    Reach a random target with a Kinova Gen3 while avoiding a random sphere seen by a fixed camera.

    ## Description

    A 7-DOF Kinova Gen3 (no gripper) at the centre of the floor of a 2 m cube (floor and four walls) moves its tool
    point to a target while avoiding a sphere. The policy moves the *agent*, a virtual tool pose (the target pose of the
    ``pd_ee_target_delta_pose`` controller) that the arm follows through inverse kinematics. Where the IK has no
    solution within the joint limits, the arm holds its last valid configuration and the agent moves on alone: it is
    *decoupled*, and the arm tries again at every step. A fixed top-down 64x64 camera sees the floor, the walls, the
    obstacle and the arm, never the target or the agent. Control runs at 20 Hz over 100 Hz physics (5 sub-steps).

    The arguments (below) extend the dissertation's scene, whose limits it names itself (one sphere of one size, one
    fixed camera): ``num_obstacles`` obstacles, each a sphere, an axis-aligned box or a vertical capsule
    (``obstacle_shapes``) of sizes drawn from ``obstacle_size_range``, seen by one or two fixed cameras
    (``camera_views``). The defaults are the dissertation's task, unchanged. Registered variants:

    | id | differs from ``Gen3ReachAvoid-v1`` in (``VARIANTS``) |
    |---|---|
    | ``Gen3ReachAvoidClutter-v1`` | ``num_obstacles=3``, ``obstacle_shapes=("sphere", "box", "capsule")``, |
    | | ``obstacle_size_range=(0.05, 0.1)`` |
    | ``Gen3ReachAvoidTwoCam-v1`` | ``camera_views=("top", "side")`` |
    | ``Gen3ReachAvoidClutterTwoCam-v1`` | the clutter variant's arguments and ``camera_views=("top", "side")`` |
    | ``Gen3ReachAvoidDepth-v1`` | ``camera_depth=True`` (the top camera's depth image beside its segmentation) |
    | ``Gen3ReachAvoidClutterDepth-v1`` | the clutter variant's arguments and ``camera_depth=True`` |
    | ``Gen3ReachAvoidClutterInstanceDepth-v1`` | the ClutterDepth variant's and ``instance_segmentation=True`` |
    | ``Gen3ReachAvoidRandomized-v1`` | the reality gap's arguments on (Reality Gap, below) |
    | ``Gen3ReachAvoidRandomizedDepth-v1`` | the Randomized variant's, ``camera_depth=True``, ``depth_noise_cm=1.0``, |
    | | ``depth_hole=0.01`` |

    *Shapes, sizes and how they are drawn.* Every obstacle is axis-aligned: a box does not turn, a capsule stands
    upright (its axis along z). Its size is ``half_extents``, the half sizes of its axis-aligned bounding box: (r, r, r)
    for a sphere of radius r, the box's own, (r, r, r + l) for a capsule of radius r and axis half-length l. SAPIEN
    fixes a primitive's size when it is built, so each obstacle *slot* holds one kinematic actor per shape of
    ``obstacle_shapes``, built per sub-scene with its own size (ManiSkill's ``set_scene_idxs`` / ``Actor.merge``); at
    every reset each slot draws its shape and the unused actors wait at z = -10 m, below the floor and out of every
    camera. Sizes are therefore drawn at each *reconfiguration* (ManiSkill's convention for object variety), per
    sub-scene, from ManiSkill's per-sub-scene episode RNG, so a seed gives the same sizes on CPU and GPU: with
    ``obstacle_size_range=(lo, hi)`` a sphere's radius, each half extent of a box, and a capsule's radius and axis
    half-length are uniform in [lo, hi]; without one (the default) each of them is ``obstacle_radius``.
    ``reconfiguration_freq=1`` redraws the sizes at every reset on the CPU backend, from the reset's seed (each such
    reset rebuilds the scene). ``ms_visavoid.vector`` reconfigures at every full reset of a task with a size range, so
    row i's sizes follow from its first seed on either backend; ManiSkill cannot reconfigure on a partial reset, so GPU
    batches keep their sizes between full resets: every episode a row plays until its next full reset has its sizes.
    ``obstacle_size_per_episode=True`` (one scene per process: the CPU backend) draws them at every reset instead,
    from the reset's seed, and swaps each obstacle's render body for one of that size (``scene.resize_obstacles``, no
    rebuild): an episode's sizes then follow from its own seed, whichever row plays it and whatever it played before.
    The sizes in use are ``info["obstacle_half_extents"]`` and the collision check reads them, per sub-scene.

    The task of Sanches & Romero (2021), "End-to-End Visual Obstacle Avoidance for a Robotic Manipulator using Deep
    Reinforcement Learning" (ICMC-USP), rebuilt on ManiSkill3; numbers are the dissertation's unless *project choice*.

    ## Action Space

    ``Box(-1, 1, (6,), float32)`` per environment, (N, 6) batched; values are clipped to [-1, 1]. A NaN or infinite
    value raises ``ValueError`` before anything is applied.

    | index | action (``pd_ee_target_delta_pose``, the default) | range | scaled to |
    |---|---|---|---|
    | 0 | agent translation along x (base frame) | [-1, 1] | 0.01 m per step |
    | 1 | agent translation along y (base frame) | [-1, 1] | 0.01 m per step |
    | 2 | agent translation along z (base frame) | [-1, 1] | 0.01 m per step |
    | 3 | agent rotation about x (XYZ Euler, base frame) | [-1, 1] | 2 degrees per step |
    | 4 | agent rotation about y (XYZ Euler, base frame) | [-1, 1] | 2 degrees per step |
    | 5 | agent rotation about z (XYZ Euler, base frame) | [-1, 1] | 2 degrees per step |

    ManiSkill's order, translation first; the dissertation lists (yaw, pitch, roll, dx, dy, dz). The agent is clamped to
    the box [-1, 1] x [-1, 1] x [0, 2] m and to ``max_decoupling`` of the tool point (a cap is a *project choice*; the
    original has none). Also available: ``pd_ee_delta_pose`` (deltas from the current tool pose, no agent memory) and
    ``pd_joint_delta_pos``.

    ## Observation Space

    ManiSkill's own observation, ``obs_mode="state"`` by default (ManiSkill's ``state_dict`` flattened in this order:
    (N, 38 + 3K) for K obstacles, (N, 41) by default, plus K * F where ``obstacle_label`` is there). Poses are position
    (3) then quaternion wxyz (4), in the sub-scene frame, whose origin is the robot base:

    | key | shape | meaning | unit |
    |---|---|---|---|
    | ``agent/qpos`` | (N, 7) | joints 1-7 | rad |
    | ``agent/qvel`` | (N, 7) | joint velocities | rad/s |
    | ``agent/controller/target_pose`` | (N, 7) | the agent (target-pose control modes) | m, - |
    | ``extra/tcp_pose`` | (N, 7) | tool point, 6.46 cm beyond the flange along its axis | m, - |
    | ``extra/agent_pose`` | (N, 7) | the agent | m, - |
    | ``extra/target_pos`` | (N, 3) | the target | m |
    | ``extra/obstacle_pos`` | (N, 3K) | obstacle centres, slot order (state modes only) | m |
    | ``extra/obstacle_label`` | (N, K * F) | ``obstacle_label`` (state modes, only where K > 1 or F > 3) | m, - |

    ``obstacle_label`` describes every obstacle, F values each, nearest to the start tool point
    (``robot.constants.START_TCP``) first: its centre (3); its half extents (3) where sizes can differ (a size range or
    more than one shape); a one-hot of its shape over ``obstacle_shapes`` (one value per entry, in that order) where
    there is more than one shape. So F = 3 and the label is the obstacle's centre for the dissertation's task (and for
    any one-shape, one-size task); F = 9 for the clutter variant. The order is a function of the scene alone (not of the
    slots, whose order is arbitrary), so that a network that sees the scene can tell which obstacle each part of the
    label describes.

    Camera modes (every ManiSkill mode: a sum of textures, ``rgbd``, ``pointcloud``, ``sensor_data``, each also with
    ``+state``/``+state_dict``) leave out ``obstacle_pos`` and ``obstacle_label``; per camera, ``sensor_data/<camera>``
    holds the textures asked for (``segmentation``: int16 (N, 64, 64, 1), the actor ids of ``segmentation_id_map``;
    ``rgb``, ``albedo``: uint8 (N, 64, 64, 3); ``depth``: int16 (N, 64, 64, 1), mm; ``position``: int16 (N, 64, 64, 3),
    mm, camera frame; ``normal``: float32 (N, 64, 64, 3); ``rgbd``: rgb and depth; ``sensor_data``: the shader's raw
    ``Color`` and ``PositionSegmentation``), with ``sensor_param/<camera>`` (left out once ``VisAvoidObservation`` wraps
    the task, which reads none of it). ``pointcloud`` gives instead ``pointcloud/xyzw`` float32 (N, V * 4096, 4): every
    pixel's point in the sub-scene frame, w = 0 for the background (no actor), and per point ``pointcloud/rgb`` uint8
    (N, P, 3) and ``pointcloud/segmentation`` int16 (N, P, 1), the actor id: an obstacle's points carry its actors'
    ``per_scene_id`` (``env.obstacles``), an arm link's its link's. The minimal shader renders all of it but ``normal``
    and ``albedo``, which come from ManiSkill's default shader. ``camera_views`` names the cameras (``CAMERAS``):
    ``"top"`` is ``policy_camera``, 2 m above the base looking straight down, 60 degree field of view, near 0.01 m, far
    2.5 m, image up +x (the dissertation's); ``"side"`` is ``side_camera``, at (0.25, -0.98, 0.55) m just inside the -y
    wall looking along +y at (0.25, 0, 0.55) m, 90 degree field of view, near 0.01 m, far 2.5 m, image up +z, image
    right +x: it sees height, which the top view does not.

    ``ms_visavoid.task.wrappers.VisAvoidObservation(env, model="visual")`` (needs ``obs_mode="segmentation"``, with
    ``camera_depth`` ``"depth+segmentation"``) gives the dissertation's visual state, a dict (the image has one channel
    per entry of ``camera_views``, in that order: V = 1 by default):

    | key / index | meaning | unit |
    |---|---|---|
    | ``image`` | uint8 (N, V, 64, 64): floor/walls 0, obstacles 85, arm 255 (target and agent never drawn) | - |
    | | with ``instance_segmentation`` each obstacle its own level (85, 130, 175 for three), in the label's order | |
    | ``depth`` | only with ``camera_depth``: uint8 (N, V, 64, 64), distance along each camera's axis, 255 beyond | cm |
    | ``state[0:3]`` | target position | m |
    | ``state[3:6]`` | agent position | m |
    | ``state[6:10]`` | agent orientation, quaternion wxyz with w >= 0 | - |
    | ``state[10:16]`` | joints 1, 2, 4, 5, 6, 7 divided by pi (joint 3 is the IK's free parameter) | - |
    | ``state[16:19]`` | tool point position | m |
    | ``state[19:23]`` | tool orientation, quaternion wxyz with w >= 0 | - |

    ``VisAvoidObservation(env, model="scalar")`` (needs ``obs_mode="state_dict"``) gives a float32 (N, K * F + 23)
    vector: ``obstacle_label`` (above; the obstacle position, 3 values, by default) then the 23 state values above: (N,
    26) for the dissertation's task, (N, 50) for the clutter variant. The label is also ``info["obstacle_label"]``, the
    auxiliary head's training label (``info["obstacle_pos"]`` by default); the visual observation never contains it.

    ## Rewards

    ``reward_mode="dense"`` (the task's default, also for ``reward_mode=None``; ``"normalized_dense"`` divides it by
    ``success_reward``; ``"sparse"`` and ``"none"`` are ManiSkill's). The reward is the sum of four terms, each in
    ``info`` at every step:

        reward = reward_target + reward_obstacle + reward_decoupling + reward_outcome
        reward_target     = -c_target * huber(d_target, huber_delta)
        reward_obstacle   = -c_obstacle * (d_ref / (d_obstacle + d_ref)) ** obstacle_power
        reward_decoupling = -c_decoupling * d_decoupling   (0 where d_decoupling < decoupling_deadband)
        reward_outcome    = success_reward on success (the three terms above are then 0),
                            collision_reward on a collision (added to them), else 0
        huber(d, delta)   = d ** 2 / 2 if |d| <= delta, else delta * (|d| - delta / 2)

    with d_target the tool point's distance to the target, d_obstacle = d_obstacle_surface + obstacle_radius
    (d_obstacle_surface: the tool point's distance to the nearest obstacle surface, 0 inside) and d_decoupling the
    agent's distance to the tool point (m). For spheres of radius ``obstacle_radius``, the dissertation's one sphere
    included, d_obstacle is the distance to the nearest sphere centre, the dissertation's term unchanged (computed as
    that distance there); for every other obstacle the term reads the distance to its surface, offset so that it has the
    value of the dissertation's sphere at the same clearance. Weights by default: c_target 10, c_obstacle 1,
    c_decoupling 1, huber_delta 0.5, d_ref 0.2, obstacle_power 8, decoupling_deadband 0.02, success_reward +20,
    collision_reward -15.

    ## Starting State and Randomizations

    The arm starts at the fixed configuration ``ms_visavoid.robot.constants.START_QPOS`` (about 0.038, -1.780, 0, 2.282,
    -0.043, 1.069, 0 rad; zero velocity), which puts the tool point at (-0.029, -0.015, 0.473) m with the tool axis
    along +x and joint 3 at 0 (the dissertation's start pose, solved for this URDF by ``scripts/solve_start_pose.py``);
    the agent starts at the tool pose. The elbow (joint 4) is then at 2.28 of its 2.57 rad limit, so moving the tool
    straight forward at the start height decouples after about 8 cm. At every reset, uniformly:

    - the target, in spherical coordinates around the start tool point with polar axis +x: r in
      [0.45, 0.625] m, inclination in [0, 100] deg, azimuth in [0, 180] deg from -y over the top to +y,
      so never below the start height;
    - each obstacle's shape, one of ``obstacle_shapes`` (drawn only where there are several);
    - each obstacle's pivot on the start-target segment, from 0.30 m after the start to 0.15 m before
      the target; its centre offset from the pivot by a radius in [0, 0.30] m (uniform in radius, not
      area) at an angle in [0, 360) deg in the plane perpendicular to the segment. Every obstacle is
      placed so, independently (they may overlap one another). An obstacle that would touch the arm or
      the agent at the start, or hold the target, is resampled (the dissertation's sphere can never hold
      the target: its centre is at least 0.15 m from it).

    ``get_state_dict`` / ``set_state_dict`` (and the flat ``get_state`` / ``set_state``) carry all of it and what a step
    reads besides the simulation, as copies (``ms_visavoid.task.sim_state``): a restored state steps on as the original.
    ``env.reset(options=dict(target_pos=..., obstacle_pos=..., obstacle_shapes=...))`` fixes any of them instead:
    ``obstacle_pos`` one (3,) centre for every obstacle or (K, 3), ``obstacle_shapes`` one name or K names of
    ``obstacle_shapes`` (with the sizes built for that shape).

    ## Reality Gap

    For a real arm, all 0 by default (``ms_visavoid.task.reality_gap``: the details, and the real setup behind
    ``Gen3ReachAvoidRandomized-v1``'s ranges): camera poses and fields of view drawn per episode and sub-scene;
    segmentation errors and proprioceptive noise on the policy's observation only (``VisAvoidObservation``; never
    ``info``, the reward or ``obstacle_label``); action latency in ``step``. Seeded draws, carried by the state.

    ## Episode End

    | outcome | condition | ``info`` |
    |---|---|---|
    | success (terminated) | tool point within ``success_distance`` of the target, nothing colliding | ``success`` |
    | failure (terminated) | any collision below | ``fail`` and the one(s) below |
    | truncation | 250 steps (``max_episode_steps``) | - |

    - ``collision_obstacle``: an arm link or the agent touches an obstacle;
    - ``collision_workspace``: a link other than the base touches the floor or a wall;
    - ``collision_self``: two links three or more apart in the chain touch (closer pairs share a joint
      housing and overlap by construction; *project choice*).

    Collisions are decided analytically on the arm's capsule envelope, the capsules of ``gen3.urdf`` (*project choice*;
    the original checked Unity colliders): exact, batched, the same on CPU and GPU. The obstacles have no physics shape.
    Every obstacle is a rounded axis-aligned box (a box core, possibly a point or a vertical segment, swept by a ball),
    so one exact segment-to-box distance (``ms_visavoid.geometry.segment_box_distance``) serves every shape; spheres
    keep the point-to-segment distance. Every ``info`` key is described in ``ms_visavoid.task.checks.INFO_SCHEMA``.

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | ``robot_uids`` | ``"kinova_gen3"`` | the robot (the only one supported) |
    | ``num_obstacles`` | ``1`` | obstacles per scene; 0 gives the easy variant without obstacle |
    | ``obstacle_radius`` | ``0.075`` | sphere radius (m; the dissertation's 15 cm sphere); all sizes without a range |
    | ``obstacle_shapes`` | ``("sphere",)`` | each obstacle's shape is drawn from these: "sphere", "box", "capsule" |
    | ``obstacle_size_range`` | ``None`` | (lo, hi): sizes uniform in it, per reconfiguration (m); None: obstacle_radius |
    | ``obstacle_size_per_episode`` | ``False`` | draw the sizes at every reset instead, without a rebuild (one scene) |
    | ``camera_views`` | ``("top",)`` | the cameras, in image channel order: ``"top"`` (the dissertation's), ``"side"`` |
    | ``camera_depth`` | ``False`` | the visual observation also holds each camera's depth image (``depth``, cm) |
    | ``instance_segmentation`` | ``False`` | each obstacle its own grey level in the image (``spec.obstacle_levels``) |
    | ``success_distance`` | ``0.10`` | tool point to target distance that counts as success (m) |
    | ``max_decoupling`` | ``0.3`` | largest agent to tool point distance (m; *project choice*) |
    | ``decoupling_deadband`` | ``0.02`` | d_decoupling counts as 0 below it (m) |
    | ``c_target`` | ``10.0`` | weight of the target term |
    | ``c_obstacle`` | ``1.0`` | weight of the obstacle term |
    | ``c_decoupling`` | ``1.0`` | weight of the decoupling term |
    | ``huber_delta`` | ``0.5`` | Huber threshold of the target term (m) |
    | ``d_ref`` | ``0.2`` | reference distance of the obstacle term (m) |
    | ``obstacle_power`` | ``8.0`` | exponent of the obstacle term |
    | ``success_reward`` | ``20.0`` | reward of a success step |
    | ``collision_reward`` | ``-15.0`` | added to the reward of a collision step |
    | ``camera_size`` | ``64`` | policy camera width and height (px) |
    | ``camera_offset_cm`` | ``(0.0, 0.0)`` | each camera moves by a length in [lo, hi] cm, random direction, per episode |
    | ``camera_tilt_deg`` | ``(0.0, 0.0)`` | each camera's optical axis tilts by [lo, hi] degrees, per episode |
    | ``camera_fov_deg`` | ``(0.0, 0.0)`` | each camera's field of view changes by [lo, hi] degrees, per episode |
    | ``segmentation_boundary_px`` | ``(0, 0)`` | k in lo .. hi per episode: obstacle, arm dilated (k > 0) / eroded k px |
    | ``segmentation_speckle`` | ``0.0`` | probability a pixel of the policy's image takes a random class, per step |
    | ``segmentation_drop`` | ``0.0`` | probability a camera's image repeats the last one, per step |
    | ``segmentation_patch`` | ``0.0`` | probability of a 4-12 px square of one random class, per step and camera |
    | ``joint_noise_deg`` | ``0.0`` | std of the Gaussian noise on the joint values of the 23, per step (degrees) |
    | ``tool_noise_mm`` | ``0.0`` | std of the Gaussian noise on the tool point of the 23, per step (mm) |
    | ``depth_noise_cm`` | ``0.0`` | std of each depth pixel's Gaussian error at 1 m, growing with depth squared (cm) |
    | ``depth_hole`` | ``0.0`` | probability a depth pixel has no reading (0), per step |
    | ``action_latency`` | ``(0, 0)`` | k in lo .. hi per episode: each step applies the action of k steps before |
    | ``gap_probability`` | ``1.0`` | probability an episode has the arguments above; else it is the nominal task's |

    Plus ManiSkill's own (``num_envs``, ``obs_mode``, ``control_mode``, ``sim_backend``, ``render_mode``, ...);
    ``render_backend`` defaults to ``"gpu"`` with CUDA, else ``"cpu"``, or ``"none"`` where no renderer works (then only
    state modes are available). An unknown argument raises ``TypeError`` listing both sets. Every task argument is a
    field of ``ms_visavoid.spec.TaskConfig`` (its default and its check); ``tests/test_task_docstring.py`` checks this
    table against it.

    ## Version History

    - v1: the dissertation's task on ManiSkill3 (``ms_visavoid`` 0.1.0); obstacle shapes, sizes and cameras
      added as arguments with defaults that leave it unchanged, and the Clutter and TwoCam variants; the reality gap's
      arguments (off by default) and the Randomized variant; ``camera_depth`` with its error (off by default) and the Depth,
      ClutterDepth and RandomizedDepth variants; ``instance_segmentation`` (off by default) and the ClutterInstanceDepth
      variant.
    """

    SUPPORTED_ROBOTS = list(SUPPORTED_ROBOTS)
    SUPPORTED_OBS_MODES = ("state", "state_dict", "none", "sensor_data", "any_textures", "pointcloud")  # ManiSkill's
    SUPPORTED_REWARD_MODES = ("dense", "normalized_dense", "sparse", "none")  # reward_mode=None: the first
    agent: KinovaGen3
    config: TaskConfig
    """The task's arguments (``ms_visavoid.spec.TaskConfig``); each is also an attribute of the env."""
    numpy_on_cpu = True
    """On the CPU backend (one scene per process) the step's small arithmetic (the agent, collisions, reward terms) runs
    in numpy, several times faster than torch on arrays this small, from the same code as the batched torch path
    (``ms_visavoid.arrays``). False runs the torch path on CPU, as the GPU does (the tests compare the two)."""
    sensor_params_in_obs = True
    """Whether camera observations carry ``sensor_param`` (the camera's matrices, ManiSkill's default).
    ``VisAvoidObservation`` reads none of them and sets it False: the camera is fixed, and ManiSkill would compute
    its matrices again at every step."""

    def __init__(self, *args, **kwargs):
        self.config, kwargs = split_arguments(args, kwargs)
        for field in dataclasses.fields(TaskConfig):
            setattr(self, field.name, getattr(self.config, field.name))
        super().__init__(robot_uids=self.config.robot_uids, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=20)

    @property
    def _default_sensor_configs(self):
        return observations.sensor_configs(self.camera_views, self.camera_size, self.obs_mode_struct, self.camera_mounts)

    @property
    def _default_human_render_camera_configs(self):
        return observations.human_render_camera()

    @property
    def camera_names(self) -> list[str]:
        """The ManiSkill sensor names of ``camera_views``, in image channel order."""
        return self.config.camera_names

    @property
    def label_layout(self) -> LabelLayout:
        """The layout of ``obstacle_label`` (what the privileged policies parse it with)."""
        return self.config.label_layout

    @property
    def obstacle_label_dim(self) -> int:
        """Width of ``obstacle_label``: K * F (3 zeros without obstacles)."""
        return self.config.label_layout.dim

    @property
    def numpy_path(self) -> bool:
        """Whether this step's arithmetic runs in numpy (``numpy_on_cpu`` on a CPU backend)."""
        return self.numpy_on_cpu and not self.gpu_sim_enabled

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())
        for controller in self.agent.controllers.values():
            if hasattr(controller.config, "max_decoupling"):
                controller.config.max_decoupling = self.max_decoupling
                controller.numpy_path = self.numpy_path

    def _load_scene(self, options: dict):
        self.workspace = scene.build_workspace(self.scene)
        self.camera_mounts = reality_gap.build_camera_mounts(self)
        # Obstacles carry no physics shape: contact is decided analytically on the same capsules
        # (project choice: the episode ends at the first touch, so no contact response is needed).
        # per episode, _initialize_episode draws the sizes: the build draws none, so a reconfiguration changes no draw
        rng = self._batched_episode_rng if self.obstacle_size_range is not None and not self.config.sizes_per_episode \
            else None
        half = scene.draw_sizes(self.config, self.num_envs, rng)
        self._built_half_extents = torch.as_tensor(half, dtype=torch.float32, device=self.device)
        self.obstacle_actors = scene.build_obstacles(self, half)
        self.obstacles = [actor for slot in self.obstacle_actors for actor in slot.values()]
        self.target = scene.build(self.scene, "target", scene.COLORS["target"], "kinematic", sapien.Pose([0, 0, 3]),
                                  radius=0.02, collision=False)
        self._hidden_objects.append(self.target)
        self.arm = ArmCapsules(self.agent.robot, URDF_PATH, ARM_LINKS)
        pairs = np.array(SELF_COLLISION_PAIRS).T
        self._self_pairs = pairs if self.numpy_path else torch.as_tensor(pairs, device=self.device)

    # ------------------------------------------------------------------ episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        reality_gap.draw_episode(self, env_idx)
        with torch.device(self.device):
            n, k = len(env_idx), self.num_obstacles
            qpos = torch.as_tensor(START_QPOS, dtype=torch.float32).repeat(n, 1)
            self.agent.robot.set_qpos(qpos)
            self.agent.robot.set_qvel(torch.zeros_like(qpos))
            start = torch.tensor(START_TCP).expand(n, 3)
            target = scene.sample_target(start)
            if "target_pos" in options:  # a fixed scene, for tests and demos
                target = torch.as_tensor(options["target_pos"], dtype=torch.float32).reshape(-1, 3).expand(n, 3)
            self.target.set_pose(Pose.create_from_pq(target))
            self._target_pos = getattr(self, "_target_pos", torch.zeros(self.num_envs, 3))
            self._target_pos[env_idx] = target
            if not k:
                self._obstacle_pos = torch.zeros(self.num_envs, 0, 3)
                self._obstacle_shape = torch.zeros(self.num_envs, 0, dtype=torch.int64)
                self._obstacle_half_extents = torch.zeros(self.num_envs, 0, 3)
                return
            if self.config.sizes_per_episode:
                scene.resize_obstacles(self, env_idx, scene.draw_sizes(self.config, n,
                                                                       self._batched_episode_rng[env_idx.cpu().numpy()]))
            local = scene.sample_shapes(self.config, n, options)
            shape = torch.tensor([OBSTACLE_SHAPES.index(name) for name in self.obstacle_shapes])[local]
            built = self._built_half_extents[env_idx]  # (n, K, S, 3)
            half = torch.gather(built, 2, local[:, :, None, None].expand(n, k, 1, 3))[:, :, 0]
            centres = scene.sample_obstacles(start, target, scene.start_segments(n, self.device), self.arm.radii,
                                             shape, half)
            if "obstacle_pos" in options:
                centres = torch.as_tensor(options["obstacle_pos"], dtype=torch.float32).reshape(-1, 3).expand(n, k, 3)
            for name, value in (("_obstacle_pos", centres), ("_obstacle_shape", shape), ("_obstacle_half_extents", half)):
                if getattr(self, name, None) is None or getattr(self, name).shape[1] != k:
                    setattr(self, name, torch.zeros(self.num_envs, *value.shape[1:], dtype=value.dtype))
                getattr(self, name)[env_idx] = value
            for j, slot in enumerate(self.obstacle_actors):
                for s, actor in enumerate(slot.values()):
                    here = centres[:, j]
                    if len(slot) > 1:  # the actors of the shapes not drawn wait below the floor
                        here = torch.where((local[:, j] == s)[:, None], here, torch.tensor([0.0, 0.0, scene.PARKED_Z]))
                    actor.set_pose(Pose.create_from_pq(here))

    # ------------------------------------------------------------------ task state
    @property
    def agent_pose(self) -> Pose:
        """The agent: the controller's target pose (base frame, which is the sub-scene frame)."""
        controller = self.agent.controller
        return controller._target_pose if getattr(controller, "_target_pose", None) is not None else self.agent.tcp_pose

    def task_state(self) -> dict:
        """What a step's evaluation reads (``sim_state.evaluation_state``)."""
        return sim_state.evaluation_state(self)

    def evaluate(self) -> dict[str, Any]:
        info = step_info(self.config, self.task_state(), self._self_pairs)
        return to_torch(info, self.device) if self.numpy_path else info

    def _get_obs_with_sensor_data(self, info: dict, apply_texture_transforms: bool = True) -> dict:
        """ManiSkill's, with ``sensor_param`` only where ``sensor_params_in_obs``."""
        obs = dict(agent=self._get_obs_agent(), extra=self._get_obs_extra(info))
        if self.sensor_params_in_obs or self._obs_mode == "pointcloud":  # the point cloud is placed with them
            obs["sensor_param"] = self.get_sensor_params()
        obs["sensor_data"] = self._get_obs_sensor_data(apply_texture_transforms)
        return obs

    def _get_obs_agent(self):
        return observations.obs_agent(self.agent)

    def _get_obs_extra(self, info: dict):
        return observations.obs_extra(self, info)

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return info["reward_target"] + info["reward_obstacle"] + info["reward_decoupling"] + info["reward_outcome"]

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / self.success_reward

    def reset(self, seed=None, options=None):
        if seed is not None:  # gymnasium's np_random too (ManiSkill seeds its own generators only)
            self._np_random, self._np_random_seed = seeding.np_random(int(np.ravel(seed)[0]))
        obs, info = super().reset(seed=seed, options=options)
        if options and "reset_to_env_states" in options:
            obs, info = sim_state.after_reset_to_states(self, options, obs, info)
        return obs, info

    def get_state_dict(self) -> dict:
        """The complete state, copies: ManiSkill's simulation state, ``controller`` and ``task`` (``task.sim_state``)."""
        return sim_state.get_state_dict(self)

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        sim_state.check(self, state, env_idx)
        super().set_state_dict(state, env_idx)
        sim_state.restore(self, state, env_idx)

    def set_state(self, state, env_idx: torch.Tensor = None):
        self.set_state_dict(sim_state.unflatten(self._init_raw_state, state), env_idx)

    def step(self, action):
        if action is not None and not isinstance(action, dict):
            values = torch.as_tensor(np.asarray(action) if not isinstance(action, torch.Tensor) else action)
            if not torch.isfinite(values).all():
                bad = (~torch.isfinite(values.reshape(-1, values.shape[-1]))).any(-1).nonzero().flatten().tolist()
                raise ValueError(
                    f"{TASK_ID}: the action has NaN or infinite values (rows {bad}); nothing was applied. "
                    "Check the policy's output (e.g. torch.nan_to_num or an assertion upstream)."
                )
        return super().step(reality_gap.delay_action(self, action))


for _env_id, _defaults in VARIANTS.items():
    if _env_id != TASK_ID:
        register_env(_env_id, max_episode_steps=MAX_EPISODE_STEPS, **_defaults)(Gen3ReachAvoidEnv)
