import csv
import json

import numpy as np
import pytest

from formflight.scenario import ScenarioError, Variant, with_overrides
from formflight.sim import build_world
from formflight.study import (
    builtin_variants,
    compare_markdown,
    expand_points,
    flatten_metrics,
    load_sweep_spec,
    run_compare,
    run_sweep,
    variant_scenario,
    variant_table,
    write_compare,
)

EXPECTED = [
    "baseline",
    "filter-reference",
    "filter-both",
    "filter-recursive",
    "damping",
    "acceleration-differenced",
    "smc-sign",
    "smc-smooth",
    "feedforward",
    "improved",
    "paper-geometry",
]


def short(sc):
    return with_overrides(sc, {"duration_s": 12.0, "settle_s": 2.0})


def test_variant_table_has_the_named_variants_and_valid_overrides(paper):
    names = [v.name for v in builtin_variants()]
    assert names == EXPECTED
    for v in builtin_variants():
        s = variant_scenario(paper, v)  # every variant validates on the paper scenario
        for key, value in v.overrides.items():
            sec, attr = key.split(".")
            assert getattr(getattr(s, sec), attr) == value
    base = variant_scenario(paper, builtin_variants()[0])
    assert (base.control.velocity_filter, base.control.feedforward, base.control.smc) == (
        "none",
        "none",
        "off",
    )


def test_scenario_can_add_and_replace_variants(paper):
    sc = paper.model_copy(
        update={
            "variants": [
                Variant(name="mine", overrides={"control.kp": 4.0}),
                Variant(name="baseline", overrides={"control.kd": 3.0}),
            ]
        }
    )
    table = {v.name: v for v in variant_table(sc)}
    assert "mine" in table and table["baseline"].overrides == {"control.kd": 3.0}
    bad = paper.model_copy(update={"variants": [Variant(name="bad", overrides={"control.kp": -1})]})
    with pytest.raises(ScenarioError, match="variant bad"):
        variant_scenario(bad, variant_table(bad)[-1])


def test_same_noise_across_variants(paper):
    worlds = [build_world(variant_scenario(paper, v), 5)[0] for v in builtin_variants()]
    for w in worlds[1:]:
        assert np.array_equal(w.mnoise, worlds[0].mnoise)
        assert np.array_equal(w.mmiss, worlds[0].mmiss)
        assert np.array_equal(w.lloss, worlds[0].lloss)


def test_compare_writes_json_markdown_and_plots(paper, tmp_path):
    vs = [v for v in builtin_variants() if v.name in ("baseline", "filter-both", "improved")]
    cr = run_compare(short(paper), [1, 2], variants=vs)
    paths = write_compare(cr, tmp_path, "paper")
    data = json.loads((tmp_path / "compare.json").read_text())
    assert [v["name"] for v in data["variants"]] == ["baseline", "filter-both", "improved"]
    e = data["variants"][0]
    assert e["seeds"] == [1, 2] and set(e["formation.rms_error_m"]) == {"mean", "std"}
    assert "chattering.follower1.accel_tv_per_s" in e and "timing.real_time_factor" in e
    md = (tmp_path / "compare.md").read_text()
    assert md.count("**") >= 2 and "| improved |" in md
    assert {p.name for p in paths} >= {"formation_error.png", "chattering.png", "spectra.png"}
    # filtering both velocities cuts command activity (a claim the simulation must show)
    tv = {v["name"]: v["followers_worst.accel_tv_per_s"]["mean"] for v in data["variants"]}
    assert tv["filter-both"] < 0.5 * tv["baseline"]


def test_flatten_metrics():
    f = flatten_metrics({"a": {"b": 1.0, "c": [1, 2], "d": True}, "e": "x"})
    assert f == {"a.b": 1.0, "a.c.x": 1.0, "a.c.y": 2.0, "a.d": 1.0}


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


def test_compare_markdown_marks_best(paper):
    vs = [v for v in builtin_variants() if v.name in ("baseline", "improved")]
    cr = run_compare(short(paper), [3], variants=vs)
    md = compare_markdown(cr, "paper")
    improved_line = next(ln for ln in md.splitlines() if ln.startswith("| improved"))
    assert improved_line.split("|")[2].strip().startswith("**")  # lowest formation RMS
