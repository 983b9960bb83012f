"""System identification from a flight log (``formflight identify``): what the vehicle really
does with the station's commands, as scenario values the simulator can fly.

Per vehicle, from the airborne part of the flight (phases join and formation, above
:data:`MIN_HEIGHT_M`):

- **attitude, per axis** (roll, pitch): the measured angle ``y`` [rad] as a transport delay
  ``d`` [s] plus a first-order lag ``tau`` [s] of the commanded angle ``u`` [rad]
  (``tau y' + y = u(t - d)``, plus a constant offset: a trim or a mocap body-frame tilt).
  This is the onboard attitude loop the paper's model idealises (eq 7-8 take the commanded
  attitude as flown); the simulator's is ``autopilot.att_rp`` = 1 / tau with
  ``autopilot.att_delay_s`` = d (docs/model.md).
- **vertical**: the measured vertical acceleration (the mocap height, differentiated by a
  Savitzky-Golay filter) against ``k T(t) cos(roll) cos(pitch) / m - g`` (eq 1-2 along z),
  with ``T`` the thrust command [N] through a first-order lag ``tau_z`` [s] and ``k`` the
  command's gain (the force per commanded newton): ``k`` gives the hover thrust
  ``m g / k`` [N] and, with the hover throttle the station scaled by (meta.json's
  ``hover_thrust``: throttle = hover x thrust / (m g), worlds/station/commands.py), the
  vehicle's true hover throttle and so ``vehicle.thrust_to_weight`` = 1 / hover throttle
  (a throttle linear in thrust assumed).

Fits are least squares: a grid over the delay with the time constant profiled out, then a
joint refinement. Uncertainties are standard deviations over a moving-block bootstrap
(blocks of :data:`BLOCK_S` seconds, the residuals being correlated in time): each replica
weights the residuals of the blocks it draws, and is refitted from the best fit.

Measured attitude that arrives slower than the log (a 25 Hz attitude stream in a 200 Hz log,
held between samples) is fitted only at the rows where it changes: a held sample would read
as half a sample period more delay. What the fit calls delay is everything between the
command in the log and the measurement in the log: the link, the autopilot, and the
pose's own latency to the station.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.optimize import minimize, minimize_scalar
from scipy.signal import lfilter, lfilter_zi, savgol_filter

from ..errors import UserError
from ..ground.mission import PH_FORMATION, PH_JOIN
from ..log import LF, FlightLog

#: the phases that count as airborne (the vehicle flies the station's commands)
AIRBORNE_PHASES = (PH_JOIN, PH_FORMATION)
#: the lowest height [m] of a sample that counts as airborne
MIN_HEIGHT_M = 0.15
#: the least airborne time [s] a fit needs
MIN_AIRBORNE_S = 3.0
#: the longest delay [s] searched (the scenario's autopilot.att_delay_s allows 0.5)
MAX_DELAY_S = 0.5
#: time constants [s] searched
TAU_RANGE_S = (0.005, 2.0)
#: the bootstrap's block length [s]
BLOCK_S = 1.0
#: the least standard deviation [rad] of a commanded angle that can be identified
MIN_EXCITATION_RAD = 2e-3
#: the window [s] of the attitude fit's drifting offset (a moving average of the residual)
OFFSET_S = 2.0
#: the vertical acceleration's Savitzky-Golay window [s]
SAVGOL_S = 0.25

Progress = Callable[[float, float], None]


@dataclass(frozen=True)
class AxisFit:
    """One attitude axis: ``tau y' + y = u(t - delay) `` (+ offset), fitted.

    Attributes:
        axis: ``roll`` or ``pitch``.
        delay_s, delay_sd: transport delay and its bootstrap standard deviation [s].
        tau_s, tau_sd: first-order time constant and its standard deviation [s].
        offset_rad: the mean offset of the measurement [rad] (the fit lets it drift over
            :data:`OFFSET_S`).
        rms_rad: RMS of the residuals [rad]; ``fit``: 1 - var(residual) / var(measurement).
        samples: measurements fitted.
    """

    axis: str
    delay_s: float
    delay_sd: float
    tau_s: float
    tau_sd: float
    offset_rad: float
    rms_rad: float
    fit: float
    samples: int


@dataclass(frozen=True)
class VerticalFit:
    """The vertical response: ``a_z = k T_lag cos(roll) cos(pitch) / m - g``.

    Attributes:
        gain, gain_sd: ``k``, the force per commanded newton, and its standard deviation.
        hover_thrust_n, hover_thrust_sd: the thrust command that hovers, ``m g / k`` [N].
        tau_s, tau_sd: the thrust lag [s] and its standard deviation; ``tau_resolved``: the
            lag is told from none (more than two standard deviations and 2 ms).
        hover_throttle: the vehicle's true hover throttle (None without the station's
            scaling in meta.json, e.g. a simulation's log); ``thrust_to_weight``: 1 / it.
        rms_m_s2: residual RMS [m/s^2]; ``fit``: 1 - var(residual) / var(measurement).
    """

    gain: float
    gain_sd: float
    hover_thrust_n: float
    hover_thrust_sd: float
    tau_s: float
    tau_sd: float
    tau_resolved: bool
    hover_throttle: float | None
    thrust_to_weight: float | None
    rms_m_s2: float
    fit: float


@dataclass
class VehicleIdentity:
    """One vehicle's fits, and the series they were fitted to (for the plot).

    ``series``: name -> array: ``t`` [s] of the airborne window; ``roll_cmd``, ``roll``,
    ``roll_fit`` (and pitch) [rad]; ``az``, ``az_fit`` [m/s^2] on ``t_z`` [s].
    """

    name: str
    roll: AxisFit
    pitch: AxisFit
    vertical: VerticalFit
    airborne_s: float
    series: dict[str, np.ndarray] = field(default_factory=dict, repr=False)


@dataclass(frozen=True)
class SimulatorEquivalent:
    """The simulator's onboard loop that responds as the vehicles were measured to: the
    scenario's ``autopilot.att_rp`` [1/s] and ``autopilot.att_delay_s`` [s] (see
    :func:`simulator_equivalent`), the measured mean ``delay_s`` and ``tau_s`` [s] it
    matches, and ``note``: what it could not match ("" when all)."""

    att_rp: float
    att_delay_s: float
    delay_s: float
    tau_s: float
    note: str = ""


@dataclass
class Identity:
    """Every vehicle of a log, identified; ``source``: the log, ``scenario``: its name;
    ``equivalent``: the simulator's matching attitude loop."""

    source: str
    scenario: str
    vehicles: list[VehicleIdentity]
    equivalent: SimulatorEquivalent

    def overlay(self) -> dict[str, Any]:
        """The scenario overlay (``--overlay``): the ``autopilot`` table of
        :attr:`equivalent` (one for all vehicles, as the scenario has one), and each
        vehicle's ``vehicles.NAME.thrust_to_weight`` where the log supports one."""
        eq = self.equivalent
        out: dict[str, Any] = {
            "autopilot": {"att_rp": round(eq.att_rp, 3), "att_delay_s": round(eq.att_delay_s, 4)}
        }
        vehicles = {
            v.name: {"thrust_to_weight": round(v.vertical.thrust_to_weight, 3)}
            for v in self.vehicles
            if v.vertical.thrust_to_weight is not None and 1.05 < v.vertical.thrust_to_weight <= 10.0
        }
        if vehicles:
            out["vehicles"] = vehicles
        return out


# ---------------------------------------------------------------------------------------
# the attitude fit
# ---------------------------------------------------------------------------------------


class _AttitudeModel:
    """``tau y' + y = u(t - d)`` on a uniform grid of step ``h`` [s] (the log period),
    evaluated at the measurement times. The command is held from its log tick to the next
    (the station sends what it logs), which is its linear interpolation half a step later."""

    def __init__(self, t_cmd: np.ndarray, u: np.ndarray, t_meas: np.ndarray, y: np.ndarray, t_fit: float):
        self.h = float(np.median(np.diff(t_cmd)))
        self.tg = np.arange(t_cmd[0], t_cmd[-1] + 0.5 * self.h, self.h)
        self.ug = np.interp(self.tg, t_cmd, u)
        keep = t_meas >= t_fit  # residuals only after the burn-in of the filter
        self.t, self.y = t_meas[keep], y[keep]
        dtm = float(np.median(np.diff(self.t))) if self.t.size > 1 else self.h
        self.window = max(3, int(round(OFFSET_S / dtm)) | 1)

    def response(self, d: float, tau: float) -> np.ndarray:
        """The model's angle at the grid times [rad] (no offset), ``d``, ``tau`` [s]."""
        ud = np.interp(self.tg - d - 0.5 * self.h, self.tg, self.ug)  # held: half a step late
        a = math.exp(-self.h / tau)
        b, den = [0.5 * (1.0 - a)] * 2, [1.0, -a]  # the input's trapezoid over each step
        out, _ = lfilter(b, den, ud, zi=lfilter_zi(b, den) * ud[0])
        return np.asarray(out)

    def residual(self, d: float, tau: float, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals at the measurement times [rad], and the offset: the residual's moving
        average over :data:`OFFSET_S` (a trim that drifts: the measurement's slow part
        that the command does not explain)."""
        e = self.y - np.interp(self.t, self.tg, self.response(d, tau))
        off = uniform_filter1d(e, self.window, mode="nearest")
        return e - off, off

    def cost(self, d: float, tau: float, w: np.ndarray) -> float:
        e, _ = self.residual(d, tau, w)
        return float(np.sum(w * e * e))


def _profile_tau(model: _AttitudeModel, d: float, w: np.ndarray) -> tuple[float, float]:
    """The best time constant [s] at delay ``d`` [s] and its cost."""
    lo, hi = (math.log(v) for v in TAU_RANGE_S)
    r = minimize_scalar(
        lambda s: model.cost(d, math.exp(s), w), bounds=(lo, hi), method="bounded", options={"xatol": 1e-3}
    )
    return math.exp(float(r.x)), float(r.fun)


def _best_fit(model: _AttitudeModel, w: np.ndarray, start: tuple[float, float] | None) -> tuple[float, float]:
    """(delay, tau) [s] minimising the weighted cost: from ``start`` a local refinement,
    else a coarse delay grid (10 ms) with tau profiled out, a finer one about the best,
    then the refinement."""
    if start is None:
        best = (math.inf, 0.0, 0.0)
        for step, grid in ((0.01, np.arange(0.0, MAX_DELAY_S + 1e-9, 0.01)), (0.002, None)):
            if grid is None:
                grid = np.clip(np.arange(best[1] - 0.01, best[1] + 0.01 + 1e-9, step), 0.0, MAX_DELAY_S)
            for d in grid:
                tau, c = _profile_tau(model, float(d), w)
                if c < best[0]:
                    best = (c, float(d), tau)
        start = (best[1], best[2])

    lo, hi = (math.log(v) for v in TAU_RANGE_S)

    def cost(p: np.ndarray) -> float:
        return model.cost(min(MAX_DELAY_S, max(0.0, float(p[0]))), math.exp(min(hi, max(lo, float(p[1])))), w)

    r = minimize(
        cost,
        np.array([start[0], math.log(start[1])]),
        method="Nelder-Mead",
        options={"xatol": 2e-4, "fatol": 1e-12, "initial_simplex": None},
    )
    return min(MAX_DELAY_S, max(0.0, float(r.x[0]))), math.exp(min(hi, max(lo, float(r.x[1]))))


def _block_weights(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Moving-block bootstrap weights: how often each sample's block of :data:`BLOCK_S`
    is drawn, with as many draws as there are blocks."""
    blocks = np.floor((t - t[0]) / BLOCK_S).astype(int)
    nb = int(blocks[-1]) + 1
    counts = np.bincount(rng.integers(0, nb, nb), minlength=nb).astype(float)
    return counts[blocks]


def fit_attitude(
    t_cmd: np.ndarray,
    u: np.ndarray,
    t_meas: np.ndarray,
    y: np.ndarray,
    *,
    axis: str = "roll",
    bootstrap: int = 100,
    seed: int = 0,
    burn_in_s: float = 1.0,
) -> tuple[AxisFit, np.ndarray]:
    """Fit ``tau y' + y = u(t - d)`` (+ an offset) to one attitude axis.

    Args:
        t_cmd, u: command times (T,) [s], increasing and about uniform, and angles (T,) [rad].
        t_meas, y: measurement times (M,) [s] within the commands' span, and angles (M,) [rad].
        axis: a name for the fit.
        bootstrap: moving-block bootstrap replicas for the standard deviations (0: none).
        seed: the bootstrap's seed (``numpy.random.Generator``).
        burn_in_s: the filter's start-up [s], not fitted.

    Returns:
        the fit, and the fitted angle at ``t_meas`` (M,) [rad].

    Raises:
        UserError: too few measurements, or commands too still to identify a response.
    """
    t_cmd, u, t_meas, y = (np.asarray(a, dtype=float) for a in (t_cmd, u, t_meas, y))
    t_fit = t_cmd[0] + burn_in_s
    model = _AttitudeModel(t_cmd, u, t_meas, y, t_fit)
    if model.t.size < 20:
        raise UserError(
            f"{axis}: {model.t.size} attitude samples after the first {burn_in_s:g} s; need 20 or more"
        )
    if float(np.std(u)) < MIN_EXCITATION_RAD:
        raise UserError(
            f"{axis}: the commanded angle hardly moves (std {np.std(u):.2g} rad < "
            f"{MIN_EXCITATION_RAD:g} rad): no response to identify"
        )
    ones = np.ones_like(model.t)
    d, tau = _best_fit(model, ones, None)
    e, off = model.residual(d, tau, ones)
    rng = np.random.default_rng(seed)
    reps = [_best_fit(model, _block_weights(model.t, rng), (d, tau)) for _ in range(bootstrap)]
    sd = np.std(np.array(reps), axis=0, ddof=1) if len(reps) > 1 else np.zeros(2)
    fitted = np.interp(t_meas, model.tg, model.response(d, tau)) + np.interp(t_meas, model.t, off)
    fit = AxisFit(
        axis=axis,
        delay_s=d,
        delay_sd=float(sd[0]),
        tau_s=tau,
        tau_sd=float(sd[1]),
        offset_rad=float(np.mean(off)),
        rms_rad=float(np.sqrt(np.mean(e * e))),
        fit=float(1.0 - np.var(e) / max(np.var(model.y), 1e-30)),
        samples=int(model.t.size),
    )
    return fit, fitted


# ---------------------------------------------------------------------------------------
# the vertical fit
# ---------------------------------------------------------------------------------------


def _lagged(x: np.ndarray, h: float, tau: float) -> np.ndarray:
    """``x`` (uniform, step ``h`` [s]) through a first-order lag ``tau`` [s] (0: none)."""
    if tau <= 0.0:
        return x
    a = math.exp(-h / tau)
    b, den = [0.5 * (1.0 - a)] * 2, [1.0, -a]
    out, _ = lfilter(b, den, x, zi=lfilter_zi(b, den) * x[0])
    return np.asarray(out)


def fit_vertical(
    t: np.ndarray,
    z: np.ndarray,
    thrust: np.ndarray,
    tilt_cos: np.ndarray,
    mass_kg: float,
    gravity_m_s2: float,
    *,
    hover_throttle: float | None = None,
    bootstrap: int = 100,
    seed: int = 0,
) -> tuple[VerticalFit, np.ndarray, np.ndarray]:
    """Fit ``a_z = k T_lag(t) cos(roll) cos(pitch) / m - g`` (eq 1-2 along z) to the height.

    Args:
        t: uniform times (T,) [s]; z: measured height (T,) [m]; thrust: command (T,) [N];
        tilt_cos: cos(roll) cos(pitch) (T,); mass_kg [kg], gravity_m_s2 [m/s^2].
        hover_throttle: the throttle the station scaled the thrust by (meta.json), or None.
        bootstrap, seed: as :func:`fit_attitude`.

    Returns:
        the fit; the measured vertical acceleration (T,) [m/s^2] (Savitzky-Golay, window
        :data:`SAVGOL_S`); and the fitted one, smoothed alike.
    """
    h = float(np.median(np.diff(t)))
    win = max(7, int(round(SAVGOL_S / h)) | 1)
    az = savgol_filter(z, win, 3, deriv=2, delta=h)
    mg = mass_kg * gravity_m_s2
    edge = slice(win, len(t) - win)  # the filter's ends are extrapolated: left out

    def solve(tau: float, w: np.ndarray) -> tuple[float, float, np.ndarray]:
        x = savgol_filter(_lagged(thrust, h, tau) * tilt_cos / mass_kg, win, 3)[edge]
        yv = az[edge] + gravity_m_s2
        k = float(np.sum(w * x * yv) / np.sum(w * x * x))
        e = yv - k * x
        return k, float(np.sum(w * e * e)), e

    taus = np.arange(0.0, 0.3 + 1e-9, 0.005)

    def best(w: np.ndarray) -> tuple[float, float]:
        costs = [solve(float(s), w)[1] for s in taus]
        tau = float(taus[int(np.argmin(costs))])
        return solve(tau, w)[0], tau

    ones = np.ones(len(t))[edge]
    k, tau = best(ones)
    rng = np.random.default_rng(seed)
    reps = np.array([best(_block_weights(t[edge], rng)) for _ in range(bootstrap)]).reshape(-1, 2)
    sd = np.std(reps, axis=0, ddof=1) if len(reps) > 1 else np.zeros(2)
    _, _, e = solve(tau, ones)
    throttle = hover_throttle / k if hover_throttle else None
    quality = float(1.0 - np.var(e) / max(np.var(az[edge]), 1e-30))
    fitted = k * savgol_filter(_lagged(thrust, h, tau) * tilt_cos / mass_kg, win, 3) - gravity_m_s2
    vfit = VerticalFit(
        gain=k,
        gain_sd=float(sd[0]),
        hover_thrust_n=mg / k,
        hover_thrust_sd=float(mg * sd[0] / k**2),
        tau_s=tau,
        tau_sd=float(sd[1]),
        tau_resolved=bool(tau > max(2.0 * sd[1], 0.002) and quality > 0.3),
        hover_throttle=throttle,
        thrust_to_weight=1.0 / throttle if throttle else None,
        rms_m_s2=float(np.sqrt(np.mean(e * e))),
        fit=quality,
    )
    return vfit, az, fitted


# ---------------------------------------------------------------------------------------
# the simulator's equivalent
# ---------------------------------------------------------------------------------------


def _angle_loop(att_rp: float, rate_rp: float, rate_i: float, motor_tau_s: float) -> Any:
    """The simulator's onboard loop about one tilt axis, linearised (vehicle/autopilot.py:
    rate setpoint ``att_rp (u - theta)``, PI rate loop ``rate_rp``, ``rate_i``, angular
    acceleration through the motors' lag ``motor_tau_s``): a state space (theta, omega,
    rate integral, angular acceleration) from the setpoint ``u`` [rad] to ``theta`` [rad]."""
    from scipy.signal import StateSpace

    k, kr, ki, tm = att_rp, rate_rp, rate_i, max(motor_tau_s, 1e-4)
    a = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [-ki * k, -ki, 0.0, 0.0],
            [-kr * k / tm, -kr / tm, 1 / tm, -1 / tm],
        ]
    )
    b = np.array([[0.0], [0.0], [ki * k], [kr * k / tm]])
    return StateSpace(a, b, np.array([[1.0, 0.0, 0.0, 0.0]]), np.zeros((1, 1)))


def _apparent(att_rp: float, rate_rp: float, rate_i: float, motor_tau_s: float) -> tuple[float, float]:
    """(delay, tau) [s] that :func:`fit_attitude` finds in the simulator's own angle loop
    of gain ``att_rp`` with no delay: its response to a random staircase of 12 s."""
    from scipy.signal import lsim

    h = 0.005
    t = np.arange(0.0, 12.0, h)
    u = np.repeat(np.random.default_rng(0).normal(0.0, 0.05, 24), len(t) // 24)
    _, y, _ = lsim(_angle_loop(att_rp, rate_rp, rate_i, motor_tau_s), u, t)
    model = _AttitudeModel(t, u, t, np.asarray(y), t[0] + 1.0)
    return _best_fit(model, np.ones_like(model.t), (0.03, 1.0 / att_rp))


def simulator_equivalent(delay_s: float, tau_s: float, sc: Any) -> SimulatorEquivalent:
    """The ``autopilot.att_rp`` and ``autopilot.att_delay_s`` with which the simulator's
    vehicle responds as measured (a delay ``delay_s`` and a time constant ``tau_s`` [s]).

    The simulator's angle loop is not a pure first-order lag of 1 / att_rp: its rate loop
    and motors (scenario ``sc``'s ``autopilot.rate_rp``, ``rate_i``, ``vehicle.motor_tau_s``)
    add a delay and change the time constant, and its radio adds ``link.latency_s`` and
    half a packet period (``link.rate_hz``) of delay. So ``att_rp`` is the gain whose
    apparent time constant (:func:`_apparent`, bisection) is ``tau_s``, and
    ``att_delay_s`` is ``delay_s`` less the apparent delay and the radio's.
    """
    ap, lk = sc.autopilot, sc.link
    inner = (ap.rate_rp, ap.rate_i, sc.vehicle.motor_tau_s)
    radio = lk.latency_s + 0.5 / lk.rate_hz
    lo, hi = math.log(0.5), math.log(100.0)
    note = ""
    if _apparent(math.exp(hi), *inner)[1] > tau_s:
        lo = hi
        note = f"the simulator's loop is slower than tau {tau_s * 1e3:.0f} ms even at att_rp = 100"
    elif _apparent(math.exp(lo), *inner)[1] < tau_s:
        hi = lo
        note = f"tau {tau_s * 1e3:.0f} ms is slower than the simulator's loop at att_rp = 0.5"
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _apparent(math.exp(mid), *inner)[1] > tau_s else (lo, mid)
    k = math.exp(0.5 * (lo + hi))
    d_own = _apparent(k, *inner)[0] + radio
    delay = delay_s - d_own
    if delay < 0.0:
        note += ("; " if note else "") + (
            f"the simulator's own loop and radio already delay by {d_own * 1e3:.0f} ms, more than "
            f"the {delay_s * 1e3:.0f} ms measured"
        )
    return SimulatorEquivalent(k, min(max(delay, 0.0), MAX_DELAY_S), delay_s, tau_s, note)


# ---------------------------------------------------------------------------------------
# a flight log
# ---------------------------------------------------------------------------------------


def read_flight(path: Path) -> FlightLog:
    """A ``fly`` flight-log folder (or a simulation's log folder / ``log.npz``).

    Raises:
        UserError: no such folder, or not a formflight log, in one line.
    """
    from ..log import read_log

    where = f"FLIGHT_LOG = {str(path)!r}"
    if not path.exists():
        raise UserError(f"{where}: no such folder")
    if path.is_dir() and not ((path / "flight.csv").is_file() or (path / "log.npz").is_file()):
        raise UserError(
            f"{where}: not a flight log (no flight.csv and meta.json, nor a simulation's log.npz)"
        )
    if path.is_dir() and (path / "flight.csv").is_file() and not (path / "meta.json").is_file():
        raise UserError(f"{where}: flight.csv without its meta.json: not a whole flight log")
    try:
        log = read_log(path)
    except (OSError, ValueError, KeyError, EOFError, json.JSONDecodeError) as exc:
        raise UserError(f"{where}: not a formflight flight log ({exc})") from None
    if log.t.size < 2:
        raise UserError(f"{where}: holds {log.t.size} complete ticks: nothing to identify")
    return log


def _scenario(log: FlightLog, scenario: str | None) -> Any:
    """``scenario`` (a path or shipped name), or the one the log's meta.json names."""
    from ..scenario import ScenarioError, load_scenario

    name = scenario or str(log.meta.get("scenario", "paper"))
    try:
        return load_scenario(name)
    except ScenarioError as exc:
        raise UserError(
            f"the log's scenario {name!r} cannot be loaded ({exc}); give it with --scenario PATH"
        ) from None


def airborne_mask(log: FlightLog, k: int) -> np.ndarray:
    """Vehicle ``k``'s airborne log ticks (T,): phases :data:`AIRBORNE_PHASES`, armed,
    higher than :data:`MIN_HEIGHT_M`."""
    ph = log.data[:, k, LF["phase"]]
    z = log.data[:, k, LF["z_meas"]]
    armed = log.data[:, k, LF["armed"]] > 0.5
    return np.isin(ph, AIRBORNE_PHASES) & (z > MIN_HEIGHT_M) & armed


def fresh_samples(values: np.ndarray) -> np.ndarray:
    """Rows (T,) where a measurement held between samples (``values`` (T, C)) is new: the
    first row and every row where any column changed."""
    new = np.ones(len(values), dtype=bool)
    new[1:] = np.any(np.diff(values, axis=0) != 0.0, axis=1)
    return new


def identify_vehicle(
    log: FlightLog, k: int, mass_kg: float, gravity_m_s2: float, *, bootstrap: int = 100, seed: int = 0
) -> VehicleIdentity:
    """Vehicle ``k`` of ``log``, identified over its longest airborne stretch (roll, pitch:
    :func:`fit_attitude`; vertical: :func:`fit_vertical`).

    Raises:
        UserError: less than :data:`MIN_AIRBORNE_S` airborne, or a fit's own refusal.
    """
    name = log.names[k]
    air = airborne_mask(log, k)
    sel = _longest_run(air)
    t = log.t[sel]
    span = float(t[-1] - t[0]) if t.size else 0.0
    if span < MIN_AIRBORNE_S:
        raise UserError(
            f"{name}: {span:.1f} s airborne (phases join/formation above {MIN_HEIGHT_M:g} m); "
            f"identify needs {MIN_AIRBORNE_S:g} s or more"
        )
    d = log.data[sel, k, :]
    att = d[:, [LF["roll"], LF["pitch"]]]
    new = fresh_samples(att)
    fits, series = [], {"t": t}
    for j, axis in enumerate(("roll", "pitch")):
        u = d[:, LF[f"{axis}_cmd"]]
        fit, fitted = fit_attitude(
            t, u, t[new], att[new, j], axis=f"{name} {axis}", bootstrap=bootstrap, seed=seed + j
        )
        fits.append(fit)
        series.update({f"{axis}_cmd": u, axis: att[:, j], f"{axis}_fit": np.interp(t, t[new], fitted)})
    hover = log.meta.get("hover_thrust", {}).get(name)
    tg = np.arange(t[0], t[-1], float(np.median(np.diff(t))))
    col = {c: np.interp(tg, t, d[:, LF[c]]) for c in ("z_meas", "thrust_cmd", "roll", "pitch")}
    vert, az, az_fit = fit_vertical(
        tg,
        col["z_meas"],
        col["thrust_cmd"],
        np.cos(col["roll"]) * np.cos(col["pitch"]),
        mass_kg,
        gravity_m_s2,
        hover_throttle=float(hover) if hover else None,
        bootstrap=bootstrap,
        seed=seed + 2,
    )
    series.update({"t_z": tg, "az": az, "az_fit": az_fit})
    return VehicleIdentity(name, fits[0], fits[1], vert, span, series)


def _longest_run(mask: np.ndarray) -> np.ndarray:
    """The indices of the longest run of True in ``mask`` (T,)."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    if edges.size == 0:
        return np.zeros(0, dtype=int)
    starts, ends = edges[::2], edges[1::2]
    j = int(np.argmax(ends - starts))
    return np.arange(starts[j], ends[j])


def identify_log(
    path: Path,
    *,
    scenario: str | None = None,
    bootstrap: int = 100,
    seed: int = 0,
    pose_latency_s: float = 0.0,
    progress: Progress | None = None,
) -> Identity:
    """Identify every vehicle of a flight log (see the module's docstring).

    Args:
        path: a ``fly`` flight-log folder (or a simulation's log).
        scenario: the scenario of the vehicles' masses and of the simulator's loop the fits
            are matched to (default: the one meta.json names).
        bootstrap: bootstrap replicas per fit; seed: their seed.
        pose_latency_s: the measured attitude's own latency [s] (mocap to station), taken
            off the delay before it is matched to the simulator's.
        progress: optional callable(vehicles done, vehicles).

    Raises:
        UserError: not a flight log, too little airborne data, commands too still.
    """
    path = Path(path)
    log = read_flight(path)
    sc = _scenario(log, scenario)
    out = []
    n = len(log.names)
    for k, name in enumerate(log.names):
        p = sc.vehicle.params(sc.vehicles.get(name))
        out.append(
            identify_vehicle(log, k, p.mass_kg, p.gravity_m_s2, bootstrap=bootstrap, seed=seed + 10 * k)
        )
        if progress is not None:
            progress(k + 1, n + 1)
    fits = [a for v in out for a in (v.roll, v.pitch)]
    delay = float(np.mean([a.delay_s for a in fits])) - pose_latency_s
    eq = simulator_equivalent(delay, float(np.mean([a.tau_s for a in fits])), sc)
    if progress is not None:
        progress(n + 1, n + 1)
    return Identity(str(path), sc.name, out, eq)


# ---------------------------------------------------------------------------------------
# output: the table, the overlay, the plots
# ---------------------------------------------------------------------------------------


def _pm(v: float, sd: float, scale: float = 1000.0, digits: int = 0) -> str:
    return f"{v * scale:.{digits}f} ± {sd * scale:.{digits}f}"


def identity_table(ident: Identity) -> Any:
    """A rich table of the fits: per vehicle and axis delay and tau [ms] with their
    standard deviations, the fit, and the vertical response."""
    from rich.table import Table

    tab = Table(title=f"identified: {ident.source}")
    for col in ("vehicle", "axis", "delay [ms]", "tau [ms]", "att_rp [1/s]", "fit", "rms"):
        tab.add_column(col, justify="left" if col in ("vehicle", "axis") else "right")
    for v in ident.vehicles:
        for a in (v.roll, v.pitch):
            tab.add_row(
                v.name,
                a.axis.split()[-1],
                _pm(a.delay_s, a.delay_sd),
                _pm(a.tau_s, a.tau_sd),
                f"{1.0 / a.tau_s:.2f}",
                f"{a.fit:.3f}",
                f"{math.degrees(a.rms_rad):.2f}°",
            )
        z = v.vertical
        lag = _pm(z.tau_s, z.tau_sd) if z.tau_resolved else f"({z.tau_s * 1e3:.0f}, unresolved)"
        hover = f"hover {z.hover_thrust_n:.3f} ± {z.hover_thrust_sd:.3f} N"
        if z.hover_throttle is not None:
            hover += f", throttle {z.hover_throttle:.3f}, T/W {z.thrust_to_weight:.2f}"
        tab.add_row(v.name, "vertical", hover, lag, "", f"{z.fit:.3f}", f"{z.rms_m_s2:.2f} m/s²")
    eq = ident.equivalent
    tab.caption = (
        f"simulator equivalent (overlay): autopilot.att_rp = {eq.att_rp:.2f} 1/s, "
        f"autopilot.att_delay_s = {eq.att_delay_s:.3f} s" + (f" ({eq.note})" if eq.note else "")
    )
    return tab


def overlay_toml(ident: Identity) -> str:
    """The overlay (:meth:`Identity.overlay`) as TOML text, with the fits as comments."""
    ov = ident.overlay()
    lines = [f"# formflight identify {ident.source} (scenario {ident.scenario})"]
    for v in ident.vehicles:
        for a in (v.roll, v.pitch):
            lines.append(
                f"# {a.axis}: delay {_pm(a.delay_s, a.delay_sd)} ms, tau {_pm(a.tau_s, a.tau_sd)} ms"
            )
    eq = ident.equivalent
    lines.append(
        f"# mean: delay {eq.delay_s * 1e3:.0f} ms, tau {eq.tau_s * 1e3:.0f} ms; the simulator's loop that "
        "responds so (its rate loop, motors and radio included):"
    )
    if eq.note:
        lines.append(f"# note: {eq.note}")
    lines.append("\n[autopilot]")
    lines += [f"{k} = {val!r}" for k, val in ov["autopilot"].items()]
    for name, vals in ov.get("vehicles", {}).items():
        lines.append(f"\n[vehicles.{name}]")
        lines += [f"{k} = {val!r}" for k, val in vals.items()]
    return "\n".join(lines) + "\n"


def _summary(ident: Identity) -> dict[str, Any]:
    """The fits as JSON-ready data (``identify.json``)."""
    from dataclasses import asdict

    return {
        "source": ident.source,
        "scenario": ident.scenario,
        "overlay": ident.overlay(),
        "equivalent": asdict(ident.equivalent),
        "vehicles": [
            {
                "name": v.name,
                "airborne_s": v.airborne_s,
                "roll": asdict(v.roll),
                "pitch": asdict(v.pitch),
                "vertical": asdict(v.vertical),
            }
            for v in ident.vehicles
        ],
    }


def plot_identity(v: VehicleIdentity, path: Path) -> Path:
    """Fit against measurement of one vehicle: roll, pitch (command, measured, fit) [deg]
    and the vertical acceleration [m/s^2], over its airborne window. PNG."""
    from .plots import _figure, _save

    fig, axes = _figure((9.0, 7.5), rows=3)
    s = v.series
    for ax, a in zip(axes[:2], (v.roll, v.pitch), strict=True):
        axis = a.axis.split()[-1]
        ax.plot(s["t"], np.degrees(s[f"{axis}_cmd"]), lw=0.8, color="0.6", label="commanded")
        ax.plot(s["t"], np.degrees(s[axis]), lw=0.9, label="measured")
        ax.plot(s["t"], np.degrees(s[f"{axis}_fit"]), lw=0.9, ls="--", label="fit")
        ax.set_ylabel(f"{axis} [deg]")
        ax.set_title(
            f"{v.name} {axis}: delay {_pm(a.delay_s, a.delay_sd)} ms, tau {_pm(a.tau_s, a.tau_sd)} ms, "
            f"fit {a.fit:.3f}",
            fontsize=9,
        )
        ax.legend(loc="upper right", fontsize=8)
    z = v.vertical
    axes[2].plot(s["t_z"], s["az"], lw=0.8, label="measured (height, Savitzky-Golay)")
    axes[2].plot(s["t_z"], s["az_fit"], lw=0.9, ls="--", label="fit")
    axes[2].set_ylabel("vertical acceleration [m/s²]")
    axes[2].set_xlabel("t [s]")
    axes[2].set_title(f"hover thrust {z.hover_thrust_n:.3f} N, thrust lag {z.tau_s * 1e3:.0f} ms", fontsize=9)
    axes[2].legend(loc="upper right", fontsize=8)
    _save(fig, path)
    return path


def write_identity(ident: Identity, out: Path) -> list[Path]:
    """Write ``overlay.toml`` (first), ``identify.json`` and ``identify_<vehicle>.png`` into
    ``out``; return the paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "overlay.toml", out / "identify.json"]
    paths[0].write_text(overlay_toml(ident))
    paths[1].write_text(json.dumps(_summary(ident), indent=2))
    paths += [plot_identity(v, out / f"identify_{v.name}.png") for v in ident.vehicles]
    return paths


# ---------------------------------------------------------------------------------------
# small traces (tests/data/firmware/): a few seconds of command and measurement
# ---------------------------------------------------------------------------------------

#: a trace's columns: time [s], commanded and measured roll and pitch [rad]
TRACE_COLUMNS = ("t", "roll_cmd", "pitch_cmd", "roll", "pitch")


def write_trace(log: FlightLog, vehicle: str, t0: float, t1: float, path: Path) -> Path:
    """Vehicle ``vehicle``'s commanded and measured roll and pitch over [t0, t1] [s] of
    ``log``, at the log's rate, as CSV (:data:`TRACE_COLUMNS`)."""
    k = log.names.index(vehicle)
    sel = (log.t >= t0) & (log.t <= t1)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRACE_COLUMNS)
        for t, row in zip(log.t[sel], log.data[sel, k, :], strict=True):
            w.writerow([f"{t:.4f}"] + [f"{row[LF[c]]:.6g}" for c in TRACE_COLUMNS[1:]])
    return path


def fit_trace(path: Path, *, bootstrap: int = 100, seed: int = 0) -> tuple[AxisFit, AxisFit]:
    """Roll and pitch fits (:func:`fit_attitude`) of a trace written by :func:`write_trace`
    (lines that begin with ``#`` are comments)."""
    lines = [ln for ln in Path(path).read_text().splitlines() if ln and not ln.startswith("#")]
    if not lines or tuple(lines[0].split(",")) != TRACE_COLUMNS:
        raise UserError(f"{path}: not an attitude trace (columns {', '.join(TRACE_COLUMNS)})")
    a = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]]).reshape(-1, len(TRACE_COLUMNS))
    col = {c: a[:, j] for j, c in enumerate(TRACE_COLUMNS)}
    new = fresh_samples(a[:, 3:5])
    out = []
    for j, axis in enumerate(("roll", "pitch")):
        fit, _ = fit_attitude(
            col["t"],
            col[f"{axis}_cmd"],
            col["t"][new],
            col[axis][new],
            axis=axis,
            bootstrap=bootstrap,
            seed=seed + j,
        )
        out.append(fit)
    return out[0], out[1]
