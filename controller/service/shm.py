"""Shared memory the control loop writes and other processes read: anonymous ``MAP_SHARED``
mappings made before the loop process is forked, so both sides map the same pages.

Nothing here locks.  Each array has one writer (the loop); readers copy and, where a
consistent set of values matters, use :class:`SeqBlock`'s sequence counter.
"""

from __future__ import annotations

import mmap
import time

import numpy as np


def shared_array(shape: int | tuple[int, ...], dtype: type | str = np.float64) -> np.ndarray:
    """A zeroed array in an anonymous shared mapping (shared with processes forked later)."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    dt = np.dtype(dtype)
    n_bytes = max(1, int(np.prod(shape)) * dt.itemsize)
    buf = mmap.mmap(-1, n_bytes)
    return np.ndarray(shape, dt, buffer=buf)


class SeqBlock:
    """A fixed set of float64 fields with a sequence counter (a seqlock).

    The single writer makes the counter odd, writes the fields, then makes it even; a reader
    copies the fields and retries while the counter was odd or changed meanwhile, so it never
    returns a mix of two writes.  x86-64 keeps stores in order, and each field is one aligned
    8-byte store.
    """

    def __init__(self, fields: tuple[str, ...]):
        self.fields = tuple(fields)
        self.index = {name: i for i, name in enumerate(self.fields)}
        self._seq = shared_array(1, np.int64)
        self.values = shared_array(len(self.fields))

    # -- writer (the loop) -------------------------------------------------------------------
    def begin(self) -> np.ndarray:
        self._seq[0] += 1
        return self.values

    def end(self) -> None:
        self._seq[0] += 1

    # -- readers ------------------------------------------------------------------------------
    def field(self, name: str) -> float:
        """One field as last written: a single aligned 8-byte read, never torn, so no
        seqlock is needed (use :meth:`read` for several fields from one write)."""
        return float(self.values[self.index[name]])

    def read_consistent(self, retries: int = 1000) -> dict[str, float] | None:
        """One write's fields, or None if the writer was mid-write at every attempt."""
        seq, vals = self._seq, self.values
        for _ in range(retries):
            s0 = int(seq[0])
            if s0 & 1:
                continue
            copy = vals.copy()
            if int(seq[0]) == s0:
                return dict(zip(self.fields, copy.tolist()))
        return None

    def read(self, timeout_s: float = 0.05) -> dict[str, float]:
        """One write's fields.  The loop writes a few times a second for microseconds, so
        this takes one attempt; a writer that died mid-write leaves the block odd forever,
        and after ``timeout_s`` its last values are returned as they are."""
        deadline = time.monotonic() + timeout_s
        while True:
            fig = self.read_consistent()
            if fig is not None:
                return fig
            if time.monotonic() > deadline:
                return dict(zip(self.fields, self.values.tolist()))
            time.sleep(0)


__all__ = ["shared_array", "SeqBlock"]
