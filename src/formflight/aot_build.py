"""The build of :mod:`formflight.aot`'s module (``python -m formflight.aot_build build``, run
by :func:`formflight.aot.build` and :func:`formflight.aot.start_background_build` in a
process of its own): ``numba.pycc`` compiles the exports into one extension module.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# formflight._jit is imported only once the build has pointed NUMBA_CACHE_DIR at its own
# folder: importing it configures numba's cache (formflight.cache) and imports numba, and a
# build that found the JIT's shared cache loaded the kernels compiled there instead of
# compiling them: its module then differed from the JIT (a different crossing flight)
from .aot import EXPORTS, FAILED, INFO, LOCK, LOOPS, MODULE, _suffix, folder, module_path


def _compile(out_dir: Path) -> Path:
    """Compile :data:`EXPORTS` and :data:`LOOPS` with ``numba.pycc`` into ``out_dir`` (this
    process must run the JIT, with a compile cache of its own: pycc links the kernels'
    LLVM IR, which numba's disk cache does not keep)."""
    import warnings

    from . import _jit  # now, with this process's own compile cache (see the imports above)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba's notice that pycc will be replaced
        from numba.pycc import CC, compiler
    _jit.activate()

    class _ReleaseGil(compiler.Flags):
        """The exported functions release the GIL while they run, as the JIT's kernels do
        (``nogil=True``): a batch's threads run in parallel."""

        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            self.release_gil = True  # type: ignore[assignment]

    compiler.Flags = _ReleaseGil  # type: ignore[misc]
    cc = CC(MODULE)
    cc.output_dir = str(out_dir)
    cc.target_cpu = "host"  # the CPU of this machine, as the JIT compiles for (see folder())
    cc.verbose = False
    for name, (target, args, ret) in EXPORTS.items():
        mod, qual = target.split(":")
        k = getattr(importlib.import_module(mod), qual)
        cc.export(name, f"{ret}({', '.join(args)})")(_forwarder(k, len(args)))
    for name, spec in LOOPS.items():
        mod, fn, arg = spec.split(":")
        func, args, ret = getattr(importlib.import_module(mod), fn)(arg)
        cc.export(name, f"{ret}({', '.join(args)})")(func)
    cc.compile()
    return out_dir / (MODULE + _suffix())


def _forwarder(kernel: Any, n: int) -> Callable[..., Any]:
    """A function of ``n`` arguments that calls ``kernel`` (its own dispatcher, with its own
    options): what pycc exports is a plain function, compiled with the kernel as its callee."""
    names = ", ".join(f"a{i}" for i in range(n))
    from . import _jit

    ns: dict[str, Any] = {"k": _jit.dispatcher(kernel)}
    exec(f"def forward({names}):\n    return k({names})\n", ns)
    return ns["forward"]


def _build_main(argv: list[str]) -> int:
    """``python -m formflight.aot_build build [--background] [--retry] [--into DIR]``: build into
    :func:`formflight.aot.folder`, under its lock (a second builder waits, or with
    ``--background`` leaves)."""
    import argparse
    import fcntl
    import shutil
    import tempfile

    ap = argparse.ArgumentParser(prog="python -m formflight.aot_build")
    ap.add_argument("action", choices=["build"])
    ap.add_argument("--background", action="store_true", help="lowest CPU priority; leave if busy")
    ap.add_argument("--retry", action="store_true", help="build again after a failed build")
    ap.add_argument(
        "--into",
        help="the folder the caller expects (formflight.aot.folder()): refused if the sources differ",
    )
    args = ap.parse_args(argv)
    d = folder()
    if args.into and Path(args.into) != d:  # the sources changed since the caller looked
        print(f"formflight changed since {args.into} was asked for (now {d}): not built", file=sys.stderr)
        return 1
    d.mkdir(parents=True, exist_ok=True)
    if args.background:
        with contextlib.suppress(OSError):
            os.nice(19)
    with open(d / LOCK, "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | (fcntl.LOCK_NB if args.background else 0))
        except OSError:
            return 0  # another process is building it
        if module_path().exists():
            return 0
        if (d / FAILED).exists() and not args.retry:
            return 1
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="formflight-aot-") as tmp:
            os.environ["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba")  # before numba is imported
            try:
                if "numba" in sys.modules:  # it would keep the cache folder it was imported with
                    raise RuntimeError("numba was imported before the build's own compile cache was set")
                built = _compile(Path(tmp) / "out")
            except Exception as exc:
                (d / FAILED).write_text(f"{type(exc).__name__}: {exc}\n")
                return 1
            part = d / (built.name + ".part")
            shutil.copyfile(built, part)
            os.replace(part, module_path())  # whole or not at all
        with contextlib.suppress(FileNotFoundError):
            (d / FAILED).unlink()
        import numpy

        (d / INFO).write_text(
            json.dumps(
                {
                    "built_s": round(time.perf_counter() - t0, 2),
                    "numpy": numpy.__version__,
                    "python": sys.version.split()[0],
                    "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(_build_main(sys.argv[1:]))
