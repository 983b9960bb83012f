import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.interfaces.link.frames import (
    enu_to_ned,
    ned_to_enu,
    quat_enu_to_ned,
    quat_ned_to_enu,
    yaw_enu_to_ned,
)
from formflight.vehicle.dynamics import euler_to_quat, quat_to_euler

f = st.floats(-10, 10)


@settings(max_examples=100, deadline=None)
@given(f, f, f)
def test_vector_round_trip_and_axes(x, y, z):
    assert enu_to_ned((x, y, z)) == (y, x, -z)
    assert np.allclose(ned_to_enu(enu_to_ned((x, y, z))), (x, y, z))


def test_known_quaternions():
    # level, nose along ENU x (east) -> NED yaw 90 deg (east)
    q = quat_enu_to_ned((1, 0, 0, 0))
    assert math.isclose(quat_to_euler(*q)[2], math.pi / 2, abs_tol=1e-12)
    # nose north (ENU yaw 90 deg) -> NED yaw 0
    q = quat_enu_to_ned(euler_to_quat(0, 0, math.pi / 2))
    assert np.allclose(quat_to_euler(*q), (0, 0, 0), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-3.1, 3.1))
def test_quaternion_maps_vectors_consistently(phi, theta, psi):
    q = euler_to_quat(phi, theta, psi)
    qn = quat_enu_to_ned(q)
    assert np.allclose(quat_ned_to_enu(qn), q, atol=1e-12)

    def rot(qq, v):
        w, x, y, z = qq
        r = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        return r @ v

    # body forward (FLU x == FRD x), left (FLU y) == -FRD y, up == -FRD z
    for b_flu, b_frd in (((1, 0, 0), (1, 0, 0)), ((0, 1, 0), (0, -1, 0)), ((0, 0, 1), (0, 0, -1))):
        w_enu = rot(q, np.array(b_flu, float))
        w_ned = rot(qn, np.array(b_frd, float))
        assert np.allclose(enu_to_ned(w_enu), w_ned, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.1, 3.1))
def test_yaw_map_matches_the_quaternion_map_when_level(psi):
    yaw_ned = quat_to_euler(*quat_enu_to_ned(euler_to_quat(0.0, 0.0, psi)))[2]
    assert math.isclose(math.cos(yaw_ned - yaw_enu_to_ned(psi)), 1.0, abs_tol=1e-12)


def test_link_budget_numbers():
    from formflight.interfaces.link.mavlink import link_budget

    need, cap = link_budget(50.0, 30.0, 57600)
    assert cap == 5760.0 and need == 50 * 51 + 30 * 48 + 21
    need100, _ = link_budget(100.0, 0.0, 57600)
    assert need100 > 0.88 * cap  # 100 Hz setpoints alone nearly fill a 57600 radio
    assert link_budget(200.0, 50.0, None)[1] == float("inf")


def test_implausible_mocap_rejected():
    from formflight.interfaces.mocap.plausibility import implausible

    q = np.array([1.0, 0, 0, 0])
    p = np.array([0.5, 0.2, 1.0])
    assert implausible(None, 1.0, p, q, 12.0, 0.005) == ""
    assert "non-finite" in implausible(None, 1.0, np.array([np.nan, 0, 0]), q, 12.0, 0.005)
    assert "absurd" in implausible(None, 1.0, np.array([1e4, 0, 0]), q, 12.0, 0.005)
    assert "quaternion" in implausible(None, 1.0, p, np.array([2.0, 0, 0, 0]), 12.0, 0.005)
    assert "jump" in implausible((0.995, p - [0.3, 0, 0], q), 1.0, p, q, 12.0, 0.005)
    assert implausible((0.995, p - [0.03, 0, 0], q), 1.0, p, q, 12.0, 0.005) == ""


def test_live_status_table_shows_the_vehicle_state():
    from rich.console import Console

    from formflight.worlds.station import VehicleStatus, status_table

    rows = [
        VehicleStatus("leader", "formation", (1.0, 0.0, 1.0), 0.012, 199.0, 52.0, True, 15.8, "ok"),
        VehicleStatus("follower1", "land", (0.0, -1.0, 0.5), 0.2, 0.0, 51.0, True, float("nan"), "lost"),
    ]
    con = Console(record=True, width=140)
    con.print(status_table(12.5, rows))
    text = con.export_text()
    for piece in (
        "leader",
        "formation",
        "+1.00 +0.00 1.00",
        "0.012",
        "199",
        "15.8",
        "follower1",
        "lost",
        "12.5",
    ):
        assert piece in text


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
    st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3),
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
)
def test_mavlink_attitude_angles_round_trip(roll, pitch, yaw):
    from formflight.interfaces.link.frames import euler_to_quat_frd, quat_to_euler_frd

    q = euler_to_quat_frd(roll, pitch, yaw)
    assert math.isclose(sum(c * c for c in q), 1.0, rel_tol=1e-12)
    assert np.allclose(quat_to_euler_frd(q), (roll, pitch, yaw), atol=1e-9)


def test_mavlink_attitude_of_a_known_heading():
    from formflight.interfaces.link.frames import euler_to_quat_frd, quat_ned_to_enu

    # level, nose east (NED yaw +90 deg): in ENU, the body x axis points along +x (yaw 0)
    q_enu = quat_ned_to_enu(euler_to_quat_frd(0.0, 0.0, math.pi / 2))
    assert np.allclose(np.abs(q_enu), (1.0, 0.0, 0.0, 0.0), atol=1e-12)
