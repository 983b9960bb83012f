"""End-to-end: the formflight command as a user runs it."""

import json
import subprocess
import sys


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "formflight.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def test_simulate_paper_reproduces_the_experiment(tmp_path):
    out = tmp_path / "out"
    r = run("simulate", "--out", str(out))
    assert r.returncode == 0, r.stderr
    for f in (
        "trajectory.png",
        "x_position.png",
        "y_position.png",
        "metrics.json",
        "log_leader.csv",
        "log_follower1.csv",
        "events.csv",
        "log.npz",
    ):
        assert (out / f).stat().st_size > 0, f
    m = json.loads((out / "metrics.json").read_text())
    lead = m["circles"]["leader"]
    assert abs(lead["center_m"][0]) < 0.03 and abs(lead["center_m"][1]) < 0.03
    assert abs(lead["radius_m"] - 1.0) < 0.03
    assert m["formation"]["rms_error_m"] < 0.03
    assert m["formation"]["min_separation_m"] >= 0.8
    assert m["flight"]["all_landed_disarmed"]
    assert "real-time factor" in r.stdout


def test_seed_and_duration_options(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run("simulate", "--out", str(a), "--seed", "3", "--duration", "20", "--no-plots").returncode == 0
    assert run("simulate", "--out", str(b), "--seed", "3", "--duration", "20", "--no-plots").returncode == 0
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    ma.pop("timing"), mb.pop("timing")
    assert ma == mb and ma["seed"] == 3 and ma["duration_s"] == 20.0
    assert not (a / "trajectory.png").exists()


def test_bad_scenario_gives_one_clear_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[vehicle]\nmass_kg = -1.0\n")
    r = run("simulate", str(p), "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert "vehicle.mass_kg = -1.0" in r.stderr and "Traceback" not in r.stderr


def test_unknown_scenario_name():
    r = run("simulate", "no_such_scenario")
    assert r.returncode == 2 and "shipped" in r.stderr and "Traceback" not in r.stderr


def test_duration_too_short_is_explained(tmp_path):
    r = run("simulate", "--duration", "5", "--out", str(tmp_path))
    assert r.returncode == 2 and "settle_s" in r.stderr


def test_plot_from_a_log(tmp_path):
    out = tmp_path / "sim"
    assert run("simulate", "--out", str(out), "--duration", "20", "--no-plots").returncode == 0
    r = run("plot", str(out), "--out", str(tmp_path / "plots"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "plots" / "trajectory.png").exists()
    m1 = json.loads((out / "metrics.json").read_text())
    m2 = json.loads((tmp_path / "plots" / "metrics.json").read_text())
    assert m1["formation"] == m2["formation"]
    r = run("plot", str(tmp_path / "missing"))
    assert r.returncode == 2 and "no such file" in r.stderr


def test_compare_command(tmp_path):
    r = run("compare", "--seeds", "1", "--duration", "20", "--out", str(tmp_path / "c"))
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert len(data["variants"]) == 11
    assert (tmp_path / "c" / "compare.md").exists() and (tmp_path / "c" / "spectra.png").exists()
    r = run("compare", "--seeds", "0")
    assert r.returncode == 2 and "--seeds" in r.stderr


def test_sweep_command_and_resume(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        'scenario = "paper"\nseeds = 1\n[overrides]\nduration_s = 12.0\nsettle_s = 2.0\n'
        '[[grid]]\nkey = "control.kp"\nvalues = [4.0, 8.0]\n'
    )
    out = tmp_path / "s"
    r = run("sweep", str(spec), "--out", str(out), "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "2 new" in r.stdout and (out / "results.csv").exists() and (out / "summary.csv").exists()
    r = run("sweep", str(spec), "--out", str(out))
    assert r.returncode == 0 and "0 new, 2 already done" in r.stdout
    spec.write_text('scenario = "paper"\n[[grid]]\nkey = "control.kpp"\nvalues = [1.0]\n')
    r = run("sweep", str(spec))
    assert r.returncode == 2 and "control.kpp" in r.stderr and "Traceback" not in r.stderr
