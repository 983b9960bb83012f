"""formflight.textfmt: the compiled CSV formatter writes exactly Python's ``%.4f``, ``%d`` and
``%.7g`` text (what the log's CSV files held before it), whatever the numbers."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from formflight import textfmt

KINDS = {"%.4f": textfmt.FIXED4, "%d": textfmt.INTEGER, "%.7g": textfmt.GENERAL7}


def python_text(table: np.ndarray, formats: list[str]) -> bytes:
    fmt = ",".join(formats) + "\n"
    return "".join(fmt % tuple(row) for row in table.tolist()).encode()


def compiled_text(table: np.ndarray, formats: list[str]) -> bytes:
    return textfmt.csv_rows(table, np.array([KINDS[f] for f in formats]))


def test_a_million_values_of_every_magnitude_give_pythons_text():
    rng = np.random.default_rng(11)
    n = 1_000_000
    vals = rng.normal(size=n) * 10.0 ** rng.integers(-30, 30, n)
    vals[::7] = np.round(vals[::7], 3)  # short decimals: trailing zeros to strip
    vals[::11] = rng.integers(-(10**9), 10**9, vals[::11].size)  # integers, exact and long
    table = vals[: (n // 50) * 50].reshape(-1, 50)
    table[:, 0] = np.abs(table[:, 0]) % 5000.0  # times
    table[:, 1] = np.trunc(table[:, 1]) % 1000.0  # a count
    formats = ["%.4f", "%d"] + ["%.7g"] * 48
    assert compiled_text(table, formats) == python_text(table, formats)


EDGES = [
    0.0,
    -0.0,
    0.5,
    1.5,
    -2.5,
    1e-4,
    1e-5,
    9.9999995e-5,
    0.00012345675,
    9.9999995,
    99999.995,
    123456.75,
    999999.95,
    9999999.5,
    1e6,
    1e7,
    1e16,
    1e22,
    1e23,
    1e100,
    1e-100,
    5e-324,
    2.2250738585072014e-308,
    1.7976931348623157e308,
    0.1,
    0.2,
    0.3,
    1 / 3,
    2 / 3,
    math.pi,
    1.0000005,
    1.0000015,
    1.2345675,
    8.5e-5,
    0.00015,
    2**53,
    2**53 + 2.0,
    -(2**63),
    1e18,
]


def test_the_edges_ties_and_specials_give_pythons_text():
    """Exact ties (``.5`` at the 7th digit), powers of ten either side of the switch to the
    exponent form, subnormals, the largest double, and not-a-number and infinities in
    the %g columns (Python formats the rows that hold them)."""
    vals = np.array(EDGES + [-v for v in EDGES] + [math.nan, math.inf, -math.inf])
    with np.errstate(invalid="ignore", over="ignore"):  # inf % x, the largest double * 10
        table = np.column_stack([np.abs(vals) % 1e12, np.zeros_like(vals), vals, vals * 10, vals / 10])
    formats = ["%.4f", "%d", "%.7g", "%.7g", "%.7g"]
    assert compiled_text(table, formats) == python_text(table, formats)


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=400, deadline=None)
@given(st.lists(finite, min_size=3, max_size=30), st.floats(0.0, 1e9), st.floats(-1e17, 1e17))
def test_any_finite_numbers_give_pythons_text(row, t, count):
    table = np.array([[t, count, *row]])
    formats = ["%.4f", "%d"] + ["%.7g"] * len(row)
    assert compiled_text(table, formats) == python_text(table, formats)


@settings(max_examples=300, deadline=None)
@given(st.integers(1_000_000, 9_999_999), st.integers(-40, 40), st.sampled_from([-1, 0, 1]))
def test_numbers_next_to_a_rounding_boundary_give_pythons_text(digits, exponent, nudge):
    """A half-way point at the eighth digit (``d.dddddd5 x 10**e``) and its neighbouring
    doubles: where one scaled product could round the wrong way."""
    x = float(f"{digits}5e{exponent}")
    for _ in range(abs(nudge)):
        x = math.nextafter(x, math.inf if nudge > 0 else -math.inf)
    table = np.array([[x * 1e-3 if abs(x) < 1e9 else 1.0, 0.0, x, -x]])
    formats = ["%.4f", "%d", "%.7g", "%.7g"]
    assert compiled_text(table, formats) == python_text(table, formats)
