"""numba, the one compiler of the shield's hot loops: ``jit`` and the warm-up every kernel registers.

Each compiled kernel lives beside the stage it serves (barrier rows in ``barriers``, the QP machinery in
``qp``, the step of (11) in ``safe_swarm_env.dynamics``, ...). numba is a hard dependency: there is one
implementation in production. The numpy references the kernels are checked against live in
``tests/oracles.py``. Compiled code is cached on disk (``cache=True``), so only the first import on a
machine pays the compilation (a few seconds).
"""

from __future__ import annotations

from collections.abc import Callable

import numba


def jit(function=None, *, fastmath: bool = False):
    """``function`` compiled by numba in nopython mode, cached on disk, releasing the GIL.

    ``fastmath``: let the compiler reorder floating-point sums (vectorised reductions; the results differ by
    rounding only), for a kernel whose inner loops are long dot products.
    """
    if function is None:
        return lambda f: jit(f, fastmath=fastmath)
    return numba.njit(cache=True, nogil=True, fastmath=fastmath)(function)


_WARM_UPS: list[Callable[[], None]] = []
_WARM = [False]


def registers_warm_up(function: Callable[[], None]) -> Callable[[], None]:
    """Register ``function`` (it calls a module's kernels once with the types the shield passes) with
    ``warm_up``."""
    _WARM_UPS.append(function)
    if _WARM[0]:  # a module imported after the first shield: warm it now
        function()
    return function


def warm_up() -> None:
    """Load (or, on a new machine, compile) every registered kernel once, so no control-loop call pays for it.

    Called by the first ``CascadedCBFShield``; loading from the disk cache takes about 0.2 s once per process.
    """
    if _WARM[0]:
        return
    _WARM[0] = True
    for function in _WARM_UPS:
        function()
