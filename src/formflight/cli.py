"""The ``formflight`` command: simulate, compare, sweep, plot (and, for labs, sitl, fly)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from rich.markup import escape
from rich.table import Table

from .errors import UserError
from .interfaces.link.registry import dialect_names
from .ui import console, err_console, progress

if TYPE_CHECKING:
    import numpy as np

    from .log import FlightLog
    from .scenario import Scenario
    from .studies.drawing import DrawHere, Drawing
    from .studies.live import LiveFeed
    from .worlds.sitl import SitlLab
    from .worlds.station import GroundStation

#: the summary prints a vehicle's fitted circle only when its path stays within this
#: fraction of the radius of it (RMS); otherwise it says "no circle"
NOT_A_CIRCLE = 0.1


def _fmt(v: float, unit: str = "", digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}{unit}"


def summary_tables(metrics: dict) -> list[Table]:
    """Short human-readable summary of a metrics dict: formation table, per-vehicle table."""
    f = Table(title=f"formation: {metrics['scenario']} (seed {metrics['seed']}), settled window")
    for col in ("follower", "RMS [m]", "max [m]", "e_D RMS [m]", "e_α RMS [°]", "min sep [m]"):
        f.add_column(col, justify="left" if col == "follower" else "right")
    for name, d in metrics["formation"]["followers"].items():
        f.add_row(
            name,
            _fmt(d["rms_error_m"]),
            _fmt(d["max_error_m"]),
            _fmt(d["rms_distance_error_m"]),
            _fmt(d["rms_angle_error_deg"]),
            _fmt(d["min_separation_m"]),
        )
    v = Table(title="paths and chattering")
    for col in (
        "vehicle",
        "centre [cm]",
        "radius [m]",
        "TV/s [m/s³]",
        "1-20Hz [m/s²]",
        "peak [Hz]",
        "tilt>2Hz [°]",
    ):
        v.add_column(col, justify="left" if col == "vehicle" else "right")
    for name, circ in metrics["circles"].items():
        ch = metrics["chattering"][name]
        c = circ["center_m"]
        circle = circ["fit_rms_m"] <= NOT_A_CIRCLE * circ["radius_m"]  # (False for NaN)
        v.add_row(
            name,
            f"{100 * c[0]:+.1f},{100 * c[1]:+.1f}" if circle else "no circle",
            f"{circ['radius_m']:.3f}" if circle else "-",
            _fmt(ch["accel_tv_per_s"]),
            _fmt(ch["accel_band_rms"]),
            _fmt(ch["spectral_peak_hz"]),
            _fmt(ch["tilt_hf_rms_deg"]),
        )
    return [f, v]


def output_dir(path: str, option: str = "--out") -> Path:
    """The output folder ``path``, created if missing.

    Raises:
        UserError: ``path`` names an existing file, or cannot be created (naming the option).
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UserError(f"{option} = {path!r}: is an existing file; give a folder (it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{option} = {path!r}: cannot create the folder ({exc.strerror})") from None
    return out


def cmd_simulate(args: argparse.Namespace) -> int:
    drawing = None
    if not args.no_plots:  # a process that imports matplotlib while this one simulates
        import numpy  # noqa: F401  (both need it: imported once, before the fork)

        from .studies.drawing import start

        drawing = start()
    try:
        return _simulate(args, drawing)
    except BaseException:
        if drawing is not None:
            drawing.cancel()
        raise


def _simulate(args: argparse.Namespace, drawing: Drawing | DrawHere | None) -> int:
    from .precompile import begin, cache_is_warm

    if not cache_is_warm():
        console.print("first run: compiling the simulator (a few seconds; cached for later runs)")
    begin()  # on a cold cache a helper compiles while this process imports, loads and checks

    from . import _jit
    from .log import start_write_log
    from .scenario import load_scenario, with_overlays, with_overrides
    from .studies.metrics import compute_metrics
    from .worlds.sim import simulate

    sc = with_overlays(load_scenario(args.scenario), args.overlay)
    overrides = {}
    if args.duration is not None:
        overrides["duration_s"] = args.duration
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.firmware is not None:  # the firmware's default attitude loop (link/tuning.py)
        from .interfaces.link import tuning

        gain = tuning.default_attitude_gain(args.firmware)
        overrides["autopilot.att_rp"] = gain
        console.print(f"onboard attitude loop: {args.firmware}'s default angle gain, {gain:g} 1/s")
    if overrides:
        sc = with_overrides(sc, overrides, source="command line")
    _check_log_hz(args.log_hz, sc.rates.physics_hz)
    if args.animate:
        _check_animation(args.speed)
    out = output_dir(args.out)
    with progress(f"simulating {sc.name}") as prog:
        task = prog.add_task("sim", total=1.0)
        res = simulate(
            sc, log_hz=args.log_hz, progress=lambda done, total: prog.update(task, completed=done / total)
        )
    if drawing is not None:
        drawing.draw(res.log, out)  # first: the figures take longest
    writing = start_write_log(res.log, out)  # the CSVs are written while the metrics are computed
    mcap = None
    if not args.no_mcap:  # (foxglove-sdk, in a process of its own, beside the metrics)
        from .studies.mcap import start_write_mcap

        mcap = start_write_mcap(res.log, out / "run.mcap", safety=res.world.sf)
    metrics = compute_metrics(res.log, res.wall_s, res.sim_s)
    metrics["timing"]["physics_steps"] = res.physics_steps
    metrics["timing"]["compile_or_load_s"] = res.prepare_s
    # which compiled code ran: formflight.aot's module alone, or numba's JIT (its cache)
    metrics["timing"]["compiled_code"] = "numba JIT" if _jit.active() else "ahead-of-time module"
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    for table in summary_tables(metrics):  # while the log files and the figures are written
        console.print(table)
    fl = metrics["flight"]
    console.print(
        f"simulated {res.sim_s:.1f} s ({sc.duration_s:g} s in formation) in {res.wall_s:.3f} s of compiled "
        f"loop: real-time factor {metrics['timing']['real_time_factor']:.0f}x; "
        f"all landed and disarmed: {'yes' if fl['all_landed_disarmed'] else 'NO'}"
        + (f"; left the arena: {', '.join(fl['left_arena'])}" if fl["left_arena"] else "")
    )
    files = writing.wait() + (drawing.wait() if drawing is not None else [])
    if mcap is not None:
        from .studies.mcap import layout_json

        files.append(mcap.wait())
        layout = out / "foxglove-layout.json"  # the layout of docs/, for this run's vehicles
        layout.write_text(layout_json(res.log.names))
        files.append(layout)
    if args.animate:
        files.append(_animate(res.log, out, args.speed, res.world.sf))
    console.print(f"wrote {out / 'metrics.json'} and {len(files)} more files to {out}/")
    if args.live is not None:  # the run replayed to a viewer, paced at --speed
        from .studies.live import replay

        feed = _open_feed(args.live, res.log.names, res.world.sf, list(sc.arena.z_m))
        try:
            replay(feed, res.log, args.speed)
        finally:
            feed.close()
    return 0


def _check_log_hz(log_hz: float | None, physics_hz: float) -> None:
    """``--log-hz``: above 0, at most the physics rate (a log tick is a physics step).

    Raises:
        UserError: naming the option, the value and the allowed range."""
    if log_hz is not None and not 0 < log_hz <= physics_hz:
        raise UserError(
            f"--log-hz = {log_hz:g}: allowed above 0 up to {physics_hz:g} Hz, the physics rate "
            "(rates.physics_hz): the log records at most one row per physics step"
        )


def _check_animation(speed: float) -> None:
    """``--animate``: a usable ``--speed`` and an encoder, before any work is done."""
    if not (speed > 0 and math.isfinite(speed)):
        raise UserError(f"--speed = {speed:g}: must be a number > 0 (1: real speed, 4: four times faster)")
    from .studies.animation import choose_writer

    choose_writer()  # raises the one-line error when there is no encoder


def _animate(log: FlightLog, out: Path, speed: float, safety: np.ndarray | None = None) -> Path:
    """Write the animation into ``out``, say which file and why; return its path."""
    from .studies.animation import animate

    with console.status(f"drawing the animation ({speed:g}x real speed) ..."):
        a = animate(log, out, speed=speed, safety=safety)
    pace = "real speed" if speed == 1 else f"{speed:g}x real speed"
    console.print(f"wrote {a.path}: {a.frames} frames at {a.fps:g} fps, {pace} ({a.reason})")
    return a.path


#: what ``plot`` reads, for its messages
LOG_FORMS = "give a log.npz or its folder, a flight-log folder, or a run.mcap"


def read_any_log(path: Path) -> FlightLog:
    """A simulation's or a flight's log (:func:`formflight.log.read_log`) or an MCAP file of
    ``simulate`` (:func:`formflight.studies.mcap.read_mcap`).

    Raises:
        UserError: no such file, an empty file, or not a formflight log, in one line."""
    import zipfile

    from .log import read_log
    from .studies.mcap import is_mcap, read_mcap

    where = f"LOG = {str(path)!r}"
    if not path.exists():
        raise UserError(f"{where}: no such file or directory ({LOG_FORMS})")
    if path.is_file() and path.stat().st_size == 0:
        raise UserError(f"{where}: is an empty file ({LOG_FORMS})")
    alone = path.is_dir() and not (path / "log.npz").exists() and not (path / "flight.csv").exists()
    if alone and (path / "run.mcap").exists():
        path = path / "run.mcap"  # a folder with only the MCAP file of a run
    if is_mcap(path):
        try:
            return read_mcap(path)
        except (OSError, ValueError, KeyError) as exc:
            raise UserError(f"{where}: not an MCAP file of formflight: {exc}") from None
    try:
        return read_log(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise UserError(f"{where}: not a formflight log ({exc}); {LOG_FORMS}") from None


def cmd_plot(args: argparse.Namespace) -> int:
    from .studies.metrics import compute_metrics
    from .studies.plots import paper_figures

    if args.animate:
        _check_animation(args.speed)
    log = read_any_log(Path(args.log))
    out = output_dir(args.out)
    position = log.meta.get("position", "true")
    metrics = compute_metrics(log, position=position)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    paper_figures(log, out, position)
    for table in summary_tables(metrics):
        console.print(table)
    console.print(f"wrote metrics.json and the paper's figures to {out}/")
    if args.animate:
        _animate(log, out, args.speed)
    return 0


def _sitl_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario ``sitl`` serves: ``args.scenario``, with ``--vehicles`` followers placed
    in its formation shape, or evenly spaced on eq 14 at its first follower's distance [m]."""
    from .scenario import load_scenario, with_overrides

    sc = load_scenario(args.scenario)
    if args.vehicles is not None and args.vehicles != len(sc.names):
        if args.vehicles < 1:
            raise UserError(f"--vehicles = {args.vehicles}: must be >= 1")
        if sc.formation_plan.offset:  # the followers take their places in the scenario's shape
            if sc.formation.shape is None:
                raise UserError(
                    f"--vehicles = {args.vehicles}: scenario {sc.name!r} places its followers by "
                    "offset_m; with --vehicles it needs formation.shape"
                )
            fol: list[dict[str, object]] = [{"name": f"follower{k}"} for k in range(1, args.vehicles)]
        else:  # evenly spaced on eq 14
            d = sc.followers[0].distance_m if sc.followers else sc.d_lc
            fol = [
                {"name": f"follower{k}", "angle_deg": 360.0 * k / args.vehicles, "distance_m": d}
                for k in range(1, args.vehicles)
            ]
        sc = with_overrides(sc, {"followers": fol}, source="command line")
    return sc


def _cmd_sitl(args: argparse.Namespace) -> int:
    """``formflight sitl``: serve a simulated lab until Ctrl-C."""
    import signal

    from .interfaces.link import failsafe, tuning
    from .interfaces.link.mavlink import load_signing_key
    from .worlds.sitl import SitlLab, parse_fault

    sc = _sitl_scenario(args)
    if args.host not in ("127.0.0.1", "localhost", "::1") and not args.allow_remote:
        raise UserError(
            f"--host = {args.host!r}: the lab binds to loopback; pass --allow-remote to bind elsewhere"
        )
    params = (
        {**failsafe.LAB_VALUES[args.autopilot], **tuning.LAB_VALUES[args.autopilot]}
        if args.guide_params
        else {}
    )
    for item in args.param or []:
        name, sep, value = item.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise UserError(f"--param = {item!r}: expected NAME=NUMBER, e.g. FS_GCS_ENABLE=5")
    lab = SitlLab(
        sc,
        params=params,
        base_port=args.mavlink_base_port,
        mocap_port=args.mocap_port,
        dialect=args.autopilot,
        host="127.0.0.1" if args.host == "localhost" else args.host,
        faults=[parse_fault(f, sc.names) for f in args.fault or []],
        seed=args.seed,
        signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
        serial=args.serial,
        hover_throttle=args.hover_throttle,
        estimator=args.estimator,
        px4_ports=args.px4_ports,
        lockstep=args.lockstep,
    )
    if args.radio and args.serial:
        raise UserError("--radio and --serial: the radio relay is a UDP relay; choose one")
    if args.radio and args.px4_ports:
        raise UserError("--radio and --px4-ports: the radio relay fronts a listening vehicle; choose one")
    if args.radio:
        from .interfaces.link.radio import parse_radio

        lab.add_radios(
            parse_radio(args.radio), args.mavlink_base_port + 1000 if args.mavlink_base_port else 0
        )
    if args.live is not None:  # the lab's true states, live
        from .worlds.packing import pack_safety

        lab.feed = _open_feed(args.live, list(sc.names), pack_safety(sc), list(sc.arena.z_m))
    signal.signal(signal.SIGINT, lab.stop)
    signal.signal(signal.SIGTERM, lab.stop)
    console.print(f"formflight sitl: {len(lab.vehicles)} vehicles ({args.autopilot}), scenario {sc.name}")
    for e in lab.endpoints():
        console.print(f"  --vehicle {e}")
    console.print(f"  --mocap optitrack://{lab.host}:{lab.natnet.command_port}?interface={lab.host}")
    if lab.clock_url is not None:  # lockstep: lab time moves only when that station asks
        console.print(f"  --clock {lab.clock_url}")
    console.print("ready (Ctrl-C to stop)")
    sys.stdout.flush()
    try:
        lab.run(args.duration)
    finally:
        lab.close()
        if lab.feed is not None:
            lab.feed.close()
    _sitl_report(lab)
    return 0


def _sitl_report(lab: SitlLab) -> None:
    """What ``sitl`` prints when it stops: each vehicle's counters, then how the loop kept
    time (real time: its longest pass and the stale frames; lockstep: where lab time ended)."""
    for v in lab.vehicles:
        console.print(
            f"{v.name}: received {v.setpoints} setpoints, {v.vision} vision estimates, {v.bad_data} malformed"
            + (f", {v.dropped} lost to the silent link" if v.dropped else "")
            + (f", {v.refused} disarms refused" if v.refused else "")
            + (f", {v.ignored} targets ignored" if v.ignored else "")
        )
    if lab.lockstep is not None:
        console.print(
            f"sitl stopped at lab time {lab.t_lab:.3f} s (lockstep: {lab.lockstep.requests} steps"
            + (f"; {lab.ended}" if lab.ended else "")
            + f"; {lab.mocap.frames_sent} mocap frames sent)"
        )
        return
    console.print(
        f"sitl stopped (longest loop pass in flight: {1000 * lab.max_gap_s:.0f} ms; "
        f"{lab.stale_frames} stale mocap frames dropped)"
    )


def _cmd_fly(args: argparse.Namespace) -> int:
    from .clock import make_clock
    from .scenario import load_scenario, with_overlays
    from .worlds.station import GroundStation, SafetyConfig

    sc = with_overlays(load_scenario(args.scenario), args.overlay)
    clock = make_clock(args.clock)  # the wall clock, or a lockstep session with a simulated lab
    links = {}
    for item in args.vehicle:
        if "=" not in item:
            raise UserError(f"--vehicle = {item!r}: expected NAME=LINK, e.g. leader=udp:127.0.0.1:14540")
        name, link = item.split("=", 1)
        links[name] = link
    if args.geofence_margin is not None and not 0.0 <= args.geofence_margin < 2.0:
        raise UserError(f"--geofence-margin = {args.geofence_margin}: allowed 0 to 2 m")
    if args.mocap_timeout is not None and not 0.02 <= args.mocap_timeout <= 1.0:
        raise UserError(f"--mocap-timeout = {args.mocap_timeout}: allowed 0.02 to 1 s")
    safety = SafetyConfig.from_scenario(  # the scenario's [safety], these options override it
        sc,
        others_on_loss=args.on_loss,
        geofence_margin_m=args.geofence_margin,
        mocap_timeout_s=args.mocap_timeout,
    )
    gs = GroundStation(
        sc,
        args.mocap,
        links,
        Path(args.log),
        dialect=args.autopilot,
        safety=safety,
        preflight_timeout_s=args.preflight_timeout,
        signing_key=args.signing_key,
        command=args.command,
        vision_hz=args.vision_rate,
        allow_unsafe_failsafe=args.allow_unsafe_failsafe,
        clock=clock,
    )
    gs.feed = _live_feed(args, gs)
    try:
        res = gs.fly(args.duration)
    except UserError as exc:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        return _leave(gs, 2)
    for name, st in gs.link_stats().items():
        if st["malformed"] or st["foreign"]:
            console.print(
                f"{name}'s link: {st['messages']} messages, {st['malformed']} malformed frames and "
                f"{st['foreign']} messages from other systems ignored"
            )
    console.print(f"flight {'completed' if res.completed else 'ended'}: {res.reason}; log in {res.log_dir}/")
    if not args.no_mcap and res.log_dir is not None:
        _flight_mcap(res.log_dir, gs)
    return _leave(gs, 0 if res.completed else 1)


def _live_feed(args: argparse.Namespace, gs: GroundStation) -> LiveFeed | None:
    """``--live [PORT]``: the live view's server (``studies.live``) for the station's flight
    (its vehicles and safety thresholds), or None."""
    if args.live is None:
        return None
    return _open_feed(args.live, gs.names, gs.safety_row(), list(gs.sc.arena.z_m))


def _open_feed(port: int, names: list[str], safety_row: np.ndarray, arena_z: list[float]) -> LiveFeed:
    """A live view's server on 127.0.0.1:``port`` (0: a free one), announced with its port."""
    if not 0 <= port <= 65535:
        raise UserError(f"--live = {port}: a port 0-65535 (0: a free one)")
    from .studies.live import LiveFeed

    feed = LiveFeed(names, safety_row, {"arena": {"z": arena_z}}, port=port)
    console.print(
        f"live view: ws://127.0.0.1:{feed.port} (Foxglove or Lichtblick: Open connection, "
        "Foxglove WebSocket; layout docs/foxglove-layout.json)"
    )
    sys.stdout.flush()
    return feed


def _flight_mcap(log_dir: Path, gs: GroundStation) -> None:
    """The flight as ``run.mcap`` beside its CSV log, with the station's own safety
    thresholds (its clock: flight time from the first tick); the flight's verdict does not
    depend on it, so a failure to write it is one warning line."""
    from .log import read_log
    from .studies.mcap import write_mcap

    try:
        path = write_mcap(read_log(log_dir), log_dir / "run.mcap", safety=gs.safety_row())
    except (UserError, ValueError, OSError) as exc:
        err_console.print(f"[bold yellow]warning:[/] no run.mcap: {escape(str(exc))}", highlight=False)
        return
    console.print(f"wrote {path} (open it in Foxglove with docs/foxglove-layout.json)")


def _leave(gs: GroundStation, rc: int) -> int:
    """Exit code of ``fly``, after stopping the mocap reader process (a no-op if it already
    stopped at the end of the flight; needed when the flight was refused before take-off)."""
    gs.poses.close()
    if gs.feed is not None:
        gs.feed.close()
    return rc


def _live_option(s: argparse.ArgumentParser, what: str) -> None:
    """``--live [PORT]`` (fly, sitl, simulate)."""
    s.add_argument(
        "--live",
        type=int,
        nargs="?",
        const=8765,
        metavar="PORT",
        help=f"serve {what} live over the Foxglove WebSocket protocol on 127.0.0.1:PORT "
        "(default 8765; 0: a free port)",
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formflight", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate a scenario: paper figures, metrics.json, logs")
    s.add_argument("scenario", nargs="?", default="paper", help="path or shipped name (default: paper)")
    s.add_argument("--out", default="out", help="output folder (default: out/)")
    s.add_argument("--duration", type=float, help="formation-phase duration [s] (default: the scenario's)")
    s.add_argument("--seed", type=int, help="random seed (default: the scenario's)")
    _overlay_option(s)
    s.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    s.add_argument(
        "--no-mcap",
        action="store_true",
        help="skip run.mcap (the run for Foxglove / Lichtblick: 3D scene, plottable topics, events) "
        "and its foxglove-layout.json",
    )
    _animation_options(s)
    _live_option(s, "the run once simulated, replayed at --speed,")
    s.add_argument(
        "--log-hz",
        type=float,
        help="log rate [Hz], at most the physics rate (decimation; default: the scenario's)",
    )
    s.add_argument(
        "--firmware",
        choices=["px4", "ardupilot"],
        help="fly the onboard attitude loop with that firmware's default gain (PX4 MC_ROLL_P, "
        "ArduCopter ATC_ANG_RLL_P) instead of the scenario's autopilot.att_rp, as `sitl` does",
    )
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("plot", help="figures and metrics.json from a flight or simulation log")
    s.add_argument("log", help="log.npz or the folder that holds it, a flight-log folder, or a run.mcap")
    s.add_argument("--out", default="out", help="output folder (default: out/)")
    _animation_options(s)
    s.set_defaults(func=cmd_plot)

    s = sub.add_parser("sitl", help="a simulated lab on loopback: MAVLink vehicles and a NatNet mocap server")
    s.add_argument("scenario", nargs="?", default="paper", help="path or shipped name (default: paper)")
    _live_option(s, "the vehicles' true states")
    s.add_argument(
        "--vehicles",
        type=int,
        help="number of vehicles (default: the scenario's); the followers evenly spaced on eq 14, or in the "
        "scenario's formation.shape",
    )
    s.add_argument(
        "--mavlink-base-port",
        type=int,
        default=14540,
        help="first vehicle's UDP port, the others follow (default 14540; 0: free ports, printed)",
    )
    s.add_argument(
        "--mocap-port",
        type=int,
        default=1510,
        help="NatNet command port; data on the next one (default 1510; 0: free ports, printed)",
    )
    s.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    s.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    s.add_argument("--allow-remote", action="store_true", help=argparse.SUPPRESS)
    s.add_argument("--duration", type=float, help="stop after this many seconds (default: run until Ctrl-C)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument(
        "--fault",
        action="append",
        help="inject a fault KIND:VEHICLE:SECONDS after the first arm; KIND: mocap-stop, mocap-nan, "
        "mocap-jump, push, collide, garbage, link-stop, disarm-refused, arm-refused, no-streams, "
        "estimate-jump, stuck (docs/lab-guide.md)",
    )
    s.add_argument(
        "--serial",
        action="store_true",
        help="each vehicle on a serial pseudo-terminal (serial:/dev/pts/N:57600) instead of UDP",
    )
    s.add_argument(
        "--signing-key", help="require MAVLink 2 signing with this key file (unsigned commands ignored)"
    )
    s.add_argument("--radio", help="a radio per link: BAUD[,LATENCY_MS[,LOSS]], e.g. 57600,10,0.01")
    s.add_argument(
        "--param",
        action="append",
        metavar="NAME=VALUE",
        help="set an autopilot parameter on every vehicle (default: the firmware's defaults; "
        "docs/lab-guide.md lists what a lab sets, e.g. FS_GCS_ENABLE=5)",
    )
    s.add_argument(
        "--guide-params",
        action="store_true",
        help="set the parameters docs/lab-guide.md tells a lab to set (failsafes that land in place, "
        "ArduPilot GUID_OPTIONS = 8), as a configured vehicle has them; --param overrides",
    )
    s.add_argument(
        "--hover-throttle",
        type=float,
        help="the airframe's true hover throttle, 0.1-0.9 (default: from the scenario's thrust); "
        "ArduPilot reports it as its learned MOT_THST_HOVER, PX4's MPC_THR_HOVER stays a parameter",
    )
    s.add_argument(
        "--px4-ports",
        action="store_true",
        help="PX4 SITL's UDP layout: vehicle N listens on BASE+40+N (14580+N) and sends to BASE+N "
        "(14540+N); the printed links are udpin:HOST:BASE+N (fly listens there)",
    )
    s.add_argument(
        "--estimator",
        choices=["vision", "onboard"],
        default="vision",
        help="the vehicles' position source: vision (default: only VISION_POSITION_ESTIMATE, as in a "
        "mocap lab; none for 1 s and they have no position) or onboard (their own, e.g. GPS)",
    )
    s.add_argument(
        "--lockstep",
        action="store_true",
        help="run in lockstep with one ground station instead of on the wall clock: lab time moves "
        "only when `fly --clock lockstep://HOST:PORT` (the printed --clock line) asks, so a loopback "
        "flight runs as fast as the machine allows and the same on a busy machine (tests, fast "
        "deterministic loopback flights); --duration is then lab time; UDP links only (no --serial, "
        "no --radio); it waits for a station for as long as it takes. Real labs and real firmware always run "
        "in real time",
    )
    s.set_defaults(func=_cmd_sitl)

    s = sub.add_parser("fly", help="fly a scenario: mocap in, formation control, MAVLink out")
    s.add_argument("scenario", nargs="?", default="paper", help="path or shipped name (default: paper)")
    _overlay_option(s)
    s.add_argument(
        "--mocap",
        required=True,
        help="vicon://HOST, optitrack://HOST[:PORT], qualisys://HOST, "
        "vrpn://HOST, or mavlink (each vehicle's telemetry)",
    )
    s.add_argument(
        "--vehicle",
        action="append",
        default=[],
        metavar="NAME=LINK",
        help="one per vehicle: NAME=udpout:HOST:PORT (or udp:; the vehicle listens) | udpin:HOST:PORT "
        "(the station listens) | tcp:HOST:PORT | serial:/dev/ttyUSB0:57600",
    )
    s.add_argument("--duration", type=float, help="formation-phase duration [s] (default: the scenario's)")
    s.add_argument("--log", default="flight_log", help="flight-log folder (default: flight_log/)")
    s.add_argument("--autopilot", choices=list(dialect_names()), default="px4")  # the station's dialects
    s.add_argument(
        "--geofence-margin",
        type=float,
        help="software geofence: the arena shrunk by this much [m] (default: the scenario's "
        "safety.geofence_margin_m, 0.15)",
    )
    s.add_argument("--signing-key", help="sign every MAVLink 2 message with this key file")
    s.add_argument(
        "--command",
        choices=["attitude", "acceleration", "position"],
        default="attitude",
        help="attitude (the paper's split, default), acceleration, or position (the autopilot's position "
        "loop tracks the formation reference with velocity and acceleration feed-forward)",
    )
    s.add_argument(
        "--preflight-timeout",
        type=float,
        default=10.0,
        help="give up the pre-flight checks after this many seconds (default 10)",
    )
    s.add_argument(
        "--vision-rate",
        type=float,
        default=30.0,
        help="forward mocap to each autopilot's estimator as VISION_POSITION_ESTIMATE at this rate "
        "[Hz] (default 30; 0: off; never with --mocap mavlink, which would echo each vehicle's own "
        "estimate back to it)",
    )
    s.add_argument(
        "--mocap-timeout",
        type=float,
        help="a body without a plausible pose for this long is lost [s] (default: the scenario's "
        "safety.mocap_timeout_s, 0.1: 20 frames at 200 Hz)",
    )
    s.add_argument(
        "--no-mcap", action="store_true", help="skip run.mcap (the flight for Foxglove / Lichtblick)"
    )
    _live_option(s, "the flight")
    s.add_argument(
        "--allow-unsafe-failsafe",
        action="store_true",
        help="fly even when an autopilot's link-loss or geofence failsafe would climb out of the arena "
        "(warned, and recorded in meta.json)",
    )
    s.add_argument(
        "--on-loss",
        choices=["land", "hold", "continue"],
        help="what the other vehicles do when one loses mocap or its link (default: the "
        "scenario's safety.on_loss, land)",
    )
    s.add_argument(
        "--clock",
        metavar="lockstep://HOST:PORT",
        help="the station's clock (default: real time, the wall clock): lockstep://HOST:PORT flies "
        "in lockstep with `formflight sitl --lockstep` (the address it prints), in simulated time "
        "that moves only as the station asks: for tests and fast deterministic loopback flights. "
        "Real labs and real firmware always run in real time",
    )
    s.set_defaults(func=_cmd_fly)

    w = sub.add_parser(
        "warm",
        help="compile everything ahead of time (simulator, ground station, simulated lab) into the "
        "cache, and build the ahead-of-time module, so that no later command compiles: before a lab "
        "session, or after installing",
    )
    w.add_argument("scenario", nargs="?", default="paper", help="path or shipped name (default: paper)")
    w.set_defaults(func=_cmd_warm)
    c = sub.add_parser("compare", help="what each of the paper's ideas buys: variants x seeds")
    c.add_argument("scenario", nargs="?", default="paper", help="path or shipped name (default: paper)")
    c.add_argument("--out", default="out/compare", help="output folder (default: out/compare)")
    c.add_argument("--seeds", type=int, default=8, help="seeds per variant (default: 8)")
    _overlay_option(c)
    c.add_argument("--duration", type=float, help="formation-phase duration [s]")
    c.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="threads (default: 2)")
    c.set_defaults(func=_cmd_compare)
    s = sub.add_parser(
        "identify",
        help="fit each vehicle's attitude response (delay, time constant), hover thrust and vertical "
        "response from a `fly` flight log; write a scenario overlay and plots",
    )
    s.add_argument("log", help="a `fly` flight-log folder (flight.csv, meta.json)")
    s.add_argument("--out", help="output folder (default: the log folder)")
    s.add_argument(
        "--scenario", help="scenario for the vehicles' mass and gravity (default: the one meta.json names)"
    )
    s.add_argument(
        "--bootstrap", type=int, default=100, help="bootstrap replicas for the uncertainties (default 100)"
    )
    s.add_argument(
        "--pose-latency",
        type=float,
        default=0.0,
        help="the measured attitude's own latency, mocap to station [s], taken off the delay (default 0)",
    )
    s.set_defaults(func=_cmd_identify)
    s = sub.add_parser("sweep", help="Monte Carlo / grid sweep from a spec file, local or on Dask")
    s.add_argument("spec", help="sweep spec (TOML)")
    s.add_argument("--out", default="out/sweep", help="output folder (default: out/sweep); reruns resume")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, help="local processes (default: all cores)")
    g.add_argument("--scheduler", help="address of a running dask.distributed scheduler")
    s.set_defaults(func=_cmd_sweep)
    return p


def _overlay_option(s: argparse.ArgumentParser) -> None:
    """``--overlay FILE`` (repeatable): scenario tables merged over the scenario."""
    s.add_argument(
        "--overlay",
        action="append",
        default=[],
        metavar="FILE",
        help="a TOML file of scenario tables merged over the scenario, e.g. the overlay `formflight "
        "identify` writes (repeatable; later files win)",
    )


def _cmd_identify(args: argparse.Namespace) -> int:
    """``formflight identify LOG``: the vehicles of a flight log, fitted (studies/identify.py)."""
    from .studies.identify import identify_log, identity_table, write_identity

    if args.bootstrap < 0:
        raise UserError(f"--bootstrap = {args.bootstrap}: must be a whole number >= 0")
    if not 0.0 <= args.pose_latency <= 0.5:
        raise UserError(f"--pose-latency = {args.pose_latency}: allowed 0 to 0.5 s")
    log = Path(args.log)
    with progress(f"identifying {log.name}") as prog:
        task = prog.add_task("fit", total=1.0)
        ident = identify_log(
            log,
            scenario=args.scenario,
            bootstrap=args.bootstrap,
            pose_latency_s=args.pose_latency,
            progress=lambda d, n: prog.update(task, completed=d / n),
        )
    console.print(identity_table(ident))
    paths = write_identity(ident, output_dir(args.out) if args.out else log)
    console.print(f"wrote {', '.join(p.name for p in paths)} to {paths[0].parent}/")
    return 0


def _animation_options(s: argparse.ArgumentParser) -> None:
    """``--animate`` and ``--speed`` (simulate and plot)."""
    s.add_argument(
        "--animate",
        action="store_true",
        help="also write the flight as a video: flight.mp4 when ffmpeg is on PATH, else flight.gif",
    )
    s.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="with --animate or --live: play the run this many times faster than real time (default 1)",
    )


def _cmd_warm(args: argparse.Namespace) -> int:
    """``formflight warm``: compile (or find cached) every kernel simulate, fly and sitl use."""
    from .precompile import begin, cache_is_warm

    t0 = time.perf_counter()
    cold = not cache_is_warm()
    begin()
    from .scenario import load_scenario, with_overrides
    from .worlds.packing import setup
    from .worlds.sim import simulate
    from .worlds.station import warm_kernels

    sc = load_scenario(args.scenario)
    simulate(with_overrides(sc, {"duration_s": 5.0, "settle_s": 1.0}, source="warm"))
    warm_kernels(setup(sc))
    done = ["simulator", "ground station"]
    try:
        from .worlds.sitl import SitlLab

        SitlLab(sc, base_port=0, mocap_port=0).close()  # builds and warms its loop, binds loopback only
        done.append("simulated lab")
    except UserError as exc:  # no lab extra: nothing of the lab to compile
        console.print(f"simulated lab skipped: {escape(str(exc))}")
    state = "compiled" if cold else "already cached (loaded)"
    console.print(f"{', '.join(done)}: {state} in {time.perf_counter() - t0:.1f} s")
    from . import aot

    if aot.status() not in ("built", "off"):
        console.print("building the ahead-of-time module (simulate without numba; once per version) ...")
    ok, how = aot.build()
    if ok:
        console.print(f"ahead-of-time module: {how} ({aot.module_path().parent})")
    else:
        console.print(f"ahead-of-time module: not built: {escape(how)}; commands run on the JIT cache")
    return 0


# the commands' modules are imported when a command runs, never to build the parser: `--help`
# and usage errors import no numba, scipy, pydantic or matplotlib (benchmarks/bench_startup.py)
def _cmd_compare(args: argparse.Namespace) -> int:
    from .scenario import load_scenario, with_overlays, with_overrides
    from .studies.compare import compare_markdown, run_compare, write_compare

    if args.seeds < 1:
        raise UserError(f"--seeds = {args.seeds}: must be a whole number >= 1")
    sc = with_overlays(load_scenario(args.scenario), args.overlay)
    if args.duration is not None:
        sc = with_overrides(sc, {"duration_s": args.duration}, source="command line")
    seeds = list(range(sc.seed, sc.seed + args.seeds))
    with progress(f"compare {sc.name}") as prog:
        task = prog.add_task("runs", total=1.0)
        cr = run_compare(
            sc, seeds, workers=args.workers, progress=lambda d, n: prog.update(task, completed=d / n)
        )
    paths = write_compare(cr, Path(args.out), sc.name)
    console.print(compare_markdown(cr, sc.name).split("\n\n")[1])
    console.print(f"wrote {', '.join(p.name for p in paths)} to {args.out}/")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .studies.sweep import load_sweep_spec, run_sweep

    path = Path(args.spec)
    where = f"SPEC = {str(path)!r}"
    if not path.exists():
        raise UserError(f"{where}: no such file")
    if not path.is_file():
        kind = "a folder" if path.is_dir() else "not a regular file (a device or a pipe)"
        raise UserError(f"{where}: is {kind}; give a sweep spec, a TOML file (docs/studies.md)")
    if not path.read_bytes().strip():
        raise UserError(f"{where}: is empty; a sweep spec names a scenario and its axes (docs/studies.md)")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers = {args.workers}: must be >= 1")
    spec = load_sweep_spec(path)
    out = Path(args.out)
    with progress(f"sweep {path.name}") as prog:
        task = prog.add_task("runs", total=1.0)
        res = run_sweep(
            spec,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=lambda d, n: prog.update(task, completed=d / n),
        )
    failed = sum(r["status"] != "ok" for r in res.rows)
    console.print(
        f"{len(res.rows)} runs ({res.executed} new, {res.skipped} already done, {failed} failed); "
        f"wrote {', '.join(p.name for p in res.paths)} to {out}/"
    )
    return 0


def _cancel_compile() -> None:
    """A command that ends on an error leaves no compile running behind it."""
    from .precompile import cancel

    cancel()


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, run, turn user mistakes into one clear line and exit status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    try:
        rc = args.func(args)
    except UserError as exc:
        _cancel_compile()
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        return 2
    except KeyboardInterrupt:
        _cancel_compile()
        err_console.print("interrupted")
        return 130
    except (FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError) as exc:
        # an output path that cannot be written: the user's to fix, so one line, no traceback
        _cancel_compile()
        err_console.print(f"[bold red]error:[/] {escape(str(exc.filename))}: {exc.strerror}", highlight=False)
        return 2
    if getattr(args, "verbose", False):
        err_console.print(f"done in {time.perf_counter() - t0:.1f} s")
    return rc


def entry() -> None:
    """The ``formflight`` command (and ``python -m formflight.cli``): :func:`main`, then the
    exit. With nothing left running (no thread but this one; child processes are waited by
    the commands, or by the exit handlers), the exit handlers run, the output is flushed
    and the process ends without the interpreter's teardown, which frees every module
    (about 0.06-0.09 s here, 10-15 % of a cached ``simulate``). Otherwise, the usual exit."""
    try:
        rc = main()
    except SystemExit as exc:  # argparse's --help and usage errors
        if not (exc.code is None or isinstance(exc.code, int)):
            raise
        rc = exc.code or 0
    import threading

    if isinstance(rc, int) and threading.active_count() == 1:
        import atexit

        atexit._run_exitfuncs()  # what the teardown would run first (and clears them)
        if threading.active_count() == 1:  # no handler left a thread behind
            import contextlib

            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(OSError, ValueError):  # a closed pipe or stream
                    stream.flush()
            os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
