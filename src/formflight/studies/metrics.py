"""Formation and chattering metrics (names as in docs/control.md), and a circle fit.

All metrics are computed from a :class:`~formflight.log.FlightLog` over the *settled window*
``[t_form + settle_s, t_land - ramp_s]``: after the formation has settled and before the
leader ramps down for landing. Formation errors use true states (the simulator's) or the
mocap positions (a flight log, where truth is the mocap), never the controller's estimates.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..ground.formation import FormationPlan, formation_errors
from ..ground.mission import PH_LANDED
from ..ground.safety import SIMULATED_RULE_NAMES
from ..log import LF, FlightLog
from .spectral import butter_highpass_sos, sosfiltfilt, welch

BAND_HZ = (1.0, 20.0)
PEAK_MIN_HZ = 0.5
TILT_HP_HZ = 2.0
SPECTRUM_HP_HZ = 0.25


def fit_circle(xy: np.ndarray) -> tuple[tuple[float, float], float]:
    """Least-squares (Kasa) circle fit of points (T, 2) [m] -> ((cx, cy), radius) [m]."""
    x, y = xy[:, 0], xy[:, 1]
    a = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = 0.5 * sol[0], 0.5 * sol[1]
    r = math.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
    return (float(cx), float(cy)), float(r)


def settled_window(log: FlightLog) -> np.ndarray:
    """Boolean mask (T,) of the settled formation window."""
    m = log.meta
    t0 = m["t_form"] + m["settle_s"]
    t1 = m["t_land"] - m.get("ramp_s", 0.0)
    return (log.t >= t0) & (log.t <= t1)


def _rows(mask: np.ndarray) -> slice | np.ndarray:
    """The rows a boolean mask (T,) selects, as a slice when they are one run (a log's
    times increase, so a time window is one), else the mask itself."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return slice(0, 0)
    if idx[-1] - idx[0] + 1 == len(idx):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return mask


def _sel(a: np.ndarray, rows: slice | np.ndarray) -> np.ndarray:
    """``a[rows]`` as a new C-contiguous array: the values and the memory layout that
    boolean indexing gives, which the metrics' numpy calls see (a view would be cheaper
    still, but numpy's loops may take another path for strided data), for the price of a
    slice copy instead of a boolean gather (about 0.5 ms per field of a paper run)."""
    return np.array(a[rows], order="C") if isinstance(rows, slice) else a[rows]


@lru_cache(maxsize=16)
def _highpass(fc_hz: float, fs_hz: float) -> np.ndarray:
    return butter_highpass_sos(4, fc_hz, fs_hz)


def _welch_pair(a: np.ndarray, fs: float, nper: int) -> tuple[np.ndarray, np.ndarray]:
    """PSD of x plus PSD of y of a (T, 2) command, after a zero-phase 0.25 Hz high-pass that
    removes the path's own (sub-hertz) acceleration so it cannot leak into the band."""
    a = sosfiltfilt(_highpass(SPECTRUM_HP_HZ, fs), a)
    f, p = welch(a.T, fs, nper)
    return f, p.sum(axis=0)


def chattering(log: FlightLog, vehicle: int, mask: np.ndarray) -> dict[str, float]:
    """Command activity of one vehicle over ``mask``.

    - ``accel_tv_per_s``: total variation of the commanded horizontal acceleration per second
      (sum of |a(k+1) - a(k)| over the window, divided by its length) [m/s^3];
    - ``accel_band_rms``: RMS of the command in the 1-20 Hz band (Welch PSD) [m/s^2];
    - ``spectral_peak_hz``: frequency of the largest PSD value above 0.5 Hz [Hz];
    - ``tilt_hf_rms_deg``: RMS tilt content above 2 Hz (4th-order Butterworth, zero phase) [deg];
    - ``rate_hf_rms_rad_s``: the same for body rates p, q [rad/s].
    """
    rows = _rows(mask)
    t = _sel(log.t, rows)
    if len(t) < 64:
        return {
            "accel_tv_per_s": math.nan,
            "accel_band_rms": math.nan,
            "spectral_peak_hz": math.nan,
            "tilt_hf_rms_deg": math.nan,
            "rate_hf_rms_rad_s": math.nan,
        }
    fs = 1.0 / float(np.median(np.diff(t)))
    a = _sel(log.data[:, vehicle, LF["ax_cmd"] : LF["ay_cmd"] + 1], rows)
    span = float(t[-1] - t[0])
    tv = float(np.sum(np.linalg.norm(np.diff(a, axis=0), axis=1)) / span)
    nper = int(min(len(t), max(64, 2 ** int(math.log2(max(8.0, 4.0 * fs))))))
    f, p = _welch_pair(a, fs, nper)
    band = (f >= BAND_HZ[0]) & (f <= min(BAND_HZ[1], fs / 2))
    band_rms = float(math.sqrt(np.trapezoid(p[band], f[band]))) if band.sum() > 1 else math.nan
    above = f >= PEAK_MIN_HZ
    peak = float(f[above][np.argmax(p[above])]) if above.any() else math.nan
    if fs > 2.5 * TILT_HP_HZ:
        cols = [LF["roll"], LF["pitch"], LF["p"], LF["q"]]
        # the window's rows of the four columns only (the other 40 fields are not copied)
        hf = sosfiltfilt(_highpass(TILT_HP_HZ, fs), log.data[rows, vehicle][:, cols])
        tilt = float(math.degrees(math.sqrt(np.mean(hf[:, 0] ** 2 + hf[:, 1] ** 2))))
        rate = float(math.sqrt(np.mean(hf[:, 2] ** 2 + hf[:, 3] ** 2)))
    else:
        tilt = rate = math.nan
    return {
        "accel_tv_per_s": tv,
        "accel_band_rms": band_rms,
        "spectral_peak_hz": peak,
        "tilt_hf_rms_deg": tilt,
        "rate_hf_rms_rad_s": rate,
    }


def command_spectrum(
    log: FlightLog, vehicle: int, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """PSD of the commanded horizontal acceleration (x + y, high-passed as in
    :func:`chattering`) -> (f [Hz], PSD [(m/s^2)^2/Hz])."""
    mask = settled_window(log) if mask is None else mask
    t = log.t[mask]
    fs = 1.0 / float(np.median(np.diff(t)))
    a = log.data[mask, vehicle, LF["ax_cmd"] : LF["ay_cmd"] + 1]
    return _welch_pair(a, fs, int(min(len(t), 512)))


def safety_counts(log: FlightLog) -> dict:
    """How often each safety rule began to hold in a simulation (its ``safety`` events,
    :mod:`formflight.ground.safety`): per rule, ``onsets`` (vehicle-onsets over the run),
    ``vehicles`` (which) and ``first_s`` (the first onset [s], NaN if none); ``onsets`` at
    the top sums the rules; ``acted`` says whether the run acted on them
    (``safety.in_simulation = "act"``) or only counted them."""
    out: dict = {"acted": log.meta.get("safety_in_simulation") == "act"}
    for rule in SIMULATED_RULE_NAMES:
        hits = [(t, who) for t, who, what, value in log.events if what == "safety" and value == rule]
        out[rule] = {
            "onsets": len(hits),
            "vehicles": sorted({who for _, who in hits}),
            "first_s": float(hits[0][0]) if hits else math.nan,
        }
    out["onsets"] = sum(out[rule]["onsets"] for rule in SIMULATED_RULE_NAMES)
    return out


def _arena_exits(log: FlightLog, pos: np.ndarray, ar: dict) -> dict[str, float]:
    """When each vehicle first left the arena ``ar`` (``{"x": [lo, hi], "y": [lo, hi], "z":
    [lo, hi]}`` [m]; no floor test) -> {name: t [s]}, for positions ``pos`` (T, N, 3) [m].
    A NaN position (a lost mocap sample) is not outside."""
    exits = {}
    for k, name in enumerate(log.names):
        x, y, z = pos[:, k, 0], pos[:, k, 1], pos[:, k, 2]
        if len(x) == 0:
            continue
        # the extremes first (fmin/fmax skip NaN): a vehicle that never left needs no more
        if not (
            np.fmin.reduce(x) < ar["x"][0]
            or np.fmax.reduce(x) > ar["x"][1]
            or np.fmin.reduce(y) < ar["y"][0]
            or np.fmax.reduce(y) > ar["y"][1]
            or np.fmax.reduce(z) > ar["z"][1]
        ):
            continue
        out = (x < ar["x"][0]) | (x > ar["x"][1]) | (y < ar["y"][0]) | (y > ar["y"][1]) | (z > ar["z"][1])
        exits[name] = float(log.t[np.argmax(out)])
    return exits


def compute_metrics(
    log: FlightLog, wall_s: float | None = None, sim_s: float | None = None, position: str = "true"
) -> dict:
    """The ``metrics.json`` dictionary for a log: ``formation`` (per follower and worst),
    ``circles``, ``chattering``, ``flight``; ``safety`` for a simulation (:func:`safety_counts`);
    ``timing`` when ``wall_s`` is given.

    Args:
        log: a simulation or flight log.
        wall_s, sim_s: compiled-loop wall time and simulated time, for ``timing``.
        position: ``"true"`` (simulator truth) or ``"meas"`` (mocap, for flight logs).
    """
    meta = log.meta
    mask = settled_window(log)
    rows = _rows(mask)
    cols = ("x", "y", "z") if position == "true" else ("x_meas", "y_meas", "z_meas")
    pos = np.ascontiguousarray(log.data[:, :, LF[cols[0]] : LF[cols[2]] + 1])  # (T, N, 3), read often
    names = log.names
    fplan = FormationPlan.from_meta(meta)
    d_lc = fplan.d_lc
    followers: dict[str, dict] = {}
    pl = _sel(pos[:, 0, :], rows)
    vl = _sel(log.data[:, 0, LF["vx"] : LF["vy"] + 1], rows)  # the leader's true velocity (heading geometry)
    t_win = _sel(log.t, rows)
    refs = fplan.references(pl[:, :2], vl, t_win - meta["t_form"])
    n = len(names)
    # each pair's closest approach over the whole log, once (|p_a - p_b| = |p_b - p_a| exactly)
    closest = {
        (a, b): float(np.min(np.linalg.norm(pos[:, a, :] - pos[:, b, :], axis=1)))
        for a in range(n)
        for b in range(a + 1, n)
    }
    for k, spec in enumerate(fplan.followers, start=1):
        pf = _sel(pos[:, k, :], rows)
        err = np.linalg.norm(pf[:, :2] - refs[k - 1], axis=1)
        if fplan.offset:  # the polar errors of eq 14 mean nothing for an offset
            e_d = e_a = np.full(len(err), math.nan)
        else:
            e_d, e_a = formation_errors(pl, pf, spec.alpha_rad, d_lc + spec.distance_m)
        sep = min(closest[min(j, k), max(j, k)] for j in range(n) if j != k)
        followers[spec.name] = {
            "rms_error_m": float(np.sqrt(np.mean(err**2))) if len(err) else math.nan,
            "max_error_m": float(np.max(err)) if len(err) else math.nan,
            "rms_distance_error_m": float(np.sqrt(np.mean(e_d**2))) if len(e_d) else math.nan,
            "rms_angle_error_deg": float(np.degrees(np.sqrt(np.mean(e_a**2)))) if len(e_a) else math.nan,
            "min_separation_m": sep,
        }
    min_sep = min(closest.values(), default=math.inf)
    if followers:
        worst = max(followers.values(), key=lambda d: d["rms_error_m"])
        formation = {
            key: worst[key] for key in ("rms_error_m", "rms_distance_error_m", "rms_angle_error_deg")
        }
        formation["max_error_m"] = max(d["max_error_m"] for d in followers.values())
        formation["rms_angle_error_deg"] = max(d["rms_angle_error_deg"] for d in followers.values())
        formation["rms_distance_error_m"] = max(d["rms_distance_error_m"] for d in followers.values())
    else:
        formation = {
            "rms_error_m": math.nan,
            "max_error_m": math.nan,
            "rms_distance_error_m": math.nan,
            "rms_angle_error_deg": math.nan,
        }
    formation["min_separation_m"] = min_sep if n > 1 else math.nan
    formation["followers"] = followers

    circles = {}
    for k, name in enumerate(names):
        xy = _sel(pos[:, k, :2], rows)
        (cx, cy), r, fit_rms = (math.nan, math.nan), math.nan, math.nan
        if len(xy) >= 3:
            (cx, cy), r = fit_circle(xy)
            # how far the path is from that circle (an offset follower's, or a waypoint
            # path's, is no circle: its fit means nothing, and the summary says so)
            fit_rms = float(np.sqrt(np.mean((np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - r) ** 2)))
        circles[name] = {"center_m": [cx, cy], "radius_m": r, "fit_rms_m": fit_rms}
    chat = {name: chattering(log, k, mask) for k, name in enumerate(names)}

    # leader tracking of its own plan, flight outcome
    ref_l = _sel(log.data[:, 0, LF["x_ref"] : LF["z_ref"] + 1], rows)
    lead_rms = float(np.sqrt(np.mean(np.sum((pl - ref_l) ** 2, axis=1)))) if len(pl) else math.nan
    final_phase = log.data[-1, :, LF["phase"]]
    final_armed = log.data[-1, :, LF["armed"]]
    exits = _arena_exits(log, pos, meta["arena"])
    flight = {
        "all_landed_disarmed": bool(np.all(final_phase == PH_LANDED) and np.all(final_armed < 0.5)),
        "vehicles": {
            name: {
                "landed": bool(final_phase[k] == PH_LANDED),
                "disarmed": bool(final_armed[k] < 0.5),
                "final_position_m": [float(v) for v in pos[-1, k]],
            }
            for k, name in enumerate(names)
        },
        "left_arena": exits,
        "leader_tracking_rms_m": lead_rms,
        "window_s": [float(t_win[0]), float(t_win[-1])] if len(t_win) else [math.nan, math.nan],
    }
    out = {
        "scenario": meta.get("scenario", ""),
        "seed": int(meta.get("seed", 0)),
        "duration_s": float(meta.get("duration_s", math.nan)),
        "formation": formation,
        "circles": circles,
        "chattering": chat,
        "flight": flight,
    }
    if "safety_in_simulation" in meta:
        out["safety"] = safety_counts(log)
    if wall_s is not None:
        out["timing"] = {
            "wall_s": float(wall_s),
            "sim_s": float(sim_s or 0.0),
            "real_time_factor": float(sim_s / wall_s) if wall_s and sim_s else math.nan,
        }
    return out


# ---- metrics as flat columns (compare and sweep tables) ----


def flatten_metrics(m: dict, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a metrics dict as dotted keys (``formation.rms_error_m``...);
    two-element lists become ``.x``/``.y``."""
    out: dict[str, float] = {}
    for k, v in m.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, key + "."))
        elif isinstance(v, (bool, int | float)):
            out[key] = float(v)
        elif isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float) for x in v):
            out[key + ".x"], out[key + ".y"] = float(v[0]), float(v[1])
    return out


def follower_worst(flat: dict[str, float], metric: str) -> float:
    """Largest value of a chattering metric over the followers of a flattened metrics dict."""
    vals = [
        v
        for k, v in flat.items()
        if k.startswith("chattering.") and k.endswith("." + metric) and not k.startswith("chattering.leader.")
    ]
    vals = [v for v in vals if math.isfinite(v)]
    return max(vals) if vals else math.nan


def column_value(flat: dict[str, float], spec: str) -> float:
    return follower_worst(flat, spec[1:]) if spec.startswith("@") else flat.get(spec, math.nan)
