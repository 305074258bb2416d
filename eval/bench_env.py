"""Environment throughput on this machine: steps/s with random actions, where a step's time goes, the render floor.

    python eval/bench_env.py [--steps 1000] [--repeats 3] [--json results/bench_env.json] [--parts-only]
                             [--baseline DIR]

Measures, in one run (so the ratios are comparable on a shared, noisy machine):
- Gen3ReachAvoid-v1 in one process, obs_mode "state" and the 64x64 "segmentation" camera (ManiSkill's observation
  dict, camera matrices included, as ``gym.make`` gives it; and through ``VisAvoidObservation``, the visual model's
  image + 23 values, as evaluate.py and a trained policy step it);
- the same through ``VisAvoidVecEnv`` with 2 worker processes, the visual and the scalar model, 1, 2, 4, 8 and 12
  environments per worker (training runs 4 a worker in dagger.py, 12-13 in td3.py), and the resident memory of one
  worker;
- the one-process and the 2 x 8 camera configurations once more with the other ``LP_NUM_THREADS`` (lavapipe's
  rasteriser threads: the workers' ``ms_visavoid.vector.RASTERIZER_THREADS`` against the alternative), and in one
  process with lavapipe's default;
- ManiSkill's PushCube-v1 at the same settings (pd_ee_delta_pose, 64x64 camera) as a reference;
- where the one-process camera step's time goes, in ms (render, physics, controller, task evaluation,
  observation, resets, other), timed around ManiSkill's and the task's methods (no profiler overhead);
- the render floor: a bare SAPIEN scene of the same primitives with one 64x64 camera, frames/s.
Every throughput configuration is sampled ``--repeats`` times, round-robin, each sample in a fresh process: the
figure is the median, and the range beside it says how much the machine moved during the run (how much it has:
docs/results.md, "Benchmarks"). Episode resets are inside the timed loops: they are
part of what a training run pays. ``--parts-only`` runs only the breakdown and the floor; ``--baseline DIR`` (a
source tree of an earlier version) also measures that version's breakdown in the same run, printed and saved
beside this one's.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import gymnasium as gym
import numpy as np
import torch
import tyro

import ms_visavoid  # noqa: F401
from ms_visavoid import vector
from ms_visavoid.eval.figures import command_line, save_figures
from ms_visavoid.spec import SPHERE_RADIUS
from ms_visavoid.task.wrappers import VisAvoidObservation
from ms_visavoid.tools.evaluation import git_commit
from ms_visavoid.vector import VisAvoidVecEnv

RASTERIZER_THREADS = getattr(vector, "RASTERIZER_THREADS", 1)  # an older tree (--baseline) had 1 and no constant


OTHER_RASTERIZER_THREADS = 1 if RASTERIZER_THREADS == 0 else 0
"""The ``LP_NUM_THREADS`` that the camera configurations are also measured with, for comparison."""


@dataclass
class Args:
    steps: int = 1000
    """timed steps per configuration and repeat (PushCube-v1, about 15x slower: a fifth of them)"""
    repeats: int = 3
    """samples of every configuration, taken round-robin (each in a fresh process); the median is the figure, the
    range says how noisy the machine was"""
    json_path: Annotated[Path, tyro.conf.arg(name="json")] = Path("results/bench_env.json")
    """where the results go"""
    parts_only: bool = False
    """only the step's breakdown and the render floor"""
    baseline: Path | None = None
    """a source tree of an earlier version (git archive <commit> | tar -x -C DIR): its step breakdown, measured in the
    same run, is printed and saved beside this one's"""


def run_single(env, steps: int, seed: int = 0) -> float:
    """Steps/s of one ManiSkill env (num_envs=1) with uniform random actions."""
    gen = torch.Generator().manual_seed(seed)
    env.reset(seed=seed)
    shape = env.action_space.shape

    def loop(n):
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(torch.rand(shape, generator=gen) * 2 - 1)
            if bool(terminated.any()) or bool(truncated.any()):
                env.reset()

    loop(20)
    start = time.perf_counter()
    loop(steps)
    return steps / (time.perf_counter() - start)


def run_vec(envs, steps: int, seed: int = 0) -> float:
    """Environment steps/s (all environments together) of a batched auto-resetting env."""
    gen = torch.Generator().manual_seed(seed)
    envs.reset(seed=seed)
    n = envs.num_envs
    for _ in range(10):
        envs.step(torch.rand(n, 6, generator=gen) * 2 - 1)
    iters = max(1, steps // n)
    start = time.perf_counter()
    for _ in range(iters):
        envs.step(torch.rand(n, 6, generator=gen) * 2 - 1)
    return iters * n / (time.perf_counter() - start)


def _push_cube_worker(seed: int):
    return gym.make("PushCube-v1", obs_mode="segmentation", control_mode="pd_ee_delta_pose", render_backend="cpu",
                    sensor_configs=dict(width=64, height=64))


def run_push_cube_async(steps: int, workers: int = 2) -> float:
    """PushCube-v1 with the camera in ``workers`` spawn processes (gymnasium AsyncVectorEnv), LP_NUM_THREADS=1."""
    os.environ["LP_NUM_THREADS"] = "1"
    try:
        envs = gym.vector.AsyncVectorEnv([lambda i=i: _PushCubeNumpy(i) for i in range(workers)], context="spawn")
    finally:
        del os.environ["LP_NUM_THREADS"]
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        envs.step(rng.uniform(-1, 1, (workers, 7)).astype(np.float32))
    iters = max(1, steps // workers)
    start = time.perf_counter()
    for _ in range(iters):
        envs.step(rng.uniform(-1, 1, (workers, 7)).astype(np.float32))
    rate = iters * workers / (time.perf_counter() - start)
    envs.close()
    return rate


class _PushCubeNumpy(gym.Wrapper):
    """PushCube-v1 (one CPU scene) with numpy in and out, as AsyncVectorEnv expects."""

    def __init__(self, seed: int):
        torch.set_num_threads(1)
        from mani_skill.utils.wrappers import CPUGymWrapper

        super().__init__(CPUGymWrapper(_push_cube_worker(seed)))


class PartTimer:
    """Wall time spent in named methods of one environment, each part's own time: a timed call nested in
    another is subtracted from it, and everything inside a reset counts as the reset."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self._open: list[list] = []  # [part, seconds of timed calls nested in it]

    def wrap(self, owner, method: str, part: str) -> None:
        """Time ``owner.method`` (an instance attribute shadowing the class's) as ``part``."""
        original = getattr(owner, method)

        def timed(*args, **kwargs):
            if any(p == "resets" for p, _ in self._open):
                return original(*args, **kwargs)
            self._open.append([part, 0.0])
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                _, nested = self._open.pop()
                self.seconds[part] += elapsed - nested
                if self._open:
                    self._open[-1][1] += elapsed

        setattr(owner, method, timed)


def step_parts(steps: int) -> dict[str, float]:
    """Milliseconds per one-process camera step, by part, and the steps/s of that same (timed) loop."""
    env = VisAvoidObservation(gym.make("Gen3ReachAvoid-v1", obs_mode="segmentation"), "visual")
    base, timer = env.unwrapped, PartTimer()
    parts = [
        (env, "reset", "resets"),
        (base, "_get_obs_sensor_data", "render (update_render, take_picture, get_picture)"),
        (base.scene, "step", "physics (5 PhysX sub-steps)"),
        (base.agent, "set_action", "controller (agent pose, IK, drive targets)"),
        (base, "evaluate", "task evaluation (collisions, reward terms)"),
        (base, "get_obs", "observation (state, sensor params, the wrapper)"),
        (env, "observation", "observation (state, sensor params, the wrapper)"),
    ]
    for owner, method, part in parts:
        timer.wrap(owner, method, part)
    start = time.perf_counter()
    rate = run_single(env, steps)
    total = time.perf_counter() - start
    env.close()
    # run_single's 20 warm-up steps are timed too: the shares are over everything the timer saw.
    ms = {part: 1000 * timer.seconds[part] / (steps + 20) for _, _, part in parts}
    ms["other (wrappers, ManiSkill's step, the loop)"] = 1000 * total / (steps + 20) - sum(ms.values())
    ms["total"] = 1000 * total / (steps + 20)
    return ms | {"steps/s (this loop, timers on)": rate}


def render_floor(frames: int, size: int = 64) -> float:
    """Frames/s of SAPIEN alone: the task's primitives (floor, four walls, a sphere, eight cylinders for the arm,
    one moved a frame) and one ``size`` x ``size`` camera with ManiSkill's minimal shader, update_render +
    take_picture + get_picture of the segmentation texture, as a camera step does."""
    import sapien
    from mani_skill.render.shaders import PREBUILT_SHADER_CONFIGS, set_shader_pack
    from mani_skill.utils import sapien_utils

    set_shader_pack(PREBUILT_SHADER_CONFIGS["minimal"])
    scene = sapien.Scene([sapien.physx.PhysxCpuSystem(), sapien.render.RenderSystem(sapien.Device("cpu"))])

    def body(pose, add_visual):
        builder = scene.create_actor_builder()
        add_visual(builder, sapien.render.RenderMaterial(base_color=[0.6, 0.6, 0.6, 1]))
        builder.initial_pose = pose
        return builder.build_kinematic()

    body(sapien.Pose([0, 0, -0.05]), lambda b, m: b.add_box_visual(half_size=[1, 1, 0.05], material=m))
    for half, p in [([0.025, 1, 1], [1.025, 0, 1]), ([0.025, 1, 1], [-1.025, 0, 1]),
                    ([1, 0.025, 1], [0, 1.025, 1]), ([1, 0.025, 1], [0, -1.025, 1])]:
        body(sapien.Pose(p), lambda b, m, half=half: b.add_box_visual(half_size=half, material=m))
    body(sapien.Pose([0.3, 0, 0.5]), lambda b, m: b.add_sphere_visual(radius=SPHERE_RADIUS, material=m))
    links = [body(sapien.Pose([0, 0, 0.1 * i]), lambda b, m: b.add_cylinder_visual(radius=0.04, half_length=0.08,
                                                                                    material=m)) for i in range(8)]
    camera = scene.add_camera("floor_camera", size, size, np.deg2rad(60), 0.01, 2.5)
    camera.entity.set_pose(sapien_utils.look_at(eye=[0, 0, 2.0], target=[0, 0, 0], up=[1, 0, 0]).sp)

    def frame(i):
        links[i % 8].set_pose(sapien.Pose([0.001 * (i % 100), 0, 0.1 * (i % 8)]))
        scene.update_render()
        camera.take_picture()
        camera.get_picture("PositionSegmentation")

    for i in range(20):
        frame(i)
    start = time.perf_counter()
    for i in range(frames):
        frame(i)
    return frames / (time.perf_counter() - start)


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` (MB), from /proc (Linux); None elsewhere."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def baseline_parts(source: Path, steps: int) -> dict[str, float]:
    """``step_parts`` of another version of the package (a source tree, e.g. ``git archive <commit>`` unpacked),
    measured by this script in a subprocess with that tree first on the path."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "parts.json"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(source.resolve()), os.environ.get("PYTHONPATH", "")]))
        subprocess.run([sys.executable, __file__, "--parts-only", "--steps", str(steps), "--json", str(out)],
                       env=env, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())["step_ms"]


def print_parts(parts: dict[str, float], floor: float, baseline: dict[str, float] | None = None) -> None:
    print("\nOne-process camera step, ms per step (timed around each part; resets included)"
          + (f", {'before':>8s} {'now':>7s}:" if baseline else ":"))
    for k, v in parts.items():
        digits = 1 if k.startswith("steps/s") else 2
        before = f"{baseline[k]:8.{digits}f} " if baseline else ""
        print(f"  {k:<55s} {before}{v:7.{digits}f}")
    render = parts["render (update_render, take_picture, get_picture)"]
    print(f"Render floor (SAPIEN alone, primitives, one 64x64 camera): {floor:.1f} frames/s = {1000 / floor:.2f} ms; "
          f"the step's render {render:.2f} ms, its whole {parts['total']:.2f} ms = {parts['total'] * floor / 1000:.2f}x "
          "the floor", flush=True)


def measure(spec: dict, steps: int) -> dict:
    """One configuration of ``configs()`` in this process: steps/s, and the resident memory of a worker (2 workers)."""
    torch.set_num_threads(1)
    if spec["kind"] == "single":
        kwargs = dict(control_mode="pd_ee_delta_pose", render_backend="cpu") if spec["task"] == "PushCube-v1" else {}
        if spec["task"] == "PushCube-v1" and spec["obs_mode"] != "state":
            kwargs["sensor_configs"] = dict(width=64, height=64)
        env = gym.make(spec["task"], obs_mode=spec["obs_mode"], **kwargs)
        if spec.get("model"):  # the project's observation, as evaluate.py and a trained policy see it
            env = VisAvoidObservation(env, spec["model"])
        try:
            return dict(rate=run_single(env, steps))
        finally:
            env.close()
    if spec["kind"] == "async":
        return dict(rate=run_push_cube_async(steps))
    envs = VisAvoidVecEnv(2 * spec["per_worker"], spec["model"], seed=0, num_workers=2,
                          rasterizer_threads=spec["rasterizer_threads"])
    try:
        return dict(rate=run_vec(envs, steps), rss_mb=rss_mb(envs.workers[0][1].pid))
    finally:
        envs.close()


def in_fresh_process(spec: dict, steps: int) -> dict:
    """``measure`` in a new spawn process with ``LP_NUM_THREADS`` = the spec's rasterizer threads (None: lavapipe's
    default, one thread per core), so every sample starts alike and the setting reaches SAPIEN before it loads."""
    saved = os.environ.pop("LP_NUM_THREADS", None)
    if spec.get("lp_num_threads") is not None:
        os.environ["LP_NUM_THREADS"] = str(spec["lp_num_threads"])
    try:
        with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
            return pool.submit(measure, spec, steps).result()
    finally:
        os.environ.pop("LP_NUM_THREADS", None)
        if saved is not None:
            os.environ["LP_NUM_THREADS"] = saved


def configs() -> list[dict]:
    """What one repeat measures: Gen3ReachAvoid-v1 in one process and through ``VisAvoidVecEnv`` on 2 workers, with
    the rasteriser threads the project's workers use (``RASTERIZER_THREADS``) and, for comparison, the other setting
    (and in one process lavapipe's default); PushCube-v1."""
    out = []
    for obs_mode in ("state", "segmentation"):
        out.append(dict(name=f"Gen3ReachAvoid-v1, 1 process, {obs_mode}", kind="single", task="Gen3ReachAvoid-v1",
                        obs_mode=obs_mode, lp_num_threads=RASTERIZER_THREADS))
    out.append(dict(name="Gen3ReachAvoid-v1, 1 process, segmentation, the visual observation (VisAvoidObservation)",
                    kind="single", task="Gen3ReachAvoid-v1", obs_mode="segmentation", model="visual",
                    lp_num_threads=RASTERIZER_THREADS))
    out.append(dict(name=f"Gen3ReachAvoid-v1, 1 process, segmentation, LP_NUM_THREADS={OTHER_RASTERIZER_THREADS}",
                    kind="single", task="Gen3ReachAvoid-v1", obs_mode="segmentation",
                    lp_num_threads=OTHER_RASTERIZER_THREADS))
    out.append(dict(name="Gen3ReachAvoid-v1, 1 process, segmentation, LP_NUM_THREADS unset (lavapipe's default)",
                    kind="single", task="Gen3ReachAvoid-v1", obs_mode="segmentation", lp_num_threads=None))
    for model, obs_mode in (("scalar", "state_dict"), ("visual", "segmentation")):
        for per_worker in (1, 2, 4, 8, 12):
            out.append(dict(name=f"Gen3ReachAvoid-v1, 2 workers x {per_worker} envs, {obs_mode}", kind="vec",
                            model=model, per_worker=per_worker, rasterizer_threads=RASTERIZER_THREADS))
    out.append(dict(name=f"Gen3ReachAvoid-v1, 2 workers x 8 envs, segmentation, LP_NUM_THREADS="
                         f"{OTHER_RASTERIZER_THREADS}", kind="vec", model="visual", per_worker=8,
                    rasterizer_threads=OTHER_RASTERIZER_THREADS))
    for obs_mode in ("state", "segmentation"):
        out.append(dict(name=f"PushCube-v1, 1 process, {obs_mode}", kind="single", task="PushCube-v1",
                        obs_mode=obs_mode, lp_num_threads=None, slow=True))  # as the reference figures
    out.append(dict(name="PushCube-v1, 2 workers x 1 env (AsyncVectorEnv), segmentation", kind="async", slow=True))
    return out


def main(args: Args) -> None:
    if args.steps < 50 or args.repeats < 1:
        raise ValueError(f"--steps must be >= 50 and --repeats >= 1, got {args.steps} and {args.repeats}")
    torch.set_num_threads(1)
    commit = git_commit()
    os.environ.setdefault("LP_NUM_THREADS", str(RASTERIZER_THREADS))  # the breakdown's and the floor's renderer
    before = baseline_parts(args.baseline, min(args.steps, 1000)) if args.baseline else None
    parts = step_parts(min(args.steps, 1000))
    floor = render_floor(args.steps)
    print_parts(parts, floor, before)
    render_floor_json = dict(frames_per_s=round(floor, 1), ms=round(1000 / floor, 3),
                             step_over_floor=round(parts["total"] * floor / 1000, 2))
    step_ms = {k: round(v, 3) for k, v in parts.items()}
    if args.parts_only:
        save_figures(args.json_path, dict(step_ms=step_ms, render_floor=render_floor_json), echo=False)
        return

    specs = configs()
    samples: dict[str, list[float]] = {spec["name"]: [] for spec in specs}
    memory: dict[str, list[float]] = defaultdict(list)
    for repeat in range(args.repeats):
        print(f"\nrepeat {repeat + 1} of {args.repeats}", flush=True)
        for spec in specs:
            result = in_fresh_process(spec, max(50, args.steps // 5) if spec.get("slow") else args.steps)
            samples[spec["name"]].append(result["rate"])
            if result.get("rss_mb") is not None:
                memory[f"one worker, {spec['per_worker']} {spec['model']} env(s)"].append(result["rss_mb"])
            print(f"  {spec['name']:<80s} {result['rate']:8.1f} steps/s", flush=True)

    summary = {name: dict(median=round(float(np.median(v)), 1), min=round(min(v), 1), max=round(max(v), 1),
                          samples=[round(x, 1) for x in v]) for name, v in samples.items()}
    push_cube = summary["PushCube-v1, 1 process, segmentation"]["median"]
    print(f"\nSteps/s, median of {args.repeats} (min - max), and in units of PushCube-v1's one-process camera step:")
    for name, s in summary.items():
        print(f"  {name:<80s} {s['median']:8.1f} ({s['min']:.1f} - {s['max']:.1f})  {s['median'] / push_cube:5.1f}x")
    print("\nResident memory of one worker (MB, median):")
    for k, v in memory.items():
        print(f"  {k:<55s} {np.median(v):7.0f}")
    print_parts(parts, floor, before)
    out = dict(
        steps_per_s={name: s["median"] for name, s in summary.items()},
        steps_per_s_samples=summary,
        repeats=args.repeats,
        step_ms=step_ms,
        step_ms_baseline=before,
        baseline=str(args.baseline) if args.baseline else None,
        render_floor=render_floor_json,
        rss_mb={k: round(float(np.median(v))) for k, v in memory.items()},
        machine=dict(cpus=os.cpu_count(), processor=platform.processor() or platform.machine(),
                     python=platform.python_version(), torch=torch.__version__,
                     lp_num_threads=os.environ.get("LP_NUM_THREADS"), rasterizer_threads=RASTERIZER_THREADS),
        git_commit=commit,
        command=command_line("eval/bench_env.py"),
    )
    save_figures(args.json_path, out, echo=False)


if __name__ == "__main__":
    mp.set_start_method("spawn", force=True)
    try:
        main(tyro.cli(Args, description=__doc__))
    except ValueError as e:  # bad input: say what was wrong, without a traceback
        raise SystemExit(f"eval/bench_env.py: error: {e}") from None
