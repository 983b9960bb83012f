"""The decorators every compiled function uses.

``cache=True``: compiled code is kept on disk (the folder: :mod:`formflight.cache`).
``nogil=True``: batches run on threads in parallel. ``error_model="numpy"``: float division
follows IEEE (no Python ZeroDivisionError check before every division), which removes a
branch per division from the hot loops; valid states never divide by zero, and the pure
Python path (``NUMBA_DISABLE_JIT=1``) gives the same numbers. No fastmath: results stay
bit-comparable with that path. ``no_cfunc_wrapper=True``: no C-callable wrapper (only
needed to call a function through a pointer), which saves about 8 ms of compile per
function on a cold cache.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, TypedDict

from . import cache

cache.configure()  # before numba compiles or loads anything

from numba import njit  # noqa: E402

if TYPE_CHECKING:
    from numba.core.decorators import _JITWrapper


class _Options(TypedDict):
    cache: bool
    nogil: bool
    error_model: Literal["python", "numpy"]


_OPTIONS: _Options = {"cache": True, "nogil": True, "error_model": "numpy"}

# numba's stubs do not list the (real) ``no_cfunc_wrapper`` option of njit
kernel: _JITWrapper = njit(**_OPTIONS, no_cfunc_wrapper=True)  # type: ignore[call-overload]

#: the same, inlined into its callers at numba-IR level: small helpers called per vehicle
#: per tick, whose array arguments would otherwise cost reference-count traffic per call,
#: and small helpers with a single compiled caller, which then never compile on their own
#: (about 40 ms each on a cold cache; helpers with several callers stay separate, as
#: inlining types them again at every call site)
inline_kernel: _JITWrapper = njit(**_OPTIONS, no_cfunc_wrapper=True, inline="always")  # type: ignore[call-overload]

#: a stage of the simulator's loop: :func:`formflight.worlds.loop.advance` calls it through a
#: function pointer (its C-callable wrapper), so that each stage and the loop itself
#: compile independently, on two processes on a cold cache (``formflight.precompile``)
stage_kernel: _JITWrapper = njit(**_OPTIONS)
