"""The one decorator every compiled function uses.

``cache=True``: compiled code is kept on disk (see ``formflight._configure_numba_cache``).
``nogil=True``: batches run on threads in parallel. ``error_model="numpy"``: float division
follows IEEE (no Python ZeroDivisionError check before every division), which removes a
branch per division from the hot loops; valid states never divide by zero, and the pure
Python path (``NUMBA_DISABLE_JIT=1``) gives the same numbers. No fastmath: results stay
bit-comparable with that path.
"""

from __future__ import annotations

from numba import njit

kernel = njit(cache=True, nogil=True, error_model="numpy")

#: the same, inlined into its callers at numba-IR level (small helpers called per vehicle
#: per tick, whose array arguments would otherwise cost reference-count traffic per call)
inline_kernel = njit(cache=True, nogil=True, error_model="numpy", inline="always")
