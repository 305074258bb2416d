"""One evaluation path for every policy: random, naive, the expert, the modular baseline, or a trained TD3 checkpoint.

``evaluate(policy, envs, episodes)`` plays exactly ``episodes`` deterministic episodes on a
``VisAvoidVecEnv`` (or anything with its contract) and returns per-episode records and their
aggregates. Counting is ManiSkill-style fair: row i of the ``n`` rows counts its first
ceil((episodes - i) / n) episodes and ignores later ones, so with ``ms_visavoid.vector``'s seeding
(row i's k-th episode is seeded ``seed + i + k n``) the counted episodes are exactly those seeded
``seed .. seed + episodes - 1``, whatever the policy and whatever ``n``. Counting the first episodes
to finish would over-represent short ones.

A recorder (``ms_visavoid.tools.viz.EpisodeRecorder``, or anything with its four methods) sees every step
of the episodes it selects:

- ``begin(envs, policy, seed)`` once per ``evaluate`` call;
- ``select(episode) -> mask``: ``episode`` (N,) is the index (0 .. episodes - 1) of each row's
  current episode, -1 where the row's episode is not counted; the mask says which rows to record;
- ``record_step(rows, episode, obs, action, reward, info, prediction, done)`` after each step:
  ``obs`` the post-step observation (``info["final_observation"]``), ``info`` the pre-reset step
  info of every row (``info["final_info"]``), ``prediction`` the policy's obstacle estimate (N, 3)
  from the observation it acted on (None if it has no ``predict_obstacle``), ``done`` a dict of
  (N,) bool masks ``terminated``, ``truncated``;
- ``end()`` when the episodes are played.

Policies are callables ``obs -> (N, 6)`` actions; see ``ms_visavoid.policies``.
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from ms_visavoid.spec import match_obstacles, obstacle_pixels


class Recorder(Protocol):
    def begin(self, envs: Any, policy: Any, seed: int | None) -> None: ...

    def select(self, episode: np.ndarray) -> np.ndarray: ...

    def record_step(self, rows: np.ndarray, episode: np.ndarray, obs: Any, action: torch.Tensor, reward: torch.Tensor,
                    info: dict, prediction: torch.Tensor | None, done: dict[str, torch.Tensor]) -> None: ...

    def end(self) -> None: ...


def episode_quotas(episodes: int, num_envs: int) -> np.ndarray:
    """Episodes row i counts: ceil((episodes - i) / num_envs), 0 for rows past ``episodes``."""
    return np.array([len(range(i, episodes, num_envs)) for i in range(num_envs)], dtype=np.int64)


COLLISION_KINDS = ("obstacle", "workspace", "self")
"""What ended a failed episode (task info ``collision_{kind}``), checked in this order."""


OUTCOMES = ("success", *(f"collision_{kind}" for kind in COLLISION_KINDS), "timeout")
"""How an episode ends, the labels every report uses (evaluate's records, Rerun's events, compare, evaluate.py)."""


def collision_kind(final_info: dict[str, Any], i: int) -> str | None:
    """The first of COLLISION_KINDS that row ``i`` of the final info reports, or None."""
    for kind in COLLISION_KINDS:
        flags = final_info.get(f"collision_{kind}")
        if flags is not None and bool(flags[i]):
            return kind
    return None


def outcome(success: bool, collision: str | None) -> str:
    """One of OUTCOMES: "success", "collision_{kind}" (what the episode hit first), else "timeout"."""
    if success:
        return "success"
    return f"collision_{collision}" if collision else "timeout"


def record_outcome(record: dict[str, Any]) -> str:
    """The outcome of one of ``evaluate``'s episode records (also of records written before they held it)."""
    return record.get("outcome") or outcome(record["success"], record["collision"] if record["fail"] else None)


SCENE_KEYS = ("target_pos", "obstacle_pos")
"""The scene of an episode, fixed within it (m, sub-scene frame; the first obstacle's centre), kept in its record."""
PERCEPTION_KEYS = ("obstacle_error", "obstacle_error_xyz", "obstacle_error_each", "obstacle_pixels", "obstacle_hidden",
                   "obstacle_pixels_each", "obstacle_hidden_each")
"""Per-episode records of what the policy saw and estimated (see ``evaluate``), where the policy or observation has it."""


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Rates (fractions in [0, 1]) and means of a list of episode records, with the std where useful.

    ``collision_{kind}_rate``: episodes that ended in that kind of collision (an obstacle contact first);
    ``obstacle_error``, ``obstacle_error_xyz`` (per axis), ``obstacle_error_each`` (per obstacle), ``obstacle_pixels``,
    ``obstacle_hidden``, ``obstacle_pixels_each``, ``obstacle_hidden_each`` (per obstacle): the means of the records'
    own, where every record has one.
    """
    success, fail, timeout, ret, length = (np.array([r[k] for r in records], dtype=np.float64)
                                           for k in ("success", "fail", "timeout", "return", "length"))
    collisions = {f"collision_{kind}_rate": float(np.mean([r.get("collision") == kind for r in records]))
                  for kind in COLLISION_KINDS}
    out = {"success_rate": float(success.mean()), "fail_rate": float(fail.mean()), "timeout_rate": float(timeout.mean()),
           **collisions, "episodic_reward": float(ret.mean()), "episodic_reward_std": float(ret.std()),
           "episode_length": float(length.mean()), "episode_length_std": float(length.std()), "episodes": len(records)}
    for key in PERCEPTION_KEYS:
        if all(key in r for r in records):
            out[key] = np.mean([r[key] for r in records], axis=0).tolist()
    return out


def obstacle_position_error(prediction: torch.Tensor | None, info: dict) -> torch.Tensor | None:
    """(N, K, 3): an auxiliary head's estimate minus each obstacle's true centre, where ``prediction`` is the task's
    obstacle label (``info["obstacle_label"]``: K obstacles of F values each, the centre first), its obstacles matched
    to the true ones by the order of least summed squared distance (``spec.match_obstacles``: an estimate in another
    order than the label's counts as right); None where it is not (no prediction, or another width)."""
    label = info.get("obstacle_label", info.get("obstacle_pos"))
    if prediction is None or label is None or prediction.shape != label.shape or "obstacle_pos" not in info:
        return None
    true = info["obstacle_pos"].cpu().double()
    true = true[:, None] if true.ndim == 2 else true  # (N, K, 3)
    k = true.shape[1]
    estimate = prediction.cpu().double().reshape(len(true), k, -1)[..., :3]
    if k > 1:
        perm, _ = match_obstacles(estimate, true)
        estimate = torch.take_along_dim(estimate, perm[..., None], dim=1)
    return estimate - true


class _Sight:
    """Per row, sums over the episode's steps of what the policy's cameras showed: the obstacle class's pixels in the
    image it acted on (after any segmentation noise) and, where the environments give ``info["obstacle_visible_px"]``
    (the reset's and every step's, for the observation returned), each obstacle's own pixels (``evaluate``)."""

    def __init__(self, n: int, reset_info: dict):
        self.image = False  # whether the observations have an image (set by the first)
        self.pixels, self.hidden = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.int64)
        self.visible = reset_info.get("obstacle_visible_px")  # (n, K), of the observation the policy acts on next
        shape = self.visible.shape if self.visible is not None else (n, 0)
        self.pixels_each, self.hidden_each = torch.zeros(shape, dtype=torch.float64), torch.zeros(shape, dtype=torch.int64)

    def add(self, obs) -> None:
        """The observation the policy acts on this step."""
        self.image = isinstance(obs, dict) and "image" in obs
        if self.image:
            pixels = obstacle_pixels(obs["image"]).flatten(1).sum(1).cpu()
            self.pixels += pixels.double()
            self.hidden += pixels == 0
        if self.visible is not None:
            visible = self.visible.cpu()
            self.pixels_each += visible.double()
            self.hidden_each += visible == 0

    def next(self, info: dict) -> None:
        """The step's info: the visibility of the observation it returned (after any auto-reset)."""
        if self.visible is not None:
            self.visible = info["obstacle_visible_px"]

    def record(self, i: int, length: int, final: dict) -> dict[str, Any]:
        """Row ``i``'s episode (``length`` steps): its means, and the scene's obstacle shapes with its visibility."""
        out = {}
        if self.image:
            out.update(obstacle_pixels=float(self.pixels[i] / length), obstacle_hidden=float(self.hidden[i] / length))
        if self.visible is not None:
            out.update(obstacle_pixels_each=(self.pixels_each[i] / length).tolist(),
                       obstacle_hidden_each=(self.hidden_each[i].double() / length).tolist(),
                       obstacle_shape=final["obstacle_shape"][i].tolist())
        return out

    def clear(self, done: torch.Tensor) -> None:
        self.pixels[done], self.hidden[done], self.pixels_each[done], self.hidden_each[done] = 0.0, 0, 0.0, 0


@torch.no_grad()
def evaluate(policy, envs, episodes: int, recorder: Recorder | None = None, seed: int | None = None) -> dict[str, Any]:
    """Play ``episodes`` episodes of ``policy`` on ``envs`` (reset with ``seed``; None: the env's own), each counted once.

    Returns ``summarize``'s aggregates plus ``records``: one dict per episode, in seed order, with ``episode``
    (0-based index), ``seed``, ``success``, ``fail``, ``timeout`` (truncated without success or failure),
    ``collision``, ``return``, ``length`` and, where the task reports them, the scene's ``target_pos`` and
    ``obstacle_pos`` (lists of 3, m); for a policy with ``predict_obstacle``, also ``obstacle_error``: the
    mean over the episode's steps of the distance (m) between its estimate and the obstacle's centre (with several
    obstacles, averaged over them; the estimates matched to the obstacles, ``obstacle_position_error``),
    ``obstacle_error_each``: that distance per obstacle (K values, in the label's order: nearest to the start tool point
    first), and ``obstacle_error_xyz``: the mean absolute error (m) along x, y and z (z is the
    camera's depth axis); for image
    observations, also ``obstacle_pixels``: the obstacle's pixels in the image the policy acted on, averaged over
    the episode's steps, and ``obstacle_hidden``: the fraction of those steps where none showed (the sphere
    out of the picture or behind the arm); where the environments give ``info["obstacle_visible_px"]`` (the visual
    observation: each obstacle's pixels in the image, before any segmentation noise), also ``obstacle_pixels_each`` and
    ``obstacle_hidden_each`` (K values, obstacles in ``info["obstacle_pos"]``'s order): the same per obstacle, over
    all of the policy's cameras, and the scene's ``obstacle_shape`` (K indices of ``spec.OBSTACLE_SHAPES``). The
    policy should be deterministic (no exploration noise).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    n = envs.num_envs
    quota = episode_quotas(episodes, n)
    counted = np.zeros(n, dtype=np.int64)
    returns, lengths = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.int64)
    axis_errors = torch.zeros(n, 3, dtype=torch.float64)
    each_errors = None  # (n, K): each obstacle's summed distance; from the first scored step
    records: list[dict[str, Any] | None] = [None] * episodes
    predict = getattr(policy, "predict_obstacle", None)
    rows = np.arange(n)
    obs, info = envs.reset(seed=seed)
    sight = _Sight(n, info)
    base_seed = int(envs.seed)
    if recorder is not None:
        recorder.begin(envs, policy, base_seed)
    try:
        while (counted < quota).any():
            episode = np.where(counted < quota, rows + counted * n, -1)
            recorded = recorder.select(episode) if recorder is not None else None
            action = policy(obs)
            prediction = predict(obs) if predict is not None else None
            sight.add(obs)
            obs, reward, terminated, truncated, info = envs.step(action)
            sight.next(info)
            returns += reward.cpu().double()
            lengths += 1
            terminated, truncated = terminated.cpu().bool(), truncated.cpu().bool()
            ended = (terminated | truncated).numpy()
            final = info["final_info"]
            error = obstacle_position_error(prediction, final)
            scored = error is not None
            if scored:  # the obstacles do not move within an episode: the step's own are the ones seen
                distance = torch.linalg.norm(error, dim=-1)  # (n, K)
                each_errors = distance if each_errors is None else each_errors + distance
                axis_errors += error.abs().mean(-2)
            if recorded is not None and recorded.any():
                recorder.record_step(recorded, episode, info["final_observation"], action, reward, final, prediction,
                                     {"terminated": terminated, "truncated": truncated})
            for i in np.flatnonzero(ended & (counted < quota)):
                j, kind = int(episode[i]), collision_kind(final, i)
                env_seed = final.get("episode_seed")
                records[j] = {"episode": j, "seed": int(env_seed[i]) if env_seed is not None else base_seed + j,
                              "success": bool(final["success"][i]), "fail": bool(final["fail"][i]),
                              "timeout": bool(truncated[i] & ~terminated[i]),
                              "collision": kind, "outcome": outcome(bool(final["success"][i]), kind),
                              "return": float(returns[i]), "length": int(lengths[i]),
                              **{key: final[key][i].tolist() for key in SCENE_KEYS if key in final}}
                if scored:
                    each = each_errors[i] / lengths[i]
                    records[j]["obstacle_error"] = float(each.mean())
                    records[j]["obstacle_error_xyz"] = (axis_errors[i] / lengths[i]).tolist()
                    records[j]["obstacle_error_each"] = each.tolist()
                records[j].update(sight.record(i, int(lengths[i]), final))
                counted[i] += 1
            done = torch.from_numpy(ended)
            returns[done], lengths[done], axis_errors[done] = 0.0, 0, 0.0
            if each_errors is not None:
                each_errors[done] = 0.0
            sight.clear(done)
    finally:
        if recorder is not None:
            recorder.end()
    return {**summarize(records), "records": records}


def git_commit(repo: Path | None = None) -> str:
    """The commit of the source checkout (``+dirty`` if tracked files have uncommitted changes), or "unknown".

    Recorded by eval/evaluate.py and baselines/td3.py beside every result; call it when the run starts.
    """
    repo = Path(__file__).resolve().parents[1] if repo is None else repo
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo, capture_output=True,
                               text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if head.returncode != 0 or not head.stdout.strip():
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def mean_std(values: list) -> dict[str, Any]:
    """Mean and (population) std of per-seed values (numbers, or equal-length lists: per element); NaN if empty."""
    if not values:
        return {"mean": math.nan, "std": math.nan}
    a = np.asarray(values, dtype=np.float64)
    return {"mean": a.mean(0).tolist(), "std": a.std(0).tolist()}
