"""The decorators every compiled function uses, and which compiled code a call runs.

Options: ``cache=True``: compiled code is kept on disk (the folder: :mod:`formflight.cache`).
``nogil=True``: batches run on threads in parallel. ``error_model="numpy"``: float division
follows IEEE (no Python ZeroDivisionError check before every division), which removes a
branch per division from the hot loops; valid states never divide by zero, and the pure
Python path (``NUMBA_DISABLE_JIT=1``) gives the same numbers. No fastmath: results stay
bit-comparable with that path. ``no_cfunc_wrapper=True``: no C-callable wrapper (only
needed to call a function through a pointer), which saves about 8 ms of compile per
function on a cold cache.

Two ways to run a kernel:

- **JIT** (numba, the default when :mod:`formflight.aot` has no module for this source):
  the decorators are numba's, numba is imported with this module and the kernels are
  numba's dispatchers, compiled on first use or loaded from the disk cache.
- **ahead of time**: with a module built (:mod:`formflight.aot`), numba is *not* imported.
  Each decorator gives a :class:`Kernel`, which a call from Python runs in the module when
  it exports that kernel and the arguments have its exact types. Anything else (a kernel
  it does not export, other argument types, a user's formation law) calls
  :func:`activate` first: numba is imported, every :class:`Kernel` gets its dispatcher and
  the modules' names are pointed at the dispatchers, after which everything runs on the
  JIT exactly as in the first mode. Compiled code that names a :class:`Kernel` the swap
  missed sees its dispatcher (``_numba_type_``).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from typing import Any, Literal, TypedDict

from . import aot, cache

cache.configure()  # before numba compiles or loads anything


class _Options(TypedDict):
    cache: bool
    nogil: bool
    error_model: Literal["python", "numpy"]


_OPTIONS: _Options = {"cache": True, "nogil": True, "error_model": "numpy"}

_njit: Any = None  # numba.njit, once numba is imported for formflight (activate)
_registry: list[Kernel] = []
_lock = threading.RLock()


class Kernel:
    """A compiled function of formflight while numba is not imported (ahead-of-time mode):
    a call from Python runs the ahead-of-time module's export of it when there is one and
    the arguments fit it (:func:`formflight.aot.export_for`), else its numba dispatcher
    (importing numba: :func:`activate`). Every other attribute is the dispatcher's."""

    def __init__(self, py_func: Callable[..., Any], options: dict[str, Any]) -> None:
        self.py_func = py_func
        self.options = options
        self._dispatcher: Any = None
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__module__ = py_func.__module__
        self.__doc__ = py_func.__doc__
        self._aot = aot.export_for(f"{py_func.__module__}:{py_func.__qualname__}")

    def __call__(self, *args: Any) -> Any:
        if self._aot is not None:
            fn, fits = self._aot
            if fits(args):
                return fn(*args)
        return self.jit()(*args)

    def jit(self) -> Any:
        """The numba dispatcher (numba imported and set up on the first call)."""
        if self._dispatcher is None:
            activate()
        return self._dispatcher

    @property
    def _numba_type_(self) -> Any:  # numba's typeof of this object: its dispatcher's type
        return self.jit()._numba_type_

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.jit(), name)

    def __repr__(self) -> str:
        return f"<formflight kernel {self.__module__}.{self.__qualname__}>"


def active() -> bool:
    """Whether numba is imported and set up for formflight (the JIT mode)."""
    return _njit is not None


def activate() -> None:
    """Import numba, install :mod:`formflight._numba_passes`, give every :class:`Kernel` its
    dispatcher and point formflight's module-level names at the dispatchers."""
    global _njit
    with _lock:
        if _njit is not None:
            return
        from numba import njit

        from . import _numba_passes  # noqa: F401  (registers the rewrite, marks propagation)

        for k in _registry:
            k._dispatcher = njit(**k.options)(k.py_func)
        by_id = {id(k): k._dispatcher for k in _registry}
        for name, mod in list(sys.modules.items()):
            if name == "formflight" or name.startswith("formflight."):
                space = vars(mod)
                for attr, value in list(space.items()):
                    if type(value) is Kernel:
                        space[attr] = by_id[id(value)]
        _njit = njit


def dispatcher(fn: Any) -> Any:
    """The numba dispatcher of ``fn``: a :class:`Kernel`, a dispatcher, or a kernel's Python
    function (looked up among the kernels); numba imported first."""
    activate()
    if type(fn) is Kernel:
        return fn.jit()
    for k in _registry:
        if k.py_func is fn:
            return k.jit()
    return fn if hasattr(fn, "py_func") else _njit(**_OPTIONS)(fn)


def _decorator(**extra: Any) -> Callable[[Callable[..., Any]], Any]:
    options = {**_OPTIONS, **extra}

    def decorate(fn: Callable[..., Any]) -> Any:
        with _lock:
            if _njit is not None:
                return _njit(**options)(fn)
            k = Kernel(fn, options)
            _registry.append(k)
            return k

    return decorate


# numba's own ``no_cfunc_wrapper`` option (not in its type stubs)
kernel = _decorator(no_cfunc_wrapper=True)

#: the same, inlined into its callers at numba-IR level: small helpers called per vehicle
#: per tick, whose array arguments would otherwise cost reference-count traffic per call,
#: and small helpers with a single compiled caller, which then never compile on their own
#: (about 40 ms each on a cold cache; helpers with several callers stay separate, as
#: inlining types them again at every call site). Large helpers that only some scenarios
#: run (the avoidance filter, the shape offsets, the leader's Kalman filter) stay plain
#: kernels: inlined, numba copies and types their code again inside the caller, which cost
#: ``control_tick`` about 1.3 s (9 %) of its cold compile, for nothing in the runs that
#: never call them
inline_kernel = _decorator(no_cfunc_wrapper=True, inline="always")

#: a stage of the simulator's loop: :func:`formflight.worlds.loop.advance` calls it through a
#: function pointer (its C-callable wrapper), so that each stage and the loop itself
#: compile independently, on two processes on a cold cache (``formflight.precompile``)
stage_kernel = _decorator()

if aot.load() is None:  # no ahead-of-time module: numba now, and the decorators are numba's
    activate()
