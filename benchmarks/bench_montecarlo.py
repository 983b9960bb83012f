"""A 1000-run Monte Carlo of the 60 s paper scenario (1000 seeds), timed locally.

Usage: python benchmarks/bench_montecarlo.py [--runs 1000] [--workers N]
Runs through ``formflight sweep``'s machinery (processes, resumable results) into a temporary
folder and reports wall time, runs per second next to the loop-only bound (what the
compiled loops alone would allow on the same workers), the share of time outside the loop,
and the spread of the formation error over seeds. Writes benchmarks/results/montecarlo.json.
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

from formflight.studies.sweep import SweepSpec, run_sweep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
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
