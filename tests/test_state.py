"""formflight.worlds.state: the one constructor of a run's state, for all three worlds."""

from __future__ import annotations

import math

import numpy as np

from formflight.events import EVR
from formflight.ground.mission import CS, PH_PREFLIGHT
from formflight.interfaces.link.simulated import LC, LR
from formflight.scenario import load_scenario, with_overrides
from formflight.vehicle.autopilot import SP
from formflight.vehicle.dynamics import X
from formflight.worlds.packing import setup
from formflight.worlds.sim import build_world
from formflight.worlds.state import CLK, GP, GU, new_state, no_gusts, world_params


def test_the_state_starts_at_rest_on_the_pads_disarmed():
    sc = with_overrides(load_scenario("three_followers"), {"control.yaw_deg": 90.0})
    st = setup(sc)
    s = new_state(st, events=32, link_ring=5)
    n = len(st.names)
    assert s.x.shape == (n, X.SIZE) and s.cs.shape == (n, CS.SIZE) and s.sp.shape == (n, SP.SIZE)
    assert (
        s.ev.shape == (32, EVR.SIZE) and s.lring.shape == (n, 5, LR.SIZE) and s.lcount.shape == (n, LC.SIZE)
    )
    assert s.clock.shape == (CLK.SIZE,) and s.clock.dtype == np.int64 and s.evn[0] == 0
    np.testing.assert_array_equal(s.x[:, X.P : X.P + 2], st.pads)
    assert np.all(s.x[:, X.P + 2] == 0.0) and np.all(s.x[:, X.GROUND] == 1.0)
    # heading 90 deg: q = (cos 45, 0, 0, sin 45)
    np.testing.assert_allclose(s.x[:, X.Q : X.Q + 4], [[math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]] * n)
    assert np.all(s.cs[:, CS.PHASE] == PH_PREFLIGHT) and np.all(s.cs[:, CS.FORCE] == -1.0)
    assert np.all(s.sp[:, SP.ARMED] == 0.0) and np.all(s.sp[:, SP.Q] == 1.0)
    assert s.gusts.shape == (n, 1, GU.SIZE) and np.all(np.isinf(s.gusts[:, :, GU.T0]))


def test_no_gusts_never_start():
    g = no_gusts(2)
    assert np.all(np.isinf(g[:, 0, GU.T0])) and np.all(g[:, 0, GU.F : GU.F + 3] == 0.0)


def test_world_params_pack_the_rates_and_the_model():
    sc = load_scenario("paper")
    st = setup(sc)
    gp = world_params(
        sc, st, mocap_hz=200.0, control_hz=100.0, link_hz=50.0, log_hz=20.0, link_latency_s=0.01
    )
    assert gp[GP.DT] == 1.0 / sc.rates.physics_hz and gp[GP.FA] == sc.rates.autopilot_hz
    assert (gp[GP.FM], gp[GP.FC], gp[GP.FL], gp[GP.FLOG], gp[GP.LLAT]) == (200.0, 100.0, 50.0, 20.0, 0.01)
    assert gp[GP.MODEL] == st.model
    lab = world_params(sc, st)  # the simulated lab: only the vehicles' own rates
    assert lab[GP.FM] == lab[GP.FC] == lab[GP.FL] == lab[GP.FLOG] == 0.0


def test_the_simulator_builds_its_world_from_the_same_state():
    sc = load_scenario("paper")
    world, _ = build_world(sc, seed=3)
    ref = new_state(setup(sc))
    for name in ("x", "cs", "sp", "fcmd", "clock", "tnow"):
        np.testing.assert_array_equal(getattr(world, name), getattr(ref, name), err_msg=name)
