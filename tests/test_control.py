import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.ground.control import (
    CP,
    PL,
    SMC_OFF,
    SMC_SAT,
    SMC_SIGN,
    SMC_SMOOTH,
    acceleration_to_attitude,
    position_control,
    switching,
)
from formflight.vehicle.dynamics import quat_body_z, quat_to_euler

G = 9.794


def params(kw=None):
    cp = np.zeros((1, CP.SIZE))
    cp[0, CP.KP], cp[0, CP.KD], cp[0, CP.KI], cp[0, CP.ILIM] = 6.25, 5.0, 0.5, 1.0
    cp[0, CP.C], cp[0, CP.K], cp[0, CP.DELTA], cp[0, CP.SMC] = 2.5, 0.5, 0.3, SMC_SMOOTH
    cp[0, CP.G] = G
    for k, v in (kw or {}).items():
        cp[0, k] = v
    return cp


@settings(max_examples=200, deadline=None)
@given(st.floats(-100, 100), st.floats(0.01, 5))
def test_switching_functions_are_bounded_and_odd(sigma, delta):
    for mode in (SMC_SMOOTH, SMC_SAT, SMC_SIGN):
        f = switching(mode, sigma, delta)
        assert -1.0 <= f <= 1.0
        assert math.isclose(switching(mode, -sigma, delta), -f, abs_tol=1e-15)
        if sigma != 0:
            assert math.copysign(1, f) == math.copysign(1, sigma) or f == 0
    assert switching(SMC_OFF, sigma, delta) == 0.0


def test_smooth_switching_limits():
    # near 0 it acts like a gain 1/delta, far away it tends to sign
    assert math.isclose(switching(SMC_SMOOTH, 1e-6, 0.3) / 1e-6, 1 / 0.3, rel_tol=1e-4)
    assert switching(SMC_SMOOTH, 1e3, 0.3) > 0.999
    assert switching(SMC_SAT, 0.1, 0.3) == 0.1 / 0.3


def test_pd_law_on_a_step_matches_eq11():
    cp = params({CP.KI: 0.0})
    mem = np.zeros((1, PL.SIZE))
    ax, ay, az, _, _ = position_control(
        mem, 0, 0, cp, 0.005, 0.1, 0, 0, 0.2, 0, 0, 0, 0, 0, 0, 0, 0, 0.3, 0, 0, False, True
    )
    assert math.isclose(ax, 0.3 - 6.25 * 0.1 - 5.0 * 0.2)


def test_sliding_term_adds_minus_k_f_sigma():
    cp = params({CP.KI: 0.0})
    mem = np.zeros((1, PL.SIZE))
    base = position_control(mem, 0, 0, cp, 0.005, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, False, True)
    mem[:] = 0
    smc = position_control(mem, 0, 0, cp, 0.005, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, True, True)
    sigma = 0.0 + 2.5 * 0.1
    assert math.isclose(smc[0] - base[0], -0.5 * sigma / (sigma + 0.3))
    assert math.isclose(smc[3], sigma)


def test_integral_is_clamped():
    cp = params()
    mem = np.zeros((1, PL.SIZE))
    for _ in range(100000):
        ax = position_control(
            mem, 0, 0, cp, 0.005, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, False, True
        )[0]
    assert math.isclose(ax, -6.25 - 1.0)  # Kp e + the clamp |Ki int e| = 1 m/s^2


def test_damping_term_kdp_differences_the_error():
    cp = params({CP.KI: 0.0, CP.KDP: 1.0, CP.KP: 0.0, CP.KD: 0.0})
    mem = np.zeros((1, PL.SIZE))
    position_control(mem, 0, 0, cp, 0.01, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, False, True)
    ax = position_control(mem, 0, 0, cp, 0.01, 0.01, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, False, True)[0]
    assert math.isclose(ax, -1.0)  # -Kdp * (0.01 - 0) / 0.01


def test_hover_command_is_level_with_mg():
    qw, qx, qy, qz, thrust, *_ = acceleration_to_attitude(0, 0, 0, 0.0, 0.79, G, math.radians(25), -5, 5)
    assert np.allclose((qw, qx, qy, qz), (1, 0, 0, 0)) and math.isclose(thrust, 0.79 * G)


@settings(max_examples=200, deadline=None)
@given(st.floats(-8, 8), st.floats(-8, 8), st.floats(-3, 3), st.floats(-3.1, 3.1))
def test_attitude_mapping_thrust_vector_and_tilt_limit(ax, ay, az, yaw):
    tilt = math.radians(25)
    qw, qx, qy, qz, thrust, lax, lay, laz = acceleration_to_attitude(ax, ay, az, yaw, 0.79, G, tilt, -5, 5)
    bz = np.array(quat_body_z(qw, qx, qy, qz))
    f = np.array([lax, lay, G + laz]) * 0.79
    assert np.allclose(bz * thrust, f, atol=1e-9)  # thrust along a + g e_z
    assert math.acos(min(1.0, bz[2])) <= tilt + 1e-9
    assert math.isclose(quat_to_euler(qw, qx, qy, qz)[2], yaw, abs_tol=1e-6)


def test_small_angle_mapping_matches_corrected_eq7_8():
    # yaw 0: theta = a_x / g, phi = -a_y / g (eq 8 corrected: y'' = -phi g)
    a = 0.05
    q = acceleration_to_attitude(a, 0, 0, 0.0, 1, G, 1.0, -5, 5)[:4]
    phi, theta, _ = quat_to_euler(*q)
    assert math.isclose(theta, a / G, rel_tol=1e-3) and abs(phi) < 1e-9
    q = acceleration_to_attitude(0, a, 0, 0.0, 1, G, 1.0, -5, 5)[:4]
    phi, theta, _ = quat_to_euler(*q)
    assert math.isclose(phi, -a / G, rel_tol=1e-3) and abs(theta) < 1e-6
