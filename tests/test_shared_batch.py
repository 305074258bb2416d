"""SharedBatch: the workers' replies laid out once in shared memory, read back as the batch they make."""

import numpy as np
import pytest
import torch

from ms_visavoid.vector.shared_batch import SharedBatch, leaves


def part(rows: int, base: float):
    obs = dict(image=torch.full((rows, 1, 4, 4), int(base), dtype=torch.uint8), state=torch.full((rows, 3), base))
    info = dict(done=torch.arange(rows) % 2 == 0, seed=torch.arange(rows, dtype=torch.int64) + int(base),
                pos=torch.full((rows, 2, 3), base, dtype=torch.float64))
    return obs, torch.full((rows,), base), info


def test_read_gives_the_concatenated_parts_and_later_writes_replace_them():
    parts = [part(2, 1.0), part(3, 2.0)]
    batch = SharedBatch.like(parts)
    expected = [torch.cat(column) for column in zip(*(leaves(p) for p in parts), strict=True)]
    first = batch.read()
    assert isinstance(first, tuple) and set(first[0]) == {"image", "state"} and list(first[2]) == ["done", "seed", "pos"]
    for got, want in zip(leaves(first), expected, strict=True):
        assert got.dtype == want.dtype
        torch.testing.assert_close(got, want)
    # a worker's view of the same buffer (as it receives it) writes its rows in place
    worker = SharedBatch(batch.spec, batch.buffer)
    worker.write(part(3, 7.0), 2)
    second = batch.read()
    assert (second[1] == torch.tensor([1.0, 1.0, 7.0, 7.0, 7.0])).all()
    assert (second[0]["image"][2:] == 7).all() and (second[2]["seed"][2:] == torch.arange(3) + 7).all()
    # what read returned before is a copy: later writes leave it as it was
    torch.testing.assert_close(first[1], expected[2])


def test_a_tensor_of_another_dtype_or_layout_is_refused():
    batch = SharedBatch.like([part(2, 1.0)])
    obs, reward, info = part(2, 1.0)
    with pytest.raises(TypeError):
        batch.write((obs, reward.double(), info), 0)
    with pytest.raises(ValueError, match="tensors for a shared batch"):
        batch.write((obs, reward), 0)


def test_arrays_start_aligned():
    batch = SharedBatch.like([part(3, 1.0)])
    assert all(offset % 16 == 0 for _, _, offset in batch.spec[1])
    assert all(isinstance(dtype, np.dtype) for dtype, _, _ in batch.spec[1])
