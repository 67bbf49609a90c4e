"""Arrays of planes laid out so that the compiled kernel's planes do not evict one another
from the L1 cache (:func:`padded_planes`)."""

from __future__ import annotations

import mmap

import numpy as np

__all__ = ["PLANE_SKEW_BYTES", "PAGE_BYTES", "LAZY_ZEROS_MIN_BYTES", "padded_planes", "lazy_zeros"]

# Planes of B·N values (the work planes, the error and reward rows) start this many bytes
# apart modulo a 4 KiB page. When B·N is a multiple of 512 (B = 1,024, 4,096, ...) whole
# planes would start at the same offset in a page, map to the same L1 cache sets and evict
# one another at every agent (measured: 10x slower at B = 4,096); 448 spreads nine planes.
PLANE_SKEW_BYTES = 448
PAGE_BYTES = 4096
# From this size on, lazy_zeros maps fresh pages instead of calling np.zeros.
LAZY_ZEROS_MIN_BYTES = 1 << 20


def padded_planes(count: int, num_envs: int, num_agents: int, dtype: np.dtype) -> np.ndarray:
    """An uninitialised ``(count, B, N)`` array whose planes are each C-contiguous and start
    :data:`PLANE_SKEW_BYTES` apart modulo a page (see there)."""
    itemsize = np.dtype(dtype).itemsize
    plane_bytes = num_envs * num_agents * itemsize
    if plane_bytes < PAGE_BYTES:
        # Small planes share cache sets with nothing much; skip the reshapes (small B).
        return np.empty((count, num_envs, num_agents), dtype=dtype)
    stride_bytes = -(-plane_bytes // PAGE_BYTES) * PAGE_BYTES + PLANE_SKEW_BYTES
    stride = stride_bytes // itemsize
    flat = np.empty(count * stride, dtype=dtype)
    return flat.reshape(count, stride)[:, : num_envs * num_agents].reshape(count, num_envs, num_agents)


def lazy_zeros(shape, dtype) -> np.ndarray:
    """``np.zeros(shape, dtype)`` whose pages cost nothing until written, for a large array
    of which only a few rows are set (the final observations of the episodes that ended).

    ``np.zeros`` of a block the allocator recycles clears all of it (0.5 ms for the 5.9 MB of
    observations at B = 4,096); fresh pages mapped from the system read as zeros already, and
    only the pages written are ever touched. Below :data:`LAZY_ZEROS_MIN_BYTES`, ``np.zeros``.
    """
    dtype = np.dtype(dtype)
    size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if size < LAZY_ZEROS_MIN_BYTES:
        return np.zeros(shape, dtype=dtype)
    return np.frombuffer(mmap.mmap(-1, size), dtype=dtype).reshape(shape)
