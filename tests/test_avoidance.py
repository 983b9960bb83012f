"""The collision-avoidance filter (formflight.ground.avoidance): its QP solved exactly, its
guarantee in closed loop, and the crossing scenario with the filter on and off."""

import math

import numpy as np
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from formflight.ground.avoidance import SCRATCH, barrier, cbf_filter, exact_projection
from formflight.scenario import load_scenario, with_overrides
from formflight.studies.metrics import compute_metrics
from formflight.worlds.sim import simulate

P, V, F, LAM = 0, 3, 6, 7  # the test's own row: position, velocity, avoided/filters, scratch
D, K0, K1 = 0.8, 4.0, 4.0


def rows_of(p, v, flags):
    rows = np.zeros((len(p), LAM + SCRATCH))
    rows[:, P : P + 3] = p
    rows[:, V : V + 3] = v
    rows[:, F] = flags
    return rows


def constraints(rows, i):
    """(a_k, c_k) of vehicle i's half-spaces a.u >= c, in the filter's order."""
    out = []
    for j in range(len(rows)):
        if j == i or rows[j, F] < 0:
            continue
        nx, ny, nz, b = barrier(
            *(rows[i, P : P + 3] - rows[j, P : P + 3]), *(rows[i, V : V + 3] - rows[j, V : V + 3]), D, K0, K1
        )
        out.append((np.array([nx, ny, nz]), 0.5 * b if rows[j, F] > 0.5 else b))
    return out


vec3 = st.tuples(*[st.floats(-2, 2)] * 3)
#: vehicles in one horizontal plane: their constraints' normals are dependent (three in a
#: plane), which makes Hildreth's ascent slow and hands the programme to the exact solver
planar = st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.just(1.0))


def assert_solves_the_programme(rows, u_nom, result):
    """KKT of min |u - u_nom|^2 s.t. a.u >= c (a certificate of the optimum of a convex
    programme): stationarity, dual feasibility, complementary slackness and primal
    feasibility; or, for a result of -1, no command satisfies every pair."""
    ux, uy, uz, active = result
    u = np.array([ux, uy, uz])
    cons = constraints(rows, 0)
    lam = rows[0, LAM : LAM + len(cons)]
    slack = np.array([a @ u - c for a, c in cons]) if cons else np.zeros(0)
    if active >= 0:
        assert np.all(lam >= 0) and active == int(np.sum(lam > 0))
        assert np.allclose(
            u - np.asarray(u_nom),
            sum((lk * a for lk, (a, _) in zip(lam, cons, strict=True)), np.zeros(3)),
            atol=1e-8,
        )
        assert np.all(slack >= -1e-8) and np.all(np.abs(lam * slack) < 1e-8)
    else:
        from scipy.optimize import linprog

        A = -np.array([a for a, _ in cons])
        b = -np.array([c for _, c in cons])
        assert linprog(np.zeros(3), A_ub=A, b_ub=b, bounds=[(None, None)] * 3).status == 2


states_anywhere_or_in_a_plane = st.one_of(
    st.lists(st.tuples(vec3, vec3), min_size=2, max_size=7),
    st.lists(st.tuples(planar, planar), min_size=3, max_size=7),
)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    states_anywhere_or_in_a_plane,
    vec3,
    st.lists(st.sampled_from([-1.0, 0.0, 1.0]), min_size=7, max_size=7),
)
def test_both_solvers_solve_the_quadratic_programme(states, u_nom, flags):
    # the filter (Hildreth's sweeps, the exact solver when they do not converge) and the
    # exact solver alone, on the same programme: each gives its optimum, or says that none
    # exists only when no command satisfies every pair
    p = np.array([s[0] for s in states])
    v = np.array([s[1] for s in states])
    n = len(p)
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(n) * 9
    assume(d.min() > 0.05)
    rows = rows_of(p, v, flags[:n])
    filtered = cbf_filter(rows, P, V, F, LAM, 0, *u_nom, D, K0, K1)
    assert_solves_the_programme(rows, u_nom, filtered)
    # (the filter left vehicle 0's half-spaces in its scratch)
    exact = exact_projection(rows[0, LAM : LAM + SCRATCH], float(np.sum(rows[1:, F] >= 0)), *u_nom, *u_nom)
    assert_solves_the_programme(rows, u_nom, exact)
    assert (exact[3] < 0) == (filtered[3] < 0)
    if exact[3] >= 0:  # the optimum is unique (a projection onto a convex set)
        assert np.allclose(exact[:3], filtered[:3], atol=1e-7)


def test_dependent_constraints_that_stalled_the_sweeps():
    # four vehicles in one plane, crossing (the case of the swapping test below, seed 2936,
    # rounded): vehicle 0 has three constraints with normals in a plane, two active at the
    # optimum and a third whose dual variable falls slowly. The sweeps once stopped on "no
    # constraint violated in this sweep" while that variable was still falling, and flew a
    # command 0.44 m/s^2 short of one constraint: the pair closed below D
    p = [(0.2881, -0.103, 1.0), (0.659, 0.6059, 1.0), (-0.1137, 0.8132, 1.0), (-0.4846, 0.1044, 1.0)]
    v = [(0.0137, 0.0948, 0.0), (0.0286, 0.087, 0.0), (0.0243, 0.0708, 0.0), (0.0094, 0.0786, 0.0)]
    rows = rows_of(p, v, np.ones(4))
    u_nom = (-3.8211, 5.487, 0.0)
    assert_solves_the_programme(rows, u_nom, cbf_filter(rows, P, V, F, LAM, 0, *u_nom, D, K0, K1))


def test_far_apart_and_at_rest_the_command_is_untouched():
    rows = rows_of([(0, 0, 1), (1.5, 0, 1), (0, -2, 1)], np.zeros((3, 3)), [1.0, 1.0, 0.0])
    u = cbf_filter(rows, P, V, F, LAM, 0, 0.3, -0.2, 0.1, D, K0, K1)
    assert u == (0.3, -0.2, 0.1, 0)


def test_a_vehicle_on_the_floor_is_not_avoided():
    rows = rows_of([(0, 0, 1), (0.5, 0, 1)], np.zeros((2, 3)), [1.0, -1.0])
    assert cbf_filter(rows, P, V, F, LAM, 0, 2.0, 0.0, 0.0, D, K0, K1) == (2.0, 0.0, 0.0, 0)


# derandomized: the same examples in every run; the example is the case that found the
# sweeps' wrong stopping rule (it came 2.5 cm below D with four vehicles)
@settings(max_examples=8, deadline=None, derandomize=True)
@given(st.integers(2, 5), st.integers(0, 10_000))
@example(4, 2936)
def test_double_integrators_swapping_places_never_come_closer_than_d(n, seed):
    # point masses (a vehicle with the filter's command flown exactly), each on a PD law to
    # a goal across the others' paths, each filtering its own command: the guarantee of the
    # barrier is that no pair gets closer than D (to the discretisation), whatever the goals,
    # as long as every vehicle's constraints can all hold
    rng = np.random.default_rng(seed)
    ang = np.sort(rng.uniform(0, 2 * math.pi, n)) + rng.uniform(-0.05, 0.05, n)
    p = np.column_stack([1.5 * np.cos(ang), 1.5 * np.sin(ang), np.ones(n)])
    d0 = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(n) * 9
    assume(d0.min() > D + 0.05)
    goal = -p + rng.normal(0, 0.1, p.shape) * [1, 1, 0] + [0, 0, 2]  # across the centre
    v = np.zeros_like(p)
    rows = rows_of(p, v, np.ones(n))
    dt, closest, squeezed = 0.004, math.inf, False
    for _ in range(2000):
        acc = np.empty_like(p)
        for i in range(n):
            nom = -4.0 * (rows[i, P : P + 3] - goal[i]) - 3.0 * rows[i, V : V + 3]
            *acc[i], active = cbf_filter(rows, P, V, F, LAM, i, *nom, D, K0, K1)
            squeezed = squeezed or active < 0
        rows[:, P : P + 3] += dt * rows[:, V : V + 3] + 0.5 * dt * dt * acc
        rows[:, V : V + 3] += dt * acc
        dist = np.linalg.norm(rows[:, None, P : P + 3] - rows[None, :, P : P + 3], axis=2) + np.eye(n) * 9
        closest = min(closest, dist.min())
    assume(not squeezed)  # the guarantee holds while a safe command exists for everyone
    assert closest > D - 0.01


def test_crossing_with_and_without_the_filter():
    sc = load_scenario("crossing")
    on = compute_metrics(simulate(sc).log)
    off = compute_metrics(simulate(with_overrides(sc, {"control.avoidance": "off"})).log)
    # planned to pass 5 cm apart: without the filter they nearly touch, and the supervisor's
    # separation rule (fly would land everyone) fires; with it they keep about D
    assert off["formation"]["min_separation_m"] < 0.2 and off["safety"]["separation"]["onsets"] > 0
    assert on["formation"]["min_separation_m"] > 0.75 and on["safety"]["onsets"] == 0
    assert on["flight"]["all_landed_disarmed"]
