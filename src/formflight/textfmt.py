"""Numbers as CSV text at compiled speed: the same characters as Python's ``%.4f``, ``%d``
and ``%.7g`` (what ``numpy.savetxt`` writes with those formats), for the log's CSV files.

Formatting a paper run's log in Python (``numpy.savetxt``: ``%`` on every row) costs about
0.14 s per vehicle on the README's Xeon, the largest part of a cached ``simulate`` after
the imports (issue 13). :func:`format_table` writes the rows in compiled code: each number
is scaled to an integer of its significant digits with one correctly rounded
multiplication or division by an exact power of ten, then written digit by digit. That
integer is exact unless the scaled value lies within a few units in the last place of a
rounding boundary (``... .5``); such a number, a value outside the range where the powers
of ten are exact, and anything not finite mark the row, and :func:`csv_rows` formats the
marked rows with Python's ``%``, so the text is always Python's (``tests/test_textfmt.py``
compares them over millions of values, ties and edge cases included).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from . import aot
from ._jit import inline_kernel, kernel

#: column formats (``kinds`` of :func:`format_table`)
FIXED4, INTEGER, GENERAL7 = 0, 1, 2
_PYTHON = {FIXED4: "%.4f", INTEGER: "%d", GENERAL7: "%.7g"}
#: at most this many characters per value (``-1.234567e-100``) and its comma
_WIDTH = 16

_POW10 = np.array([10.0**k for k in range(23)])  # exact: every power of ten up to 1e22 is a double
_IPOW10 = np.array([10**k for k in range(19)], dtype=np.uint64)
_LOG10_2 = 0.30102999566398120


@inline_kernel
def _digits(out: np.ndarray, pos: int, n: int, width: int) -> int:
    """Write the integer ``n`` >= 0 with exactly ``width`` digits (zeros in front)."""
    u = np.uint64(n)  # unsigned: a division by 10 without Python's floor correction
    ten = np.uint64(10)
    for j in range(width - 1, -1, -1):
        q = u // ten
        out[pos + j] = 48 + (u - q * ten)
        u = q
    return pos + width


@inline_kernel
def _int_text(out: np.ndarray, pos: int, n: int) -> int:
    """Write the integer ``n`` >= 0 with no zeros in front."""
    u = np.uint64(n)
    w = 1
    while w < 19 and u >= _IPOW10[w]:
        w += 1
    return _digits(out, pos, n, w)


@inline_kernel
def _scaled(a: float, p: int) -> float:
    """``a * 10**p`` with one rounding (``p`` in -22..22), or -1 where it is not that."""
    if p >= 0:
        return a * _POW10[p] if p <= 22 else -1.0
    return a / _POW10[-p] if p >= -22 else -1.0


@inline_kernel
def _round_half(y: float) -> int:
    """``y`` (>= 0, < 2**53, a correctly rounded image of the true value) rounded to the
    nearest integer, or -1 when the true value may lie on the other side of the ``.5``
    boundary (within four units in the last place of ``y``)."""
    n = math.floor(y)
    frac = y - n  # exact
    tol = y * 8.881784197001252e-16 + 1e-300  # 4 ulp of y
    if abs(frac - 0.5) <= tol:
        return -1
    return int(n) + (1 if frac > 0.5 else 0)


@inline_kernel
def _general7(out: np.ndarray, pos: int, x: float) -> int:
    """Write ``'%.7g' % x``; returns the new position, or -1 (the row goes to Python)."""
    if not math.isfinite(x):
        return -1
    neg = math.copysign(1.0, x) < 0.0
    a = abs(x)
    if neg:
        out[pos] = 45  # '-'
        pos += 1
    if a == 0.0:
        out[pos] = 48
        return pos + 1
    # the decimal exponent from the binary one: at most one off, which the loop corrects
    e = int(math.floor((math.frexp(a)[1] - 1) * _LOG10_2))
    n = -1
    for _ in range(3):
        y = _scaled(a, 6 - e)
        if y < 0.0:
            return -1
        if y >= 1e7:
            e += 1
            continue
        if y < 1e6:
            e -= 1
            continue
        n = _round_half(y)
        break
    if n < 0:
        return -1
    if n == 10_000_000:  # rounded up to the next power of ten
        n = 1_000_000
        e += 1
    # the seven digits, then what %g keeps of them (no trailing zeros, no lone point)
    keep = 7
    u = np.uint64(n)
    ten = np.uint64(10)
    while keep > 1 and u % ten == 0:
        u //= ten
        keep -= 1
    n = int(u)
    if -4 <= e < 7:
        if e >= 0:
            if keep <= e + 1:  # an integer: its digits and the zeros up to the point
                pos = _int_text(out, pos, n)
                for _ in range(e + 1 - keep):
                    out[pos] = 48
                    pos += 1
                return pos
            scale = int(_IPOW10[keep - e - 1])
            head = n // scale
            pos = _int_text(out, pos, head)
            out[pos] = 46  # '.'
            return _digits(out, pos + 1, n - head * scale, keep - e - 1)
        out[pos] = 48
        out[pos + 1] = 46
        pos += 2
        for _ in range(-e - 1):
            out[pos] = 48
            pos += 1
        return _digits(out, pos, n, keep)
    scale = int(_IPOW10[keep - 1])
    lead = n // scale
    out[pos] = 48 + lead
    pos += 1
    if keep > 1:
        out[pos] = 46
        pos = _digits(out, pos + 1, n - lead * scale, keep - 1)
    out[pos] = 101  # 'e'
    out[pos + 1] = 45 if e < 0 else 43
    pos += 2
    ae = abs(e)
    return _digits(out, pos, ae, 2 if ae < 100 else 3)


@inline_kernel
def _fixed4(out: np.ndarray, pos: int, x: float) -> int:
    """Write ``'%.4f' % x``; returns the new position, or -1."""
    if not math.isfinite(x):
        return -1
    if math.copysign(1.0, x) < 0.0:
        out[pos] = 45
        pos += 1
    y = abs(x) * 1e4
    if y >= 9007199254740992.0:  # 2**53: no longer an exact integer part
        return -1
    n = _round_half(y)
    if n < 0:
        return -1
    pos = _int_text(out, pos, n // 10000)
    out[pos] = 46
    return _digits(out, pos + 1, n % 10000, 4)


@inline_kernel
def _integer(out: np.ndarray, pos: int, x: float) -> int:
    """Write ``'%d' % x`` (Python truncates a float towards zero); returns the new
    position, or -1."""
    if not math.isfinite(x) or abs(x) >= 1e18:
        return -1
    n = int(x)
    if n < 0:
        out[pos] = 45
        pos += 1
        n = -n
    return _int_text(out, pos, n)


@kernel
def format_table(
    table: np.ndarray, kinds: np.ndarray, out: np.ndarray, ends: np.ndarray, bad: np.ndarray
) -> int:
    """Write the rows of ``table`` (R, C) float64 as CSV lines (``,`` between values, ``\\n``
    after each row) into ``out`` (uint8, at least ``R * (C * 16 + 1)`` bytes), column ``c``
    in format ``kinds[c]`` (:data:`FIXED4`, :data:`INTEGER`, :data:`GENERAL7`). ``ends[r]``:
    the end of row ``r`` in ``out``; ``bad[r]`` = 1 where a value of row ``r`` must be
    formatted by Python (the row's bytes are then not that text). Returns the bytes used."""
    pos = 0
    for r in range(table.shape[0]):
        start = pos
        ok = True
        for c in range(table.shape[1]):
            if c > 0:
                out[pos] = 44  # ','
                pos += 1
            k = kinds[c]
            x = table[r, c]
            if k == GENERAL7:
                p = _general7(out, pos, x)
            elif k == FIXED4:
                p = _fixed4(out, pos, x)
            else:
                p = _integer(out, pos, x)
            if p < 0:
                ok = False
                p = pos
            pos = p
        out[pos] = 10  # '\n'
        pos += 1
        if not ok:
            pos = start + 1  # keep only a placeholder line ending
            out[start] = 10
        bad[r] = 0 if ok else 1
        ends[r] = pos
    return pos


def csv_rows(table: np.ndarray, kinds: np.ndarray, run: Callable[..., int] | None = None) -> bytes:
    """The CSV text of ``table`` (R, C) with the formats ``kinds`` (C,), as ``numpy.savetxt``
    would write it with ``delimiter=","`` and those formats: compiled (``run``:
    :func:`format_table` or the ahead-of-time module's copy, :func:`ahead_of_time`), with
    the rows it could not vouch for formatted by Python."""
    table = np.ascontiguousarray(table, dtype=np.float64)
    kinds = np.ascontiguousarray(kinds, dtype=np.int64)
    rows, cols = table.shape
    out = np.empty(rows * (cols * _WIDTH + 1), dtype=np.uint8)
    ends = np.empty(rows, dtype=np.int64)
    bad = np.empty(rows, dtype=np.uint8)
    used = (run or format_table)(table, kinds, out, ends, bad)
    text = out[:used].tobytes()
    if not bad.any():
        return text
    fmt = ",".join(_PYTHON[int(k)] for k in kinds) + "\n"
    parts = []
    start = 0
    for r in range(rows):
        end = int(ends[r])
        parts.append((fmt % tuple(table[r].tolist())).encode() if bad[r] else text[start:end])
        start = end
    return b"".join(parts)


def ahead_of_time() -> Callable[..., int] | None:
    """The ahead-of-time module's :func:`format_table` (:mod:`formflight.aot`), or None: the
    log writer then keeps ``numpy.savetxt`` rather than compile this on the JIT."""
    found = aot.export_for("formflight.textfmt:format_table")
    return None if found is None else found[0]
