"""What a flight writes about itself besides its rows: the end-of-flight figures merged into
meta.json, and the compile step that runs before any vehicle is contacted."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ...ground.estimation import CH
from ...ground.law import law_command, law_flies
from ...ground.mission import CS, avoids, consume_sample, control_tick_for, controller_log_row
from ...ground.safety import SF, act, safety_params, separation_rule, station_decide
from ...interfaces.link.params import raw_hex
from ...log import LOG_FIELDS
from ..state import new_state

if TYPE_CHECKING:
    from ...interfaces.poses import Pacing
    from .context import StationState
    from .schedule import Schedule


def percentiles_ms(samples: Sequence[float]) -> dict[str, float] | None:
    """p50 and p99 of ``samples`` [s] in milliseconds (None without samples)."""
    if not samples:
        return None
    p50, p99 = np.percentile(np.asarray(samples), (50, 99)) * 1e3
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}


def warm_kernels(st: Any) -> None:
    """Call the station's compiled controller once on scratch arrays of the scenario setup
    ``st`` (``packing.setup``): a first call compiles, later ones load from the disk cache
    (``formflight warm`` does this ahead of a flight)."""
    state = new_state(st, events=16)
    cs, ev, evn = state.cs, state.ev, state.evn
    consume_sample(cs, st.cp, 0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, ev, evn)
    control_tick_for(avoids(st.cp))(cs, st.cp, st.tp, st.mp, 0.0, 0.005, ev, evn)
    controller_log_row(cs, 0, 0.0, np.zeros(len(LOG_FIELDS)))  # the flight log's row
    law_flies(cs, st.cp, 0)  # a user's law's wrapper (the law itself compiles on import)
    law_command(cs, st.cp, 0, 0.0, 0.0, 0.0)
    # the supervisor's rules (formflight.ground.safety), with the argument types the station uses
    n = len(st.names)
    zeros = np.zeros(n)
    actions, _, _ = station_decide(cs, safety_params(st.sf), 0.0, zeros, zeros, zeros, zeros, 0)
    act(cs, actions)
    separation_rule(cs[:, CS.OWN + CH.P : CS.OWN + CH.P + 3], zeros, st.sf[SF.MINSEP])


def end_of_flight_meta(gs: StationState, schedule: Schedule, pacing: Pacing | None, extra: dict) -> dict:
    """The figures meta.json gets when the flight ends: links, messages, timing, hold times
    (``schedule``), missed ticks (``pacing``, None if the loop never ran), parameters as they
    arrived, the hand-overs, touchdowns and who disarmed, the alarms; ``extra`` merged in."""
    fleet, timing = gs.fleet, gs.timing
    tm = {r.name: r.link.tm for r in fleet}
    return {
        "link_stats": gs.link_stats(),
        "messages_sent": {r.name: dict(r.link.sent_by_kind) for r in fleet},
        "ticks": len(timing.tick_times),
        "missed_ticks": pacing.missed if pacing else 0,
        "flight_s": timing.tick_times[-1] if timing.tick_times else 0.0,
        **extra,
        "clock": "lockstep" if gs.clock.lockstep else "real time",
        # frame arrival -> command computed [ms] (the live view must not move it)
        "cmd_latency_ms": percentiles_ms(timing.cmd_latency),
        "live_view": {"offered": gs.feed.offered, "dropped": gs.feed.dropped}
        if gs.feed is not None
        else None,
        "hold_for_arming_s": schedule.hold_s,
        "hold_for_takeoff_s": schedule.takeoff_hold_s,
        "failsafe_params": {n: dict(t.params) for n, t in tm.items()},
        "unsafe_failsafes": gs.unsafe_failsafes,
        "hover_thrust": {r.name: r.hover for r in fleet},
        "attitude_gain_advice": gs.gain_advice,
        "command_mode": {r.name: r.link.mode_name for r in fleet},
        "refusals": {n: [list(x) for x in t.refusals] for n, t in tm.items() if t.refusals},
        "parameter_values": {  # as they arrived: for traces of each firmware's encoding
            n: {k: [raw_hex(x), typ, t.params.get(k)] for k, (x, typ) in t.params_raw.items()}
            for n, t in tm.items()
        },
        "parameter_encoding": {n: "bytewise" if t.bytewise else "c-cast" for n, t in tm.items()},
        "handed_to_autopilot_land": {
            r.name: [r.landing.handed_at, r.landing.why] for r in fleet if r.landing.handed
        },
        "touchdown_m_s": {r.name: r.landing.touchdown_m_s for r in fleet},
        "disarmed_by": {r.name: r.landing.disarmed_by for r in fleet},
        "alarms": [list(a) for a in gs.journal.alarms],
    }
