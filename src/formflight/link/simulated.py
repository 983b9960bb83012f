"""Simulated radio link from the ground station to each vehicle: send rate, latency, loss.

The ground station computes commands at the control rate and the link sends the newest one
at its own rate (a 57600-baud XBee cannot carry 200 Hz; see INTERFACES.md). Each packet is
lost with probability ``loss`` (independently) or arrives ``latency_s`` later. The vehicle
uses the newest packet that has arrived. Default: 50 Hz, 10 ms, 1 % loss: 50 Hz attitude
setpoints (51 B) plus 30 Hz mocap forwarding fit a 57600-baud radio with margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._jit import inline_kernel, stage_kernel

LR_T, LR_Q, LR_THRUST, LR_ARMED = 0, 1, 5, 6  # arrival time, quaternion (4), thrust [N], armed
LR_SIZE = 7


@dataclass(frozen=True)
class LinkConfig:
    """Simulated radio settings: send rate [Hz], one-way latency [s], packet loss [0-1]."""

    rate_hz: float = 50.0
    latency_s: float = 0.010
    loss: float = 0.01


def ring_size(cfg: LinkConfig) -> int:
    """Packets that can be in flight at once, plus margin."""
    return int(math.ceil(cfg.latency_s * cfg.rate_hz)) + 4


def generate_loss(cfg: LinkConfig, n_packets: int, n_vehicles: int, rng: np.random.Generator) -> np.ndarray:
    """Loss mask (n_packets, n_vehicles) uint8: 1 where that packet is lost."""
    return (rng.random((n_packets, n_vehicles)) < cfg.loss).astype(np.uint8)


@stage_kernel
def send(
    cmd_src: np.ndarray,
    off: int,
    lring: np.ndarray,
    lcount: np.ndarray,
    k: int,
    t: float,
    latency: float,
    lost: np.ndarray,
) -> None:
    """Send packet ``k`` at time t [s]: every vehicle's command ``cmd_src[i, off:off+6]``
    (qw, qx, qy, qz, thrust, armed) enters its ring unless lost."""
    n = cmd_src.shape[0]
    r = lring.shape[1]
    kk = min(k, lost.shape[0] - 1)
    for i in range(n):
        if lost[kk, i] != 0:
            continue
        slot = lcount[i, 0] % r
        lring[i, slot, LR_T] = t + latency
        for a in range(6):
            lring[i, slot, LR_Q + a] = cmd_src[i, off + a]
        lcount[i, 0] += 1


@inline_kernel
def receive(lring: np.ndarray, lcount: np.ndarray, i: int, t: float) -> int:
    """Index into ``lring[i]`` of the newest packet arrived by t [s], or -1 if none is new.

    ``lcount[i] = (written, consumed)``; packets arrive in order (constant latency).
    """
    r = lring.shape[1]
    newest = -1
    while lcount[i, 1] < lcount[i, 0]:
        slot = lcount[i, 1] % r
        if lring[i, slot, LR_T] > t + 1e-12:
            break
        newest = slot
        lcount[i, 1] += 1
    return newest
