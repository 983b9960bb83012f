"""First-run compilation of the simulator on two cores (issue 3: start-up time).

numba compiles one function at a time under a global lock, and on a cold cache the
simulator's chain of kernels takes several seconds, almost all of it numba's own type
inference and lowering (``docs/performance.md``). The loop (:func:`formflight.worlds.loop.advance`)
calls its stages (physics, mocap capture and delivery, control, link, autopilot, log)
through function pointers, so the loop and every stage compile independently of each
other. On a cold cache a helper process and this one share the list :data:`TARGETS`
(the loop, each stage, the metrics' filter), longest first: each process takes the next
one nobody has taken (this one once it has loaded the scenario and built its world),
*claiming* it (a file created exclusively in the cache folder) before compiling it, so
that each is compiled once, by whichever process gets to it first, and the two finish
within about the last target's time of each other whatever the machine
(:func:`ensure_compiled`). This process then loads what the helper compiled from the disk
cache. This module is the mechanism only: it names the targets and imports none of them.
The compiled code is the same either way: the helper is only a way to get there sooner,
and if it fails for any reason this process compiles whatever is missing itself.

A stamp file in the cache folder (which is keyed by a hash of formflight's source, see
``formflight.cache``) records that the cache is complete; a file lock
makes concurrent first runs (the processes of a sweep) wait for one compile instead of
each doing all of it. Set ``FORMFLIGHT_PRECOMPILE=0`` to compile serially in-process.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import aot
from . import cache as _cache

_cache.configure()  # before numba reads its settings

try:
    import fcntl
except ImportError:  # not POSIX: no cross-process lock, so no helper (serial compile)
    fcntl = None  # type: ignore[assignment]


class _Settings:
    """The two numba settings this module reads, from the environment numba reads them
    from, so that reading them imports no numba (a command that runs the ahead-of-time
    module never imports it: :mod:`formflight.aot`)."""

    @property
    def DISABLE_JIT(self) -> bool:  # noqa: N802 (numba's name)
        return _cache.jit_disabled()

    @property
    def CACHE_DIR(self) -> str:  # noqa: N802
        return os.environ.get("NUMBA_CACHE_DIR", "")


config: Any = _Settings()

STAMP = "formflight-compiled"
USED = "formflight-last-used"  # touched by every process that loads the cache
HELPER_TIMEOUT_S = 300.0
PRUNE_AFTER_DAYS = 14.0  # other versions' caches unused for this long are removed

#: everything a cold cache compiles, as ``module:function[:argument]`` calls, longest first
#: (as measured: ``docs/performance.md``): each process compiles, in this order, the targets
#: it claims first. Named, not imported: this module is below the loop in the import order
TARGETS = (
    "formflight.worlds.loop:compile_stage:control_tick",
    "formflight.worlds.loop:compile_stage:_consume_mocap",
    "formflight.worlds.loop:compile_stage:_safety",
    "formflight.worlds.loop:compile_stage:_integrate",
    "formflight.worlds.loop:compile_stage:autopilot_tick",
    "formflight.worlds.loop:compile_stage:advance",
    "formflight.studies.spectral:compile_kernel",
    "formflight.worlds.loop:compile_stage:_write_log",
    "formflight.worlds.loop:compile_stage:capture_frame",
    "formflight.worlds.loop:compile_stage:send",
)
CLAIMS = "formflight-claims"  # the folder of the cache that holds the targets' claims


@dataclass
class _HelperState:
    """This process's helper: whether :func:`begin` has run, the helper process it started
    and the thread that waits for it (one per process; nothing else is kept between calls)."""

    begun: bool = False
    process: subprocess.Popen | None = None
    thread: threading.Thread | None = None


_HELPER = _HelperState()


def mark_used() -> None:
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
    """Whether the simulator's compiled code is already on disk (the JIT cache or the
    ahead-of-time module), or the JIT is off: the CLI says it is compiling when it is not."""
    cache = _cache_dir()
    return (
        bool(config.DISABLE_JIT)
        or aot.status() == "built"
        or (cache is not None and (cache / STAMP).exists())
    )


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
    if _HELPER.begun or not _wanted() or aot.load() is not None:
        return  # (with the ahead-of-time module, what needs the JIT compiles in-process)
    _HELPER.begun = True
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
    # this process and its helper share the targets from here: no claim of an earlier,
    # interrupted compile stands (what it finished is in the cache and loads at once)
    shutil.rmtree(cache / CLAIMS, ignore_errors=True)
    (cache / CLAIMS).mkdir(exist_ok=True)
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

    _HELPER.process = helper

    def wait() -> None:
        try:
            helper.wait(timeout=HELPER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            helper.kill()
            helper.wait()
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()

    _HELPER.thread = threading.Thread(target=wait, name="formflight-precompile", daemon=True)
    _HELPER.thread.start()


def cancel() -> None:
    """Stop the helper if it is still compiling (the command it was started for ended
    early, e.g. on a user error); what it already wrote to the cache stays valid."""
    if _HELPER.process is not None and _HELPER.process.poll() is None:
        _HELPER.process.kill()
    if _HELPER.thread is not None:
        _HELPER.thread.join()


def ensure_compiled(load_all: Callable[[], None], first: tuple[str, ...] = ()) -> float | None:
    """On a cold cache, compile the targets ``first`` (this run's own, which the helper does
    not know) and those of :data:`TARGETS` that this process claims first (the helper is
    taking them in the same order), wait for the helper, then load everything
    (``load_all``, which compiles whatever the helper did not deliver). Returns the seconds
    spent, or None when nothing was done (cache warm, JIT disabled, one core, or
    ``FORMFLIGHT_PRECOMPILE=0``). Called once per process, by
    :func:`formflight.worlds.loop.compiled_advance`."""
    cache = _cache_dir()
    if not _wanted() or cache is None or (cache / STAMP).exists():
        return None
    t0 = time.perf_counter()
    for target in first:
        _run(target)
    for target in TARGETS:
        if claim(cache, target):
            _run(target)
    if _HELPER.thread is not None:
        _HELPER.thread.join()
    else:  # a helper of another process may be compiling: wait until it is done
        with open(cache / (STAMP + ".lock"), "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            fcntl.flock(fh, fcntl.LOCK_UN)
    load_all()
    dt = time.perf_counter() - t0
    (cache / STAMP).write_text(f"advance and its stages compiled; last step {dt:.2f} s\n")
    from .cache import cache_base

    if cache.parent == cache_base():  # one of formflight's version folders (not a user's own)
        prune_stale_caches(cache)
    return dt


def claim(cache: Path, target: str) -> bool:
    """Whether this process is the first to claim ``target`` of :data:`TARGETS` in the
    ``cache`` folder (and so compiles it): a claim is a file created exclusively, so of
    two processes asking at once exactly one gets it. Without the claims folder (no helper
    started it) every claim is granted."""
    try:
        fd = os.open(cache / CLAIMS / target.replace(":", "+"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    except OSError:
        return True
    os.close(fd)
    return True


def _run(target: str) -> None:
    """Call ``module:function`` or ``module:function:argument`` (a string argument)."""
    module, function, *argument = target.split(":")
    getattr(importlib.import_module(module), function)(*argument)


def _helper_main() -> int:
    """The helper process: compile each of :data:`TARGETS` that it claims first."""
    cache = _cache_dir()
    for target in TARGETS:
        if cache is None or claim(cache, target):
            _run(target)
    return 0


if __name__ == "__main__":
    sys.exit(_helper_main())
