"""formflight.studies.drawing: the figures drawn in other processes are the same files as
drawn in-process, a cancelled drawing process ends, and a failed one says which figure.

The drawing process forks, which this module refuses while other threads run (a pytest-xdist
worker has some): each case runs in a fresh interpreter."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from formflight.studies.plots import paper_figures

pytestmark = pytest.mark.xdist_group("aot")  # one worker for the CPU-heavy start-up tests

SCRIPT = r"""
import json, sys
from pathlib import Path
from formflight.studies import drawing
d = drawing.start()
assert d is not None, "no fork here"
from formflight.log import read_log
log = read_log(Path(sys.argv[1]))
mode = sys.argv[3]
if mode == "cancel":
    d.cancel()
    print(json.dumps({"cancelled": True}))
    sys.exit(0)
if mode == "broken":
    log.meta.pop("arena")
d.draw(log, Path(sys.argv[2]))
try:
    paths = d.wait()
except OSError as exc:
    print(json.dumps({"error": str(exc)}))
    sys.exit(0)
print(json.dumps({"paths": [str(p) for p in paths]}))
"""


@pytest.fixture(scope="module")
def logged(tmp_path_factory, paper_run):
    from formflight.log import write_log

    res, _ = paper_run
    folder = tmp_path_factory.mktemp("log")
    write_log(res.log, folder)
    return folder, res.log


def _run(log_dir, out_dir, mode):
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(log_dir), str(out_dir), mode],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        preexec_fn=lambda: os.nice(19),  # beside the suite's real-time flights (tests/test_aot.py)
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stderr


def test_the_figures_are_the_same_bytes_as_drawn_in_process(logged, tmp_path):
    log_dir, log = logged
    got, _ = _run(log_dir, tmp_path / "forked", "draw")
    here = paper_figures(log, tmp_path / "here")
    assert [p.rsplit("/", 1)[1] for p in got["paths"]] == [p.name for p in here]
    for p, q in zip(got["paths"], here, strict=True):
        assert Path(p).read_bytes() == q.read_bytes(), q.name
    # the log's pickle, handed over in the output folder, is gone
    assert sorted(p.name for p in (tmp_path / "forked").iterdir()) == sorted(p.name for p in here)


def test_a_cancelled_drawing_process_ends_and_draws_nothing(logged, tmp_path):
    got, _ = _run(logged[0], tmp_path / "none", "cancel")
    assert got == {"cancelled": True}
    assert not (tmp_path / "none").exists()


def test_a_failed_figure_is_named(logged, tmp_path):
    got, err = _run(logged[0], tmp_path / "broken", "broken")
    assert "trajectory.png" in got["error"] and "KeyError" in err
