"""A run as one MCAP file for Foxglove or Lichtblick (issue 29: "See the formation").

:func:`write_mcap` takes a :class:`~formflight.log.FlightLog` (a simulation's, or a
flight's, as :func:`formflight.log.read_log` reads both) and writes, through the official
``foxglove-sdk`` (import ``foxglove``), one MCAP file that both viewers open with no
plug-in. Log times are the run's own time (simulated time from 0 for a simulation) in
nanoseconds. World frame: the mocap frame, z up, metres (``docs/visualisation.md`` lists
every topic).

- ``/scene/arena`` (``foxglove.SceneUpdate``, once a second): the arena and the geofence
  as boxes with their edges.
- ``/scene/vehicles`` (``foxglove.SceneUpdate``, :data:`SCENE_HZ`): each vehicle as an arrow
  along its body x axis and a disc in its rotor plane (true attitude), its name, its
  reference (a sphere), and the formation's leader-follower links; a vehicle is drawn red
  while one of the safety rules holds for it (:func:`safety_bits`, the rules of
  :mod:`formflight.ground.safety` on the log).
- ``/scene/trails`` (``foxglove.SceneUpdate``, :data:`TRAIL_HZ`): each vehicle's path over
  the last :data:`TRAIL_S` seconds.
- ``/tf`` (``foxglove.FrameTransforms``, :data:`SCENE_HZ`): ``world`` -> each vehicle's
  body frame, to follow a vehicle with the camera.
- ``/vehicles/<name>/state`` (every log tick): the whole log row as float64 plus the
  formation error, the tracking error and the safety rules that hold (:data:`STATE_FIELDS`),
  schema ``formflight/msg/VehicleState`` in the ``ros2msg`` schema encoding with ``cdr``
  messages: plottable field by field (``/vehicles/follower1/state.formation_error_m``) and
  read back exactly by :func:`read_mcap`.
- ``/vehicles/<name>/phase`` (JSON, at each change): the phase's name, for a state panel.
- ``/events`` (``foxglove.Log``): the run's events (phases, safety onsets, failsafes).
- the metadata record ``formflight``: the log's names, fields, metadata and events (JSON),
  which :func:`read_mcap` needs to give back the log that was written.

The state messages are CDR, not JSON: a row of float64 is the CDR header and the row's
bytes (one array operation for a whole log), where ``json.dumps`` of a row took about
70 us (2 s for a paper run of two vehicles).
"""

from __future__ import annotations

import functools
import heapq
import json
import math
import os
import struct
import sys
import threading
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from ..ground.mission import PH_ARMED, PH_LANDED, PH_PREFLIGHT, PHASE_NAMES
from ..ground.safety import (
    RULE_ARENA,
    RULE_GEOFENCE,
    RULE_MOCAP_LOST,
    RULE_NAMES,
    RULE_SEPARATION,
    SEPARATION_MIN_Z_M,
    SF,
)
from ..log import LF, LOG_FIELDS, FlightLog

#: the state message: every field float64, in this order
STATE_FIELDS: tuple[str, ...] = ("t", *LOG_FIELDS, "formation_error_m", "tracking_error_m", "safety_rules")
STATE_SCHEMA = "formflight/msg/VehicleState"
#: the CDR encapsulation header: plain CDR, little endian (then the fields, 8-byte aligned)
CDR_HEADER = b"\x00\x01\x00\x00"
#: the metadata record's name, and the version of what it and the topics hold
METADATA_NAME = "formflight"
FORMAT_VERSION = "1"
TOPIC_ARENA = "/scene/arena"
TOPIC_SCENE = "/scene/vehicles"
TOPIC_TRAILS = "/scene/trails"
TOPIC_TF = "/tf"
TOPIC_EVENTS = "/events"
WORLD_FRAME = "world"
#: the 3D scene's rate [Hz] (the state topics have every log tick)
SCENE_HZ = 20.0
#: each vehicle's trail: this many seconds [s], one point per 1 / TRAIL_HZ [s]
TRAIL_S = 10.0
TRAIL_HZ = 5.0
#: vehicle colours (matplotlib's tab10 without its red, which means "a safety rule holds")
VEHICLE_COLORS = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
SAFETY_RED = "#e00000"
#: the ``foxglove.Log`` level of each event kind (others: info)
EVENT_LEVELS = {
    "safety": "Warning",
    "arena_exit": "Error",
    "link_failsafe": "Error",
    "formation_guard": "Warning",
    "mocap_lost": "Warning",
    "link_lost": "Warning",
    "land": "Warning",
    "kill": "Error",
    "refused": "Warning",
}


def state_topic(name: str) -> str:
    """The state topic of vehicle ``name``."""
    return f"/vehicles/{name}/state"


def phase_topic(name: str) -> str:
    """The phase topic of vehicle ``name``."""
    return f"/vehicles/{name}/phase"


def state_schema_text() -> str:
    """The ``ros2msg`` text of :data:`STATE_SCHEMA`: one ``float64`` line per field."""
    return "\n".join(f"float64 {f}" for f in STATE_FIELDS) + "\n"


# ---- what the log says, per tick ---------------------------------------------------------


def default_safety_row(meta: dict) -> np.ndarray:
    """The safety thresholds (SF.SIZE,) for a log whose caller has none: the arena of
    ``meta`` and the default ``[safety]`` of a scenario (geofence 0.15 m inside the arena,
    separation 0.6 of a simulation's ``meta["min_separation_m"]``, or a flight's own
    threshold, mocap watchdog 0.1 s). A simulation's or a flight's own row (``World.sf``,
    the station's) is better: pass it to :func:`write_mcap`."""
    from ..scenario import Safety  # (pydantic: only when no row is given)

    s = Safety()
    ar = meta["arena"]
    m = s.geofence_margin_m
    row = np.zeros(SF.SIZE)
    fence = (ar["x"][0] + m, ar["x"][1] - m, ar["y"][0] + m, ar["y"][1] - m, ar["z"][1] - m)
    row[SF.span("FENCE")] = fence
    row[SF.span("ARENA")] = (ar["x"][0], ar["x"][1], ar["y"][0], ar["y"][1], ar["z"][1])
    minsep = float(meta.get("min_separation_m", 0.0))
    # a flight's meta.json (``fly``) records the rule's threshold itself, a simulation's the
    # formation's clearance, of which the rule takes a fraction
    row[SF.MINSEP] = minsep if meta.get("position") == "meas" else s.separation_fraction * minsep
    row[SF.MOCAP_S] = s.mocap_timeout_s
    return row


def _outside(p: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Positions ``p`` (..., 3) [m] outside ``box`` (xmin, xmax, ymin, ymax, zmax): walls
    and ceiling (the floor is where vehicles land). NaN is never outside."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return (x < box[0]) | (x > box[1]) | (y < box[2]) | (y > box[3]) | (z > box[4])


def safety_bits(log: FlightLog, sf: np.ndarray) -> np.ndarray:
    """The safety rules that hold at each log tick, per vehicle: (T, N) int, bit k set while
    rule k of :data:`formflight.ground.safety.RULE_NAMES` holds. The rules of
    :func:`formflight.ground.safety.judge` on the logged state (the controller's own
    position ``x_meas`` [m; world], ``mocap_age`` [s], the phases), with the thresholds
    ``sf`` (SF.SIZE,): once the leader is airborne and for vehicles not landed, the mocap
    watchdog first, then (only for those it does not hold for) the arena, else the geofence,
    and the first pair (in order) closer than ``SF.MINSEP`` [m], both above
    :data:`~formflight.ground.safety.SEPARATION_MIN_Z_M`."""
    ph = log.field("phase")
    airborne = ~np.isin(ph[:, 0], (PH_PREFLIGHT, PH_ARMED, PH_LANDED))
    active = airborne[:, None] & (ph != PH_LANDED)
    lost = active & (log.t[:, None] > sf[SF.T_ARM]) & (log.field("mocap_age") > sf[SF.MOCAP_S])
    judged = active & ~lost
    p = log.data[:, :, LF["x_meas"] : LF["z_meas"] + 1]
    out_arena = judged & _outside(p, sf[SF.span("ARENA")])
    out_fence = judged & ~out_arena & _outside(p, sf[SF.span("FENCE")])
    bits = (
        lost.astype(np.int64) << RULE_MOCAP_LOST
        | out_arena.astype(np.int64) << RULE_ARENA
        | out_fence.astype(np.int64) << RULE_GEOFENCE
    )
    taken = np.zeros(len(log.t), dtype=bool)
    n = len(log.names)
    high = p[..., 2] > SEPARATION_MIN_Z_M
    for a in range(n):
        for b in range(a + 1, n):
            d2 = np.sum((p[:, a] - p[:, b]) ** 2, axis=1)
            hit = ~taken & judged[:, a] & judged[:, b] & high[:, a] & high[:, b] & (d2 < sf[SF.MINSEP] ** 2)
            bits[hit, a] |= 1 << RULE_SEPARATION
            bits[hit, b] |= 1 << RULE_SEPARATION
            taken |= hit
    return bits


def rule_names(bits: int) -> list[str]:
    """The names of the rules set in ``bits`` (:func:`safety_bits`)."""
    return [name for k, name in enumerate(RULE_NAMES) if bits & (1 << k)]


def positions(log: FlightLog) -> np.ndarray:
    """The positions the log's metrics use, (T, N, 3) [m; world]: the true ones of a
    simulation, the mocap ones of a flight (``meta["position"] == "meas"``)."""
    cols = ("x", "y", "z") if log.meta.get("position", "true") == "true" else ("x_meas", "y_meas", "z_meas")
    return log.data[:, :, LF[cols[0]] : LF[cols[2]] + 1]


def formation_error(log: FlightLog) -> np.ndarray:
    """Each follower's horizontal distance from the place the formation gives it, (T, N)
    [m], as ``metrics.json``'s formation error measures it (the reference from the leader's
    position and velocity, :meth:`formflight.ground.formation.FormationPlan.references`),
    over the formation phase ``[t_form, t_land]``; NaN outside it and for the leader."""
    from ..ground.formation import FormationPlan

    meta = log.meta
    out = np.full((len(log.t), len(log.names)), math.nan)
    rows = np.flatnonzero((log.t >= meta["t_form"]) & (log.t <= meta["t_land"]))
    if len(rows) == 0 or len(log.names) < 2:
        return out
    pos = positions(log)[rows]
    # C-contiguous, as metrics passes them: the ahead-of-time module's exports take no
    # strided array (one would send the call to numba's JIT, importing numba)
    pl = np.ascontiguousarray(pos[:, 0, :2])
    vl = np.ascontiguousarray(log.data[rows, 0, LF["vx"] : LF["vy"] + 1])
    tau = np.ascontiguousarray(log.t[rows] - meta["t_form"])
    refs = FormationPlan.from_meta(meta).references(pl, vl, tau)
    for k, ref in enumerate(refs, start=1):
        out[rows, k] = np.linalg.norm(pos[:, k, :2] - ref, axis=1)
    return out


def state_rows(log: FlightLog, sf: np.ndarray) -> np.ndarray:
    """The state messages' values, (T, N, len(STATE_FIELDS)) float64: t [s], the log row,
    the formation error [m] (:func:`formation_error`), the tracking error |p - p_ref| [m]
    (3D, own reference) and the safety bits (:func:`safety_bits`) as a number."""
    T, N = len(log.t), len(log.names)
    out = np.empty((T, N, len(STATE_FIELDS)))
    out[:, :, 0] = log.t[:, None]
    out[:, :, 1 : 1 + len(LOG_FIELDS)] = log.data
    out[:, :, -3] = formation_error(log)
    ref = log.data[:, :, LF["x_ref"] : LF["z_ref"] + 1]
    out[:, :, -2] = np.linalg.norm(positions(log) - ref, axis=2)
    out[:, :, -1] = safety_bits(log, sf)
    return out


def cdr_messages(values: np.ndarray) -> list[bytes]:
    """CDR messages of rows of float64 ``values`` (T, F): the header, then the row's bytes
    (little endian: every field 8 bytes, so none needs padding)."""
    v = np.ascontiguousarray(values, dtype="<f8")
    buf = np.empty((v.shape[0], len(CDR_HEADER) + 8 * v.shape[1]), dtype=np.uint8)
    buf[:, : len(CDR_HEADER)] = np.frombuffer(CDR_HEADER, dtype=np.uint8)
    buf[:, len(CDR_HEADER) :] = v.view(np.uint8).reshape(v.shape[0], 8 * v.shape[1])
    return [row.tobytes() for row in buf]


def quaternions(log: FlightLog) -> np.ndarray:
    """The true attitude as quaternions (T, N, 4) (w, x, y, z; body -> world) from the
    logged ZYX Euler angles (roll, pitch, yaw) [rad]
    (:func:`formflight.vehicle.dynamics.euler_to_quat`, vectorised)."""
    h = 0.5 * log.data[:, :, LF["roll"] : LF["yaw"] + 1]
    cr, sr = np.cos(h[..., 0]), np.sin(h[..., 0])
    cp, sp = np.cos(h[..., 1]), np.sin(h[..., 1])
    cy, sy = np.cos(h[..., 2]), np.sin(h[..., 2])
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


# ---- writing -----------------------------------------------------------------------------


#: ``foxglove.messages`` once :func:`_foxglove` imported it (foxglove-sdk is imported only
#: to write a file)
fm: Any = None


def _foxglove() -> Any:
    """The foxglove-sdk package, or a UserError naming what to install."""
    global fm
    try:
        import foxglove
        import foxglove.channels
        import foxglove.mcap
        import foxglove.messages
    except ImportError:
        raise UserError(
            "writing an MCAP file needs foxglove-sdk: pip install foxglove-sdk (or pass --no-mcap)"
        ) from None
    fm = foxglove.messages
    return foxglove


@functools.lru_cache(maxsize=64)
def _rgba(hex_color: str, a: float = 1.0) -> Any:
    """A ``foxglove.Color`` of ``#rrggbb`` and opacity ``a`` (one object per colour)."""

    h = hex_color.lstrip("#")
    return fm.Color(r=int(h[0:2], 16) / 255, g=int(h[2:4], 16) / 255, b=int(h[4:6], 16) / 255, a=a)


def _ns(t: float) -> int:
    """A log time [s] as MCAP nanoseconds (a negative time, none in our logs, as 0)."""
    return max(0, round(t * 1e9))


def _stamp(t: float) -> Any:

    ns = _ns(t)
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(p: np.ndarray | tuple[float, ...], q: np.ndarray | tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)) -> Any:
    """A ``foxglove.Pose`` at ``p`` [m] with attitude ``q`` (w, x, y, z)."""

    return fm.Pose(
        position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=fm.Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])),
    )


@functools.lru_cache(maxsize=16)
def _size(x: float, y: float, z: float) -> Any:
    """A ``foxglove.Vector3`` size [m] (one object per size)."""
    return fm.Vector3(x=x, y=y, z=z)


def _point(p: np.ndarray | tuple[float, ...]) -> Any:
    """A ``foxglove.Point3`` at ``p`` [m]."""
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _box_edges(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> list[Any]:
    """The 12 edges of an axis-aligned box as the 24 points of a line list."""

    corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    pts = []
    for i, a in enumerate(corners):
        for b in corners[i + 1 :]:
            if sum(u != v for u, v in zip(a, b, strict=True)) == 1:
                pts += [fm.Point3(x=a[0], y=a[1], z=a[2]), fm.Point3(x=b[0], y=b[1], z=b[2])]
    return pts


def _box_entity(t: float, name: str, lo: tuple, hi: tuple, color: str, fill: float) -> Any:
    """A box ``lo``..``hi`` [m; world] as a see-through cube with its edges."""

    centre = tuple(0.5 * (a + b) for a, b in zip(lo, hi, strict=True))
    size = fm.Vector3(x=hi[0] - lo[0], y=hi[1] - lo[1], z=hi[2] - lo[2])
    return fm.SceneEntity(
        timestamp=_stamp(t),
        frame_id=WORLD_FRAME,
        id=name,
        cubes=[fm.CubePrimitive(pose=_pose(centre), size=size, color=_rgba(color, fill))],
        lines=[
            fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineList,
                thickness=0.015,
                points=_box_edges(lo, hi),
                color=_rgba(color, 0.9),
            )
        ],
    )


def _arena_update(t: float, sf: np.ndarray, floor_z: float) -> Any:
    """The arena and the geofence (walls and ceiling of ``sf``; the floor at ``floor_z``)."""

    a = sf[SF.span("ARENA")]
    f = sf[SF.span("FENCE")]
    return fm.SceneUpdate(
        entities=[
            _box_entity(t, "arena", (a[0], a[2], floor_z), (a[1], a[3], a[4]), "#808080", 0.04),
            _box_entity(t, "geofence", (f[0], f[2], floor_z), (f[1], f[3], f[4]), "#ff9900", 0.0),
        ]
    )


@dataclass
class _Scene:
    """What the 3D scene draws from, per log tick (arrays of the log's length)."""

    names: list[str]
    t: np.ndarray  # (T,) [s]
    pos: np.ndarray  # (T, N, 3) position [m; world]: a simulation's true one, a flight's mocap one
    ref: np.ndarray  # (T, N, 3) reference in use [m; world]
    quat: np.ndarray  # (T, N, 4) attitude (w, x, y, z)
    bits: np.ndarray  # (T, N) safety rules holding


def _vehicle_entity(sc: _Scene, i: int, k: int) -> Any:
    """Vehicle ``k`` at log row ``i``: an arrow along its body x axis and a disc in its rotor
    plane (both at its attitude), its name and the rules that hold, its reference (a
    sphere); red while a rule holds."""
    rules = rule_names(int(sc.bits[i, k]))
    color = SAFETY_RED if rules else VEHICLE_COLORS[k % len(VEHICLE_COLORS)]
    p = sc.pos[i, k]
    body = _pose(p, sc.quat[i, k])
    label = sc.names[k] + (f" ({', '.join(rules)})" if rules else "")
    return fm.SceneEntity(
        timestamp=_stamp(float(sc.t[i])),
        frame_id=WORLD_FRAME,
        id=sc.names[k],
        arrows=[
            fm.ArrowPrimitive(
                pose=body,
                shaft_length=0.22,
                shaft_diameter=0.03,
                head_length=0.1,
                head_diameter=0.07,
                color=_rgba(color),
            )
        ],
        cylinders=[
            fm.CylinderPrimitive(
                pose=body,
                size=_size(0.34, 0.34, 0.03),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_rgba(color, 0.6),
            )
        ],
        spheres=[
            fm.SpherePrimitive(
                pose=_pose(sc.ref[i, k]), size=_size(0.07, 0.07, 0.07), color=_rgba(color, 0.5)
            )
        ],
        texts=[
            fm.TextPrimitive(
                pose=_pose((p[0], p[1], p[2] + 0.25)),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=_rgba(color),
                text=label,
            )
        ],
    )


def _trail_entity(t: float, name: str, k: int, points: list[Any]) -> Any:
    """Vehicle ``k``'s trail: ``points`` (``foxglove.Point3`` [m; world], oldest first)."""
    line = fm.LinePrimitive(
        thickness=0.012, points=points, color=_rgba(VEHICLE_COLORS[k % len(VEHICLE_COLORS)], 0.7)
    )
    return fm.SceneEntity(timestamp=_stamp(t), frame_id=WORLD_FRAME, id=f"{name}/trail", lines=[line])


def _links_entity(sc: _Scene, i: int) -> Any:
    """The formation's leader-follower links at log row ``i``, red while the separation
    rule holds for the pair."""
    pts, colors = [], []
    for k in range(1, len(sc.names)):
        sep = bool(sc.bits[i, 0] & sc.bits[i, k] & (1 << RULE_SEPARATION))
        c = _rgba(SAFETY_RED if sep else "#a0a0a0", 0.8)
        pts += [_point(sc.pos[i, 0]), _point(sc.pos[i, k])]
        colors += [c, c]
    lines = [
        fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.01, points=pts, colors=colors)
    ]
    return fm.SceneEntity(
        timestamp=_stamp(float(sc.t[i])),
        frame_id=WORLD_FRAME,
        id="formation_links",
        lines=lines if pts else [],
    )


def scene_rows(t: np.ndarray, hz: float) -> np.ndarray:
    """The log rows the 3D scene is drawn at: the first row at or after each multiple of
    1 / ``hz`` [s] from ``t[0]`` (and the last row), without repeats."""
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    marks = np.arange(t[0], t[-1], 1.0 / hz)
    rows = np.unique(np.minimum(np.searchsorted(t, marks - 1e-9), len(t) - 1))
    return rows if rows[-1] == len(t) - 1 else np.append(rows, len(t) - 1)


#: one message to log: (log time [ns], order among equal times, channel, message)
_Item = tuple[int, int, Any, Any]


def _transforms(sc: _Scene, i: int) -> Any:
    """``world`` -> each vehicle's body frame at log row ``i``."""
    t = _stamp(float(sc.t[i]))
    return fm.FrameTransforms(
        transforms=[
            fm.FrameTransform(
                timestamp=t,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=name,
                translation=fm.Vector3(
                    x=float(sc.pos[i, k, 0]), y=float(sc.pos[i, k, 1]), z=float(sc.pos[i, k, 2])
                ),
                rotation=fm.Quaternion(
                    w=float(sc.quat[i, k, 0]),
                    x=float(sc.quat[i, k, 1]),
                    y=float(sc.quat[i, k, 2]),
                    z=float(sc.quat[i, k, 3]),
                ),
            )
            for k, name in enumerate(sc.names)
        ]
    )


def _scene_items(fg: Any, ctx: Any, sc: _Scene, sf: np.ndarray, floor_z: float) -> Iterator[_Item]:
    """The arena (once a second), the vehicles, the links and the transforms
    (:data:`SCENE_HZ`), in time order."""
    arena = fg.channels.SceneUpdateChannel(TOPIC_ARENA, context=ctx)
    scene = fg.channels.SceneUpdateChannel(TOPIC_SCENE, context=ctx)
    tf = fg.channels.FrameTransformsChannel(TOPIC_TF, context=ctx)
    next_arena = -math.inf
    for i in scene_rows(sc.t, SCENE_HZ):
        t = float(sc.t[i])
        if t >= next_arena:
            yield _ns(t), 0, arena, _arena_update(t, sf, floor_z)
            next_arena = t + 1.0
        ents = [_vehicle_entity(sc, i, k) for k in range(len(sc.names))]
        yield _ns(t), 1, tf, _transforms(sc, i)
        yield _ns(t), 2, scene, fm.SceneUpdate(entities=[*ents, _links_entity(sc, i)])


def _trail_items(fg: Any, ctx: Any, sc: _Scene) -> Iterator[_Item]:
    """Each vehicle's trail, the last :data:`TRAIL_S` seconds, a point and an update every
    1 / :data:`TRAIL_HZ` seconds, in time order."""
    ch = fg.channels.SceneUpdateChannel(TOPIC_TRAILS, context=ctx)
    rows = scene_rows(sc.t, TRAIL_HZ)
    trail_t = sc.t[rows]
    points = [[_point(p) for p in sc.pos[rows, k]] for k in range(len(sc.names))]  # each built once
    for j, i in enumerate(rows):
        t = float(sc.t[i])
        lo = int(np.searchsorted(trail_t, t - TRAIL_S))
        ents = [_trail_entity(t, name, k, points[k][lo : j + 1]) for k, name in enumerate(sc.names)]
        yield _ns(t), 2, ch, fm.SceneUpdate(entities=ents)


def _state_items(fg: Any, ctx: Any, log: FlightLog, states: np.ndarray, k: int) -> Iterator[_Item]:
    """Vehicle ``k``'s state at every log tick, in time order."""
    schema = fg.Schema(name=STATE_SCHEMA, encoding="ros2msg", data=state_schema_text().encode())
    ch = fg.Channel(state_topic(log.names[k]), schema=schema, message_encoding="cdr", context=ctx)
    for t, msg in zip(log.t, cdr_messages(states[:, k, :]), strict=True):
        yield _ns(float(t)), 3, ch, msg


def _phase_items(fg: Any, ctx: Any, log: FlightLog, k: int) -> Iterator[_Item]:
    """Vehicle ``k``'s phase (JSON: name and code) at its first tick and at each change."""
    ch = fg.Channel(
        phase_topic(log.names[k]),
        schema={
            "type": "object",
            "title": "formflight.Phase",
            "properties": {"phase": {"type": "string"}, "code": {"type": "integer"}},
        },
        context=ctx,
    )
    ph = log.data[:, k, LF["phase"]]
    for i in np.flatnonzero(np.r_[True, ph[1:] != ph[:-1]]) if len(ph) else []:
        code = int(ph[i])
        label = PHASE_NAMES[code] if 0 <= code < len(PHASE_NAMES) else str(code)
        yield _ns(float(log.t[i])), 4, ch, {"phase": label, "code": code}


def _event_items(fg: Any, ctx: Any, events: list[tuple[float, str, str, Any]]) -> Iterator[_Item]:
    """The run's events as ``foxglove.Log`` messages (name: the vehicle), in time order."""

    ch = fg.channels.LogChannel(TOPIC_EVENTS, context=ctx)
    for t, vehicle, event, value in sorted(events, key=lambda e: float(e[0])):
        level = getattr(fm.LogLevel, EVENT_LEVELS.get(event, "Info"))
        text = f"{vehicle}: {event}" + (f" {value}" if value != "" else "")
        yield (
            _ns(float(t)),
            5,
            ch,
            fm.Log(timestamp=_stamp(float(t)), level=level, message=text, name=vehicle),
        )


def write_mcap(log: FlightLog, path: Path, *, safety: np.ndarray | None = None) -> Path:
    """Write ``log`` (its events and metadata included) as one MCAP file at ``path``
    (replaced if it exists), every topic's messages in one time order; return the path.

    Args:
        log: a simulation's or a flight's log (:func:`formflight.log.read_log`); times [s],
            positions [m; world frame, z up].
        path: the file to write (its folder must exist).
        safety: the run's safety thresholds, a (SF.SIZE,) row of
            :mod:`formflight.ground.safety` (``World.sf`` of a simulation, the station's
            row of a flight), for the vehicles drawn red while a rule holds; default
            :func:`default_safety_row` of the log's metadata.

    Raises:
        UserError: foxglove-sdk is not installed.
    """
    fg = _foxglove()
    sf = default_safety_row(log.meta) if safety is None else np.asarray(safety, dtype=float)
    states = state_rows(log, sf)
    scene = _Scene(
        names=list(log.names),
        t=log.t,
        pos=positions(log),
        ref=log.data[:, :, LF["x_ref"] : LF["z_ref"] + 1],
        quat=quaternions(log),
        bits=states[:, :, -1].astype(np.int64),
    )
    ctx = fg.Context()
    path = Path(path)
    path.unlink(missing_ok=True)
    floor_z = float(log.meta.get("arena", {}).get("z", [0.0])[0])
    options = fg.mcap.MCAPWriteOptions(compression=fg.mcap.MCAPCompression.Zstd)
    with fg.open_mcap(path, context=ctx, writer_options=options) as writer:
        writer.write_metadata(
            METADATA_NAME,
            {
                "format_version": FORMAT_VERSION,
                "names": json.dumps(list(log.names)),
                "fields": json.dumps(list(STATE_FIELDS)),
                "meta": json.dumps(log.meta),
                "events": json.dumps(list(log.events)),
                "safety_row": json.dumps([float(v) for v in sf]),
            },
        )
        streams = [_state_items(fg, ctx, log, states, k) for k in range(len(log.names))]
        streams += [_phase_items(fg, ctx, log, k) for k in range(len(log.names))]
        streams += [_event_items(fg, ctx, log.events), _scene_items(fg, ctx, scene, sf, floor_z)]
        streams.append(_trail_items(fg, ctx, scene))
        for ns, _, channel, msg in heapq.merge(*streams, key=lambda item: (item[0], item[1])):
            channel.log(msg, log_time=ns)
    return path


@dataclass
class McapWrite:
    """An MCAP file being written (:func:`start_write_mcap`): :meth:`wait` for it."""

    path: Path
    pid: int = -1  # the writing process, or -1 (written before start_write_mcap returned)
    error: str = ""  # what failed when it was written here
    done: bool = field(default=False)

    def wait(self) -> Path:
        """Wait until the file is written; return its path. Raises OSError if its writer
        failed (its traceback went to stderr), UserError if foxglove-sdk is missing."""
        if self.pid > 0 and not self.done:
            _, status = os.waitpid(self.pid, 0)
            self.done = True
            code = os.waitstatus_to_exitcode(status)
            if code == 3:
                self.error = "missing"
            elif code != 0:
                self.error = f"writing {self.path.name} failed (see the error above)"
        if self.error == "missing":
            _foxglove()  # raises the UserError, naming the package
        if self.error:
            raise OSError(self.error)
        return self.path


def start_write_mcap(log: FlightLog, path: Path, *, safety: np.ndarray | None = None) -> McapWrite:
    """Start :func:`write_mcap`; the caller goes on and calls :meth:`McapWrite.wait`.

    On Linux, while this process has no other thread and has not imported foxglove-sdk
    (whose native threads a fork would not copy), a forked child writes the file, beside
    the caller's metrics and figures (a paper run's file takes about 0.4 s of CPU);
    elsewhere it is written before this returns."""
    path = Path(path)
    if sys.platform == "linux" and threading.active_count() == 1 and "foxglove" not in sys.modules:
        pid = os.fork()
        if pid == 0:  # the child: write, exit without the parent's atexit handlers
            code = 1
            try:
                write_mcap(log, path, safety=safety)
                code = 0
            except UserError:
                code = 3
            except BaseException:
                traceback.print_exc()
            finally:
                os._exit(code)
        return McapWrite(path, pid)
    try:
        write_mcap(log, path, safety=safety)
    except UserError:
        return McapWrite(path, error="missing", done=True)
    return McapWrite(path, done=True)


# ---- reading -----------------------------------------------------------------------------


def is_mcap(path: Path) -> bool:
    """Whether ``path`` is a file that starts with MCAP's magic bytes."""
    path = Path(path)
    if not path.is_file():
        return False
    with path.open("rb") as fh:
        return fh.read(8) == b"\x89MCAP0\r\n"  # the magic an MCAP file starts (and ends) with


def read_mcap(path: Path) -> FlightLog:
    """The log an MCAP file of :func:`write_mcap` holds, as written: the state topics'
    float64 values (t and every log field, exact), the names, metadata and events of its
    ``formflight`` metadata record.

    Raises:
        UserError: the ``mcap`` package is missing.
        ValueError: not an MCAP file of formflight, or of another version of it.
    """
    try:  # (the mcap package: imports are absolute, this module is formflight.studies.mcap)
        from mcap.exceptions import McapError
        from mcap.reader import make_reader
    except ImportError:
        raise UserError("reading an MCAP file needs the mcap package: pip install mcap") from None
    try:
        with Path(path).open("rb") as fh:
            reader = make_reader(fh)
            info = _formflight_metadata(reader)
            if json.loads(info["fields"]) != list(STATE_FIELDS):
                raise ValueError("its state fields are not this formflight version's")
            names = json.loads(info["names"])
            rows: dict[str, list[bytes]] = {n: [] for n in names}
            by_topic = {state_topic(n): n for n in names}
            for _schema, channel, message in reader.iter_messages(topics=list(by_topic)):
                rows[by_topic[channel.topic]].append(message.data)
    except (McapError, OSError, EOFError, struct.error, KeyError, IndexError) as exc:  # a cut file, mostly
        raise ValueError(f"not a readable MCAP file ({type(exc).__name__}: {exc})") from None
    return _log_from(names, rows, info)


def _formflight_metadata(reader: Any) -> dict[str, str]:
    """The ``formflight`` metadata record of an MCAP reader, checked."""
    for record in reader.iter_metadata():
        if record.name == METADATA_NAME:
            meta = dict(record.metadata)
            if meta.get("format_version") != FORMAT_VERSION:
                raise ValueError(f"written by another formflight version ({meta.get('format_version')})")
            return meta
    raise ValueError("an MCAP file, but not one formflight wrote (no 'formflight' metadata)")


def _log_from(names: list[str], rows: dict[str, list[bytes]], info: dict[str, str]) -> FlightLog:
    """A :class:`FlightLog` from each vehicle's CDR state messages and the metadata."""
    size = len(CDR_HEADER) + 8 * len(STATE_FIELDS)
    counts = {len(r) for r in rows.values()}
    if len(counts) != 1:
        raise ValueError(f"its vehicles have different numbers of state messages ({sorted(counts)})")
    per_vehicle = []
    for name in names:
        blob = b"".join(rows[name])
        if any(len(m) != size or m[: len(CDR_HEADER)] != CDR_HEADER for m in rows[name]):
            raise ValueError(f"{state_topic(name)}: a message is not a {STATE_SCHEMA}")
        a = np.frombuffer(blob, dtype=np.uint8).reshape(-1, size)[:, len(CDR_HEADER) :]
        per_vehicle.append(np.ascontiguousarray(a).view("<f8").astype(np.float64))
    values = np.stack(per_vehicle, axis=1) if per_vehicle else np.zeros((0, 0, len(STATE_FIELDS)))
    t = np.ascontiguousarray(values[:, 0, 0]) if len(names) else np.zeros(0)
    data = np.ascontiguousarray(values[:, :, 1 : 1 + len(LOG_FIELDS)])
    events = [tuple(e) for e in json.loads(info["events"])]
    return FlightLog(names=list(names), t=t, data=data, events=events, meta=json.loads(info["meta"]))


# ---- the Foxglove layout -----------------------------------------------------------------


def _plot(title: str, series: list[tuple[str, str]]) -> dict:
    """A Plot panel's config: (message path, label) per series, against the log time."""
    return {
        "foxglovePanelTitle": title,
        "lichtblickPanelTitle": title,
        "paths": [
            {"value": path, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
            for path, label in series
        ],
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": False,
        "isSynced": True,
        "xAxisVal": "timestamp",
    }


def _three_d() -> dict:
    """The 3D panel's config: the scene topics, the world frame, a camera on the arena."""
    return {
        "foxglovePanelTitle": "formation (3D)",
        "lichtblickPanelTitle": "formation (3D)",
        "cameraState": {
            "distance": 9.0,
            "perspective": True,
            "phi": 55.0,
            "thetaOffset": 35.0,
            "target": [0.0, 0.0, 0.0],
            "targetOffset": [0.0, 0.0, 1.0],
            "targetOrientation": [0.0, 0.0, 0.0, 1.0],
            "fovy": 45.0,
            "near": 0.05,
            "far": 500.0,
        },
        "followMode": "follow-none",
        "followTf": WORLD_FRAME,
        "scene": {"enableStats": False},
        "transforms": {},
        "topics": {topic: {"visible": True} for topic in (TOPIC_ARENA, TOPIC_SCENE, TOPIC_TRAILS)},
        "layers": {
            "grid": {
                "visible": True,
                "frameLocked": True,
                "label": "Grid",
                "instanceId": "grid",
                "layerId": "foxglove.Grid",
                "frameId": WORLD_FRAME,
                "size": 6,
                "divisions": 12,
                "lineWidth": 1,
                "color": "#248eff40",
                "position": [0, 0, 0],
                "rotation": [0, 0, 0],
            }
        },
        "imageMode": {},
    }


def foxglove_layout(names: list[str]) -> dict:
    """A Foxglove / Lichtblick layout (the JSON of the app's "import layout") for the MCAP
    of a run of vehicles ``names`` (leader first): the 3D scene, the phases and safety
    rules over time, the events, and plots of the formation error [m], the positions with
    their references [m], the commanded and true attitude [rad] and the commanded thrust
    [N]. ``docs/foxglove-layout.json`` is this for the paper's two vehicles."""
    s = state_topic
    followers = names[1:]
    config = {
        "3D!formation": _three_d(),
        "StateTransitions!phases": {
            "foxglovePanelTitle": "phase and safety rules (1 geofence, 2 arena, 4 separation, 8 mocap lost)",
            "paths": [
                {"value": f"{phase_topic(n)}.phase", "label": f"{n} phase", "timestampMethod": "receiveTime"}
                for n in names
            ]
            + [
                {"value": f"{s(n)}.safety_rules", "label": f"{n} rules", "timestampMethod": "receiveTime"}
                for n in names
            ],
            "isSynced": True,
        },
        "RosOut!events": {"searchTerms": [], "minLogLevel": 1, "topicToRender": TOPIC_EVENTS},
        "Plot!formation": _plot(
            "formation error [m]",
            [(f"{s(n)}.formation_error_m", n) for n in followers]
            or [(f"{s(names[0])}.tracking_error_m", names[0])],
        ),
        "Plot!position": _plot(
            "x, y and references [m]",
            [
                (f"{s(n)}.{a}{suffix}", f"{n} {a}{suffix}")
                for n in names
                for a in ("x", "y")
                for suffix in ("", "_ref")
            ],
        ),
        "Plot!attitude": _plot(
            "attitude: commanded and true [rad]",
            [(f"{s(n)}.{a}", f"{n} {a}") for n in names for a in ("roll_cmd", "roll", "pitch_cmd", "pitch")],
        ),
        "Plot!thrust": _plot("commanded thrust [N]", [(f"{s(n)}.thrust_cmd", n) for n in names]),
    }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1},
        "layout": _mosaic(),
    }


def _mosaic() -> dict:
    """Where :func:`foxglove_layout`'s panels go: the 3D scene over the phases and the
    events on the left, the plots stacked on the right."""
    plots = {
        "direction": "column",
        "first": "Plot!formation",
        "second": {
            "direction": "column",
            "first": "Plot!position",
            "second": {
                "direction": "column",
                "first": "Plot!attitude",
                "second": "Plot!thrust",
                "splitPercentage": 55,
            },
            "splitPercentage": 38,
        },
        "splitPercentage": 28,
    }
    left = {
        "direction": "column",
        "first": "3D!formation",
        "second": {
            "direction": "row",
            "first": "StateTransitions!phases",
            "second": "RosOut!events",
            "splitPercentage": 55,
        },
        "splitPercentage": 70,
    }
    return {"direction": "row", "first": left, "second": plots, "splitPercentage": 60}


def layout_json(names: list[str]) -> str:
    """:func:`foxglove_layout` as the text of a file (two-space indents, a final newline)."""
    return json.dumps(foxglove_layout(names), indent=2) + "\n"


def layout_topics(layout: dict) -> set[str]:
    """Every message path a layout's panels read (``/topic`` or ``/topic.field``)."""
    paths: set[str] = set()
    for panel in layout["configById"].values():
        paths |= set(panel.get("topics", {}))
        paths |= {p["value"] for p in panel.get("paths", [])}
        if "topicToRender" in panel:
            paths.add(panel["topicToRender"])
    return paths
