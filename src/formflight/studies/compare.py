"""``compare``: what each of the paper's ideas buys. Every variant of the scenario's table
(``variants.toml``, or its own ``[[variants]]``) runs over the same seeds on the batch
simulator (:mod:`formflight.worlds.batch`); the same seed gives the same noise in every
variant (see ``sim.build_world``), so differences between variants are the variants' own.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..scenario import Scenario, ScenarioError, Variant, with_overrides
from ..worlds.batch import RunResult, simulate_batch
from .metrics import column_value, flatten_metrics


def builtin_variants() -> list[Variant]:
    """The shipped variant table (``variants.toml``)."""
    text = resources.files("formflight").joinpath("variants.toml").read_text()
    return [Variant.model_validate(v) for v in tomllib.loads(text)["variants"]]


def variant_table(sc: Scenario) -> list[Variant]:
    """Built-in variants followed by the scenario's own (a same-named one replaces the
    built-in)."""
    table = {v.name: v for v in builtin_variants()}
    for v in sc.variants:
        table[v.name] = v
    return list(table.values())


def variant_scenario(sc: Scenario, v: Variant) -> Scenario:
    """The scenario with one variant's overrides applied (validated)."""
    base = sc.model_copy(update={"variants": []})
    return with_overrides(base, v.overrides, source=f"variant {v.name}")


COMPARE_COLUMNS: list[tuple[str, str, str]] = [
    # (column, how to get it from a flattened metrics dict, better = "min" | "max" | "")
    ("formation RMS [m]", "formation.rms_error_m", "min"),
    ("max error [m]", "formation.max_error_m", "min"),
    ("e_D RMS [m]", "formation.rms_distance_error_m", "min"),
    ("e_α RMS [°]", "formation.rms_angle_error_deg", "min"),
    ("min sep [m]", "formation.min_separation_m", "max"),
    ("TV/s [m/s³]", "@accel_tv_per_s", "min"),
    ("1-20 Hz RMS [m/s²]", "@accel_band_rms", "min"),
    ("peak [Hz]", "@spectral_peak_hz", ""),
    ("tilt >2 Hz [°]", "@tilt_hf_rms_deg", "min"),
    # how often fly's supervisor would have acted (formflight.ground.safety; counted, not acted on)
    ("safety onsets", "safety.onsets", "min"),
]


@dataclass
class CompareResult:
    """Per variant: the runs, and mean/std of every metric over seeds."""

    variants: list[Variant]
    seeds: list[int]
    runs: dict[str, list[RunResult]]
    summary: list[dict] = field(default_factory=list)
    #: built-in variants that do not apply to the scenario: (name, why)
    skipped: list[tuple[str, str]] = field(default_factory=list)


def run_compare(
    sc: Scenario,
    seeds: Sequence[int],
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
    variants: Sequence[Variant] | None = None,
) -> CompareResult:
    """Run every variant over the same seeds (same noise per seed across variants).

    A built-in variant whose overrides make no valid scenario of ``sc`` (``paper-geometry``
    on followers placed by offsets) is skipped and listed in ``skipped`` with the reason; a
    variant the scenario or the caller names must apply, or its ScenarioError is raised."""
    own = {v.name for v in sc.variants}
    skipped: list[tuple[str, str]] = []
    chosen: list[Variant] = []
    scen = []
    for v in list(variants) if variants is not None else variant_table(sc):
        try:
            scen.append(variant_scenario(sc, v))
        except ScenarioError as exc:
            if variants is not None or v.name in own:
                raise
            skipped.append((v.name, str(exc)))
            continue
        chosen.append(v)
    variants = chosen
    runs = [(s, seed) for s in scen for seed in seeds]
    res = simulate_batch(runs, workers=workers, keep_logs=True, progress=progress)
    by: dict[str, list[RunResult]] = {}
    for k, v in enumerate(variants):
        by[v.name] = res[k * len(seeds) : (k + 1) * len(seeds)]
    out = CompareResult(variants, list(seeds), by, skipped=skipped)
    for v in variants:
        flats = [flatten_metrics(r.metrics) for r in by[v.name] if r.metrics is not None]
        keys = sorted(set().union(*flats)) if flats else []
        entry: dict[str, Any] = {
            "name": v.name,
            "description": v.description,
            "seeds": list(seeds),
            "failed": [r.reason for r in by[v.name] if r.status != "ok"],
        }
        for key in keys:
            vals = np.array([f.get(key, math.nan) for f in flats])
            entry[key] = {
                "mean": float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan,
                "std": float(np.nanstd(vals)) if np.isfinite(vals).any() else math.nan,
            }
        for _col, spec, _ in COMPARE_COLUMNS:
            if spec.startswith("@"):
                vals = np.array([column_value(f, spec) for f in flats])
                entry["followers_worst." + spec[1:]] = {
                    "mean": float(np.nanmean(vals)),
                    "std": float(np.nanstd(vals)),
                }
        out.summary.append(entry)
    return out


def _col_key(spec: str) -> str:
    return "followers_worst." + spec[1:] if spec.startswith("@") else spec


def compare_markdown(cr: CompareResult, scenario: str) -> str:
    """A readable table: mean ± std over seeds, best value per column in bold."""
    lines = [
        f"# formflight compare: {scenario}, {len(cr.seeds)} seeds (same noise per seed)",
        "",
        "| variant | " + " | ".join(c for c, _, _ in COMPARE_COLUMNS) + " |",
        "|---|" + "---|" * len(COMPARE_COLUMNS),
    ]
    best: dict[str, float] = {}
    for col, spec, better in COMPARE_COLUMNS:
        vals = [e.get(_col_key(spec), {}).get("mean", math.nan) for e in cr.summary]
        vals = [v for v in vals if math.isfinite(v)]
        if better and vals:
            best[col] = min(vals) if better == "min" else max(vals)
    for e in cr.summary:
        cells = []
        for col, spec, _ in COMPARE_COLUMNS:
            d = e.get(_col_key(spec), {"mean": math.nan, "std": math.nan})
            txt = f"{d['mean']:.3g} ± {d['std']:.2g}" if math.isfinite(d["mean"]) else "-"
            if col in best and math.isfinite(d["mean"]) and math.isclose(d["mean"], best[col], rel_tol=1e-12):
                txt = f"**{txt}**"
            cells.append(txt)
        name = e["name"] + (f" ({len(e['failed'])} failed)" if e["failed"] else "")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Formation errors use true positions over the settled window; chattering columns are the "
        "worst follower's. Safety onsets: how often a rule of fly's supervisor (geofence, arena, "
        "separation, mocap loss) began to hold, over all vehicles (counted; the run is not "
        'supervised unless safety.in_simulation = "act"). Best value per column in bold '
        "(largest for min separation).",
        "",
    ]
    lines += [f"- **{e['name']}**: {e['description']}" for e in cr.summary]
    lines += [
        f"- **{name}** flew exactly as **{same}** (every metric's mean and spread over the seeds "
        "equal): what it changes does not reach this scenario's flight (a law of your own, for "
        "instance, may not read the parameters it sets)"
        for name, same in same_flights(cr.summary)
    ]
    lines += [f"- not run on this scenario: **{name}** ({why})" for name, why in cr.skipped]
    return "\n".join(lines) + "\n"


def same_flights(summary: list[dict]) -> list[tuple[str, str]]:
    """(variant, the first variant before it) pairs whose metrics are all equal, the timing
    (wall-clock) figures aside: variants that changed nothing of the flight."""

    def flight(e: dict) -> dict:
        return {
            k: v for k, v in e.items() if isinstance(v, dict) and not k.startswith("timing.") and k != "seeds"
        }

    out = []
    for k, e in enumerate(summary):
        if e["failed"]:
            continue
        mine = flight(e)
        for other in summary[:k]:
            if not other["failed"] and flight(other) == mine and mine:
                out.append((e["name"], other["name"]))
                break
    return out


def write_compare(cr: CompareResult, out: Path, scenario: str) -> list[Path]:
    """compare.json, compare.md, bar charts and overlaid command spectra."""
    from .metrics import command_spectrum
    from .plots import bar_chart, spectra_plot

    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "compare.json", out / "compare.md"]
    paths[0].write_text(json.dumps({"scenario": scenario, "variants": cr.summary}, indent=2))
    paths[1].write_text(compare_markdown(cr, scenario))
    names = [e["name"] for e in cr.summary]

    def series(spec: str) -> tuple[np.ndarray, np.ndarray]:
        d = [e.get(_col_key(spec), {"mean": math.nan, "std": math.nan}) for e in cr.summary]
        return np.array([x["mean"] for x in d]), np.array([x["std"] for x in d])

    paths.append(
        bar_chart(
            names,
            {
                "formation RMS [m]": series("formation.rms_error_m"),
                "max error [m]": series("formation.max_error_m"),
            },
            out / "formation_error.png",
            f"Formation error per variant ({scenario})",
        )
    )
    paths.append(
        bar_chart(
            names,
            {
                "TV/s [m/s³]": series("@accel_tv_per_s"),
                "1-20 Hz RMS [m/s²]": series("@accel_band_rms"),
                "tilt >2 Hz [°]": series("@tilt_hf_rms_deg"),
            },
            out / "chattering.png",
            f"Command activity of the worst follower ({scenario})",
        )
    )
    curves = {}
    for name in ("baseline", "filter-reference", "filter-both", "smc-sign", "improved"):
        runs = cr.runs.get(name)
        if runs and runs[0].log is not None and len(runs[0].log.names) > 1:
            curves[name] = command_spectrum(runs[0].log, 1)
    if curves:
        paths.append(
            spectra_plot(
                curves,
                out / "spectra.png",
                # latent bug: crashes if the first variant's first run failed (log None)
                f"Commanded acceleration of {cr.runs[names[0]][0].log.names[1]}, seed {cr.seeds[0]}",  # type: ignore[union-attr]
            )
        )
    return paths
