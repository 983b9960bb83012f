import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight.log import LF, LOG, FlightLog
from formflight.studies.metrics import chattering, compute_metrics, fit_circle


@settings(max_examples=50, deadline=None)
@given(st.floats(-2, 2), st.floats(-2, 2), st.floats(0.2, 3), st.floats(0.5, 6.2))
def test_circle_fit_recovers_centre_and_radius(cx, cy, r, span):
    th = np.linspace(0, span, 200)
    xy = np.column_stack([cx + r * np.cos(th), cy + r * np.sin(th)])
    (fx, fy), fr = fit_circle(xy)
    assert math.isclose(fx, cx, abs_tol=1e-6) and math.isclose(fy, cy, abs_tol=1e-6)
    assert math.isclose(fr, r, rel_tol=1e-6)


def synthetic_log(freq_hz, amp, fs=200.0, seconds=40.0):
    t = np.arange(0, seconds, 1 / fs)
    data = np.zeros((len(t), 1, LOG.SIZE))
    data[:, 0, LF["ax_cmd"]] = amp * np.sin(2 * np.pi * freq_hz * t)
    data[:, 0, LF["roll"]] = math.radians(1.0) * np.sin(2 * np.pi * freq_hz * t)
    meta = {"t_form": 0.0, "settle_s": 0.0, "t_land": seconds, "ramp_s": 0.0}
    return FlightLog(names=["a"], t=t, data=data, meta=meta)


def test_chattering_of_a_known_sine():
    log = synthetic_log(5.0, 0.5)
    c = chattering(log, 0, np.ones(len(log.t), bool))
    assert math.isclose(c["spectral_peak_hz"], 5.0, abs_tol=0.5)
    assert math.isclose(c["accel_band_rms"], 0.5 / math.sqrt(2), rel_tol=0.05)
    # TV of A sin(2 pi f t) per second = 4 A f
    assert math.isclose(c["accel_tv_per_s"], 4 * 0.5 * 5.0, rel_tol=0.02)
    assert math.isclose(c["tilt_hf_rms_deg"], 1.0 / math.sqrt(2), rel_tol=0.05)


def test_low_frequency_content_is_outside_the_band():
    c = chattering(synthetic_log(0.1, 1.0), 0, np.ones(8000, bool))
    assert c["accel_band_rms"] < 0.05
    assert c["tilt_hf_rms_deg"] < 0.05


def test_paper_metrics_schema(paper_run):
    """Every figure is there, is a finite number of the right sign, and agrees with the
    others (per-follower vs overall, RMS vs max, the window vs the schedule)."""
    res, m = paper_run
    assert (m["scenario"], m["seed"], m["duration_s"]) == ("paper", 1, 60.0)
    f = m["formation"]
    fol = f["followers"]["follower1"]
    keys = ("rms_error_m", "max_error_m", "rms_distance_error_m", "rms_angle_error_deg", "min_separation_m")
    for key in keys:
        assert math.isfinite(f[key]) and f[key] >= 0.0, key
        assert f[key] == fol[key], key  # one follower: its figures are the formation's
    assert 0.0 < f["rms_error_m"] <= f["max_error_m"]
    assert f["rms_distance_error_m"] <= f["rms_error_m"] + 1e-12  # a component of the error
    assert f["min_separation_m"] > 0.8  # the scenario's minimum separation held
    for name in ("leader", "follower1"):
        ch = m["chattering"][name]
        for key in ("accel_tv_per_s", "accel_band_rms", "spectral_peak_hz", "tilt_hf_rms_deg"):
            assert math.isfinite(ch[key]) and ch[key] >= 0.0, (name, key)
        assert 0.0 < ch["spectral_peak_hz"] <= 100.0  # within the 200 Hz log's Nyquist band
        circ = m["circles"][name]
        assert len(circ["center_m"]) == 2 and math.hypot(*circ["center_m"]) < 0.05
        assert abs(circ["radius_m"] - 1.0) < 0.05  # both fly the 1 m circle (eq 14')
        assert circ["fit_rms_m"] < 0.02  # ... and stay on it
        v = m["flight"]["vehicles"][name]
        assert v["landed"] and v["disarmed"] and v["final_position_m"][2] == pytest.approx(0.0, abs=0.05)
    fl = m["flight"]
    assert fl["all_landed_disarmed"] and fl["left_arena"] == {}
    assert 0.0 < fl["leader_tracking_rms_m"] < f["rms_error_m"] + 0.05
    t0, t1 = fl["window_s"]
    # the settled window: the formation phase less settle_s and the leader's ramp
    assert t1 - t0 == pytest.approx(60.0 - 10.0 - 3.0, abs=0.01)
    tm = m["timing"]
    assert tm["real_time_factor"] == pytest.approx(tm["sim_s"] / tm["wall_s"])
    assert tm["wall_s"] > 0 and tm["sim_s"] == pytest.approx(res.sim_s)


def test_metrics_from_measured_positions(paper_run):
    res, m = paper_run
    mm = compute_metrics(res.log, position="meas")
    # mocap noise is 1 mm: measured and true formation errors agree to a few mm
    assert abs(mm["formation"]["rms_error_m"] - m["formation"]["rms_error_m"]) < 0.005


def test_chattering_metrics_equal_scipy_signal_bit_for_bit(paper_run, monkeypatch):
    """The metrics' filters and spectra (formflight.studies.spectral) give the numbers that
    scipy.signal gave them before the port, on a simulated paper run."""
    from scipy import signal

    import formflight.studies.metrics as metrics

    log = paper_run[0].log
    mask = metrics.settled_window(log)
    ours = [chattering(log, k, mask) for k in range(2)]

    def welch_pair(a, fs, nper):
        sos = signal.butter(4, metrics.SPECTRUM_HP_HZ, btype="highpass", fs=fs, output="sos")
        a = signal.sosfiltfilt(sos, a, axis=0)
        f, p = signal.welch(a.T, fs=fs, nperseg=nper, detrend=False, axis=-1)
        return f, p.sum(axis=0)

    monkeypatch.setattr(metrics, "_welch_pair", welch_pair)
    monkeypatch.setattr(
        metrics,
        "_highpass",
        lambda fc, fs: signal.butter(4, fc, btype="highpass", fs=fs, output="sos"),
    )
    monkeypatch.setattr(metrics, "sosfiltfilt", lambda sos, x: signal.sosfiltfilt(sos, x, axis=0))
    theirs = [chattering(log, k, mask) for k in range(2)]
    assert ours == theirs
    assert all(math.isfinite(v) for c in ours for v in c.values())


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 60), st.integers(0, 60), st.integers(0, 60), st.booleans(), st.integers(0, 2**32 - 1))
def test_window_rows_select_what_the_mask_selects(n_before, n_in, n_after, scatter, seed):
    """A window's rows come as a slice copy when they are one run: the same values, shape,
    dtype and C-contiguous layout as boolean indexing (which the metrics' numpy calls see)."""
    from formflight.studies.metrics import _rows, _sel

    rng = np.random.default_rng(seed)
    n = n_before + n_in + n_after
    mask = np.zeros(n, dtype=bool)
    mask[n_before : n_before + n_in] = True
    if scatter and n:
        mask[rng.integers(0, n, 3)] = True
    data = rng.standard_normal((n, 3, 7))
    rows = _rows(mask)
    assert isinstance(rows, slice) or scatter  # one run of rows is always a slice
    for a in (data[:, 1, 2:5], data[:, 0, :], data[:, 2, 6], data):
        got, want = _sel(a, rows), a[mask]
        assert got.shape == want.shape and got.dtype == want.dtype
        assert got.flags.c_contiguous and np.array_equal(got, want)
        assert not np.shares_memory(got, a)


def test_metrics_of_a_window_as_slice_or_as_mask_are_the_same(paper_run, monkeypatch):
    """Every metric, to the last bit, whether the settled window's rows are read as a slice
    (the fast path) or through the boolean mask."""
    import json

    import formflight.studies.metrics as metrics

    log = paper_run[0].log
    fast = [json.dumps(compute_metrics(log, position=p), sort_keys=True) for p in ("true", "meas")]
    assert isinstance(metrics._rows(metrics.settled_window(log)), slice)
    monkeypatch.setattr(metrics, "_rows", lambda mask: mask)
    slow = [json.dumps(compute_metrics(log, position=p), sort_keys=True) for p in ("true", "meas")]
    assert fast == slow


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.3, 3.0), st.floats(0.3, 3.0), st.booleans())
def test_arena_exits_are_the_first_sample_outside(seed, half_x, top_z, lost):
    """When each vehicle first left the arena, from its extremes first: the same as testing
    every sample; a lost (NaN) position is never outside."""
    from formflight.studies.metrics import _arena_exits

    rng = np.random.default_rng(seed)
    t = np.arange(400) * 0.01
    pos = np.cumsum(rng.normal(0, 0.08, (400, 3, 3)), axis=0)
    if lost:
        pos[rng.integers(0, 400, 40), rng.integers(0, 3, 40)] = np.nan
    ar = {"x": [-half_x, half_x], "y": [-1.5, 1.0], "z": [0.0, top_z]}
    log = FlightLog(names=["a", "b", "c"], t=t, data=np.zeros((400, 3, LOG.SIZE)))
    out = (
        (pos[:, :, 0] < ar["x"][0])
        | (pos[:, :, 0] > ar["x"][1])
        | (pos[:, :, 1] < ar["y"][0])
        | (pos[:, :, 1] > ar["y"][1])
        | (pos[:, :, 2] > ar["z"][1])
    )
    want = {log.names[k]: float(t[np.argmax(out[:, k])]) for k in range(3) if out[:, k].any()}
    assert _arena_exits(log, pos, ar) == want
