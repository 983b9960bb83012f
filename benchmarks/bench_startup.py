"""Start-up: first-run compile time with an empty cache, and a second fresh process that
loads the compiled code from the disk cache.

Usage: python benchmarks/bench_startup.py
Each measurement is a fresh Python process with its own empty NUMBA_CACHE_DIR (a temporary
folder), timing import, the first simulation of a short paper run, and a second process
with the same (now warm) cache. Writes benchmarks/results/startup.json.
"""

from __future__ import annotations

import json
import os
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


def run(cache: str) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    with tempfile.TemporaryDirectory() as cache:
        cold = run(cache)
        warm = run(cache)
    print(
        f"cold cache: import {cold['import_s']:.2f} s, first simulate {cold['first_simulate_s']:.2f} s "
        f"(compile included)"
    )
    print(
        f"warm cache: import {warm['import_s']:.2f} s, first simulate {warm['first_simulate_s']:.2f} s "
        f"(cached code loaded)"
    )
    print(f"compile time ~ {cold['first_simulate_s'] - warm['first_simulate_s']:.2f} s")
    p = write_json(
        "startup",
        {"cold": cold, "warm": warm, "compile_s": cold["first_simulate_s"] - warm["first_simulate_s"]},
    )
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
