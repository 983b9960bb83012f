"""Velocity from discrete mocap positions: differencing and the eq-12 weighted filter; and,
beyond the paper, a Kalman filter of a leader's motion for followers that do not know its plan.

The paper's eq 12, ``v_r(k) = l1 v(k-2) + l2 v(k-1) + l3 v(k)``, is read two ways (see
docs/control.md):

- ``FILTER_FIR`` ("paper"): a weighted moving average of the last three differenced
  velocities. Best case (0.3, 0.4, 0.3) cuts white position noise about 3x.
- ``FILTER_RECURSIVE`` (default): ``v(k) = l1 v(k-2) + l2 v(k-1) + l3 v_raw(k)`` over the
  filter's own past outputs; (0.1, 0.7, 0.2) cuts noise about 6-7x for ~22 ms delay.
- ``FILTER_NONE``: plain differencing ``(p(k) - p(k-1)) / (t(k) - t(k-1))``.

Departure from the print: eq 13 writes ``|l1| + |l2| + |l3| = 1``, which gives unity DC gain
only if every weight is non-negative. We require ``l_i >= 0`` and ``sum = 1``; the
recursive form also needs ``l1 + l2 < 1`` (so that ``l3 > 0``) to be stable and follow at DC.

An estimator *channel* is a slice of a per-vehicle float64 state row (``CH.SIZE`` values at
an offset): last position, its time, a valid flag, and the two-sample raw and output
histories, per axis. Channels are updated by :func:`channel_push` on each new sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .._jit import inline_kernel, kernel
from ..layout import layout

FILTER_NONE = 0
FILTER_FIR = 1
FILTER_RECURSIVE = 2
FILTER_NAMES = {"none": FILTER_NONE, "fir": FILTER_FIR, "recursive": FILTER_RECURSIVE}

DEFAULT_WEIGHTS = {"fir": (0.3, 0.4, 0.3), "recursive": (0.1, 0.7, 0.2), "none": (0.0, 0.0, 1.0)}

#: one velocity-estimator channel (a field of the controller-state row)
# fmt: off
CH = layout(
    "CHLayout",
    "velocity-estimator channel",
    [
        ("P", 3),  # last position [m]
        ("T", 1),  # its time [s]
        ("OK", 1),  # 1 once a position has been seen
        ("RAW1", 3), ("RAW2", 3),  # raw velocity at k-1 and k-2 [m/s]
        ("OUT1", 3),  # filtered velocity at k-1 == the current estimate after a push [m/s]
        ("OUT2", 3),  # filtered velocity at k-2 [m/s]
    ],
)
# fmt: on


#: a constant-acceleration Kalman filter of a vehicle's motion (beyond the paper: the
#: followers' estimate of a leader whose plan they do not know), three axes
# fmt: off
KF = layout(
    "KFLayout",
    "Kalman filter (constant acceleration)",
    [
        ("X", 9),  # per axis a: p, v, a at 3a, 3a+1, 3a+2 [m, m/s, m/s^2]
        ("P", 18),  # per axis a: covariance P00 P01 P02 P11 P12 P22 at 6a .. 6a+5
        ("T", 1),  # time of the last update [s]
        ("OK", 1),  # 1 once a position has been seen
    ],
)
# fmt: on
#: the filter's prior on a new track: velocity and acceleration variances [(m/s)^2, (m/s^2)^2]
KF_V0_VAR = 1.0
KF_A0_VAR = 4.0


def validate_weights(weights: Sequence[float], mode: str = "fir") -> tuple[float, float, float]:
    """Check eq-12 weights and return them as a tuple.

    Raises:
        ValueError: naming the problem, when there are not three weights, any is negative or
            not finite, they do not sum to 1 (tolerance 1e-9), or (recursive) l3 == 0.
    """
    w = tuple(float(v) for v in weights)
    if len(w) != 3:
        raise ValueError(f"needs exactly 3 weights (l1, l2, l3), got {len(w)}")
    if not all(math.isfinite(v) for v in w):
        raise ValueError(f"weights must be finite numbers, got {list(w)}")
    if any(v < 0.0 for v in w):
        raise ValueError(
            f"weights must be >= 0 (eq 13 with |l| only gives unit DC gain for l >= 0), got {list(w)}"
        )
    if abs(sum(w) - 1.0) > 1e-9:
        raise ValueError(f"weights must sum to 1 (unit DC gain), got sum {sum(w):.6g} for {list(w)}")
    if mode == "recursive" and w[2] <= 0.0:
        raise ValueError("recursive filter needs l3 > 0 (l1 + l2 < 1), else it never sees new data")
    return w


@kernel
def filter_step(
    mode: int, l1: float, l2: float, l3: float, raw: float, raw1: float, raw2: float, out1: float, out2: float
) -> float:
    """One eq-12 step on one axis: returns the new filtered value.

    ``raw`` is v_raw(k); ``raw1, raw2`` are v_raw(k-1), v_raw(k-2); ``out1, out2`` are the
    filter's previous outputs (used by the recursive form).
    """
    if mode == FILTER_FIR:
        return l1 * raw2 + l2 * raw1 + l3 * raw
    if mode == FILTER_RECURSIVE:
        return l1 * out2 + l2 * out1 + l3 * raw
    return raw


@inline_kernel
def channel_push(
    st: np.ndarray,
    i: int,
    off: int,
    t: float,
    px: float,
    py: float,
    pz: float,
    mode: int,
    l1: float,
    l2: float,
    l3: float,
) -> None:
    """Feed one position sample [m] taken at time t [s] into the channel at ``off``.

    Differencing uses the true spacing of the samples (so dropouts and rates that do not
    divide each other are handled), then eq 12 filters per axis. The estimate is left at
    ``CH.OUT1..CH.OUT1+2`` [m/s]. The first sample only initialises the channel.
    """
    if st[i, off + CH.OK] < 0.5:
        st[i, off + CH.P] = px
        st[i, off + CH.P + 1] = py
        st[i, off + CH.P + 2] = pz
        st[i, off + CH.T] = t
        st[i, off + CH.OK] = 1.0
        return
    dt = t - st[i, off + CH.T]
    if dt <= 0.0:
        return
    inv = 1.0 / dt
    p0 = (float(px), float(py), float(pz))
    for a in range(3):
        raw = (p0[a] - st[i, off + CH.P + a]) * inv
        r1 = st[i, off + CH.RAW1 + a]
        r2 = st[i, off + CH.RAW2 + a]
        o1 = st[i, off + CH.OUT1 + a]
        o2 = st[i, off + CH.OUT2 + a]
        y = filter_step(mode, l1, l2, l3, raw, r1, r2, o1, o2)
        st[i, off + CH.RAW2 + a] = r1
        st[i, off + CH.RAW1 + a] = raw
        st[i, off + CH.OUT2 + a] = o1
        st[i, off + CH.OUT1 + a] = y
        st[i, off + CH.P + a] = p0[a]
    st[i, off + CH.T] = t


@inline_kernel
def ca_propagate(p: float, v: float, a: float, d: float) -> tuple[float, float]:
    """Position [m] and velocity [m/s] after ``d`` [s] at constant acceleration ``a``."""
    return p + v * d + a * (0.5 * d * d), v + a * d


@inline_kernel
def _axis(a: int, x: float, y: float, z: float) -> float:
    """x, y or z for axis a = 0, 1, 2, without indexing a tuple by a run-time index (which
    numba bounds-checks: a function that can raise makes its callers keep the reference
    counts of their arrays, docs/performance.md)."""
    return x if a == 0 else (y if a == 1 else z)


@kernel
def kf_push(
    st: np.ndarray, i: int, off: int, t: float, px: float, py: float, pz: float, q: float, r: float
) -> None:
    """Feed one position sample [m] taken at t [s] to the Kalman filter at ``off`` of row i.

    Model per axis (white jerk of spectral density ``q`` [m^2/s^5]; position measured with
    variance ``r`` [m^2], the mocap's noise)::

        x = (p, v, a),  x(k+1) = F x(k) + w,  F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
        Q = q [[dt^5/20, dt^4/8, dt^3/6], [., dt^3/3, dt^2/2], [., ., dt]],  z = p + n

    ``dt`` is the true spacing of the samples (dropouts and rates that do not divide each
    other are handled). The first sample starts the track at rest with variances r,
    :data:`KF_V0_VAR`, :data:`KF_A0_VAR`.
    """
    if st[i, off + KF.OK] < 0.5:
        for a in range(3):
            x, c = off + KF.X + 3 * a, off + KF.P + 6 * a
            st[i, x] = _axis(a, px, py, pz)
            st[i, x + 1] = 0.0
            st[i, x + 2] = 0.0
            st[i, c] = r
            st[i, c + 1] = 0.0
            st[i, c + 2] = 0.0
            st[i, c + 3] = KF_V0_VAR
            st[i, c + 4] = 0.0
            st[i, c + 5] = KF_A0_VAR
        st[i, off + KF.T] = t
        st[i, off + KF.OK] = 1.0
        return
    dt = t - st[i, off + KF.T]
    if dt <= 0.0:
        return
    h = 0.5 * dt * dt
    for a in range(3):
        x, c = off + KF.X + 3 * a, off + KF.P + 6 * a
        p, v, acc = st[i, x], st[i, x + 1], st[i, x + 2]
        p00, p01, p02 = st[i, c], st[i, c + 1], st[i, c + 2]
        p11, p12, p22 = st[i, c + 3], st[i, c + 4], st[i, c + 5]
        # predict: x = F x, P = F P F' + Q
        p, v = ca_propagate(p, v, acc, dt)
        a00 = p00 + dt * p01 + h * p02
        a01 = p01 + dt * p11 + h * p12
        a02 = p02 + dt * p12 + h * p22
        a11 = p11 + dt * p12
        a12 = p12 + dt * p22
        dt3 = dt * dt * dt
        n00 = a00 + dt * a01 + h * a02 + q * dt3 * dt * dt / 20.0
        n01 = a01 + dt * a02 + q * dt3 * dt / 8.0
        n02 = a02 + q * dt3 / 6.0
        n11 = a11 + dt * a12 + q * dt3 / 3.0
        n12 = a12 + q * h
        n22 = p22 + q * dt
        # update with the measured position
        s = n00 + r
        k0, k1, k2 = n00 / s, n01 / s, n02 / s
        y = _axis(a, px, py, pz) - p
        st[i, x] = p + k0 * y
        st[i, x + 1] = v + k1 * y
        st[i, x + 2] = acc + k2 * y
        st[i, c] = n00 - k0 * n00
        st[i, c + 1] = n01 - k0 * n01
        st[i, c + 2] = n02 - k0 * n02
        st[i, c + 3] = n11 - k1 * n01
        st[i, c + 4] = n12 - k1 * n02
        st[i, c + 5] = n22 - k2 * n02
    st[i, off + KF.T] = t


@kernel
def kf_state(
    st: np.ndarray, i: int, off: int, t: float
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """The filter's estimate propagated to time t [s] (constant acceleration from its last
    update): (px, py, pz, vx, vy, vz, ax, ay, az) [m, m/s, m/s^2]; zeros before any sample."""
    if st[i, off + KF.OK] < 0.5:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    d = max(t - st[i, off + KF.T], 0.0)
    x = off + KF.X
    ax, ay, az = st[i, x + 2], st[i, x + 5], st[i, x + 8]
    px, vx = ca_propagate(st[i, x], st[i, x + 1], ax, d)
    py, vy = ca_propagate(st[i, x + 3], st[i, x + 4], ay, d)
    pz, vz = ca_propagate(st[i, x + 6], st[i, x + 7], az, d)
    return px, py, pz, vx, vy, vz, ax, ay, az


def filter_impulse_response(mode: str, weights: Sequence[float], n: int = 400) -> np.ndarray:
    """Impulse response of position -> estimated velocity, in units of 1/T (shape (n,)).

    Composes differencing (1 - z^-1) with the eq-12 filter. Used to predict noise gain and
    delay; see :func:`noise_reduction` and :func:`group_delay_samples`.
    """
    l1, l2, l3 = validate_weights(weights, mode)
    x = np.zeros(n)
    x[0] = 1.0
    raw = np.diff(np.concatenate(([0.0], x)))
    y = np.zeros(n)
    for k in range(n):
        r1 = raw[k - 1] if k >= 1 else 0.0
        r2 = raw[k - 2] if k >= 2 else 0.0
        o1 = y[k - 1] if k >= 1 else 0.0
        o2 = y[k - 2] if k >= 2 else 0.0
        y[k] = filter_step(FILTER_NAMES[mode], l1, l2, l3, raw[k], r1, r2, o1, o2)
    return y


def noise_reduction(mode: str, weights: Sequence[float]) -> float:
    """Factor by which the filter cuts the std of differenced white position noise.

    Plain differencing gives std sqrt(2) sigma / T; the filtered estimate gives
    sqrt(sum h_k^2) sigma / T. Returns the ratio (>1 means quieter).
    """
    h = filter_impulse_response(mode, weights)
    return float(math.sqrt(2.0) / math.sqrt(np.sum(h * h)))


def group_delay_samples(mode: str, weights: Sequence[float]) -> float:
    """DC group delay of the eq-12 filter alone, in samples (differencing adds 0.5)."""
    l1, l2, l3 = validate_weights(weights, mode)
    if mode == "fir":
        return l2 * 1.0 + l1 * 2.0
    if mode == "recursive":
        # H(z) = l3 / (1 - l2 z^-1 - l1 z^-2); delay = (l2 + 2 l1) / (1 - l2 - l1)
        return (l2 + 2.0 * l1) / (1.0 - l2 - l1)
    return 0.0
