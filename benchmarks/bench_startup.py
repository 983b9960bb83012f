"""Start-up: first-run compile time with an empty cache, and a second fresh process that
loads the compiled code from the disk cache.

Usage: python benchmarks/bench_startup.py
Each measurement is a fresh Python process with its own empty NUMBA_CACHE_DIR (a temporary
folder), timing import, the first simulation of a short paper run, and a second process
with the same (now warm) cache; both with the default two-process compile
(``formflight.precompile``) and with ``FORMFLIGHT_PRECOMPILE=0`` (one process).
Writes benchmarks/results/startup.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json

CODE = r"""
import json, time
t0 = time.perf_counter()
from formflight.scenario import load_scenario, with_overrides
from formflight.sim import simulate
t1 = time.perf_counter()
sc = with_overrides(load_scenario("paper"), {"duration_s": 12.0, "settle_s": 1.0})
t2 = time.perf_counter()
res = simulate(sc)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_simulate_s": t3 - t2, "loop_s": res.wall_s}))
"""


def run(cache: str, precompile: bool) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, FORMFLIGHT_PRECOMPILE="1" if precompile else "0")
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="cold compiles per mode (median reported)")
    args = ap.parse_args()
    results: dict = {}
    for mode, pre in (("two_processes", True), ("one_process", False)):
        colds, warms = [], []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as cache:
                colds.append(run(cache, pre))
                warms.append(run(cache, pre))
        first = statistics.median(c["first_simulate_s"] for c in colds)
        cached = statistics.median(w["first_simulate_s"] for w in warms)
        results[mode] = {
            "cold_first_simulate_s": [c["first_simulate_s"] for c in colds],
            "warm_first_simulate_s": [w["first_simulate_s"] for w in warms],
            "import_s": statistics.median(c["import_s"] for c in colds),
            "compile_s": first - cached,
        }
        print(
            f"{mode:>14}: first simulate on a cold cache {first:.2f} s (median of {args.repeats}: "
            + ", ".join(f"{c['first_simulate_s']:.2f}" for c in colds)
            + f"), from the warm cache {cached:.3f} s, import {results[mode]['import_s']:.2f} s"
        )
    print(
        f"compile time: {results['two_processes']['compile_s']:.2f} s with the helper process "
        f"(default), {results['one_process']['compile_s']:.2f} s in one process"
    )
    p = write_json("startup", {**results, "compile_s": results["two_processes"]["compile_s"]})
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
