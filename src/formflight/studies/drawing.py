"""The paper's figures drawn beside the simulation, in other processes (issue 13).

Importing matplotlib costs about as much as importing numba, and drawing the three figures
about twice that, all in one process after the run. :func:`start` forks a drawing process
*before* the run (Linux, and only while this process has no other thread, as
:func:`formflight.log.start_write_log` forks its CSV writers): it imports
:mod:`formflight.studies.plots` (matplotlib) while this process loads the scenario and
simulates, and forks a worker per figure after the first (matplotlib already imported).
Then :meth:`Drawing.draw` hands over the log (a pickle in a temporary file of the output
folder, so that neither side waits on the other's pipe) and the three figures are drawn at
once, on three processes. The code that draws is :func:`formflight.studies.plots.paper_figures`'s, figure
by figure, so the PNG files are the same bytes (``tests/test_drawing.py``).

Anywhere else, :func:`start` returns None and the caller draws in-process
(:func:`figures`).
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import signal
import sys
import tempfile
import threading
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..log import FlightLog


@dataclass
class DrawHere:
    """The figures drawn in this process, where :func:`start` cannot fork: :meth:`draw`
    draws them (:func:`formflight.studies.plots.paper_figures`), :meth:`wait` returns them."""

    paths: list[Path] = field(default_factory=list)

    def draw(self, log: FlightLog, out_dir: Path, position: str = "true") -> None:
        from .plots import paper_figures  # matplotlib: imported only when drawing

        self.paths = paper_figures(log, out_dir, position)

    def wait(self) -> list[Path]:
        return self.paths

    def cancel(self) -> None:
        """Nothing runs: nothing to end."""


@dataclass
class Drawing:
    """A drawing process started by :func:`start`: :meth:`draw` once, then :meth:`wait`
    (or :meth:`cancel`)."""

    pid: int
    to_child: int  # a pipe: the path of the log's pickle, then closed
    from_child: int  # a pipe: the child's result (JSON), then closed
    sent: bool = False

    def draw(self, log: FlightLog, out_dir: Path, position: str = "true") -> None:
        """Give the process the log and the folder: it draws from now on."""
        out_dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".figures-", suffix=".pickle", dir=out_dir)
        with os.fdopen(fd, "wb") as fh:
            pickle.dump((log, str(out_dir), position), fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.write(self.to_child, tmp.encode())
        os.close(self.to_child)
        self.sent = True

    def wait(self) -> list[Path]:
        """The figures' paths once drawn; OSError if the drawing process failed (its
        traceback went to stderr)."""
        data = _read_all(self.from_child)
        os.close(self.from_child)
        _, status = os.waitpid(self.pid, 0)
        try:
            result = json.loads(data or b"{}")
        except ValueError:
            result = {}
        if os.waitstatus_to_exitcode(status) != 0 or "paths" not in result:
            raise OSError(f"drawing the figures failed: {result.get('error', 'see the error above')}")
        return [Path(p) for p in result["paths"]]

    def cancel(self) -> None:
        """End the process without figures (the command failed before its run was done)."""
        with contextlib.suppress(OSError):
            os.kill(self.pid, signal.SIGKILL)
        for fd in (self.from_child,) if self.sent else (self.to_child, self.from_child):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(self.pid, 0)


def start() -> Drawing | DrawHere:
    """Fork the drawing process (it imports matplotlib now); where forking is not safe or
    possible (not Linux, or another thread runs), a :class:`DrawHere` instead."""
    if sys.platform != "linux" or threading.active_count() != 1:
        return DrawHere()
    r_path, w_path = os.pipe()
    r_res, w_res = os.pipe()
    pid = os.fork()
    if pid == 0:  # the drawing process: never returns
        os.close(w_path)
        os.close(r_res)
        code = 1
        try:
            code = _child(r_path, w_res)
        except BaseException:
            traceback.print_exc()
        finally:
            os._exit(code)
    os.close(r_path)
    os.close(w_res)
    return Drawing(pid, w_path, r_res)


def _read_all(fd: int) -> bytes:
    chunks: list[bytes] = []
    while True:
        b = os.read(fd, 65536)
        if not b:
            return b"".join(chunks)
        chunks.append(b)


def _child(r_path: int, w_res: int) -> int:
    """Import matplotlib, fork one worker per figure after the first (each then waits for
    the log, so all three start drawing the moment it comes), draw the first figure here;
    report the paths (or the error) on ``w_res``."""
    from .plots import PAPER_FIGURES  # matplotlib, while the parent simulates

    workers: list[tuple[int, int]] = []
    for name, axis in PAPER_FIGURES[1:]:
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # a figure's worker: never returns
            os.close(w)
            for _, earlier in workers:  # the other workers' pipes: theirs to end, not ours
                os.close(earlier)
            code = 1
            try:
                tmp = _read_all(r).decode()
                code = 0 if not tmp else _draw_from(tmp, name, axis)
            except BaseException:
                traceback.print_exc()
            finally:
                os._exit(code)
        os.close(r)
        workers.append((pid, w))
    tmp = _read_all(r_path).decode()
    os.close(r_path)
    for _, w in workers:  # the log's path to every worker (or, cancelled, nothing: they end)
        if tmp:
            os.write(w, tmp.encode())
        os.close(w)
    if not tmp:
        for pid, _ in workers:
            os.waitpid(pid, 0)
        os.close(w_res)
        return 0
    error = None
    if _draw_from(tmp, *PAPER_FIGURES[0]) != 0:
        error = f"{PAPER_FIGURES[0][0]}: see the error above"
    for (pid, _), (name, _) in zip(workers, PAPER_FIGURES[1:], strict=True):
        _, status = os.waitpid(pid, 0)
        if os.waitstatus_to_exitcode(status) != 0 and error is None:
            error = f"{name}: see the error above"
    with contextlib.suppress(OSError):
        os.unlink(tmp)
    out_dir = Path(tmp).parent
    result = {"error": error} if error else {"paths": [str(out_dir / name) for name, _ in PAPER_FIGURES]}
    os.write(w_res, json.dumps(result).encode())
    os.close(w_res)
    return 0 if error is None else 1


def _draw_from(tmp: str, name: str, axis: str | None) -> int:
    """Draw figure ``name`` from the log's pickle ``tmp``: 0, or 1 (the traceback to stderr)."""
    try:
        with open(tmp, "rb") as fh:
            log, out, position = pickle.load(fh)
        from .plots import paper_figure

        paper_figure(log, Path(out), name, axis, position)
    except Exception:
        traceback.print_exc()
        return 1
    return 0
