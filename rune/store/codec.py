"""Arrays and task states as BLOBs: `np.save` bytes, which carry their own dtype and shape."""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from rune.types import TaskState


def pack_array(array: np.ndarray) -> bytes:
    """An array as `.npy` bytes (about 128 bytes of header, then the raw data)."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def unpack_array(blob: bytes) -> np.ndarray:
    """Inverse of `pack_array`; never unpickles, so a hostile store cannot run code."""
    return np.load(io.BytesIO(blob), allow_pickle=False)


def pack_task_state(state: TaskState) -> bytes:
    """A task state as uncompressed `.npz` bytes of `TaskState.to_arrays()`."""
    buffer = io.BytesIO()
    arrays: dict[str, Any] = state.to_arrays()  # Any: numpy's stubs confuse **arrays with allow_pickle
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def unpack_task_state(blob: bytes) -> TaskState:
    """Inverse of `pack_task_state`."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as arrays:
        return TaskState.from_arrays(dict(arrays))
