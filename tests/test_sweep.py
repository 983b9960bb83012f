"""formflight.studies.sweep: sweep specs, expansion, resuming, failures, Dask."""

import csv
import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.scenario import ScenarioError
from formflight.studies.sweep import expand_points, load_sweep_spec, run_sweep


def write_spec(tmp_path, body):
    p = tmp_path / "spec.toml"
    p.write_text(body)
    return p


SPEC = """
scenario = "paper"
seeds = 2
[overrides]
duration_s = 12.0
settle_s = 2.0
[[grid]]
key = "control.k_smc"
values = [0.2, 0.8]
[[grid]]
key = "mocap.noise_m"
values = [0.0005, 0.002]
"""


def test_sweep_expansion_grid_and_random(tmp_path):
    spec = load_sweep_spec(write_spec(tmp_path, SPEC))
    pts = expand_points(spec)
    assert len(pts) == 4 and {"control.k_smc": 0.2, "mocap.noise_m": 0.002} in pts
    spec2 = load_sweep_spec(
        write_spec(
            tmp_path,
            SPEC
            + """
[random]
samples = 3
seed = 7
[[random.axes]]
key = "control.kp"
low = 3.0
high = 9.0
[[random.axes]]
key = "formation.n_followers"
low = 1
high = 3
integer = true
""",
        )
    )
    pts2 = expand_points(spec2)
    assert len(pts2) == 12
    assert all(3.0 <= p["control.kp"] <= 9.0 and p["formation.n_followers"] in (1, 2, 3) for p in pts2)
    assert expand_points(spec2) == pts2  # samples are drawn from the spec's own seed


@pytest.mark.parametrize(
    "body,key",
    [
        ("scenario = 'paper'\nseeds = 1\n", "grid"),
        ("scenario = 'paper'\nbogus = 1\n[[grid]]\nkey='control.kp'\nvalues=[1.0]\n", "bogus"),
        ("scenario = 'paper'\n[[grid]]\nkey='control.kp'\nvalues=[-1.0]\n", "control.kp"),
        ("scenario = 'paper'\nseeds = 0\n[[grid]]\nkey='control.kp'\nvalues=[1.0]\n", "seeds"),
    ],
)
def test_bad_sweep_specs_are_refused(tmp_path, body, key):
    with pytest.raises(ScenarioError) as exc:
        load_sweep_spec(write_spec(tmp_path, body))
    assert exc.value.key == key


def read_csv(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _strip(rows):
    return sorted(
        ({k: v for k, v in r.items() if not k.startswith("timing.")} for r in rows), key=lambda r: r["run_id"]
    )


def test_sweep_resumes_without_redoing_runs(tmp_path):
    spec = load_sweep_spec(write_spec(tmp_path, SPEC))
    out = tmp_path / "sweep"
    first = run_sweep(spec, out, workers=1, stop_after=3, plots=False)
    assert first.executed == 3
    # a crash mid-write leaves a cut line: it is ignored and that run redone
    with (out / "runs.jsonl").open("a") as fh:
        fh.write('{"run_id": "cut')
    second = run_sweep(spec, out, workers=1)
    assert second.skipped == 3 and second.executed == 5 and len(second.rows) == 8
    third = run_sweep(spec, out, workers=1)
    assert third.executed == 0
    fresh = run_sweep(spec, tmp_path / "fresh", workers=1, plots=False)
    assert _strip(read_csv(out / "results.csv")) == _strip(read_csv(tmp_path / "fresh" / "results.csv"))
    summary = read_csv(out / "summary.csv")
    assert len(summary) == 4 and all(r["runs"] == "2" for r in summary)
    assert (out / "sweep_control_k_smc.png").exists() and (out / "sweep_heatmap.png").exists()
    assert fresh.executed == 8


def test_sweep_records_failed_runs_and_goes_on(tmp_path):
    spec = load_sweep_spec(
        write_spec(
            tmp_path,
            """
scenario = "paper"
seeds = 1
[overrides]
duration_s = 12.0
settle_s = 2.0
"control.ki" = 0.0
"control.tilt_max_deg" = 5.0
[[grid]]
key = "disturbances.leader.force_n"
values = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]
""",
        )
    )
    res = run_sweep(spec, tmp_path / "s", workers=1)
    status = sorted(r["status"] for r in res.rows)
    assert status == ["failed", "ok"]
    failed = next(r for r in res.rows if r["status"] == "failed")
    assert "left the arena" in failed["reason"]


def test_sweep_on_dask_matches_local(tmp_path):
    import distributed

    spec = load_sweep_spec(write_spec(tmp_path, SPEC.replace("values = [0.0005, 0.002]", "values = [0.001]")))
    local = run_sweep(spec, tmp_path / "local", workers=1, plots=False)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cl:
        remote = run_sweep(spec, tmp_path / "dask", scheduler=cl.scheduler_address, plots=False)
    assert remote.executed == local.executed == 4
    assert _strip(read_csv(tmp_path / "local" / "results.csv")) == _strip(
        read_csv(tmp_path / "dask" / "results.csv")
    )


def _flight(row: dict) -> str:
    """A run's metrics without its timing, comparable (NaN included)."""
    kept = {k: v for k, v in row["metrics"].items() if not k.startswith("timing.")}
    return json.dumps(kept, sort_keys=True)


def test_a_chunk_builds_each_point_once_and_its_runs_stay_independent(tmp_path, monkeypatch):
    """Seeds of one point share the scenario built once for their chunk; each run's metrics
    are what the run alone gives, and a point whose values are refused fails all its runs."""
    from formflight.scenario import load_scenario
    from formflight.studies import sweep

    spec = sweep.SweepSpec(
        scenario="paper", seeds=2, overrides={"duration_s": 12.0, "settle_s": 2.0}, source="test"
    )
    base = load_scenario("paper")
    built = []
    real = sweep.point_scenario
    monkeypatch.setattr(sweep, "point_scenario", lambda *a: built.append(a[2]) or real(*a))
    good, bad = {"control.k_smc": 0.5}, {"control.k_smc": -1.0}
    jobs = [("a", good, 1), ("b", good, 2), ("c", bad, 1), ("d", bad, 2)]
    rows = sweep._run_chunk(base, spec, jobs)
    assert built == [good, bad]
    alone = [sweep._run_chunk(base, spec, [j])[0] for j in jobs[:2]]
    for r, a in zip(rows[:2], alone, strict=True):
        assert _flight(r) == _flight(a)
    assert _flight(rows[0]) != _flight(rows[1])  # two seeds, two flights
    assert [r["status"] for r in rows[2:]] == ["failed", "failed"]
    assert "control.k_smc" in rows[2]["reason"]


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 3000), st.integers(1, 16))
def test_chunks_keep_every_run_in_order_largest_first(n, workers):
    from formflight.studies.sweep import chunked

    todo = list(range(n))
    chunks = chunked(todo, workers)
    assert [j for c in chunks for j in c] == todo
    sizes = [len(c) for c in chunks]
    assert all(1 <= s <= 16 for s in sizes) and sizes == sorted(sizes, reverse=True)
    if n:  # the last chunks are single runs: no worker waits long for another's last chunk
        assert sizes[-1] == 1
