"""Simulated Vicon: sample-and-hold at its rate, Gaussian noise, latency, occlusion bursts.

Default noise: 1 mm standard deviation per axis. The paper quotes "positioning accuracy
within 1 mm"; we read that as a 1-sigma figure, the conservative reading that the
control law's noise numbers (docs/control.md: sqrt(2) sigma / T = 0.28 m/s for differencing
at 200 Hz) also use. Typical Vicon jitter on a well-calibrated small volume is 0.1-0.5 mm,
so this over- rather than under-states the velocity noise that the eq-12 filter has to deal
with. Orientation noise 0.1 deg per axis. Latency 5 ms (Vicon Tracker reports 3-8 ms frame-to-network).

Occlusions: each body independently starts a burst with rate ``dropout_rate_per_s``; burst
lengths are exponential with mean ``dropout_mean_s``, rounded up to whole frames. An occluded
body is missing from the frame, as the Vicon backend of ``motioncapture`` omits it.

All randomness is drawn up front from one ``numpy.random.Generator`` so that the same seed
gives the same run bit for bit, whatever the compiled loop does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..._jit import stage_kernel
from ...layout import layout
from ...vehicle.dynamics import X, quat_mul

#: one frame's noise draw for one body: position noise [m; world], rotation-vector noise [rad; body]
MN = layout("MNLayout", "mocap noise", [("P", 3), ("ROT", 3)])

#: one mocap sample in the ring: (N, R, MR.SIZE) float64
# fmt: off
MR = layout(
    "MRLayout",
    "mocap sample",
    [("T", 1), ("VALID", 1), ("P", 3), ("Q", 4)],  # capture time [s], valid, position [m; world], quaternion
)
# fmt: on


@dataclass(frozen=True)
class MocapConfig:
    """Simulated mocap settings; the values have one source, the scenario's ``[mocap]``
    table (``formflight.scenario.Mocap().config(rate_hz)``).

    Attributes:
        rate_hz: frame rate [Hz] (Vicon in the paper: 200).
        noise_m: position noise std per axis [m].
        noise_deg: orientation noise std per axis [deg].
        latency_s: capture-to-delivery delay [s].
        dropout_rate_per_s: occlusion bursts per second per body.
        dropout_mean_s: mean burst length [s].
    """

    rate_hz: float
    noise_m: float
    noise_deg: float
    latency_s: float
    dropout_rate_per_s: float
    dropout_mean_s: float


def ring_size(cfg: MocapConfig, control_hz: float) -> int:
    """Ring-buffer length that holds every sample still in flight plus one control period."""
    return int(math.ceil(cfg.latency_s * cfg.rate_hz) + math.ceil(cfg.rate_hz / control_hz)) + 4


def generate_noise(
    cfg: MocapConfig, n_frames: int, n_bodies: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Draw all mocap noise for a run.

    Returns:
        noise (n_frames, n_bodies, MN.SIZE): position noise [m] then rotation-vector noise [rad];
        missing (n_frames, n_bodies) uint8: 1 where the body is occluded in that frame.
    """
    noise = rng.standard_normal((n_frames, n_bodies, MN.SIZE))
    scale = np.empty(MN.SIZE)  # per column, so one pass scales the whole array
    scale[MN.span("P")] = cfg.noise_m
    scale[MN.span("ROT")] = math.radians(cfg.noise_deg)
    noise *= scale
    missing = np.zeros((n_frames, n_bodies), dtype=np.uint8)
    if cfg.dropout_rate_per_s > 0.0 and n_frames > 0:
        p_start = min(1.0, cfg.dropout_rate_per_s / cfg.rate_hz)
        starts = rng.random((n_frames, n_bodies)) < p_start
        lengths = rng.exponential(cfg.dropout_mean_s * cfg.rate_hz, size=(n_frames, n_bodies))
        for k, b in zip(*np.nonzero(starts), strict=True):
            n = max(1, int(math.ceil(lengths[k, b])))
            missing[k : k + n, b] = 1
    return noise, missing


@stage_kernel
def capture_frame(
    x: np.ndarray, mring: np.ndarray, k: int, t: float, noise: np.ndarray, missing: np.ndarray
) -> None:
    """Capture frame ``k`` at time t [s] of every body into the ring buffer (N, R, MR.SIZE).

    Position = true + noise; orientation = true * exp(noise/2) (body-frame perturbation).
    Occluded bodies get a slot marked invalid.
    """
    n = x.shape[0]
    r = mring.shape[1]
    slot = k % r
    kk = min(k, noise.shape[0] - 1)
    for i in range(n):
        mring[i, slot, MR.T] = t
        if missing[kk, i] != 0:
            mring[i, slot, MR.VALID] = 0.0
            continue
        mring[i, slot, MR.VALID] = 1.0
        for a in range(3):
            mring[i, slot, MR.P + a] = x[i, X.P + a] + noise[kk, i, MN.P + a]
        r = MN.ROT
        hx, hy, hz = 0.5 * noise[kk, i, r], 0.5 * noise[kk, i, r + 1], 0.5 * noise[kk, i, r + 2]
        qw, qx, qy, qz = quat_mul(x[i, X.Q], x[i, X.Q + 1], x[i, X.Q + 2], x[i, X.Q + 3], 1.0, hx, hy, hz)
        nq = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        mring[i, slot, MR.Q] = qw * nq
        mring[i, slot, MR.Q + 1] = qx * nq
        mring[i, slot, MR.Q + 2] = qy * nq
        mring[i, slot, MR.Q + 3] = qz * nq
