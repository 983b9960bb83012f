"""Packed layouts: every flat float64 row the compiled code reads or writes, declared once,
by name.

A layout is a named tuple of offsets (``CS.R`` is where vehicle i's reference starts in
``cs[i]``), plus ``SIZE``, the row's length. The compiled kernels read fields by name
(``cs[i, CS.R + a]`` for component ``a`` of a 3-vector field); numba takes a module-level
named tuple of ints as a compile-time constant, so ``x[CS.R]`` compiles to the same machine
code as a literal offset. The Python side packs rows by field name
(:meth:`_LayoutMethods.pack`), with the width of every field checked.

The rule that keeps offsets in one place (checked by ``tests/test_layout.py`` over every
source file): outside this module and the declarations, an offset is a layout's field,
optionally plus a component index smaller than the field's width, or plus a field of the
nested layout the field holds (``CS.REF + CH.OUT1``). No literal offsets, no sizes written
out by hand.
"""

from __future__ import annotations

import sys
from collections import namedtuple
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np


class _LayoutMethods:
    """What every layout can do on the Python side (the compiled side only reads offsets)."""

    __slots__ = ()
    #: field name -> width (number of float64 slots)
    widths: dict[str, int]
    #: what the row holds, for error messages and docs
    title: str
    #: field name -> the layout it holds, for fields that hold another layout (once, or a
    #: table of several: entry k of field F starts at ``F + NESTED.SIZE * k``)
    nested: dict[str, Any]
    #: the declaration's (name, width) pairs, as given (for pickling)
    declared: dict[str, Any]

    def span(self, name: str) -> slice:
        """The slice of field ``name`` in a row."""
        off = getattr(self, name)
        return slice(off, off + self.widths[name])

    def pack(self, row: np.ndarray, **values: Any) -> np.ndarray:
        """Write fields into ``row`` (shape (SIZE,), or any array whose last axis is SIZE) by
        name: for a 1-wide field a scalar (or one per row), for a wider field a sequence of
        its width (or an array whose last axis is its width).
        Returns ``row``. A name the layout does not have, or a value of the wrong width,
        raises ValueError naming the layout, the field and what it holds."""
        for name, value in values.items():
            if name not in self.widths:
                raise ValueError(f"{self.title}: no field {name!r} (fields: {', '.join(self.widths)})")
            w = self.widths[name]
            v = np.asarray(value, dtype=float)
            if w == 1 and (v.ndim == 0 or v.shape == row.shape[:-1]):
                row[..., getattr(self, name)] = v  # one value, or one per row
            elif v.shape[-1:] == (w,):
                row[..., self.span(name)] = v
            else:
                raise ValueError(f"{self.title}: field {name!r} holds {w} value(s), got shape {v.shape}")
        return row

    def __reduce__(self) -> tuple:
        """Pickle as the declaration (the class is made by :func:`layout`)."""
        fields = tuple(self.declared.items())
        return (layout, (type(self).__name__, self.title, fields))

    def new(self, n: int | None = None, **values: Any) -> np.ndarray:
        """A zeroed row (SIZE,) or rows (n, SIZE), then :meth:`pack` of ``values``."""
        size: int = getattr(self, "SIZE")  # noqa: B009 - a field of the named tuple, unknown to the mixin
        return self.pack(np.zeros(size if n is None else (n, size)), **values)


def layout(typename: str, title: str, fields: Iterable[tuple[str, Any]]) -> Any:
    """Declare a packed layout: fields in row order as (NAME, width), where the width is a
    number of slots or another layout, which the field then holds (its offsets are added
    to the field's: ``CS.REF + CH.OUT1``), or ``(layout, n)``: a table of n entries of it
    (entry k starts at ``FIELD + LAYOUT.SIZE * k``).

    Returns an instance of a named-tuple class ``typename`` whose fields are the offsets
    (running sums of the widths) and ``SIZE``; by convention ``typename`` is the name the
    instance is bound to, suffixed ``Layout``. The class is recorded as defined in the
    declaring module, and an instance pickles as its declaration.

    >>> P = layout("PLayout", "demo", [("A", 3), ("B", 1)])
    >>> P.A, P.B, P.SIZE
    (0, 3, 4)
    """
    fields = list(fields)
    declared = dict(fields)
    nested = {n: (w if isinstance(w, _LayoutMethods) else w[0]) for n, w in fields if _holds_layout(w)}
    fields = [(n, _width(w)) for n, w in fields]
    names = [n for n, _ in fields]
    if len(set(names)) != len(names) or "SIZE" in names:
        raise ValueError(f"{title}: field names must be unique and not SIZE: {names}")
    if any(w < 1 for _, w in fields):
        raise ValueError(f"{title}: every field needs a width of at least 1: {fields}")
    offsets, off = [], 0
    for _, w in fields:
        offsets.append(off)
        off += w
    base = namedtuple(typename, [*names, "SIZE"])  # type: ignore[misc]  # a real tuple (numba reads its fields as constants)
    cls = type(
        typename,
        (_LayoutMethods, base),
        {"__slots__": (), "widths": dict(fields), "title": title, "nested": nested, "declared": declared},
    )
    caller = sys._getframe(1).f_globals.get("__name__", __name__)
    cls.__module__ = base.__module__ = caller
    return cls(*offsets, off)


def _holds_layout(w: Any) -> bool:
    return isinstance(w, _LayoutMethods) or (isinstance(w, tuple) and isinstance(w[0], _LayoutMethods))


def _width(w: Any) -> int:
    """Slots of a declared width: a number, a layout, or (layout, entries) for a table."""
    if isinstance(w, _LayoutMethods):
        return int(getattr(w, "SIZE"))  # noqa: B009
    if isinstance(w, tuple):
        lay, count = w
        if not (isinstance(count, int) and count >= 1):
            raise ValueError(f"a table of {lay.title} needs a whole number of entries >= 1, got {count!r}")
        return int(getattr(lay, "SIZE")) * count  # noqa: B009
    return w


def concat(*parts: Sequence[tuple[str, int]]) -> list[tuple[str, int]]:
    """Field lists joined in order (a layout that begins with another's header)."""
    return [f for p in parts for f in p]
