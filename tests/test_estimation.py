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
