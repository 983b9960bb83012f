import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.ground.formation import (
    FLAG_BEARING_HELD,
    FLAG_PAPER_SINGULAR,
    FLAG_RHO_CLIPPED,
    GEOMETRY_ATAN2,
    GEOMETRY_PAPER,
    FollowerSpec,
    check_separation,
    follower_reference,
    follower_reference_derivatives,
    formation_errors,
    wrap_angle,
)

bearing = st.floats(-math.pi, math.pi)
alpha = st.floats(-math.pi, math.pi)


@settings(max_examples=300, deadline=None)
@given(bearing, alpha, st.floats(0.3, 1.5), st.floats(0.3, 1.5))
def test_eq14_prime_invariants(theta, a, r_l, d_fc):
    d_lf = r_l + d_fc
    xl, yl = r_l * math.cos(theta), r_l * math.sin(theta)
    xf, yf, _, flags = follower_reference(xl, yl, a, d_lf, GEOMETRY_ATAN2, 0.2, 10.0, 0.0)
    assert flags == 0
    assert math.isclose(math.hypot(xf, yf) + r_l, d_lf, rel_tol=1e-12)  # |p_F| + |p_L| = D_LF
    diff = wrap_angle(math.atan2(yl, xl) - math.atan2(yf, xf))
    assert abs(wrap_angle(diff - a)) < 1e-9  # bearing difference = alpha


@settings(max_examples=300, deadline=None)
@given(bearing, alpha, st.floats(0.3, 1.5))
def test_printed_eq14_is_sign_cos_times_eq14_prime(theta, a, r_l):
    d_lf = r_l + 1.0
    xl, yl = r_l * math.cos(theta), r_l * math.sin(theta)
    beta = theta - a
    if abs(math.cos(beta)) < 1e-6 or abs(xl) < 1e-9:
        return  # the printed form's singular set
    xp, yp, _, _ = follower_reference(xl, yl, a, d_lf, GEOMETRY_PAPER, 0.0, 10.0, 0.0)
    xf, yf, _, _ = follower_reference(xl, yl, a, d_lf, GEOMETRY_ATAN2, 0.0, 10.0, 0.0)
    s = math.copysign(1.0, math.cos(beta))
    assert math.isclose(xp, s * xf, abs_tol=1e-9) and math.isclose(yp, s * yf, abs_tol=1e-9)


def test_printed_eq14_fails_half_the_orbit_and_collides_at_180():
    thetas = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    wrong = 0
    for th in thetas:
        xl, yl = math.cos(th), math.sin(th)
        xp, yp, _, _ = follower_reference(xl, yl, math.pi / 2, 2.0, GEOMETRY_PAPER, 0, 10, 0)
        xf, yf, _, _ = follower_reference(xl, yl, math.pi / 2, 2.0, GEOMETRY_ATAN2, 0, 10, 0)
        wrong += math.hypot(xp - xf, yp - yf) > 1e-6
    assert abs(wrong / len(thetas) - 0.5) < 0.01
    # alpha = 180 deg, D_FC = D_LC: the printed form puts the follower on the leader
    xp, yp, _, _ = follower_reference(0.8, 0.6, math.pi, 2.0, GEOMETRY_PAPER, 0, 10, 0)
    assert math.hypot(xp - 0.8, yp - 0.6) < 1e-9


def test_printed_eq14_nan_at_origin_is_flagged():
    xf, yf, _, flags = follower_reference(0.0, 0.0, 0.3, 2.0, GEOMETRY_PAPER, 0, 10, 0)
    assert math.isnan(xf) and flags & FLAG_PAPER_SINGULAR


def test_guard_near_centre_holds_bearing():
    xf, yf, b, flags = follower_reference(0.01, 0.0, 0.0, 2.0, GEOMETRY_ATAN2, 0.2, 3.0, 1.0)
    assert flags & FLAG_BEARING_HELD
    assert math.isclose(math.atan2(yf, xf), 1.0) and math.isfinite(xf)


def test_guard_leader_outside_d_lf_clips_rho():
    xf, yf, _, flags = follower_reference(2.5, 0.0, math.pi / 2, 2.0, GEOMETRY_ATAN2, 0.2, 3.0, 0.0)
    assert flags & FLAG_RHO_CLIPPED
    assert math.isclose(math.hypot(xf, yf), 0.2)


def test_centripetal_feedforward_on_circle():
    w, r = 0.5, 1.0
    th = 0.7
    p = (r * math.cos(th), r * math.sin(th))
    v = (-r * w * math.sin(th), r * w * math.cos(th))
    a = (-r * w * w * math.cos(th), -r * w * w * math.sin(th))
    _, _, ax, ay = follower_reference_derivatives(*p, *v, *a, math.pi / 2, 2.0, GEOMETRY_ATAN2)
    rho = 1.0
    beta = th - math.pi / 2
    assert np.allclose((ax, ay), (-rho * w * w * math.cos(beta), -rho * w * w * math.sin(beta)))


@settings(max_examples=100, deadline=None)
@given(st.floats(0.4, 1.5), st.floats(-3, 3), st.floats(-1, 1), st.floats(-1, 1), alpha)
def test_reference_derivatives_match_finite_differences(r, th, vr, vt, a):
    # leader moving with constant velocity; compare analytic velocity/accel to differences
    p0 = np.array([r * math.cos(th), r * math.sin(th)])
    v = np.array([vr, vt])
    h = 1e-4

    def ref(t):
        q = p0 + v * t
        return np.array(follower_reference(q[0], q[1], a, 2.5, GEOMETRY_ATAN2, 0.0, 10.0, 0.0)[:2])

    vx, vy, ax, ay = follower_reference_derivatives(*p0, *v, 0.0, 0.0, a, 2.5, GEOMETRY_ATAN2)
    vel = (ref(h) - ref(-h)) / (2 * h)
    acc = (ref(h) - 2 * ref(0) + ref(-h)) / h**2
    assert np.allclose((vx, vy), vel, atol=1e-5)
    assert np.allclose((ax, ay), acc, atol=2e-3)


def test_formation_errors_zero_on_the_reference():
    th = np.linspace(0, 6, 50)
    pl = np.column_stack([np.cos(th), np.sin(th)])
    pf = np.column_stack([np.cos(th - 0.5), np.sin(th - 0.5)])
    e_d, e_a = formation_errors(pl, pf, 0.5, 2.0)
    assert np.allclose(e_d, 0) and np.allclose(e_a, 0)


def test_separation_check_rejects_close_followers():
    th = np.linspace(0, 2 * math.pi, 360)
    path = np.column_stack([np.cos(th), np.sin(th)])
    specs = [FollowerSpec("a", 90, 1.0), FollowerSpec("b", 100, 1.0)]
    with pytest.raises(ValueError, match="a-b"):
        check_separation(path, 1.0, specs, 0.8)
    d, pair = check_separation(path, 1.0, [FollowerSpec("a", 90, 1.0)], 0.8)
    assert math.isclose(d, math.sqrt(2), rel_tol=1e-3) and pair == "leader-a"


def test_vectorised_reference_path_matches_the_compiled_function():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-2, 2, size=(500, 2))
    xy[10] = (0.01, 0.0)  # near the centre: bearing held
    xy[20] = (3.0, 0.0)  # outside D_LF: rho clipped
    spec = FollowerSpec("f", 70.0, 1.0)
    from formflight.ground.formation import reference_path

    for geom, g in (("atan2", GEOMETRY_ATAN2), ("paper", GEOMETRY_PAPER)):
        vec = reference_path(xy, spec, 1.0, geom, 0.2, 3.0)
        b = 0.0
        for k, (x, y) in enumerate(xy):
            xf, yf, b2, _ = follower_reference(x, y, spec.alpha_rad, 2.0, g, 0.2, 3.0, b)
            if not math.isnan(xf):
                b = b2
            assert np.allclose(vec[k], (xf, yf), atol=1e-12, equal_nan=True)
