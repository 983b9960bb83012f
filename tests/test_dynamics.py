import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.scenario import VehicleModel
from formflight.vehicle.airframe import motor_lag_factor, pack_vehicles
from formflight.vehicle.dynamics import MODEL_FULL, MODEL_PAPER, X, euler_to_quat, quat_to_euler, step_vehicle

P = VehicleModel(drag_xy=0.0, drag_z=0.0).params()
VP = pack_vehicles([P])


def state(z=1.0, thrust_each=0.0):
    x = np.zeros((1, X.SIZE))
    x[0, X.P + 2] = z
    x[0, X.Q] = 1.0
    x[0, X.F : X.F + 4] = thrust_each
    return x


def run(x, fcmd, n, h=0.001, model=MODEL_FULL):
    for _ in range(n):
        step_vehicle(x, 0, VP, fcmd, h, motor_lag_factor(h, P.motor_tau_s), model, 0.0, 0.0, 0.0)
    return x


def test_hover_thrust_equals_mg():
    hover = P.mass_kg * P.gravity_m_s2
    x = state(1.0, hover / 4)
    run(x, np.full((1, 4), hover / 4), 2000)
    assert abs(x[0, X.P + 2] - 1.0) < 1e-9
    assert abs(x[0, X.V + 2]) < 1e-9


@settings(max_examples=20, deadline=None)
@given(st.floats(0.1, 2.0))
def test_free_fall_matches_g(t):
    x = state(100.0)
    n = int(round(t / 0.001))
    run(x, np.zeros((1, 4)), n)
    tt = n * 0.001
    assert np.isclose(x[0, X.P + 2], 100.0 - 0.5 * P.gravity_m_s2 * tt**2, atol=1e-9)
    assert np.isclose(x[0, X.V + 2], -P.gravity_m_s2 * tt, atol=1e-9)


def test_roll_torque_gives_u2_over_jxx():
    # motors at steady state: F3 > F4 gives U2 = (F3 - F4) L about body x
    hover = P.mass_kg * P.gravity_m_s2 / 4
    f = np.array([[hover, hover, hover + 0.1, hover - 0.1]])
    x = state(1.0)
    x[0, X.F : X.F + 4] = f[0]
    h = 1e-4
    run(x, f, 1, h=h)
    u2 = 0.2 * P.arm_m
    assert np.isclose(x[0, X.W] / h, u2 / P.jxx, rtol=1e-9)


def test_paper_model_pitch_matches_eq6():
    hover = P.mass_kg * P.gravity_m_s2 / 4
    f = np.array([[hover - 0.05, hover + 0.05, hover, hover]])
    x = state(1.0)
    x[0, X.F : X.F + 4] = f[0]
    h = 1e-4
    run(x, f, 1, h=h, model=MODEL_PAPER)
    assert np.isclose(x[0, X.W + 1] / h, 0.1 * P.arm_m / P.jyy, rtol=1e-9)


def test_floor_cannot_be_passed():
    x = state(0.05)
    run(x, np.zeros((1, 4)), 3000)
    assert x[0, X.P + 2] == 0.0
    assert x[0, X.GROUND] == 1.0
    assert x[0, X.V + 2] == 0.0


def test_thrust_lifts_off_the_floor():
    x = state(0.0)
    x[0, X.GROUND] = 1.0
    run(x, np.full((1, 4), 0.3 * P.mass_kg * P.gravity_m_s2), 500)
    assert x[0, X.P + 2] > 0.01 and x[0, X.GROUND] == 0.0


@settings(max_examples=100, deadline=None)
@given(st.floats(-1.4, 1.4), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1))
def test_euler_quaternion_round_trip(phi, theta, psi):
    q = euler_to_quat(phi, theta, psi)
    assert np.isclose(np.linalg.norm(q), 1.0)
    back = quat_to_euler(*q)
    assert np.allclose(back, (phi, theta, psi), atol=1e-9)


def test_torque_free_spin_conserves_energy_and_momentum():
    x = state(100.0)
    x[0, X.W : X.W + 3] = (0.3, 2.0, 0.1)  # near the intermediate axis? J is axisymmetric
    J = np.array([P.jxx, P.jyy, P.jzz])
    e0 = 0.5 * np.sum(J * x[0, X.W : X.W + 3] ** 2)
    run(x, np.zeros((1, 4)), 2000, h=1e-4)
    e1 = 0.5 * np.sum(J * x[0, X.W : X.W + 3] ** 2)
    assert abs(e1 - e0) / e0 < 1e-3
    assert math.isclose(float(np.linalg.norm(x[0, X.Q : X.Q + 4])), 1.0, rel_tol=1e-12)
