"""First-run compile on two processes: the helper's kernels are the ones the loop uses,
nothing is compiled twice, and the results are those of the ordinary compile."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numba
import numpy as np
import pytest

from formflight import precompile
from formflight.scenario import load_scenario, with_overrides
from formflight.worlds import loop
from formflight.worlds.sim import simulate

OVERRIDES = {"duration_s": 6.0, "settle_s": 1.0, "mission.takeoff_s": 2.0, "mission.join_s": 2.0}

SCRIPT = r"""
import json, sys
import numpy as np
from formflight import precompile
from formflight.worlds import loop
from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.sim import simulate
sc = with_overrides(load_scenario("paper"), json.loads(sys.argv[1]))
warm_before = precompile.cache_is_warm()
res = simulate(sc, seed=5)
from formflight.studies import spectral
from formflight.studies.metrics import compute_metrics
compute_metrics(res.log)  # runs the metrics' filter kernel, which the helper compiled
np.save(sys.argv[2], res.log.data)
out = {}
stages = {name: fn for name, (fn, _) in loop.signatures(res.world).items()}
stages["advance"] = loop.advance
stages["sosfiltfilt"] = spectral._sosfiltfilt_kernel
for name, fn in stages.items():
    out[name] = {"n_signatures": len(fn.signatures), "hits": sum(fn.stats.cache_hits.values()),
                 "misses": sum(fn.stats.cache_misses.values())}
out["warm_before"], out["warm_after"] = warm_before, precompile.cache_is_warm()
print(json.dumps(out))
"""


@pytest.mark.skipif(not precompile._wanted(), reason="needs POSIX, two cores and the JIT")
def test_cold_cache_compiles_each_kernel_once_and_gives_the_same_run(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), FORMFLIGHT_PRECOMPILE="1")
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(OVERRIDES), str(tmp_path / "log.npy")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert (tmp_path / "cache" / precompile.STAMP).exists()
    assert out["warm_before"] is False and out["warm_after"] is True
    for name in loop.HELPER_PART:
        # compiled by the helper process, loaded here from the disk cache, never recompiled
        assert out[name] == {"n_signatures": 1, "hits": 1, "misses": 0}, name
    for name in (*loop.MAIN_PART, "sosfiltfilt"):
        # each compiled here once (advance's stages for the one signature advance calls them
        # through; the metrics' filter while the helper compiles its part)
        assert out[name]["n_signatures"] == 1, name
    # the same numbers as this process's ordinary compile
    here = simulate(with_overrides(load_scenario("paper"), OVERRIDES), seed=5)
    assert np.array_equal(np.load(tmp_path / "log.npy"), here.log.data)


def test_signatures_cover_every_kernel_split_between_the_processes():
    w = simulate(with_overrides(load_scenario("paper"), OVERRIDES), seed=1).world
    names = set(loop.signatures(w)) | {"advance"}
    assert names == set(loop.HELPER_PART) | set(loop.MAIN_PART)
    assert not set(loop.HELPER_PART) & set(loop.MAIN_PART)
    # advance takes every stage as a function pointer of exactly the signature compiled
    sig = loop.advance_signature(w)
    assert len(sig) == 1 + len(loop.signatures(w)) + len(loop.WORLD_FIELDS)
    for (fn, stage_sig), ptr in zip(loop.signatures(w).values(), sig[1:], strict=False):
        assert ptr.signature == stage_sig
        assert fn.overloads[stage_sig.args].signature == stage_sig, fn.__name__
    # the helper's stand-in world has exactly the types of real worlds (any scenario)
    stand_in = loop.type_world()
    for sc in (load_scenario("paper"), load_scenario("three_followers")):
        real = simulate(with_overrides(sc, OVERRIDES), seed=1).world
        assert set(vars(stand_in)) == set(loop.WORLD_FIELDS)
        for name in vars(stand_in):
            assert numba.typeof(getattr(stand_in, name)) == numba.typeof(getattr(real, name)), name


def _helpers_of(cache) -> list[int]:
    """PIDs of live helper processes compiling into ``cache``."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{d}/cmdline").read_bytes()
            env = Path(f"/proc/{d}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"formflight.precompile" in cmd and f"NUMBA_CACHE_DIR={cache}".encode() in env:
            pids.append(int(d))
    return pids


@pytest.mark.skipif(
    not precompile._wanted() or not os.path.isdir("/proc"), reason="needs the helper and /proc"
)
def test_a_command_that_fails_on_a_cold_cache_leaves_no_compile_behind(tmp_path):
    cache = tmp_path / "cache"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), FORMFLIGHT_PRECOMPILE="1")
    r = subprocess.run(
        [sys.executable, "-m", "formflight.cli", "simulate", "--duration", "5", "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 2 and "settle_s" in r.stderr
    assert (cache / (precompile.STAMP + ".lock")).exists()  # the helper was started
    assert _helpers_of(cache) == []  # and stopped with the command
    assert not (cache / precompile.STAMP).exists()


def test_stale_caches_are_pruned_and_live_ones_kept(tmp_path):
    base = tmp_path / "numba"
    here, fresh, stale, other = (base / n for n in ("aaaa", "bbbb", "cccc", "not-a-cache"))
    for d in (here, fresh, stale, other):
        d.mkdir(parents=True)
    (fresh / precompile.USED).touch()  # another checkout's cache, in use
    (stale / precompile.STAMP).write_text("compiled\n")
    (stale / precompile.USED).touch()
    old = time.time() - (precompile.PRUNE_AFTER_DAYS + 1) * 86400.0
    os.utime(stale / precompile.USED, (old, old))
    os.utime(other, (old, old))  # old, but holds nothing of formflight's: left alone
    assert precompile.prune_stale_caches(here) == [stale]
    assert here.exists() and fresh.exists() and other.exists() and not stale.exists()


def test_importing_formflight_configures_nothing():
    # the package itself has no side effect: the compile cache is configured by the modules
    # that compile, so --help and the mocap reader process never hash the sources
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    code = "import os, formflight, formflight.cli; print(os.environ.get('NUMBA_CACHE_DIR'))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "None", r.stderr


def test_importing_formflight_deletes_nothing(tmp_path):
    base = tmp_path / "numba"
    someone_elses = base / "0123456789abcdef"  # another version's cache, maybe mid-run
    someone_elses.mkdir(parents=True)
    (someone_elses / precompile.STAMP).write_text("compiled\n")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["FORMFLIGHT_CACHE_DIR"] = str(base)
    r = subprocess.run(
        [sys.executable, "-c", "import os, formflight._jit; print(os.environ['NUMBA_CACHE_DIR'])"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    mine = Path(r.stdout.strip())
    assert mine.parent == base and mine.is_dir() and mine != someone_elses
    assert (someone_elses / precompile.STAMP).exists()
