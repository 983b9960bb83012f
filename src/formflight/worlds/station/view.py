"""What a flight shows as it flies: the live status table of ``fly`` (rich, one row per
vehicle) and the rows of the flight log and of the live view."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ...ground.estimation import CH
from ...ground.mission import CS, PH_HOLD, PH_LAND, PHASE_NAMES, controller_log_row
from ...log import LOG
from ...vehicle.dynamics import quat_to_euler

if TYPE_CHECKING:
    from rich.table import Table

    from .context import StationState


@dataclass
class VehicleStatus:
    """One row of the live view."""

    name: str
    phase: str
    position: tuple
    error_m: float
    mocap_hz: float
    link_hz: float
    armed: bool
    battery_v: float
    safety: str


def status_table(t: float, rows: list[VehicleStatus]) -> Table:
    """The live view: per vehicle, phase, position, formation error, mocap and link rates,
    battery (if reported) and safety state."""
    from rich.table import Table

    tab = Table(title=f"formflight fly  t = {t:6.1f} s   (Ctrl-C: all land, twice: all kill)")
    for col in (
        "vehicle",
        "phase",
        "position [m]",
        "error [m]",
        "mocap [Hz]",
        "link rx [Hz]",
        "armed",
        "battery [V]",
        "safety",
    ):
        tab.add_column(col, justify="left" if col in ("vehicle", "phase", "safety") else "right")
    for r in rows:
        p = r.position
        tab.add_row(
            r.name,
            r.phase,
            f"{p[0]:+.2f} {p[1]:+.2f} {p[2]:.2f}",
            f"{r.error_m:.3f}",
            f"{r.mocap_hz:.0f}",
            f"{r.link_hz:.0f}",
            "yes" if r.armed else "no",
            f"{r.battery_v:.1f}" if math.isfinite(r.battery_v) else "-",
            r.safety if r.safety == "ok" else f"[bold red]{r.safety}[/]",
        )
    return tab


def log_rows(gs: StationState, t: float) -> None:
    """One flight-log row per vehicle at flight time ``t`` [s] (the columns of
    ``log.LOG_FIELDS``; the true state is unknown here, so x/v are the measured position and
    the estimated velocity), to the log and the live view."""
    cs, L = gs.cs, gs.log_buf
    for r in gs.fleet:
        i = r.index
        controller_log_row(cs, i, t, L[i])  # the same fields as in a simulation's log
        L[i, LOG.ATT : LOG.ATT + 3] = quat_to_euler(*cs[i, CS.QMEAS : CS.QMEAS + 4])
        L[i, LOG.ARMED] = 1.0 if r.link.tm.armed else 0.0
    L[:, LOG.X : LOG.X + 3] = L[:, LOG.XMEAS : LOG.XMEAS + 3]
    L[:, LOG.V : LOG.V + 3] = L[:, LOG.VEST : LOG.VEST + 3]
    if gs.journal.writer is not None:
        gs.journal.writer.rows(t, gs.names, L)
    if gs.feed is not None:
        gs.feed.offer(t, L)


def show_status(gs: StationState, t: float) -> None:
    """Refresh the live view: one row per vehicle (mocap rate over the last second, link
    messages per second since the last refresh)."""
    now = gs.clock.now()
    rows = []
    for r in gs.fleet:
        i = r.index
        while r.seen and now - r.seen[0] > 1.0:
            r.seen.popleft()
        rx = r.link.tm.rx_messages
        link_hz = (rx - (r.rx_prev if r.rx_prev is not None else rx)) / max(now - gs.status_prev, 1e-3)
        r.rx_prev = rx
        force = int(gs.cs[i, CS.FORCE])
        forced = "land (forced)" if force == PH_LAND else "hold" if force == PH_HOLD else "ok"
        p = gs.cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3]
        rows.append(
            VehicleStatus(
                r.name,
                PHASE_NAMES[int(gs.cs[i, CS.PHASE])],
                tuple(p),
                float(np.linalg.norm(p - gs.cs[i, CS.R : CS.R + 3])),
                float(len(r.seen)),
                link_hz,
                r.link.tm.armed,
                r.link.tm.battery_v,
                forced if r.flying else r.status.value,
            )
        )
    gs.status_prev = now
    if gs.live_view is not None:
        gs.live_view.update(status_table(t, rows))
