"""Many Gen3ReachAvoid environments as one batched, auto-resetting ``gymnasium.vector.VectorEnv``.

ManiSkill refuses ``num_envs > 1`` on its CPU physics backend, so on CPUs the batch is made of
single-scene environments, several per worker process (``num_workers`` is independent of
``num_envs``); on a GPU it is one ManiSkill environment with ``num_envs`` sub-scenes. Both paths
return the same thing: torch tensors batched over all environments, in the observation layout of
``VisAvoidObservation``.

Auto-reset: when row i ends, the returned observation is the first of its next episode, and
``info["final_observation"]`` / ``info["final_info"]`` hold that step's observation and task info
for every row (meaningful where ``terminated | truncated``). ``info["obstacle_pos"]`` and
``info["obstacle_label"]`` are always those of the returned observation (the label: the auxiliary head's target;
the obstacle's position for the dissertation's task), and so is the visual observation's ``info["obstacle_visible_px"]``
(each obstacle's pixels in the returned image, ``VisAvoidObservation``).

Any registered variant (``env_id``, ``ms_visavoid.spec.VARIANTS``) batches the same way; the observation space is
the task's own (``VisAvoidObservation.single_observation_space``: more camera views, a longer scalar label). For a
task with an ``obstacle_size_range`` every full ``reset`` reconfigures the scenes, so that row i's obstacle sizes are
drawn from its own first seed, the same on either backend (see the task's docstring); with
``obstacle_size_per_episode=True`` (CPU) every reset draws them from its own seed and nothing is reconfigured.

The info of every row is the task's step info, the keys of ``ms_visavoid.task.INFO_SCHEMA``, plus
``episode_return``, ``episode_length``, ``episode_seed`` and ``timeout`` in ``final_info``. In-process
environments take a render hook (``set_render_hook``), called after each physics step before the
auto-reset: Rerun review's render camera.

Stepping without waiting: ``step_async(action)`` sends the step to the workers and returns; ``step_wait()`` returns
its result (``step`` is the two in a row), so a learner can update while the workers step (td3.py ``--overlap``).

Seeds: the k-th episode of row i is reset with seed ``seed + i + k * num_envs`` (CPU), so a run is
reproducible and the episodes with seeds ``seed .. seed + E - 1`` are each played exactly once
(ManiSkill-style fair evaluation; see ``eval/evaluate.py``).

Scene replay (CPU): after ``set_replay_scenes(seeds, p)`` a row that ends plays, with probability p, one of those
seeds' scenes again instead of its next fresh seed (which it then skips): a learner's failed scenes, replayed
(td3.py ``--replay-failed-scenes``). The draw is a function of the skipped fresh seed, so it is the same with or
without workers; ``final_info["episode_seed"]`` is always the seed the episode was reset with. On a variant whose
obstacle sizes belong to the row (an ``obstacle_size_range`` without ``obstacle_size_per_episode``) a replayed seed
gives its positions with the replaying row's sizes; with per-episode sizes it is the whole scene again.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ms_visavoid.arrays import to_numpy, to_torch
from ms_visavoid.spec import TASK_ID
from ms_visavoid.task import INFO_KEYS
from ms_visavoid.vector.shared_batch import SharedBatch

RASTERIZER_THREADS = 0
"""``LP_NUM_THREADS`` of a CPU worker: lavapipe's rasteriser threads (0: it rasterises in the calling thread). By default
lavapipe starts one per core in every process and the workers fight over the cores. A 64x64 frame is too small to
share out, and handing it to a thread can only add latency; the measurements against one thread a worker
(``eval/bench_env.py``): docs/results.md, "Benchmarks" ("Rasteriser threads")."""


def use_gpu(sim_backend: str) -> bool:
    return sim_backend in ("physx_cuda", "gpu", "cuda") or (sim_backend == "auto" and torch.cuda.is_available())


def make_task(model: str, num_envs: int = 1, task_kwargs: dict | None = None, sim_backend: str = "auto",
              env_id: str = TASK_ID) -> gym.Env:
    """One ``env_id`` (``Gen3ReachAvoid-v1`` or a variant) wrapped in ``VisAvoidObservation(model)``."""
    import ms_visavoid  # noqa: F401  (registers the task)
    from ms_visavoid.spec import REQUIRED_OBS_MODE, TaskConfig, task_config
    from ms_visavoid.task.wrappers import VisAvoidObservation

    if model not in REQUIRED_OBS_MODE:
        raise ValueError(f"model must be 'visual' or 'scalar', got {model!r}")
    kwargs = dict(task_kwargs or {})
    for fixed in ("obs_mode", "num_envs"):
        if fixed in kwargs:
            raise ValueError(f"task_kwargs may not set {fixed!r}: it follows from model / num_envs")
    backend = "physx_cuda" if use_gpu(sim_backend) else "physx_cpu"
    own, _ = TaskConfig.partition(kwargs)  # the task's arguments given here override the variant's
    obs_mode = task_config(env_id, **own).obs_mode(model)
    env = gym.make(env_id, num_envs=num_envs, obs_mode=obs_mode, sim_backend=backend, **kwargs)
    return VisAvoidObservation(env, model)


# ---------------------------------------------------------------------------- batching helpers
def _rows(obs, idx):
    return {k: v[idx] for k, v in obs.items()} if isinstance(obs, dict) else obs[idx]


def _set_rows(obs, idx, new):
    if isinstance(obs, dict):
        for k in obs:
            obs[k][idx] = new[k]
    else:
        obs[idx] = new


def _cat(parts):
    if len(parts) == 1:  # one environment (or worker): its fresh tensors as they are, no copy
        return parts[0]
    if isinstance(parts[0], dict):
        return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    return torch.cat(parts)


def _clone(obs):
    return {k: v.clone() for k, v in obs.items()} if isinstance(obs, dict) else obs.clone()


class EnvGroup:
    """Environments stepped in this process with auto-reset: ``n`` CPU scenes, or one GPU env of ``n`` sub-scenes."""

    def __init__(self, model: str, n: int, task_kwargs: dict | None = None, sim_backend: str = "auto",
                 env_id: str = TASK_ID):
        self.n = n
        self.gpu = use_gpu(sim_backend)
        self.envs = [make_task(model, n, task_kwargs, sim_backend, env_id)] if self.gpu else [
            make_task(model, 1, task_kwargs, sim_backend, env_id) for _ in range(n)
        ]
        self.device = self.envs[0].unwrapped.device
        self.single_observation_space = self.envs[0].single_observation_space
        config = self.envs[0].unwrapped.config
        self.reset_options = dict(reconfigure=True) if config.obstacle_size_range is not None \
            and not config.sizes_per_episode else None
        """Options of a full reset: a reconfiguration where the obstacle sizes are drawn (from each row's seed)."""
        self.seeds = np.zeros(n, dtype=np.int64)
        """each row's episode seed (a fresh one, or a replayed scene's)"""
        self.fresh = np.zeros(n, dtype=np.int64)
        """each row's place in its fresh schedule (seed + i + k * stride)"""
        self.stride = n
        self.replay_seeds = np.zeros(0, dtype=np.int64)
        self.replay_probability = 0.0
        self.returns = torch.zeros(n, device=self.device)
        self.lengths = torch.zeros(n, dtype=torch.int64, device=self.device)
        self.render_hook: Callable[[int, gym.Env], None] | None = None
        """Called as ``render_hook(k, env)`` right after env ``k``'s physics step, before any auto-reset (Rerun's
        render camera); ``k`` indexes ``envs`` (one CPU scene each, or the single GPU env of all rows)."""

    def reset(self, seeds, stride: int | None = None):
        self.seeds = np.asarray(seeds, dtype=np.int64).copy()
        self.fresh = self.seeds.copy()
        self.stride = stride or self.n
        self.returns.zero_()
        self.lengths.zero_()
        if self.gpu:
            obs, info = self.envs[0].reset(seed=[int(s) for s in self.seeds], options=self.reset_options)
            return obs, self._info(info)
        results = [env.reset(seed=int(s), options=self.reset_options) for env, s in zip(self.envs, self.seeds, strict=True)]
        return _cat([r[0] for r in results]), self._info_cat([r[1] for r in results])

    def set_replay_scenes(self, seeds, probability: float) -> None:
        """Where a row ends, its next episode replays one of ``seeds`` with ``probability`` (module docstring)."""
        if self.gpu and probability > 0 and len(seeds):
            raise ValueError("scene replay needs the CPU backend: on a GPU the sub-scenes' later episodes are drawn "
                             "by the batch's own generator, not from per-row seeds")
        self.replay_seeds = np.asarray(seeds, dtype=np.int64).reshape(-1).copy()
        self.replay_probability = float(probability)

    def _next_seed(self, row: int) -> int:
        """Row ``row``'s next episode seed: its next fresh seed, or (scene replay) a replayed scene's."""
        self.fresh[row] += self.stride
        fresh = int(self.fresh[row])
        if self.replay_probability > 0 and len(self.replay_seeds):
            draw, pick = np.random.default_rng(fresh).random(2)
            if draw < self.replay_probability:
                return int(self.replay_seeds[int(pick * len(self.replay_seeds))])
        return fresh

    @staticmethod
    def _info(info: dict) -> dict:
        return {k: info[k] for k in (*INFO_KEYS, *VIEW_KEYS) if k in info}

    def _info_cat(self, infos: list[dict]) -> dict:
        return {k: _cat([i[k] for i in infos]) for k in self._info(infos[0])}

    def step(self, action: torch.Tensor):
        action = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        if self.gpu:
            obs, reward, terminated, truncated, info = self.envs[0].step(action)
            if self.render_hook is not None:
                self.render_hook(0, self.envs[0])
            info = self._info(info)
        else:
            results = []
            for i, env in enumerate(self.envs):
                results.append(env.step(action[i : i + 1]))
                if self.render_hook is not None:
                    self.render_hook(i, env)
            obs = _cat([r[0] for r in results])
            reward, terminated, truncated = (torch.cat([torch.as_tensor(r[k]).reshape(1) for r in results]) for k in (1, 2, 3))
            info = self._info_cat([r[4] for r in results])
        reward = reward.float()
        terminated, truncated = terminated.bool(), truncated.bool()
        self.returns += reward
        self.lengths += 1
        done = terminated | truncated
        final_info = dict(info, episode_return=self.returns.clone(), episode_length=self.lengths.clone(),
                          episode_seed=torch.as_tensor(self.seeds.copy()), timeout=truncated & ~terminated)
        final_obs = _clone(obs)
        labels = {k: info[k].clone() for k in (*LABEL_KEYS, *VIEW_KEYS) if k in info}
        if done.any():
            idx = done.nonzero().flatten()
            for i in idx.tolist():
                self.seeds[i] = self._next_seed(i)
            if self.gpu:
                new_obs, new_info = self.envs[0].reset(options=dict(env_idx=idx))
                _set_rows(obs, idx, _rows(new_obs, idx))
                for k in labels:
                    labels[k][idx] = new_info[k][idx]
            else:
                for i in idx.tolist():
                    new_obs, new_info = self.envs[i].reset(seed=int(self.seeds[i]))
                    _set_rows(obs, i, _rows(new_obs, 0))
                    for k in labels:
                        labels[k][i] = new_info[k][0]
            self.returns[idx] = 0
            self.lengths[idx] = 0
        info = dict(final_observation=final_obs, final_info=final_info, **labels)
        return obs, reward, terminated, truncated, info

    def close(self):
        for env in self.envs:
            env.close()


LABEL_KEYS = ("obstacle_pos", "obstacle_label")
"""The info keys that the batch's top-level info gives for the returned observation (after any auto-reset)."""
VIEW_KEYS = ("obstacle_visible_px",)
"""Info keys of the observation wrapper (the visual one's), batched where the environments give them: in the reset's
info, in ``final_info`` and, for the returned observation, at the top level like ``LABEL_KEYS``."""


def _worker(conn, model: str, n: int, task_kwargs: dict | None, threads: int, env_id: str = TASK_ID):
    # Ctrl-C reaches the whole process group; the parent handles it and closes the workers, so a worker ignores it
    # rather than print a KeyboardInterrupt traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    try:
        group = EnvGroup(model, n, task_kwargs, "physx_cpu", env_id)
        conn.send(("ok", group.single_observation_space))
    except Exception as e:  # report construction errors to the parent, whole
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    shared: dict[str, tuple[SharedBatch, int]] = {}  # command -> where its replies go, and this worker's first row
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, ConnectionError):  # the parent is gone (killed): nothing to report to, exit quietly
            group.close()
            return
        try:
            if cmd == "step":
                out = group.step(torch.from_numpy(arg))
            elif cmd == "reset":
                out = group.reset(*arg)
            elif cmd == "replay":
                out = group.set_replay_scenes(*arg)
            elif cmd == "share":
                command, spec, buffer, start = arg
                shared[command] = (SharedBatch(spec, buffer), start)
                out = None
            elif cmd == "close":
                group.close()
                conn.send(("ok", None))
                return
            if cmd in shared:
                batch, start = shared[cmd]
                batch.write(out, start)
                out = None
            # Tensors must not cross the pipe as tensors: torch pickles them as shared-memory handles, which
            # costs milliseconds per message on this path. The first reply of a kind goes as numpy arrays.
            conn.send(("ok", to_numpy(out)))
        except Exception as e:
            conn.send(("error", f"{type(e).__name__}: {e}"))


class VisAvoidVecEnv(gym.vector.VectorEnv):
    """``num_envs`` environments as one batch (a ``gymnasium.vector.VectorEnv`` of torch tensors, auto-resetting in
    the same step); see the module docstring for the contract."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, model: str, seed: int = 0, num_workers: int = 0,
                 task_kwargs: dict | None = None, sim_backend: str = "auto", worker_threads: int = 1,
                 env_id: str = TASK_ID, rasterizer_threads: int = RASTERIZER_THREADS):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.num_envs, self.model, self.seed, self.env_id = num_envs, model, seed, env_id
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.gpu = use_gpu(sim_backend)
        self.workers: list[tuple[Any, Any, int]] = []
        self.shared: dict[str, SharedBatch] = {}
        """Where the workers put their replies, by command (``_gather``)."""
        self._pending: Any = None
        """The step sent by ``step_async`` and not yet collected by ``step_wait``."""
        self.local: EnvGroup | None = None
        if self.gpu or num_workers == 0:
            self.local = EnvGroup(model, num_envs, task_kwargs, sim_backend, env_id)
            self.device = self.local.device
            self.single_observation_space = self.local.single_observation_space
        else:
            self.device = torch.device("cpu")
            ctx = mp.get_context("spawn")
            # RASTERIZER_THREADS, set before the child imports SAPIEN.
            saved = os.environ.get("LP_NUM_THREADS")
            os.environ["LP_NUM_THREADS"] = str(rasterizer_threads)
            counts = np.diff(np.linspace(0, num_envs, min(num_workers, num_envs) + 1).round().astype(int))
            for count in counts:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, model, int(count), task_kwargs, worker_threads, env_id),
                                   daemon=True)
                proc.start()
                child.close()  # so that a dead worker reads as EOF here instead of a hang
                self.workers.append((parent, proc, int(count)))
            if saved is None:
                del os.environ["LP_NUM_THREADS"]
            else:
                os.environ["LP_NUM_THREADS"] = saved
            spaces = [self._receive(parent) for parent, _, _ in self.workers]
            self.single_observation_space = spaces[0]  # the task's own (every worker makes the same task)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)

    def set_render_hook(self, hook: Callable[[int, gym.Env], None] | None) -> None:
        """``EnvGroup.render_hook`` of in-process environments (``num_workers=0`` or a GPU); None removes it."""
        if self.local is None:
            raise ValueError("a render hook needs the environments in this process: make them with num_workers=0")
        self.local.render_hook = hook

    def _send(self, conn, cmd: str, arg) -> None:
        try:
            conn.send((cmd, arg))
        except (BrokenPipeError, ConnectionError):
            self._worker_exited()

    def _receive(self, conn):
        try:
            status, payload = conn.recv()
        except (EOFError, ConnectionError):
            self._worker_exited()
        if status != "ok":
            self.close()
            raise RuntimeError(f"environment worker failed: {payload}")
        return payload

    def _worker_exited(self):
        procs = [proc for _, proc, _ in self.workers]
        self.close()  # joins every worker: their exit codes are final
        raise RuntimeError(
            f"an environment worker process exited (the workers' exit codes: {[p.exitcode for p in procs]}; a "
            "negative code is the signal that ended one, e.g. -9 from the out-of-memory killer). Its own traceback, "
            "if any, is printed above. Workers use "
            "the 'spawn' start method, so the script that makes them must guard its entry point with "
            "`if __name__ == \"__main__\":`."
        ) from None

    def reset(self, seed: int | None = None, options: dict | None = None):
        if self._pending is not None:
            raise RuntimeError("reset while a step_async is in flight: call step_wait first")
        if options:
            raise ValueError(f"VisAvoidVecEnv.reset takes no options (got {sorted(options)}): scenes come from the seeds")
        if seed is not None:
            self.seed = seed
        seeds = self.seed + np.arange(self.num_envs)
        if self.local:
            return self.local.reset(seeds, self.num_envs)
        start = 0
        for conn, _, count in self.workers:
            self._send(conn, "reset", (seeds[start : start + count], self.num_envs))
            start += count
        return self._gather("reset")

    def set_replay_scenes(self, seeds, probability: float) -> None:
        """Scene replay (module docstring): from now on a row that ends replays one of ``seeds`` (episode seeds of
        earlier episodes) with ``probability``, else plays its next fresh seed; an empty list or 0 turns it off."""
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"the replay probability must be in [0, 1], got {probability}")
        seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
        if self.local:
            self.local.set_replay_scenes(seeds, probability)
            return
        for conn, _, _ in self.workers:
            self._send(conn, "replay", (seeds, probability))
        for conn, _, _ in self.workers:
            self._receive(conn)

    def _gather(self, cmd: str):
        """The workers' replies to ``cmd`` (already sent to every worker) as one batch of tensors. The first reply of
        each kind crosses the pipe pickled and lays out a ``SharedBatch`` for it; the workers write the later ones
        there and send only a short message."""
        replies = [self._receive(conn) for conn, _, _ in self.workers]
        batch = self.shared.get(cmd)
        if batch is None:
            batch = self.shared[cmd] = SharedBatch.like([to_torch(reply) for reply in replies])
            start = 0
            for conn, _, count in self.workers:
                self._send(conn, "share", (cmd, batch.spec, batch.buffer, start))
                start += count
            for conn, _, _ in self.workers:
                self._receive(conn)
        return batch.read()

    def step(self, action):
        self.step_async(action)
        return self.step_wait()

    def step_async(self, action) -> None:
        """Send ``action`` to the workers and return at once: they step while this process works (e.g. a learner's
        updates); ``step_wait`` returns what ``step`` would have. In this process (``num_workers=0``) the step runs in
        ``step_wait``."""
        if self._pending is not None:
            raise RuntimeError("step_async was called twice without step_wait: collect the first step's result first")
        if self.local:
            self._pending = action
            return
        action = np.asarray(torch.as_tensor(action, dtype=torch.float32).cpu().numpy())
        if action.shape != (self.num_envs, 6):
            raise ValueError(f"action must have shape ({self.num_envs}, 6), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("the action has NaN or infinite values; nothing was applied")
        start = 0
        for conn, _, count in self.workers:
            self._send(conn, "step", action[start : start + count])
            start += count
        self._pending = True

    def step_wait(self):
        """The result of the step ``step_async`` sent: (obs, reward, terminated, truncated, info)."""
        if self._pending is None:
            raise RuntimeError("step_wait without step_async: send an action first")
        pending, self._pending = self._pending, None
        if self.local:
            return self.local.step(pending)
        return self._gather("step")

    def close_extras(self, **kwargs):
        if self.local:
            self.local.close()
            self.local = None
        for conn, proc, _ in self.workers:
            try:
                conn.send(("close", None))
                conn.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self.workers = []

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def make_vec_env(num_envs: int, model: str, seed: int = 0, num_workers: int = 0,
                 task_kwargs: dict | None = None, sim_backend: str = "auto", env_id: str = TASK_ID) -> VisAvoidVecEnv:
    """``num_envs`` auto-resetting environments of ``env_id`` (``Gen3ReachAvoid-v1`` or a variant): in ``num_workers``
    CPU processes (0: this one), or one GPU scene."""
    return VisAvoidVecEnv(num_envs, model, seed, num_workers, task_kwargs, sim_backend, env_id=env_id)
