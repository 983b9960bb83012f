"""A 1000-run Monte Carlo of the 60 s paper scenario (1000 seeds), timed locally.

Usage: python benchmarks/bench_montecarlo.py [--runs 1000] [--workers N]
Runs through ``formflight sweep``'s machinery (processes, resumable results) into a temporary
folder and reports wall time, runs per second next to the loop-only bound (what the
compiled loops alone would allow on the same workers), the share of time outside the loop,
and the spread of the formation error over seeds. Then where a run's time goes, in one
process (``--profile-runs`` serial runs of the same scenario, timed part by part): the world
build (of which drawing the mocap noise, which the results depend on bit for bit), the loop,
the metrics, the rest. Writes benchmarks/results/montecarlo.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json

from formflight.scenario import load_scenario
from formflight.studies.metrics import compute_metrics, flatten_metrics
from formflight.studies.sweep import SweepSpec, point_scenario, run_sweep
from formflight.worlds import sim


def profile_runs(spec: SweepSpec, n: int) -> dict[str, float]:
    """Median milliseconds per part of ``n`` serial runs of the spec's scenario in this
    process, as a sweep's worker runs them (``worlds.batch.run_one`` without its log):
    the world build (``noise``: its mocap noise draw), the loop, the metrics, the rest."""
    sc = point_scenario(load_scenario(spec.scenario), spec, {})
    draw = sim.generate_noise
    noise_s: list[float] = []

    def timed_noise(*a, **k):  # the world build's mocap noise draw, timed
        t = time.perf_counter()
        out = draw(*a, **k)
        noise_s.append(time.perf_counter() - t)
        return out

    parts: dict[str, list[float]] = {"build": [], "noise": [], "loop": [], "metrics": [], "rest": []}
    sim.generate_noise = timed_noise
    try:
        for seed in range(n + 3):
            t0 = time.perf_counter()
            world, info = sim.build_world(sc, seed, None, reuse_log=True)
            t1 = time.perf_counter()
            world.advance(info.t_end)
            t2 = time.perf_counter()
            log = sim.log_of(world, info, sc)
            t3 = time.perf_counter()
            flatten_metrics(compute_metrics(log, t2 - t1, info.t_end))
            t4 = time.perf_counter()
            if seed >= 3:  # the first runs warm the caches
                for key, dt in (("build", t1 - t0), ("noise", noise_s[-1]), ("loop", t2 - t1)):
                    parts[key].append(dt)
                parts["metrics"].append(t4 - t3)
                parts["rest"].append(t3 - t2)
    finally:
        sim.generate_noise = draw
    return {k: 1e3 * float(np.median(v)) for k, v in parts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--profile-runs", type=int, default=60, help="serial runs timed part by part (0: none)")
    args = ap.parse_args()
    spec = SweepSpec(scenario="paper", seeds=args.runs, overrides={"duration_s": 60.0}, source="montecarlo")
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        res = run_sweep(spec, Path(out), workers=args.workers, plots=False)
        el = time.perf_counter() - t0
    ok = [r for r in res.rows if r["status"] == "ok"]
    rms = np.array([r["metrics"]["formation.rms_error_m"] for r in ok])
    sim_s = sum(r["metrics"]["timing.sim_s"] for r in ok)
    loop_s = sum(r["metrics"]["timing.wall_s"] for r in ok)  # the compiled loop alone, all runs
    bound = args.workers * len(ok) / loop_s  # runs/s if nothing but the loop ran on every worker
    outside = 1.0 - loop_s / (args.workers * el)  # share of the workers' time outside the loop
    print(
        f"{len(res.rows)} runs of the 60 s paper scenario ({sim_s / 3600:.1f} h simulated) in {el:.1f} s "
        f"with {args.workers} worker processes: {len(res.rows) / el:.1f} runs/s; {len(ok)} ok"
    )
    print(
        f"loop-only bound {bound:.1f} runs/s: {100 * outside:.0f} % of the workers' time is outside the "
        "compiled loop (scenario build, noise, metrics, results, process start-up; target <= 20 %)"
    )
    print(
        f"formation RMS error over seeds: mean {rms.mean() * 100:.2f} cm, std {rms.std() * 100:.2f} cm, "
        f"min {rms.min() * 100:.2f}, max {rms.max() * 100:.2f} cm"
    )
    prof = profile_runs(spec, args.profile_runs) if args.profile_runs > 0 else {}
    if prof:
        out_ms = prof["build"] + prof["metrics"] + prof["rest"]
        share = 100 * out_ms / (out_ms + prof["loop"])
        print(
            f"one run in one process (median of {args.profile_runs}): build {prof['build']:.1f} ms "
            f"(the mocap noise {prof['noise']:.1f} ms of it), loop {prof['loop']:.1f} ms, metrics "
            f"{prof['metrics']:.1f} ms, log {prof['rest']:.1f} ms: {share:.0f} % outside the loop "
            f"(20 % would leave {0.25 * prof['loop']:.1f} ms for all of it)"
        )
    p = write_json(
        "montecarlo",
        {
            "runs": len(res.rows),
            "ok": len(ok),
            "workers": args.workers,
            "elapsed_s": el,
            "runs_per_s": len(res.rows) / el,
            "loop_only_runs_per_s": bound,
            "outside_loop_share": outside,
            "simulated_h": sim_s / 3600,
            "one_run_ms": prof,
            "rms_error_m": {
                "mean": float(rms.mean()),
                "std": float(rms.std()),
                "min": float(rms.min()),
                "max": float(rms.max()),
            },
        },
    )
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
