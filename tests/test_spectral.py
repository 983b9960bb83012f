"""formflight.studies.spectral is bit-identical to the scipy.signal calls it replaces (exact equality,
no tolerance), and importing it does not import scipy.signal."""

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from formflight.studies.spectral import butter_highpass_sos, sosfiltfilt, welch

ROOT = Path(__file__).resolve().parents[1]

# (cutoff [Hz], sampling rate [Hz]): the metrics' 0.25 Hz and 2 Hz high-passes at the
# rates a log can have, and a few others
DESIGNS = [
    (0.25, 200.0),
    (2.0, 200.0),
    (2.0, 100.0),
    (2.0, 250.0),
    (0.25, 500.0),
    (1.0, 1000.0),
    (0.25, 100.0),
    (2.0, 500.0),
    (0.25, 250.0),
    (2.0, 1.0 / 0.0049999),
    (3.3, 47.1),
    (20.0, 50.0),
]


def scipy_sos(order: int, fc: float, fs: float) -> np.ndarray:
    return signal.butter(order, fc, btype="highpass", fs=fs, output="sos")


def scipy_welch(x: np.ndarray, fs: float, nper: int) -> tuple[np.ndarray, np.ndarray]:
    return signal.welch(x, fs=fs, nperseg=nper, detrend=False, axis=-1)


def signal_like(rng: np.random.Generator, t: int, c: int) -> np.ndarray:
    """A (T, C) test signal: a random walk (low-frequency content, as the metrics' inputs)
    plus white noise and an offset."""
    return rng.standard_normal((t, c)).cumsum(axis=0) * 0.1 + rng.standard_normal((t, c)) + 3.0


@pytest.mark.parametrize(("fc", "fs"), DESIGNS)
def test_butter_order_4_is_bit_identical(fc, fs):
    got = butter_highpass_sos(4, fc, fs)
    ref = scipy_sos(4, fc, fs)
    assert got.shape == ref.shape == (2, 6)
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("order", [1, 2, 3, 5, 6, 7, 8])
def test_butter_other_orders_are_bit_identical(order):
    for fc, fs in DESIGNS:
        got = butter_highpass_sos(order, fc, fs)
        ref = scipy_sos(order, fc, fs)
        assert got.shape == ref.shape
        np.testing.assert_array_equal(got, ref)


def test_butter_rejects_invalid_designs():
    """A cutoff outside (0, fs/2) or a non-integer order fails as in scipy; order 0 (scipy: a
    pass-through section) is refused too."""
    for args in [(4, 0.0, 200.0), (4, 100.0, 200.0), (4, 150.0, 200.0), (4, -1.0, 200.0), (2.5, 1.0, 200.0)]:
        with pytest.raises(ValueError):
            signal.butter(args[0], args[1], btype="highpass", fs=args[2], output="sos")
        with pytest.raises(ValueError):
            butter_highpass_sos(*args)
    with pytest.raises(ValueError):
        butter_highpass_sos(0, 1.0, 200.0)


@pytest.mark.parametrize(("fc", "fs"), [(0.25, 200.0), (2.0, 200.0), (2.0, 100.0), (0.25, 500.0)])
@pytest.mark.parametrize("t", [64, 257, 1000, 4096, 15000, 20000])
@pytest.mark.parametrize("c", [2, 4])
def test_sosfiltfilt_is_bit_identical(fc, fs, t, c):
    rng = np.random.default_rng(1000 * t + 10 * c + int(fs))
    x = signal_like(rng, t, c)
    sos = scipy_sos(4, fc, fs)
    np.testing.assert_array_equal(sosfiltfilt(sos, x), signal.sosfiltfilt(sos, x, axis=0))


def test_sosfiltfilt_odd_orders_strided_1d_and_other_dtypes():
    """scipy extends float32 and integer signals in their own dtype: so does sosfiltfilt."""
    rng = np.random.default_rng(7)
    wide = signal_like(rng, 3001, 9)
    for order in (1, 3, 5):
        sos = scipy_sos(order, 2.0, 200.0)
        ints = (wide[:300] * 1000).astype(np.int64)
        for x in (wide, wide[::3, 2:6], wide[:, 4], wide[:200].astype(np.float32), ints):
            np.testing.assert_array_equal(sosfiltfilt(sos, x), signal.sosfiltfilt(sos, x, axis=0))


def test_sosfiltfilt_shortest_inputs_and_too_short():
    sos = scipy_sos(4, 2.0, 200.0)  # padlen 15: needs at least 16 samples
    rng = np.random.default_rng(3)
    x = signal_like(rng, 16, 2)
    np.testing.assert_array_equal(sosfiltfilt(sos, x), signal.sosfiltfilt(sos, x, axis=0))
    for bad in (x[:15], x[:1]):
        with pytest.raises(ValueError):
            signal.sosfiltfilt(sos, bad, axis=0)
        with pytest.raises(ValueError):
            sosfiltfilt(sos, bad)


@pytest.mark.parametrize("t", [64, 100, 511, 512, 777, 1000, 4097, 15000])
@pytest.mark.parametrize("fs", [200.0, 100.0, 1.0 / 0.0040001])
def test_welch_is_bit_identical(t, fs):
    rng = np.random.default_rng(t)
    x = signal_like(rng, t, 2).T  # (2, T), not contiguous, as the metrics pass it
    for nper in sorted({64, 128, 256, 512, t}):
        if nper > t:
            continue
        f0, p0 = scipy_welch(x, fs, nper)
        f1, p1 = welch(x, fs, nper)
        assert p1.shape == p0.shape == (2, nper // 2 + 1)
        np.testing.assert_array_equal(f1, f0)
        np.testing.assert_array_equal(p1, p0)


def test_welch_odd_segments_1d_float32_and_long_segments():
    rng = np.random.default_rng(11)
    x = signal_like(rng, 999, 2).T
    for nper in (1, 2, 3, 63, 65, 333, 998, 999):
        for xx in (x, x[1], x.astype(np.float32)):
            f0, p0 = scipy_welch(xx, 173.3, nper)
            f1, p1 = welch(xx, 173.3, nper)
            np.testing.assert_array_equal(f1, f0)
            np.testing.assert_array_equal(p1, p0)
            assert p1.dtype == p0.dtype
    # nperseg above the length: scipy warns and uses the length; so does welch
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        f0, p0 = scipy_welch(x, 200.0, 2048)
    with pytest.warns(UserWarning):
        f1, p1 = welch(x, 200.0, 2048)
    np.testing.assert_array_equal(f1, f0)
    np.testing.assert_array_equal(p1, p0)


def test_the_metrics_chain_is_bit_identical():
    """The metrics' spectrum: 0.25 Hz zero-phase high-pass of a (T, 2) command, then Welch
    of its transpose; and the 2 Hz high-pass of a (T, 4) attitude block."""
    rng = np.random.default_rng(2024)
    fs = 200.0
    a = signal_like(rng, 15000, 2)
    b = signal_like(rng, 15000, 4)
    ours = sosfiltfilt(butter_highpass_sos(4, 0.25, fs), a)
    ref = signal.sosfiltfilt(scipy_sos(4, 0.25, fs), a, axis=0)
    np.testing.assert_array_equal(ours, ref)
    for nper in (512, 1024):
        f0, p0 = scipy_welch(ref.T, fs, nper)
        f1, p1 = welch(ours.T, fs, nper)
        np.testing.assert_array_equal(f1, f0)
        np.testing.assert_array_equal(p1.sum(axis=0), p0.sum(axis=0))
    np.testing.assert_array_equal(
        sosfiltfilt(butter_highpass_sos(4, 2.0, fs), b),
        signal.sosfiltfilt(scipy_sos(4, 2.0, fs), b, axis=0),
    )


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    t=st.integers(16, 3000),
    c=st.integers(1, 4),
    design=st.sampled_from(
        [(4, 0.25, 200.0), (4, 2.0, 200.0), (4, 2.0, 100.0), (4, 2.0, 250.0), (3, 1.0, 500.0)]
    ),
    scale=st.sampled_from([1e-6, 1.0, 1e4]),
)
def test_sosfiltfilt_property(seed, t, c, design, scale):
    sos = scipy_sos(*design)
    pad = 3 * (2 * sos.shape[0] + 1 - min((sos[:, 2] == 0).sum(), (sos[:, 5] == 0).sum()))
    t = max(t, pad + 1)
    x = signal_like(np.random.default_rng(seed), t, c) * scale
    np.testing.assert_array_equal(
        sosfiltfilt(butter_highpass_sos(*design), x), signal.sosfiltfilt(sos, x, axis=0)
    )


@st.composite
def welch_cases(draw: st.DrawFn) -> tuple[int, int, int, float]:
    t = draw(st.integers(8, 4000))
    nper = draw(st.one_of(st.sampled_from([64, 128, 256, 512, t]), st.integers(1, t)))
    return (
        draw(st.integers(0, 2**32 - 1)),
        t,
        min(nper, t),
        draw(st.sampled_from([100.0, 200.0, 250.0, 173.3])),
    )


@settings(max_examples=30, deadline=None, derandomize=True)
@given(case=welch_cases())
def test_welch_property(case):
    seed, t, nper, fs = case
    x = signal_like(np.random.default_rng(seed), t, 2).T
    f0, p0 = scipy_welch(x, fs, nper)
    f1, p1 = welch(x, fs, nper)
    np.testing.assert_array_equal(f1, f0)
    np.testing.assert_array_equal(p1, p0)


def test_import_does_not_load_scipy_signal():
    code = "import sys, formflight.studies.spectral\nprint(sorted(m for m in sys.modules if 'scipy' in m))"
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "scipy.signal" not in r.stdout, r.stdout
