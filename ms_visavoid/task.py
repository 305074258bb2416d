"""Gen3ReachAvoid-v1: reach a random target with a Kinova Gen3 while avoiding a random sphere; and its variants.

A ManiSkill3 rebuild of the task of Sanches & Romero (2021), "End-to-End Visual Obstacle Avoidance
for a Robotic Manipulator using Deep Reinforcement Learning"; numbers are the dissertation's unless
marked *project choice*. The specification (action and observation spaces, rewards, starting state,
episode end, arguments) is the docstring of ``Gen3ReachAvoidEnv``: ``help(ms_visavoid.Gen3ReachAvoidEnv)``.

Registered ids (``VARIANTS``): ``Gen3ReachAvoid-v1`` (the dissertation's task, unchanged), ``Gen3ReachAvoidClutter-v1``
(three obstacles of mixed shapes and sizes) and ``Gen3ReachAvoidTwoCam-v1`` (the dissertation's task seen by a top and a
side camera); the variants are the same class with other defaults, ManiSkill's ``register_env`` keyword arguments.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from typing import Any, NamedTuple

import numpy as np
import pytorch_kinematics as pk
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.render.shaders import PREBUILT_SHADER_CONFIGS, ShaderConfig
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor, Pose
from mani_skill.utils.structs.types import SimConfig

from ms_visavoid.arrays import like, namespace, norm, to_torch
from ms_visavoid.collision import (
    OBSTACLE_SHAPES,
    ArmCapsules,
    obstacle_core,
    point_box_distance,
    point_obstacle_distance,
    point_segment_distance,
    segment_box_distance,
    segment_segment_distance,
)
from ms_visavoid.render_check import CAMERA_OBS_MODES, renderer_available, require_renderer
from ms_visavoid.robot import ARM_LINKS, KINEMATICS_URDF_PATH, START_QPOS, URDF_PATH, KinovaGen3
from ms_visavoid.wrappers import STATE_DIM

TASK_ID = "Gen3ReachAvoid-v1"
CLUTTER_TASK_ID = "Gen3ReachAvoidClutter-v1"
TWO_CAMERA_TASK_ID = "Gen3ReachAvoidTwoCam-v1"
CLUTTER_TWO_CAMERA_TASK_ID = "Gen3ReachAvoidClutterTwoCam-v1"
CAMERAS = {"top": "policy_camera", "side": "side_camera"}
"""``camera_views`` entry -> ManiSkill sensor name (``obs["sensor_data"][name]``)."""
PARKED_Z = -10.0
"""Height (m) where an obstacle actor of a shape not drawn this episode waits: below the floor, beyond every camera."""
START_TCP = (-0.029, -0.015, 0.473)
"""The tool point at the start configuration, in the base frame (m)."""

# Capsule pairs checked for self-collision: links at least three apart in the chain. Closer pairs
# share a joint housing and overlap by construction (project choice).
SELF_COLLISION_PAIRS = [(i, j) for i in range(len(ARM_LINKS)) for j in range(i + 3, len(ARM_LINKS))]


INFO_SCHEMA = {
    "success": "bool (N,): the tool point is within success_distance of the target and nothing collides",
    "fail": "bool (N,): a collision of any kind (ends the episode)",
    "collision_obstacle": "bool (N,): an arm link or the agent touches an obstacle",
    "collision_workspace": "bool (N,): a link touches the floor or a wall",
    "collision_self": "bool (N,): two links at least three apart in the chain touch",
    "target_pos": "float (N, 3): the target (m, sub-scene frame)",
    "obstacle_pos": "float (N, 3) with one obstacle (zeros without), (N, K, 3) with K > 1: every obstacle's centre (m)",
    "obstacle_shape": "int64 (N, K): each obstacle's shape, an index of collision.OBSTACLE_SHAPES (0 sphere, 1 box, "
                      "2 capsule)",
    "obstacle_half_extents": "float (N, K, 3): each obstacle's size, the half sizes of its axis-aligned bounding box (m)",
    "obstacle_label": "float (N, K * F): the auxiliary head's label (Gen3ReachAvoidEnv.obstacle_label); obstacle_pos "
                      "by default",
    "tcp_pos": "float (N, 3): the tool point (m)",
    "agent_pos": "float (N, 3): the agent, the controller's target pose (m)",
    "d_target": "float (N,): tool point to target (m)",
    "d_obstacle": "float (N,): the obstacle term's distance, d_obstacle_surface + obstacle_radius: for spheres of "
                  "radius obstacle_radius (the default) the distance to the nearest centre (m)",
    "d_obstacle_surface": "float (N,): tool point to the nearest obstacle surface, 0 inside one, inf without (m)",
    "d_decoupling": "float (N,): agent to tool point (m)",
    "ik_success": "bool (N,): the IK followed the agent this step (False: the arm held its last valid configuration)",
    "arm_segments": "float (N, 8, 2, 3): each link's capsule axis, both ends (m)",
    "reward_target": "float (N,): -c_target * Huber(d_target), 0 on success",
    "reward_obstacle": "float (N,): -c_obstacle * (d_ref / (d_obstacle + d_ref))^obstacle_power, 0 on success",
    "reward_decoupling": "float (N,): -c_decoupling * d_decoupling (0 below decoupling_deadband), 0 on success",
    "reward_outcome": "float (N,): +success_reward on success, collision_reward on a collision, else 0",
}
"""The task's step info (``evaluate``), declared once: the batch (``ms_visavoid.vector``), evaluation and Rerun review
read these keys. The four ``reward_*`` terms sum to the reward. K is ``num_obstacles``."""
INFO_KEYS = tuple(INFO_SCHEMA)


def huber(x, delta: float):
    """Huber loss: x^2/2 for |x| <= delta, else delta * (|x| - delta/2); numpy or torch."""
    ax = abs(x)
    return namespace(x).where(ax <= delta, 0.5 * x * x, delta * (ax - 0.5 * delta))


class Obstacles(NamedTuple):
    """Obstacles as arrays (numpy or torch), batched (..., K): centres (..., K, 3), shape ids (..., K) of
    ``OBSTACLE_SHAPES`` and half extents (..., K, 3)."""

    centre: Any
    shape: Any
    half: Any

    def take(self, index) -> Obstacles:
        """The rows ``index`` of every field."""
        return Obstacles(self.centre[index], self.shape[index], self.half[index])


@dataclasses.dataclass(frozen=True)
class LabelLayout:
    """How ``obstacle_label`` (the scalar observation's first values) is laid out for a task's arguments, known without
    building the task: ``num_obstacles`` obstacles of ``shapes``, F values each (``feature_names``: centre, then half
    extents where ``sized``, then a one-hot of the shape where there are several shapes); ``radius`` is every size
    where the label has none (the task's ``obstacle_radius``). ``LabelLayout.of(env_id)`` is a registered task's;
    ``LabelLayout.for_width(D + 23)`` the registered one a scalar observation's width names."""

    num_obstacles: int = 1
    shapes: tuple[str, ...] = ("sphere",)
    sized: bool = False
    radius: float = 0.075

    @classmethod
    def of(cls, env_id: str = TASK_ID) -> LabelLayout:
        """The layout of the registered task ``env_id`` (its ``VARIANTS`` entry over the task's defaults)."""
        if env_id not in VARIANTS:
            raise ValueError(f"{env_id!r} is not a task of this package: use one of {', '.join(VARIANTS)}")
        defaults = {p.name: p.default for p in inspect.signature(Gen3ReachAvoidEnv.__init__).parameters.values()}
        args = {**defaults, **VARIANTS[env_id]}
        shapes = (args["obstacle_shapes"],) if isinstance(args["obstacle_shapes"], str) else tuple(args["obstacle_shapes"])
        return cls(int(args["num_obstacles"]), shapes, args["obstacle_size_range"] is not None or len(shapes) > 1,
                   float(args["obstacle_radius"]))

    @classmethod
    def for_width(cls, width: int) -> LabelLayout:
        """The layout of the registered tasks whose scalar observation has ``width`` values (D + 23); a ValueError
        saying the widths there are where none or several different layouts have it."""
        layouts: dict[LabelLayout, list[str]] = {}
        for env_id in VARIANTS:
            layouts.setdefault(cls.of(env_id), []).append(env_id)
        fits = [layout for layout in layouts if layout.scalar_width == width]
        if len(fits) != 1:
            known = "; ".join(f"{lay.scalar_width} values: {', '.join(ids)}" for lay, ids in layouts.items())
            raise ValueError(f"a scalar observation of {width} values fits {'no' if not fits else 'more than one'} "
                             f"registered task ({known}); name the task (env_id=...) or pass its LabelLayout")
        return fits[0]

    @classmethod
    def resolve(cls, width: int, layout: LabelLayout | None = None, who: str = "a privileged policy") -> LabelLayout:
        """The layout of a scalar observation ``width`` values wide: ``layout`` (checked against the width), or
        ``for_width``'s; a ValueError saying what was expected otherwise."""
        if layout is None:
            try:
                return cls.for_width(width)
            except ValueError as e:
                raise ValueError(f"{who} reads the scalar observation (obstacle label + 23 values): {e}") from None
        if layout.scalar_width != width:
            raise ValueError(f"{who} was made for scalar observations of {layout.scalar_width} values "
                             f"({layout}), got {width} values: make it for this task (env_id=... or layout=...)")
        return layout

    @property
    def feature_names(self) -> list[str]:
        """The F values of one obstacle."""
        names = ["x", "y", "z"]
        if self.sized:
            names += ["half_x", "half_y", "half_z"]
        if len(self.shapes) > 1:
            names += [f"is_{shape}" for shape in self.shapes]
        return names

    @property
    def dim(self) -> int:
        """Width of the label: K * F (3 zeros without obstacles)."""
        return self.num_obstacles * len(self.feature_names) if self.num_obstacles else 3

    @property
    def scalar_width(self) -> int:
        """Width of the scalar observation: the label and the 23 values."""
        return self.dim + STATE_DIM["visual"]

    def parse(self, label) -> Obstacles:
        """The ``Obstacles`` (N, K) a batch of labels (N, D) describes (numpy; sizes from ``radius`` where the label has
        none: (r, r, r), a capsule's (r, r, 2 r), as the task builds them)."""
        label = np.asarray(label, dtype=np.float64)
        n, k = len(label), self.num_obstacles
        features = label.reshape(n, k, -1)
        if len(self.shapes) > 1:
            local = features[..., -len(self.shapes):].argmax(-1)
        else:
            local = np.zeros((n, k), dtype=np.int64)
        shape = np.array([OBSTACLE_SHAPES.index(s) for s in self.shapes])[local]
        if self.sized:
            half = features[..., 3:6].copy()
        else:
            half = np.full((n, k, 3), self.radius)
            if self.shapes == ("capsule",):
                half[..., 2] *= 2
        return Obstacles(features[..., 0:3].copy(), shape, half)


@register_env(TASK_ID, max_episode_steps=250)
class Gen3ReachAvoidEnv(BaseEnv):
    """
    Reach a random target with a Kinova Gen3 while avoiding a random sphere seen by a fixed camera.

    ## Description

    A 7-DOF Kinova Gen3 (no gripper) at the centre of the floor of a 2 m cube (floor and four walls)
    moves its tool point to a target while avoiding a sphere. The policy moves the *agent*, a virtual
    tool pose (the target pose of the ``pd_ee_target_delta_pose`` controller) that the arm follows
    through inverse kinematics. Where the IK has no solution within the joint limits, the arm holds
    its last valid configuration and the agent moves on alone: it is *decoupled*, and the arm tries
    again at every step. A fixed top-down 64x64 camera sees the floor, the walls, the obstacle and the
    arm, never the target or the agent. Control runs at 20 Hz over 100 Hz physics (5 sub-steps).

    The arguments (below) extend the dissertation's scene, whose limits it names itself (one sphere of one
    size, one fixed camera): ``num_obstacles`` obstacles, each a sphere, an axis-aligned box or a vertical
    capsule (``obstacle_shapes``) of sizes drawn from ``obstacle_size_range``, seen by one or two fixed
    cameras (``camera_views``). The defaults are the dissertation's task, unchanged. Registered variants:

    | id | differs from ``Gen3ReachAvoid-v1`` in (``VARIANTS``) |
    |---|---|
    | ``Gen3ReachAvoidClutter-v1`` | ``num_obstacles=3``, ``obstacle_shapes=("sphere", "box", "capsule")``, |
    | | ``obstacle_size_range=(0.05, 0.1)`` |
    | ``Gen3ReachAvoidTwoCam-v1`` | ``camera_views=("top", "side")`` |
    | ``Gen3ReachAvoidClutterTwoCam-v1`` | the clutter variant's arguments and ``camera_views=("top", "side")`` |

    *Shapes, sizes and how they are drawn.* Every obstacle is axis-aligned: a box does not turn, a
    capsule stands upright (its axis along z). Its size is ``half_extents``, the half sizes of its
    axis-aligned bounding box: (r, r, r) for a sphere of radius r, the box's own, (r, r, r + l) for a
    capsule of radius r and axis half-length l. SAPIEN fixes a primitive's size when it is built, so each
    obstacle *slot* holds one kinematic actor per shape of ``obstacle_shapes``, built per sub-scene with
    its own size (ManiSkill's ``set_scene_idxs`` / ``Actor.merge``); at every reset each slot draws its
    shape and the unused actors wait at z = -10 m, below the floor and out of every camera. Sizes are
    therefore drawn at each *reconfiguration* (ManiSkill's convention for object variety), per
    sub-scene, from ManiSkill's per-sub-scene episode RNG, so a seed gives the same sizes on CPU and GPU:
    with ``obstacle_size_range=(lo, hi)`` a sphere's radius, each half extent of a box, and a capsule's
    radius and axis half-length are uniform in [lo, hi]; without one (the default) each of them is
    ``obstacle_radius``. ``reconfiguration_freq=1`` redraws the sizes at every reset on the CPU backend, from
    the reset's seed (each such reset rebuilds the scene).
    ``ms_visavoid.vector`` reconfigures at every full reset of a task with a size range, so row i's sizes
    follow from its first seed on either backend; ManiSkill cannot reconfigure on a partial reset, so GPU
    batches keep their sizes between full resets. The sizes in use are ``info["obstacle_half_extents"]``
    and the collision check reads them, per sub-scene.

    This is the task of Sanches & Romero (2021), "End-to-End Visual Obstacle Avoidance for a Robotic
    Manipulator using Deep Reinforcement Learning" (ICMC-USP), rebuilt on ManiSkill3; numbers are the
    dissertation's unless marked *project choice*.

    ## Action Space

    ``Box(-1, 1, (6,), float32)`` per environment, (N, 6) batched; values are clipped to [-1, 1]. A NaN
    or infinite value raises ``ValueError`` before anything is applied.

    | index | action (``pd_ee_target_delta_pose``, the default) | range | scaled to |
    |---|---|---|---|
    | 0 | agent translation along x (base frame) | [-1, 1] | 0.01 m per step |
    | 1 | agent translation along y (base frame) | [-1, 1] | 0.01 m per step |
    | 2 | agent translation along z (base frame) | [-1, 1] | 0.01 m per step |
    | 3 | agent rotation about x (XYZ Euler, base frame) | [-1, 1] | 2 degrees per step |
    | 4 | agent rotation about y (XYZ Euler, base frame) | [-1, 1] | 2 degrees per step |
    | 5 | agent rotation about z (XYZ Euler, base frame) | [-1, 1] | 2 degrees per step |

    ManiSkill's order, translation first; the dissertation lists (yaw, pitch, roll, dx, dy, dz). The
    agent is clamped to the box [-1, 1] x [-1, 1] x [0, 2] m and to ``max_decoupling`` of the tool point
    (a cap is a *project choice*; the original has none). Also available: ``pd_ee_delta_pose`` (deltas
    from the current tool pose, no agent memory) and ``pd_joint_delta_pos``.

    ## Observation Space

    ManiSkill's own observation, ``obs_mode="state_dict"`` (``"state"`` is the same flattened in this
    order: (N, 38 + 3K) for K obstacles, (N, 41) by default, plus K * F where ``obstacle_label`` is
    there). Poses are position (3) then quaternion wxyz (4), in the sub-scene frame, whose origin is the
    robot base:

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
    (``START_TCP``) first: its centre (3); its half extents (3) where sizes can differ (a size range
    or more than one shape); a one-hot of its shape over ``obstacle_shapes`` (one value per entry, in
    that order) where there is more than one shape. So F = 3 and the label is the obstacle's centre for
    the dissertation's task (and for any one-shape, one-size task); F = 9 for the clutter variant. The
    order is a function of the scene alone (not of the slots, whose order is arbitrary), so that a
    network that sees the scene can tell which obstacle each part of the label describes.

    Camera modes (``segmentation``, ``rgb``, ``rgb+segmentation``, ...) leave out ``obstacle_pos`` and
    ``obstacle_label`` and add ``sensor_data/<camera>`` per camera (``segmentation``: int16
    (N, 64, 64, 1); ``rgb``: uint8 (N, 64, 64, 3)) and ``sensor_param/<camera>`` (left out once
    ``VisAvoidObservation`` wraps the task, which reads none of it). ``camera_views`` names them
    (``CAMERAS``): ``"top"`` is ``policy_camera``, 2 m above the base looking straight down, 60 degree
    field of view, near 0.01 m, far 2.5 m, image up +x (the dissertation's); ``"side"`` is
    ``side_camera``, at (0.25, -0.98, 0.55) m just inside the -y wall looking along +y at
    (0.25, 0, 0.55) m, 90 degree field of view, near 0.01 m, far 2.5 m, image up +z, image right +x:
    it sees height, which the top view does not.

    ``ms_visavoid.wrappers.VisAvoidObservation(env, model="visual")`` (needs ``obs_mode="segmentation"``)
    gives the dissertation's visual state, a dict (the image has one channel per entry of ``camera_views``, in
    that order: V = 1 by default):

    | key / index | meaning | unit |
    |---|---|---|
    | ``image`` | uint8 (N, V, 64, 64): floor/walls 0, obstacles 85, arm 255 (target and agent never drawn) | - |
    | ``state[0:3]`` | target position | m |
    | ``state[3:6]`` | agent position | m |
    | ``state[6:10]`` | agent orientation, quaternion wxyz with w >= 0 | - |
    | ``state[10:16]`` | joints 1, 2, 4, 5, 6, 7 divided by pi (joint 3 is the IK's free parameter) | - |
    | ``state[16:19]`` | tool point position | m |
    | ``state[19:23]`` | tool orientation, quaternion wxyz with w >= 0 | - |

    ``VisAvoidObservation(env, model="scalar")`` (needs ``obs_mode="state_dict"``) gives a float32
    (N, K * F + 23) vector: ``obstacle_label`` (above; the obstacle position, 3 values, by default) then
    the 23 state values above: (N, 26) for the dissertation's task, (N, 50) for the clutter variant. The
    label is also ``info["obstacle_label"]``, the auxiliary head's training label (``info["obstacle_pos"]``
    by default); the visual observation never contains it.

    ## Rewards

    ``reward_mode="dense"`` (the task's default; ManiSkill's is ``"normalized_dense"``, which divides by
    ``success_reward``). The reward is the sum of four terms, each in ``info`` at every step:

        reward = reward_target + reward_obstacle + reward_decoupling + reward_outcome
        reward_target     = -c_target * huber(d_target, huber_delta)
        reward_obstacle   = -c_obstacle * (d_ref / (d_obstacle + d_ref)) ** obstacle_power
        reward_decoupling = -c_decoupling * d_decoupling   (0 where d_decoupling < decoupling_deadband)
        reward_outcome    = success_reward on success (the three terms above are then 0),
                            collision_reward on a collision (added to them), else 0
        huber(d, delta)   = d ** 2 / 2 if |d| <= delta, else delta * (|d| - delta / 2)

    with d_target the tool point's distance to the target, d_obstacle = d_obstacle_surface + obstacle_radius
    (d_obstacle_surface: the tool point's distance to the nearest obstacle surface, 0 inside) and
    d_decoupling the agent's distance to the tool point (m). For spheres of radius ``obstacle_radius``,
    the dissertation's one sphere included, d_obstacle is the distance to the nearest sphere centre, the
    dissertation's term unchanged (computed as that distance there); for every other obstacle the term
    reads the distance to its surface, offset so that it has the value of the dissertation's sphere at
    the same clearance. Weights by default:
    c_target 10, c_obstacle 1, c_decoupling 1, huber_delta 0.5, d_ref 0.2, obstacle_power 8,
    decoupling_deadband 0.02, success_reward +20, collision_reward -15.

    ## Starting State and Randomizations

    The arm starts at the fixed configuration ``ms_visavoid.robot.START_QPOS`` (about 0.038, -1.780, 0,
    2.282, -0.043, 1.069, 0 rad; zero velocity), which puts the tool point at (-0.029, -0.015, 0.473) m
    with the tool axis along +x and joint 3 at 0 (the dissertation's start pose, solved for this URDF
    by ``scripts/solve_start_pose.py``); the agent starts at the tool pose. The elbow (joint 4) is then
    at 2.28 of its 2.57 rad limit, so moving the tool straight forward at the start height decouples
    after about 8 cm. At every reset, uniformly:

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

    ``env.reset(options=dict(target_pos=..., obstacle_pos=..., obstacle_shapes=...))`` fixes any of them
    instead: ``obstacle_pos`` one (3,) centre for every obstacle or (K, 3), ``obstacle_shapes`` one name
    or K names of ``obstacle_shapes`` (with the sizes built for that shape).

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

    Collisions are decided analytically on the arm's capsule envelope, the capsules of ``gen3.urdf``
    (*project choice*; the original checked Unity colliders): exact, batched, the same on CPU and GPU.
    The obstacles have no physics shape. Every obstacle is a rounded axis-aligned box (a box core, possibly
    a point or a vertical segment, swept by a ball), so one exact segment-to-box distance
    (``ms_visavoid.collision.segment_box_distance``) serves every shape; spheres keep the point-to-segment
    distance. Every ``info`` key is described in this module's ``INFO_SCHEMA``.

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | ``robot_uids`` | ``"kinova_gen3"`` | the robot (the only one supported) |
    | ``num_obstacles`` | ``1`` | obstacles per scene; 0 gives the easy variant without obstacle |
    | ``obstacle_radius`` | ``0.075`` | sphere radius (m; the dissertation's 15 cm sphere); all sizes without a range |
    | ``obstacle_shapes`` | ``("sphere",)`` | each obstacle's shape is drawn from these: "sphere", "box", "capsule" |
    | ``obstacle_size_range`` | ``None`` | (lo, hi): sizes uniform in it, per reconfiguration (m); None: obstacle_radius |
    | ``camera_views`` | ``("top",)`` | the cameras, in image channel order: ``"top"`` (the dissertation's), ``"side"`` |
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

    Plus ManiSkill's own (``num_envs``, ``obs_mode``, ``control_mode``, ``sim_backend``,
    ``render_mode``, ...); ``render_backend`` defaults to ``"gpu"`` with CUDA, else ``"cpu"``, or
    ``"none"`` where no renderer works (then only state modes are available). An unknown argument
    raises ``TypeError`` listing both sets. ``tests/test_task_docstring.py`` checks this table against
    the signature of ``__init__``.

    ## Version History

    - v1: the dissertation's task on ManiSkill3 (``ms_visavoid`` 0.1.0); obstacle shapes, sizes and cameras
      added as arguments with defaults that leave it unchanged, and the Clutter and TwoCam variants.
    """

    SUPPORTED_ROBOTS = ["kinova_gen3"]
    SUPPORTED_OBS_MODES = ("none", "state", "state_dict", "sensor_data", "rgb", "segmentation", "rgb+segmentation",
                           "rgb+depth", "depth", "rgb+depth+segmentation")
    agent: KinovaGen3
    numpy_on_cpu = True
    """On the CPU backend (one scene per process) the step's small arithmetic (the agent, collisions, reward
    terms) runs in numpy, several times faster than torch on arrays this small, from the same code as the
    batched torch path (``ms_visavoid.arrays``). False runs the torch path on CPU, as the GPU does (the tests
    compare the two)."""
    sensor_params_in_obs = True
    """Whether camera observations carry ``sensor_param`` (the camera's matrices, ManiSkill's default).
    ``VisAvoidObservation`` reads none of them and sets it False: the camera is fixed, and ManiSkill would compute
    its matrices again at every step."""

    def __init__(
        self,
        *args,
        robot_uids: str = "kinova_gen3",
        num_obstacles: int = 1,
        obstacle_radius: float = 0.075,
        obstacle_shapes: tuple[str, ...] = ("sphere",),
        obstacle_size_range: tuple[float, float] | None = None,
        camera_views: tuple[str, ...] = ("top",),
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
        shapes = (obstacle_shapes,) if isinstance(obstacle_shapes, str) else tuple(obstacle_shapes)
        if not shapes or len(set(shapes)) != len(shapes) or not set(shapes) <= set(OBSTACLE_SHAPES):
            raise ValueError(f"{TASK_ID}: obstacle_shapes must be distinct names of {OBSTACLE_SHAPES}, "
                             f"got {obstacle_shapes!r}.")
        self.obstacle_shapes = shapes
        if obstacle_size_range is not None:
            lo, hi = (float(v) for v in obstacle_size_range)
            if not 0 < lo <= hi:
                raise ValueError(f"{TASK_ID}: obstacle_size_range must be (lo, hi) with 0 < lo <= hi, "
                                 f"got {obstacle_size_range!r}.")
            obstacle_size_range = (lo, hi)
        self.obstacle_size_range = obstacle_size_range
        views = (camera_views,) if isinstance(camera_views, str) else tuple(camera_views)
        if not views or len(set(views)) != len(views) or not set(views) <= set(CAMERAS):
            raise ValueError(f"{TASK_ID}: camera_views must be distinct names of {tuple(CAMERAS)}, got {camera_views!r}.")
        self.camera_views = views
        self.success_distance = float(success_distance)
        self.max_decoupling = float(max_decoupling)
        self.decoupling_deadband = float(decoupling_deadband)
        self.c_target, self.c_obstacle, self.c_decoupling = float(c_target), float(c_obstacle), float(c_decoupling)
        self.huber_delta, self.d_ref, self.obstacle_power = float(huber_delta), float(d_ref), float(obstacle_power)
        self.success_reward, self.collision_reward = float(success_reward), float(collision_reward)
        self.camera_size = int(camera_size)

        obs_mode = kwargs.get("obs_mode") or "state"
        needs_camera = any(m in CAMERA_OBS_MODES for m in obs_mode.split("+")) or kwargs.get("render_mode") is not None
        if needs_camera and kwargs.get("render_backend") == "none":
            raise ValueError(f"{TASK_ID}: obs_mode={obs_mode!r} needs a camera, but render_backend='none' was given; "
                             "leave render_backend out (the task picks the renderer) or use obs_mode='state'.")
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
        # top: 2 m above the base, looking straight down; image up is +x (the robot's forward).
        # side: just inside the -y wall at mid height, looking along +y; image up is +z, right is +x.
        views = {
            "top": (sapien_utils.look_at(eye=[0, 0, 2.0], target=[0, 0, 0], up=[1, 0, 0]), 60),
            "side": (sapien_utils.look_at(eye=[0.25, -0.98, 0.55], target=[0.25, 0, 0.55], up=[0, 0, 1]), 90),
        }
        return [CameraConfig(CAMERAS[view], views[view][0], self.camera_size, self.camera_size, math.radians(views[view][1]),
                             0.01, 2.5, shader_config=self._policy_shader()) for view in self.camera_views]

    def _policy_shader(self) -> ShaderConfig:
        """ManiSkill's minimal shader; where the observation has neither position nor depth, its combined texture
        gives the segmentation alone. ManiSkill's transform also builds the depth and position images of every
        frame (copies) that ``Camera.get_obs`` then drops: a tenth of the frame's fetch on this 64x64 camera."""
        minimal = PREBUILT_SHADER_CONFIGS["minimal"]
        visual = self.obs_mode_struct.visual
        if visual.position or visual.depth:
            return minimal
        transforms = dict(minimal.texture_transforms, PositionSegmentation=lambda data: {"segmentation": data[..., 3:4]})
        return dataclasses.replace(minimal, texture_transforms=transforms)

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.9, -0.9, 1.3], target=[0.0, 0.0, 0.45])
        return CameraConfig("render_camera", pose, 512, 512, math.radians(70), 0.01, 10)

    @property
    def camera_names(self) -> list[str]:
        """The ManiSkill sensor names of ``camera_views``, in image channel order."""
        return [CAMERAS[view] for view in self.camera_views]

    @property
    def spheres_only(self) -> bool:
        """Every obstacle is a sphere (the dissertation's shape)."""
        return self.obstacle_shapes == ("sphere",)

    @property
    def dissertation_obstacles(self) -> bool:
        """Every obstacle is a sphere of ``obstacle_radius``: d_obstacle is then computed as the centre distance."""
        return self.spheres_only and self.obstacle_size_range is None

    @property
    def obstacle_feature_names(self) -> list[str]:
        """The F values of one obstacle in ``obstacle_label``: centre, then half extents where sizes can differ, then a
        one-hot of the shape over ``obstacle_shapes`` where there are several."""
        return self.label_layout.feature_names

    @property
    def obstacle_label_dim(self) -> int:
        """Width of ``obstacle_label``: K * F (3 zeros without obstacles)."""
        return self.label_layout.dim

    @property
    def label_layout(self) -> LabelLayout:
        """The layout of ``obstacle_label`` (what the privileged policies parse it with)."""
        return LabelLayout(self.num_obstacles, self.obstacle_shapes,
                           self.obstacle_size_range is not None or len(self.obstacle_shapes) > 1, self.obstacle_radius)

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

    def _build(self, name: str, color, body_type: str, pose, *, half_size=None, radius=None, capsule=None,
               collision: bool = True, scene_idxs=None):
        """A box (``half_size``), sphere (``radius``) or vertical capsule (``capsule``: radius, axis half-length; visual
        only) actor, in every sub-scene or in ``scene_idxs``; visuals only where a renderer exists."""
        builder = self.scene.create_actor_builder()
        if collision:
            builder.add_box_collision(half_size=half_size) if radius is None else builder.add_sphere_collision(radius=radius)
        if self.scene.can_render():
            material = sapien.render.RenderMaterial(base_color=color)
            if capsule is not None:  # SAPIEN's capsule lies along x: turned -90 deg about y to stand along z
                builder.add_capsule_visual(sapien.Pose(q=[math.sqrt(0.5), 0, -math.sqrt(0.5), 0]), radius=capsule[0],
                                           half_length=capsule[1], material=material)
            elif radius is None:
                builder.add_box_visual(half_size=half_size, material=material)
            else:
                builder.add_sphere_visual(radius=radius, material=material)
        if scene_idxs is not None:
            builder.set_scene_idxs(scene_idxs)
        builder.initial_pose = pose
        return builder.build_kinematic(name) if body_type == "kinematic" else builder.build_static(name)

    def _draw_sizes(self) -> np.ndarray:
        """The half extents (num_envs, K, S, 3) of every obstacle actor (slot, shape of ``obstacle_shapes``) in each
        sub-scene: uniform in ``obstacle_size_range`` from ManiSkill's per-sub-scene episode RNG, else
        ``obstacle_radius``. A sphere uses the first draw as its radius, a capsule the first as its radius and the
        third as its axis half-length."""
        shape = (self.num_obstacles, len(self.obstacle_shapes), 3)
        if self.obstacle_size_range is None:
            draw = np.full((self.num_envs, *shape), self.obstacle_radius)
        else:
            draw = self._batched_episode_rng.uniform(*self.obstacle_size_range, size=shape).reshape(self.num_envs, *shape)
        half = draw.copy()
        for s, name in enumerate(self.obstacle_shapes):
            r = draw[:, :, s, 0]
            if name == "sphere":
                half[:, :, s] = r[..., None]
            elif name == "capsule":
                half[:, :, s] = np.stack([r, r, r + draw[:, :, s, 2]], axis=-1)
        return half  # float64: the default's radius reaches SAPIEN as the very number obstacle_radius

    def _build_obstacles(self) -> None:
        """``obstacle_actors``: per slot, one kinematic visual-only actor per shape of ``obstacle_shapes``, each
        sub-scene with its own size where sizes are drawn (built per sub-scene and merged)."""
        half = self._draw_sizes()
        self._built_half_extents = torch.as_tensor(half, dtype=torch.float32, device=self.device)
        color = [0.85, 0.15, 0.1, 1]
        self.obstacle_actors = []
        for k in range(self.num_obstacles):
            slot = {}
            for s, shape in enumerate(self.obstacle_shapes):
                name = f"obstacle_{k}" if self.spheres_only else f"obstacle_{k}_{shape}"
                pose = sapien.Pose([0, 0, 3 + k] if self.spheres_only else [0, 0, PARKED_Z])

                def build(actor_name, h, scene_idxs=None, shape=shape, pose=pose):
                    size = dict(sphere=dict(radius=float(h[0])), box=dict(half_size=[float(v) for v in h]),
                                capsule=dict(capsule=(float(h[0]), float(h[2] - h[0]))))[shape]
                    return self._build(actor_name, color, "kinematic", pose, collision=False, scene_idxs=scene_idxs, **size)

                if self.obstacle_size_range is None:  # one size in every sub-scene: one actor
                    slot[shape] = build(name, half[0, k, s])
                else:
                    parts = [build(f"{name}-{i}", half[i, k, s], [i]) for i in range(self.num_envs)]
                    for part in parts:
                        self.remove_from_state_dict_registry(part)
                    slot[shape] = Actor.merge(parts, name=name)
                    self.add_to_state_dict_registry(slot[shape])
            self.obstacle_actors.append(slot)
        self.obstacles = [actor for slot in self.obstacle_actors for actor in slot.values()]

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
        self._build_obstacles()
        self.target = self._build("target", [0.1, 0.8, 0.2, 1], "kinematic", sapien.Pose([0, 0, 3]), radius=0.02,
                                  collision=False)
        self._hidden_objects.append(self.target)
        self.arm = ArmCapsules(self.agent.robot, URDF_PATH, ARM_LINKS)
        pairs = np.array(SELF_COLLISION_PAIRS).T
        self._self_pairs = pairs if self.numpy_path else torch.as_tensor(pairs, device=self.device)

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
            k = self.num_obstacles
            if k:
                local, shape, half = self._episode_shapes(env_idx, options)
                centres = self.sample_obstacles(start, target, self._start_segments(n), shape, half)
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
                            here = torch.where((local[:, j] == s)[:, None], here, torch.tensor([0.0, 0.0, PARKED_Z]))
                        actor.set_pose(Pose.create_from_pq(here))
            else:
                self._obstacle_pos = torch.zeros(self.num_envs, 0, 3)
                self._obstacle_shape = torch.zeros(self.num_envs, 0, dtype=torch.int64)
                self._obstacle_half_extents = torch.zeros(self.num_envs, 0, 3)

    def _episode_shapes(self, env_idx: torch.Tensor, options: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each obstacle's shape this episode, as an index of ``obstacle_shapes`` and of ``OBSTACLE_SHAPES`` (both
        (n, K)), and its half extents (n, K, 3): drawn where there are several shapes, or ``options["obstacle_shapes"]``
        (one name, or K names)."""
        n, k, shapes = len(env_idx), self.num_obstacles, self.obstacle_shapes
        local = torch.randint(len(shapes), (n, k)) if len(shapes) > 1 else torch.zeros(n, k, dtype=torch.int64)
        if "obstacle_shapes" in options:
            names = options["obstacle_shapes"]
            names = [names] * k if isinstance(names, str) else list(names)
            if len(names) != k or not set(names) <= set(shapes):
                raise ValueError(f"{TASK_ID}: options['obstacle_shapes'] must be one or {k} names of {shapes}, got {names!r}")
            local = torch.tensor([shapes.index(name) for name in names]).expand(n, k)
        shape = torch.tensor([OBSTACLE_SHAPES.index(name) for name in shapes])[local]
        built = self._built_half_extents[env_idx]  # (n, K, S, 3)
        half = torch.gather(built, 2, local[:, :, None, None].expand(n, k, 1, 3))[:, :, 0]
        return local, shape, half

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

    def sample_obstacles(self, start, target, arm_segments, shape=None, half_extents=None,
                         max_tries: int = 100) -> torch.Tensor:
        """Obstacle centres (N, K, 3) around the start-target segment for obstacles of ``shape`` (N, K; ids of
        ``OBSTACLE_SHAPES``) and ``half_extents`` (N, K, 3), by default the first of ``obstacle_shapes`` with sub-scene
        0's sizes; resampled where one touches the arm or the agent at the start, or holds the target."""
        n, k = len(start), self.num_obstacles
        if shape is None:
            shape = torch.full((n, k), OBSTACLE_SHAPES.index(self.obstacle_shapes[0]))
            half_extents = self._built_half_extents[:1, :, 0].expand(n, k, 3)
        core, radius = obstacle_core(shape, half_extents)
        spheres = bool((shape == OBSTACLE_SHAPES.index("sphere")).all())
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
        clearance = radius[..., None] + self.arm.radii  # (N, K, L)
        for _ in range(max_tries):
            d = 0.30 + (length - 0.45) * torch.rand(n, k)
            r_off = 0.30 * torch.rand(n, k)
            angle = 2 * math.pi * torch.rand(n, k)
            offset = r_off[..., None] * (torch.cos(angle)[..., None] * u[:, None] + torch.sin(angle)[..., None] * v[:, None])
            candidate = start[:, None] + d[..., None] * axis[:, None] + offset
            centres = torch.where(todo[..., None], candidate, centres)
            if spheres:  # the dissertation's check, as it was
                dist_arm = point_segment_distance(centres[:, :, None], a[:, None], b[:, None])  # (N, K, L)
                touching = (dist_arm <= clearance).any(-1)
                touching |= torch.linalg.norm(centres - start[:, None], dim=-1) <= radius
            else:
                dist_arm = segment_box_distance(a[:, None], b[:, None], centres[:, :, None], core[:, :, None])
                touching = (dist_arm <= clearance).any(-1)
                touching |= point_box_distance(start[:, None], centres, core) <= radius
            touching |= point_box_distance(target[:, None], centres, core) <= radius  # never for the dissertation's
            todo = touching
            if not todo.any():
                break
        else:
            raise RuntimeError(f"{TASK_ID}: could not place an obstacle clear of the arm and the target in {max_tries} tries")
        return centres

    # ------------------------------------------------------------------ task state
    @property
    def agent_pose(self) -> Pose:
        """The agent: the controller's target pose (base frame, which is the sub-scene frame)."""
        controller = self.agent.controller
        return controller._target_pose if getattr(controller, "_target_pose", None) is not None else self.agent.tcp_pose

    def task_state(self) -> dict:
        """What a step's evaluation reads: the tool point, the agent, the target, the obstacles, the arm's
        capsules and the IK's success, as copies (numpy on the numpy path, else torch), batched (N, ...)."""
        ik_success = getattr(self.agent.controller, "ik_success", None)
        if ik_success is None:  # a joint-space control mode: no IK, never decoupled
            ik_success = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        if not self.numpy_path:
            return dict(
                tcp_pos=self.agent.tcp_pose.p, agent_pos=self.agent_pose.p.clone(), target_pos=self._target_pos.clone(),
                obstacle_pos=self._obstacle_pos.clone(), obstacle_shape=self._obstacle_shape.clone(),
                obstacle_half_extents=self._obstacle_half_extents.clone(), segments=self.arm.segments(),
                radii=self.arm.radii, ik_success=ik_success.clone(),
            )
        return dict(
            tcp_pos=self.agent.tcp._objs[0].entity_pose.p[None], agent_pos=self.agent_pose.p.numpy().copy(),
            target_pos=self._target_pos.numpy().copy(), obstacle_pos=self._obstacle_pos.numpy().copy(),
            obstacle_shape=self._obstacle_shape.numpy().copy(),
            obstacle_half_extents=self._obstacle_half_extents.numpy().copy(),
            segments=self.arm.segments_numpy(), radii=self.arm.radii.numpy(), ik_success=ik_success.numpy().copy(),
        )

    def collisions(self, state: dict) -> dict:
        """The three collision kinds (N,) and the capsule segments (N, L, 2, 3) of a ``task_state``."""
        a, b = state["segments"]
        radii = state["radii"]
        xp = namespace(a)
        if self.num_obstacles:
            obs, agent = state["obstacle_pos"], state["agent_pos"][:, None]
            if self.spheres_only:  # the dissertation's distances, as they were
                radius = state["obstacle_half_extents"][..., 0]  # (N, K)
                dist = point_segment_distance(obs[:, :, None], a[:, None], b[:, None]) - radii  # (N, K, L)
                inside = norm(obs - agent) <= radius
            else:  # exact for every shape: the capsule axis to the obstacle's core
                core, radius = obstacle_core(state["obstacle_shape"], state["obstacle_half_extents"])  # (N, K, 3), (N, K)
                dist = segment_box_distance(a[:, None], b[:, None], obs[:, :, None], core[:, :, None]) - radii
                inside = point_box_distance(agent, obs, core) <= radius
            obstacle = (dist <= radius[..., None]).any(-1).any(-1) | inside.any(-1)
        else:
            obstacle = xp.zeros_like(a[:, 0, 0], dtype=bool)
        ends = xp.concatenate([a[:, 1:], b[:, 1:]], axis=1)  # every link but the fixed base
        r = xp.concatenate([radii[1:], radii[1:]])
        floor_or_wall = ((ends[..., 2] - r) <= 0).any(-1) | ((abs(ends[..., :2]) + r[:, None]) >= 1.0).any(-1).any(-1)
        i, j = self._self_pairs
        gap = segment_segment_distance(a[:, i], b[:, i], a[:, j], b[:, j]) - radii[i] - radii[j]
        self_collision = (gap <= 0).any(-1)
        return dict(collision_obstacle=obstacle, collision_workspace=floor_or_wall, collision_self=self_collision,
                    arm_segments=xp.stack([a, b], axis=2))

    def evaluate(self) -> dict[str, Any]:
        info = self.evaluate_state(self.task_state())
        return to_torch(info, self.device) if self.numpy_path else info

    def evaluate_state(self, state: dict) -> dict:
        """The step info (``INFO_SCHEMA``) of a ``task_state``, in its array type."""
        tcp_pos, agent_pos, obstacle_pos = state["tcp_pos"], state["agent_pos"], state["obstacle_pos"]
        xp = namespace(tcp_pos)
        d_target = norm(tcp_pos - state["target_pos"])
        shape, half = state["obstacle_shape"], state["obstacle_half_extents"]
        if self.num_obstacles:
            if self.spheres_only:
                centre = norm(obstacle_pos - tcp_pos[:, None])  # (N, K)
                d_surface = xp.amin(centre - half[..., 0], axis=1).clip(0, None)
            else:
                surface = point_obstacle_distance(tcp_pos[:, None], obstacle_pos, shape, half)  # (N, K)
                d_surface = xp.amin(surface, axis=1).clip(0, None)
            if self.dissertation_obstacles:  # the same number, as the dissertation computes it
                d_obstacle = xp.amin(centre, axis=1)
            else:
                d_obstacle = d_surface + self.obstacle_radius
        else:
            d_obstacle = xp.full_like(d_target, float("inf"))
            d_surface = xp.full_like(d_target, float("inf"))
        d_decoupling = norm(agent_pos - tcp_pos)
        collisions = self.collisions(state)
        arm_segments = collisions.pop("arm_segments")
        fail = collisions["collision_obstacle"] | collisions["collision_workspace"] | collisions["collision_self"]
        success = (d_target <= self.success_distance) & ~fail
        info = dict(
            success=success,
            fail=fail,
            **collisions,
            target_pos=state["target_pos"],
            obstacle_pos=(obstacle_pos[:, 0] if self.num_obstacles == 1 else obstacle_pos) if self.num_obstacles
            else xp.zeros_like(tcp_pos),
            obstacle_shape=shape,
            obstacle_half_extents=half,
            obstacle_label=self.obstacle_label(obstacle_pos, shape, half),
            tcp_pos=tcp_pos,
            agent_pos=agent_pos,
            d_target=d_target,
            d_obstacle=d_obstacle,
            d_obstacle_surface=d_surface,
            d_decoupling=d_decoupling,
            arm_segments=arm_segments,
            ik_success=state["ik_success"],
        )
        info.update(self.reward_terms(info))
        return info

    def obstacle_label(self, obstacle_pos, shape, half_extents):
        """The auxiliary head's label (N, K * F) of obstacles (centres (N, K, 3), shapes (N, K), half extents
        (N, K, 3); numpy or torch): per obstacle ``obstacle_feature_names``, nearest to ``START_TCP`` first (see the
        class docstring). The centre (N, 3) for the dissertation's task; zeros (N, 3) without obstacles."""
        xp = namespace(obstacle_pos)
        n, k = obstacle_pos.shape[:2]
        if not k:
            return xp.zeros_like(obstacle_pos.sum(1)) if n else obstacle_pos.reshape(0, 3)
        parts = [obstacle_pos]
        if len(self.obstacle_feature_names) > 3:
            parts.append(half_extents)
        if len(self.obstacle_shapes) > 1:
            ids = like([OBSTACLE_SHAPES.index(name) for name in self.obstacle_shapes], shape)
            one_hot = shape[..., None] == ids
            parts.append(one_hot.to(obstacle_pos.dtype) if xp is torch else one_hot.astype(obstacle_pos.dtype))
        features = parts[0] if len(parts) == 1 else xp.concatenate(parts, axis=-1)
        if k > 1:
            order = norm(obstacle_pos - like(START_TCP, obstacle_pos)).argsort(-1)[..., None]  # (N, K, 1)
            if xp is torch:
                features = torch.take_along_dim(features, order, dim=1)
            else:
                features = np.take_along_axis(features, order, axis=1)
        return features.reshape(n, -1)

    def reward_terms(self, info: dict) -> dict:
        """The reward's signed terms; their sum is the reward at every step.

        Shaping: -c_target*Huber(d_target) - c_obstacle*(d_ref/(d_obstacle+d_ref))^p - c_decoupling*d_decoupling
        (d_decoupling counted as 0 below ``decoupling_deadband``). On success the shaping terms are
        0 and ``reward_outcome`` is +20; on a collision ``reward_outcome`` is -15, added to the shaping.
        """
        success, fail = info["success"], info["fail"]
        xp = namespace(success)
        r_target = -self.c_target * huber(info["d_target"], self.huber_delta)
        r_obstacle = -self.c_obstacle * (self.d_ref / (info["d_obstacle"] + self.d_ref)) ** self.obstacle_power
        d_dec = info["d_decoupling"]
        r_decoupling = -self.c_decoupling * xp.where(d_dec < self.decoupling_deadband, xp.zeros_like(d_dec), d_dec)
        zero = xp.zeros_like(r_target)
        outcome = xp.where(success, zero + self.success_reward, xp.where(fail, zero + self.collision_reward, zero))
        return dict(
            reward_target=xp.where(success, zero, r_target),
            reward_obstacle=xp.where(success, zero, r_obstacle),
            reward_decoupling=xp.where(success, zero, r_decoupling),
            reward_outcome=outcome,
        )

    def _get_obs_with_sensor_data(self, info: dict, apply_texture_transforms: bool = True) -> dict:
        """ManiSkill's, with ``sensor_param`` only where ``sensor_params_in_obs``."""
        obs = dict(agent=self._get_obs_agent(), extra=self._get_obs_extra(info))
        if self.sensor_params_in_obs:
            obs["sensor_param"] = self.get_sensor_params()
        obs["sensor_data"] = self._get_obs_sensor_data(apply_texture_transforms)
        return obs

    def _get_obs_extra(self, info: dict):
        agent = self.agent_pose
        obs = dict(
            tcp_pose=self.agent.tcp_pose.raw_pose,
            agent_pose=agent.raw_pose.clone(),
            target_pos=self._target_pos.clone(),
        )
        if self.obs_mode_struct.use_state and self.num_obstacles:
            obs["obstacle_pos"] = self._obstacle_pos.reshape(self.num_envs, -1).clone()
            if self.num_obstacles > 1 or len(self.obstacle_feature_names) > 3:
                obs["obstacle_label"] = info["obstacle_label"].clone()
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


VARIANTS = {
    TASK_ID: {},
    CLUTTER_TASK_ID: dict(num_obstacles=3, obstacle_shapes=("sphere", "box", "capsule"), obstacle_size_range=(0.05, 0.1)),
    TWO_CAMERA_TASK_ID: dict(camera_views=("top", "side")),
}
"""Registered task id -> its arguments beyond ``Gen3ReachAvoid-v1``'s defaults (ManiSkill's ``register_env`` keyword
arguments: ``gym.make(id, ...)`` takes the same arguments, and these as its defaults)."""
VARIANTS[CLUTTER_TWO_CAMERA_TASK_ID] = dict(VARIANTS[CLUTTER_TASK_ID], **VARIANTS[TWO_CAMERA_TASK_ID])
for _env_id, _defaults in VARIANTS.items():
    if _env_id != TASK_ID:
        register_env(_env_id, max_episode_steps=250, **_defaults)(Gen3ReachAvoidEnv)
