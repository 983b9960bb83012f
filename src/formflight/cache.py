"""Where numba keeps formflight's compiled code: one folder per version of the sources.

Explicit, not a side effect of ``import formflight``: :func:`configure` runs when a module
that compiles (``formflight._jit``, ``formflight.precompile``) is first imported, before any
kernel is defined, so commands that compile nothing (``--help``, the mocap reader process)
never hash the sources. A user's own ``NUMBA_CACHE_DIR`` wins.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
from pathlib import Path

from . import __version__

_configured = False


def cache_base() -> Path:
    """The folder that holds one compile cache per formflight version:
    ``$FORMFLIGHT_CACHE_DIR`` if set (the test suite sets its own), else
    ``$XDG_CACHE_HOME/formflight/numba`` (``~/.cache/formflight/numba``)."""
    own = os.environ.get("FORMFLIGHT_CACHE_DIR")
    if own:
        return Path(own)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "formflight" / "numba"


def jit_disabled() -> bool:
    """Whether numba's JIT is off (``NUMBA_DISABLE_JIT`` set and not 0: the kernels run as
    plain Python), read from the environment as numba reads it, without importing numba."""
    return os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0")


@functools.cache
def source_hash() -> str:
    """A hash (hex) of formflight's version and every source file: what its compiled code
    was compiled from (the JIT cache's folder, :mod:`formflight.aot`'s module)."""
    src = Path(__file__).resolve().parent
    h = hashlib.sha1(__version__.encode())
    for p in sorted(src.rglob("*.py")):
        h.update(p.relative_to(src).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def configure() -> None:
    """Point numba's on-disk cache at a folder keyed by a hash of formflight's sources.

    numba invalidates a cached function only when *its own* file changes, not when a
    function it calls (and inlines) changes in another module, so a stale kernel could
    survive an edit or an upgrade. Keying the folder by the whole package's source makes
    every version compile once and never mix. ``NUMBA_CACHE_DIR`` set by the user wins.

    Nothing is deleted here: two checkouts (a developer's and CI's) share the base folder
    and must not remove each other's cache mid-run. Versions unused for
    :data:`formflight.precompile.PRUNE_AFTER_DAYS` are pruned after a cold compile
    (``formflight.precompile.prune_stale_caches``).
    """
    global _configured
    if _configured or os.environ.get("NUMBA_CACHE_DIR"):
        _configured = True
        return
    _configured = True
    target = cache_base() / source_hash()[:16]
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only home: numba falls back to its own default locations
    os.environ["NUMBA_CACHE_DIR"] = str(target)
    if "numba" in sys.modules:
        sys.modules["numba"].config.CACHE_DIR = str(target)
