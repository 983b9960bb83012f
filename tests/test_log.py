import csv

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
