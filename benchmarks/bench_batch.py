"""Batch throughput: vehicle-physics-steps per second vs batch size and worker threads.

Usage: python benchmarks/bench_batch.py [--duration 60]
Each run is the full chain (1 kHz physics with motors, 200 Hz simulated Vicon with noise,
latency and dropouts, 200 Hz estimation + formation + control, radio, 500 Hz autopilot,
200 Hz log) of the paper scenario with its own seed. "loop" counts the compiled loops only;
"end to end" adds building each run (noise generation) and computing its metrics.
Writes benchmarks/results/batch.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import table, write_json

from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.batch import simulate_batch, throughput


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    sc = with_overrides(load_scenario("paper"), {"duration_s": args.duration})
    simulate_batch([(sc, 0)])  # warm the compiled cache
    rows = []
    for workers in (1, 2):
        for size in (1, 8, 32, 128):
            runs = [(sc, seed) for seed in range(size)]
            t0 = time.perf_counter()
            res = simulate_batch(runs, workers=workers)
            el = time.perf_counter() - t0
            tp = throughput(res, el)
            ok = sum(r.status == "ok" for r in res)
            rows.append(
                {
                    "workers": workers,
                    "runs": size,
                    "ok": ok,
                    "elapsed_s": round(el, 2),
                    "loop_Msteps_per_s": round(tp["loop_steps_per_s"] / 1e6, 2),
                    "end_to_end_Msteps_per_s": round(tp["end_to_end_steps_per_s"] / 1e6, 2),
                    "per_core_end_to_end": round(tp["end_to_end_steps_per_s"] / 1e6 / workers, 2),
                }
            )
            print(rows[-1])
    print(table(rows, list(rows[0])))
    print("loop_Msteps_per_s: sum of vehicle-steps over the sum of compiled-loop time (per core).")
    p = write_json("batch", {"duration_s": args.duration, "rows": rows})
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
