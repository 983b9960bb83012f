"""formflight.aot: the ahead-of-time module runs the same code as the JIT, bit for bit, and
a command that needs nothing else never imports numba.

The module is built once for this source (in the suite's cache folder, like the JIT's
code: a rerun of the same source finds it). The rest of the suite runs with
``FORMFLIGHT_AOT=0`` (``tests/conftest.py``): here it is turned on for single runs.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from formflight import aot
from formflight.ground.mission import init_controller
from formflight.ground.trajectory import plan, plan_many
from formflight.scenario import load_scenario
from formflight.studies import spectral
from formflight.vehicle.autopilot import init_autopilot
from formflight.worlds.loop import WORLD_FIELDS
from formflight.worlds.sim import build_world

#: one worker builds it and runs these; the build takes a minute or two of a core, and on a
#: machine busy with other work (two CPU-bound loops beside the suite) several times that
pytestmark = [pytest.mark.xdist_group("aot"), pytest.mark.timeout(1200)]


def _lowest_priority() -> None:
    """These runs' processes (the build, the CLI runs) at a lower CPU priority: the suite's
    few real-time flights on the other worker keep their share of the two cores (their
    simulated mocap pauses when starved, and a pause longer than the flights' mocap timeout
    lands everyone: ``tests/lab.py``). Not the lowest: beside other busy programs a niceness
    of 19 gets almost nothing (a weight of 15 against 1024), and the build would not end."""
    os.nice(5)


def _run(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        cmd, env=env, capture_output=True, text=True, timeout=1200, check=False, preexec_fn=_lowest_priority
    )


def _env(on: bool) -> dict[str, str]:
    return dict(os.environ, FORMFLIGHT_AOT="1" if on else "0")


@pytest.fixture(scope="module")
def module():
    """The ahead-of-time module for this source, built if missing, imported here (this
    process itself runs the JIT: both are in reach)."""
    path = aot.module_path()
    if not path.exists():
        cmd = [sys.executable, "-m", "formflight.aot_build", "build", "--retry", "--into", str(aot.folder())]
        r = _run(cmd, aot._builder_env())
        failed = aot.folder() / aot.FAILED
        assert path.exists(), (failed.read_text() if failed.exists() else "") + r.stderr[-3000:]
    spec = importlib.util.spec_from_file_location(aot.MODULE, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _arrays(w):
    return tuple(getattr(w, f) for f in WORLD_FIELDS)


@pytest.mark.parametrize(
    ("name", "export"),
    [
        ("paper", "advance"),
        ("three_followers", "advance"),
        ("square", "advance"),
        ("crossing", "advance_avoiding"),
    ],
)
def test_the_loop_gives_every_array_bit_for_bit(module, name, export):
    """The whole run, from the same world: every array of the world after the
    ahead-of-time loop equals the JIT's, NaNs in the same places (the log, the events, the
    controller's and autopilot's states, the clock)."""
    jit_world, info = build_world(load_scenario(name))
    aot_world = copy.deepcopy(jit_world)
    jit_world.advance(info.t_end)
    getattr(module, export)(float(info.t_end), *_arrays(aot_world))
    for f in WORLD_FIELDS:
        a, b = getattr(jit_world, f), getattr(aot_world, f)
        assert np.array_equal(a, b, equal_nan=True), f
    assert jit_world.clock[0] > 0  # it ran


def test_the_other_exports_match_the_jit(module):
    sc = load_scenario("paper")
    w, info = build_world(sc)
    tau = np.linspace(-1.0, info.t_end + 1.0, 777)
    assert np.array_equal(module.plan_many(w.tp, tau), plan_many(w.tp, tau))
    assert module.plan(w.tp, 12.345) == plan(w.tp, 12.345)
    cs_a, cs_b = np.full_like(w.cs, 7.0), np.full_like(w.cs, 7.0)
    module.init_controller(cs_a, w.cp, w.mp)
    init_controller(cs_b, w.cp, w.mp)
    assert np.array_equal(cs_a, cs_b, equal_nan=True)
    sp_a, sp_b = np.full_like(w.sp, 3.0), np.full_like(w.sp, 3.0)
    module.init_autopilot(sp_a)
    init_autopilot(sp_b)
    assert np.array_equal(sp_a, sp_b, equal_nan=True)
    rng = np.random.default_rng(4)
    x = np.ascontiguousarray(rng.normal(size=(500, 3)))
    sos = np.array([[0.02, 0.04, 0.02, 1.0, -1.56, 0.64], [1.0, 2.0, 1.0, 1.0, -1.7, 0.78]])
    zi = spectral._sosfilt_zi(sos)
    assert np.array_equal(
        module.sosfiltfilt(sos, zi, x, 27, False), spectral._sosfiltfilt_kernel(sos, zi, x, 27, False)
    )


def test_arguments_that_do_not_fit_an_export_are_refused_by_its_check(monkeypatch):
    """What the compiled module would convert without a word (a strided array, an int for a
    float, a read-only array, the wrong dtype) fails the check, and the call runs the JIT."""
    fits = aot._checker(("f8[::1]", "f8", "i8", "b1"))
    a = np.zeros(4)
    assert fits((a, 1.0, 3, True))
    assert fits((a, np.float64(1.0), np.int64(3), np.bool_(False)))
    ro = a.copy()
    ro.flags.writeable = False
    for bad in [
        (np.zeros(8)[::2], 1.0, 3, True),
        (a, 1, 3, True),
        (a, 1.0, 3.0, True),
        (a, 1.0, True, True),
        (a, 1.0, 3, 1),
        (ro, 1.0, 3, True),
        (np.zeros(4, dtype=np.float32), 1.0, 3, True),
        (np.zeros((2, 2)), 1.0, 3, True),
        (a, 1.0, 3),
    ]:
        assert not fits(bad), bad


def _simulate(tmp_path, on: bool, scenario: str = "paper", duration: str = "15", name: str = "") -> dict:
    """``formflight simulate`` with the module on or off, into ``tmp_path / name``; its metrics."""
    out = tmp_path / (name or ("aot" if on else "jit"))
    cmd = [sys.executable, "-m", "formflight.cli", "simulate", scenario, "--no-plots", "--duration", duration]
    r = _run([*cmd, "--out", str(out)], _env(on))
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "metrics.json").read_text())


def test_simulate_runs_without_numba_and_gives_the_jits_metrics(module, tmp_path):
    """The paper run with the module: numba never imported, and the same metrics.json as the
    JIT's run, but for the timings."""
    fast = _simulate(tmp_path, True)
    slow = _simulate(tmp_path, False)
    assert fast["timing"]["compiled_code"] == "ahead-of-time module"
    assert slow["timing"]["compiled_code"] == "numba JIT"
    fast.pop("timing")
    slow.pop("timing")
    assert fast == slow
    # the log's CSV files, formatted in compiled code with the module: numpy.savetxt's bytes
    for name in ("log_leader.csv", "log_follower1.csv", "events.csv"):
        assert (tmp_path / "aot" / name).read_bytes() == (tmp_path / "jit" / name).read_bytes(), name


def test_what_the_module_lacks_runs_on_the_jit_in_the_same_process(module, tmp_path):
    """With the module on, a user's formation law (which only the JIT compiles) imports
    numba mid-run, points the kernels at numba's dispatchers and flies: the same metrics as
    with the module off."""
    law = os.path.join(os.path.dirname(__file__), "..", "examples", "consensus.toml")
    r = {on: _simulate(tmp_path, on, law, "25", f"law-{on}") for on in (True, False)}
    assert r[True]["timing"]["compiled_code"] == "numba JIT"
    r[True].pop("timing")
    r[False].pop("timing")
    assert r[True] == r[False]


def test_a_broken_or_missing_module_leaves_the_jit(tmp_path, monkeypatch):
    """A file that does not import (cut short, another machine's) is not loaded; without one
    nothing is; a failed build is not retried in the background; FORMFLIGHT_AOT=0 is off."""
    monkeypatch.setenv("FORMFLIGHT_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("FORMFLIGHT_AOT", "1")
    monkeypatch.setattr(aot, "_loaded", {})
    assert aot.status() == "missing" and aot.load() is None
    monkeypatch.setattr(aot, "_loaded", {})
    aot.folder().mkdir(parents=True)
    aot.module_path().write_bytes(b"\x7fELF not really")
    assert aot.load() is None
    aot.module_path().unlink()
    (aot.folder() / aot.FAILED).write_text("RuntimeError: no compiler\n")
    assert aot.status() == "failed" and not aot.start_background_build()
    monkeypatch.setenv("FORMFLIGHT_AOT", "0")
    assert aot.status() == "off" and not aot.start_background_build()


def test_the_modules_folder_is_keyed_by_the_source(monkeypatch):
    """Another source (an edit, an upgrade) never loads this source's module."""
    here = aot.folder()
    monkeypatch.setattr(aot.cache, "source_hash", lambda: "0" * 40)
    assert aot.folder() != here and aot.folder().name == here.name


STATION = r"""
import sys
from formflight import _jit
from formflight.scenario import load_scenario
from formflight.worlds import station
from formflight.worlds.packing import setup
from formflight.worlds.station import tick
assert "numba" not in sys.modules and not _jit.active()
assert type(tick.consume_sample) is _jit.Kernel
station.warm_kernels(setup(load_scenario("paper")))  # none of these is exported
assert _jit.active() and "numba" in sys.modules
assert type(tick.consume_sample).__name__ == "CPUDispatcher", type(tick.consume_sample)
print("ok")
"""


def test_the_ground_stations_kernels_switch_to_the_jit(module):
    """With the module on, the station's controller (not exported) imports numba at its
    warm-up, before any vehicle is contacted, and from then on its names are numba's
    dispatchers (no per-call detour through the lazy kernels)."""
    r = _run([sys.executable, "-c", STATION], _env(True))
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-3000:]


def test_the_build_compiles_with_a_cache_of_its_own():
    """Importing the builder neither imports numba nor configures its cache: the build then
    points numba at a folder of its own before compiling. (A build that found the JIT's
    warm cache loaded the kernels from it, and its module flew the crossing scenario
    differently from the JIT.)"""
    code = (
        "import os, sys\n"
        "import formflight.aot_build\n"
        "from formflight.aot import folder\n"
        "folder()\n"
        "print('numba' in sys.modules, os.environ.get('NUMBA_CACHE_DIR'))\n"
    )
    env = {k: v for k, v in _env(False).items() if k != "NUMBA_CACHE_DIR"}
    r = _run([sys.executable, "-c", code], env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "None"]
