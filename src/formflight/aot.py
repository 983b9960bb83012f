"""Ahead-of-time compiled kernels: the simulator's code as one extension module, so that a
command that runs only these kernels never imports numba (issue 13: start-up time).

numba's JIT cache keeps compiled code on disk, but every process that uses it still pays
for numba itself: importing it, building its compiler's tables (its "target context",
including a BLAS check that imports ``scipy.linalg`` when scipy is installed) and loading
each function: on the 2-core Xeon of the README, about 0.8 s before the first kernel runs,
2.4-2.9x ``python -c "import numba"``. A module compiled ahead of time by ``numba.pycc``
(numba's own compiler, the same kernels, the same passes of :mod:`formflight._numba_passes`)
needs only numpy to import.

What it holds (:data:`EXPORTS`, :data:`LOOPS`): the loop with the station's control law
(with and without the avoidance filter; a world with a user's formation law runs on the
JIT), the path sampler and the initialisations ``simulate`` calls, the metrics' filter
and the log's CSV formatter (:mod:`formflight.textfmt`). Any other kernel, or a call
whose arguments do not match an export's exact types, runs on the JIT, which
:mod:`formflight._jit` then imports: the module is only ever a faster way to the same
code. Results are bit-identical (``tests/test_aot.py``).

Where: one folder per formflight source (``formflight.cache.source_hash``), numpy, numba,
Python and CPU (the code is compiled for the CPU that built it), under the compile cache's
base folder, so that a new version, a numpy or numba upgrade or another machine sharing the
folder never loads a module built for something else.

When: ``formflight warm`` builds it in the foreground; any command that runs the JIT while
it is missing starts the build in the background as it exits (a detached process at the
lowest CPU priority, about 20 s of one core; once per folder: a failed build leaves ``failed.txt``
and is retried only by ``formflight warm``). ``FORMFLIGHT_AOT=0`` turns it off (no module
loaded, no build started); the test suite sets it (``tests/conftest.py``) except in
``tests/test_aot.py``. A build needs a C compiler (``cc``) and Python's headers; without
them formflight runs on the JIT cache as before.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.util
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

from . import cache

MODULE = "formflight_aot"  # the extension's module name (its file: MODULE + the suffix)
FAILED = "failed.txt"
INFO = "build.json"
LOCK = "build.lock"

#: export name -> (the kernel as ``module:qualname``, argument types, return type), in
#: numba's signature notation: a C-contiguous array ``f8[:,::1]``, scalars ``f8``/``i8``/``b1``
EXPORTS: dict[str, tuple[str, tuple[str, ...], str]] = {
    "plan_many": ("formflight.ground.trajectory:plan_many", ("f8[::1]", "f8[::1]"), "f8[:,::1]"),
    "plan": ("formflight.ground.trajectory:plan", ("f8[::1]", "f8"), "UniTuple(f8, 9)"),
    "init_controller": (
        "formflight.ground.mission:init_controller",
        ("f8[:,::1]", "f8[:,::1]", "f8[::1]"),
        "void",
    ),
    "init_autopilot": ("formflight.vehicle.autopilot:init_autopilot", ("f8[:,::1]",), "void"),
    "sosfiltfilt": (
        "formflight.studies.spectral:_sosfiltfilt_kernel",
        ("f8[:,::1]", "f8[:,::1]", "f8[:,::1]", "i8", "b1"),
        "f8[:,::1]",
    ),
    "format_table": (
        "formflight.textfmt:format_table",
        ("f8[:,::1]", "i8[::1]", "u1[::1]", "i8[::1]", "u1[::1]"),
        "i8",
    ),
}

#: export name -> ``module:factory:argument``: the factory returns (the function to
#: compile, its argument types, its return type): the loop, with its stages called directly
LOOPS = {
    "advance": "formflight.worlds.loop:direct_advance:plain",
    "advance_avoiding": "formflight.worlds.loop:direct_advance:avoiding",
}


def enabled() -> bool:
    """Whether this process may load (or start building) the module: not with
    ``FORMFLIGHT_AOT=0`` nor with the JIT off (``NUMBA_DISABLE_JIT=1``: plain Python)."""
    return os.environ.get("FORMFLIGHT_AOT", "1") != "0" and not cache.jit_disabled()


def _machine() -> str:
    """The CPU the code is compiled for: its model and feature flags (Linux), else what
    :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo") as fh:
            text = fh.read()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags", "Features"))]
        return "\n".join(dict.fromkeys(lines))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _numba_stamp() -> str:
    """numba's installed version, without importing it (its ``_version.py``: its size and
    time change with every install)."""
    spec = importlib.util.find_spec("numba")
    if spec is None or spec.origin is None:
        return "none"
    p = Path(spec.origin).with_name("_version.py")
    try:
        st = p.stat()
    except OSError:
        return spec.origin
    return f"{spec.origin}:{st.st_size}:{st.st_mtime_ns}"


@functools.cache
def _build_key() -> str:
    """A hash of what the module's code depends on besides formflight's source, all fixed
    for this process: the CPU, numpy, numba, Python and its extension suffix."""
    import numpy

    h = hashlib.sha1()
    for part in (_machine(), numpy.__version__, _numba_stamp(), sys.version, _suffix()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:12]


def folder() -> Path:
    """This source's, numpy's, numba's, Python's and this CPU's module folder (under the
    cache base, which the environment sets: read at every call)."""
    return cache.cache_base() / cache.source_hash()[:16] / f"aot-{_build_key()}"


def _suffix() -> str:
    return importlib.machinery.EXTENSION_SUFFIXES[0]


def module_path() -> Path:
    return folder() / (MODULE + _suffix())


_loaded: dict[str, Any] = {}


def load() -> ModuleType | None:
    """The built module for this source, numpy, numba and CPU, imported; None when there is
    none (or :func:`enabled` is false, or it does not import: then the JIT runs)."""
    if "module" in _loaded:
        return _loaded["module"]
    mod = None
    if enabled():
        path = module_path()
        if path.exists():
            try:
                spec = importlib.util.spec_from_file_location(MODULE, path)
                assert spec is not None and spec.loader is not None
                mod = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(mod)
            except Exception:  # a broken or foreign file: the JIT runs, as without one
                mod = None
    _loaded["module"] = mod
    return mod


def _checker(types_: Sequence[str]) -> Callable[[tuple], bool]:
    """A test that a call's arguments have exactly the types ``types_`` (numba notation): the
    compiled module converts what it is given without checking (a non-contiguous or
    read-only array, an integer for a float, would not be what the JIT would have run)."""
    import numpy as np

    checks: list[Any] = []
    for t in types_:
        if "[" in t:
            dtype = np.dtype({"f8": "float64", "i8": "int64", "u1": "uint8"}[t.split("[")[0]])
            checks.append((dtype, t.count(",") + 1))
        else:
            checks.append({"f8": float, "i8": int, "b1": bool}[t])
    n = len(checks)
    ndarray = np.ndarray

    def fits(args: tuple) -> bool:
        if len(args) != n:
            return False
        for a, c in zip(args, checks, strict=True):
            if type(c) is tuple:
                if not (
                    type(a) is ndarray
                    and a.ndim == c[1]
                    and a.dtype == c[0]
                    and a.flags.c_contiguous
                    and a.flags.writeable
                    and a.flags.aligned
                ):
                    return False
            elif c is float:
                if not isinstance(a, float):
                    return False
            elif c is int:
                if not isinstance(a, (int, np.integer)) or isinstance(a, (bool, np.bool_)):
                    return False
            elif not isinstance(a, (bool, np.bool_)):
                return False
        return True

    return fits


#: an export and the test of a call's arguments (:func:`function`)
Export = tuple[Callable[..., Any], Callable[[tuple], bool]]


def function(name: str, arg_types: Sequence[str]) -> Export | None:
    """The module's function ``name`` (of :data:`EXPORTS` or :data:`LOOPS`) and the test that
    a call's arguments have the types ``arg_types``, or None (no module, or no such export)."""
    mod = load()
    if mod is None or not hasattr(mod, name):
        return None
    return getattr(mod, name), _checker(arg_types)


def export_for(target: str) -> Export | None:
    """:func:`function` for the kernel ``module:qualname`` of :data:`EXPORTS`, or None."""
    for name, (t, args, _) in EXPORTS.items():
        if t == target:
            return function(name, args)
    return None


# ---------------------------------------------------------------------------------------
# building
# ---------------------------------------------------------------------------------------


def status() -> str:
    """``built``, ``building``, ``failed`` or ``missing`` (and ``off`` when not :func:`enabled`)."""
    if not enabled():
        return "off"
    d = folder()
    if module_path().exists():
        return "built"
    if (d / FAILED).exists():
        return "failed"
    if (d / LOCK).exists():
        try:
            import fcntl

            with open(d / LOCK, "a+") as fh:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    return "building"
                fcntl.flock(fh, fcntl.LOCK_UN)
        except (ImportError, OSError):
            pass
    return "missing"


def _builder_env() -> dict[str, str]:
    env = dict(os.environ, FORMFLIGHT_AOT="0", FORMFLIGHT_PRECOMPILE="0")
    env.pop("NUMBA_CACHE_DIR", None)  # the builder compiles in a folder of its own
    src = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def build(timeout_s: float = 1800.0) -> tuple[bool, str]:
    """Build the module now (a child process; waits for a build already running), unless it
    exists. Returns (whether it is there now, what happened: the time or the error)."""
    if not enabled():
        return False, "off (FORMFLIGHT_AOT=0 or NUMBA_DISABLE_JIT=1)"
    if module_path().exists():
        return True, "already built"
    running = status() == "building"  # a background build: this waits for it
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "formflight.aot_build", "build", "--retry", "--into", str(folder())],
        env=_builder_env(),
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    if module_path().exists():
        how = "finished by the background build after" if running else "built in"
        return True, f"{how} {time.perf_counter() - t0:.1f} s"
    fail = folder() / FAILED
    why = fail.read_text().strip() if fail.exists() else (r.stderr.strip().splitlines() or ["no output"])[-1]
    return False, why


_started: list[subprocess.Popen] = []
_at_exit: list[bool] = []


def build_when_done() -> None:
    """Start the background build (:func:`start_background_build`) when this process exits,
    so that it takes no CPU from the command that ran the JIT (once per process)."""
    if not _at_exit and enabled():
        import atexit

        _at_exit.append(True)
        atexit.register(start_background_build)


def start_background_build() -> bool:
    """Start building the module in a detached process at the lowest CPU priority, once per
    process, when it is missing and no build has failed or is running; whether one started.
    It outlives this command (stdin, stdout and stderr closed: nothing waits for it)."""
    if _started or status() != "missing":
        return False
    try:
        p = subprocess.Popen(
            [sys.executable, "-m", "formflight.aot_build", "build", "--background", "--into", str(folder())],
            env=_builder_env(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError:
        return False
    _started.append(p)
    return True
