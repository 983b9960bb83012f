"""Butterworth high-pass design, zero-phase SOS filtering and Welch PSD, without scipy.signal.

Importing ``scipy.signal`` costs up to about a second per command (0.45-0.65 s measured
here), for three calls the metrics make (:mod:`formflight.studies.metrics`). This module ports
exactly those three calls from scipy 1.17, following scipy's own code path and
floating-point operation order so that the results are *bit-identical*
(``tests/test_spectral.py`` checks them against scipy with exact equality):

- :func:`butter_highpass_sos` is ``scipy.signal.butter(order, fc, btype="highpass", fs=fs,
  output="sos")`` (``iirfilter`` -> ``buttap`` -> ``lp2hp_zpk`` on the prewarped cutoff ->
  ``bilinear_zpk`` -> ``zpk2sos`` with its "nearest" pairing and section ordering);
- :func:`sosfiltfilt` is ``scipy.signal.sosfiltfilt(sos, x, axis=0)`` with the defaults
  (odd extension of ``3 * ntaps`` samples, initial states from ``sosfilt_zi``); the
  recursive filter is a compiled kernel with the operation order of scipy's ``_sosfilt``;
- :func:`welch` is ``scipy.signal.welch(x, fs=fs, nperseg=nperseg, detrend=False,
  axis=-1)`` (periodic Hann window, half overlap, "density" scaling, one-sided, mean of
  the segments), as scipy computes it through ``csd`` and ``ShortTimeFFT``.

Only numpy (``numpy.fft`` is bit-identical to ``scipy.fft`` for these real transforms, and
``import scipy.fft`` alone costs about 0.15 s) and the project's numba kernel are used.
"""

from __future__ import annotations

import warnings
from functools import lru_cache

import numpy as np

from .._jit import inline_kernel, kernel

__all__ = ["butter_highpass_sos", "sosfiltfilt", "welch"]


# --- filter design (scipy.signal._filter_design) -------------------------------------------


def _cplxreal(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy's ``_cplxreal``: split ``z`` into one of each conjugate pair (positive imaginary
    part, pairs averaged) and the real values, both sorted."""
    z = np.atleast_1d(z)
    if z.size == 0:
        return z, z
    tol = 100 * np.finfo((1.0 * z).dtype).eps
    z = z[np.lexsort((abs(z.imag), z.real))]
    real_indices = abs(z.imag) <= tol * abs(z)
    zr = z[real_indices].real
    if len(zr) == len(z):
        return np.array([]), zr
    z = z[~real_indices]
    zp = z[z.imag > 0]
    zn = z[z.imag < 0]
    if len(zp) != len(zn):
        raise ValueError("Array contains complex value with no matching conjugate.")
    same_real = np.diff(zp.real) <= tol * abs(zp[:-1])
    diffs = np.diff(np.concatenate(([0], same_real, [0])))
    run_starts = np.nonzero(diffs > 0)[0]
    run_stops = np.nonzero(diffs < 0)[0]
    for i in range(len(run_starts)):
        start = run_starts[i]
        stop = run_stops[i] + 1
        for chunk in (zp[start:stop], zn[start:stop]):
            chunk[...] = chunk[np.lexsort([abs(chunk.imag)])]
    if any(abs(zp - zn.conj()) > tol * abs(zn)):
        raise ValueError("Array contains complex value with no matching conjugate.")
    zc = (zp + zn.conj()) / 2
    return zc, zr


def _poly(zeros: np.ndarray) -> np.ndarray:
    """scipy's ``_polyutils.poly`` (1-D ``np.poly``): coefficients of prod(s - zero), made real
    when the zeros are conjugate pairs."""
    if zeros.shape[0] == 0:
        return np.asarray(1.0, dtype=np.real(zeros).dtype)
    a = np.ones((1,), dtype=zeros.dtype)
    one = np.ones_like(zeros[0])
    for zero in zeros:
        a = np.convolve(a, np.stack((one, -zero)), mode="full")
    if np.iscomplexobj(a):
        roots = np.asarray(zeros, dtype=np.complex128)
        if np.all(np.sort(np.imag(roots)) == np.sort(np.imag(np.conj(roots)))):
            a = np.asarray(np.real(a), copy=True)
    return a


def _single_zpksos(z: list, p: list) -> np.ndarray:
    """scipy's ``_single_zpksos`` with unit gain (``zpk2tf`` then placement in a row of 6)."""
    za, pa = np.asarray(z), np.asarray(p)
    k = np.asarray(1, dtype=np.result_type(np.real(za), np.real(pa), 1))
    k = np.atleast_1d(k)
    za = np.atleast_1d(za)
    b = np.multiply(k, _poly(za))
    a = np.atleast_1d(np.asarray(_poly(pa)))
    sos = np.zeros(6)
    sos[3 - len(b) : 3] = b
    sos[6 - len(a) : 6] = a
    return sos


def _nearest_idx(fro: np.ndarray, to: complex, which: str) -> int:
    """scipy's ``_nearest_real_complex_idx``: index in ``fro`` of the element nearest ``to``
    that is real, complex or either (``which``)."""
    order = np.argsort(np.abs(fro - to))
    if which == "any":
        return int(order[0])
    mask = np.isreal(fro[order])
    if which == "complex":
        mask = ~mask
    return int(order[np.nonzero(mask)[0][0]])


def _idx_worst(p: np.ndarray) -> int:
    """Index of the pole nearest the unit circle (digital ``zpk2sos``)."""
    return int(np.argmin(np.abs(1 - np.abs(p))))


def _zpk2sos(z: np.ndarray, p: np.ndarray, k: float) -> np.ndarray:
    """scipy's ``zpk2sos(z, p, k)`` for a digital system, pairing ``"nearest"``."""
    kk = np.asarray(k)
    if len(z) == len(p) == 0:
        return np.asarray([[kk, 0.0, 0.0, 1.0, 0.0, 0.0]])
    p = np.concatenate((p, np.zeros(max(len(z) - len(p), 0))))
    z = np.concatenate((z, np.zeros(max(len(p) - len(z), 0))))
    n_sections = (max(len(p), len(z)) + 1) // 2
    if len(p) % 2 == 1:
        p = np.concatenate((p, [0.0]))
        z = np.concatenate((z, [0.0]))
    z = np.concatenate(_cplxreal(z))
    p = np.concatenate(_cplxreal(p))
    if not np.isreal(kk):
        raise ValueError("k must be real")
    kr = kk.real

    sos = np.zeros((n_sections, 6))
    for si in range(n_sections - 1, -1, -1):  # the "worst" poles go last
        p1_idx = _idx_worst(p)
        p1 = p[p1_idx]
        p = np.delete(p, p1_idx)
        if np.isreal(p1) and np.isreal(p).sum() == 0:
            # the last remaining real pole
            z1_idx = _nearest_idx(z, p1, "real")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _single_zpksos([z1, 0], [p1, 0])
        elif (
            len(p) + 1 == len(z) and not np.isreal(p1) and np.isreal(p).sum() == 1 and np.isreal(z).sum() == 1
        ):
            # one real pole and one real zero left: this pole takes a complex zero
            z1_idx = _nearest_idx(z, p1, "complex")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _single_zpksos([z1, z1.conj()], [p1, p1.conj()])
        else:
            if np.isreal(p1):
                prealidx = np.flatnonzero(np.isreal(p))
                p2_idx = prealidx[_idx_worst(p[prealidx])]
                p2 = p[p2_idx]
                p = np.delete(p, p2_idx)
            else:
                p2 = p1.conj()
            if len(z) > 0:
                z1_idx = _nearest_idx(z, p1, "any")
                z1 = z[z1_idx]
                z = np.delete(z, z1_idx)
                if not np.isreal(z1):
                    sos[si] = _single_zpksos([z1, z1.conj()], [p1, p2])
                elif len(z) > 0:
                    z2_idx = _nearest_idx(z, p1, "real")
                    z2 = z[z2_idx]
                    z = np.delete(z, z2_idx)
                    sos[si] = _single_zpksos([z1, z2], [p1, p2])
                else:
                    sos[si] = _single_zpksos([z1], [p1, p2])
            else:
                sos[si] = _single_zpksos([], [p1, p2])
    if len(p) or len(z):
        raise AssertionError("zpk2sos left poles or zeros unpaired")
    sos[0][:3] *= kr  # the gain goes into the first section
    return sos


def butter_highpass_sos(order: int, fc_hz: float, fs_hz: float) -> np.ndarray:
    """Digital Butterworth high-pass as second-order sections, bit-identical to
    ``scipy.signal.butter(order, fc_hz, btype="highpass", fs=fs_hz, output="sos")``.

    Args:
        order: filter order (a positive integer; odd orders get one first-order section,
            padded as scipy pads it).
        fc_hz: -3 dB cutoff frequency [Hz], ``0 < fc_hz < fs_hz / 2``.
        fs_hz: sampling frequency [Hz].

    Returns:
        ``sos`` (n_sections, 6), ``n_sections = (order + 1) // 2``: rows ``[b0, b1, b2, 1, a1,
        a2]`` (dimensionless), in scipy's order (poles nearest the unit circle last).
    """
    if isinstance(order, bool) or int(order) != order or order < 1:
        raise ValueError(f"filter order must be a positive integer, not {order!r}")
    N = int(order)
    fs = float(fs_hz)
    if not fs > 0:
        raise ValueError(f"sampling frequency must be positive, not {fs_hz!r}")
    # iirfilter: normalise to the Nyquist frequency (Wn as a float64 0-d array, as scipy)
    Wn = np.asarray(fc_hz, dtype=np.float64)
    Wn = Wn / (fs / 2)
    if Wn.ndim != 0:
        raise ValueError("a high-pass filter takes a single cutoff frequency")
    if not (Wn > 0 and Wn < 1):
        raise ValueError(f"cutoff must satisfy 0 < fc_hz < fs_hz/2 (fs={fs} -> fs/2={fs / 2})")
    # buttap: analog prototype, cutoff 1 rad/s
    z = np.asarray([], dtype=np.float64)
    m = np.arange(-N + 1, N, 2, dtype=np.float64)
    p = -np.exp(1j * np.pi * m / (2 * N))  # middle value 0 gives an exactly real pole
    k = 1.0
    # prewarp for the bilinear transform at the normalised rate fs = 2
    fs_n = 2.0
    warped = 2 * fs_n * np.tan(np.pi * Wn / fs_n)
    # lp2hp_zpk
    wo = float(warped)
    degree = p.shape[0] - z.shape[0]
    z_hp = wo / z
    p_hp = wo / p
    z_hp = np.concatenate((z_hp, np.zeros(degree)))
    k_hp = k * np.real(np.prod(-z) / np.prod(-p))
    # bilinear_zpk
    degree = p_hp.shape[0] - z_hp.shape[0]
    fs2 = 2.0 * fs_n
    z_z = (fs2 + z_hp) / (fs2 - z_hp)
    p_z = (fs2 + p_hp) / (fs2 - p_hp)
    z_z = np.concatenate((z_z, -np.ones(degree)))
    k_z = k_hp * np.real(np.prod(fs2 - z_hp) / np.prod(fs2 - p_hp))
    return _zpk2sos(z_z, p_z, k_z)


# --- zero-phase filtering (scipy.signal._signaltools) --------------------------------------


def _lfilter_zi(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """scipy's ``lfilter_zi``: steady-state initial state (n - 1,) of ``lfilter`` for a unit
    step input."""
    while a.shape[0] > 1 and a[0] == 0.0:
        a = a[1:]
    if a.shape[0] < 1:
        raise ValueError("There must be at least one nonzero `a` coefficient.")
    if a[0] != 1.0:
        b = b / a[0]
        a = a / a[0]
    n = max(a.shape[0], b.shape[0])
    if a.shape[0] < n:
        a = np.concatenate((a, np.zeros(n - a.shape[0], dtype=a.dtype)))
    elif b.shape[0] < n:
        b = np.concatenate((b, np.zeros(n - b.shape[0], dtype=b.dtype)))
    dt = np.result_type(a, b)
    # scipy.linalg.companion(a)
    first_row = -a[1:] / (1.0 * a[0:1])
    comp = np.zeros((n - 1, n - 1), dtype=first_row.dtype)
    comp[0, :] = first_row
    comp[np.arange(1, n - 1), np.arange(0, n - 2)] = 1
    IminusA = np.asarray(np.eye(n - 1) - comp.T, dtype=dt)
    B = b[1:] - a[1:] * b[0]
    return np.linalg.solve(IminusA, B)


def _sosfilt_zi(sos: np.ndarray) -> np.ndarray:
    """scipy's ``sosfilt_zi``: initial states (n_sections, 2) of the cascade's steady-state
    step response."""
    n_sections = sos.shape[0]
    zi = np.empty((n_sections, 2), dtype=sos.dtype)
    scale = 1.0
    for section in range(n_sections):
        b = sos[section, :3]
        a = sos[section, 3:]
        zi[section, ...] = scale * _lfilter_zi(b, a)
        scale *= np.sum(b) / np.sum(a)  # this section's DC gain
    return zi


@lru_cache(maxsize=32)
def _zi_for(sos_bytes: bytes, n_sections: int) -> np.ndarray:
    """:func:`_sosfilt_zi` of the sections whose float64 bytes are ``sos_bytes``, kept: the
    metrics filter every vehicle of every run with the same two designs (the array is not
    made read-only, which the ahead-of-time module's argument check would refuse; nothing
    writes it)."""
    return _sosfilt_zi(np.frombuffer(sos_bytes, dtype=np.float64).reshape(n_sections, 6))


@inline_kernel
def _cascade(
    sos: np.ndarray, zi: np.ndarray, st: np.ndarray, buf: np.ndarray, start: int, stop: int, step: int
) -> None:
    """One pass of the cascade ``sos`` over the rows ``buf[start:stop:step]`` of every column
    of ``buf`` (n, C) in place, from the states ``zi`` scaled by the pass's first sample of
    the column (``st`` (C, ns, 2): the states). Per column, sample and section the
    operations and their order are those of scipy's ``_sosfilt``; the columns advance
    together, so their independent recursions overlap in the CPU (about 2x faster for
    two to four columns than one column at a time, with the same results)."""
    n_c = buf.shape[1]
    for c in range(n_c):
        v = buf[start, c]
        for s in range(sos.shape[0]):
            st[c, s, 0] = zi[s, 0] * v
            st[c, s, 1] = zi[s, 1] * v
    for i in range(start, stop, step):
        for c in range(n_c):
            x_cur = buf[i, c]
            for s in range(sos.shape[0]):
                x_new = sos[s, 0] * x_cur + st[c, s, 0]
                st[c, s, 0] = sos[s, 1] * x_cur - sos[s, 4] * x_new + st[c, s, 1]
                st[c, s, 1] = sos[s, 2] * x_cur - sos[s, 5] * x_new
                x_cur = x_new
            buf[i, c] = x_cur


@kernel
def _sosfiltfilt_kernel(
    sos: np.ndarray, zi: np.ndarray, x: np.ndarray, edge: int, extended: bool
) -> np.ndarray:
    """Odd extension by ``edge``, forward then backward pass of the cascade ``sos`` (ns, 6)
    from the states ``zi`` (ns, 2) scaled by the first sample of each pass, then the
    extension cut off: x (T, C) -> y (T, C). With ``extended``, x (T + 2 edge, C) already
    holds the extension. Per sample and section, the operations and their order are those
    of scipy's ``_sosfilt`` (direct form II transposed)."""
    n_s = sos.shape[0]
    n_c = x.shape[1]
    n_t = x.shape[0] - 2 * edge if extended else x.shape[0]
    n = n_t + 2 * edge
    buf = np.empty((n, n_c))
    st = np.empty((n_c, n_s, 2))
    if extended:
        for i in range(n):
            for c in range(n_c):
                buf[i, c] = x[i, c]
    else:
        # odd extension (scipy's odd_ext): 2 x[0] - x[edge..1], x, 2 x[-1] - x[-2..-edge-1]
        for i in range(edge):
            for c in range(n_c):
                buf[i, c] = 2.0 * x[0, c] - x[edge - i, c]
        for i in range(n_t):
            for c in range(n_c):
                buf[edge + i, c] = x[i, c]
        for i in range(edge):
            for c in range(n_c):
                buf[edge + n_t + i, c] = 2.0 * x[n_t - 1, c] - x[n_t - 2 - i, c]
    _cascade(sos, zi, st, buf, 0, n, 1)  # forward, from zi * (first sample)
    _cascade(sos, zi, st, buf, n - 1, -1, -1)  # backward over the output, the same way
    return buf[edge : edge + n_t].copy()


def compile_kernel() -> None:
    """Compile (or load from the disk cache) the filter kernel for the argument types
    :func:`sosfiltfilt` calls it with: on a cold cache one of the two processes of
    :mod:`formflight.precompile` does this, as it does the loop's stages."""
    from numba import types

    a2 = types.Array(types.float64, 2, "C")
    # the argument types alone, as a call dispatches on them (a signature with its return
    # type would be a different cache entry)
    _sosfiltfilt_kernel.compile((a2, a2, a2, types.int64, types.boolean))


def sosfiltfilt(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Zero-phase (forward-backward) filtering along axis 0, bit-identical to
    ``scipy.signal.sosfiltfilt(sos, x, axis=0)`` with its defaults (``padtype="odd"``,
    ``padlen = 3 * ntaps``).

    Args:
        sos: second-order sections (n_sections, 6), float64, e.g. from
            :func:`butter_highpass_sos` (``sos[:, 3]`` must be 1).
        x: real signal (T,) or (T, C), samples along axis 0 (any units); T must exceed the
            padding, ``3 * (2 * n_sections + 1)`` samples (15 for a 4th-order filter),
            less 3 per section whose ``b2`` and ``a2`` are zero (odd orders' first-order section).

    Returns:
        The filtered signal, float64, the shape of ``x`` (same units), C-contiguous.
    """
    sos = np.atleast_2d(np.asarray(sos))
    if sos.dtype != np.float64:
        raise ValueError(f"sos must be float64 (as butter_highpass_sos returns it), not {sos.dtype}")
    sos = np.ascontiguousarray(sos)
    if sos.ndim != 2 or sos.shape[1] != 6:
        raise ValueError("sos array must be shape (n_sections, 6)")
    if not np.all(sos[:, 3] == 1):
        raise ValueError("sos[:, 3] should be all ones")
    xa = np.asarray(x)
    if np.iscomplexobj(xa) or np.result_type(xa, np.float64) != np.float64:
        raise ValueError(f"x must be real with a float64 result, not {xa.dtype}")
    if xa.ndim not in (1, 2):
        raise ValueError(f"x must be (T,) or (T, C), not {xa.shape}")
    n_sections = sos.shape[0]
    ntaps = 2 * n_sections + 1
    ntaps -= min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    edge = ntaps * 3
    if xa.shape[0] <= edge:
        raise ValueError(f"The length of the input vector x must be greater than padlen, which is {edge}.")
    x2 = xa.reshape(xa.shape[0], -1)
    zi = _zi_for(sos.tobytes(), n_sections)
    if x2.dtype == np.float64:
        y = _sosfiltfilt_kernel(sos, zi, np.ascontiguousarray(x2), edge, False)
    else:
        # scipy extends the signal in its own dtype (float32, integers) before filtering
        # in float64: do the same, then filter the extended signal
        ext = np.concatenate(
            (2 * x2[:1] - x2[edge:0:-1], x2, 2 * x2[-1:] - x2[-2 : -(edge + 2) : -1]), axis=0
        )
        ext64 = np.ascontiguousarray(ext, dtype=np.float64)
        y = _sosfiltfilt_kernel(sos, zi, ext64, edge, True)
    return y.reshape(xa.shape)


# --- Welch PSD (scipy.signal._spectral_py.csd -> ShortTimeFFT) -----------------------------


@lru_cache(maxsize=32)
def _psd_window(nperseg: int, fs: float) -> np.ndarray:
    """The periodic Hann window (nperseg,) scaled for a PSD as scipy's ``ShortTimeFFT``
    scales it (``win / sqrt(sum(win**2) * fs)``, the sum taken left to right)."""
    # general_hamming(M, 0.5, sym=False) -> general_cosine: a symmetric window of M + 1
    # points with its last point dropped
    if nperseg <= 1:
        win = np.ones(nperseg, dtype=np.float64)
    else:
        a = np.asarray([0.5, 1.0 - 0.5], dtype=np.float64)
        M = nperseg + 1
        fac = np.linspace(-np.pi, np.pi, M, dtype=np.float64)
        w = np.zeros(M, dtype=np.float64)
        for k in range(a.shape[0]):
            w += a[k] * np.cos(k * fac)
        win = w[:-1]
    T = 1 / fs
    w2 = win.real**2 + win.imag**2
    fac_psd = 1 / np.sqrt(sum(w2) / T)  # builtin sum, as scipy: sequential
    out = win * fac_psd
    out.setflags(write=False)
    return out


def welch(x: np.ndarray, fs: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    """Welch power spectral density along the last axis, bit-identical to
    ``scipy.signal.welch(x, fs=fs, nperseg=nperseg, detrend=False, axis=-1)``: periodic
    Hann window, ``nperseg // 2`` overlap, no detrending, one-sided density, mean over the
    ``(T - nperseg // 2) // (nperseg - nperseg // 2)`` segments.

    Args:
        x: real signal (..., T), e.g. (C, T) [u], samples along the last axis.
        fs: sampling frequency [Hz].
        nperseg: samples per segment; larger than T is cut to T with a warning, as scipy.

    Returns:
        ``(f, p)``: frequencies (nperseg // 2 + 1,) [Hz] and the PSD (..., nperseg // 2 + 1)
        [u^2/Hz]; ``f`` is float64, ``p`` float64 (float32 for a float32 ``x``, as scipy).
    """
    xa = np.asarray(x)
    if np.iscomplexobj(xa) or np.result_type(xa, np.float64) != np.float64:
        raise ValueError(f"x must be real with a float64 result (one-sided spectrum), not {xa.dtype}")
    if xa.ndim < 1 or xa.size == 0:
        raise ValueError(f"x must be a non-empty array (..., T), not {xa.shape}")
    n = xa.shape[-1]
    nper = int(nperseg)
    if nper < 1:
        raise ValueError(f"Parameter nperseg={nper} is not a positive integer!")
    if n < nper:
        warnings.warn(f"nperseg={nper} is greater than signal length {n}, using nperseg = {n}", stacklevel=2)
        nper = n
    if not fs > 0:
        raise ValueError(f"Sampling frequency fs={fs} must be positive!")
    win = _psd_window(nper, fs)
    noverlap = nper // 2
    hop = nper - noverlap
    n_seg = (n - noverlap) // hop
    xf = np.asarray(xa, dtype=np.float64)
    # segment k is x[..., k*hop : k*hop + nper] (all inside x for these offsets)
    segs = np.lib.stride_tricks.sliding_window_view(xf, nper, axis=-1)[..., : (n_seg - 1) * hop + 1 : hop, :]
    spec = np.fft.rfft(segs * win, n=nper, axis=-1)  # (..., n_seg, nf)
    power = spec.real**2 + spec.imag**2
    # scipy holds the spectrogram as (..., nf, n_seg), C-contiguous, and averages over its
    # last axis (pairwise summation): the same layout gives the same sums
    pxx = np.ascontiguousarray(np.swapaxes(power, -1, -2))
    pxx[..., 1 : -1 if nper % 2 == 0 else None, :] *= 2
    if pxx.shape[-1] > 1:
        pxx = pxx.mean(axis=-1)
    else:
        pxx = np.reshape(pxx, pxx.shape[:-1])
    # scipy casts to result_type(x, complex64) and takes the real part: float32 for float32
    # (and small integer) inputs, float64 otherwise; the computation itself is in float64
    out_dtype = np.finfo(np.result_type(xa.dtype, np.complex64)).dtype
    if pxx.dtype != out_dtype:
        pxx = pxx.astype(out_dtype)
    f = np.fft.rfftfreq(nper, 1 / fs)
    return f, pxx
