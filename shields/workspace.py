"""``Workspace``: a layer's scratch arrays, kept from call to call instead of allocated afresh.

A shield call at N = 1000 builds its QPs' rows as arrays of several megabytes and frees them at the end. glibc
hands freed memory at the top of its heap back to the kernel once more than its trim threshold is free there (128
KB at first, then twice the largest ``mmap``-ed block the process has freed), so in a fresh process each call
faulted those pages in again (``benchmarks/allocator.py``). The rows of QP1 and QP2 (their coefficients a, b and
constants c) are the largest arrays a call builds; written into their layer's workspace, they take no fresh pages
once it has grown to the swarm, and the rest of a call's arrays then mostly stay within the heap glibc keeps.
Measured in fresh processes on the N = 1000 crossing from rest (calls 11-150, four processes each, alternated with
the code before; session 18): decentralized 582 -> 3 page faults a call, median 10.7 -> 9.2 ms (0.86x);
cascaded 1,770 -> 195, 25.8 -> 21.5 ms (0.84x), p99 0.71-0.85x. The same answers, bit for bit.

An array taken from a workspace is valid until its owner's next call takes the same name: the layers use their
rows within one call and keep only copies (the active-set memory keeps the keys and flags of the active rows).
"""

from __future__ import annotations

import numpy as np

GROWTH = 1.25  # an array grows to this many times the rows asked for, so a swarm's next calls fit in it


class Workspace:
    """Named arrays that grow along their first axis and are reused across calls (``take``)."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def take(self, name: str, shape: tuple[int, ...], dtype=float) -> np.ndarray:
        """An uninitialised array of ``shape`` for ``name``: a view of the array kept under that name, grown (to
        ``GROWTH`` times the rows) when it is too short or of another trailing shape or dtype."""
        held = self._arrays.get(name)
        rows, rest, dtype = shape[0], tuple(shape[1:]), np.dtype(dtype)
        if held is None or held.shape[0] < rows or held.shape[1:] != rest or held.dtype != dtype:
            held = self._arrays[name] = np.empty((int(GROWTH * rows) + 16, *rest), dtype=dtype)
        return held[:rows]
