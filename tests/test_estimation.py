import numpy as np
import pytest

from formflight.ground.estimation import (
    CH,
    DEFAULT_WEIGHTS,
    FILTER_FIR,
    FILTER_NAMES,
    FILTER_NONE,
    FILTER_RECURSIVE,
    channel_push,
    group_delay_samples,
    noise_reduction,
    validate_weights,
)

T = 0.005


def run_channel(mode, weights, positions, dt=T):
    st = np.zeros((1, CH.SIZE))
    out = np.zeros((len(positions), 3))
    for k, p in enumerate(positions):
        channel_push(st, 0, 0, k * dt, p[0], p[1], p[2], mode, *weights)
        out[k] = st[0, CH.OUT1 : CH.OUT1 + 3]
    return out


@pytest.mark.parametrize("name", ["none", "fir", "recursive"])
def test_dc_gain_is_one(name):
    # constant velocity 0.7 m/s along x: every form settles on exactly 0.7
    t = np.arange(400) * T
    pos = np.column_stack([0.7 * t, np.zeros_like(t), np.ones_like(t)])
    v = run_channel(FILTER_NAMES[name], DEFAULT_WEIGHTS[name], pos)
    assert np.allclose(v[-50:, 0], 0.7, atol=1e-9)
    assert np.allclose(v[-50:, 1:], 0.0)


@pytest.mark.parametrize("name,expected", [("fir", 3.16), ("recursive", 6.63)])
def test_noise_reduction_on_synthetic_data(name, expected):
    rng = np.random.default_rng(0)
    sigma = 0.001
    pos = rng.normal(0.0, sigma, size=(40000, 3))
    raw = run_channel(FILTER_NONE, (0, 0, 1), pos)[100:]
    filt = run_channel(FILTER_NAMES[name], DEFAULT_WEIGHTS[name], pos)[100:]
    assert np.isclose(raw.std(), np.sqrt(2) * sigma / T, rtol=0.03)  # 0.28 m/s
    measured = raw.std() / filt.std()
    assert np.isclose(measured, noise_reduction(name, DEFAULT_WEIGHTS[name]), rtol=0.05)
    assert np.isclose(measured, expected, rtol=0.05)


def test_min_variance_fir_weights_are_03_04_03():
    best = noise_reduction("fir", (0.3, 0.4, 0.3))
    for w in [(1 / 3, 1 / 3, 1 / 3), (0.25, 0.5, 0.25), (0.35, 0.3, 0.35), (0.0, 0.0, 1.0)]:
        assert noise_reduction("fir", w) < best


def test_recursive_delay_is_about_22_ms():
    assert np.isclose(group_delay_samples("recursive", (0.1, 0.7, 0.2)) * T, 0.0225)


def test_uneven_sample_spacing_uses_true_dt():
    # a dropout: samples at 0, 5, 15 ms of a 1 m/s ramp; differencing still gives 1 m/s
    st = np.zeros((1, CH.SIZE))
    for t in (0.0, 0.005, 0.015):
        channel_push(st, 0, 0, t, t, 0.0, 0.0, FILTER_NONE, 0, 0, 1)
    assert np.isclose(st[0, CH.OUT1], 1.0)


@pytest.mark.parametrize(
    "weights,match",
    [
        ((0.5, 0.6, -0.1), ">= 0"),
        ((0.3, 0.3, 0.3), "sum to 1"),
        ((0.5, 0.5), "exactly 3"),
        ((float("nan"), 0.5, 0.5), "finite"),
    ],
)
def test_bad_weights_are_rejected(weights, match):
    with pytest.raises(ValueError, match=match):
        validate_weights(weights)


def test_recursive_needs_fresh_data():
    with pytest.raises(ValueError, match="l3 > 0"):
        validate_weights((0.5, 0.5, 0.0), "recursive")


def test_filter_codes_are_distinct():
    assert len({FILTER_NONE, FILTER_FIR, FILTER_RECURSIVE}) == 3


# ---- the Kalman filter of a leader's motion (beyond the paper) ---------------------------

from formflight.ground.estimation import KF, kf_push, kf_state  # noqa: E402


def _track(samples, q, r):
    st = np.zeros((1, KF.SIZE))
    for t, p in samples:
        kf_push(st, 0, 0, t, p[0], p[1], p[2], q, r)
    return st


def test_kalman_filter_recovers_constant_acceleration_exactly():
    # no noise: the model is exact, so the estimate converges to the true v and a
    a0, v0 = np.array([0.3, -0.2, 0.1]), np.array([0.5, 0.0, -0.1])
    samples = [(k * 0.005, v0 * k * 0.005 + 0.5 * a0 * (k * 0.005) ** 2) for k in range(2000)]
    st = _track(samples, q=1.0, r=1e-6)
    t = samples[-1][0]
    est = np.array(kf_state(st, 0, 0, t + 0.01))
    assert np.allclose(est[3:6], v0 + a0 * (t + 0.01), atol=1e-4)
    assert np.allclose(est[6:9], a0, atol=2e-3)
    assert np.allclose(est[0:3], v0 * (t + 0.01) + 0.5 * a0 * (t + 0.01) ** 2, atol=1e-6)


def test_kalman_filter_covariance_reaches_the_riccati_solution():
    from scipy.linalg import solve_discrete_are

    dt, q, r = 0.005, 1.0, 1e-6
    st = _track([(k * dt, (0.0, 0.0, 0.0)) for k in range(3000)], q, r)
    F = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
    Q = q * np.array(
        [[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2], [dt**3 / 6, dt**2 / 2, dt]]
    )
    H = np.array([[1.0, 0.0, 0.0]])
    P = solve_discrete_are(F.T, H.T, Q, np.array([[r]]))  # the predicted covariance
    K = P @ H.T / (H @ P @ H.T + r)
    Pf = P - K @ H @ P  # ... after an update: what the filter stores
    got = st[0, KF.P : KF.P + 6]
    want = Pf[np.triu_indices(3)]
    assert np.allclose(got, want, rtol=1e-6)


def _model(dt, q):
    F = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
    Q = q * np.array(
        [[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2], [dt**3 / 6, dt**2 / 2, dt]]
    )
    return F, Q


def test_kalman_filter_is_as_accurate_as_its_covariance_says():
    # motion drawn from the filter's own model (white jerk of density q), seen by a 200 Hz,
    # 1 mm mocap: the estimate's errors are what its covariance says, axis by axis
    rng = np.random.default_rng(1)
    dt, q, sigma = 0.005, 1.0, 0.001
    F, Q = _model(dt, q)
    x = np.zeros((3, 3))  # per axis (p, v, a)
    st = np.zeros((1, KF.SIZE))
    err, var = [], []
    w = rng.standard_normal((12000, 3, 3)) @ np.linalg.cholesky(Q).T  # process noise, per axis
    n = rng.normal(0, sigma, (12000, 3))
    for k in range(12000):
        x = x @ F.T + w[k]
        z = x[:, 0] + n[k]
        kf_push(st, 0, 0, k * dt, *z, q, sigma**2)
        if k > 2000:
            est = np.array(kf_state(st, 0, 0, k * dt)).reshape(3, 3)  # rows p, v, a; columns axes
            err.append(est - x.T)
            var.append(st[0, KF.P : KF.P + 6][[0, 3, 5]])
    rms = np.sqrt(np.mean(np.square(err), axis=(0, 2)))  # p, v, a
    std = np.sqrt(np.mean(var, axis=0))
    assert np.all((0.8 * std < rms) & (rms < 1.25 * std)), (rms, std)


def test_kalman_filter_on_the_papers_noisy_circle():
    # the paper's circle with dropouts: the centripetal acceleration to a fraction of itself
    rng = np.random.default_rng(0)
    r_m, w, sigma = 1.0, 0.5, 0.001
    ts = np.arange(0.0, 40.0, 0.005)
    ts = ts[rng.random(len(ts)) > 0.02]  # dropouts: the filter uses the true spacing
    a_err, v_err = [], []
    st = np.zeros((1, KF.SIZE))
    for t in ts:
        c, s = np.cos(w * t), np.sin(w * t)
        kf_push(st, 0, 0, t, *(np.array([r_m * c, r_m * s, 1.0]) + rng.normal(0, sigma, 3)), 1.0, sigma**2)
        if t > 10.0:
            est = kf_state(st, 0, 0, t)
            v_err.append(np.array(est[3:5]) - r_m * w * np.array([-s, c]))
            a_err.append(np.array(est[6:8]) + r_m * w * w * np.array([c, s]))
    assert np.sqrt(np.mean(np.sum(np.square(v_err), axis=1))) < 0.02  # of 0.5 m/s
    assert np.sqrt(np.mean(np.sum(np.square(a_err), axis=1))) < 0.2  # of 0.25 m/s^2
