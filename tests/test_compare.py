"""formflight.studies.compare: the variant table and the compare study."""

import json

import numpy as np
import pytest

from formflight.scenario import ScenarioError, Variant, with_overrides
from formflight.studies.compare import (
    builtin_variants,
    compare_markdown,
    run_compare,
    same_flights,
    variant_scenario,
    variant_table,
    write_compare,
)
from formflight.studies.metrics import flatten_metrics
from formflight.worlds.sim import build_world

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
    "feedforward-estimated",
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


def test_variants_that_do_not_apply_are_skipped_with_the_reason():
    from formflight.scenario import load_scenario
    from formflight.studies.compare import compare_markdown, run_compare

    sc = load_scenario("wedge_switch")
    cr = run_compare(
        sc.model_copy(
            update={
                "duration_s": 12.0,
                "settle_s": 2.0,
                "formation": sc.formation.model_copy(update={"changes": []}),
            }
        ),
        seeds=[0],
        variants=None,
    )
    assert [n for n, _ in cr.skipped] == ["paper-geometry"]
    assert "followers[0].angle_deg" in cr.skipped[0][1]
    assert "not run on this scenario: **paper-geometry**" in compare_markdown(cr, "wedge_switch")
    assert "improved" in cr.runs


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


def test_a_variant_that_changes_nothing_is_named_as_such(paper):
    base = next(v for v in builtin_variants() if v.name == "baseline")
    other = next(v for v in builtin_variants() if v.name == "improved")
    again = base.model_copy(update={"name": "baseline-again"})
    cr = run_compare(short(paper), [1], variants=[base, other, again])
    assert same_flights(cr.summary) == [("baseline-again", "baseline")]
    md = compare_markdown(cr, "paper")
    assert "**baseline-again** flew exactly as **baseline**" in md and "**improved** flew" not in md


def test_compare_markdown_marks_best(paper):
    vs = [v for v in builtin_variants() if v.name in ("baseline", "improved")]
    cr = run_compare(short(paper), [3], variants=vs)
    md = compare_markdown(cr, "paper")
    improved_line = next(ln for ln in md.splitlines() if ln.startswith("| improved"))
    assert improved_line.split("|")[2].strip().startswith("**")  # lowest formation RMS


def test_flatten_metrics():
    f = flatten_metrics({"a": {"b": 1.0, "c": [1, 2], "d": True}, "e": "x"})
    assert f == {"a.b": 1.0, "a.c.x": 1.0, "a.c.y": 2.0, "a.d": 1.0}
