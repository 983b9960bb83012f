import json

import numpy as np

from formflight.scenario import with_overrides
from formflight.studies.metrics import compute_metrics
from formflight.worlds.batch import run_one, simulate_batch, throughput
from formflight.worlds.sim import simulate


def short(sc, **kw):
    return with_overrides(sc, {"duration_s": 14.0, "settle_s": 3.0, **kw})


def test_batch_matches_single_runs_in_order(paper):
    sc = short(paper)
    runs = [(sc, 1), (with_overrides(sc, {"control.kp": 4.0}), 2), (sc, 3)]
    res = simulate_batch(runs, workers=2, keep_logs=True)
    assert [r.index for r in res] == [0, 1, 2] and all(r.status == "ok" for r in res)
    for r, (s, seed) in zip(res, runs, strict=True):
        single = simulate(s, seed=seed)
        assert np.array_equal(r.log.data, single.log.data)
        m = compute_metrics(single.log)
        assert r.metrics["formation"] == m["formation"]


def test_failures_are_recorded_not_raised(paper):
    bad = short(
        paper,
        **{"disturbances.leader.force_n": [3.0, 0.0, 0.0], "control.ki": 0.0, "control.tilt_max_deg": 5.0},
    )
    r = run_one(bad, 1)
    assert r.status == "failed" and "left the arena" in r.reason
    res = simulate_batch([(short(paper), 1), (bad, 1)])
    assert [x.status for x in res] == ["ok", "failed"]


def test_throughput_counts_vehicle_steps(paper):
    res = simulate_batch([(short(paper), 1)])
    tp = throughput(res, 1.0)
    assert tp["vehicle_steps"] == res[0].physics_steps * 2


def test_runs_on_the_scratch_log_give_what_runs_on_fresh_logs_give(paper):
    """A sweep's runs (log not kept) share one scratch log; a shorter run after a longer one
    sees none of the longer one's rows."""
    long_sc, short_sc = short(paper, duration_s=20.0), short(paper)
    fresh = [run_one(sc, seed, keep_log=True).metrics for sc, seed in ((long_sc, 1), (short_sc, 2))]
    scratch = [run_one(sc, seed).metrics for sc, seed in ((long_sc, 1), (short_sc, 2))]
    for m in fresh + scratch:
        m.pop("timing")
    assert json.dumps(scratch) == json.dumps(fresh)  # to the last bit (and NaN equals NaN)
