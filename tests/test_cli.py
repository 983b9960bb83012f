"""End-to-end: the formflight command as a user runs it.

Most commands run in process (``cli.main``, which the installed script's ``cli.entry``
runs before it exits); a few run as real processes, to check what only a process shows (exit status, no
traceback on stderr, the script's own start-up)."""

import json
import math
import subprocess
import sys

import pytest

from formflight.cli import main
from lab import FAULTS


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "formflight.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=280
    )


def test_simulate_paper_reproduces_the_experiment(tmp_path):
    out = tmp_path / "out"
    r = run("simulate", "--out", str(out))  # a real process: the README's first command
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
        "run.mcap",
        "foxglove-layout.json",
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


def test_seed_and_duration_options(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "--out", str(a), "--seed", "3", "--duration", "20", "--no-plots"]) == 0
    assert main(["simulate", "--out", str(b), "--seed", "3", "--duration", "20", "--no-plots"]) == 0
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    ma.pop("timing"), mb.pop("timing")
    assert ma == mb and ma["seed"] == 3 and ma["duration_s"] == 20.0
    assert not (a / "trajectory.png").exists()
    assert main(["simulate", "--out", str(b), "--seed", "4", "--duration", "20", "--no-plots"]) == 0
    mc = json.loads((b / "metrics.json").read_text())
    assert mc["seed"] == 4 and mc["formation"] != ma["formation"]  # another seed, other noise


def test_bad_scenario_gives_one_clear_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[vehicle]\nmass_kg = -1.0\n")
    r = run("simulate", str(p), "--out", str(tmp_path / "o"))  # a real process: exit status 2
    assert r.returncode == 2
    assert "vehicle.mass_kg = -1.0" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def error_of(capsys, *argv) -> str:
    """Run the CLI in process; it must fail with a user error (status 2): its one line."""
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and err.startswith("error:"), err
    return err


def test_user_errors_name_the_option_and_what_is_allowed(tmp_path, capsys):
    assert "shipped" in error_of(capsys, "simulate", "no_such_scenario")
    assert "settle_s" in error_of(capsys, "simulate", "--duration", "5", "--out", str(tmp_path))
    assert "duration_s = nan: must be a finite number" in error_of(
        capsys, "simulate", "--duration", "nan", "--out", str(tmp_path)
    )
    nan = tmp_path / "nan.toml"
    nan.write_text("duration_s = nan\n")
    assert "duration_s = nan: must be a finite number" in error_of(capsys, "simulate", str(nan))
    inf = tmp_path / "inf.toml"
    inf.write_text("[leader.path]\nradius_m = inf\n")
    assert "leader.path.radius_m = inf: must be a finite number" in error_of(capsys, "simulate", str(inf))
    # --out naming an existing file
    f = tmp_path / "afile"
    f.write_text("x")
    assert "--out = " in error_of(capsys, "simulate", "--out", str(f), "--no-plots")
    assert "no such file" in error_of(capsys, "plot", str(tmp_path / "missing"))
    assert "not a formflight log" in error_of(capsys, "plot", str(f))


def test_lab_command_errors(capsys):
    err = error_of(capsys, "fly", "--mocap", "mavlink", "--vehicle", "leader")
    assert "--vehicle = 'leader': expected NAME=LINK" in err
    for margin in ("-0.1", "2.5"):
        err = error_of(capsys, "fly", "--mocap", "mavlink", "--geofence-margin", margin)
        assert f"--geofence-margin = {float(margin)}: allowed 0 to 2 m" in err
    err = error_of(capsys, "fly", "--mocap", "mavlink", "--vehicle", "leader=udp:127.0.0.1:9")
    assert "missing ['follower1']" in err
    err = error_of(
        capsys,
        "fly",
        "--mocap",
        "webcam://x",
        "--vehicle",
        "leader=udp:127.0.0.1:9",
        "--vehicle",
        "follower1=udp:127.0.0.1:9",
    )
    assert "--mocap = 'webcam://x': expected vicon://HOST" in err
    err = error_of(capsys, "fly", "--mocap", "mavlink", "--vision-rate", "500", *_links())
    assert "--vision-rate = 500.0" in err
    err = error_of(capsys, "fly", "--mocap", "mavlink", "--mocap-timeout", "5", *_links())
    assert "--mocap-timeout = 5.0: allowed 0.02 to 1 s" in err
    assert "--param = 'FS_GCS_ENABLE': expected NAME=NUMBER" in error_of(
        capsys, "sitl", "--param", "FS_GCS_ENABLE", "--mavlink-base-port", "0"
    )
    assert "--vehicles = 0: must be >= 1" in error_of(capsys, "sitl", "--vehicles", "0")
    assert "--fault = 'wobble:leader:3'" in error_of(capsys, "sitl", "--fault", "wobble:leader:3")
    assert "--radio = 'fast'" in error_of(capsys, "sitl", "--radio", "fast", "--mavlink-base-port", "0")
    assert "--host = '10.0.0.1'" in error_of(capsys, "sitl", "--host", "10.0.0.1")
    err = error_of(capsys, "sitl", "--px4-ports", "--autopilot", "ardupilot", "--mavlink-base-port", "0")
    assert "--px4-ports: PX4's UDP layout needs --autopilot px4, a --mavlink-base-port" in err
    err = error_of(
        capsys, "sitl", "--hover-throttle", "0.95", "--mavlink-base-port", "0", "--mocap-port", "0"
    )
    assert "--hover-throttle = 0.95: allowed 0.1 to 0.9" in err


def _links():
    return ["--vehicle", "leader=udp:127.0.0.1:9", "--vehicle", "follower1=udp:127.0.0.1:9"]


def test_markup_in_a_message_is_printed_as_is(capsys, monkeypatch):
    """Error text is not rich markup: ``formflight[lab]`` reaches the user whole."""
    import formflight.cli as cli
    from formflight.errors import UserError

    def fail(_args):
        raise UserError("MAVLink links need the lab extra: pip install 'formflight[lab]'")

    monkeypatch.setattr(cli, "cmd_plot", fail)
    assert "pip install 'formflight[lab]'" in error_of(capsys, "plot", "x")


def test_plot_from_a_log(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out), "--duration", "20", "--no-plots"]) == 0
    assert main(["plot", str(out), "--out", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "trajectory.png").stat().st_size > 0
    m1 = json.loads((out / "metrics.json").read_text())
    m2 = json.loads((tmp_path / "plots" / "metrics.json").read_text())
    assert m1["formation"] == m2["formation"]
    err = error_of(capsys, "plot", str(out), "--out", str(out / "metrics.json"))
    assert "--out = " in err and "is an existing file" in err


def test_compare_command(tmp_path, capsys):
    assert main(["compare", "--seeds", "1", "--duration", "20", "--out", str(tmp_path / "c")]) == 0
    data = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert len(data["variants"]) == 12
    for v in data["variants"]:
        rms = v["formation.rms_error_m"]
        assert not v["failed"] and math.isfinite(rms["mean"]) and rms["mean"] > 0
    assert (tmp_path / "c" / "compare.md").exists() and (tmp_path / "c" / "spectra.png").exists()
    assert "--seeds" in error_of(capsys, "compare", "--seeds", "0")


def test_sweep_command_and_resume(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        'scenario = "paper"\nseeds = 1\n[overrides]\nduration_s = 12.0\nsettle_s = 2.0\n'
        '[[grid]]\nkey = "control.kp"\nvalues = [4.0, 8.0]\n'
    )
    out = tmp_path / "s"
    r = run("sweep", str(spec), "--out", str(out), "--workers", "2")  # a real process: its pool
    assert r.returncode == 0, r.stderr
    assert "2 new" in r.stdout and (out / "results.csv").exists() and (out / "summary.csv").exists()
    assert main(["sweep", str(spec), "--out", str(out)]) == 0
    assert "0 new, 2 already done" in capsys.readouterr().out
    spec.write_text('scenario = "paper"\n[[grid]]\nkey = "control.kpp"\nvalues = [1.0]\n')
    assert "control.kpp" in error_of(capsys, "sweep", str(spec))


@pytest.mark.parametrize("argv", [["--help"], ["simulate", "--help"], ["fly", "--help"], ["sitl", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0 and "usage: formflight" in capsys.readouterr().out


def test_help_and_usage_errors_import_nothing_heavy():
    # `--help` and argparse's usage errors build the parser only: no numba, scipy, pydantic,
    # matplotlib or pymavlink (their imports are what a person waits for)
    code = (
        "import sys\n"
        "from formflight.cli import main\n"
        "for argv in (['--help'], ['simulate', '--help'], ['fly', '--bogus'], ['sweep']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "heavy = [m for m in ('numba', 'scipy', 'pydantic', 'matplotlib', 'pymavlink') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_warm_compiles_or_loads_every_kernel(capsys):
    assert main(["warm", FAULTS]) == 0
    out = capsys.readouterr().out
    assert "simulator, ground station, simulated lab:" in out
    assert "compiled in" in out or "already cached (loaded) in" in out


def test_simulate_with_a_firmwares_attitude_gain(tmp_path, capsys):
    from lab import simulated

    assert main(["simulate", FAULTS, "--no-plots", "--firmware", "px4", "--out", str(tmp_path)]) == 0
    assert "onboard attitude loop: px4's default angle gain, 4 1/s" in capsys.readouterr().out
    got = json.loads((tmp_path / "metrics.json").read_text())["formation"]["rms_error_m"]
    assert got == simulated(FAULTS, "px4")["formation"]["rms_error_m"]  # what sitl's vehicles fly
    assert got > 2 * simulated(FAULTS)["formation"]["rms_error_m"]  # slower than the scenario's 12 1/s


def test_the_summary_fits_a_circle_only_to_a_path_that_is_one():
    # crossing: the leader flies a 0.4 m circle, its followers change places across it
    from formflight.cli import summary_tables
    from formflight.scenario import load_scenario
    from formflight.studies.metrics import compute_metrics
    from formflight.worlds.sim import simulate

    m = compute_metrics(simulate(load_scenario("crossing")).log)
    assert m["circles"]["leader"]["fit_rms_m"] < 0.02
    assert all(m["circles"][f"follower{k}"]["fit_rms_m"] > 0.1 for k in range(1, 5))
    rows = {t.title: [list(c.cells) for c in t.columns] for t in summary_tables(m)}["paths and chattering"]
    names, centres, radii = rows[0], rows[1], rows[2]
    lead = names.index("leader")
    assert centres[lead] != "no circle" and abs(float(radii[lead]) - 0.4) < 0.01
    assert all(centres[k] == "no circle" and radii[k] == "-" for k, n in enumerate(names) if n != "leader")


@pytest.mark.parametrize("thread", [False, True])
def test_the_command_exits_with_the_status_after_the_handlers_output_and_threads(tmp_path, thread):
    """``cli.entry`` skips the interpreter's teardown only when nothing else runs: the exit
    handlers have run, everything printed (a pipe buffers it) is out, and a thread still
    running is waited for, as a normal exit would. The thread writes its file only once the
    main thread has ended (a normal exit ends it, then waits for the other threads): a
    process ended at once would leave no file."""
    flag = tmp_path / "thread.txt"
    code = (
        "import atexit, threading\n"
        "from pathlib import Path\n"
        "import formflight.cli as cli\n"
        "atexit.register(lambda: print('handler ran'))\n"
        f"flag = Path({str(flag)!r})\n"
        f"if {thread}:\n"
        "    after_main = lambda: (threading.main_thread().join(), flag.write_text('done'))\n"
        "    threading.Thread(target=after_main).start()\n"
        "def main(argv=None):\n"
        "    print('x' * 200000)\n"
        "    return 3\n"
        "cli.main = main\n"
        "cli.entry()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr
    assert r.stdout.splitlines() == ["x" * 200000, "handler ran"]
    assert flag.exists() == thread


def test_help_and_usage_errors_exit_as_argparse_says():
    assert run("--help").returncode == 0 and "usage: formflight" in run("--help").stdout
    bad = run("simulate", "--bogus")
    assert bad.returncode == 2 and "unrecognized arguments: --bogus" in bad.stderr


# ---- seeing a run: run.mcap, plot reading it, --animate (issue 29) ----


def _short_scenario(tmp_path):
    """The paper's scenario, 6 s in formation (a run of about 20 s)."""
    from importlib import resources

    text = resources.files("formflight").joinpath("scenarios", "paper.toml").read_text()
    text = text.replace("duration_s = 60.0", "duration_s = 6.0").replace("settle_s = 10.0", "settle_s = 1.0")
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def test_simulate_writes_the_mcap_and_plot_reads_it_back(tmp_path):
    from formflight.studies.mcap import layout_json

    out, plots, again = tmp_path / "sim", tmp_path / "plots", tmp_path / "again"
    assert main(["simulate", str(_short_scenario(tmp_path)), "--out", str(out), "--no-plots"]) == 0
    assert json.loads((out / "foxglove-layout.json").read_text()) == json.loads(
        layout_json(["leader", "follower1"])
    )
    assert main(["plot", str(out / "run.mcap"), "--out", str(plots)]) == 0
    assert main(["plot", str(out), "--out", str(again)]) == 0
    simulated = json.loads((out / "metrics.json").read_text())
    del simulated["timing"]  # (only a run has its wall-clock timing)
    from_mcap = json.loads((plots / "metrics.json").read_text())
    assert from_mcap == simulated == json.loads((again / "metrics.json").read_text())  # the same numbers
    assert (plots / "trajectory.png").stat().st_size > 0
    alone = tmp_path / "alone"  # a folder with only the run's MCAP file
    alone.mkdir()
    (alone / "run.mcap").write_bytes((out / "run.mcap").read_bytes())
    assert main(["plot", str(alone), "--out", str(tmp_path / "p3")]) == 0
    assert json.loads((tmp_path / "p3" / "metrics.json").read_text()) == from_mcap
    assert main(["simulate", str(_short_scenario(tmp_path)), "--out", str(tmp_path / "n"), "--no-mcap"]) == 0
    assert (
        not (tmp_path / "n" / "run.mcap").exists() and not (tmp_path / "n" / "foxglove-layout.json").exists()
    )


def test_animate_from_simulate_and_from_plot(tmp_path, capsys, monkeypatch):
    from PIL import Image

    from formflight.studies import animation

    monkeypatch.setattr(animation, "encoders", lambda: (None, True))  # the GIF, whatever is installed
    out = tmp_path / "sim"
    argv = ["simulate", str(_short_scenario(tmp_path)), "--out", str(out), "--no-plots", "--animate"]
    assert main([*argv, "--speed", "20"]) == 0
    said = capsys.readouterr().out
    assert "flight.gif" in said and "20x real speed" in said and "ffmpeg is not on PATH" in said
    with Image.open(out / "flight.gif") as gif:
        frames = gif.n_frames
    from formflight.log import read_log

    t = read_log(out).t
    assert frames == animation.frame_count(float(t[-1] - t[0]), animation.FPS, 20.0)
    assert f"flight.gif: {frames} frames at {animation.FPS} fps" in said
    assert (
        main(["plot", str(out / "run.mcap"), "--out", str(tmp_path / "p"), "--animate", "--speed", "20"]) == 0
    )
    with Image.open(tmp_path / "p" / "flight.gif") as gif:
        assert gif.n_frames == frames
    monkeypatch.setattr(animation, "encoders", lambda: (None, False))
    err = error_of(capsys, *argv)  # refused before the run
    assert "no video encoder: ffmpeg is not on PATH and Pillow is not installed" in err
    assert "--speed = 0: must be a number > 0" in error_of(
        capsys, "plot", str(out), "--animate", "--speed", "0"
    )


def test_bad_inputs_a_new_user_tries_are_one_line_each(tmp_path):
    """Each as a real process: status 2, one line on stderr beginning with error:, no traceback."""
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    cases = [
        (["plot", str(empty)], f"error: LOG = '{empty}': is an empty file"),
        (["simulate", "--log-hz", "100000"], "error: --log-hz = 100000: allowed above 0 up to 1000 Hz"),
        (["sweep", "/dev/null"], "error: SPEC = '/dev/null': is not a regular file"),
        (
            [
                "fly",
                "--mocap",
                "vicon://",
                "--vehicle",
                "leader=udp:127.0.0.1:9",
                "--vehicle",
                "follower1=udp:127.0.0.1:9",
            ],
            "error: --mocap = 'vicon://': no host (e.g. vicon://192.168.1.10); expected vicon://HOST",
        ),
    ]
    for argv, message in cases:
        r = run(*argv, "--out", str(tmp_path / "o")) if argv[0] in ("simulate", "plot") else run(*argv)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith(message), (argv, r.stderr)
    spec = tmp_path / "spec.toml"
    spec.write_text("\n")
    r = run("sweep", str(spec))
    assert r.returncode == 2 and "is empty; a sweep spec names a scenario and its axes" in r.stderr


def test_plot_refuses_what_is_no_log_in_one_line(tmp_path, capsys):
    import foxglove

    other = tmp_path / "other.mcap"
    ctx = foxglove.Context()
    with foxglove.open_mcap(other, context=ctx):
        foxglove.Channel("/x", context=ctx).log({"a": 1}, log_time=1)
    assert "not an MCAP file of formflight" in error_of(
        capsys, "plot", str(other), "--out", str(tmp_path / "o")
    )
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not a zip")
    assert "not a formflight log" in error_of(capsys, "plot", str(junk), "--out", str(tmp_path / "o"))
    assert "a run.mcap" in error_of(capsys, "plot", str(tmp_path / "none"))
