"""Every autopilot dialect x every command mode, end to end on loopback, on the paper scenario.

Usage: python benchmarks/firmware_matrix.py [--scenario paper] [--jobs 2]

For each of PX4 and ArduPilot (as ``formflight sitl --autopilot`` models them, with only the
parameters docs/lab-guide.md tells a lab to set: ``--guide-params``; the onboard attitude
gains at the firmware's defaults, or with ``--matched-gains`` at the scenario's) and each of
``fly --command attitude|acceleration|position``: one whole flight through real MAVLink 2
and the NatNet mocap path. Reported: exit code and "flight completed", the take-off (highest
point before the landing above the take-off height, and the height error when the formation
began), formation RMS next to the simulator's with the same firmware's attitude gain
(``formflight simulate --firmware``), minimum separation, the vehicles' true vertical speed
at touchdown (the lab's report), and whether both were landed and disarmed.
Writes benchmarks/results/firmware_matrix.json. Takes about 1.5 min per flight (paper).
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the flight tests' helpers
from _common import table, write_json

from formflight.ground.mission import PH_FORMATION, PH_LAND
from formflight.interfaces.link import tuning
from formflight.log import read_log
from formflight.scenario import load_scenario, with_overrides
from formflight.studies.metrics import compute_metrics
from formflight.worlds.sim import simulate
from lab import events, fly_in_lab

COMMANDS = ("attitude", "acceleration", "position")
DIALECTS = ("px4", "ardupilot")


def sim_rms(scenario: str, dialect: str, matched: bool) -> float:
    """Formation RMS [m] of the simulator with the attitude gain the lab flies: the
    firmware's default, or (``matched``) the scenario's own."""
    sc = load_scenario(scenario)
    if not matched:
        sc = with_overrides(sc, {"autopilot.att_rp": tuning.default_attitude_gain(dialect)}, source="matrix")
    return float(compute_metrics(simulate(sc).log)["formation"]["rms_error_m"])


def flight(scenario: str, dialect: str, command: str, matched: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        rc, out, err, lab_out = fly_in_lab(
            tmp_path,
            ("--autopilot", dialect),
            ("--autopilot", dialect, "--command", command),
            scen=scenario,
            matched_gains=matched,
        )
        row: dict = {
            "dialect": dialect,
            "command": command,
            "exit": rc,
            "completed": "flight completed" in out,
        }
        try:
            log = read_log(tmp_path / "log")
        except Exception as exc:  # no log: the flight never began
            row["error"] = f"{exc}: {(out + err)[-300:]}"
            return row
        sc = load_scenario(scenario)
        over, err_form = [], []
        for k, name in enumerate(log.names):
            h = sc.leader_height if k == 0 else sc.follower_height(k - 1)
            ph, z = log.field("phase", name), log.field("z", name)
            over.append(float(z[ph < PH_LAND].max() - h))
            err_form.append(float(abs(z[int(np.argmax(ph >= PH_FORMATION))] - h)))
        m = compute_metrics(log, position="meas")
        touch = []
        for name in log.names:
            speeds = [float(x) for x in re.findall(rf"{name}: touched down at ([\d.]+) m/s", lab_out)]
            touch.append(speeds[-1] if speeds else float("nan"))
        row |= {
            "takeoff_overshoot_m": round(max(over), 3),
            "height_error_at_formation_m": round(max(err_form), 3),
            "rms_m": round(float(m["formation"]["rms_error_m"]), 4),
            "min_separation_m": round(float(m["formation"]["min_separation_m"]), 3),
            "touchdown_m_s": round(max(touch), 2),
            "landed_disarmed": all(f"{n}: disarmed" in lab_out for n in log.names)
            and {e[1] for e in events(tmp_path) if e[2] == "phase" and e[3] == "landed"} == set(log.names),
        }
        return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--jobs", type=int, default=2, help="flights side by side (each is two processes)")
    ap.add_argument(
        "--matched-gains",
        action="store_true",
        help="set the onboard attitude gains to the scenario's autopilot.att_rp (the lab guide's "
        "first way) instead of flying the firmware defaults",
    )
    args = ap.parse_args()
    matched = args.matched_gains
    sims = {d: round(sim_rms(args.scenario, d, matched), 4) for d in DIALECTS}
    combos = [(d, c) for d in DIALECTS for c in COMMANDS]
    with ThreadPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(lambda dc: flight(args.scenario, *dc, matched), combos))
    for r in rows:
        r["sim_rms_m"] = sims[r["dialect"]]
        if "rms_m" in r:
            r["rms_over_sim"] = round(r["rms_m"] / r["sim_rms_m"], 2)
    cols = [
        "dialect",
        "command",
        "exit",
        "completed",
        "takeoff_overshoot_m",
        "height_error_at_formation_m",
        "rms_m",
        "sim_rms_m",
        "rms_over_sim",
        "min_separation_m",
        "touchdown_m_s",
        "landed_disarmed",
    ]
    print(table([{c: r.get(c, "-") for c in cols} for r in rows], cols))
    name = "firmware_matrix_matched" if matched else "firmware_matrix"
    path = write_json(name, {"scenario": args.scenario, "matched_gains": matched, "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
