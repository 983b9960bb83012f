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

from .._jit import stage_kernel
from ..dynamics import X_PX, X_QW, quat_mul

MR_T, MR_VALID, MR_P, MR_Q = 0, 1, 2, 5
MR_SIZE = 9


@dataclass(frozen=True)
class MocapConfig:
    """Simulated mocap settings.

    Attributes:
        rate_hz: frame rate [Hz] (Vicon in the paper: 200).
        noise_m: position noise std per axis [m].
        noise_deg: orientation noise std per axis [deg].
        latency_s: capture-to-delivery delay [s].
        dropout_rate_per_s: occlusion bursts per second per body.
        dropout_mean_s: mean burst length [s].
    """

    rate_hz: float = 200.0
    noise_m: float = 0.001
    noise_deg: float = 0.1
    latency_s: float = 0.005
    dropout_rate_per_s: float = 0.05
    dropout_mean_s: float = 0.02


def ring_size(cfg: MocapConfig, control_hz: float) -> int:
    """Ring-buffer length that holds every sample still in flight plus one control period."""
    return int(math.ceil(cfg.latency_s * cfg.rate_hz) + math.ceil(cfg.rate_hz / control_hz)) + 4


def generate_noise(
    cfg: MocapConfig, n_frames: int, n_bodies: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Draw all mocap noise for a run.

    Returns:
        noise (n_frames, n_bodies, 6): position noise [m] then rotation-vector noise [rad];
        missing (n_frames, n_bodies) uint8: 1 where the body is occluded in that frame.
    """
    noise = rng.standard_normal((n_frames, n_bodies, 6))
    noise[:, :, :3] *= cfg.noise_m
    noise[:, :, 3:] *= math.radians(cfg.noise_deg)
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
    """Capture frame ``k`` at time t [s] of every body into the ring buffer (N, R, MR_SIZE).

    Position = true + noise; orientation = true * exp(noise/2) (body-frame perturbation).
    Occluded bodies get a slot marked invalid.
    """
    n = x.shape[0]
    r = mring.shape[1]
    slot = k % r
    kk = min(k, noise.shape[0] - 1)
    for i in range(n):
        mring[i, slot, MR_T] = t
        if missing[kk, i] != 0:
            mring[i, slot, MR_VALID] = 0.0
            continue
        mring[i, slot, MR_VALID] = 1.0
        for a in range(3):
            mring[i, slot, MR_P + a] = x[i, X_PX + a] + noise[kk, i, a]
        hx, hy, hz = 0.5 * noise[kk, i, 3], 0.5 * noise[kk, i, 4], 0.5 * noise[kk, i, 5]
        qw, qx, qy, qz = quat_mul(x[i, X_QW], x[i, X_QW + 1], x[i, X_QW + 2], x[i, X_QW + 3], 1.0, hx, hy, hz)
        nq = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        mring[i, slot, MR_Q] = qw * nq
        mring[i, slot, MR_Q + 1] = qx * nq
        mring[i, slot, MR_Q + 2] = qy * nq
        mring[i, slot, MR_Q + 3] = qz * nq
