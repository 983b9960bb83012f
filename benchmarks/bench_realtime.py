"""Real-time factor of a single run: paper scenario over several durations, and 2-20 vehicles.

Usage: python benchmarks/bench_realtime.py [--repeats 3]
Prints a table and writes benchmarks/results/realtime.json. The real-time factor is
simulated time / wall time of the compiled loop (as ``timing.real_time_factor`` in
metrics.json), best of ``--repeats``, after compilation is cached. Also reports the peak
memory of a 600 s run with full 200 Hz logging.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ring_scenario, table, write_json

from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.sim import build_world, simulate


def best_rtf(sc, repeats: int) -> tuple[float, float, int]:
    best = float("inf")
    for _ in range(repeats):
        world, info = build_world(sc, 1)
        t0 = time.perf_counter()
        world.advance(info.t_end)
        best = min(best, time.perf_counter() - t0)
    return info.t_end / best, best, int(world.clock[5])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    simulate(with_overrides(load_scenario("paper"), {"duration_s": 12.0, "settle_s": 1.0}))  # warm cache
    rows = []
    for dur in (60.0, 600.0):
        sc = with_overrides(load_scenario("paper"), {"duration_s": dur})
        rtf, wall, steps = best_rtf(sc, args.repeats)
        rows.append(
            {
                "case": f"paper {dur:g} s",
                "vehicles": 2,
                "sim_s": round(steps / 1000, 1),
                "wall_s": round(wall, 4),
                "rtf": round(rtf),
                "ns_per_vehicle_step": round(wall / (2 * steps) * 1e9, 1),
            }
        )
    for n in (2, 5, 10, 20):
        sc = ring_scenario(n, 60.0)
        rtf, wall, steps = best_rtf(sc, args.repeats)
        rows.append(
            {
                "case": f"ring {n}",
                "vehicles": n,
                "sim_s": round(steps / 1000, 1),
                "wall_s": round(wall, 4),
                "rtf": round(rtf),
                "ns_per_vehicle_step": round(wall / (n * steps) * 1e9, 1),
            }
        )
    # memory of a 600 s run with full logging, in a fresh process
    code = (
        "import resource; from formflight.scenario import load_scenario, with_overrides; "
        "from formflight.worlds.sim import simulate; "
        "r = simulate(with_overrides(load_scenario('paper'), {'duration_s': 600.0})); "
        "print(r.log.data.nbytes / 2**20, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    log_mib, peak_mib = float(out[-2]), float(out[-1])
    print(table(rows, ["case", "vehicles", "sim_s", "wall_s", "rtf", "ns_per_vehicle_step"]))
    print(
        f"600 s paper run with 200 Hz log, fresh process: log arrays {log_mib:.1f} MiB, "
        f"peak RSS {peak_mib:.0f} MiB"
    )
    p = write_json("realtime", {"rows": rows, "memory_600s": {"log_mib": log_mib, "peak_rss_mib": peak_mib}})
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
