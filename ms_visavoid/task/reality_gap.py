"""The gap between the simulated task and a real arm: randomised cameras, an imperfect segmentation, noisy
proprioception and action latency (the task arguments below; all 0 by default, which is the task unchanged, bit for bit:
nothing is built, drawn or applied).

What each argument does, and when it is drawn. Every draw comes from ManiSkill's per-sub-scene episode RNG
(``env._batched_episode_rng``, seeded by the reset's seed), so a seeded episode replays the same gap on CPU and GPU:

| argument | drawn | effect |
|---|---|---|
| ``camera_offset_cm=(lo, hi)`` | per episode, camera, sub-scene | the camera moves by a length uniform in [lo, hi] cm, a |
| | | direction uniform on the sphere |
| ``camera_tilt_deg=(lo, hi)`` | per episode, camera, sub-scene | the camera turns about its own centre so that its optical |
| | | axis tilts by an angle uniform in [lo, hi] deg, towards a direction uniform around the axis (no roll) |
| ``camera_fov_deg=(lo, hi)`` | per episode, camera, sub-scene | the vertical field of view changes by a uniform [lo, hi] deg |
| ``segmentation_boundary_px=(lo, hi)`` | per episode, sub-scene | an integer k uniform in lo .. hi: k > 0 dilates the |
| | | obstacle then the arm class by k px (a square neighbourhood), k < 0 erodes both by -k px (to the floor class) |
| ``segmentation_patch`` | per step and camera, probability | a square of 4 .. 12 px at a uniform place takes one class |
| | | (floor, obstacle or arm, uniform) |
| ``segmentation_speckle`` | per step and pixel, probability | the pixel takes a class uniform over the three |
| ``segmentation_drop`` | per step and camera, probability | the camera's image is the last one the policy saw (never on |
| | | an episode's first frame) |
| ``joint_noise_deg`` | per step, Gaussian std | added to each joint value of the 23 (``state[10:16]``) |
| ``tool_noise_mm`` | per step, Gaussian std | added to each coordinate of the tool point (``state[16:19]``) |
| ``action_latency=(lo, hi)`` | per episode, sub-scene | an integer k uniform in lo .. hi: the step applies the action |
| | | given k steps earlier (zero actions, which hold the agent, for the episode's first k steps) |
| ``depth_noise_cm`` | per step and pixel, Gaussian std | with ``camera_depth``: added to the pixel's depth, this std at |
| | | 1 m and growing with the depth squared (a stereo camera's error), before the depth is encoded in cm |
| ``depth_hole`` | per step and pixel, probability | with ``camera_depth``: the pixel has no depth reading (0) |
| ``gap_probability`` | per episode, sub-scene, probability | the episode has the gap (every argument above); else |
| | | it is the nominal task's episode: cameras at their nominal pose and field of view, an exact image, depth and 23 |
| | | values, no latency (the other draws are made all the same, so an episode's gap does not depend on it) |

Where. The cameras are moved in the scene (each on a kinematic mount actor, ManiSkill's way of moving a camera per
sub-scene, e.g. its SO100 digital twin; built only where the pose is randomised), so every image shows the moved
camera; the field of view is set on each sub-scene's SAPIEN camera component (``set_fovy``). The segmentation and
proprioception noise is applied by ``VisAvoidObservation`` to the policy's observation only (the image's three grey
classes, the 23 values): ManiSkill's own observation, ``info`` (the reward, the success and collision checks) and the
privileged ``obstacle_label`` stay exact, so a teacher or a privileged policy reads the scene undisturbed (it does
read the 23 noisy values where it plays from the policy's observation). The latency is applied in the task's
``step``: it delays the action a policy gives, whoever gives it.

State. ``get_state_dict`` carries the per-episode draws (``task``: ``camera_fovy`` (N, V) in rad,
``segmentation_boundary_px`` (N, 1), ``action_latency`` (N, 1), ``action_queue`` (N, 6 (hi + 1)), ``gap_on`` (N, 1),
each where its argument is on; the mounts' poses are ManiSkill's actor states), so a restored state steps on as the
original: same camera, boundary, latency, queued actions and gap. The per-step draws continue from the RNG as it is,
and the first frame after a reset or a restored state is never a dropped one.

Cost. On the CPU path (one sub-scene) the noise is numpy on the 64x64 image (a few shifted copies per boundary pixel
of k, one uniform draw per pixel for speckle); on the GPU the per-step draws loop over the sub-scenes' generators
(ManiSkill's ``BatchedRNG``), which costs about a millisecond per thousand sub-scenes and draw.

Limits. The field of view is set on each sub-scene's camera component; ManiSkill's GPU camera groups are built once
from the components, and whether they read an intrinsic changed later was not checked (no GPU was available to this
project when it was written): on a GPU, check the images or leave ``camera_fov_deg`` at (0, 0). Tilt has no roll about
the optical axis. The segmentation errors are class-level (what a segmenter's mask does), not a renderer's.

``Gen3ReachAvoidRandomized-v1``'s values, from a real setup:

- ``camera_offset_cm=(0, 2)``, ``camera_tilt_deg=(0, 3)``: a camera mounted by hand and measured with a tape and a
  spirit level is within about 2 cm and 3 degrees of its nominal pose;
- ``camera_fov_deg=(-1, 1)``: a calibrated camera's focal length is known to a percent or two (1 degree of 60);
- ``segmentation_boundary_px=(-1, 1)``: a learned segmenter's masks are about a pixel off at the boundaries;
- ``segmentation_drop=0.02``, ``segmentation_patch=0.02``, ``segmentation_speckle=0.001``: a dropped frame and a
  mislabelled patch each about once per 50 steps (2.5 s at 20 Hz), four stray pixels of 4,096 per frame;
- ``joint_noise_deg=0.1``: the Gen3's joints read an absolute magnetic sensor and an optical encoder, and its firmware
  flags a disagreement between the two above 0.21-0.43 degrees (Kinova Gen3 user guide, actuator safeties); 0.1 degree
  is a conservative reading noise below that; ``tool_noise_mm=1.0``: about what 0.1 degree at the joints makes at
  the arm's 0.6 m reach;
- ``action_latency=(0, 1)``: a 20 Hz loop over Kinova's Kortex API answers within one control period.

``Gen3ReachAvoidRandomizedDepth-v1`` adds the top camera's depth to those, with ``depth_noise_cm=1.0`` and
``depth_hole=0.01``: a stereo depth camera's error grows with the distance squared, and a RealSense D435's data sheet
bounds it at 2% of 2 m (4 cm), which 1 cm at 1 m gives at 2 m (the floor; 2.2 cm at an obstacle 1.5 m from the camera,
per pixel, before the image's 1 cm levels); about 1% of its pixels per frame have no reading (edges, reflections).
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils import sapien_utils
from mani_skill.utils.structs import Pose
from transforms3d.axangles import axangle2mat
from transforms3d.quaternions import mat2quat, quat2mat

from ms_visavoid.spec.state import GREY, STATE_SLICES
from ms_visavoid.spec.variants import CAMERA_POSES, CAMERAS

CLASSES = (GREY["workspace"], GREY["obstacle"], GREY["arm"])
"""The image's grey levels, the classes a speckle or a patch draws from (uniformly)."""
PATCH_SIDES = (4, 12)
"""A wrong-class patch is a square of this many pixels a side (uniform, inclusive)."""


def nominal_pose(view: str) -> Pose:
    camera = CAMERA_POSES[view]
    return sapien_utils.look_at(eye=list(camera["eye"]), target=list(camera["target"]), up=list(camera["up"]))


def build_camera_mounts(env) -> dict:
    """One kinematic actor per camera of ``camera_views`` that the camera rides on, where the pose is randomised
    (``{}`` otherwise: the cameras are then ManiSkill's fixed ones, as without this module)."""
    if not env.config.camera_randomized:
        return {}
    mounts = {}
    for view in env.camera_views:
        builder = env.scene.create_actor_builder()
        builder.initial_pose = nominal_pose(view).sp
        mounts[view] = builder.build_kinematic(f"{CAMERAS[view]}_mount")
    return mounts


def camera_pose(view: str, mounts: dict) -> tuple[sapien.Pose, object]:
    """The camera's ``CameraConfig`` pose and mount: on its mount at the mount's origin, or fixed at its nominal pose."""
    return (sapien.Pose(), mounts[view]) if view in mounts else (nominal_pose(view), None)


def _ranged(lo: float, hi: float, u: np.ndarray) -> np.ndarray:
    return lo + (hi - lo) * u


def draw_episode(env, env_idx: torch.Tensor) -> None:
    """Draw the episode's camera poses and fields of view, boundary error and latency for the sub-scenes ``env_idx``,
    and whether the episode has the gap at all (``gap_probability`` < 1), and apply them (the mounts, the cameras, the
    action queue). Draws nothing where every argument is 0."""
    config = env.config
    fov_on, boundary_on, latency_on = (config.camera_fov_deg != (0.0, 0.0), config.segmentation_boundary_px != (0, 0),
                                       config.action_latency[1] > 0)
    if not (config.camera_randomized or fov_on or boundary_on or latency_on or config.observation_noise):
        return
    rng = env._batched_episode_rng[env_idx.cpu().numpy()]
    views = env.camera_views
    # every draw is made whether or not the episode has the gap, so an episode's draws do not depend on gap_probability
    if config.camera_randomized or fov_on:
        u = rng.uniform(size=(len(views), 4))  # (n, V, 4): offset, tilt, tilt direction, fov
        g = rng.normal(size=(len(views), 3))  # (n, V, 3): offset direction
    if boundary_on:
        boundary = rng.randint(config.segmentation_boundary_px[0], config.segmentation_boundary_px[1] + 1)
    if latency_on:
        latency = rng.randint(config.action_latency[0], config.action_latency[1] + 1)
    on = np.ones(len(env_idx), dtype=bool)
    if config.gap_probability < 1:
        on = rng.uniform() < config.gap_probability
        _per_env(env, "_gap_on", (), torch.bool)[env_idx.cpu()] = torch.as_tensor(on)
    if config.camera_randomized or fov_on:
        for v, view in enumerate(views):
            if config.camera_randomized:
                _place_camera(env, view, u[:, v], g[:, v], on)
            if fov_on:
                change = np.where(on, _ranged(*config.camera_fov_deg, u[:, v, 3]), 0.0)
                _set_fovy(env, view, env_idx, np.radians(CAMERA_POSES[view]["fov_deg"] + change))
    device = env.device
    if boundary_on:
        k = torch.as_tensor(np.where(on, boundary, 0), dtype=torch.int64)
        _per_env(env, "_segmentation_boundary_px", (), torch.int64)[env_idx.cpu()] = k
    if latency_on:
        k = torch.as_tensor(np.where(on, latency, 0), dtype=torch.int64, device=device)
        _per_env(env, "_action_latency", (), torch.int64, device)[env_idx] = k
        _per_env(env, "_action_queue", (config.action_latency[1] + 1, 6), torch.float32, device)[env_idx] = 0.0
    _per_env(env, "_gap_fresh", (), torch.bool)[env_idx.cpu()] = True


def gap_on(env, n: int) -> np.ndarray:
    """(n,) bool: which of the ``n`` sub-scenes' episodes have the gap (all of them unless ``gap_probability`` < 1)."""
    on = getattr(env, "_gap_on", None)
    return np.ones(n, dtype=bool) if on is None else on.numpy()


def _per_env(env, name: str, shape: tuple, dtype, device="cpu") -> torch.Tensor:
    """The task's (N, *shape) tensor ``name``, made (zeros) on first use."""
    if getattr(env, name, None) is None:
        setattr(env, name, torch.zeros(env.num_envs, *shape, dtype=dtype, device=device))
    return getattr(env, name)


def _place_camera(env, view: str, u: np.ndarray, g: np.ndarray, on: np.ndarray) -> None:
    """Move ``view``'s mount for the sub-scenes being reset: ``u`` (n, 4) uniforms, ``g`` (n, 3) normals; the rows
    where ``on`` (n,) is False at the nominal pose."""
    config, nominal = env.config, nominal_pose(view).sp
    rotation = quat2mat(nominal.q)  # columns: forward (optical axis), left, up
    offset = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12) * _ranged(*config.camera_offset_cm, u[:, 0])[
        :, None] / 100.0 * on[:, None]
    tilt, direction = np.radians(_ranged(*config.camera_tilt_deg, u[:, 1])) * on, 2 * math.pi * u[:, 2]
    p, q = np.asarray(nominal.p) + offset, np.empty((len(u), 4))
    for i in range(len(u)):
        axis = math.cos(direction[i]) * rotation[:, 1] + math.sin(direction[i]) * rotation[:, 2]
        q[i] = mat2quat(axangle2mat(axis, tilt[i]) @ rotation) if tilt[i] else nominal.q
    env.camera_mounts[view].set_pose(Pose.create_from_pq(torch.as_tensor(p, dtype=torch.float32, device=env.device),
                                                         torch.as_tensor(q, dtype=torch.float32, device=env.device)))


def _set_fovy(env, view: str, env_idx, fovy: np.ndarray) -> None:
    sensor = getattr(env, "_sensors", {}).get(CAMERAS[view])
    _per_env(env, "_camera_fovy", (len(env.camera_views),), torch.float32)[
        env_idx.cpu(), env.camera_views.index(view)] = torch.as_tensor(fovy, dtype=torch.float32)
    if sensor is None:  # no renderer: nothing to set
        return
    for i, value in zip(env_idx.cpu().tolist(), fovy.tolist(), strict=True):
        sensor.camera._render_cameras[i if env.gpu_sim_enabled else 0].set_fovy(float(value), compute_x=True)
    sensor.camera._cached_intrinsic_matrix = None


def delay_action(env, action):
    """The action the step applies: ``action`` itself, or the one given ``action_latency`` steps before it."""
    queue = getattr(env, "_action_queue", None)
    if queue is None or action is None or isinstance(action, dict):
        return action
    now = torch.as_tensor(action, dtype=torch.float32, device=queue.device).reshape(env.num_envs, 1, -1)
    env._action_queue = queue = torch.cat([now, queue[:, :-1]], dim=1)
    return queue[torch.arange(env.num_envs, device=queue.device), env._action_latency]


STATE_ATTRIBUTES = {"camera_fovy": "_camera_fovy", "segmentation_boundary_px": "_segmentation_boundary_px",
                    "action_latency": "_action_latency", "action_queue": "_action_queue", "gap_on": "_gap_on"}
"""``get_state_dict()["task"]`` key -> the task's attribute that holds it (where its argument is on)."""


def task_state(env) -> dict[str, torch.Tensor]:
    """Copies of the per-episode draws, float (N, D), for ``get_state_dict()["task"]``."""
    state = {}
    for key, name in STATE_ATTRIBUTES.items():
        value = getattr(env, name, None)
        if value is not None:
            state[key] = value.reshape(env.num_envs, -1).float().to(env.device).clone()
    return state


def state_keys(env) -> list[str]:
    return [key for key, name in STATE_ATTRIBUTES.items() if getattr(env, name, None) is not None]


def restore(env, task: dict, env_idx, rows_of) -> None:
    """Set the per-episode draws of ``task`` for the sub-scenes ``env_idx`` (None: all; ``rows_of(value)``: its rows
    of them) and the cameras' fields of view."""
    for key, name in STATE_ATTRIBUTES.items():
        held = getattr(env, name, None)
        if held is not None:
            rows = slice(None) if env_idx is None else env_idx.to(held.device)
            held[rows] = rows_of(task[key]).to(held.device).reshape(-1, *held.shape[1:]).to(held.dtype)
    idx = torch.arange(env.num_envs) if env_idx is None else torch.as_tensor(env_idx).cpu()
    if getattr(env, "_camera_fovy", None) is not None:
        for v, view in enumerate(env.camera_views):
            _set_fovy(env, view, idx, env._camera_fovy[idx, v].double().numpy())
    _per_env(env, "_gap_fresh", (), torch.bool)[idx] = True


def _copy(x):
    return x.clone() if isinstance(x, torch.Tensor) else x.copy()


def grow(mask, k: int):
    """``mask`` (..., H, W) bool dilated by k pixels (a (2k + 1)-square neighbourhood); numpy or torch."""
    out = _copy(mask)
    for _ in range(2):  # rows, then columns: a square is separable
        acc = _copy(out)
        for s in range(1, k + 1):
            acc[..., s:] |= out[..., :-s]
            acc[..., :-s] |= out[..., s:]
        out = acc.swapaxes(-1, -2) if isinstance(acc, np.ndarray) else acc.transpose(-1, -2)
    return out


def shift_boundaries(image, k: int):
    """The image (..., H, W) of grey classes with the obstacle then the arm class dilated by ``k`` px (k > 0), or both
    eroded by -k px to the floor class (k < 0); pixels beyond the border count as the class itself."""
    xp = torch if isinstance(image, torch.Tensor) else np
    out = _copy(image)
    for grey in (GREY["obstacle"], GREY["arm"]):
        mask = out == grey
        if k > 0:
            out = xp.where(grow(mask, k), grey, out)
        else:
            out = xp.where(mask & grow(~mask, -k), GREY["workspace"], out)
    return out.astype(np.uint8) if xp is np else out.to(torch.uint8)


class ObservationNoise:
    """The segmentation and proprioception noise of ``VisAvoidObservation``'s observation (see the module's table),
    drawn per step from the task's episode RNG; it keeps the last image it gave (for dropped frames)."""

    def __init__(self, base):
        self.base, self.config = base, base.config
        self.last = None

    def __call__(self, image, state):
        base, config = self.base, self.config
        rngs = base._batched_episode_rng.rngs
        fresh, on = _per_env(base, "_gap_fresh", (), torch.bool).numpy(), gap_on(base, len(rngs))
        if image is not None:
            image = self.image(image, rngs, fresh, on)
        if config.joint_noise_deg or config.tool_noise_mm:
            g = torch.as_tensor(np.stack([rng.normal(size=9) for rng in rngs]), dtype=torch.float32,
                                device=state.device)
            scale = torch.tensor([math.radians(config.joint_noise_deg) / math.pi] * 6 + [config.tool_noise_mm / 1000] * 3,
                                 device=state.device)
            state = state.clone()
            joints, tool = STATE_SLICES["joints"], STATE_SLICES["tcp_pos"]
            state[:, joints.start:tool.stop] += g * scale * torch.as_tensor(on, device=state.device)[:, None]
        fresh[:] = False
        return image, state

    def depth(self, depth_mm):
        """The depth images (N, V, H, W) in mm (ManiSkill's int16) disturbed by ``depth_noise_cm`` and ``depth_hole``,
        drawn from the episode RNG after the step's other draws: float32 mm, numpy in, numpy out; torch in, torch out.
        A pixel that hit nothing (0) stays 0."""
        config, rngs = self.config, self.base._batched_episode_rng.rngs
        on_torch = isinstance(depth_mm, torch.Tensor)
        depth = (depth_mm.cpu().numpy() if on_torch else np.asarray(depth_mm)).astype(np.float32)
        shape, on = depth.shape[1:], gap_on(self.base, len(rngs)).reshape(-1, *[1] * (depth.ndim - 1))
        if config.depth_noise_cm:
            g = np.stack([rng.normal(size=shape) for rng in rngs]).astype(np.float32) * on
            depth = depth + g * np.float32(10.0 * config.depth_noise_cm) * (depth / 1000.0) ** 2
        if config.depth_hole:
            depth[(np.stack([rng.uniform(size=shape) for rng in rngs]) < config.depth_hole) & on] = 0.0
        depth = np.maximum(depth, 0.0)
        return torch.from_numpy(depth).to(depth_mm.device) if on_torch else depth

    def image(self, img, rngs, fresh, on):
        """The policy's image (N, V, H, W) uint8 disturbed where ``on`` (N,): numpy in, numpy out (the CPU path); torch
        in, torch out."""
        config, on_torch = self.config, isinstance(img, torch.Tensor)
        n, v, h, w = img.shape
        k = getattr(self.base, "_segmentation_boundary_px", None)
        if k is not None:
            img = _copy(img)
            for value in set(k.tolist()) - {0}:
                rows = (k == value).numpy()
                rows = torch.as_tensor(rows, device=img.device) if on_torch else rows
                img[rows] = shift_boundaries(img[rows], value)
        draws = {}
        if config.segmentation_drop:
            draws["drop"] = (np.stack([rng.uniform(size=v) for rng in rngs]) < config.segmentation_drop) & on[:, None]
        if config.segmentation_patch:
            draws["patch"] = np.stack([rng.uniform(size=(v, 5)) for rng in rngs])
        if config.segmentation_speckle:
            draws["speckle"] = np.stack([rng.uniform(size=(v, h, w)) for rng in rngs])
        if not draws:
            return img
        out = img.cpu().numpy().copy() if on_torch else img.copy()
        if "patch" in draws:
            for i, j in zip(*np.nonzero((draws["patch"][..., 0] < config.segmentation_patch) & on[:, None]), strict=True):
                _, a, b, c, d = draws["patch"][i, j]
                side = PATCH_SIDES[0] + int(a * (PATCH_SIDES[1] - PATCH_SIDES[0] + 1))
                y, x = int(b * (h - side + 1)), int(c * (w - side + 1))
                out[i, j, y:y + side, x:x + side] = CLASSES[int(d * 3)]
        if "speckle" in draws:
            r, p = draws["speckle"], config.segmentation_speckle
            hit = (r < p) & on[:, None, None, None]
            out[hit] = np.asarray(CLASSES, dtype=np.uint8)[np.minimum((r[hit] / p * 3).astype(np.int64), 2)]
        if "drop" in draws and self.last is not None:
            drop = draws["drop"] & ~fresh[:, None]
            out[drop] = self.last[drop]
        self.last = out.copy()
        return torch.from_numpy(out).to(img.device) if on_torch else out
