"""First-run compilation of the simulator on two cores (issue 3: start-up time).

numba compiles one function at a time under a global lock, and on a cold cache the
simulator's chain of kernels takes several seconds, almost all of it numba's own type
inference and lowering (``docs/performance.md``). The loop (:func:`formflight.sim.advance`)
calls its stages (physics, mocap capture and delivery, control, link, autopilot, log)
through function pointers, so the loop and every stage compile independently of each
other: on a cold cache a helper process compiles one part into the shared on-disk cache
while this process compiles the other (:data:`HELPER_PART`, :data:`MAIN_PART`), then loads
the helper's part from the cache. The compiled code is the same either way: the helper
is only a way to get there sooner, and if it fails for any reason this process compiles
whatever is missing itself.

A stamp file in the cache folder (which is keyed by a hash of formflight's source, see
``formflight.cache``) records that the cache is complete; a file lock
makes concurrent first runs (the processes of a sweep) wait for one compile instead of
each doing all of it. Set ``FORMFLIGHT_PRECOMPILE=0`` to compile serially in-process.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from . import cache as _cache

_cache.configure()  # before numba reads its settings

from numba import config as _numba_config  # noqa: E402
from numba import typeof, types  # noqa: E402

try:
    import fcntl
except ImportError:  # not POSIX: no cross-process lock, so no helper (serial compile)
    fcntl = None  # type: ignore[assignment]

if TYPE_CHECKING:
    from .sim import World

config: Any = _numba_config  # numba's settings (DISABLE_JIT, CACHE_DIR: not in its type stubs)

STAMP = "formflight-compiled"
USED = "formflight-last-used"  # touched by every process that loads the cache
HELPER_TIMEOUT_S = 300.0
PRUNE_AFTER_DAYS = 14.0  # other versions' caches unused for this long are removed

#: which stages each process compiles; the split balances the measured compile times
#: (this process also compiles what loading a scenario and building a world need)
HELPER_PART = ("control_tick", "_integrate", "capture_frame", "send", "_write_log")
MAIN_PART = ("_consume_mocap", "autopilot_tick", "advance")

#: dtype and number of dimensions of every :class:`formflight.sim.World` array: all the
#: helper needs to know to compile for any scenario (tests check it against built worlds)
WORLD_TYPES = {
    **dict.fromkeys(("x", "vp", "cp", "cs", "op", "sp", "fcmd", "ev"), ("f8", 2)),
    **dict.fromkeys(("mring", "lring", "mnoise", "gusts", "log"), ("f8", 3)),
    **dict.fromkeys(("log_t", "tnow", "gp", "mp", "tp"), ("f8", 1)),
    **dict.fromkeys(("evn", "clock"), ("i8", 1)),
    "lcount": ("i8", 2),
    "mmiss": ("u1", 2),
    "lloss": ("u1", 2),
}

_begun = False
_thread: threading.Thread | None = None
_helper: subprocess.Popen | None = None


def signatures(w: World) -> dict[str, tuple]:
    """Each stage of :func:`formflight.sim.advance` (in the order it takes them), with the
    signature it is called with (the arrays of world ``w``; floats; int64 indices and
    counters) as a ``(function, numba signature)`` pair."""
    from .sim import stages

    t = typeof
    f8, i8, none = types.float64, types.int64, types.none
    args = {
        "_integrate": (i8, (t(w.x), t(w.vp), t(w.fcmd), t(w.sp), t(w.gusts), f8, f8, f8, i8)),
        "capture_frame": (none, (t(w.x), t(w.mring), i8, f8, t(w.mnoise), t(w.mmiss))),
        "_consume_mocap": (none, (t(w.cs), t(w.cp), t(w.mring), i8, f8, f8, i8, t(w.ev), t(w.evn))),
        "control_tick": (none, (t(w.cs), t(w.cp), t(w.tp), t(w.mp), f8, f8, t(w.ev), t(w.evn))),
        "send": (none, (t(w.cs), i8, t(w.lring), t(w.lcount), i8, f8, f8, t(w.lloss))),
        "autopilot_tick": (
            none,
            (
                t(w.x),
                t(w.vp),
                t(w.op),
                t(w.sp),
                t(w.fcmd),
                t(w.lring),
                t(w.lcount),
                f8,
                f8,
                t(w.ev),
                t(w.evn),
            ),
        ),
        "_write_log": (none, (t(w.x), t(w.cs), t(w.sp), t(w.log_t), t(w.log), i8, f8)),
    }
    out = {}
    for fn in stages():
        ret, a = args[fn.__name__]
        out[fn.__name__] = (fn, ret(*a))
    return out


def advance_signature(w: World) -> tuple:
    """Argument types of :func:`formflight.sim.advance` for world ``w``: the stages as
    function pointers of their signatures, then the world's arrays."""
    from .sim import WORLD_FIELDS

    fns = tuple(types.FunctionType(sig) for _, sig in signatures(w).values())
    return (types.float64, *fns, *(typeof(getattr(w, f)) for f in WORLD_FIELDS))


def compile_part(w: World, names: tuple[str, ...]) -> None:
    """Compile the named stages (or ``"advance"``) for world ``w``'s argument types, into
    the disk cache (or load them from it)."""
    sigs = signatures(w)
    for name in names:
        if name == "advance":
            from .sim import advance

            advance.compile(advance_signature(w))
            continue
        fn, sig = sigs[name]
        # the full signature (with its return type), as advance's pointer type asks for it
        # when it is called: the disk cache is keyed by exactly that
        fn.compile(sig)


_entry: Callable[..., None] | None = None
_entry_lock = threading.Lock()


def compiled_advance(w: World) -> Callable[..., None]:
    """The compiled :func:`formflight.sim.advance` for ``w``'s types, ready to call (the
    plain Python function when the JIT is off). On a cold cache it is compiled on two
    processes (:func:`ensure_compiled`); otherwise it is loaded from the disk cache once
    per process. Thread-safe (batches call it from many threads)."""
    global _entry
    if _entry is None:
        with _entry_lock:
            if _entry is None:
                from .sim import advance

                if config.DISABLE_JIT:
                    _entry = advance
                else:
                    ensure_compiled(w)
                    _entry = advance.compile(advance_signature(w))
                    _mark_used()
    return _entry


def _mark_used() -> None:
    """Record that this version's cache is in use (its age decides pruning)."""
    cache = _cache_dir()
    if cache is not None:
        with contextlib.suppress(OSError):
            (cache / USED).touch()


def prune_stale_caches(cache: Path, max_age_days: float = PRUNE_AFTER_DAYS) -> list[Path]:
    """Remove the sibling version folders of ``cache`` (other formflight versions under
    the same base folder) that no process has used for ``max_age_days``; returns them.
    A folder is judged by its last-used file (or, without one, its own modification
    time), so a cache that another checkout is using is never removed."""
    removed: list[Path] = []
    now = time.time()
    try:
        siblings = [d for d in cache.parent.iterdir() if d.is_dir() and d != cache]
    except OSError:
        return removed
    for d in siblings:
        if not (d / STAMP).exists() and not (d / USED).exists() and not any(d.glob("*.nbi")):
            continue  # not a formflight cache folder
        try:
            used = (d / USED).stat().st_mtime if (d / USED).exists() else d.stat().st_mtime
        except OSError:
            continue
        if now - used > max_age_days * 86400.0:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


def _cache_dir() -> Path | None:
    d = os.environ.get("NUMBA_CACHE_DIR") or config.CACHE_DIR
    return Path(d) if d else None


def _wanted() -> bool:
    return (
        fcntl is not None
        and not config.DISABLE_JIT
        and _cache_dir() is not None
        and os.environ.get("FORMFLIGHT_PRECOMPILE", "1") != "0"
        and (os.cpu_count() or 1) >= 2
    )


def cache_is_warm() -> bool:
    """Whether the simulator's compiled code is already on disk (or the JIT is off): the
    CLI says it is compiling when it is not."""
    cache = _cache_dir()
    return bool(config.DISABLE_JIT) or (cache is not None and (cache / STAMP).exists())


def _helper_env() -> dict[str, str]:
    env = dict(os.environ, FORMFLIGHT_PRECOMPILE="0")  # the helper does not start helpers
    src = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def begin() -> None:
    """On a cold cache, start the helper process (called when a world is first built, so
    that it compiles while this process compiles the world's initialisation kernels).

    The lock file is held only while the helper runs, by a thread that waits for it, so
    no process ever waits on another that could be waiting on it."""
    global _begun, _thread, _helper
    if _begun or not _wanted():
        return
    _begun = True
    cache = _cache_dir()
    assert cache is not None
    if (cache / STAMP).exists():
        return
    cache.mkdir(parents=True, exist_ok=True)
    fh = open(cache / (STAMP + ".lock"), "a+")  # noqa: SIM115 (closed by the waiting thread)
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # another process's helper is compiling: ensure_compiled waits for it
        fh.close()
        return
    try:
        helper = subprocess.Popen(
            [sys.executable, "-m", "formflight.precompile"],
            env=_helper_env(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    except OSError:
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()
        return

    _helper = helper

    def wait() -> None:
        try:
            helper.wait(timeout=HELPER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            helper.kill()
            helper.wait()
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()

    _thread = threading.Thread(target=wait, name="formflight-precompile", daemon=True)
    _thread.start()


def cancel() -> None:
    """Stop the helper if it is still compiling (the command it was started for ended
    early, e.g. on a user error); what it already wrote to the cache stays valid."""
    if _helper is not None and _helper.poll() is None:
        _helper.kill()
    if _thread is not None:
        _thread.join()


def ensure_compiled(w: World) -> float | None:
    """On a cold cache, compile this process's part (:data:`MAIN_PART`) while the helper
    compiles the other, then load the helper's part from the cache (or compile whatever
    it did not deliver). Returns the seconds spent, or None when nothing was done (cache
    warm, JIT disabled, one core, or ``FORMFLIGHT_PRECOMPILE=0``). Called once per process,
    by :func:`compiled_advance`."""
    cache = _cache_dir()
    if not _wanted() or cache is None or (cache / STAMP).exists():
        return None
    t0 = time.perf_counter()
    compile_part(w, MAIN_PART)
    if _thread is not None:
        _thread.join()
    else:  # a helper of another process may be compiling: wait until it is done
        with open(cache / (STAMP + ".lock"), "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            fcntl.flock(fh, fcntl.LOCK_UN)
    compile_part(w, HELPER_PART)  # loads the helper's stages (compiles any it did not deliver)
    dt = time.perf_counter() - t0
    (cache / STAMP).write_text(f"advance and its stages compiled; last step {dt:.2f} s\n")
    from .cache import cache_base

    if cache.parent == cache_base():  # one of formflight's version folders (not a user's own)
        prune_stale_caches(cache)
    return dt


def type_world() -> SimpleNamespace:
    """Stand-ins with the types of a :class:`formflight.sim.World`'s arrays (shape 1 in
    every dimension): compiling needs only the types, and every scenario has the same."""
    return SimpleNamespace(**{k: np.zeros((1,) * nd, dtype=dt) for k, (dt, nd) in WORLD_TYPES.items()})


def _helper_main() -> int:
    """The helper process: compile :data:`HELPER_PART` (without building a world, so it
    starts compiling them at once)."""
    compile_part(type_world(), HELPER_PART)  # type: ignore[arg-type]
    from .spectral import compile_kernel

    compile_kernel()  # the metrics' filter, needed once the run is over
    return 0


if __name__ == "__main__":
    sys.exit(_helper_main())
