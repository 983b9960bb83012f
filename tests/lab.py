"""Helpers for the loopback flights: ``formflight sitl`` and ``formflight fly`` run as a user
runs them, each in its own process, on ports the system chooses (port 0, read back from
what ``sitl`` prints).

Nothing here bets on the wall clock: every wait is for an event (a line the lab printed, a
row in the station's event log) with a generous timeout that costs nothing when the event
comes, and a flight that hangs fails with the output seen so far.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from formflight.clock import Clock
from formflight.log import read_log
from formflight.scenario import load_scenario, with_overrides

DATA = Path(__file__).parent / "data"
SHORT = str(DATA / "lab_short.toml")  # the paper flight, 12 s in formation (about 21 s)
FAULTS = str(DATA / "lab_faults.toml")  # 4 s in formation, for the fault and e-stop flights

STARTUP_TIMEOUT_S = 180.0  # a cold compile cache on a slow, busy machine
FLIGHT_TIMEOUT_S = 240.0
EVENT_TIMEOUT_S = 120.0

#: the flights' mocap-loss timeout [s]: the default 0.1 s is 20 frames of a lab's own mocap
#: PC; here three simulated labs share two cores with the rest of the suite, and the
#: simulated mocap path (lab process, NatNet, the station's reader process) can pause: for a
#: tenth of a second usually, and on 2026-12-17 for 0.30-0.31 s in 2 of 11 runs of one
#: flight (the base commit's and the new alike), which landed everyone at 0.3 s. The faults
#: these flights inject stop mocap for good, so a longer wait still sees them
MOCAP_TIMEOUT_S = 0.6
ENV = dict(os.environ, PYTHONUNBUFFERED="1")  # the lab's lines are readable as they are printed


def wait_until(cond: Callable[[], object], timeout: float, what: str, poll_s: float = 0.05) -> object:
    """Poll ``cond`` until it returns something true; fail naming ``what`` after ``timeout``."""
    t0 = time.monotonic()
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll_s)


class Lab:
    """``formflight sitl`` in a child process; its output is collected line by line."""

    def __init__(
        self,
        *extra: str,
        scen: str = SHORT,
        vehicles: int | None = None,
        lab_params: bool = True,
        matched_gains: bool = True,
        lockstep: bool | None = None,
    ) -> None:
        cmd = [sys.executable, "-m", "formflight.cli", "sitl", scen, "--mavlink-base-port", "0"]
        cmd += ["--mocap-port", "0", "--duration", "600", *extra]
        if lockstep is None:  # serial lines and radios deliver late: they run in real time
            lockstep = not {"--serial", "--radio"} & set(extra)
        self.lockstep = lockstep
        if lockstep:
            cmd.append("--lockstep")
        if lab_params:  # the parameters the lab guide tells a lab to set
            cmd.append("--guide-params")
        if matched_gains:
            # the onboard attitude gains set to the scenario's autopilot.att_rp (one of the two
            # ways the lab guide gives), so that the flight is what `simulate` predicts; the
            # firmware defaults (slower, more sensitive to a busy machine) are flown where a
            # test says matched_gains=False
            gain = load_scenario(scen).autopilot.att_rp
            apm = "ardupilot" in extra
            for name in ("ATC_ANG_RLL_P", "ATC_ANG_PIT_P") if apm else ("MC_ROLL_P", "MC_PITCH_P"):
                cmd += ["--param", f"{name}={gain:g}"]
        if vehicles:
            cmd += ["--vehicles", str(vehicles)]
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=ENV,
            bufsize=1,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        try:
            wait_until(
                lambda: self.has("ready") or self.proc.poll() is not None,
                STARTUP_TIMEOUT_S,
                "the lab to start",
            )
        except AssertionError:
            self.stop()
            raise
        assert self.has("ready"), "sitl exited: " + self.output
        self.vehicle_args: list[str] = []
        self.mocap = ""
        self.clock = ""  # lockstep://HOST:PORT in lockstep, else "" (real time)
        for ln in self.lines:
            ln = ln.strip()
            if ln.startswith("--vehicle "):
                self.vehicle_args += ["--vehicle", ln.split(" ", 1)[1]]
            if ln.startswith("--mocap "):
                self.mocap = ln.split(" ", 1)[1]
            if ln.startswith("--clock "):
                self.clock = ln.split(" ", 1)[1]

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def has(self, text: str) -> bool:
        return any(text in ln for ln in self.lines)

    def link(self, name: str) -> str:
        """The printed link of vehicle ``name`` (``udp:127.0.0.1:PORT`` or ``serial:...``)."""
        for k in range(1, len(self.vehicle_args), 2):
            if self.vehicle_args[k].startswith(name + "="):
                return self.vehicle_args[k].split("=", 1)[1]
        raise KeyError(name)

    def wait_for(self, text: str, timeout: float = EVENT_TIMEOUT_S) -> None:
        wait_until(lambda: self.has(text), timeout, f"the lab to print {text!r}\n--- lab:\n{self.output}")

    def stop(self) -> str:
        """Stop the lab (SIGINT: it prints its counters) and return everything it printed."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        self._reader.join(timeout=30)
        return self.output

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


class Flight:
    """``formflight fly`` against a :class:`Lab`, in a child process."""

    def __init__(
        self, lab: Lab, log_dir: Path, *extra: str, scen: str = SHORT, vehicle_args=None, mocap=None
    ) -> None:
        self.log_dir = Path(log_dir)
        cmd = [sys.executable, "-m", "formflight.cli", "fly", scen, "--mocap", mocap or lab.mocap]
        cmd += [*(lab.vehicle_args if vehicle_args is None else vehicle_args), "--log", str(self.log_dir)]
        cmd += ["--mocap-timeout", str(MOCAP_TIMEOUT_S)]
        if lab.clock:  # the lab's own clock: lab and station step together
            cmd += ["--clock", lab.clock]
        self.proc = subprocess.Popen(
            [*cmd, *extra],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        self.out = self.err = ""

    def events(self) -> list[tuple[float, str, str, str]]:
        """The station's event log as written so far (flushed at least once a second)."""
        path = self.log_dir / "events.csv"
        if not path.exists():
            return []
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        return [(float(r[0]), r[1], r[2], ",".join(r[3:])) for r in rows[1:] if len(r) >= 3]

    def wait_event(self, vehicle: str, event: str, value: str = "", timeout: float = EVENT_TIMEOUT_S):
        """The first logged event ``(t, vehicle, event, value)`` that matches, once it is written."""

        def find():
            for e in self.events():
                if e[1] == vehicle and e[2] == event and value in e[3]:
                    return e
            if self.proc.poll() is not None:
                raise AssertionError(f"fly ended before {vehicle} {event} {value}: {self.finish()}")
            return None

        return wait_until(find, timeout, f"{vehicle}: {event} {value} in the station's event log")

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def finish(self, timeout: float = FLIGHT_TIMEOUT_S) -> tuple[int, str, str]:
        """Wait for ``fly`` to end: (exit code, stdout, stderr)."""
        try:
            out, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            raise AssertionError(f"fly did not end within {timeout:.0f} s:\n{out}\n{err}") from None
        self.out += out or ""
        self.err += err or ""
        return self.proc.returncode, self.out, self.err


def fly_in_lab(
    tmp_path: Path,
    sitl_args=(),
    fly_args=(),
    scen: str = SHORT,
    vehicles: int | None = None,
    matched_gains: bool = True,
) -> tuple[int, str, str, str]:
    """Start a lab, fly it once, stop the lab: (fly's exit code, stdout, stderr, the lab's output)."""
    with Lab(*sitl_args, scen=scen, vehicles=vehicles, matched_gains=matched_gains) as lab:
        rc, out, err = Flight(lab, tmp_path / "log", *fly_args, scen=scen).finish()
        lab_out = lab.stop()
    return rc, out, err, lab_out


def events(tmp_path: Path) -> list:
    return read_log(tmp_path / "log").events


def phases(ev: list, name: str) -> list[str]:
    return [e[3] for e in ev if e[1] == name and e[2] == "phase"]


def write_scenario(tmp_path: Path, overrides: dict, name: str, base: str = SHORT) -> str:
    """A lab scenario with overrides, as a TOML file for the CLI."""
    import tomli_w

    sc = with_overrides(load_scenario(base), overrides)
    path = tmp_path / f"{name}.toml"
    path.write_text(tomli_w.dumps(sc.model_dump(mode="json", exclude_none=True)))
    return str(path)


def simulated(scen: str, firmware: str | None = None) -> dict:
    """Metrics of ``scen`` in the simulator: the prediction a loopback flight is held to.
    ``firmware``: its onboard attitude loop flown with that dialect's default angle gain, as
    ``sitl --autopilot DIALECT`` flies it without matched gains (``formflight simulate
    --firmware``); None: the scenario's own ``autopilot.att_rp`` (a lab with matched gains)."""
    from formflight.interfaces.link import tuning
    from formflight.studies.metrics import compute_metrics
    from formflight.worlds.sim import simulate

    sc = load_scenario(scen)
    if firmware is not None:
        sc = with_overrides(sc, {"autopilot.att_rp": tuning.default_attitude_gain(firmware)}, source="test")
    return compute_metrics(simulate(sc).log)


def takeoff_heights(tmp_path: Path) -> dict[str, tuple[float, float]]:
    """Per vehicle, from the flight log: (highest point before the landing, height when the
    formation began) [m]."""
    import numpy as np

    from formflight.ground.mission import PH_FORMATION, PH_LAND

    log = read_log(tmp_path / "log")
    out = {}
    for name in log.names:
        ph, z = log.field("phase", name), log.field("z", name)
        out[name] = (float(z[ph < PH_LAND].max()), float(z[int(np.argmax(ph >= PH_FORMATION))]))
    return out


def touchdowns(lab_out: str, name: str) -> list[float]:
    """The vertical speeds [m/s] at which the lab saw ``name`` touch down, in order."""
    import re

    return [float(x) for x in re.findall(rf"{name}: touched down at ([\d.]+) m/s", lab_out)]


def free_udp_base(n: int, offsets: tuple[int, ...] = (0, 40)) -> int:
    """A UDP port B such that B + offset + k is free for every offset and k < n (bound and
    released here: the system picks B): for a lab with PX4's fixed port layout."""
    import socket

    for _ in range(50):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        base = probe.getsockname()[1]
        probe.close()
        if base + max(offsets) + n >= 65535:
            continue
        held = []
        try:
            for off in offsets:
                for k in range(n):
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    held.append(s)
                    s.bind(("127.0.0.1", base + off + k))
            return base
        except OSError:
            continue
        finally:
            for s in held:
                s.close()
    raise AssertionError("no free UDP port range found")


class StepClock(Clock):
    """A station clock that moves only when waited on (``formflight.clock``'s interface):
    in-process tests of pre-flight and the supervisor take no wall time. ``t``: its start [s]."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)
