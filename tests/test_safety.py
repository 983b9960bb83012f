"""The safety rules (formflight.ground.safety): the rule table, closed-form cases of every rule's
action, a property test of the fence, the decisions against the logic they replaced, the
simulator's count and act modes, and the one margin rule of a scenario."""

import inspect
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.events import EV_SAFETY, EVR
from formflight.ground import safety
from formflight.ground.estimation import CH
from formflight.ground.mission import (
    CS,
    PH_ARMED,
    PH_FORMATION,
    PH_HOLD,
    PH_JOIN,
    PH_LAND,
    PH_LANDED,
    PH_TAKEOFF,
)
from formflight.ground.safety import (
    ACT_HOLD,
    ACT_KILL,
    ACT_LAND,
    ACT_LOST,
    ACT_NAMES,
    ACT_NONE,
    N_RULES,
    OTHERS_LAND,
    OTHERS_NONE,
    OTHERS_ON_LOSS,
    OWN_ESTOP,
    OWN_EXIT,
    OWN_LAND,
    OWN_LOST,
    RULE_ARENA,
    RULE_CEILING,
    RULE_ESTIMATE,
    RULE_ESTOP,
    RULE_GEOFENCE,
    RULE_LINK_LOST,
    RULE_MOCAP_LOST,
    RULE_NAMES,
    RULE_SEPARATION,
    RULES,
    SF,
    SIMULATED_RULE_NAMES,
    STATION_ONLY_BITS,
    act,
    decide,
    decisions,
    fence_rule,
    judge,
    log_onsets,
    mocap_lost,
    safety_params,
    separation_rule,
    station_decide,
)
from formflight.scenario import ScenarioError, load_scenario, with_overrides
from formflight.studies.compare import variant_scenario, variant_table
from formflight.studies.metrics import compute_metrics
from formflight.worlds.packing import pack_safety
from formflight.worlds.sim import simulate

PAPER = load_scenario("paper")  # arena +-2.5 m x +-2.5 m x 2.7 m; geofence 0.15 m inside


def _t(sf):
    """The row as the compiled rules take it."""
    return safety_params(sf)


def test_the_rules_tuple_is_the_whole_row_in_order():
    sf = pack_safety(PAPER)
    assert list(_t(sf)) == sf.tolist() and len(sf) == SF.SIZE


def safety_tick(cs, sft, t, ev, evn):
    """One control tick's safety work, as the loop's safety stage does it
    (formflight.worlds.loop._safety, less its arena-exit event on the true state)."""
    changed, holds = judge(cs, sft, t)
    if holds and sft[SF.ACT] > 0.5:
        actions, _, _ = decisions(cs, sft, 0)
        act(cs, actions)
    if changed:
        log_onsets(cs, t, ev, evn)


def test_the_fence_box_and_the_arena_box():
    sf = pack_safety(PAPER)
    assert fence_rule(_t(sf), 0.0, 0.0, 1.0) == (-1, ACT_NONE)
    assert fence_rule(_t(sf), 2.35, -2.35, 2.55) == (-1, ACT_NONE)  # on the fence is inside
    assert fence_rule(_t(sf), 2.40, 0.0, 1.0) == (RULE_GEOFENCE, ACT_LAND)
    assert fence_rule(_t(sf), 0.0, 0.0, 2.60) == (RULE_GEOFENCE, ACT_LAND)  # the ceiling too
    assert fence_rule(_t(sf), 0.0, -2.6, 1.0) == (RULE_ARENA, ACT_LAND)
    kill = pack_safety(with_overrides(PAPER, {"arena.exit_action": "kill"}))
    assert fence_rule(_t(kill), 0.0, -2.6, 1.0) == (RULE_ARENA, ACT_KILL)
    assert fence_rule(_t(kill), 2.40, 0.0, 1.0) == (RULE_GEOFENCE, ACT_LAND)  # the fence still lands
    # fly's --geofence-margin overrides the scenario's
    assert fence_rule(_t(pack_safety(PAPER, geofence_margin_m=0.5)), 2.1, 0.0, 1.0) == (
        RULE_GEOFENCE,
        ACT_LAND,
    )


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(0, 3), st.floats(0, 1))
def test_the_fence_is_the_shrunk_box(x, y, z, margin):
    sf = pack_safety(PAPER, geofence_margin_m=margin)
    in_arena = -2.5 <= x <= 2.5 and -2.5 <= y <= 2.5 and z <= 2.7
    in_fence = -2.5 + margin <= x <= 2.5 - margin and -2.5 + margin <= y <= 2.5 - margin and z <= 2.7 - margin
    rule, _ = fence_rule(_t(sf), x, y, z)
    assert rule == (-1 if in_fence else RULE_GEOFENCE if in_arena else RULE_ARENA)


def test_separation_names_the_first_close_pair_of_judged_airborne_vehicles():
    sf = pack_safety(PAPER)  # 0.6 x 0.8 m = 0.48 m
    p = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [0.3, 0.0, 1.0], [3.2, 0.0, 1.0]])
    a, b, d = separation_rule(p, np.ones(4), sf[SF.MINSEP])
    assert (a, b) == (0, 2) and d == pytest.approx(0.3)
    a, b, _ = separation_rule(p, np.array([0.0, 1.0, 1.0, 1.0]), sf[SF.MINSEP])  # 0's pose is stale
    assert (a, b) == (1, 3)
    p[:, 2] = 0.1  # all on the floor: on their pads, not judged
    assert separation_rule(p, np.ones(4), sf[SF.MINSEP])[:2] == (-1, -1)
    assert math.isinf(separation_rule(p[:1], np.ones(1), sf[SF.MINSEP])[2])


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 1.5)), min_size=2, max_size=5))
def test_the_simulators_tick_and_the_stations_rule_pick_the_same_pair(points):
    """The tick walks the pairs itself (no array call in the loop): the same first pair as
    separation_rule, which the station calls."""
    sf = pack_safety(PAPER)
    n = len(points)
    cs, ev, evn = _state(n)
    for i, pt in enumerate(points):
        cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3] = pt
    cs[:, CS.OWN + CH.P : CS.OWN + CH.P + 2] *= 2.0  # spread inside the fence
    safety_tick(cs, _t(sf), 10.0, ev, evn)
    a, b, _ = separation_rule(cs[:, CS.OWN + CH.P : CS.OWN + CH.P + 3], np.ones(n), sf[SF.MINSEP])
    flagged = [i for i in range(n) if int(cs[i, CS.SAFETY]) & (1 << RULE_SEPARATION)]
    assert flagged == ([] if a < 0 else [a, b])


def test_the_mocap_watchdog_waits_for_arming():
    sf = pack_safety(PAPER)  # 0.1 s; arming at mission.arm_s
    arm, timeout = sf[SF.T_ARM], sf[SF.MOCAP_S]
    assert arm == PAPER.mission.arm_s and timeout == 0.1
    assert mocap_lost(arm, timeout, arm + 1.0, 0.11) and not mocap_lost(arm, timeout, arm + 1.0, 0.09)
    assert not mocap_lost(arm, timeout, arm - 0.01, 5.0)


def _state(n=3):
    cs = np.zeros((n, CS.SIZE))
    cs[:, CS.PHASE] = PH_FORMATION
    cs[:, CS.FORCE] = -1.0
    cs[:, CS.MTIME] = 10.0
    for i in range(n):
        cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (i * 1.0, 0.0, 1.0)
    return cs, np.zeros((64, EVR.SIZE)), np.zeros(1, dtype=np.int64)


def _events(ev, evn):
    return [(int(v), RULE_NAMES[int(val)]) for t, v, code, val in ev[: evn[0]] if code == EV_SAFETY]


def test_counting_logs_each_onset_once_and_changes_nothing():
    sf = pack_safety(PAPER)
    cs, ev, evn = _state()
    cs[2, CS.OWN + CH.P] = 2.4  # follower2 beyond the fence
    before = cs.copy()
    for k in range(3):  # the rule holds for three ticks: one onset
        safety_tick(cs, _t(sf), 10.0 + 0.005 * k, ev, evn)
    assert _events(ev, evn) == [(2, "geofence")]
    assert np.array_equal(cs[:, CS.FORCE], before[:, CS.FORCE])  # counted, not acted on
    assert int(cs[2, CS.SAFETY]) == 1 << RULE_GEOFENCE
    cs[2, CS.OWN + CH.P] = 2.0  # back inside, then out again: a second onset
    safety_tick(cs, _t(sf), 10.02, ev, evn)
    cs[2, CS.OWN + CH.P] = 2.4
    safety_tick(cs, _t(sf), 10.025, ev, evn)
    assert _events(ev, evn) == [(2, "geofence"), (2, "geofence")]


def test_acting_lands_as_fly_does():
    act = pack_safety(with_overrides(PAPER, {"safety.in_simulation": "act"}))
    # a follower at the fence lands; the others fly on
    cs, ev, evn = _state()
    cs[2, CS.OWN + CH.P] = 2.4
    safety_tick(cs, _t(act), 10.0, ev, evn)
    assert cs[:, CS.FORCE].tolist() == [-1.0, -1.0, PH_LAND]
    # the leader at the fence lands everyone (the followers' references come from it)
    cs, ev, evn = _state()
    cs[0, CS.OWN + CH.P] = -2.4
    safety_tick(cs, _t(act), 10.0, ev, evn)
    assert cs[:, CS.FORCE].tolist() == [PH_LAND] * 3
    # separation lands everyone
    cs, ev, evn = _state()
    cs[2, CS.OWN + CH.P] = 1.3
    safety_tick(cs, _t(act), 10.0, ev, evn)
    assert cs[:, CS.FORCE].tolist() == [PH_LAND] * 3
    assert _events(ev, evn) == [(1, "separation"), (2, "separation")]
    # outside the arena with exit_action = kill: motors off (forced landed), the others land
    kill = pack_safety(with_overrides(PAPER, {"safety.in_simulation": "act", "arena.exit_action": "kill"}))
    cs, ev, evn = _state()
    cs[0, CS.OWN + CH.P + 1] = 2.6
    safety_tick(cs, _t(kill), 10.0, ev, evn)
    assert cs[:, CS.FORCE].tolist() == [PH_LANDED, PH_LAND, PH_LAND]
    # mocap lost: that one lands, the others do safety.on_loss
    hold = pack_safety(with_overrides(PAPER, {"safety.in_simulation": "act", "safety.on_loss": "hold"}))
    cs, ev, evn = _state()
    cs[1, CS.MTIME] = 9.8  # 0.2 s without a valid sample
    safety_tick(cs, _t(hold), 10.0, ev, evn)
    assert cs[:, CS.FORCE].tolist() == [PH_HOLD, PH_LAND, PH_HOLD]
    assert int(cs[1, CS.SAFETY]) == 1 << RULE_MOCAP_LOST


def test_nothing_is_judged_before_take_off_or_after_landing():
    sf = pack_safety(PAPER)
    cs, ev, evn = _state()
    cs[2, CS.OWN + CH.P] = 2.4
    cs[:, CS.PHASE] = 1  # armed, on the pads
    safety_tick(cs, _t(sf), 10.0, ev, evn)
    cs[:, CS.PHASE] = PH_FORMATION
    cs[2, CS.PHASE] = PH_LANDED
    safety_tick(cs, _t(sf), 10.0, ev, evn)
    assert evn[0] == 0


def test_a_simulation_counts_or_acts_on_crossing_references():
    """The square with the printed eq 14 (the 'paper-geometry' variant): the follower's
    reference jumps through the leader; counted, the run is unchanged and collides; acted on,
    everyone lands at the first close approach."""
    base = load_scenario("square")
    v = next(v for v in variant_table(base) if v.name == "paper-geometry")
    sc = variant_scenario(base, v)
    counted = compute_metrics(simulate(sc).log)
    acted_sc = with_overrides(sc, {"safety.in_simulation": "act"})
    acted_res = simulate(acted_sc)
    acted = compute_metrics(acted_res.log)
    assert counted["safety"]["acted"] is False and acted["safety"]["acted"] is True
    assert counted["safety"]["separation"]["onsets"] >= 2
    assert counted["formation"]["min_separation_m"] < 0.48  # unsupervised, they come close
    first = counted["safety"]["separation"]["first_s"]
    assert acted["safety"]["separation"]["first_s"] == first  # the same onset
    assert acted["safety"]["separation"]["onsets"] == 2  # then everyone lands
    assert acted["flight"]["all_landed_disarmed"]
    lands = [t for t, _, what, value in acted_res.log.events if what == "phase" and value == "land"]
    assert min(lands) == pytest.approx(first, abs=0.011)
    assert acted["formation"]["min_separation_m"] > counted["formation"]["min_separation_m"]


def test_the_geofence_must_sit_inside_the_plans_clearance():
    with pytest.raises(ScenarioError) as e:
        with_overrides(PAPER, {"safety.geofence_margin_m": 0.3})  # arena.margin_m is 0.25
    assert "safety.geofence_margin_m = 0.3: must be less than arena.margin_m = 0.25" in str(e.value)


# ---- the rule table ---------------------------------------------------------------------


def test_the_table_derives_the_codes_names_and_count():
    names = tuple(r.name for r in RULES)
    assert names == RULE_NAMES and len(RULES) == N_RULES == len(set(names))
    # one RULE_<NAME> constant per rule, equal to its place in the table, and no other
    consts = {k: v for k, v in vars(safety).items() if k.startswith("RULE_") and isinstance(v, int)}
    assert consts == {f"RULE_{r.name.upper()}": k for k, r in enumerate(RULES)}
    # the codes logs and events already hold do not move (a new rule goes at the end)
    assert (RULE_GEOFENCE, RULE_ARENA, RULE_SEPARATION, RULE_MOCAP_LOST) == (0, 1, 2, 3)
    assert (RULE_LINK_LOST, RULE_ESTIMATE, RULE_CEILING, RULE_ESTOP) == (4, 5, 6, 7)
    # no code written as a number, no hand-kept tuple of names or count
    src = inspect.getsource(safety)
    assert not re.search(r"^RULE_\w+\s*=\s*\d", src, re.M)
    assert not re.search(r"^(RULE_NAMES|N_RULES)\b[^=]*=\s*[(\d]", src, re.M)
    assert SIMULATED_RULE_NAMES == ("geofence", "arena", "separation", "mocap_lost")
    station = sum(1 << RULE_NAMES.index(n) for n in ("link_lost", "estimate", "ceiling", "estop"))
    assert station == STATION_ONLY_BITS
    effects = {r.name: (r.own, r.others) for r in RULES}
    assert effects == {
        "geofence": (OWN_LAND, OTHERS_NONE),
        "arena": (OWN_EXIT, OTHERS_NONE),
        "separation": (OWN_LAND, OTHERS_LAND),
        "mocap_lost": (OWN_LAND, OTHERS_ON_LOSS),
        "link_lost": (OWN_LOST, OTHERS_ON_LOSS),
        "estimate": (OWN_LAND, OTHERS_NONE),
        "ceiling": (OWN_LAND, OTHERS_NONE),
        "estop": (OWN_ESTOP, OTHERS_NONE),
    }
    # the rules that do not judge the pose are the losses (which stop it being judged) and the e-stop
    assert {r.name for r in RULES if not r.judges_pose} == {"mocap_lost", "link_lost", "estop"}
    assert ACT_NAMES[ACT_LOST] == "lost" and ACT_NAMES[ACT_HOLD] == "hold"


# ---- every rule's action, as the station decides it (station_decide) -------------------


def _decide(cs, sf, *, age=None, link=None, estimate=None, ceiling=None, estops=0, t=10.0):
    """station_decide on ``cs`` with fresh poses and no station flags unless given: the
    actions, their causes (rule names) and sources, as lists."""
    n = cs.shape[0]
    z = [0.0] * n
    a, c, s = station_decide(
        cs,
        _t(sf),
        t,
        z if age is None else age,
        z if link is None else link,
        z if estimate is None else estimate,
        z if ceiling is None else ceiling,
        estops,
    )
    return a.tolist(), [RULE_NAMES[k] if k >= 0 else None for k in c], s.tolist()


N, L, K, H, X = ACT_NONE, ACT_LAND, ACT_KILL, ACT_HOLD, ACT_LOST
_on_loss = {
    p: pack_safety(with_overrides(PAPER, {"safety.on_loss": p})) for p in ("land", "hold", "continue")
}


def test_the_fence_rules_land_that_vehicle_and_a_leader_lands_the_followers():
    sf = pack_safety(PAPER)
    cs, _, _ = _state()
    assert _decide(cs, sf) == ([N, N, N], [None] * 3, [-1] * 3)
    cs[2, CS.OWN + CH.P] = 2.4  # follower2 beyond the fence
    assert _decide(cs, sf) == ([N, N, L], [None, None, "geofence"], [-1, -1, 2])
    cs[2, CS.OWN + CH.P] = 2.6  # beyond the arena: lands (exit_action = land)
    assert _decide(cs, sf) == ([N, N, L], [None, None, "arena"], [-1, -1, 2])
    kill = pack_safety(with_overrides(PAPER, {"arena.exit_action": "kill"}))
    assert _decide(cs, kill) == ([N, N, K], [None, None, "arena"], [-1, -1, 2])
    cs, _, _ = _state()
    cs[0, CS.OWN + CH.P + 1] = -2.6  # the leader killed: the followers land
    assert _decide(cs, kill) == ([K, L, L], ["arena"] * 3, [0, 0, 0])
    cs[1, CS.FORCE] = PH_LAND  # ... but what is done already is not decided again
    assert _decide(cs, kill) == ([K, N, L], ["arena", None, "arena"], [0, -1, 0])


def test_separation_lands_everyone():
    cs, _, _ = _state()
    cs[2, CS.OWN + CH.P] = 1.3  # 0.3 m from follower1
    assert _decide(cs, pack_safety(PAPER)) == ([L, L, L], ["separation"] * 3, [1, 1, 1])


def test_a_lost_vehicle_lands_or_is_left_to_its_autopilot_and_the_others_do_on_loss():
    cs, _, _ = _state()
    age = [0.0, 0.2, 0.0]  # follower1 without a plausible pose for 0.2 s (> 0.1 s)
    link = [0.0, 1.0, 0.0]
    assert _decide(cs, _on_loss["land"], age=age) == ([L, L, L], ["mocap_lost"] * 3, [1, 1, 1])
    assert _decide(cs, _on_loss["hold"], age=age) == ([H, L, H], ["mocap_lost"] * 3, [1, 1, 1])
    assert _decide(cs, _on_loss["continue"], age=age) == ([N, L, N], [None, "mocap_lost", None], [-1, 1, -1])
    assert _decide(cs, _on_loss["land"], link=link) == ([L, X, L], ["link_lost"] * 3, [1, 1, 1])
    assert _decide(cs, _on_loss["hold"], link=link) == ([H, X, H], ["link_lost"] * 3, [1, 1, 1])
    # a leader left to its autopilot does not land its followers; an e-stop's kill still reaches it
    assert _decide(cs, _on_loss["continue"], link=[1.0, 0.0, 0.0]) == (
        [X, N, N],
        ["link_lost", None, None],
        [0, -1, -1],
    )
    assert _decide(cs, _on_loss["continue"], link=[1.0, 0.0, 0.0], estops=2)[0] == [K, K, K]
    # both lost at once: left to its autopilot (a LAND cannot reach it)
    assert _decide(cs, _on_loss["continue"], age=age, link=link)[0] == [N, X, N]
    # the watchdog waits for arming (SF.T_ARM)
    assert _decide(cs, _on_loss["land"], age=[5.0] * 3, t=PAPER.mission.arm_s - 0.01)[0] == [N, N, N]


def test_a_lost_vehicle_is_not_judged_on_its_pose():
    cs, _, _ = _state()
    cs[1, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (0.1, 0.0, 1.0)  # beside the leader ...
    cs[1, CS.OWN + CH.P + 1] = 2.6  # ... no: beyond the arena, and stale
    kill = pack_safety(with_overrides(PAPER, {"arena.exit_action": "kill", "safety.on_loss": "continue"}))
    for flags in ({"age": [0.0, 0.2, 0.0]}, {"link": [0.0, 1.0, 0.0]}):
        a, c, _ = _decide(cs, kill, ceiling=[0.0, 1.0, 0.0], estimate=[0.0, 1.0, 0.0], **flags)
        assert a[1] in (L, X) and c[1] in ("mocap_lost", "link_lost")
        assert int(cs[1, CS.SAFETY_NOW]) & ~((1 << RULE_MOCAP_LOST) | (1 << RULE_LINK_LOST)) == 0


def test_the_estimate_and_ceiling_rules_land_that_vehicle():
    sf = pack_safety(PAPER)
    cs, _, _ = _state()
    assert _decide(cs, sf, estimate=[0.0, 0.0, 1.0]) == ([N, N, L], [None, None, "estimate"], [-1, -1, 2])
    assert _decide(cs, sf, ceiling=[0.0, 1.0, 0.0]) == ([N, L, N], [None, "ceiling", None], [-1, 1, -1])
    assert _decide(cs, sf, ceiling=[1.0, 0.0, 0.0]) == ([L, L, L], ["ceiling"] * 3, [0, 0, 0])


def test_the_estop_lands_everyone_then_kills_everyone_even_on_the_pads():
    sf = pack_safety(PAPER)
    cs, _, _ = _state()
    assert _decide(cs, sf, estops=1) == ([L, L, L], ["estop"] * 3, [0, 0, 0])  # the leader's landing first
    assert _decide(cs, sf, estops=2) == ([K, K, K], ["estop"] * 3, [0, 1, 2])
    cs[:, CS.PHASE] = PH_ARMED  # before take-off: no other rule, but the e-stop
    assert _decide(cs, sf, estops=1, ceiling=[1.0] * 3)[:2] == ([L, L, L], ["estop"] * 3)
    cs[:, CS.PHASE] = PH_FORMATION
    cs[2, CS.PHASE] = PH_LANDED  # a landed vehicle is not killed ...
    cs[2, CS.FORCE] = PH_LAND
    assert _decide(cs, sf, estops=2)[0] == [K, K, N]
    cs[2, CS.FORCE] = -1.0  # ... though a leader's landing marks it (as always: it stays landed)
    assert _decide(cs, sf, estops=2)[0] == [K, K, L]


def test_hold_holds_only_vehicles_not_forced_and_an_action_is_decided_once():
    hold = _on_loss["hold"]
    cs, _, _ = _state(4)
    cs[3, CS.FORCE] = PH_LAND  # already landing
    age = [0.0, 0.0, 0.2, 0.0]
    a, c, s = station_decide(cs, _t(hold), 10.0, age, np.zeros(4), np.zeros(4), np.zeros(4), 0)
    assert a.tolist() == [H, H, L, N] and s.tolist() == [2, 2, 2, -1]
    act(cs, a)
    assert cs[:, CS.FORCE].tolist() == [PH_HOLD, PH_HOLD, PH_LAND, PH_LAND]
    again, _, _ = station_decide(cs, _t(hold), 10.005, age, np.zeros(4), np.zeros(4), np.zeros(4), 0)
    assert again.tolist() == [N, N, N, N]  # carried out: not decided again
    # the leader lands later: the held followers land with it
    cs[0, CS.OWN + CH.P] = -2.4
    a, c, s = station_decide(cs, _t(hold), 10.01, age, np.zeros(4), np.zeros(4), np.zeros(4), 0)
    assert (
        a.tolist() == [L, L, N, N]
        and c.tolist() == [RULE_GEOFENCE] * 2 + [-1, -1]
        and s.tolist() == [0, 0, -1, -1]
    )
    # a vehicle left to its autopilot is reported on every tick (no forced phase records it)
    link = np.array([0.0, 0.0, 0.0, 1.0])
    cs, _, _ = _state(4)
    for _ in range(2):
        a, c, _ = station_decide(
            cs, _t(_on_loss["continue"]), 10.0, np.zeros(4), link, np.zeros(4), np.zeros(4), 0
        )
        assert a.tolist() == [N, N, N, X] and c[3] == RULE_LINK_LOST
        act(cs, a)
    assert cs[:, CS.FORCE].tolist() == [-1.0] * 4


def test_decide_is_judge_then_decisions():
    """The station's decide and the simulator's judge + decisions agree when the station's
    inputs are the simulator's (ages from CS.MTIME, no flags, no e-stop)."""
    sf = pack_safety(with_overrides(PAPER, {"safety.on_loss": "hold"}))
    cs, _, _ = _state(4)
    cs[1, CS.MTIME] = 9.7
    cs[3, CS.OWN + CH.P] = 2.4
    sim = cs.copy()
    judge(sim, _t(sf), 10.0)
    want = decisions(sim, _t(sf), 0)
    z = np.zeros(4)
    got = decide(cs, _t(sf), 10.0, 10.0 - cs[:, CS.MTIME], z, z, z, 0)
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert np.array_equal(cs[:, CS.SAFETY_NOW], sim[:, CS.SAFETY_NOW])


# ---- the decisions against the logic they replaced --------------------------------------


def _old_force_land(cs, i, phase):
    """formflight.ground.safety._force_land before issue 27 (the reference)."""
    if int(cs[i, CS.PHASE]) == PH_LANDED or int(cs[i, CS.FORCE]) == PH_LANDED:
        return
    cs[i, CS.FORCE] = phase
    if i == 0:
        for j in range(1, cs.shape[0]):
            if int(cs[j, CS.FORCE]) < 0 or int(cs[j, CS.FORCE]) == PH_HOLD:
                cs[j, CS.FORCE] = PH_LAND


def _old_act(cs, sft):
    """formflight.ground.safety.act before issue 27 (the reference; rule codes as they were:
    geofence 0, arena 1, separation 2, mocap_lost 3; on_loss land 0, hold 1)."""
    n = cs.shape[0]
    for i in range(n):
        now = int(cs[i, CS.SAFETY_NOW])
        if now == 0:
            continue
        if now & (1 << 3):
            _old_force_land(cs, i, PH_LAND)
            policy = int(sft[SF.ON_LOSS])
            for j in range(n):
                if j != i and policy == 0:
                    _old_force_land(cs, j, PH_LAND)
                elif j != i and policy == 1 and int(cs[j, CS.FORCE]) < 0:
                    cs[j, CS.FORCE] = PH_HOLD
        if now & (1 << 1):
            _old_force_land(cs, i, PH_LANDED if sft[SF.KILL] > 0.5 else PH_LAND)
        if now & (1 << 0):
            _old_force_land(cs, i, PH_LAND)
        if now & (1 << 2):
            for j in range(n):
                _old_force_land(cs, j, PH_LAND)


_PHASES = (PH_TAKEOFF, PH_JOIN, PH_FORMATION, PH_LAND, PH_HOLD, PH_LANDED)
_FORCES = (-1.0, float(PH_LAND), float(PH_LANDED), float(PH_HOLD))


@st.composite
def _random_state(draw, judged: bool):
    """A controller state of 1-5 vehicles (phases, forced phases, positions, mocap ages
    around the thresholds) and a safety row (on_loss, exit action); with ``judged`` False,
    also random rule bits on the vehicles not landed (combinations judge never makes)."""
    n = draw(st.integers(1, 5))
    sf = pack_safety(
        with_overrides(
            PAPER,
            {
                "safety.on_loss": draw(st.sampled_from(["land", "hold", "continue"])),
                "arena.exit_action": draw(st.sampled_from(["land", "kill"])),
                "safety.in_simulation": "act",
            },
        )
    )
    cs = np.zeros((n, CS.SIZE))
    coord = st.one_of(st.floats(-2.8, 2.8), st.floats(-0.4, 0.4))
    for i in range(n):
        cs[i, CS.PHASE] = draw(st.sampled_from((PH_ARMED, *_PHASES) if i == 0 else _PHASES))
        cs[i, CS.FORCE] = draw(st.sampled_from(_FORCES))
        cs[i, CS.MTIME] = 10.0 - draw(st.sampled_from([0.0, 0.05, 0.2]))
        cs[i, CS.OWN + CH.P : CS.OWN + CH.P + 3] = (draw(coord), draw(coord), draw(st.floats(0.0, 2.9)))
        if not judged and int(cs[i, CS.PHASE]) != PH_LANDED:
            cs[i, CS.SAFETY_NOW] = draw(st.integers(0, 15))
    return cs, sf


@settings(max_examples=400, deadline=None, derandomize=True)
@given(_random_state(judged=True))
def test_acting_on_the_decisions_forces_the_phases_the_old_act_forced(state):
    cs, sf = state
    _, holds = judge(cs, _t(sf), 10.0)
    assert int(cs[:, CS.SAFETY_NOW].astype(np.int64).max(initial=0)) & STATION_ONLY_BITS == 0
    if not holds:
        return
    old, new = cs.copy(), cs.copy()
    _old_act(old, _t(sf))
    actions, causes, sources = decisions(new, _t(sf), 0)
    act(new, actions)
    assert np.array_equal(new, old)
    changed = new[:, CS.FORCE] != cs[:, CS.FORCE]
    assert np.array_equal(actions != ACT_NONE, changed)  # an action where, and only where, it changes
    assert ((causes >= 0) == changed).all() and ((sources >= 0) == changed).all()
    # the station's decide, on the same inputs, decides the same
    z = np.zeros(cs.shape[0])
    got = decide(cs.copy(), _t(sf), 10.0, 10.0 - cs[:, CS.MTIME], z, z, z, 0)
    assert np.array_equal(got[0], actions) and np.array_equal(got[1], causes)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(_random_state(judged=False))
def test_acting_on_any_bits_forces_the_phases_the_old_act_forced(state):
    cs, sf = state
    old, new = cs.copy(), cs.copy()
    _old_act(old, _t(sf))
    actions, _, _ = decisions(new, _t(sf), 0)
    act(new, actions)
    assert np.array_equal(new[:, CS.FORCE], old[:, CS.FORCE])


def test_a_simulation_never_holds_the_stations_rules():
    """The simulator supplies no link, no estimator and no operator: the station's rules never
    hold there, even acting on the others (mocap drop-outs, crossing references)."""
    base = load_scenario("square")
    sc = variant_scenario(base, next(v for v in variant_table(base) if v.name == "paper-geometry"))
    sc = with_overrides(
        sc,
        {"safety.in_simulation": "act", "mocap.dropout_rate_per_s": 1.0, "mocap.dropout_mean_s": 0.25},
    )
    res = simulate(sc, seed=3)
    fired = {value for _, _, what, value in res.log.events if what == "safety"}
    assert fired and fired <= set(SIMULATED_RULE_NAMES)
    assert not (res.world.cs[:, CS.SAFETY].astype(np.int64) & STATION_ONLY_BITS).any()
