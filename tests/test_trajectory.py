import math

import numpy as np
import pytest

from formflight.ground.trajectory import (
    min_jerk,
    pack_circle,
    pack_figure8,
    pack_waypoints,
    plan,
    plan_many,
    ramped_phase,
)


def numeric_derivatives(tp, t, h=1e-4):
    p = lambda s: np.array(plan(tp, s)[:3])  # noqa: E731
    return (p(t + h) - p(t - h)) / (2 * h), (p(t + h) - 2 * p(t) + p(t - h)) / h**2


@pytest.mark.parametrize(
    "tp",
    [
        pack_circle((0.1, -0.2), 1.0, 0.5, 1.0, 60, 3),
        pack_figure8((0, 0), 1.2, 1.0, 0.4, 1.2, 60, 3),
        pack_waypoints([0, 5, 12], [[0, 0, 1], [1, 1, 1.5], [-1, 0.5, 1]], 20),
    ],
)
@pytest.mark.parametrize("t", [0.7, 2.2, 4.1, 9.0, 15.3])
def test_planned_derivatives_match_the_path(tp, t):
    out = plan(tp, t)
    vel, acc = numeric_derivatives(tp, t)
    assert np.allclose(out[3:6], vel, atol=1e-6)
    assert np.allclose(out[6:9], acc, atol=1e-3)


def test_circle_is_a_circle_at_full_speed():
    tp = pack_circle((0, 0), 1.0, 0.5, 1.0, 60, 3)
    for t in np.linspace(5, 50, 20):
        px, py, pz, vx, vy, _, ax, ay, _ = plan(tp, t)
        assert math.isclose(math.hypot(px, py), 1.0) and pz == 1.0
        assert math.isclose(math.hypot(vx, vy), 0.5)
        assert math.isclose(math.hypot(ax, ay), 0.25)  # r w^2


def test_paths_start_and_end_at_rest():
    for tp in (pack_circle((0, 0), 1, 0.5, 1, 30, 3), pack_figure8((0, 0), 1, 1, 0.5, 1, 30, 3)):
        for t in (0.0, 30.0):
            assert np.allclose(plan(tp, t)[3:], 0.0)


def test_ramped_phase_is_continuous():
    s_prev = None
    for t in np.linspace(0, 20, 4001):
        s, ds, _ = ramped_phase(t, 20, 3, 0.5)
        if s_prev is not None:
            assert abs(s - s_prev) < 0.5 * 0.006
        s_prev = s
    assert math.isclose(ramped_phase(20, 20, 3, 0.5)[0], 0.5 * (20 - 3))


def test_min_jerk_boundaries():
    assert min_jerk(0.0) == (0.0, 0.0, 0.0) and min_jerk(1.0) == (1.0, 0.0, 0.0)
    assert math.isclose(min_jerk(0.5)[0], 0.5)


@pytest.mark.parametrize(
    "tp",
    [
        pack_circle((0.1, -0.2), 1.0, 0.5, 1.0, 60, 3),
        pack_figure8((0, 0), 1.2, 1.0, 0.4, 1.2, 60, 3),
        pack_waypoints([0, 5, 12], [[0, 0, 1], [1, 1, 1.5], [-1, 0.5, 1]], 20),
    ],
)
def test_plan_many_is_plan_at_each_time_to_the_bit(tp):
    """The scenario's checks sample the path with plan_many: the same numbers, bit for bit,
    as plan called at each time (before the first sample, at the knots, after the end)."""
    tau = np.concatenate([[-1.0, 0.0, 5.0, 12.0], np.linspace(0.0, 70.0, 333)])
    many = plan_many(tp, tau)
    assert many.shape == (len(tau), 9)
    assert np.array_equal(many, np.array([plan(tp, float(t)) for t in tau]))
