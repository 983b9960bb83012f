"""Studies: ``compare`` (what each of the paper's ideas buys) and ``sweep`` (Monte Carlo over
gains, noise, disturbances, ... locally or on a Dask cluster).

Both run on the batch simulator (:mod:`formflight.batch`). Every run is identified by its
parameters and seed; the same seed gives the same noise in every variant or sweep point
(see ``sim.build_world``), so differences between variants are the variants' own.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import itertools
import json
import math
import os
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .batch import RunResult, run_one, simulate_batch
from .errors import UserError
from .scenario import Scenario, ScenarioError, Variant, load_scenario, with_overrides
from .ui import console, progress

# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


def flatten_metrics(m: dict, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a metrics dict as dotted keys (``formation.rms_error_m``...);
    two-element lists become ``.x``/``.y``."""
    out: dict[str, float] = {}
    for k, v in m.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, key + "."))
        elif isinstance(v, (bool, int | float)):
            out[key] = float(v)
        elif isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float) for x in v):
            out[key + ".x"], out[key + ".y"] = float(v[0]), float(v[1])
    return out


def follower_worst(flat: dict[str, float], metric: str) -> float:
    """Largest value of a chattering metric over the followers of a flattened metrics dict."""
    vals = [
        v
        for k, v in flat.items()
        if k.startswith("chattering.") and k.endswith("." + metric) and not k.startswith("chattering.leader.")
    ]
    vals = [v for v in vals if math.isfinite(v)]
    return max(vals) if vals else math.nan


# ---------------------------------------------------------------------------------------
# compare
# ---------------------------------------------------------------------------------------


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
    # how often fly's supervisor would have acted (formflight.safety; counted, not acted on)
    ("safety onsets", "safety.onsets", "min"),
]


def _column_value(flat: dict[str, float], spec: str) -> float:
    return follower_worst(flat, spec[1:]) if spec.startswith("@") else flat.get(spec, math.nan)


@dataclass
class CompareResult:
    """Per variant: the runs, and mean/std of every metric over seeds."""

    variants: list[Variant]
    seeds: list[int]
    runs: dict[str, list[RunResult]]
    summary: list[dict] = field(default_factory=list)


def run_compare(
    sc: Scenario,
    seeds: Sequence[int],
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
    variants: Sequence[Variant] | None = None,
) -> CompareResult:
    """Run every variant over the same seeds (same noise per seed across variants)."""
    variants = list(variants) if variants is not None else variant_table(sc)
    scen = [variant_scenario(sc, v) for v in variants]
    runs = [(s, seed) for s in scen for seed in seeds]
    res = simulate_batch(runs, workers=workers, keep_logs=True, progress=progress)
    by: dict[str, list[RunResult]] = {}
    for k, v in enumerate(variants):
        by[v.name] = res[k * len(seeds) : (k + 1) * len(seeds)]
    out = CompareResult(variants, list(seeds), by)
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
                vals = np.array([_column_value(f, spec) for f in flats])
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
    return "\n".join(lines) + "\n"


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


# ---------------------------------------------------------------------------------------
# sweep
# ---------------------------------------------------------------------------------------

SPECIAL_KEYS = {"formation.n_followers"}


@dataclass
class SweepSpec:
    """A sweep: base scenario, fixed overrides, grid and random axes, seeds per point."""

    scenario: str
    seeds: int = 4
    seed0: int = 0
    overrides: dict[str, Any] = field(default_factory=dict)
    grid: list[tuple[str, list[Any]]] = field(default_factory=list)
    random_axes: list[dict] = field(default_factory=list)
    samples: int = 0
    sample_seed: int = 0
    source: str = "sweep"

    @property
    def axes(self) -> list[str]:
        return [k for k, _ in self.grid] + [a["key"] for a in self.random_axes]


def load_sweep_spec(path: Path) -> SweepSpec:
    """Read and check a sweep spec (TOML)::

        scenario = "paper"          # shipped name or path (relative to the spec)
        seeds = 4                    # runs per point
        [overrides]                  # fixed changes, dotted keys
        duration_s = 30.0
        [[grid]]                     # every combination of the grid axes
        key = "control.k_smc"
        values = [0.1, 0.5, 1.0]
        [random]                     # and/or random samples of other axes
        samples = 16
        seed = 0
        [[random.axes]]
        key = "control.kp"
        low = 3.0
        high = 10.0
        log = false

    Keys are any scenario keys (``mocap.noise_m``, ``control.weights``,
    ``followers[0].angle_deg``, ``disturbances.leader.force_n``...) plus
    ``formation.n_followers`` (followers evenly spaced on the leader's circle).
    """
    src = str(path)
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ScenarioError("SPEC", src, f"cannot be read: {exc.strerror}", "formflight") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("(file)", src, f"is not valid TOML: {exc}", src) from None
    allowed = {"scenario", "seeds", "seed0", "overrides", "grid", "random"}
    for key in data:
        if key not in allowed:
            raise ScenarioError(key, data[key], f"unknown key; allowed: {', '.join(sorted(allowed))}", src)
    scen = data.get("scenario", "paper")
    if not isinstance(scen, str):
        raise ScenarioError("scenario", scen, "must be a shipped name or a path", src)
    if scen.endswith(".toml") and not Path(scen).is_absolute():
        scen = str((Path(path).parent / scen).resolve())
    seeds = data.get("seeds", 4)
    if not isinstance(seeds, int) or seeds < 1:
        raise ScenarioError("seeds", seeds, "must be a whole number >= 1", src)
    grid = []
    for k, ax in enumerate(data.get("grid", [])):
        if set(ax) - {"key", "values"} or "key" not in ax or "values" not in ax:
            raise ScenarioError(f"grid[{k}]", ax, "needs exactly key and values", src)
        if not isinstance(ax["values"], list) or not ax["values"]:
            raise ScenarioError(f"grid[{k}].values", ax["values"], "must be a non-empty list", src)
        grid.append((str(ax["key"]), list(ax["values"])))
    rnd = data.get("random", {})
    raxes = []
    for k, ax in enumerate(rnd.get("axes", [])):
        if set(ax) - {"key", "low", "high", "log", "integer"} or not {"key", "low", "high"} <= set(ax):
            raise ScenarioError(
                f"random.axes[{k}]", ax, "needs key, low, high (and optionally log, integer)", src
            )
        if not ax["low"] < ax["high"] or (ax.get("log") and ax["low"] <= 0):
            raise ScenarioError(f"random.axes[{k}].low", ax["low"], "must be < high (and > 0 for log)", src)
        raxes.append(dict(ax))
    samples = int(rnd.get("samples", 0))
    if raxes and samples < 1:
        raise ScenarioError("random.samples", samples, "must be >= 1 when random axes are given", src)
    if not grid and not raxes and seeds < 2:
        raise ScenarioError(
            "grid", [], "a sweep needs a grid or random axis, or seeds >= 2 (Monte Carlo)", src
        )
    spec = SweepSpec(
        scenario=scen,
        seeds=seeds,
        seed0=int(data.get("seed0", 0)),
        overrides=dict(data.get("overrides", {})),
        grid=grid,
        random_axes=raxes,
        samples=samples,
        sample_seed=int(rnd.get("seed", 0)),
        source=src,
    )
    # every point must make a valid scenario: check them all now, before any run
    base = load_scenario(spec.scenario)
    for params in expand_points(spec):
        point_scenario(base, spec, params)
    return spec


def expand_points(spec: SweepSpec) -> list[dict[str, Any]]:
    """All parameter points: the grid's cartesian product, each combined with every random
    sample (drawn once, from ``random.seed``)."""
    grid_pts = [
        dict(zip([k for k, _ in spec.grid], combo, strict=True))
        for combo in itertools.product(*[v for _, v in spec.grid])
    ] or [{}]
    if not spec.random_axes:
        return grid_pts
    rng = np.random.default_rng(spec.sample_seed)
    samples = []
    for _ in range(spec.samples):
        s = {}
        for ax in spec.random_axes:
            lo, hi = float(ax["low"]), float(ax["high"])
            v = math.exp(rng.uniform(math.log(lo), math.log(hi))) if ax.get("log") else rng.uniform(lo, hi)
            s[ax["key"]] = int(round(v)) if ax.get("integer") else float(v)
        samples.append(s)
    return [{**g, **s} for g in grid_pts for s in samples]


def point_scenario(base: Scenario, spec: SweepSpec, params: dict[str, Any]) -> Scenario:
    """The scenario of one sweep point (fixed overrides, then the point's values)."""
    over = dict(spec.overrides)
    n_f = None
    for k, v in params.items():
        if k == "formation.n_followers":
            n_f = int(v)
        else:
            over[k] = v
    if n_f is not None:
        if n_f < 1:
            raise ScenarioError("formation.n_followers", n_f, "must be >= 1", spec.source)
        d = base.followers[0].distance_m if base.followers else base.d_lc
        over["followers"] = [
            {"name": f"follower{k}", "angle_deg": 360.0 * k / (n_f + 1), "distance_m": d}
            for k in range(1, n_f + 1)
        ]
    try:
        return with_overrides(base, over, source=spec.source)
    except ScenarioError as exc:
        raise ScenarioError(
            exc.key, exc.value, f"{exc.allowed} (at sweep point {params})", spec.source
        ) from None


def run_id(params: dict[str, Any], seed: int) -> str:
    """Stable identifier of one run (parameters + seed)."""
    blob = json.dumps({"p": params, "s": seed}, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def _run_task(base: Scenario, spec: SweepSpec, params: dict[str, Any], seed: int) -> dict:
    """One sweep run -> a flat result row (runs anywhere: thread, process, Dask worker)."""
    try:
        sc = point_scenario(base, spec, params)
    except ScenarioError as exc:
        return {"status": "failed", "reason": str(exc), "metrics": {}}
    r = run_one(sc, seed)
    return {
        "status": r.status,
        "reason": r.reason,
        "metrics": flatten_metrics(r.metrics) if r.metrics else {},
    }


def _run_chunk(base: Scenario, spec: SweepSpec, jobs: list[tuple[str, dict, int]]) -> list[dict]:
    return [{"run_id": rid, "params": p, "seed": s, **_run_task(base, spec, p, s)} for rid, p, s in jobs]


@dataclass
class SweepOutcome:
    rows: list[dict]
    executed: int
    skipped: int
    paths: list[Path]


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    stop_after: int | None = None,
    plots: bool = True,
) -> SweepOutcome:
    """Run (or resume) a sweep, writing results into ``out``.

    Finished runs are appended to ``out/runs.jsonl`` as they complete (flushed), so an
    interrupted sweep resumes without redoing them. Local runs use ``workers`` processes
    (default: all cores); ``scheduler`` sends the same tasks to a ``dask.distributed``
    cluster. ``stop_after`` ends after that many new runs (used to test resuming).
    """
    out.mkdir(parents=True, exist_ok=True)
    base = load_scenario(spec.scenario)
    points = expand_points(spec)
    jobs = [(run_id(p, spec.seed0 + s), p, spec.seed0 + s) for p in points for s in range(spec.seeds)]
    done_path = out / "runs.jsonl"
    done: dict[str, dict] = {}
    if done_path.exists():
        for line in done_path.read_text().splitlines():
            try:
                row = json.loads(line)
                done[row["run_id"]] = row
            except (json.JSONDecodeError, KeyError):
                continue  # a line cut by a crash: that run is redone
    todo = [j for j in jobs if j[0] not in done]
    skipped = len(jobs) - len(todo)
    if stop_after is not None:
        todo = todo[:stop_after]
    executed = 0
    if done_path.exists() and done_path.stat().st_size > 0:
        with done_path.open("rb") as fb:
            fb.seek(-1, os.SEEK_END)
            cut = fb.read(1) != b"\n"
        if cut:  # the last line was cut by a crash: start the next record on a new line
            with done_path.open("a") as fh:
                fh.write("\n")
    with done_path.open("a") as fh:

        def record(rows: list[dict]) -> None:
            nonlocal executed
            for row in rows:
                fh.write(json.dumps(row) + "\n")
                done[row["run_id"]] = row
                executed += 1
            fh.flush()
            os.fsync(fh.fileno())
            if progress:
                progress(skipped + executed, len(jobs))

        if progress:
            progress(skipped, len(jobs))
        n_workers = max(1, workers or os.cpu_count() or 1)
        size = max(1, min(16, math.ceil(len(todo) / (4 * n_workers))))  # steady progress, little overhead
        chunks = [todo[k : k + size] for k in range(0, len(todo), size)]
        if scheduler:
            try:
                from distributed import Client, as_completed
            except ImportError:
                raise ScenarioError(
                    "--scheduler",
                    scheduler,
                    "needs the dask extra: pip install 'formflight[dask]'",
                    "formflight",
                ) from None
            with Client(scheduler) as client:
                base_f = client.scatter(base, broadcast=True)
                futs = [client.submit(_run_chunk, base_f, spec, ch, pure=False) for ch in chunks]
                for fut in as_completed(futs):
                    record(fut.result())
        elif (workers or os.cpu_count() or 1) > 1 and len(chunks) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor
            from concurrent.futures import as_completed as cf_completed

            with ProcessPoolExecutor(
                max_workers=workers or os.cpu_count(), mp_context=mp.get_context("spawn")
            ) as pool:
                futs = [pool.submit(_run_chunk, base, spec, ch) for ch in chunks]
                for fut in cf_completed(futs):
                    record(fut.result())
        else:
            for ch in chunks:
                record(_run_chunk(base, spec, ch))
    rows = [done[j[0]] for j in jobs if j[0] in done]
    paths = write_sweep_tables(spec, rows, out)
    if plots and len(rows) == len(jobs):
        paths += sweep_plots(spec, rows, out)
    return SweepOutcome(rows, executed, skipped, paths)


KEY_METRICS = [
    "formation.rms_error_m",
    "formation.max_error_m",
    "formation.min_separation_m",
    "flight.leader_tracking_rms_m",
]


def _param_str(v: Any) -> str:
    return json.dumps(v) if isinstance(v, list | dict) else str(v)


def write_sweep_tables(spec: SweepSpec, rows: list[dict], out: Path) -> list[Path]:
    """results.csv (one row per run) and summary.csv (one row per parameter point)."""
    axes = spec.axes
    mkeys = sorted(set().union(*[r["metrics"].keys() for r in rows])) if rows else []
    res_path = out / "results.csv"
    with res_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run_id", *axes, "seed", "status", "reason", *mkeys])
        for r in rows:
            w.writerow(
                [
                    r["run_id"],
                    *[_param_str(r["params"].get(a)) for a in axes],
                    r["seed"],
                    r["status"],
                    r["reason"],
                    *[r["metrics"].get(k, "") for k in mkeys],
                ]
            )
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(json.dumps(r["params"], sort_keys=True), []).append(r)
    sum_path = out / "summary.csv"
    with sum_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        cols = []
        worst = ["chattering.worst_follower.accel_tv_per_s", "chattering.worst_follower.accel_band_rms"]
        for k in [*KEY_METRICS, *worst]:
            cols += [k + ".mean", k + ".std"]
        w.writerow([*axes, "runs", "failed", *cols])
        for g in groups.values():
            ok = [r for r in g if r["status"] == "ok"]
            vals = []
            for k in [*KEY_METRICS, "@accel_tv_per_s", "@accel_band_rms"]:
                xs = np.array([(_column_value(r["metrics"], k)) for r in ok]) if ok else np.array([])
                xs = xs[np.isfinite(xs)] if len(xs) else xs
                vals += [f"{xs.mean():.6g}" if len(xs) else "", f"{xs.std():.6g}" if len(xs) else ""]
            w.writerow([*[_param_str(g[0]["params"].get(a)) for a in axes], len(g), len(g) - len(ok), *vals])
    return [res_path, sum_path]


def sweep_plots(spec: SweepSpec, rows: list[dict], out: Path) -> list[Path]:
    """A plot of key metrics against each swept numeric axis, and a heat map for two grid axes."""
    from .plots import heat_map, line_plot

    paths: list[Path] = []
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return paths
    for a in spec.axes:
        xs = sorted({r["params"][a] for r in ok if isinstance(r["params"].get(a), int | float)})
        if len(xs) < 2 or len(xs) > 50:
            if len(xs) <= 50:
                continue
            edges = np.quantile([r["params"][a] for r in ok], np.linspace(0, 1, 11))
            xs = list(0.5 * (edges[1:] + edges[:-1]))
        ys = {}
        for label, key in (
            ("formation RMS [m]", "formation.rms_error_m"),
            ("TV/s worst follower / 1000", "@accel_tv_per_s"),
        ):
            m, s = [], []
            for x in xs:
                sel = [
                    r
                    for r in ok
                    if isinstance(r["params"].get(a), int | float)
                    and (
                        r["params"][a] == x if len(xs) <= 50 and x in {rr["params"][a] for rr in ok} else True
                    )
                ]
                v = np.array([_column_value(r["metrics"], key) for r in sel], dtype=float)
                if key.startswith("@"):
                    v = v / 1000.0
                v = v[np.isfinite(v)]
                m.append(v.mean() if len(v) else np.nan)
                s.append(v.std() if len(v) else np.nan)
            ys[label] = (np.array(m), np.array(s))
        name = a.replace(".", "_").replace("[", "").replace("]", "")
        paths.append(
            line_plot(
                np.array(xs, dtype=float),
                ys,
                a,
                "mean ± std over runs",
                out / f"sweep_{name}.png",
                f"Metrics against {a}",
            )
        )
    num_grid = [(k, v) for k, v in spec.grid if all(isinstance(x, int | float) for x in v)]
    if len(num_grid) >= 2:
        (ka, va), (kb, vb) = num_grid[0], num_grid[1]
        z = np.full((len(vb), len(va)), np.nan)
        for j, b in enumerate(vb):
            for i, a_ in enumerate(va):
                cell = [
                    r["metrics"].get("formation.rms_error_m", np.nan)
                    for r in ok
                    if r["params"].get(ka) == a_ and r["params"].get(kb) == b
                ]
                if cell:
                    z[j, i] = float(np.nanmean(cell))
        paths.append(
            heat_map(
                np.array(va, float),
                np.array(vb, float),
                z,
                ka,
                kb,
                "formation RMS [m]",
                out / "sweep_heatmap.png",
            )
        )
    return paths


# ---------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------


def cmd_compare(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise UserError(f"--seeds = {args.seeds}: must be a whole number >= 1")
    sc = load_scenario(args.scenario)
    if args.duration is not None:
        sc = with_overrides(sc, {"duration_s": args.duration}, source="command line")
    seeds = list(range(sc.seed, sc.seed + args.seeds))
    with progress(f"compare {sc.name}") as prog:
        task = prog.add_task("runs", total=1.0)
        cr = run_compare(
            sc, seeds, workers=args.workers, progress=lambda d, n: prog.update(task, completed=d / n)
        )
    paths = write_compare(cr, Path(args.out), sc.name)
    console.print(compare_markdown(cr, sc.name).split("\n\n")[1])
    console.print(f"wrote {', '.join(p.name for p in paths)} to {args.out}/")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    path = Path(args.spec)
    if not path.is_file():
        raise UserError(f"SPEC = {str(path)!r}: no such file")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers = {args.workers}: must be >= 1")
    spec = load_sweep_spec(path)
    out = Path(args.out)
    with progress(f"sweep {path.name}") as prog:
        task = prog.add_task("runs", total=1.0)
        res = run_sweep(
            spec,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=lambda d, n: prog.update(task, completed=d / n),
        )
    failed = sum(r["status"] != "ok" for r in res.rows)
    console.print(
        f"{len(res.rows)} runs ({res.executed} new, {res.skipped} already done, {failed} failed); "
        f"wrote {', '.join(p.name for p in res.paths)} to {out}/"
    )
    return 0
