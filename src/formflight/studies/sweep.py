"""``sweep``: Monte Carlo over gains, noise, disturbances, ... on the batch simulator, locally
or on a Dask cluster. Every run is identified by its parameters and seed; results stream to
a JSON-lines file, so an interrupted sweep resumes where it stopped.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import aot
from ..scenario import Scenario, ScenarioError, load_scenario, with_overrides
from ..worlds.batch import run_one
from .metrics import column_value, flatten_metrics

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


def _run_task(sc: Scenario | ScenarioError, seed: int) -> dict:
    """One sweep run of a point's scenario (or the error that point's values gave) -> a
    flat result row (runs anywhere: thread, process, Dask worker)."""
    if isinstance(sc, ScenarioError):
        return {"status": "failed", "reason": str(sc), "metrics": {}}
    r = run_one(sc, seed)
    return {
        "status": r.status,
        "reason": r.reason,
        "metrics": flatten_metrics(r.metrics) if r.metrics else {},
    }


def _run_chunk(base: Scenario, spec: SweepSpec, jobs: list[tuple[str, dict, int]]) -> list[dict]:
    """The runs of a chunk; each point's scenario is built and checked once per chunk, not
    once per seed (about 8 ms of each run of a seeds-only sweep)."""
    points: dict[str, Scenario | ScenarioError] = {}
    rows = []
    for rid, p, s in jobs:
        key = json.dumps(p, sort_keys=True, default=str)
        if key not in points:
            try:
                points[key] = point_scenario(base, spec, p)
            except ScenarioError as exc:
                points[key] = exc
        rows.append({"run_id": rid, "params": p, "seed": s, **_run_task(points[key], s)})
    return rows


def chunked(todo: list, n_workers: int, largest: int = 16) -> list[list]:
    """``todo`` cut into chunks for ``n_workers``, largest first (guided scheduling): each
    chunk is a quarter of the remaining work per worker, at most ``largest`` runs (steady
    progress, little overhead per chunk) and at least one, so the last chunks are single
    runs and no worker waits long at the end for another's last chunk."""
    chunks, k = [], 0
    while k < len(todo):
        size = max(1, min(largest, math.ceil((len(todo) - k) / (4 * n_workers))))
        chunks.append(todo[k : k + size])
        k += size
    return chunks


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
    if scheduler is None:  # local workers: without the ahead-of-time module, build it after
        aot.build_when_done()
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
        chunks = chunked(todo, n_workers)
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
        elif n_workers > 1 and len(chunks) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor
            from concurrent.futures import as_completed as cf_completed

            with ProcessPoolExecutor(max_workers=n_workers, mp_context=mp.get_context("spawn")) as pool:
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
                xs = np.array([(column_value(r["metrics"], k)) for r in ok]) if ok else np.array([])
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
                v = np.array([column_value(r["metrics"], key) for r in sel], dtype=float)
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
