import csv
import subprocess
import sys

import numpy as np

from formflight.log import LOG_FIELDS, read_log, write_log


def test_round_trip_and_csv_readable(paper_run, tmp_path):
    res, _ = paper_run
    paths = write_log(res.log, tmp_path)
    assert {p.name for p in paths} >= {"log_leader.csv", "log_follower1.csv", "events.csv", "log.npz"}
    back = read_log(tmp_path)
    assert np.array_equal(back.data, res.log.data) and back.names == res.log.names
    assert back.meta == res.log.meta
    with (tmp_path / "log_follower1.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", *LOG_FIELDS]
    assert len(rows) - 1 == len(res.log.t)
    k = len(rows) // 2
    assert np.isclose(
        float(rows[k][1 + LOG_FIELDS.index("x")]),
        res.log.data[k - 1, 1, LOG_FIELDS.index("x")],
        rtol=1e-6,
        atol=1e-7,
    )
    with (tmp_path / "events.csv").open() as fh:
        ev = list(csv.DictReader(fh))
    assert any(e["event"] == "phase" and e["value"] == "landed" for e in ev)


# in a process of its own: a test worker runs threads of its own, and the log is written in
# forked processes only when no other thread could be copied mid-operation
BACKGROUND = r"""
import sys, threading
from pathlib import Path
from formflight.log import read_log, start_write_log
log = read_log(Path(sys.argv[1]))
out = Path(sys.argv[2])
assert threading.active_count() == 1
w = start_write_log(log, out)
print(len(w.pids))
try:
    print(",".join(p.name for p in w.wait()))
except OSError as exc:
    print("error:", exc)
"""


def _background(src, out):
    r = subprocess.run(
        [sys.executable, "-c", BACKGROUND, str(src), str(out)], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines(), r.stderr


def test_background_writers_write_the_same_files(paper_run, tmp_path):
    res, _ = paper_run
    write_log(res.log, tmp_path / "here")
    (pids, names), _ = _background(tmp_path / "here" / "log.npz", tmp_path / "forked")
    assert int(pids) == len(res.log.names) + 1  # one writer per vehicle's CSV, one for the rest
    assert set(names.split(",")) == {p.name for p in (tmp_path / "here").iterdir()}
    for p in (tmp_path / "here").iterdir():
        assert (tmp_path / "forked" / p.name).read_bytes() == p.read_bytes(), p.name


def test_a_failed_background_writer_is_reported_by_file(paper_run, tmp_path):
    res, _ = paper_run
    write_log(res.log, tmp_path / "here")
    (tmp_path / "forked" / "log_follower1.csv").mkdir(parents=True)  # cannot be written as a file
    (_, msg), stderr = _background(tmp_path / "here" / "log.npz", tmp_path / "forked")
    assert msg == "error: writing log_follower1.csv failed (see the error above)"
    assert "IsADirectoryError" in stderr
    leader = "log_leader.csv"
    assert (tmp_path / "forked" / leader).read_bytes() == (tmp_path / "here" / leader).read_bytes()
