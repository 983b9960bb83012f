import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.ground.formation import (
    FLAG_BEARING_HELD,
    FLAG_HEADING_HELD,
    FLAG_PAPER_SINGULAR,
    FLAG_RHO_CLIPPED,
    GEOMETRY_ATAN2,
    GEOMETRY_HEADING,
    GEOMETRY_PAPER,
    GEOMETRY_WORLD,
    MAX_SHAPES,
    SH,
    V_HOLD_M_S,
    FollowerSpec,
    FormationPlan,
    closest_pair,
    course_heading,
    follower_reference,
    follower_reference_derivatives,
    formation_errors,
    offset_reference,
    offset_reference_derivatives,
    offsets_at,
    shape_offset,
    shape_offsets,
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


def test_closest_pair_names_the_pair_and_the_time():
    tau = np.linspace(0, 10, 101)
    a = np.column_stack([tau - 5.0, np.zeros_like(tau)])  # passes (0, 0) at t = 5
    b = np.column_stack([np.zeros_like(tau), np.full_like(tau, 0.5)])
    c = np.column_stack([np.zeros_like(tau), np.full_like(tau, 3.0)])
    d, pair, when = closest_pair([a, b, c], ["a", "b", "c"], tau)
    assert math.isclose(d, 0.5) and pair == "a-b" and when == 5.0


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


# ---- offset geometries, shapes and shape changes (beyond the paper) -----------------------


def test_shapes_in_closed_form():
    s = 0.9
    line = shape_offsets("line", 4, s)
    assert np.allclose(line, [[0, s], [0, -s], [0, 2 * s], [0, -2 * s]])
    assert np.allclose(shape_offsets("column", 3, s), [[-s, 0], [-2 * s, 0], [-3 * s, 0]])
    c = s / math.sqrt(2)
    assert np.allclose(shape_offsets("wedge", 4, s), [[-c, c], [-c, -c], [-2 * c, 2 * c], [-2 * c, -2 * c]])
    assert np.allclose(shape_offsets("polygon", 1, s), [[-s, 0]])
    with pytest.raises(ValueError, match="unknown shape 'circle'"):
        shape_offsets("circle", 2, s)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 9), st.floats(0.3, 3.0))
def test_polygon_is_regular_symmetric_and_ordered(n, s):
    pts = shape_offsets("polygon", n, s)
    r = np.hypot(pts[:, 0], pts[:, 1])
    assert np.allclose(r, s / (2 * math.sin(math.pi / n)))  # all on the circumcircle
    ang = np.sort(np.arctan2(pts[:, 1], pts[:, 0]))
    side = np.hypot(
        *np.diff(np.vstack([pts[np.argsort(np.arctan2(pts[:, 1], pts[:, 0]))]] * 2)[n - 1 : n + 1], axis=0).T
    )
    assert np.allclose(side, s) and np.allclose(np.diff(ang), 2 * math.pi / n)
    # mirror-symmetric about the leader's x axis, ordered front to back
    assert np.allclose(np.sort(pts[:, 1]), np.sort(-pts[:, 1]), atol=1e-9)
    assert np.all(np.diff(pts[:, 0]) <= 1e-9)


def _schedule(rows):
    table = np.zeros((1, SH.SIZE * MAX_SHAPES))
    for k, (t0, dur, dx, dy) in enumerate(rows):
        SH.pack(table[0, SH.SIZE * k : SH.SIZE * (k + 1)], T=t0, DUR=dur, OFF=(dx, dy))
    return table


def test_a_shape_change_is_a_min_jerk_blend():
    rows = [(0.0, 0.0, 1.0, 0.0), (10.0, 4.0, -1.0, 2.0), (20.0, 2.0, 0.0, 0.0)]
    table = _schedule(rows)
    at = lambda t: np.array(shape_offset(table, 0, 0, 3, t))  # noqa: E731
    assert np.allclose(at(5.0), [1, 0, 0, 0, 0, 0])  # before the first change: the initial shape
    assert np.allclose(at(12.0)[:2], [0.0, 1.0])  # halfway through: halfway (s(1/2) = 1/2)
    assert np.allclose(at(12.0)[2:4], np.array([-2.0, 2.0]) * 1.875 / 4.0)  # peak rate 15/8 |d| / T
    assert np.allclose(at(14.0), [-1, 2, 0, 0, 0, 0])  # done: the new shape, at rest
    assert np.allclose(at(30.0), [0, 0, 0, 0, 0, 0])
    # continuous in position, velocity and acceleration at both ends of each change
    for t in (10.0, 14.0, 20.0, 22.0):
        assert np.allclose(at(t - 1e-7), at(t + 1e-7), atol=1e-5)
    # the vectorised form (checks, metrics) agrees with the compiled one
    tau = np.linspace(0, 30, 301)
    assert np.allclose(offsets_at(np.array(rows), tau), [at(t)[:2] for t in tau], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 4.0), st.floats(-2, 2), st.floats(-2, 2))
def test_shape_offset_rates_match_finite_differences(t, dx, dy):
    table = _schedule([(0.0, 0.0, 0.3, -0.4), (0.5, 3.0, dx, dy)])
    h = 1e-5
    f = lambda u: np.array(shape_offset(table, 0, 0, 2, u))  # noqa: E731
    mid = f(t)
    assert np.allclose(mid[2:4], (f(t + h)[:2] - f(t - h)[:2]) / (2 * h), atol=1e-4)
    assert np.allclose(mid[4:6], (f(t + h)[2:4] - f(t - h)[2:4]) / (2 * h), atol=1e-3)


def test_offset_reference_in_the_world_and_heading_frames():
    # world: the offset as given
    x, y, _, flags = offset_reference(1.0, 2.0, 0.0, 0.7, -1.0, 0.5, GEOMETRY_WORLD, 0.3)
    assert (x, y, flags) == (0.0, 2.5, 0)
    # heading: the leader flies +y, so "behind" is -y and "left" is -x
    x, y, h, flags = offset_reference(1.0, 2.0, 0.0, 0.7, -1.0, 0.5, GEOMETRY_HEADING, 0.3)
    assert np.allclose((x, y, h), (0.5, 1.0, math.pi / 2)) and flags == 0
    # too slow to trust the course: the last heading is held and flagged
    slow = 0.5 * V_HOLD_M_S
    x, y, h, flags = offset_reference(0.0, 0.0, slow, 0.0, 1.0, 0.0, GEOMETRY_HEADING, math.pi)
    assert np.allclose((x, y, h), (-1.0, 0.0, math.pi)) and flags == FLAG_HEADING_HELD


@settings(max_examples=100, deadline=None)
@given(st.floats(0.4, 1.5), st.floats(0.3, 1.0), st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))
def test_heading_frame_feedforward_on_a_circle_is_centripetal(r, w, th, dx, dy):
    # a leader on a circle at constant rate w (faster than V_HOLD_M_S): each heading-frame
    # offset turns rigidly with it, so its reference is on a circle about the same centre:
    # p'' = -w^2 p, p' = w J p
    c, s = math.cos(th), math.sin(th)
    p, v, a = (r * c, r * s), (-r * w * s, r * w * c), (-r * w * w * c, -r * w * w * s)
    x, y, h, _ = offset_reference(*p, *v, dx, dy, GEOMETRY_HEADING, 0.0)
    vx, vy, ax, ay = offset_reference_derivatives(*v, *a, dx, dy, 0.0, 0.0, 0.0, 0.0, GEOMETRY_HEADING, h)
    assert np.allclose((vx, vy), (-w * y, w * x), atol=1e-9)
    assert np.allclose((ax, ay), (-w * w * x, -w * w * y), atol=1e-9)


def test_vectorised_heading_holds_below_the_threshold():
    v = np.array([[0.0, 0.0], [0.0, 1.0], [0.01, 0.0], [-1.0, 0.0]])
    assert np.allclose(course_heading(v, 0.25), [0.25, math.pi / 2, math.pi / 2, math.pi])


def test_formation_plan_references_match_the_compiled_reference():
    tau = np.linspace(0, 20, 201)
    xy = np.column_stack([np.cos(0.3 * tau), np.sin(0.3 * tau)])
    vxy = 0.3 * np.column_stack([-np.sin(0.3 * tau), np.cos(0.3 * tau)])
    rows = np.array([(0.0, 0.0, -0.8, 0.4), (5.0, 3.0, 0.0, 1.0)])
    spec = FollowerSpec("f", 0.0, 0.0)
    table = _schedule(rows)
    for name, g in (("heading", GEOMETRY_HEADING), ("world", GEOMETRY_WORLD)):
        plan = FormationPlan(name, 1.0, 0.2, 3.0, (spec,), (rows,), heading0=0.0)
        vec = plan.references(xy, vxy, tau)[0]
        for k, t in enumerate(tau):
            dx, dy = shape_offset(table, 0, 0, 2, t)[:2]
            want = offset_reference(*xy[k], *vxy[k], dx, dy, g, 0.0)[:2]
            assert np.allclose(vec[k], want, atol=1e-12)
        assert (
            FormationPlan.from_meta({**plan.to_meta()}).references(xy, vxy, tau)[0].tolist() == vec.tolist()
        )
