"""Rerun review of evaluation episodes: ``EpisodeRecorder`` writes one ``.rrd`` file per run.

    with EpisodeRecorder("review.rrd", max_episodes=5) as recorder:
        evaluate(policy, envs, episodes=100, recorder=recorder)
    # then: .venv/bin/rerun review.rrd

Each recorded step describes the state *after* that step's action (the pre-reset observation and
info). Timelines: ``step`` (recorded steps, episodes one after another), ``episode`` and
``episode_step``. Entities:

- ``/camera/segmentation``: the policy camera's 64x64 segmentation; class ids are the grey levels
  (0 workspace, 85 obstacle, 255 arm), named and coloured by a static annotation context; with several
  camera views (the task's ``camera_views``, given to the recorder), the first is ``/camera/segmentation``
  and each other one ``/camera/segmentation_<view>`` (e.g. ``/camera/segmentation_side``); with a task's
  ``camera_depth``, the depth image beside each as ``/camera/depth`` (``/camera/depth_<view>``), a Rerun depth image
  in cm (``meter`` = 100);
  ``/camera/rgb``: the human render camera (512x512 JPEG), only with ``rgb=True`` on in-process envs;
- ``/world`` (z up): ``arm`` (one capsule axis per link, radii from the URDF capsules), ``tool_point``,
  ``agent``, ``target``, every obstacle with its shape and true size at the episode's first step: ``obstacle``
  (the spheres, solid ellipsoids), ``obstacle_box`` (solid boxes), ``obstacle_capsule`` (solid upright capsules; the
  last two once an episode has had one), ``obstacle_predicted`` (wireframe, one per obstacle of the label, when the
  policy has ``predict_obstacle``), ``trajectory/{tool_point,agent}`` (the episode's whole path,
  logged once at its first step), ``workspace`` (the 2 m cube);
- ``/metrics/reward/{total,target,obstacle,decoupling,outcome}``, ``/metrics/distance/{target,obstacle,
  decoupling,obstacle_prediction_error}``, ``/metrics/action`` (6 series);
- ``/events``: each episode's start and outcome (success / collision / timeout).

Everything of an episode is buffered and sent with ``send_columns`` once it ends, so logging costs
tens of microseconds per step (``eval/bench_rerun.py`` measures it).
"""

from __future__ import annotations

import io
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from ms_visavoid.robot.constants import ARM_LINKS, URDF_PATH, WORKSPACE_HALF
from ms_visavoid.robot.kinematics import read_capsules
from ms_visavoid.spec import DEPTH_UNIT_MM, GREY, OBSTACLE_SHAPES, TaskConfig
from ms_visavoid.tools.evaluation import COLLISION_KINDS, collision_kind, outcome

CLASSES = [
    (GREY["workspace"], "workspace", (90, 90, 90)),
    (GREY["obstacle"], "obstacle", (230, 60, 40)),
    (GREY["arm"], "arm", (70, 140, 250)),
]
"""Segmentation class id (the observation's grey level), label and colour; with ``instance_segmentation`` the
obstacles after the first take ``INSTANCE_COLORS`` at their own levels (``spec.obstacle_levels``)."""
INSTANCE_COLORS = [(240, 150, 30), (250, 220, 60), (200, 60, 220), (40, 200, 70), (250, 250, 250)]
REWARD_TERMS = {"total": None, "target": "reward_target", "obstacle": "reward_obstacle",
                "decoupling": "reward_decoupling", "outcome": "reward_outcome"}
DISTANCES = {"target": "d_target", "obstacle": "d_obstacle", "decoupling": "d_decoupling"}
SERIES_COLORS = {"total": (240, 240, 240), "target": (40, 200, 70), "obstacle": (230, 60, 40),
                 "decoupling": (200, 60, 220), "outcome": (250, 200, 40), "obstacle_prediction_error": (250, 150, 30)}
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw"]
_STEP_KEYS = ("arm_segments", "tcp_pos", "agent_pos", "target_pos", "obstacle_pos", "obstacle_shape",
              "obstacle_half_extents", "obstacle_label", *DISTANCES.values(), *(k for k in REWARD_TERMS.values() if k))
OBSTACLE_COLOR = (230, 60, 40)


def camera_entity(view: int, names: Sequence[str]) -> str:
    """The entity of camera view ``view`` (image channel): ``/camera/segmentation`` for the first, else
    ``/camera/segmentation_<name>`` (``view<i>`` where ``names`` has none)."""
    if view == 0:
        return "/camera/segmentation"
    return f"/camera/segmentation_{names[view] if view < len(names) else f'view{view}'}"


def arm_radii() -> np.ndarray:
    """The capsule radius of each of ``ARM_LINKS`` (m), as the task's collision check uses them."""
    capsules = read_capsules(URDF_PATH)
    return np.array([capsules[name][2] for name in ARM_LINKS], dtype=np.float32)


def default_blueprint(rgb: bool = False, camera_views: Sequence[str] = ("top",)) -> rrb.Blueprint:
    """Camera image(s), reward terms and distances / actions / events on the left; the 3D scene on the right."""
    cameras = [rrb.Spatial2DView(origin=camera_entity(v, camera_views),
                                 name=f"policy camera{'' if len(camera_views) == 1 else ' ' + name} (segmentation)")
               for v, name in enumerate(camera_views)]
    if rgb:
        cameras.append(rrb.Spatial2DView(origin="/camera/rgb", name="render camera"))
    left = rrb.Vertical(
        rrb.Horizontal(*cameras),
        rrb.TimeSeriesView(origin="/metrics/reward", name="reward terms"),
        rrb.Tabs(rrb.TimeSeriesView(origin="/metrics/distance", name="distances (m)"),
                 rrb.TimeSeriesView(origin="/metrics/action", name="action"),
                 rrb.TextLogView(origin="/events", name="events")),
        row_shares=[2, 2, 2],
    )
    scene = rrb.Spatial3DView(origin="/world", name="scene",
                              eye_controls=rrb.EyeControls3D(position=[1.5, -1.3, 1.3], look_target=[0.15, 0.0, 0.35],
                                                             eye_up=[0.0, 0.0, 1.0]))
    return rrb.Blueprint(
        rrb.Horizontal(left, scene, column_shares=[2, 3]),
        rrb.TimePanel(timeline="step", state="collapsed"),
        collapse_panels=True,
    )


@dataclass
class _Episode:
    """One row's buffered episode."""

    index: int
    seed: int
    steps: dict[str, list] = field(default_factory=dict)
    finished: bool = False
    outcome: str = ""

    def add(self, key: str, value) -> None:
        self.steps.setdefault(key, []).append(value)

    def array(self, key: str) -> np.ndarray:
        return np.stack(self.steps[key])

    def __len__(self) -> int:
        return len(self.steps.get("reward", []))


class _RenderTap:
    """The render hook (``VisAvoidVecEnv.set_render_hook``) that renders the human camera of in-process envs right
    after their physics step, before the auto-reset, for the rows ``want`` selects."""

    def __init__(self, group):
        self.group, self.want = group, np.zeros(group.n, dtype=bool)
        self.frames: dict[int, np.ndarray] = {}

    def __call__(self, k: int, env) -> None:
        rows = np.arange(self.group.n) if self.group.gpu else np.array([k])
        if self.want[rows].any():
            self.frames[k] = env.unwrapped.render_rgb_array().cpu().numpy()

    def frame(self, row: int) -> np.ndarray | None:
        k, sub = (0, row) if self.group.gpu else (row, 0)
        frames = self.frames.get(k)
        return None if frames is None else frames[sub]


def _jpeg(frame: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


OUTCOMES = ("success", "collision", "timeout")
"""What ``outcomes`` may select: ``ms_visavoid.tools.evaluation.OUTCOMES`` with every collision kind under "collision"."""


class EpisodeRecorder:
    """Records the first ``max_episodes`` evaluated episodes (None: all) into the Rerun file ``path``.

    ``outcomes`` (a subset of OUTCOMES) keeps only the episodes that ended so, the first ``max_episodes`` of them:
    ``outcomes=("collision", "timeout")`` records the failures of a policy (every episode is watched and the others
    are dropped as they end). One recording per recorder: pass it to several ``evaluate`` calls and their episodes
    follow one another.
    ``rgb=True`` adds the human render camera for in-process envs (``envs.local``); it costs a render and a
    JPEG encoding per recorded step (docs/results.md, "Benchmarks"). ``camera_views`` names the observation's image
    channels (the task's ``camera_views``) for their entities and the blueprint's panels. ``obstacle_radius`` is the
    size of a predicted obstacle where the label holds no size. ``instance_levels`` (``spec.obstacle_levels`` of a task
    with ``instance_segmentation``) names each obstacle's level in the images' legend. Close it (``close()`` or
    ``with``) to finish the file.
    """

    def __init__(self, path: str | Path, max_episodes: int | None = None, app_id: str = "ms_visavoid", rgb: bool = False,
                 jpeg_quality: int = 85, recording_id: str | None = None, obstacle_radius: float = TaskConfig.obstacle_radius,
                 outcomes: Sequence[str] | None = None, camera_views: Sequence[str] = ("top",),
                 instance_levels: Sequence[int] = ()):
        unknown = set(outcomes or ()) - set(OUTCOMES)
        if unknown:
            raise ValueError(f"unknown outcomes {sorted(unknown)}: choose from {list(OUTCOMES)}")
        self.path = Path(path)
        self.max_episodes = max_episodes
        self.outcomes = None if outcomes is None else frozenset(outcomes)
        self._kept = 0
        self.rgb, self.jpeg_quality, self.obstacle_radius = rgb, jpeg_quality, obstacle_radius
        self.camera_views, self.instance_levels = tuple(camera_views), tuple(instance_levels)
        self._shapes_seen: set[str] = {"sphere"}  # the obstacle entities logged at every episode (to clear them)
        self.radii = arm_radii()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        recording_id = recording_id or str(uuid.uuid5(uuid.NAMESPACE_URL, f"ms_visavoid:{self.path.name}"))
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id, send_properties=False)
        self.rec.set_log_time_enabled(False)
        self.rec.save(self.path, default_blueprint=default_blueprint(rgb, self.camera_views))
        self.episodes_recorded = 0
        self.steps_recorded = 0
        self._open: dict[int, _Episode] = {}
        self._base, self._base_seed, self._evaluated, self._tap, self._envs = 0, 0, 0, None, None
        self._closed = False
        self._warned_rgb = False
        self._log_static()

    # ---------------------------------------------------------------------------------------------- static
    def _log_static(self) -> None:
        rec = self.rec
        instances = [(level, f"obstacle {k + 2}", INSTANCE_COLORS[k % len(INSTANCE_COLORS)])
                     for k, level in enumerate(self.instance_levels[1:])]
        rec.log("/camera", rr.AnnotationContext([rr.AnnotationInfo(id=i, label=label, color=color)
                                                 for i, label, color in CLASSES + instances]), static=True)
        rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("/world/workspace", rr.Boxes3D(centers=[[0, 0, WORKSPACE_HALF]], half_sizes=[[WORKSPACE_HALF] * 3],
                                               colors=[(150, 150, 150)], fill_mode="majorwireframe"), static=True)
        rec.log("/world/arm", rr.LineStrips3D.from_fields(colors=[(70, 140, 250)]), static=True)
        rec.log("/world/tool_point", rr.Points3D.from_fields(radii=[0.015], colors=[(250, 200, 40)]), static=True)
        rec.log("/world/agent", rr.Points3D.from_fields(radii=[0.012], colors=[(200, 60, 220)]), static=True)
        rec.log("/world/target", rr.Points3D.from_fields(radii=[0.02], colors=[(40, 200, 70)]), static=True)
        rec.log("/world/trajectory/tool_point", rr.LineStrips3D.from_fields(radii=[0.004], colors=[(250, 200, 40)]),
                static=True)
        rec.log("/world/trajectory/agent", rr.LineStrips3D.from_fields(radii=[0.003], colors=[(200, 60, 220)]), static=True)
        rec.log("/world/obstacle_predicted", rr.Ellipsoids3D.from_fields(colors=[(250, 150, 30)], fill_mode="majorwireframe"),
                static=True)
        for name in REWARD_TERMS:
            rec.log(f"/metrics/reward/{name}", rr.SeriesLines(names=[name], colors=[SERIES_COLORS[name]],
                                                              widths=[2.5 if name == "total" else 1.5]), static=True)
        for name in (*DISTANCES, "obstacle_prediction_error"):
            rec.log(f"/metrics/distance/{name}", rr.SeriesLines(names=[name], colors=[SERIES_COLORS[name]]), static=True)
        rec.log("/metrics/action", rr.SeriesLines(names=ACTION_NAMES), static=True)

    # ---------------------------------------------------------------------------------------------- evaluate's hooks
    def begin(self, envs, policy, seed: int | None) -> None:
        self._base, self._base_seed, self._evaluated = self.episodes_recorded, int(seed or 0), 0
        local = getattr(envs, "local", None)
        if self.rgb and local is not None:
            self._tap = _RenderTap(local)
            envs.set_render_hook(self._tap)
            self._envs = envs
        elif self.rgb and not self._warned_rgb:
            print("EpisodeRecorder: rgb=True needs in-process envs (num_workers=0); recording without the render camera")
            self._warned_rgb = True

    def select(self, episode: np.ndarray) -> np.ndarray:
        if (episode >= 0).any():
            self._evaluated = max(self._evaluated, int(episode.max()) + 1)
        if self.outcomes is not None:  # watch every episode until enough have ended as wanted
            full = self.max_episodes is not None and self._kept >= self.max_episodes
            rows = (episode >= 0) & (not full)
        else:
            limit = np.inf if self.max_episodes is None else self.max_episodes - self._base
            rows = (episode >= 0) & (episode < limit)
        if self._tap is not None:
            self._tap.want[:] = rows
        return rows

    def record_step(self, rows, episode, obs, action, reward, info, prediction, done) -> None:
        data = {k: _numpy(info[k]) for k in _STEP_KEYS}
        for k in ("success", "fail", *(f"collision_{kind}" for kind in COLLISION_KINDS)):
            data[k] = _numpy(info[k]) if k in info else np.zeros(len(rows), dtype=bool)
        image = _numpy(obs["image"]) if isinstance(obs, dict) and "image" in obs else None  # (N, views, H, W)
        depth = _numpy(obs["depth"]) if isinstance(obs, dict) and "depth" in obs else None  # camera_depth: the same
        reward, action = _numpy(reward), _numpy(action)
        prediction = None if prediction is None else _numpy(prediction)
        terminated, truncated = _numpy(done["terminated"]), _numpy(done["truncated"])
        seeds = _numpy(info["episode_seed"]) if "episode_seed" in info else None
        for i in np.flatnonzero(rows):
            g = self._base + int(episode[i])
            ep = self._open.get(g)
            if ep is None:
                seed = int(seeds[i]) if seeds is not None else self._base_seed + int(episode[i])
                ep = self._open[g] = _Episode(g, seed)
            for k in _STEP_KEYS:
                ep.add(k, data[k][i])
            ep.add("reward", reward[i])
            ep.add("action", action[i])
            if image is not None:
                ep.add("image", image[i])
            if depth is not None:
                ep.add("depth", depth[i])
            if prediction is not None:
                ep.add("prediction", prediction[i])
            if self._tap is not None and (frame := self._tap.frame(i)) is not None:
                ep.add("rgb", _jpeg(frame, self.jpeg_quality))
            if terminated[i] or truncated[i]:
                ep.finished = True
                ep.outcome = outcome(bool(data["success"][i]), collision_kind(data, i))
                if self.outcomes is not None:
                    full = self.max_episodes is not None and self._kept >= self.max_episodes
                    if full or ep.outcome.split("_")[0] not in self.outcomes:
                        del self._open[g]
                    else:
                        self._kept += 1

    def end(self) -> None:
        for g in sorted(self._open):
            if self._open[g].finished:
                self._send(self._open[g])
        if self.outcomes is None:
            self.episodes_recorded = self._base + (max(self._open) - self._base + 1 if self._open else 0)
        else:  # episode indices of this evaluate call, whichever were kept
            self.episodes_recorded = self._base + self._evaluated
        self._open.clear()
        if self._tap is not None:
            self._envs.set_render_hook(None)
            self._tap, self._envs = None, None

    # ---------------------------------------------------------------------------------------------- columns
    def _send(self, ep: _Episode) -> None:
        rec, t = self.rec, len(ep)
        start = self.steps_recorded
        self.steps_recorded += t
        idx = [rr.TimeColumn("step", sequence=np.arange(start, start + t)),
               rr.TimeColumn("episode", sequence=np.full(t, ep.index)),
               rr.TimeColumn("episode_step", sequence=np.arange(t))]
        first = [rr.TimeColumn("step", sequence=[start]), rr.TimeColumn("episode", sequence=[ep.index]),
                 rr.TimeColumn("episode_step", sequence=[0])]
        ends = [rr.TimeColumn("step", sequence=[start, start + t - 1]), rr.TimeColumn("episode", sequence=[ep.index] * 2),
                rr.TimeColumn("episode_step", sequence=[0, t - 1])]

        if "image" in ep.steps:
            views = ep.array("image").astype(np.uint8, copy=False)  # (T, views, H, W)
            fmt = rr.components.ImageFormat(width=views.shape[3], height=views.shape[2], color_model="L",
                                            channel_datatype="U8")
            for v in range(views.shape[1]):
                rec.send_columns(camera_entity(v, self.camera_views), indexes=idx, columns=rr.SegmentationImage.columns(
                    buffer=views[:, v].reshape(t, -1), format=[fmt] * t))
        if "depth" in ep.steps:  # the policy's depth image, cm (DEPTH_UNIT_MM): 100 levels a metre
            depths = ep.array("depth").astype(np.uint8, copy=False)
            fmt = rr.components.ImageFormat(width=depths.shape[3], height=depths.shape[2], color_model="L",
                                            channel_datatype="U8")
            for v in range(depths.shape[1]):
                rec.send_columns(camera_entity(v, self.camera_views).replace("segmentation", "depth"), indexes=idx,
                                 columns=rr.DepthImage.columns(buffer=depths[:, v].reshape(t, -1), format=[fmt] * t,
                                                               meter=[1000.0 / DEPTH_UNIT_MM] * t))
        if "rgb" in ep.steps and len(ep.steps["rgb"]) == t:
            rec.send_columns("/camera/rgb", indexes=idx,
                             columns=rr.EncodedImage.columns(blob=ep.steps["rgb"], media_type=["image/jpeg"] * t))

        segments = ep.array("arm_segments").astype(np.float32)  # (T, links, 2, 3)
        links = segments.shape[1]
        rec.send_columns("/world/arm", indexes=idx, columns=rr.LineStrips3D.columns(
            strips=segments.reshape(t * links, 2, 3), radii=np.tile(self.radii[:links], t)).partition([links] * t))
        tool, agent = ep.array("tcp_pos"), ep.array("agent_pos")
        rec.send_columns("/world/tool_point", indexes=idx, columns=rr.Points3D.columns(positions=tool))
        rec.send_columns("/world/agent", indexes=idx, columns=rr.Points3D.columns(positions=agent))
        rec.send_columns("/world/target", indexes=first, columns=rr.Points3D.columns(positions=ep.steps["target_pos"][:1]))
        self._send_obstacles(ep, first)
        for name, path in (("tool_point", tool), ("agent", agent)):
            rec.send_columns(f"/world/trajectory/{name}", indexes=first,
                             columns=rr.LineStrips3D.columns(strips=[path]))

        reward = ep.array("reward").astype(np.float64)
        scalars = {f"reward/{name}": (reward if key is None else ep.array(key)) for name, key in REWARD_TERMS.items()}
        scalars.update({f"distance/{name}": ep.array(key) for name, key in DISTANCES.items()})
        if "prediction" in ep.steps:
            label = ep.array("obstacle_label")  # (T, K * F)
            k = max(len(ep.steps["obstacle_shape"][0]), 1)
            prediction = ep.array("prediction").reshape(t, k, -1)
            centers = prediction[..., :3].reshape(t * k, 3)
            sizes = (np.abs(prediction[..., 3:6]).reshape(t * k, 3) if prediction.shape[-1] >= 6
                     else np.full((t * k, 3), self.obstacle_radius))
            rec.send_columns("/world/obstacle_predicted", indexes=idx, columns=rr.Ellipsoids3D.columns(
                centers=centers, half_sizes=sizes).partition([k] * t))
            error = np.linalg.norm(prediction[..., :3] - label.reshape(t, k, -1)[..., :3], axis=-1)  # (T, K)
            scalars["distance/obstacle_prediction_error"] = error.mean(-1)
        for name, values in scalars.items():
            rec.send_columns(f"/metrics/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=values.astype(np.float64)))
        rec.send_columns("/metrics/action", indexes=idx,
                         columns=rr.Scalars.columns(scalars=ep.array("action").reshape(-1)).partition([6] * t))

        level = {"success": rr.TextLogLevel.INFO, "timeout": rr.TextLogLevel.WARN}.get(ep.outcome, rr.TextLogLevel.ERROR)
        rec.send_columns("/events", indexes=ends, columns=rr.TextLog.columns(
            text=[f"episode {ep.index} (seed {ep.seed}): start",
                  f"episode {ep.index} (seed {ep.seed}): {ep.outcome} after {t} steps, return {reward.sum():.2f}"],
            level=[rr.TextLogLevel.INFO, level]))

    def _send_obstacles(self, ep: _Episode, first: list) -> None:
        """Every obstacle of the episode at its first step, with its shape and size: spheres as ellipsoids, boxes as
        boxes, capsules as upright capsules; an entity once logged is logged at every episode (empty: cleared)."""
        shape = np.asarray(ep.steps["obstacle_shape"][0]).reshape(-1)
        centre = np.asarray(ep.steps["obstacle_pos"][0], dtype=np.float32).reshape(-1, 3)[: len(shape)]
        half = np.asarray(ep.steps["obstacle_half_extents"][0], dtype=np.float32).reshape(-1, 3)
        self._shapes_seen |= {OBSTACLE_SHAPES[i] for i in shape}
        for name in OBSTACLE_SHAPES:
            if name not in self._shapes_seen:
                continue
            mine = shape == OBSTACLE_SHAPES.index(name)
            c, h, n = centre[mine], half[mine], int(mine.sum())
            colors, fill = [OBSTACLE_COLOR] * n, ["solid"] * n
            if name == "sphere":
                entity, columns = "/world/obstacle", rr.Ellipsoids3D.columns(centers=c, half_sizes=h, colors=colors,
                                                                             fill_mode=fill)
            elif name == "box":
                entity, columns = "/world/obstacle_box", rr.Boxes3D.columns(centers=c, half_sizes=h, colors=colors,
                                                                            fill_mode=fill)
            else:  # Rerun's capsule runs along +z from its translation: the lower end of the axis
                axis = h[:, 2] - h[:, 0]
                entity, columns = "/world/obstacle_capsule", rr.Capsules3D.columns(
                    lengths=2 * axis, radii=h[:, 0], translations=c - np.stack([0 * axis, 0 * axis, axis], 1),
                    colors=colors, fill_mode=fill)
            self.rec.send_columns(entity, indexes=first, columns=columns.partition([n]))

    # ---------------------------------------------------------------------------------------------- closing
    def close(self) -> None:
        if self._closed:
            return
        if self._open:
            self.end()
        self.rec.flush()
        self.rec.disconnect()
        self._closed = True

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
