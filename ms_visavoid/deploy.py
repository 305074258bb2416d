"""A shipped visual policy beside a real arm: segmentation masks, joints, tool pose and target in; the agent's next pose out.

``DeployedPolicy(policy, class_map)`` wraps a visual policy (a ``.pt`` file or a loaded policy). Each control step,
``act(masks, joints, tool_pose, target_pos)`` builds the policy's observation the way the task does, asks the policy
for its action and moves the virtual *agent* the way the task's ``pd_ee_target_delta_pose`` controller moves it: the
same functions (``ms_visavoid.robot.agent_pose``), clamped to the workspace box and to ``max_decoupling`` of the tool
point. It returns an ``AgentStep``: the normalised action, the ``pd_ee_delta_pose`` delta, the absolute agent pose a
real Cartesian controller tracks, the decoupling and a reachability flag. ``reset(tool_pose)`` puts the agent on the
tool, as the task's reset does.

Inputs, all in the robot's base frame (the task's sub-scene frame):

- ``masks``: one integer segmentation mask (H, W) per camera of the policy's ``camera_views``, in that order (a single
  array where there is one camera), any resolution, covering the task camera's field of view (``docs/deploy.md``). It is
  sampled to the policy's 64x64 by nearest neighbour on the pixel centres, as the simulator's camera samples the scene,
  then turned into ``spec.GREY``'s grey levels by ``class_map``;
- ``depths`` (only for a policy trained with ``camera_depth``, e.g. on ``Gen3ReachAvoidDepth-v1``; refused otherwise):
  one depth image (H, W) per camera, aligned with its mask, in metres along the camera's optical axis (a depth camera's
  z-depth, not the range along the ray), 0 where the sensor has no reading; sampled as the masks are and encoded as the
  task encodes its own (``spec.encode_depth``, 1 cm a level);
- ``class_map``: ``{"arm": ids, "obstacle": ids}`` (``ClassMap``), every other id being the workspace (background);
  with ``"workspace": ids`` as well, an id in no class is refused instead;
- ``joints``: the seven joint angles (rad); ``tool_pose``: the tool point (m) and its orientation (unit quaternion
  wxyz), the task's ``tool_frame`` (6.46 cm beyond the flange; ``tool_pose_from_joints`` computes it from the joints);
  ``target_pos``: the target (m).

What this does not do: inverse kinematics. Where the arm cannot reach the agent, the task's controller holds the arm
while the agent moves on (decoupling, limited here as there); on a real arm, what happens then is its Cartesian
controller's business (``AgentStep.reachable`` flags such steps, conservatively). Malformed input raises
``DeployInputError`` with one line saying what is wrong.

Imports torch, numpy (gymnasium, transforms3d) and the package's simulator-free parts only (``spec``, ``robot.agent_pose``,
``robot.kinematics``, ``policies``): it runs where ManiSkill and SAPIEN are not installed.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from transforms3d.quaternions import mat2quat

from ms_visavoid.geometry import quat_to_matrix
from ms_visavoid.policies import load_policy
from ms_visavoid.robot.agent_pose import limit_agent, move_agent, scale_action
from ms_visavoid.robot.constants import AGENT_HIGH, AGENT_LOW, CONTROL_DT, POS_STEP, ROT_STEP
from ms_visavoid.robot.kinematics import Gen3Model
from ms_visavoid.spec import GREY, TASK_ID, encode_depth, state_from_poses, task_config

QUATERNION_TOLERANCE = 1e-3
"""How far from 1 a quaternion's norm may be (the tool pose's)."""
JOINT_RANGE = 2 * np.pi
"""Largest joint angle magnitude accepted (rad): a value beyond it is most likely in degrees."""


class DeployInputError(ValueError):
    """Input the deployment refuses: wrong shape or type, NaN, a quaternion not unit, an unknown segmentation id, a
    policy that does not read segmentation images, ``act`` before ``reset``. Its message is one line."""


class AgentStep(NamedTuple):
    """What one ``act`` gives: the policy's ``action`` (6,) in [-1, 1] (dx, dy, dz, droll, dpitch, dyaw); ``delta``
    (6,), that action scaled as ``pd_ee_delta_pose`` scales it (m, rad: XYZ Euler angles in the base frame); the new
    ``agent_pose`` (7,: position m, quaternion wxyz, base frame) after the delta, clamped to the workspace box and to
    ``max_decoupling`` of the tool; ``decoupling``, the agent's distance from the tool point (m); ``reachable``, whether
    the package's model of the controller's IK (``Gen3Model.ik_step`` from the given joints) reaches the new agent: a
    conservative flag (over 20 student episodes in the simulator it was False at all 348 steps where the task's IK
    failed and the arm held, and at 77 of the 743 where it succeeded)."""

    action: np.ndarray
    delta: np.ndarray
    agent_pose: np.ndarray
    decoupling: float
    reachable: bool


def _ids(name: str, values: Iterable[int]) -> tuple[int, ...]:
    try:
        array = np.asarray(list(values))
    except TypeError:
        raise DeployInputError(f"class map: {name} must be a list of integer ids, got {values!r}") from None
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise DeployInputError(f"class map: {name} must be a list of integer ids, got {values!r}")
    ids = tuple(int(v) for v in array.ravel())
    if any(v < 0 for v in ids):
        raise DeployInputError(f"class map: {name} ids must be >= 0, got {sorted(v for v in ids if v < 0)}")
    return ids


@dataclasses.dataclass(frozen=True)
class ClassMap:
    """Which segmentation ids are the arm and which are obstacles; every other id is the workspace (background), or, with
    ``workspace`` given, an id in no class is refused."""

    arm: tuple[int, ...]
    obstacle: tuple[int, ...]
    workspace: tuple[int, ...] | None = None

    @classmethod
    def of(cls, class_map: ClassMap | Mapping[str, Iterable[int]]) -> ClassMap:
        """A ``ClassMap`` from itself or a mapping with the keys of ``spec.GREY`` ("arm", "obstacle", "workspace")."""
        if isinstance(class_map, ClassMap):
            return class_map
        if not isinstance(class_map, Mapping) or not {"arm", "obstacle"} <= set(class_map) <= set(GREY):
            keys = sorted(class_map) if isinstance(class_map, Mapping) else type(class_map).__name__
            raise DeployInputError(f"class map: give {{'arm': ids, 'obstacle': ids}} (and optionally 'workspace': ids), "
                                   f"got {keys}")
        ids = {name: _ids(name, class_map[name]) for name in class_map}
        named = [i for values in ids.values() for i in values]
        if len(set(named)) != len(named):
            twice = sorted({i for i in named if named.count(i) > 1})
            raise DeployInputError(f"class map: ids {twice} are in more than one class")
        return cls(ids["arm"], ids["obstacle"], ids.get("workspace"))

    def grey_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Segmentation id -> grey level (uint8, one entry per id up to the largest named, plus one for every id above),
        and which ids are known (all of them where ``workspace`` is None)."""
        size = max((*self.arm, *self.obstacle, *(self.workspace or ()), -1)) + 2
        grey = np.full(size, GREY["workspace"], dtype=np.uint8)
        grey[list(self.obstacle)] = GREY["obstacle"]
        grey[list(self.arm)] = GREY["arm"]
        known = np.full(size, self.workspace is None)
        known[[*self.arm, *self.obstacle, *(self.workspace or ())]] = True
        return grey, known


def pixel_centres(size: int, new_size: int) -> np.ndarray:
    """The indices of ``size`` pixels that nearest-neighbour sampling at ``new_size`` pixel centres reads: the pixel
    holding each centre ((i + 0.5) / new_size of the way across)."""
    return np.minimum(((np.arange(new_size) + 0.5) * size / new_size).astype(np.int64), size - 1)


def resize_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """The (H, W) ``mask`` sampled to (size, size): each output pixel reads the input pixel under its centre (nearest
    neighbour; the simulator's camera samples the scene at its pixel centres)."""
    return mask[np.ix_(pixel_centres(mask.shape[0], size), pixel_centres(mask.shape[1], size))]


@functools.cache
def _gen3_model() -> Gen3Model:
    return Gen3Model()


def tool_pose_from_joints(joints: Any) -> np.ndarray:
    """The tool pose (7,: the tool point's position, m, and its quaternion wxyz with w >= 0; base frame, float32) of the
    seven joint angles (rad), by the package's forward kinematics of the task's own robot description (within 1e-6 of
    the simulator's tool pose). On a real arm this needs only the joint angles, not the arm's tool-frame setting nor
    its Euler-angle convention."""
    qpos = _finite("joints (7 angles, rad)", joints, 7).astype(np.float64)
    _, _, rotation, point = _gen3_model().fk(qpos[None])
    quaternion = mat2quat(rotation[0])
    return np.concatenate([point[0], quaternion * np.sign(quaternion[0] or 1.0)]).astype(np.float32)


def reachable(joints: Any, agent_pose: np.ndarray) -> bool:
    """Whether one step of the package's model of the controller's IK (``Gen3Model.ik_step``) from ``joints`` (7, rad)
    reaches ``agent_pose`` (7,) within the joint limits and the arm's reach (see ``AgentStep.reachable``)."""
    model, qpos = _gen3_model(), _finite("joints (7 angles, rad)", joints, 7).astype(np.float64)[None]
    pose = np.asarray(agent_pose, dtype=np.float64)[None]
    _, ok = model.ik_step(qpos, model.fk(qpos), pose[:, :3], quat_to_matrix(pose[:, 3:]))
    return bool(ok[0])


def _finite(name: str, value: Any, width: int) -> np.ndarray:
    """``value`` as float32 (width,), or a DeployInputError naming ``name``."""
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        raise DeployInputError(f"{name}: expected {width} numbers, got {type(value).__name__}") from None
    if array.shape != (width,):
        raise DeployInputError(f"{name}: expected shape ({width},), got {array.shape}")
    if not np.isfinite(array).all():
        raise DeployInputError(f"{name}: has NaN or infinite values: {array.tolist()}")
    return array


def _tool_pose(tool_pose: Any) -> np.ndarray:
    pose = _finite("tool_pose (x, y, z, qw, qx, qy, qz)", tool_pose, 7)
    norm = float(np.sqrt((pose[3:].astype(np.float64) ** 2).sum()))
    if abs(norm - 1) > QUATERNION_TOLERANCE:
        raise DeployInputError(f"tool_pose: the quaternion (wxyz) must be unit, its norm is {norm:.6g}")
    return pose


class DeployedPolicy:
    """A visual policy and the virtual agent it moves, one arm, one step per ``act`` (see the module docstring).

    ``policy``: a ``.pt`` file (``load_policy``) or a loaded visual policy. ``class_map``: ``ClassMap`` or its mapping.
    ``env_id``: the task it was trained on (its cameras and ``max_decoupling``; the policy's own by default).
    ``max_decoupling``: the agent's largest distance from the tool point (m), the task's by default (0.3)."""

    def __init__(self, policy: str | Path | Any, class_map: ClassMap | Mapping[str, Iterable[int]],
                 env_id: str | None = None, max_decoupling: float | None = None, device: str = "cpu"):
        self.policy = load_policy(policy, device=device) if isinstance(policy, (str, Path)) else policy
        name = getattr(self.policy, "name", type(self.policy).__name__)
        model = getattr(self.policy, "model", None)
        if model != "visual":
            raise DeployInputError(f"{name} reads the {model} observation (the true obstacle label), not segmentation "
                                   "images: deploy a visual policy (e.g. baselines/policies/dagger_visual_s0.pt)")
        self.env_id = env_id or getattr(self.policy, "env_id", TASK_ID)
        config = task_config(self.env_id)
        self.camera_views, self.camera_size = config.camera_views, config.camera_size
        self.reads_depth = config.camera_depth
        if config.instance_segmentation:
            raise DeployInputError(f"{name} was trained on {self.env_id}, whose images give each obstacle its own grey "
                                   "level (instance_segmentation); this interface maps a segmenter's classes to the "
                                   "three levels of spec.GREY only: deploy a policy of a task without it")
        check_task = getattr(self.policy, "check_task", None)  # a loaded policy's check: cameras, image size, depth
        if check_task is not None:
            try:
                check_task(self.env_id)
            except ValueError as error:
                raise DeployInputError(str(error)) from None
        self.max_decoupling = float(config.max_decoupling if max_decoupling is None else max_decoupling)
        if not self.max_decoupling > 0:
            raise DeployInputError(f"max_decoupling must be > 0 (m), got {max_decoupling}")
        self.class_map = ClassMap.of(class_map)
        self._grey, self._known = self.class_map.grey_table()
        self.agent_pose: np.ndarray | None = None
        """The virtual agent (1, 7) float32, None before ``reset``."""

    control_period = CONTROL_DT
    """The task's control period (s): one ``act`` per period is the rate the policy was trained at."""

    def reset(self, tool_pose: Any) -> np.ndarray:
        """Start an episode: the agent at the tool pose (7,), as the task's reset puts it. Returns the agent (7,)."""
        self.agent_pose = _tool_pose(tool_pose)[None].copy()
        return self.agent_pose[0].copy()

    def image(self, masks: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """The policy's image (V, 64, 64) uint8 grey levels from one mask per camera (any resolution each)."""
        views = len(self.camera_views)
        if isinstance(masks, np.ndarray) and masks.ndim == 2:
            masks = [masks]
        if not isinstance(masks, (np.ndarray, Sequence)) or isinstance(masks, np.ndarray) and masks.ndim != 3:
            shape = getattr(masks, "shape", type(masks).__name__)
            raise DeployInputError(f"masks: expected {views} integer array(s) (H, W), one per camera of "
                                   f"{self.camera_views}, got {shape}")
        if len(masks) != views:
            raise DeployInputError(f"masks: the policy sees {views} camera(s) {self.camera_views}, got {len(masks)} mask(s)")
        grey = []
        for view, mask in zip(self.camera_views, masks, strict=True):
            mask = np.asarray(mask)
            if mask.ndim != 2 or min(mask.shape) < 1 or not np.issubdtype(mask.dtype, np.integer):
                raise DeployInputError(f"masks[{view}]: expected an integer array (H, W), got {mask.dtype} {mask.shape}")
            low, last = int(mask.min()), len(self._grey) - 1  # the table's last entry: every id above the named ones
            if low < 0:
                raise DeployInputError(f"masks[{view}]: segmentation ids must be >= 0, found {low}")
            if self.class_map.workspace is not None:  # every id must be named: the whole mask is checked
                unknown = ~self._known[np.minimum(mask, last)]
                if unknown.any():
                    raise DeployInputError(f"masks[{view}]: ids {np.unique(mask[unknown])[:10].tolist()} are in no class "
                                           "of the class map (arm, obstacle, workspace)")
            grey.append(self._grey[np.minimum(resize_mask(mask, self.camera_size), last)])
        return np.stack(grey)

    def depth(self, depths: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """The policy's depth image (V, 64, 64) uint8 from one depth image per camera (m, any resolution each)."""
        views = len(self.camera_views)
        if isinstance(depths, np.ndarray) and depths.ndim == 2:
            depths = [depths]
        if not isinstance(depths, (np.ndarray, Sequence)) or len(depths) != views:
            count = len(depths) if isinstance(depths, (np.ndarray, Sequence)) else type(depths).__name__
            raise DeployInputError(f"depths: the policy sees {views} camera(s) {self.camera_views}, got {count}")
        out = []
        for view, depth in zip(self.camera_views, depths, strict=True):
            depth = np.asarray(depth)
            if depth.ndim != 2 or min(depth.shape) < 1 or not np.issubdtype(depth.dtype, np.number):
                raise DeployInputError(f"depths[{view}]: expected a numeric array (H, W) in metres, got {depth.dtype} "
                                       f"{depth.shape}")
            depth = resize_mask(depth, self.camera_size).astype(np.float64)
            if not np.isfinite(depth).all() or depth.min() < 0:
                raise DeployInputError(f"depths[{view}]: expected finite distances >= 0 (m; 0 where the sensor has no "
                                       "reading); replace NaN / inf / negative pixels with 0")
            out.append(encode_depth(depth * 1000.0))
        return np.stack(out)

    def state(self, joints: Any, tool_pose: Any, target_pos: Any) -> np.ndarray:
        """The 23 values (float32) the policy reads, with the current agent (``spec.state_from_poses``)."""
        if self.agent_pose is None:
            raise DeployInputError("act before reset: call reset(tool_pose) at the start of each episode")
        qpos = _finite("joints (7 angles, rad)", joints, 7)
        if np.abs(qpos).max() > JOINT_RANGE:
            raise DeployInputError(f"joints: expected radians within +-2 pi, got {qpos.round(3).tolist()} (degrees?)")
        tool = _tool_pose(tool_pose)
        target = _finite("target_pos (x, y, z)", target_pos, 3)
        return state_from_poses(target[None], self.agent_pose, tool[None], qpos[None])[0].astype(np.float32, copy=False)

    def act(self, masks: np.ndarray | Sequence[np.ndarray], joints: Any, tool_pose: Any, target_pos: Any,
            depths: np.ndarray | Sequence[np.ndarray] | None = None) -> AgentStep:
        """One control step: the policy's action on this frame and the agent moved by it (``AgentStep``); ``depths``
        for a policy that reads depth, one image per camera (m), and only then."""
        if (depths is None) == self.reads_depth:
            raise DeployInputError(f"depths: {self.env_id}'s policy reads depth images: give one per camera (m)"
                                   if self.reads_depth else f"depths: {self.env_id}'s policy reads no depth; leave it out")
        state = self.state(joints, tool_pose, target_pos)
        image = self.image(masks)
        obs = dict(image=torch.from_numpy(image[None]), state=torch.from_numpy(state[None]))
        if depths is not None:
            obs["depth"] = torch.from_numpy(self.depth(depths)[None])
        action = torch.as_tensor(self.policy(obs)).detach().cpu().numpy().astype(np.float32, copy=False).reshape(1, 6)
        if not np.isfinite(action).all():
            raise DeployInputError(f"the policy gave a non-finite action {action[0].tolist()}; the agent did not move")
        delta = scale_action(action, POS_STEP, ROT_STEP)
        tool = _tool_pose(tool_pose)[None]
        agent = limit_agent(move_agent(self.agent_pose, delta), tool, AGENT_LOW, AGENT_HIGH, self.max_decoupling)
        self.agent_pose = agent
        decoupling = float(np.sqrt(((agent[0, :3] - tool[0, :3]) ** 2).sum()))
        return AgentStep(action[0].copy(), delta[0].copy(), agent[0].copy(), decoupling, reachable(joints, agent[0]))
