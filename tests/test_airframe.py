import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.scenario import VehicleModel
from formflight.vehicle.airframe import VP, allocate, mix, motor_lag_factor, pack_vehicles

P = VehicleModel().params()
L, KM = P.arm_m, P.yaw_moment_m
FMAX = P.max_motor_thrust_n
FMIN = P.min_thrust_frac * FMAX


def test_table_one_defaults():
    assert (P.mass_kg, P.gravity_m_s2, P.arm_m) == (0.79, 9.794, 0.150)
    assert (P.jxx, P.jyy, P.jzz) == (0.0031, 0.0031, 0.00609)
    assert np.isclose(pack_vehicles([P])[0, VP.FMAX] * 4, 2.0 * 0.79 * 9.794)


def test_mix_matches_eq5():
    u1, u2, u3, u4 = mix(1.0, 2.0, 3.0, 4.0, L, KM)
    assert u1 == 10.0
    assert np.isclose(u2, (3.0 - 4.0) * L)
    assert np.isclose(u3, (2.0 - 1.0) * L)
    assert np.isclose(u4, KM * (3.0 - 1.0 + 4.0 - 2.0))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(FMIN + 0.01, FMAX - 0.01), min_size=4, max_size=4))
def test_allocate_inverts_mix_when_feasible(f):
    u = mix(*f, L, KM)
    back = allocate(*u, L, KM, FMIN, FMAX)
    assert np.allclose(back, f, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 40), st.floats(-2, 2), st.floats(-2, 2), st.floats(-0.5, 0.5))
def test_allocate_respects_limits_and_keeps_attitude_priority(u1, u2, u3, u4):
    f = allocate(u1, u2, u3, u4, L, KM, FMIN, FMAX)
    assert all(FMIN - 1e-12 <= v <= FMAX + 1e-12 for v in f)
    # roll/pitch torque keeps its sign whenever requested
    _, r2, r3, _ = mix(*f, L, KM)
    if abs(u2) > 1e-6:
        assert np.sign(r2) == np.sign(u2) or abs(r2) < 1e-9
    if abs(u3) > 1e-6:
        assert np.sign(r3) == np.sign(u3) or abs(r3) < 1e-9


def test_motor_lag_step_response():
    tau, h = 0.02, 0.001
    a = motor_lag_factor(h, tau)
    f = 0.0
    for _ in range(int(round(tau / h))):
        f += a * (1.0 - f)
    assert np.isclose(f, 1.0 - np.exp(-1.0), atol=1e-12)  # 63.2 % after one time constant
    assert motor_lag_factor(h, 0.0) == 1.0
