"""The simulated lab's firmware parts (formflight.worlds.sitl.firmware, .px4, .ardupilot,
.vehicle): the onboard position loop in closed form, and the parameters each firmware flies
by. The flights themselves are in tests/test_sitl.py and tests/test_station.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formflight.interfaces.link import tuning
from formflight.scenario import load_scenario
from formflight.worlds.sitl import SitlLab
from formflight.worlds.sitl.ardupilot import ArduPilot
from formflight.worlds.sitl.px4 import Px4
from formflight.worlds.sitl.vehicle import PositionLoop

G = 9.794


def fly_axis(loop: PositionLoop, axis: int, target: float, t_end: float, push: float = 0.0) -> np.ndarray:
    """A point mass under the loop's acceleration command (plus a constant ``push``
    [m/s^2]) toward ``target`` on one axis, from rest at 0: its positions every 1 ms."""
    p, v = np.zeros(3), np.zeros(3)
    r = np.zeros(3)
    r[axis] = target
    out = []
    dt = 0.001
    for _ in range(int(t_end / dt)):
        a = np.array(loop.acceleration(p, v, r, np.zeros(3), np.zeros(3), dt, True))
        a[axis] += push
        v += a * dt
        p += v * dt
        out.append(p[axis])
    return np.array(out)


def px4_loop(**params: float) -> PositionLoop:
    xy, z, tilt = Px4.cascade_gains({**Px4.onboard_defaults, **params})
    return PositionLoop((xy[0], xy[0], z[0]), (xy[1], xy[1], z[1]), (xy[2], xy[2], z[2]), tilt, -G, G)


def test_the_cascade_closes_a_step_without_overshoot():
    """PX4's vertical gains (MPC_Z_P 1, MPC_Z_VEL_P_ACC 4, MPC_Z_VEL_I_ACC 2): the closed
    loop (4 s + 2) / (s^3 + 4 s^2 + 6 s + 2) has no overshoot and settles to the target."""
    z = fly_axis(px4_loop(), 2, 1.0, 12.0)
    assert z.max() <= 1.0 + 1e-3
    assert abs(z[-1] - 1.0) < 0.01
    # about 3 s to within 3 %: the slow real pole at -0.47 1/s
    assert 2.0 < np.argmax(z > 0.97) * 0.001 < 4.5


def test_the_velocity_integral_removes_a_constant_push():
    x = fly_axis(px4_loop(), 0, 0.5, 40.0, push=0.5)
    assert abs(x[-1] - 0.5) < 0.005


def test_without_the_integral_a_push_leaves_the_offset_of_the_proportional_loops():
    """Velocity I = 0: the steady offset is push / (k_pos k_vel)."""
    x = fly_axis(px4_loop(MPC_XY_VEL_I_ACC=0.0), 0, 0.0, 40.0, push=0.5)
    assert math.isclose(x[-1], 0.5 / (0.95 * 1.8), rel_tol=1e-3)


@pytest.fixture(params=["px4", "ardupilot"])
def lab(request):
    lb = SitlLab(
        load_scenario("paper"), base_port=0, mocap_port=0, dialect=request.param, estimator="onboard"
    )
    yield lb
    lb.close()


def test_each_firmware_flies_its_own_onboard_parameters(lab):
    v = lab.vehicles[0]
    loop = v.loop
    if lab.dialect == "px4":
        assert (
            loop.k_pos == (0.95, 0.95, 1.0)
            and loop.k_vel == (1.8, 1.8, 4.0)
            and loop.k_vel_i == (0.4, 0.4, 2.0)
        )
        assert math.isclose(loop.tilt_rad, math.radians(45.0))
        thr_min = 0.12
    else:
        assert (
            loop.k_pos == (1.0, 1.0, 1.0)
            and loop.k_vel == (2.0, 2.0, 5.0)
            and loop.k_vel_i == (1.0, 1.0, 0.0)
        )
        assert math.isclose(loop.tilt_rad, math.radians(30.0))  # ANGLE_MAX 3000 cdeg
        thr_min = 0.15
    g = float(lab.sc.vehicle.gravity_m_s2)
    mass = float(lab.sc.vehicle.mass_kg)
    hover = float(lab.hover_true[0])
    assert math.isclose(loop.az_min, g * (thr_min / hover - 1.0))
    assert math.isclose(loop.az_max, lab.fmax_total[0] / mass - g)
    # the station's gains are not the onboard loop's
    assert loop.k_vel[0] != lab.sc.control.kd


def test_onboard_parameters_are_the_vehicles_and_can_be_set(lab):
    own = Px4.onboard_defaults if lab.dialect == "px4" else ArduPilot.onboard_defaults
    v = lab.vehicles[0]
    assert set(own) <= set(v.params) and set(tuning.PARAMS[lab.dialect]) <= set(v.params)
    # what the station reads stays in the link's tables; the emulator's own are not there
    assert not set(own) & set(tuning.DEFAULTS[lab.dialect])
    name = "MPC_XY_P" if lab.dialect == "px4" else "PSC_POSXY_P"
    lb2 = SitlLab(
        load_scenario("paper"),
        base_port=0,
        mocap_port=0,
        dialect=lab.dialect,
        estimator="onboard",
        params={name: 0.5},
    )
    try:
        assert lb2.vehicles[0].loop.k_pos[:2] == (0.5, 0.5)
    finally:
        lb2.close()


def test_a_dialect_must_supply_every_hook():
    from formflight.worlds.sitl.firmware import Firmware

    class Half(Firmware):
        dialect = "half"

    with pytest.raises(TypeError, match="abstract"):
        Half(None)  # type: ignore[arg-type]
    assert not Px4.__abstractmethods__ and not ArduPilot.__abstractmethods__


def test_ardupilot_reports_its_learned_hover_throttle():
    lb = SitlLab(load_scenario("paper"), base_port=0, mocap_port=0, dialect="ardupilot", hover_throttle=0.42)
    try:
        assert lb.vehicles[0].params["MOT_THST_HOVER"] == 0.42
    finally:
        lb.close()


def test_the_mission_mode_flies_the_scenarios_path_in_flight_only(lab):
    # an external leader's mission (PX4 AUTO.MISSION, main 4 sub 4; ArduCopter AUTO, 3):
    # refused on the floor, accepted in flight, reported in the heartbeat, and flown as the
    # scenario's path from the moment it was entered
    from formflight.ground.trajectory import plan
    from formflight.interfaces.link.mavlink import APM_AUTO, PX4_AUTO, PX4_AUTO_MISSION, PX4_SUB_MISSION
    from formflight.vehicle.dynamics import X
    from formflight.worlds.sitl.vehicle import MODE_MISSION

    fw, v = lab.firmware, lab.vehicles[0]
    want, sub, custom = (
        (PX4_AUTO, PX4_SUB_MISSION, PX4_AUTO_MISSION) if lab.dialect == "px4" else (APM_AUTO, 0, APM_AUTO)
    )
    v.armed = True
    assert fw.set_mode(v, want, 10.0, sub) is False  # on the floor
    lab.x[0, X.GROUND], lab.x[0, X.P + 2] = 0.0, 1.0
    assert fw.set_mode(v, want, 10.0, sub) is True and v.mode == MODE_MISSION
    assert fw.heartbeat_mode(v)[0] == custom
    fw.onboard(v, 13.0, 0.002)
    assert np.allclose(v.target, plan(lab.st.tp, 3.0)[:3])  # 3 s into the mission


# ---- the emulator against the real firmwares' recorded traces -----------------------------
def _trace(name: str) -> list[dict]:
    import csv
    from pathlib import Path

    with (Path(__file__).parent / "data" / "firmware" / name).open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("fw", [Px4, ArduPilot])
def test_the_emulator_encodes_parameters_as_the_firmware_did(fw):
    """PARAM_VALUE as PX4 and ArduCopter's SITL builds sent it (tests/data/firmware/
    param_values.csv): the same type and the same four bytes from the emulator."""
    from formflight.interfaces.link import params

    rows = [r for r in _trace("param_values.csv") if r["firmware"] == fw.dialect]
    read = set(fw.param_types) | {"MPC_THR_HOVER", "MC_ROLL_P", "MOT_THST_HOVER", "ATC_ANG_RLL_P"}
    checked = [r for r in rows if r["name"] in read]
    assert len(checked) >= 4, [r["name"] for r in rows]
    for r in checked:
        typ = fw.param_types.get(r["name"], params.REAL32)
        assert typ == int(r["param_type"]), r
        assert params.raw_hex(params.encode(float(r["value"]), typ, fw.bytewise)) == r["raw_hex"], r
    assert params.bytewise_from_capabilities(fw.capabilities, not fw.bytewise) == fw.bytewise


@pytest.mark.parametrize("fw", [Px4, ArduPilot])
def test_the_emulated_land_detector_takes_as_long_as_the_firmwares(fw):
    """From the floor contact to EXTENDED_SYS_STATE ON_GROUND, as measured on each firmware
    when the station hands a landing to its LAND (tests/data/firmware/land.csv): the
    emulator's land detector within the spread of the measurements and 0.5 s."""
    got = [float(r["on_ground_after_contact_s"]) for r in _trace("land.csv")
           if r["firmware"] == fw.dialect and r["on_ground_after_contact_s"]]  # fmt: skip
    assert len(got) >= 2
    assert min(got) - 0.5 <= fw.land_detect_s <= max(got) + 0.5, (fw.land_detect_s, got)
