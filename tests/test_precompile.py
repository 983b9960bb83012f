"""First-run compile on two processes: they share the targets (each compiled by one of
them), the kernels are the ones the loop uses, nothing is compiled twice, and the results
are those of the ordinary compile."""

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
import json, os, sys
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
out["claims"] = sorted(os.listdir(os.path.join(os.environ["NUMBA_CACHE_DIR"], precompile.CLAIMS)))
print(json.dumps(out))
"""


@pytest.mark.skipif(not precompile._wanted(), reason="needs POSIX, two cores and the JIT")
@pytest.mark.timeout(2400)  # a cold compile: 40-55 s here; beside two CPU-bound loops over 600 s
def test_cold_cache_compiles_each_kernel_once_and_gives_the_same_run(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), FORMFLIGHT_PRECOMPILE="1")
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(OVERRIDES), str(tmp_path / "log.npy")],
        capture_output=True,
        text=True,
        env=env,
        timeout=2000,  # a cold compile beside other busy programs: minutes
        # a lower CPU priority (its helper too): two processes compiling for 20 s would
        # otherwise starve the few real-time flights on the other workers; not the lowest,
        # which beside other busy programs gets almost nothing (tests/test_aot.py)
        preexec_fn=lambda: os.nice(5),
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert (tmp_path / "cache" / precompile.STAMP).exists()
    assert out["warm_before"] is False and out["warm_after"] is True
    # every target was claimed, each once (a claim is one file: exclusive creation)
    assert out["claims"] == sorted(t.replace(":", "+") for t in precompile.TARGETS)
    by_helper = 0
    for name in (*loop.signatures(loop.type_world()), "advance", "sosfiltfilt"):
        # compiled here (a miss) or by the helper and loaded here from the disk cache (a
        # hit), never both: one signature (the one advance calls the stages through)
        assert out[name]["n_signatures"] == 1, name
        assert (out[name]["hits"], out[name]["misses"]) in ((1, 0), (0, 1)), (name, out[name])
        by_helper += out[name]["hits"]
    assert by_helper >= 1  # the helper took its share (control_tick, the first, at least)
    # the same numbers as this process's ordinary compile
    here = simulate(with_overrides(load_scenario("paper"), OVERRIDES), seed=5)
    assert np.array_equal(np.load(tmp_path / "log.npy"), here.log.data)


def test_signatures_cover_every_kernel_and_the_targets_name_each_once():
    w = simulate(with_overrides(load_scenario("paper"), OVERRIDES), seed=1).world
    names = set(loop.signatures(w)) | {"advance"}
    stages = [t.rsplit(":", 1)[1] for t in precompile.TARGETS if ":compile_stage:" in t]
    assert sorted(stages) == sorted(names)
    assert "formflight.studies.spectral:compile_kernel" in precompile.TARGETS
    assert len(set(precompile.TARGETS)) == len(precompile.TARGETS)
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


def test_of_processes_claiming_at_once_exactly_one_gets_each_target(tmp_path):
    (tmp_path / precompile.CLAIMS).mkdir()
    code = (
        "import json, sys; from pathlib import Path; from formflight import precompile; "
        "print(json.dumps([t for t in precompile.TARGETS if precompile.claim(Path(sys.argv[1]), t)]))"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
        for _ in range(4)
    ]
    won = [json.loads(p.communicate(timeout=120)[0]) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert sorted(t for w in won for t in w) == sorted(precompile.TARGETS)
    # once claimed, a target stays claimed; without the folder (no helper) all are granted
    assert not any(precompile.claim(tmp_path, t) for t in precompile.TARGETS)
    assert all(precompile.claim(tmp_path / "elsewhere", t) for t in precompile.TARGETS)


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
