"""Start-up: what a first run costs with an empty compile cache, against a second run that
loads the compiled code from the disk cache.

Usage: python benchmarks/bench_startup.py [--repeats 3]
Each measurement is a fresh process with its own empty NUMBA_CACHE_DIR (a temporary
folder), then a second fresh process on the same (now warm) cache:

- ``cli``: the whole command a user types, ``formflight simulate --duration 20 --no-plots``,
  start to exit (imports, scenario load and checks, compile or cache load, the run,
  metrics, log files). compile = cold - warm.
- ``api``: the Python API in one process, timing import, ``load_scenario`` and the first
  ``simulate`` separately (the helper process starts when the first world is built).

Both with the default two-process compile (``formflight.precompile``) and with
``FORMFLIGHT_PRECOMPILE=0`` (one process), on the JIT alone (``FORMFLIGHT_AOT=0``). Then a
new user's first run with the defaults (:func:`first_run_with_aot`): the JIT compiles, the
ahead-of-time module (``formflight.aot``) builds in the background behind it, and the
second run uses it.

First, what a person waits for on a warm cache (:data:`PERSON`): ``--help``, a usage error,
``simulate --no-plots`` and ``simulate`` (the paper scenario with its figures), each as a
ratio to ``python -c "import numba"`` timed in the same run, interleaved, so that the ratios
hold on any machine. "Warm" is what ``formflight warm`` leaves (the JIT cache and the
ahead-of-time module), with formflight's bytecode written as an install leaves it; the
same commands are also timed on the JIT alone (``FORMFLIGHT_AOT=0``) and as a user's
install without scipy. Writes benchmarks/results/startup.json (``--skip-cold``:
startup_person.json).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json

API = r"""
import json, time
t0 = time.perf_counter()
from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.sim import simulate
t1 = time.perf_counter()
sc = with_overrides(load_scenario("paper"), {"duration_s": 20.0})
t2 = time.perf_counter()
res = simulate(sc)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "first_simulate_s": t3 - t2}))
"""


def _env(cache: str, precompile: bool) -> dict:
    """The JIT alone (``FORMFLIGHT_AOT=0``: no ahead-of-time module is loaded nor built),
    compiling into the empty ``cache``."""
    return dict(
        os.environ,
        NUMBA_CACHE_DIR=cache,
        FORMFLIGHT_PRECOMPILE="1" if precompile else "0",
        FORMFLIGHT_AOT="0",
    )


def first_run_with_aot(base: str, out: str) -> dict:
    """What a new user gets: an empty cache base (``FORMFLIGHT_CACHE_DIR``), the default
    settings. The first run compiles on the JIT and starts the background build of the
    ahead-of-time module; this waits for it (polling its file), then times a second run."""
    env = dict(os.environ, FORMFLIGHT_CACHE_DIR=base)
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("FORMFLIGHT_AOT", None)
    cmd = [sys.executable, "-m", "formflight.cli", "simulate", "--duration", "20", "--no-plots", "--out", out]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    first = time.perf_counter() - t0
    where = subprocess.run(
        [sys.executable, "-c", "from formflight import aot; print(aot.module_path())"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    module = Path(where)
    deadline = time.perf_counter() + 900.0
    while not module.exists() and not (module.parent / "failed.txt").exists():
        if time.perf_counter() > deadline:
            raise RuntimeError("the background build did not finish in 15 min")
        time.sleep(0.5)
    waited = time.perf_counter() - t0 - first
    info = json.loads((module.parent / "build.json").read_text()) if module.exists() else {}
    t1 = time.perf_counter()
    subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    second = time.perf_counter() - t1
    ran_on = json.loads((Path(out) / "metrics.json").read_text())["timing"]["compiled_code"]
    return {
        "first_s": first,
        "build_done_after_s": waited,
        "build_s": info.get("built_s"),
        "second_s": second,
        "second_ran_on": ran_on,
    }


def run_cli(cache: str, precompile: bool, out: str) -> float:
    cmd = [sys.executable, "-m", "formflight.cli", "simulate", "--duration", "20", "--no-plots", "--out", out]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=_env(cache, precompile), capture_output=True, text=True, check=True)
    return time.perf_counter() - t0


def run_api(cache: str, precompile: bool) -> dict:
    r = subprocess.run(
        [sys.executable, "-c", API], env=_env(cache, precompile), capture_output=True, text=True, check=True
    )
    return json.loads(r.stdout.strip().splitlines()[-1])


#: what a person waits for, each as a whole process, against ``python -c "import numba"``
#: measured in the same run (interleaved): issue 13's targets
PERSON = {
    "help": (["--help"], 0.5),
    "usage_error": (["fly", "--bogus"], 0.5),
    "simulate_no_plots": (["simulate", "--no-plots"], 2.0),
    "simulate": (["simulate"], 3.0),
}


#: what any command that runs a cached numba kernel or draws a figure pays before its own
#: work, timed like :data:`PERSON` (reference points for the ratios, not targets)
FLOORS = {
    "one_cached_kernel": (
        "import numba, numpy as np\n@numba.njit(cache=True)\ndef f(x):\n    return x.sum()\nf(np.zeros(3))\n"
    ),
    "import_matplotlib": "import matplotlib\nmatplotlib.use('Agg')\nimport matplotlib.pyplot\n",
}


def _wall(cmd: list[str], cwd: str, env: dict | None = None) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False, env=env)
    return time.perf_counter() - t0


def person(repeats: int) -> dict:
    """Median wall times of :data:`PERSON` and of importing numba, interleaved, on a warm
    cache (one ``formflight simulate`` first), and their ratios."""
    with tempfile.TemporaryDirectory() as cwd:
        cli = [sys.executable, "-m", "formflight.cli"]
        # a warm cache: the JIT's and the ahead-of-time module (formflight.aot), as `formflight
        # warm` leaves them; and formflight's bytecode written, as `pip install .` leaves it
        # (a checkout run with PYTHONDONTWRITEBYTECODE=1 would compile every module each run)
        subprocess.run([*cli, "warm"], cwd=cwd, capture_output=True, check=True)
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(_package())], check=True)
        subprocess.run([*cli, "simulate", "--no-plots"], cwd=cwd, capture_output=True, check=True)
        ran_on = json.loads((Path(cwd) / "out" / "metrics.json").read_text())["timing"]["compiled_code"]
        floor_env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(cwd) / "floor_cache"))
        # a user's install (`pip install .`, no test extras) has no scipy, and numba then skips
        # importing scipy.linalg for its BLAS check: the same commands with scipy unimportable
        (Path(cwd) / "no_scipy").mkdir()
        (Path(cwd) / "no_scipy" / "sitecustomize.py").write_text("import sys\nsys.modules['scipy'] = None\n")
        user_env = dict(os.environ, PYTHONPATH=str(Path(cwd) / "no_scipy"))
        for k, code in FLOORS.items():
            (Path(cwd) / f"{k}.py").write_text(code)
            _wall([sys.executable, f"{k}.py"], cwd, floor_env)  # fills its cache
        user = {f"{k} (user install)": argv for k, (argv, _) in PERSON.items() if k.startswith("simulate")}
        jit = {f"{k} (JIT cache)": argv for k, (argv, _) in PERSON.items() if k.startswith("simulate")}
        jit_env = dict(os.environ, FORMFLIGHT_AOT="0")
        times: dict[str, list[float]] = {
            "import_numba": [],
            **{k: [] for k in (*PERSON, *FLOORS, *user, *jit)},
        }
        for _ in range(repeats):
            times["import_numba"].append(_wall([sys.executable, "-c", "import numba"], cwd))
            for k, (argv, _) in PERSON.items():
                times[k].append(_wall([*cli, *argv], cwd))
            for k in FLOORS:
                times[k].append(_wall([sys.executable, f"{k}.py"], cwd, floor_env))
            for k, argv in user.items():
                times[k].append(_wall([*cli, *argv], cwd, user_env))
            for k, argv in jit.items():
                times[k].append(_wall([*cli, *argv], cwd, jit_env))
    base = statistics.median(times["import_numba"])
    out = {
        "repeats": repeats,
        "import_numba_s": base,
        "times_s": times,
        "ratios": {},
        "targets": {},
        "floors": {k: round(statistics.median(times[k]) / base, 2) for k in FLOORS},
        "user_install": {k: round(statistics.median(times[k]) / base, 2) for k in user},
        "jit_cache": {k: round(statistics.median(times[k]) / base, 2) for k in jit},
        "compiled_code": ran_on,
    }
    print(f"python -c 'import numba': {base:.2f} s (median of {repeats})")
    for k in FLOORS:
        med = statistics.median(times[k])
        print(f"  reference: {k.replace('_', ' '):<21} {med:5.2f} s = {out['floors'][k]:4.2f}x")
    for k, (argv, target) in PERSON.items():
        med = statistics.median(times[k])
        out["ratios"][k] = round(med / base, 2)
        out["targets"][k] = target
        ok = "ok" if med / base <= target else "OVER"
        print(
            f"  formflight {' '.join(argv):<22} {med:5.2f} s = {med / base:4.2f}x "
            f"(target <= {target:g}x) {ok}"
        )
    for k, argv in user.items():
        med = statistics.median(times[k])
        print(f"  formflight {' '.join(argv):<22} {med:5.2f} s = {med / base:4.2f}x (user install: no scipy)")
    for k, argv in jit.items():
        med = statistics.median(times[k])
        print(f"  formflight {' '.join(argv):<22} {med:5.2f} s = {med / base:4.2f}x (JIT: FORMFLIGHT_AOT=0)")
    print(f"  (the simulate runs above ran on: {ran_on})")
    return out


def _package() -> Path:
    import formflight

    return Path(formflight.__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="cold starts per mode (median reported)")
    ap.add_argument("--person-repeats", type=int, default=5, help="warm runs of each command (median)")
    ap.add_argument(
        "--skip-cold", action="store_true", help="only the warm-cache commands a person waits for"
    )
    args = ap.parse_args()
    results: dict = {"person": person(args.person_repeats)}
    if args.skip_cold:
        p = write_json("startup_person", results)
        print(f"wrote {p}")
        return
    for mode, pre in (("two_processes", True), ("one_process", False)):
        cli_cold, cli_warm, api_cold, api_warm = [], [], [], []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
                cli_cold.append(run_cli(cache, pre, out))
                cli_warm.append(run_cli(cache, pre, out))
            with tempfile.TemporaryDirectory() as cache:
                api_cold.append(run_api(cache, pre))
                api_warm.append(run_api(cache, pre))
        med = statistics.median
        r = {
            "cli_cold_s": cli_cold,
            "cli_warm_s": cli_warm,
            "cli_compile_s": med(cli_cold) - med(cli_warm),
            "api_cold": api_cold,
            "api_warm": api_warm,
            "api_compile_s": med(a["load_s"] + a["first_simulate_s"] for a in api_cold)
            - med(a["load_s"] + a["first_simulate_s"] for a in api_warm),
        }
        results[mode] = r
        print(
            f"{mode:>14}: formflight simulate cold {med(cli_cold):.2f} s "
            f"({', '.join(f'{x:.2f}' for x in cli_cold)}), warm {med(cli_warm):.2f} s: "
            f"compile {r['cli_compile_s']:.2f} s"
        )
        a = {k: med(x[k] for x in api_cold) for k in api_cold[0]}
        w = {k: med(x[k] for x in api_warm) for k in api_warm[0]}
        print(
            f"{'':>14}  API: import {a['import_s']:.2f} s, load_scenario {a['load_s']:.2f} s "
            f"(warm {w['load_s']:.2f}), first simulate {a['first_simulate_s']:.2f} s "
            f"(warm {w['first_simulate_s']:.3f}): compile {r['api_compile_s']:.2f} s"
        )
    print(
        f"first-run compile: {results['two_processes']['cli_compile_s']:.2f} s with the helper process "
        f"(default), {results['one_process']['cli_compile_s']:.2f} s in one process"
    )
    aot_runs = []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as base, tempfile.TemporaryDirectory() as out:
            aot_runs.append(first_run_with_aot(base, out))
    results["with_aot_build"] = aot_runs
    for r in aot_runs:
        print(
            f"  new user: first run {r['first_s']:.2f} s (the JIT; the ahead-of-time build starts behind "
            f"it), module built in {r['build_s']} s (done {r['build_done_after_s']:.1f} s after the "
            f"first run ended), second run {r['second_s']:.2f} s on the {r['second_ran_on']}"
        )
    p = write_json("startup", {**results, "compile_s": results["two_processes"]["cli_compile_s"]})
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
