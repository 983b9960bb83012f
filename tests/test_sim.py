import numpy as np
import pytest

from formflight.log import LF
from formflight.scenario import load_scenario, with_overrides
from formflight.studies.metrics import compute_metrics
from formflight.worlds.sim import build_world, simulate


def short(sc, **kw):
    base = {"duration_s": 16.0, "settle_s": 4.0}
    base.update(kw)
    return with_overrides(sc, base)


def test_same_seed_same_run_bit_for_bit(paper):
    sc = short(paper)
    a = simulate(sc, seed=7)
    b = simulate(sc, seed=7)
    assert np.array_equal(a.log.data, b.log.data)
    assert compute_metrics(a.log) == compute_metrics(b.log)


def test_different_seeds_different_noise(paper):
    sc = short(paper)
    a = simulate(sc, seed=1).log
    b = simulate(sc, seed=2).log
    assert not np.array_equal(a.field("x_meas"), b.field("x_meas"))
    # yet both fly the same formation
    ma, mb = compute_metrics(a), compute_metrics(b)
    assert abs(ma["formation"]["rms_error_m"] - mb["formation"]["rms_error_m"]) < 0.01


def test_noise_streams_are_independent_of_other_settings(paper):
    w1, _ = build_world(paper, 3)
    w2, _ = build_world(with_overrides(paper, {"link.loss": 0.2, "control.kp": 3.0}), 3)
    assert np.array_equal(w1.mnoise, w2.mnoise) and np.array_equal(w1.mmiss, w2.mmiss)


def test_rates_that_do_not_divide(paper):
    sc = short(
        paper,
        **{
            "rates.physics_hz": 900.0,
            "rates.mocap_hz": 173.0,
            "rates.control_hz": 131.0,
            "rates.autopilot_hz": 333.0,
            "link.rate_hz": 47.0,
            "rates.log_hz": 100.0,
        },
    )
    res = simulate(sc)
    m = compute_metrics(res.log)
    assert m["flight"]["all_landed_disarmed"]
    assert m["formation"]["rms_error_m"] < 0.05
    # log ticks land exactly on their own grid
    assert np.allclose(np.diff(res.log.t), 0.01)


def test_paper_eq6_model_also_flies(paper):
    m = compute_metrics(simulate(short(paper, **{"vehicle.model": "paper"})).log)
    assert m["flight"]["all_landed_disarmed"] and m["formation"]["rms_error_m"] < 0.05


def test_integral_removes_constant_offset(paper):
    sc = short(paper, **{"disturbances.leader.force_n": [0.4, 0.0, 0.0], "duration_s": 30.0})
    m_i = compute_metrics(simulate(sc).log)
    m_no = compute_metrics(simulate(with_overrides(sc, {"control.ki": 0.0})).log)
    # without Ki a 0.4 N push (0.5 m/s^2) leaves an offset of 0.5/Kp = 8 cm
    assert m_no["flight"]["leader_tracking_rms_m"] > 0.05
    assert m_i["flight"]["leader_tracking_rms_m"] < 0.7 * m_no["flight"]["leader_tracking_rms_m"]


def test_gusts_are_applied_and_seeded(paper):
    sc = short(paper, **{"disturbance.gust_rate_per_s": 0.5, "disturbance.gust_peak_n": 1.0})
    w, _ = build_world(sc, 4)
    assert np.isfinite(w.gusts[:, :, 0]).sum() > 0
    calm = compute_metrics(simulate(short(paper), seed=4).log)
    gusty = compute_metrics(simulate(sc, seed=4).log)
    assert gusty["flight"]["leader_tracking_rms_m"] > calm["flight"]["leader_tracking_rms_m"]


def test_mocap_latency_delays_measurements(paper):
    sc = short(paper, **{"mocap.latency_s": 0.05, "mocap.noise_m": 0.0, "mocap.dropout_rate_per_s": 0.0})
    log = simulate(sc).log
    k = 0  # leader; during formation the measured x lags the true x by about 50 ms
    sel = (log.t > 15) & (log.t < 20)
    x, xm, vx = log.field("x", k)[sel], log.field("x_meas", k)[sel], log.field("vx", k)[sel]
    lag = np.median((x - xm)[np.abs(vx) > 0.2] / vx[np.abs(vx) > 0.2])
    assert 0.04 < lag < 0.065


def test_phases_in_order_and_landed(paper_run):
    res, m = paper_run
    phases = [e[3] for e in res.log.events if e[2] == "phase" and e[1] == "leader"]
    assert phases == ["armed", "takeoff", "join", "formation", "land", "landed"]
    assert m["flight"]["all_landed_disarmed"]
    z = res.log.field("z")
    assert z.min() >= 0.0  # never below the floor


def test_link_loss_failsafe_lands_the_vehicles(paper):
    # every packet after take-off is lost: the autopilot's own failsafe must bring it down
    sc = short(paper, **{"link.loss": 0.0})
    from formflight.worlds import sim as simmod

    world, info = simmod.build_world(sc, 1)
    k_cut = int(6.0 * sc.link.rate_hz)
    world.lloss[k_cut:, :] = 1
    world.advance(info.t_end)
    n = int(world.clock[simmod.CLK.NLOG])
    ev = simmod.events_of(world, info.names)
    assert any(e[2] == "link_failsafe" for e in ev)
    assert np.all(world.log[n - 1, :, LF["armed"]] == 0.0)
    assert np.all(world.log[n - 1, :, LF["z"]] == 0.0)


def test_leaving_the_arena_is_reported(paper):
    sc = short(
        paper,
        **{"disturbances.leader.force_n": [3.0, 0.0, 0.0], "control.ki": 0.0, "control.tilt_max_deg": 5.0},
    )
    m = compute_metrics(simulate(sc).log)
    assert "leader" in m["flight"]["left_arena"]


@pytest.mark.parametrize("name", ["three_followers", "square"])
def test_other_shipped_scenarios_fly(name):
    sc = load_scenario(name) if name == "square" else short(load_scenario(name))
    m = compute_metrics(simulate(sc).log)
    assert m["flight"]["all_landed_disarmed"]
    assert m["formation"]["min_separation_m"] >= sc.formation.min_separation_m
    assert m["formation"]["rms_error_m"] < 0.05


def test_touchdown_is_slow_on_every_vehicle():
    """The landing ends with a constant slow descent: every vehicle touches the floor at
    about LAND_FINAL_SPEED_M_S (0.15 m/s), well under 0.3 m/s, and is then disarmed."""
    from formflight.ground.mission import LAND_FINAL_SPEED_M_S, PH_LAND

    res = simulate(load_scenario("three_followers"), seed=2)
    log = res.log
    for i, name in enumerate(log.names):
        z, vz, ph = (log.data[:, i, LF[k]] for k in ("z", "vz", "phase"))
        land = int(np.argmax(ph == PH_LAND))
        k = land + int(np.argmax(z[land:] < 0.005))  # first sample on the floor
        assert k > land, name
        assert abs(vz[k - 1]) < 0.3 and abs(vz[k - 1]) == pytest.approx(LAND_FINAL_SPEED_M_S, abs=0.05), name
        assert np.abs(vz[land:k]).max() < 1.0  # the first part of the descent is brisk, not a drop
    assert compute_metrics(log)["flight"]["all_landed_disarmed"]


def test_wedge_switch_flies_each_shape_on_schedule():
    sc = load_scenario("wedge_switch")
    res = simulate(sc)
    log, t_form = res.log, res.info.t_form
    m = compute_metrics(log)
    assert m["flight"]["all_landed_disarmed"]
    assert m["formation"]["rms_error_m"] < 0.03 and m["formation"]["max_error_m"] < 0.08
    assert m["formation"]["min_separation_m"] > 0.7  # planned 0.85 at the closest
    assert m["safety"]["onsets"] == 0
    tables = sc.shape_tables()
    # well after each change the reference in use is the leader's measured position plus the
    # new shape's offset (world frame), to the reference filter's lag
    for tau, entry in ((15.0, 0), (32.0, 1), (55.0, 2)):
        k = int(np.searchsorted(log.t, t_form + tau))
        lead = log.data[k, 0, LF["x_meas"] : LF["y_meas"] + 1]
        for f in range(4):
            ref = log.data[k, f + 1, LF["x_ref"] : LF["y_ref"] + 1]
            assert np.allclose(ref - lead, tables[f][entry, 2:], atol=0.02), (tau, f)


def test_external_leader_followers_fly_on_the_estimated_motion():
    sc = load_scenario("external_leader")
    res = simulate(sc)
    m = compute_metrics(res.log)
    assert m["flight"]["all_landed_disarmed"] and res.log.meta["leader_external"]
    assert m["formation"]["rms_error_m"] < 0.02
    # without a feed-forward (all the plan-free alternatives but the estimate) it is worse
    none = compute_metrics(simulate(with_overrides(sc, {"control.feedforward": "none"})).log)
    assert none["formation"]["rms_error_m"] > 1.5 * m["formation"]["rms_error_m"]
    # the followers' feed-forward is live: the estimated leader acceleration, not zero
    mask = (res.log.t > res.info.t_form + 5) & (res.log.t < res.info.t_land - 5)
    aff = res.log.data[mask, 1, LF["ax_ff"] : LF["ay_ff"] + 1]
    assert np.sqrt(np.mean(np.sum(aff**2, axis=1))) > 0.05
