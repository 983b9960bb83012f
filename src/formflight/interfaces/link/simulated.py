"""Simulated radio link from the ground station to each vehicle: send rate, latency, loss.

The ground station computes commands at the control rate and the link sends the newest one
at its own rate (a 57600-baud XBee cannot carry 200 Hz; docs/lab-guide.md, "Radios"). Each packet is
lost with probability ``loss`` (independently) or arrives ``latency_s`` later. The vehicle
uses the newest packet that has arrived. Default: 50 Hz, 10 ms, 1 % loss: 50 Hz attitude
setpoints (51 B) plus 30 Hz mocap forwarding fit a 57600-baud radio with margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..._jit import inline_kernel, stage_kernel
from ...command import CMD
from ...layout import layout

#: each vehicle's radio counters: packets written into its ring, packets it has consumed
#: ((N, LC.SIZE) int64)
LC = layout("LCLayout", "radio counters", [("SENT", 1), ("RECEIVED", 1)])

#: one packet in the radio ring: (N, R, LR.SIZE) float64
# fmt: off
LR = layout(
    "LRLayout",
    "radio packet",
    [("T", 1), ("CMD", CMD)],  # arrival time [s], the attitude command it carries
)
# fmt: on


@dataclass(frozen=True)
class LinkConfig:
    """Simulated radio settings: send rate [Hz], one-way latency [s], packet loss [0-1]. The
    values have one source, the scenario's ``[link]`` table
    (``formflight.scenario.Link().config()``)."""

    rate_hz: float
    latency_s: float
    loss: float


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
    """Send packet ``k`` at time t [s]: every vehicle's attitude command, the
    :data:`formflight.command.CMD` record at ``cmd_src[i, off:]``, enters its ring unless lost."""
    n = cmd_src.shape[0]
    r = lring.shape[1]
    kk = min(k, lost.shape[0] - 1)
    for i in range(n):
        if lost[kk, i] != 0:
            continue
        slot = lcount[i, LC.SENT] % r
        lring[i, slot, LR.T] = t + latency
        for a in range(CMD.SIZE):
            lring[i, slot, LR.CMD + a] = cmd_src[i, off + a]
        lcount[i, LC.SENT] += 1


@inline_kernel
def receive(lring: np.ndarray, lcount: np.ndarray, i: int, t: float) -> int:
    """Index into ``lring[i]`` of the newest packet arrived by t [s], or -1 if none is new.

    ``lcount[i]``: :data:`LC`; packets arrive in order (constant latency). No ``break``:
    an early exit from the loop leaves reference counts on the arrays of every caller
    that numba cannot remove (``docs/performance.md``).
    """
    r = lring.shape[1]
    newest = -1
    k = lcount[i, LC.RECEIVED]
    sent = lcount[i, LC.SENT]
    while k < sent and not lring[i, k % r, LR.T] > t + 1e-12:
        newest = k % r
        k += 1
    lcount[i, LC.RECEIVED] = k
    return newest
