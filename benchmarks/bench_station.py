"""Ground-station timing on loopback: control-loop jitter and mocap-frame-to-command latency
with 2 and 10 vehicles over a whole flight (60 s of formation by default).

Usage: python benchmarks/bench_station.py [--duration 60] [--vehicles 2 10] [--live]
Starts ``formflight sitl`` with the scenario in a subprocess, flies it with the ground
station in this process (real motioncapture OptiTrack client, MAVLink 2 over UDP), and
reports p50/p99 of the wake-up delay (the loop is mocap-driven: a tick starts when a frame
arrives), of the latency from a frame's arrival at the host to the command computed from
it and to the last vehicle's command sent (on link ticks), the tick rate, and missed ticks
(no frame for two periods after the first second).
With ``--live`` every flight is flown twice, interleaved, with and without the live view
(``fly --live``: the Foxglove WebSocket server in its process, fed each tick without
blocking), and the table gives both and their ratio. Writes benchmarks/results/station.json
(``station_live.json`` with ``--live``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import tomli_w

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ring_scenario, table, write_json

from formflight.worlds.station import GroundStation


def run(n: int, duration: float, port: int, nice: int = 0, live: bool = False) -> dict:
    sc = ring_scenario(n, duration)
    with tempfile.TemporaryDirectory() as tmp:
        scen = Path(tmp) / "ring.toml"
        scen.write_text(tomli_w.dumps(sc.model_dump(mode="json", exclude_none=True)))
        sitl = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "formflight.cli",
                "sitl",
                str(scen),
                "--mavlink-base-port",
                str(port),
                "--mocap-port",
                str(port + 50),
                "--duration",
                str(duration + 60),
                "--guide-params",
            ],
            stdout=subprocess.PIPE,
            text=True,
            preexec_fn=(lambda: os.nice(nice)) if nice else None,
            # a lab niced on purpose keeps that priority (it would raise its own otherwise)
            env=dict(os.environ, FORMFLIGHT_REALTIME="0") if nice else None,
        )
        while not sitl.stdout.readline().startswith("ready"):
            pass
        links = {name: f"udp:127.0.0.1:{port + k}" for k, name in enumerate(sc.names)}
        gs = GroundStation(
            sc, f"optitrack://127.0.0.1:{port + 50}?interface=127.0.0.1", links, Path(tmp) / "log", live=False
        )
        if live:
            from formflight.studies.live import LiveFeed

            gs.feed = LiveFeed(gs.names, gs.safety_row(), {}, port=0)
        res = gs.fly()
        if gs.feed is not None:
            gs.feed.close()
        sitl.terminate()
        sitl.wait()
    late = np.array(gs.tick_lateness) * 1e3
    lat = np.array(gs.cmd_latency) * 1e3
    sent = np.array(gs.send_latency) * 1e3
    span = gs.tick_times[-1] - gs.tick_times[0] if len(gs.tick_times) > 1 else 0.0
    return {
        "vehicles": n,
        "live": live,
        "live_dropped": gs.feed.dropped if gs.feed is not None else 0,
        "completed": res.completed,
        "ticks": len(late),
        "missed_ticks": gs.missed_ticks,
        "wake_p50_ms": round(float(np.percentile(late, 50)), 3),
        "wake_p99_ms": round(float(np.percentile(late, 99)), 3),
        "latency_p50_ms": round(float(np.percentile(lat, 50)), 3),
        "latency_p99_ms": round(float(np.percentile(lat, 99)), 3),
        "sent_p50_ms": round(float(np.percentile(sent, 50)), 3),
        "sent_p99_ms": round(float(np.percentile(sent, 99)), 3),
        "tick_hz": round((len(gs.tick_times) - 1) / span, 1) if span else 0.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--vehicles", type=int, nargs="+", default=[2, 10])
    ap.add_argument(
        "--sitl-nice",
        type=int,
        default=0,
        help="run the simulated lab at this nice level (on a 2-core machine it competes with the "
        "station for the CPU; in a real lab it is not on the station's PC)",
    )
    ap.add_argument("--live", action="store_true", help="each flight with and without the live view")
    args = ap.parse_args()
    modes = (False, True) if args.live else (False,)
    rows = [
        run(n, args.duration, 26000 + 100 * k + 10 * j, args.sitl_nice, live)
        for k, n in enumerate(args.vehicles)
        for j, live in enumerate(modes)
    ]
    for r in rows:
        r["sitl_nice"] = args.sitl_nice
    print(table(rows, list(rows[0])))
    print(
        "wake: frame arrival -> tick start; latency: frame arrival -> command computed; sent: "
        "frame arrival -> every vehicle's command handed to its socket (link ticks); host clock"
    )
    if args.live:
        for off, on in zip(rows[::2], rows[1::2], strict=True):
            for key in ("latency_p50_ms", "latency_p99_ms", "sent_p50_ms"):
                on[f"{key}_ratio"] = round(on[key] / off[key], 3) if off[key] else None
        cols = ["vehicles", "live", "latency_p50_ms", "latency_p99_ms", "sent_p50_ms", "live_dropped"]
        cols += ["latency_p50_ms_ratio", "latency_p99_ms_ratio", "sent_p50_ms_ratio"]
        print(table([{c: r.get(c, "-") for c in cols} for r in rows], cols))
    name = "station" if not args.sitl_nice else f"station_sitl_nice{args.sitl_nice}"
    name += "_live" if args.live else ""
    p = write_json(name, {"duration_s": args.duration, "rows": rows})
    print(f"wrote {p}")
    os._exit(0)  # the mocap reader thread may be blocked inside motioncapture


if __name__ == "__main__":
    main()
