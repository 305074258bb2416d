"""VisAvoidVecEnv: batched, auto-resetting, the same from worker processes as in-process."""

import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import pytest
import torch

from ms_visavoid.policies import NaivePolicy
from ms_visavoid.spec import single_observation_space
from ms_visavoid.task import INFO_KEYS
from ms_visavoid.vector import make_vec_env
from ms_visavoid.vector.shared_batch import leaves


def rollout(envs, steps=60, seed=7):
    obs, info = envs.reset(seed=seed)
    policy = NaivePolicy(envs.model)
    trace, ends = [], []
    for t in range(steps):
        if t % 2:  # step_async / step_wait (what td3.py --overlap uses) on every other step: the same step
            envs.step_async(policy(obs))
            obs, reward, terminated, truncated, info = envs.step_wait()
        else:
            obs, reward, terminated, truncated, info = envs.step(policy(obs))
        trace.append(reward.clone())
        done = terminated | truncated
        for i in done.nonzero().flatten().tolist():
            fi = info["final_info"]
            ends.append((i, int(fi["episode_seed"][i]), int(fi["episode_length"][i]), bool(fi["success"][i])))
    return obs, torch.stack(trace), ends, info


@pytest.mark.parametrize("model", [pytest.param("visual", marks=pytest.mark.slow), "scalar"])
def test_workers_match_in_process(model):
    local = make_vec_env(3, model, seed=7, num_workers=0)
    obs_a, trace_a, ends_a, info_a = rollout(local)
    local.close()
    workers = make_vec_env(3, model, seed=7, num_workers=2)
    obs_b, trace_b, ends_b, info_b = rollout(workers)
    workers.close()
    torch.testing.assert_close(trace_a, trace_b)
    assert ends_a == ends_b and len(ends_a) > 0
    # the last step's whole info (read from the workers' shared batch) as in-process, dtypes included
    assert info_a.keys() == info_b.keys() and info_a["final_info"].keys() == info_b["final_info"].keys()
    for a, b in zip(leaves(info_a), leaves(info_b), strict=True):
        assert a.dtype == b.dtype
        torch.testing.assert_close(a, b)
    if model == "visual":
        assert obs_b["image"].shape == (3, 1, 64, 64) and obs_b["image"].dtype == torch.uint8
        assert obs_b["state"].shape == (3, 23) and obs_b["state"].dtype == torch.float32
        torch.testing.assert_close(obs_a["image"], obs_b["image"])
    else:
        assert obs_b.shape == (3, 26)
        # after an auto-reset the obstacle label belongs to the new episode's observation
        torch.testing.assert_close(info_b["obstacle_pos"], obs_b[:, :3])
    assert trace_b.dtype == torch.float32
    # a gymnasium VectorEnv whose spaces are set with or without workers, and hold what it returns
    for envs, obs in ((local, obs_a), (workers, obs_b)):
        assert isinstance(envs, gym.vector.VectorEnv)
        assert envs.single_observation_space == single_observation_space(model)
        assert envs.single_action_space.shape == (6,) and envs.action_space.shape == (3, 6)
        as_numpy = {k: v.numpy() for k, v in obs.items()} if isinstance(obs, dict) else obs.numpy()
        assert envs.observation_space.contains(as_numpy)
    assert workers.closed
    with pytest.raises(RuntimeError, match="step_async"):
        local.step_wait()


def test_the_batch_carries_the_task_info_schema():
    """The task declares its info keys once (task.INFO_SCHEMA); the batch carries exactly those, and the task's own
    step info has every one of them."""
    envs = make_vec_env(2, "scalar", seed=0, num_workers=0)
    envs.reset()
    _, _, _, _, info = envs.step(torch.zeros(2, 6))
    task_info = envs.local.envs[0].unwrapped.get_info()
    envs.close()
    assert set(INFO_KEYS) <= set(task_info)
    assert set(info["final_info"]) == set(INFO_KEYS) | {"episode_return", "episode_length", "episode_seed", "timeout"}


def test_auto_reset_seeds_follow_the_schedule():
    envs = make_vec_env(2, "scalar", seed=100, num_workers=0)
    _, _, ends, info = rollout(envs, steps=120, seed=100)
    envs.close()
    for row, seed, _, _ in ends:
        assert (seed - 100 - row) % 2 == 0  # row i plays seeds 100 + i, 100 + i + 2, ...
    seeds_row0 = [s for r, s, _, _ in ends if r == 0]
    assert seeds_row0 == sorted(seeds_row0) and seeds_row0[0] == 100


def test_scene_replay_plays_the_given_scenes_again_the_same_with_workers():
    """A learner's failed scenes replayed (td3.py --replay-failed-scenes): with probability 1 every later episode is
    one of the given seeds' scenes, reset as that seed's first episode was; at 0.5 some are, the draws the same
    in-process and in workers; 0 gives back the fresh schedule."""
    envs = make_vec_env(2, "scalar", seed=100, num_workers=0)
    first, _ = envs.reset(seed=100)
    envs.set_replay_scenes([101], 1.0)
    obs, _ = envs.reset(seed=100)
    policy, replays = NaivePolicy("scalar"), 0
    for _ in range(150):
        obs, _, terminated, truncated, info = envs.step(policy(obs))
        for i in (terminated | truncated).nonzero().flatten().tolist():
            torch.testing.assert_close(obs[i], first[1])  # the new episode is seed 101's scene
            replays += 1
    assert replays >= 2
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        envs.set_replay_scenes([101], 1.5)
    envs.set_replay_scenes([101], 0.0)
    _, _, ends, _ = rollout(envs, steps=120, seed=100)
    assert all((seed - 100 - row) % 2 == 0 for row, seed, _, _ in ends)  # the fresh schedule again
    ends_by = {}
    for workers in (0, 2):
        envs = make_vec_env(2, "scalar", seed=100, num_workers=workers)
        envs.set_replay_scenes([7, 9], 0.5)
        _, _, ends_by[workers], _ = rollout(envs, steps=240, seed=100)
        envs.close()
    seeds = [seed for _, seed, _, _ in ends_by[0]]
    assert ends_by[0] == ends_by[2] and {7, 9} & set(seeds) and set(seeds) - {7, 9}


def test_worker_errors_are_reported_and_the_workers_close_cleanly():
    with pytest.raises(RuntimeError, match="unknown argument"):
        make_vec_env(2, "scalar", num_workers=2, task_kwargs=dict(not_an_argument=1))
    envs = make_vec_env(2, "scalar", num_workers=2)  # one set of workers for both checks: each start costs seconds
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        envs.step(torch.full((2, 6), float("nan")))
    envs.step(torch.zeros(2, 6))  # a refused action loses nothing: the workers step on
    procs = [proc for _, proc, _ in envs.workers]
    envs.close()
    assert [proc.exitcode for proc in procs] == [0, 0] and envs.workers == []


def test_a_worker_that_dies_gives_a_clear_error_and_the_others_are_closed():
    envs = make_vec_env(2, "scalar", num_workers=2)
    envs.reset(seed=0)
    envs.step(torch.zeros(2, 6))  # the step's replies now go through shared memory
    dead, alive = (proc for _, proc, _ in envs.workers)
    os.kill(dead.pid, signal.SIGKILL)
    dead.join(timeout=30)
    with pytest.raises(RuntimeError, match=r"worker process exited \(the workers' exit codes: \[-9, 0\]"):
        envs.step(torch.zeros(2, 6))
    alive.join(timeout=30)
    assert not alive.is_alive() and envs.workers == []


@pytest.mark.slow  # about 10 s (a killed parent process); the workers' other ways to end stay in the default run
def test_workers_exit_quietly_when_the_parent_is_killed():
    """A killed training run (SIGKILL: no clean-up runs) leaves no worker behind and no worker traceback."""
    script = (
        "import sys\n"
        "from ms_visavoid.vector import make_vec_env\n"
        "if __name__ == '__main__':\n"
        "    envs = make_vec_env(2, 'scalar', num_workers=2)\n"
        "    envs.reset(seed=0)\n"
        "    print(*[proc.pid for _, proc, _ in envs.workers], flush=True)\n"
        "    sys.stdin.read()\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    pids = [int(p) for p in parent.stdout.readline().split()]
    assert len(pids) == 2, parent.stderr.read()
    parent.kill()
    parent.wait(timeout=30)
    deadline = time.monotonic() + 30
    while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in pids), "a worker outlived its parent"
    stderr = parent.stderr.read()  # EOF once the workers, which share the pipe, are gone
    assert "Traceback" not in stderr, stderr


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:  # a zombie (exited, not yet reaped) counts as gone
            return f.read().rsplit(") ", 1)[-1][0] != "Z"
    except FileNotFoundError:
        return False


def test_workers_ignore_ctrl_c_and_keep_serving():
    """Ctrl-C in a terminal reaches every process of the group: the workers leave it to the parent."""
    envs = make_vec_env(2, "scalar", num_workers=2)
    try:
        envs.reset(seed=0)
        for _, proc, _ in envs.workers:
            os.kill(proc.pid, signal.SIGINT)
        time.sleep(0.5)
        obs, *_ = envs.step(torch.zeros(2, 6))
        assert obs.shape == (2, 26) and all(proc.is_alive() for _, proc, _ in envs.workers)
    finally:
        envs.close()
