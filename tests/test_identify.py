"""System identification (formflight.studies.identify, `formflight identify`): a known delay
and time constant come back out of a synthetic log and a simulated one; the CLI writes an
overlay that `simulate --overlay` flies; bad input gives one clear line; the firmware traces
of tests/data/firmware/ still give the values measured on PX4 and ArduCopter."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from formflight.cli import main
from formflight.errors import UserError
from formflight.log import FlightLog, read_log, write_log
from formflight.scenario import ScenarioError, load_scenario, with_overlays, with_overrides
from formflight.studies.identify import fit_attitude, fit_trace, identify_log
from formflight.worlds.sim import simulate

FIRMWARE = Path(__file__).parent / "data" / "firmware"


def _first_order(t: np.ndarray, u: np.ndarray, delay: float, tau: float) -> np.ndarray:
    """The exact response of ``tau y' + y = u(t - delay)`` to ``u`` held over fine steps."""
    y = np.empty_like(t)
    y[0] = u[0]
    ud = np.interp(t - delay, t, u)
    for k in range(1, len(t)):
        a = math.exp(-(t[k] - t[k - 1]) / tau)
        y[k] = a * y[k - 1] + (1.0 - a) * 0.5 * (ud[k] + ud[k - 1])
    return y


def test_a_known_delay_and_time_constant_come_back_from_a_synthetic_log():
    rng = np.random.default_rng(5)
    fine = np.arange(0.0, 20.0, 0.001)
    steps = np.repeat(rng.normal(0.0, 0.05, 40), len(fine) // 40)  # a random staircase [rad]
    u_fine = steps + 0.02 * np.sin(2 * np.pi * 0.7 * fine)
    y_fine = _first_order(fine, u_fine, 0.140, 0.120)
    t_log = fine[::5]  # a 200 Hz log of the command
    t_meas = fine[::40]  # a 25 Hz attitude stream
    y = y_fine[::40] + rng.normal(0.0, 0.002, t_meas.size) + 0.01  # noise and a trim offset
    fit, fitted = fit_attitude(t_log, u_fine[::5], t_meas, y, bootstrap=30, seed=1)
    assert fit.delay_s == pytest.approx(0.140, abs=0.004)
    assert fit.tau_s == pytest.approx(0.120, abs=0.006)
    assert abs(fit.delay_s - 0.140) < 4 * fit.delay_sd + 2e-3 and 0 < fit.delay_sd < 0.01
    assert fit.offset_rad == pytest.approx(0.01, abs=1e-3) and fit.fit > 0.99
    assert fitted.shape == t_meas.shape


@pytest.fixture(scope="module")
def delayed_log(tmp_path_factory):
    """A short simulated flight with autopilot.att_delay_s = 0.12 s, att_rp = 6 1/s."""
    sc = with_overrides(
        load_scenario("paper"),
        {"duration_s": 4.0, "settle_s": 0.5, "mission.takeoff_s": 2.0, "mission.join_s": 2.0,
         "autopilot.att_delay_s": 0.12, "autopilot.att_rp": 6.0},
    )  # fmt: skip
    out = tmp_path_factory.mktemp("sim")
    write_log(simulate(sc, seed=3).log, out)
    return out


def test_a_simulated_delay_and_attitude_gain_are_identified_back(delayed_log):
    ident = identify_log(delayed_log, bootstrap=10)
    for v in ident.vehicles:
        for a in (v.roll, v.pitch):
            # the rate loop, the motors and the radio add their own tens of ms to the delay
            # the angle loop is given, and make it respond faster than 1 / att_rp
            assert 0.12 + 0.02 <= a.delay_s <= 0.12 + 0.08, (v.name, a)
            assert a.fit > 0.98
        assert v.vertical.gain == pytest.approx(1.0, abs=0.05)  # the simulator flies newtons as sent
        assert v.vertical.hover_throttle is None  # no station's throttle scaling in a simulation
    eq = ident.equivalent  # what simulator_equivalent takes them off again
    assert eq.att_delay_s == pytest.approx(0.12, abs=0.015) and eq.att_rp == pytest.approx(6.0, rel=0.15)
    assert ident.overlay() == {
        "autopilot": {"att_rp": round(eq.att_rp, 3), "att_delay_s": round(eq.att_delay_s, 4)}
    }


def test_the_cli_writes_an_overlay_and_plots_that_simulate_accepts(delayed_log, tmp_path, capsys):
    out = tmp_path / "ident"
    assert main(["identify", str(delayed_log), "--out", str(out), "--bootstrap", "3"]) == 0
    assert {"overlay.toml", "identify.json", "identify_leader.png", "identify_follower1.png"} <= {
        p.name for p in out.iterdir()
    }
    ov = tomllib.loads((out / "overlay.toml").read_text())
    assert set(ov) == {"autopilot"} and set(ov["autopilot"]) == {"att_rp", "att_delay_s"}
    assert json.loads((out / "identify.json").read_text())["overlay"] == ov
    assert "simulator equivalent (overlay)" in capsys.readouterr().out.replace("\n", " ")
    sc = with_overlays(load_scenario("paper"), [out / "overlay.toml"])
    assert sc.autopilot.att_delay_s == ov["autopilot"]["att_delay_s"] and sc.name == "paper"
    short = tmp_path / "short.toml"  # a second overlay: a short flight
    short.write_text("duration_s = 4.0\nsettle_s = 0.5\n[mission]\ntakeoff_s = 2.0\njoin_s = 2.0\n")
    sim = tmp_path / "sim"
    overlays = ["--overlay", str(out / "overlay.toml"), "--overlay", str(short)]
    assert main(["simulate", *overlays, "--no-plots", "--no-mcap", "--out", str(sim)]) == 0
    assert json.loads((sim / "metrics.json").read_text())["flight"]["all_landed_disarmed"]


def test_bad_input_gives_one_clear_line(tmp_path, capsys):
    with pytest.raises(UserError, match="no such folder"):
        identify_log(tmp_path / "nothing")
    with pytest.raises(UserError, match="not a flight log"):
        identify_log(tmp_path)
    (tmp_path / "flight.csv").write_text("t,vehicle\n")
    with pytest.raises(UserError, match=r"without its meta\.json"):
        identify_log(tmp_path)
    (tmp_path / "meta.json").write_text('{"names": ["leader"]}')
    with pytest.raises(UserError, match="not a formflight flight log"):
        identify_log(tmp_path)
    assert main(["identify", str(tmp_path / "nothing")]) == 2
    assert "FLIGHT_LOG" in capsys.readouterr().err
    with pytest.raises(UserError, match=r"attitude samples|hardly moves"):
        fit_attitude(np.arange(0.0, 5.0, 0.005), np.zeros(1000), np.arange(0.0, 5.0, 0.005), np.zeros(1000))


def test_too_little_airborne_data_is_refused(delayed_log, tmp_path):
    log = read_log(delayed_log)
    cut = log.t < log.meta["t_form"] - 1.0  # take-off and 1 s of the join
    write_log(FlightLog(log.names, log.t[cut], log.data[cut], log.events, log.meta), tmp_path)
    with pytest.raises(UserError, match=r"s airborne .* identify needs 3 s"):
        identify_log(tmp_path, bootstrap=0)


def test_a_bad_overlay_names_the_file_the_key_and_what_is_allowed(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[autopilot]\natt_delay_s = 0.9\n")
    with pytest.raises(
        ScenarioError, match=r"bad.toml: autopilot.att_delay_s = 0.9: .*less than or equal to 0.5"
    ):
        with_overlays(load_scenario("paper"), [bad])
    bad.write_text("[autopilot]\natt_dealy_s = 0.1\n")
    with pytest.raises(
        ScenarioError, match=r"autopilot\.att_dealy_s.*unknown key; allowed here: .*att_delay_s"
    ):
        with_overlays(load_scenario("paper"), [bad])
    with pytest.raises(ScenarioError, match=r"--overlay = .*no such file"):
        with_overlays(load_scenario("paper"), [tmp_path / "none.toml"])


#: the values measured on the firmware traces (docs/lab-guide.md, "Identify your vehicles";
#: fit_trace with 100 bootstrap replicas, 2026-12-22): (trace, axis) -> (delay, tau) [s],
#: their standard deviations in the comments
FIRMWARE_VALUES = {
    ("attitude_ardupilot.csv", "roll"): (0.0299, 0.1602),  # ± 0.9 ms, ± 3.0 ms
    ("attitude_ardupilot.csv", "pitch"): (0.0303, 0.1603),  # ± 0.5 ms, ± 2.6 ms
    ("attitude_px4.csv", "roll"): (0.1539, 0.0397),  # ± 3.4 ms, ± 9.7 ms
    ("attitude_px4.csv", "pitch"): (0.1161, 0.0814),  # ± 4.8 ms, ± 7.3 ms
}


@pytest.mark.parametrize("trace", ["attitude_ardupilot.csv", "attitude_px4.csv"])
def test_the_firmware_traces_give_the_measured_values(trace):
    path = FIRMWARE / trace
    assert path.stat().st_size <= 100_000
    for fit in fit_trace(path, bootstrap=20):
        delay, tau = FIRMWARE_VALUES[(trace, fit.axis)]
        assert fit.delay_s == pytest.approx(delay, abs=2 * fit.delay_sd + 1e-3), fit
        assert fit.tau_s == pytest.approx(tau, abs=2 * fit.tau_sd + 1e-3), fit
        assert fit.fit > 0.98
