"""The station's supervisor and the simulator's decide the same: the same controller states,
judged by the station's code (``Supervisor.supervise``, which carries its decisions out over
MAVLink) and by the simulator's safety stage (``judge``, ``decisions``, ``act``, as
``worlds/loop`` runs them with ``safety.in_simulation = "act"``), give the same forced
phases, and the vehicles the station leaves to their autopilot are those whose mocap the
simulator's rules call lost."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.ground.estimation import CH
from formflight.ground.mission import CS, PH_FORMATION, PH_JOIN, PH_LAND, PH_LANDED, PH_TAKEOFF
from formflight.ground.safety import RULE_MOCAP_LOST, act, decisions, judge
from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.station import GroundStation, SafetyConfig, Status
from lab import StepClock

T = 10.0  # the supervised tick's flight time [s]
N = 4  # the leader and three followers


def _station(on_loss: str, exit_action: str) -> GroundStation:
    """A station of four vehicles whose links go nowhere (its state is set by hand); with
    the autopilots' estimates as poses it forwards no vision and compares no estimate."""
    sc = with_overrides(load_scenario("three_followers"), {"arena.exit_action": exit_action}, source="test")
    links = {n: "udp:127.0.0.1:9" for n in sc.names}
    cfg = SafetyConfig.from_scenario(sc, others_on_loss=on_loss)
    return GroundStation(sc, "mavlink", links, "/tmp/unused", safety=cfg, live=False, clock=StepClock(500.0))


STATIONS: dict[tuple[str, str], GroundStation] = {}

vehicle = st.tuples(
    st.floats(-2.8, 2.8),  # x [m]: the fence is 0.15 m inside the 2.5 m arena
    st.floats(-2.8, 2.8),
    st.floats(0.0, 2.9),  # z [m]: fence ceiling 2.55, arena 2.7
    st.sampled_from([PH_TAKEOFF, PH_JOIN, PH_FORMATION, PH_LAND, PH_LANDED]),
    st.sampled_from([0.0, 0.0, 0.05, 0.2, 1.0]),  # seconds since its last plausible pose
    st.sampled_from([-1, -1, -1, PH_LAND]),  # a phase forced on an earlier tick
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    st.lists(vehicle, min_size=N, max_size=N),
    st.sampled_from(["land", "hold", "continue"]),
    st.sampled_from(["land", "kill"]),
)
def test_the_station_and_the_simulator_decide_alike(vehicles, on_loss, exit_action):
    key = (on_loss, exit_action)
    if key not in STATIONS:
        STATIONS[key] = _station(on_loss, exit_action)
    gs = STATIONS[key]
    gs.journal.events.clear()
    gs.journal.interventions.clear()
    cs0 = np.zeros_like(gs.cs)
    cs0[:, CS.FORCE] = -1.0
    now = gs.clock.now()
    gs.t0, gs.last_poll = now - T, now
    for i, (x, y, z, phase, age, forced) in enumerate(vehicles):
        cs0[i, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (x, y, z)
        cs0[i, CS.PHASE] = phase
        cs0[i, CS.FORCE] = forced
        cs0[i, CS.MTIME] = T - age  # the simulator's own mocap time
        cs0[i, CS.R + 2] = 2.6  # the station's ceiling rule (it has no simulated twin) never holds
        r = gs.fleet[i]
        r.status, r.accepted, r.rejection = Status.FLYING, now - age, ""
        r.landing.descent, r.landing.handed_at = None, None
        r.link.tm.t_rx = now  # every link fresh: the simulator has none
    cs0[0, CS.PHASE] = PH_FORMATION if cs0[0, CS.PHASE] == PH_LANDED else cs0[0, CS.PHASE]  # airborne
    sft = gs.safety_settings()
    # the simulator's safety stage
    sim = cs0.copy()
    _, holds = judge(sim, sft, T)
    if holds:
        actions, _, _ = decisions(sim, sft, 0)
        act(sim, actions)
    # the station's supervisor, carrying its decisions out
    gs.cs[:] = cs0
    gs.supervisor.supervise(T)
    assert gs.cs[:, CS.FORCE].tolist() == sim[:, CS.FORCE].tolist()
    lost = {r.name for r in gs.fleet if r.status is Status.LOST}
    sim_lost = {gs.fleet[i].name for i in range(N) if int(sim[i, CS.SAFETY_NOW]) & (1 << RULE_MOCAP_LOST)}
    assert lost == sim_lost
    killed = {r.name for r in gs.fleet if r.killed}
    assert killed == {gs.fleet[i].name for i in range(N) if sim[i, CS.FORCE] == PH_LANDED}
    # every landing the station decided is named in its events
    landed_now = [gs.fleet[i].name for i in range(N) if sim[i, CS.FORCE] == PH_LAND and cs0[i, CS.FORCE] < 0]
    said = {e[1] for e in gs.journal.events if e[2] in ("land", "mocap_lost")}
    assert set(landed_now) - {gs.fleet[i].name for i in range(N) if cs0[i, CS.PHASE] == PH_LANDED} <= said
