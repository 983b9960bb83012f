"""The checks before take-off, each a function of the station that either passes or names
what is wrong (``UserError``: ``fly`` exits 2 before anything arms). The plan and the links'
capacity are judged at once; then, until the timeout, the station talks to every autopilot
(heartbeats, telemetry requests, parameters, its version) and watches the poses until every
vehicle is ready (:func:`run_preflight`); then every vehicle must stand on its pad."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from rich.markup import escape

from ...errors import UserError
from ...interfaces.link.mavlink import link_budget
from ...interfaces.mocap.plausibility import implausible
from ...ui import console
from .config import (
    ESTIMATE_PREFLIGHT_M,
    MIN_TELEMETRY_HZ,
    ON_FLOOR_M,
    OPTIONAL_TELEMETRY_HZ,
    PAD_TOLERANCE_M,
    TELEMETRY_HZ,
    VERSION_WAIT_S,
)
from .supervisor import estimate_problem

if TYPE_CHECKING:
    from ...interfaces.link.mavlink import MavlinkVehicle
    from .context import StationState

#: the least pre-flight lasts [s] (rates are judged over a second)
MIN_PREFLIGHT_S = 1.5
#: the pre-flight loop's period [s]
PREFLIGHT_STEP_S = 0.02


def check_plan(gs: StationState) -> None:
    """The planned references: no two closer than the minimum separation unless something
    parts them (``control.avoidance``), every path inside the geofence, every height under
    its ceiling."""
    sc, names = gs.sc, gs.fleet.names
    fence = tuple(float(v) for v in gs.safety_row()[0:5])  # SF.FENCE: xmin, xmax, ymin, ymax, zmax
    tau, lead, refs = sc.planned_references(720)
    pts = [lead[:, :2], *refs]
    if sc.control.avoidance == "off" and len(pts) > 1:
        from ...ground.formation import closest_pair

        d, pair, when = closest_pair(pts, names, tau)
        if d < sc.formation.min_separation_m:  # a plan allowed to cross, and nothing to part them
            raise UserError(
                f"refused before take-off: the planned references of {pair} come {d:.2f} m apart "
                f"at t = {when:.1f} s of the formation phase (formation.planned_separation = "
                f"'allow'), closer than formation.min_separation_m = {sc.formation.min_separation_m} "
                'm, and control.avoidance is "off": set it to "cbf" to fly this plan'
            )
    for name, xy in zip(names, pts, strict=True):
        bad = (xy[:, 0] < fence[0]) | (xy[:, 0] > fence[1]) | (xy[:, 1] < fence[2]) | (xy[:, 1] > fence[3])
        if bad.any():
            k = int(np.argmax(bad))
            raise UserError(
                f"refused before take-off: {name}'s planned path reaches ({xy[k, 0]:.2f}, "
                f"{xy[k, 1]:.2f}) m, outside the geofence x [{fence[0]:.2f}, {fence[1]:.2f}], "
                f"y [{fence[2]:.2f}, {fence[3]:.2f}] m"
            )
    if max(sc.leader_height, *[sc.follower_height(k) for k in range(len(sc.followers))]) > fence[4]:
        raise UserError(f"refused before take-off: flight height above the geofence ceiling {fence[4]:.2f} m")


def check_link_budget(gs: StationState) -> None:
    """Every link must carry the plan's setpoints and vision with 10 % to spare."""
    setpoint = "SET_ATTITUDE_TARGET" if gs.command == "attitude" else "SET_POSITION_TARGET_LOCAL_NED"
    rate = gs.sc.link.rate_hz
    for r in gs.fleet:
        v = r.link
        need, cap = link_budget(rate, gs.vision_hz, v.baud, setpoint)
        if need > 0.9 * cap:
            raise UserError(
                f"refused before take-off: {r.name}'s link {v.url} carries {cap:.0f} B/s; the plan "
                f"({rate:g} Hz {setpoint} + {gs.vision_hz:g} Hz VISION_POSITION_ESTIMATE) needs "
                f"{need:.0f} B/s ({100 * need / cap:.0f} % of it, limit 90 %)"
            )


def slow_telemetry(v: MavlinkVehicle, now: float) -> dict[str, float]:
    """The telemetry of ``v`` that arrives slower than :data:`MIN_TELEMETRY_HZ`, as message
    type -> the rate to ask for [Hz]."""
    out = {}
    for key, hz in TELEMETRY_HZ.items():
        typ = v.dialect.attitude_message if key == "attitude" else key
        if v.tm.rate_hz(typ, now) < MIN_TELEMETRY_HZ[key]:
            out[typ] = hz
    return out


def telemetry_problem(v: MavlinkVehicle, typ: str, hz: float, now: float) -> str:
    """A missing stream, with what was asked and the parameter that sets it."""
    key = "attitude" if typ.startswith("ATTITUDE") else typ
    how, hint = v.dialect.telemetry_hint(typ, hz)
    return (
        f"{v.name}: {typ} at {v.tm.rate_hz(typ, now):.0f} Hz, at least "
        f"{MIN_TELEMETRY_HZ[key]:g} Hz needed (asked {hz:g} Hz with {how}; {hint})"
    )


def params_needed(gs: StationState, v: MavlinkVehicle) -> tuple[str, ...]:
    """The parameters read from ``v`` before take-off: failsafes, thrust semantics, hover
    thrust and attitude gains, and with its own estimate as the poses its height source."""
    return v.dialect.params_needed(gs.command, not gs.poses.independent)


def parameter_refusals(gs: StationState) -> list[str]:
    """Every parameter judged at once (failsafes that would climb out of the arena or leave
    a vehicle flying; command modes the autopilot would misread; a drifting height source
    under ``--mocap mavlink``): the refusals, or nothing. Passing, each vehicle's hover
    thrust is taken and attitude gains unlike the scenario's are warned about."""
    ceiling = gs.sc.arena.z_m[1]
    out = []
    unsafe = [
        f"{r.name}: {p}"
        for r in gs.fleet
        for p in r.link.dialect.failsafe_problems(r.link.tm.params, ceiling)
    ]
    if unsafe and gs.allow_unsafe_failsafe:
        for p in unsafe:
            console.print(f"[bold yellow]warning:[/] unsafe failsafe (--allow-unsafe-failsafe): {p}")
        gs.unsafe_failsafes = unsafe
    elif unsafe:
        out.append(
            f"unsafe failsafe parameters (in a {ceiling:g} m lab every failsafe must land in place; "
            "docs/lab-guide.md): " + "; ".join(unsafe)
        )
    misread = [
        f"{r.name}: {p}"
        for r in gs.fleet
        for p in r.link.dialect.tuning_problems(r.link.tm.params, gs.command)
    ]
    if misread:
        out.append(f"{gs.command} commands would be misread (docs/lab-guide.md): " + "; ".join(misread))
    else:
        _take_tuning(gs)
    if not gs.poses.independent:
        drift = [f"{r.name}: {p}" for r in gs.fleet for p in r.link.dialect.height_problems(r.link.tm.params)]
        if drift:
            out.append(
                "--mocap mavlink flies on each autopilot's own position estimate, and its height "
                "would drift (docs/lab-guide.md): " + "; ".join(drift)
            )
    return out


def _take_tuning(gs: StationState) -> None:
    """Each vehicle's hover thrust; a warning where the onboard attitude gains differ from
    the scenario's ``autopilot.att_rp`` (not in position mode: the autopilot's loops fly)."""
    for r in gs.fleet:
        d, params = r.link.dialect, r.link.tm.params
        r.hover = d.hover_thrust(params)
        if gs.command != "position":
            advice = d.gain_advice(params, gs.sc.autopilot.att_rp)
            if advice:
                gs.gain_advice.append(f"{r.name}: {advice}")
                console.print(f"[bold yellow]warning:[/] {escape(r.name)}: {escape(advice)}")


def check_start(gs: StationState, where: dict[str, np.ndarray]) -> None:
    """Refuse a start where a vehicle is not on its pad (within :data:`PAD_TOLERANCE_M`
    horizontally and :data:`ON_FLOOR_M` of the floor), its own estimate disagrees with its
    pose, or two vehicles stand closer than the minimum separation: the wrong body, a
    swapped pair, or (telemetry as poses) estimates that share no frame. ``where``: each
    vehicle's newest position [m]."""
    problems = []
    for r in gs.fleet:
        p, pad = where[r.name], gs.st.pads[r.index]
        r.landing.ground_z = float(p[2])  # the height it lands back to
        bad = estimate_problem(gs, r, p.tolist(), ESTIMATE_PREFLIGHT_M)
        if bad:
            problems.append(bad)
        off = float(np.hypot(p[0] - pad[0], p[1] - pad[1]))
        if off > PAD_TOLERANCE_M or p[2] > ON_FLOOR_M:
            problems.append(
                f"{r.name} is at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m, not on its pad "
                f"({pad[0]:.2f}, {pad[1]:.2f}) m (allowed: {PAD_TOLERANCE_M:g} m from it, "
                f"{ON_FLOOR_M:g} m above the floor)"
            )
    names = gs.fleet.names
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            d = float(np.linalg.norm(where[names[a]] - where[names[b]]))
            if d < gs.safety.min_separation_m:
                problems.append(
                    f"{names[a]} and {names[b]} are {d:.2f} m apart, less than the minimum "
                    f"separation {gs.safety.min_separation_m:.2f} m"
                )
    if problems:
        if not gs.poses.independent:
            problems.append("with --mocap mavlink each position is the autopilot's own estimate")
        raise UserError("refused before take-off: " + "; ".join(problems))


@dataclass
class Readiness:
    """What pre-flight has seen so far (times on the station's clock [s])."""

    t0: float
    seen: dict[str, list[float]]  # arrival times of plausible poses, per body
    where: dict[str, np.ndarray] = field(default_factory=dict)  # newest plausible position
    rejected: dict[str, str] = field(default_factory=dict)
    asked: dict[str, int] = field(default_factory=dict)  # telemetry requests sent
    optional_asked: set[str] = field(default_factory=set)
    judged: bool = False  # the parameters were read and found flyable
    last_hb: float = -math.inf

    def slow_bodies(self, now: float, expected_hz: float) -> list[str]:
        rates = {n: sum(1 for t in ts if now - t <= 1.0) for n, ts in self.seen.items()}
        return [f"{n} ({r} Hz)" for n, r in rates.items() if r < 0.5 * expected_hz]


def _talk(gs: StationState, rd: Readiness) -> None:
    """One pre-flight step with the autopilots: read them; once a second a heartbeat and a
    request for what is missing (streams, parameters, the version); PX4 a setpoint stream."""
    now = gs.clock.now()
    beat = now - rd.last_hb >= 1.0  # a ground station's heartbeat: 1 Hz
    for r in gs.fleet:
        v = r.link
        v.poll()
        if beat:
            v.heartbeat()
            missing = slow_telemetry(v, gs.clock.now())
            if missing:  # ask (again) for what does not arrive
                v.request_streams(missing, fallback=v.dialect.stream_fallback and rd.asked.get(r.name, 0) > 0)
                rd.asked[r.name] = rd.asked.get(r.name, 0) + 1
            unread = [n for n in params_needed(gs, v) if n not in v.tm.params]
            if unread:
                v.request_params(unread)
            if v.tm.capabilities is None:
                v.request_version()  # how it encodes integer parameters
            if r.name not in rd.optional_asked:  # its land detector, once
                v.request_streams(OPTIONAL_TELEMETRY_HZ)
                rd.optional_asked.add(r.name)
        if v.dialect.streams_before_offboard:
            v.send_attitude((1.0, 0.0, 0.0, 0.0), 0.0)
    if beat:
        rd.last_hb = gs.clock.now()


def _watch_poses(gs: StationState, rd: Readiness) -> None:
    for pose in gs.poses.drain():
        why = implausible(None, 0.0, pose.p, pose.q, gs.safety.max_speed_m_s, gs.poses.frame_dt)
        if why:
            rd.rejected[pose.name] = why
        else:
            rd.seen[pose.name].append(pose.t)
            rd.where[pose.name] = np.asarray(pose.p, dtype=float)
    gs.poses.introduce([r.link for r in gs.fleet])


def _ready(gs: StationState, rd: Readiness) -> bool:
    """Judge the parameters as soon as all are read (a refusal does not wait for the
    autopilot to be ready); ready when telemetry, the autopilots' own pre-arm checks and
    the poses all are."""
    now = gs.clock.now()
    links = [r.link for r in gs.fleet]
    links_ok = all(now - v.tm.t_heartbeat < 2.0 for v in links)
    params_ok = all(all(n in v.tm.params for n in params_needed(gs, v)) for v in links)
    version_ok = now - rd.t0 >= VERSION_WAIT_S or all(v.tm.capabilities is not None for v in links)
    if links_ok and params_ok and version_ok and not rd.judged:
        refused = parameter_refusals(gs)
        if refused:
            raise UserError("refused before take-off: " + "; ".join(refused))
        rd.judged = True
    telemetry_ok = not any(slow_telemetry(v, now) for v in links)
    ready_ok = not not_ready(gs)
    poses_ok = not rd.slow_bodies(now, gs.poses.expected_hz)
    return rd.judged and telemetry_ok and ready_ok and poses_ok and now - rd.t0 >= MIN_PREFLIGHT_S


def not_ready(gs: StationState) -> list[str]:
    """The vehicles whose autopilot reports its own pre-arm checks failing (SYS_STATUS
    MAV_SYS_STATUS_PREARM_CHECK): arming them now would be refused (PX4: "Arming denied:
    Resolve system health failures first" while its estimator converges)."""
    return [r.name for r in gs.fleet if r.link.tm.prearm_ok is False]


def _timeout_problems(gs: StationState, rd: Readiness) -> list[str]:
    """Everything that kept pre-flight from passing, named."""
    now = gs.clock.now()
    problems = []
    dead = [r.name for r in gs.fleet if now - r.link.tm.t_heartbeat >= 2.0]
    if dead:
        problems.append(f"no heartbeat from {', '.join(dead)}")
    slow = rd.slow_bodies(now, gs.poses.expected_hz)
    if slow:
        problems.append(f"mocap too slow or missing: {', '.join(slow)}")
    for r in gs.fleet:
        if r.name in dead:
            continue
        for typ, hz in slow_telemetry(r.link, now).items():
            problems.append(telemetry_problem(r.link, typ, hz, now))
        unread = [n for n in params_needed(gs, r.link) if n not in r.link.tm.params]
        if unread:
            problems.append(f"{r.name}: parameters {', '.join(unread)} not read (no PARAM_VALUE)")
    for name in not_ready(gs):
        texts = gs.fleet.named(name).link.tm.texts
        text = next((tx for _, sev, tx in reversed(texts) if sev <= 4), "")
        problems.append(
            f"{name}: its own pre-arm checks do not pass (SYS_STATUS)"
            + (f"; it says: {text}" if text else "")
        )
    for name, why in rd.rejected.items():
        problems.append(f"implausible poses of {name} ({why})")
    problems.extend(gs.poses.problems())
    return problems


def run_preflight(gs: StationState, timeout_s: float) -> None:
    """Every check, in order; returns when the flight may start, raises ``UserError``
    naming every problem otherwise."""
    check_plan(gs)
    check_link_budget(gs)
    gs.poses.start([r.link for r in gs.fleet], gs.vision_hz, gs.safety.max_speed_m_s, gs.signing_secret)
    clock = gs.clock
    rd = Readiness(t0=clock.now(), seen={n: [] for n in gs.fleet.names})
    while clock.now() - rd.t0 < timeout_s:
        _talk(gs, rd)
        _watch_poses(gs, rd)
        if _ready(gs, rd):
            check_start(gs, rd.where)
            return
        gs.poses.step_to(clock, clock.now() + PREFLIGHT_STEP_S)
    raise UserError("refused before take-off: " + "; ".join(_timeout_problems(gs, rd)))
