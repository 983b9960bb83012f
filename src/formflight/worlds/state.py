"""The one constructor of a run's state: every array the compiled code writes, allocated once
and initialised from the packed scenario (:class:`formflight.worlds.packing.Setup`), for all
three worlds. The simulator (:func:`formflight.worlds.sim.build_world`) adds its mocap ring,
noise draws and log; the simulated lab (:class:`formflight.worlds.sitl.SitlLab`) flies the
vehicle arrays in real time; the ground station (:class:`formflight.worlds.station.GroundStation`)
runs its law on the ground arrays (its vehicles are real, their arrays unused).

Nothing is allocated inside the loops: a run writes only into these arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..events import EVR
from ..ground.control import CP
from ..ground.mission import CS, init_controller
from ..interfaces.link.simulated import LC, LR
from ..layout import layout
from ..vehicle.autopilot import SP, init_autopilot
from ..vehicle.dynamics import X
from .packing import Setup

if TYPE_CHECKING:
    from ..scenario import Scenario

#: one gust event: start [s], duration [s], peak force [N; world] (a 1-cosine pulse)
GU = layout("GULayout", "gust event", [("T0", 1), ("DURATION", 1), ("F", 3)])
#: the loop's clock (int64): next tick index of each rate, and counts
# fmt: off
CLK = layout(
    "CLKLayout",
    "loop clock",
    [
        ("KM", 1), ("KC", 1), ("KL", 1), ("KA", 1), ("KLOG", 1),  # next tick of mocap, control, link, AP, log
        ("NPHYS", 1), ("NLOG", 1),  # physics steps taken, log rows written
    ],
)
# fmt: on
#: world parameters (float64)
# fmt: off
GP = layout(
    "GPLayout",
    "world parameters",
    [
        ("DT", 1),  # physics step [s]
        ("FM", 1), ("FC", 1), ("FL", 1), ("FA", 1), ("FLOG", 1),  # mocap, control, link, onboard, log [Hz]
        ("MLAT", 1), ("LLAT", 1),  # mocap and link latency [s]
        ("MODEL", 1),  # MODEL_FULL or MODEL_PAPER
    ],
)
# fmt: on


@dataclass
class State:
    """The arrays of a run (N vehicles, leader first).

    The ground station's: ``cs`` (N, CS.SIZE) controller state, initialised for the
    schedule; ``ev`` (E, EVR.SIZE) event table and ``evn`` (1,) int64 its count.

    The (simulated) vehicles': ``x`` (N, X.SIZE) true states, at rest on their pads with the
    scenario's heading; ``sp`` (N, SP.SIZE) autopilot state, disarmed and level; ``fcmd``
    (N, 4) motor commands [N]; ``lring`` (N, R, LR.SIZE) the radio's packets in flight and
    ``lcount`` (N, LC.SIZE) int64 its counters; ``gusts`` (N, G, GU.SIZE) gust events.

    The loop's: ``clock`` (CLK.SIZE,) int64 and ``tnow`` (1,) simulated time [s].
    """

    cs: np.ndarray
    ev: np.ndarray
    evn: np.ndarray
    x: np.ndarray
    sp: np.ndarray
    fcmd: np.ndarray
    lring: np.ndarray
    lcount: np.ndarray
    gusts: np.ndarray
    clock: np.ndarray
    tnow: np.ndarray


def no_gusts(n: int) -> np.ndarray:
    """A gust table (n, 1, GU.SIZE) with no gust: its one event never starts."""
    g = np.zeros((n, 1, GU.SIZE))
    g[:, :, GU.T0] = np.inf
    return g


def new_state(st: Setup, *, events: int = 4096, link_ring: int = 8, gusts: np.ndarray | None = None) -> State:
    """Allocate and initialise the state of a run of ``st``: ``events`` rows of event table,
    a radio ring of ``link_ring`` packets per vehicle, and the gust table ``gusts``
    (N, G, GU.SIZE; default: none)."""
    n = len(st.names)
    cs = np.zeros((n, CS.SIZE))
    init_controller(cs, st.cp, st.mp)
    sp = np.zeros((n, SP.SIZE))
    init_autopilot(sp)
    x = np.zeros((n, X.SIZE))
    for i in range(n):
        yaw = st.cp[i, CP.YAW]
        X.pack(
            x[i],
            P=(st.pads[i][0], st.pads[i][1], 0.0),
            Q=(math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)),
        )
        x[i, X.GROUND] = 1.0
    return State(
        cs=cs,
        ev=np.zeros((events, EVR.SIZE)),
        evn=np.zeros(1, dtype=np.int64),
        x=x,
        sp=sp,
        fcmd=np.zeros((n, 4)),
        lring=np.zeros((n, link_ring, LR.SIZE)),
        lcount=np.zeros((n, LC.SIZE), dtype=np.int64),
        gusts=no_gusts(n) if gusts is None else gusts,
        clock=np.zeros(CLK.SIZE, dtype=np.int64),
        tnow=np.zeros(1),
    )


def world_params(
    sc: Scenario,
    st: Setup,
    *,
    mocap_hz: float = 0.0,
    control_hz: float = 0.0,
    mocap_latency_s: float = 0.0,
    link_hz: float = 0.0,
    link_latency_s: float = 0.0,
    log_hz: float = 0.0,
) -> np.ndarray:
    """The world parameters (GP.SIZE,): the physics step and onboard rate of ``sc``, its
    vehicle model, and (the simulator's) mocap, control, radio and log rates [Hz] and
    latencies [s]. The simulated lab runs only the vehicles, so it leaves those 0."""
    return GP.new(
        DT=1.0 / sc.rates.physics_hz,
        FM=mocap_hz,
        FC=control_hz,
        FL=link_hz,
        FA=sc.rates.autopilot_hz,
        FLOG=log_hz,
        MLAT=mocap_latency_s,
        LLAT=link_latency_s,
        MODEL=st.model,
    )
