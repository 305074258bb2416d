"""Fixtures shared by the test files: the task in this process (num_workers=0), one batch of two of each model, made
once per test run."""

from __future__ import annotations

import pytest
import torch

from ms_visavoid.vector import make_vec_env

# The tests run small batches, where one torch thread is the fastest and two threads can be 30x slower when anything
# else holds a core (measured: a batch-2 encoder forward, 0.9 ms on one thread, 34 ms on two beside a busy process).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def visual_envs():
    envs = make_vec_env(2, "visual", seed=0, num_workers=0)
    yield envs
    envs.close()


@pytest.fixture(scope="session")
def scalar_envs():
    envs = make_vec_env(2, "scalar", seed=0, num_workers=0)
    yield envs
    envs.close()
