"""The safety rules (formflight.ground.safety): closed-form cases, a property test of the fence,
the simulator's count and act modes, and the one margin rule of a scenario."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.events import EV_SAFETY, EVR
from formflight.ground.estimation import CH
from formflight.ground.mission import CS, PH_FORMATION, PH_HOLD, PH_LAND, PH_LANDED
from formflight.ground.safety import (
    ACT_KILL,
    ACT_LAND,
    ACT_NONE,
    RULE_ARENA,
    RULE_GEOFENCE,
    RULE_MOCAP_LOST,
    RULE_NAMES,
    RULE_SEPARATION,
    SF,
    act,
    fence_rule,
    judge,
    log_onsets,
    mocap_lost,
    safety_params,
    separation_rule,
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
        act(cs, sft)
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
