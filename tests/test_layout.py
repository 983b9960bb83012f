"""The packed layouts (formflight.layout): offsets from widths, packing by name, and the rule
that keeps every offset in its one declaration (checked over every source file)."""

from __future__ import annotations

import ast
import importlib
import pickle
import pkgutil
from pathlib import Path

import numpy as np
import pytest

import formflight
from formflight.layout import _LayoutMethods, concat, layout

SRC = Path(formflight.__file__).resolve().parent
ROOT = SRC.parent.parent


def _all_layouts() -> dict[str, _LayoutMethods]:
    """Every layout declared in the package, by the name it is bound to."""
    found: dict[str, _LayoutMethods] = {}
    for info in pkgutil.walk_packages(formflight.__path__, "formflight."):
        if info.name.endswith("__main__"):
            continue
        mod = importlib.import_module(info.name)
        for name, value in vars(mod).items():
            if isinstance(value, _LayoutMethods) and getattr(type(value), "__module__", "") == info.name:
                assert name not in found, f"layout {name} declared twice"
                found[name] = value
    return found


LAYOUTS = _all_layouts()


def test_offsets_are_running_sums_of_widths() -> None:
    P = layout("PLayout", "demo", [("A", 3), ("B", 1), ("C", 2)])
    assert (P.A, P.B, P.C, P.SIZE) == (0, 3, 4, 6)
    assert P.span("A") == slice(0, 3) and P.widths["C"] == 2


def test_every_declared_layout_is_contiguous() -> None:
    assert {
        "CS",
        "CP",
        "MP",
        "GP",
        "CLK",
        "SP",
        "OP",
        "VP",
        "X",
        "MR",
        "LR",
        "CH",
        "PL",
        "SF",
        "TP",
        "TW",
        "LOG",
    } <= set(LAYOUTS)
    for name, lay in LAYOUTS.items():
        off = 0
        for field, w in lay.widths.items():
            assert getattr(lay, field) == off, (name, field)
            off += w
        assert off == lay.SIZE, name


def test_nested_layouts_fit_their_fields() -> None:
    cs, ch, pl = LAYOUTS["CS"], LAYOUTS["CH"], LAYOUTS["PL"]
    assert cs.widths["OWN"] == cs.widths["REF"] == ch.SIZE and cs.nested["OWN"] is ch
    assert cs.widths["PL"] == pl.SIZE and cs.nested["PL"] is pl
    tp, tw = LAYOUTS["TP"], LAYOUTS["TW"]
    assert (tp.KIND, tp.DURATION, tp.RAMP) == (tw.KIND, tw.DURATION, tw.RAMP)


def test_log_layout_is_the_log_files_columns() -> None:
    from formflight.log import LF, LOG, LOG_FIELDS

    assert len(LOG_FIELDS) == LOG.SIZE
    assert LOG_FIELDS[LOG.X : LOG.X + 3] == ("x", "y", "z")
    assert LF["thrust_cmd"] == LOG.THRUST and LF["f4"] == LOG.F + 3 and LF["sigma_y"] == LOG.SIGMA + 1


def test_pack_by_name_and_read_back() -> None:
    P = layout("PLayout", "demo row", [("A", 3), ("B", 1)])
    row = P.new(A=[1.0, 2.0, 3.0], B=4.0)
    assert row.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert row[P.B] == 4.0 and row[P.span("A")].tolist() == [1.0, 2.0, 3.0]
    rows = P.new(2, B=[5.0, 6.0])
    assert rows[:, P.B].tolist() == [5.0, 6.0]
    rows = P.pack(np.zeros((2, P.SIZE)), A=np.ones((2, 3)))
    assert rows[:, P.span("A")].sum() == 6.0


def test_pack_names_the_layout_field_and_width_on_bad_input() -> None:
    P = layout("PLayout", "demo row", [("A", 3), ("B", 1)])
    with pytest.raises(ValueError, match="demo row: no field 'C'"):
        P.new(C=1.0)
    with pytest.raises(ValueError, match=r"demo row: field 'A' holds 3 value\(s\), got shape \(2,\)"):
        P.new(A=[1.0, 2.0])


def test_bad_declarations_are_refused() -> None:
    with pytest.raises(ValueError, match="unique"):
        layout("QLayout", "dup", [("A", 1), ("A", 2)])
    with pytest.raises(ValueError, match="width of at least 1"):
        layout("QLayout", "empty", [("A", 0)])
    assert concat([("A", 1)], [("B", 2)]) == [("A", 1), ("B", 2)]


def test_a_layout_pickles_as_its_declaration() -> None:
    cs = LAYOUTS["CS"]
    back = pickle.loads(pickle.dumps(cs))
    assert tuple(back) == tuple(cs) and back.widths == cs.widths


def test_a_compiled_kernel_reads_a_layout_as_constants() -> None:
    from numba import njit

    P = layout("PLayout", "demo", [("A", 3), ("B", 1)])

    @njit
    def read(row: np.ndarray) -> float:
        return row[P.A + 2] * 10.0 + row[P.B] + P.SIZE

    assert read(np.array([0.0, 0.0, 7.0, 1.0])) == 75.0


# ---- the rule: no offset outside its declaration ----


def _field_of(node: ast.AST) -> tuple[str, str] | None:
    """(layout, field) when ``node`` is ``LAYOUT.FIELD`` with a declared layout."""
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in LAYOUTS:
        lay = LAYOUTS[node.value.id]
        if node.attr in lay.widths:
            return node.value.id, node.attr
    return None


def _offset_problems(tree: ast.AST, where: str) -> list[str]:
    """Offsets written as a layout's field plus a literal beyond the field's width (or any
    literal, for a field that holds another layout), or plus a field of a layout that is
    not the one the field holds."""
    problems: list[str] = []
    slice_uppers = {id(n.upper) for n in ast.walk(tree) if isinstance(n, ast.Slice) and n.upper is not None}

    def context(node: ast.AST) -> tuple[str, str] | None:
        """The field an offset expression points into, checking it on the way."""
        f = _field_of(node)
        if f is not None:
            return f
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
            inner = context(node.left)
            right = node.right
            if isinstance(right, ast.Constant) and isinstance(right.value, int) and inner is not None:
                lay, field = inner
                limit = LAYOUTS[lay].widths[field] + (1 if id(node) in slice_uppers else 0)
                if field in LAYOUTS[lay].nested or not 0 <= right.value < limit:
                    problems.append(f"{where}:{node.lineno}: {lay}.{field} + {right.value} (width {limit})")
                return inner
            rf = _field_of(right)
            if rf is not None:
                if inner is not None:
                    lay, field = inner
                    if LAYOUTS[lay].nested.get(field) is not LAYOUTS[rf[0]]:
                        problems.append(f"{where}:{node.lineno}: {lay}.{field} + {rf[0]}.{rf[1]}")
                return rf
        return None

    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp):
            context(node)
        elif isinstance(node, ast.Subscript):
            # a field that holds another layout, used as an index: its first slot, by position
            index = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
            for e in index:
                bounds = [e.lower, e.upper] if isinstance(e, ast.Slice) else [e]
                for b in bounds:
                    f = _field_of(b) if b is not None else None
                    if f is not None and f[1] in LAYOUTS[f[0]].nested:
                        problems.append(f"{where}:{node.lineno}: {f[0]}.{f[1]} used as an index")
    return problems


def _sources() -> list[Path]:
    return sorted(
        p
        for d in (SRC, ROOT / "tests", ROOT / "benchmarks", ROOT / "examples")
        if d.is_dir()
        for p in d.rglob("*.py")
        if p.name != "layout.py"
    )


def test_no_offset_is_written_outside_its_declaration() -> None:
    problems: list[str] = []
    for p in _sources():
        problems += _offset_problems(ast.parse(p.read_text()), str(p.relative_to(ROOT)))
    assert not problems, "offsets beyond their field:\n" + "\n".join(problems)


#: names the code gives arrays whose last axis is a layout's row
ROW_ARRAYS = {
    "x", "x0", "cs", "cp", "vp", "sp", "op", "mp", "gp", "sf", "tp", "lring", "mring", "lcount",
    "gusts", "ev", "log", "row", "clock", "noise", "mnoise",
}  # fmt: skip


def _literal_indices(tree: ast.AST, where: str) -> list[str]:
    """Subscripts of a row array (:data:`ROW_ARRAYS`, also as ``self.x``) whose last index
    is a literal number or a slice with literal bounds: an offset written by hand."""
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Subscript) or not isinstance(node.slice, ast.Tuple):
            continue
        v = node.value
        name = v.id if isinstance(v, ast.Name) else v.attr if isinstance(v, ast.Attribute) else ""
        if name not in ROW_ARRAYS:
            continue
        last = node.slice.elts[-1]
        bounds = [last.lower, last.upper] if isinstance(last, ast.Slice) else [last]
        if any(isinstance(b, ast.Constant) and isinstance(b.value, int) for b in bounds):
            out.append(f"{where}:{node.lineno}: {ast.unparse(node)}")
    return out


def test_no_row_is_indexed_by_a_literal_offset() -> None:
    problems: list[str] = []
    for p in _sources():
        if p.is_relative_to(SRC):
            problems += _literal_indices(ast.parse(p.read_text()), str(p.relative_to(ROOT)))
    assert not problems, "literal offsets:\n" + "\n".join(problems)
    assert _literal_indices(ast.parse("lring[i, slot, 5] = 1\ncs[:, 0:3] = 0\nq = x[i, X.P]\n"), "demo") == [
        "demo:1: lring[i, slot, 5]",
        "demo:2: cs[:, 0:3]",
    ]


def test_the_rule_catches_a_literal_offset() -> None:
    bad = ast.parse("x = cs[i, CS.REF + 4]\ny = cs[i, CS.R + 3]\nz = cs[i, CS.R : CS.R + 3]\n")
    assert len(_offset_problems(bad, "demo")) == 2
    nested = ast.parse("a = cs[i, CS.REF + CH.OUT1 + 2]\nb = cs[i, CS.R + CH.OUT1]\nc = cs[i, CS.OWN]\n")
    want = ["demo:2: CS.R + CH.OUT1", "demo:3: CS.OWN used as an index"]
    assert sorted(_offset_problems(nested, "demo")) == want


def test_no_hand_numbered_offsets_remain() -> None:
    import re

    old = re.compile(r"\b(CS|CP|MP|GP|SP|OP|VP|MR|LR|CH|PL|SF|TP)_[A-Z][A-Z0-9]*(_[A-Z0-9]+)* *= *\d")
    hits = [f"{p.relative_to(ROOT)}: {m.group(0)}" for p in _sources() for m in old.finditer(p.read_text())]
    assert not hits, hits


def test_offsets_reach_the_compiler_as_constants():
    """formflight._numba_passes's rewrite folds ``LAYOUT.FIELD`` and sums of offsets to constants
    before typing: the typed IR holds no named tuple and no attribute access."""
    import contextlib
    import io

    from numba import njit

    import formflight._numba_passes  # noqa: F401  # registers the rewrite for every compile

    cs = LAYOUTS["CS"]
    ch = LAYOUTS["CH"]

    @njit
    def read(row: np.ndarray) -> float:
        return row[cs.REF + ch.OUT1 + 1] + row[cs.SIZE - 1]

    row = np.arange(float(cs.SIZE))
    assert read(row) == row[cs.REF + ch.OUT1 + 1] + row[cs.SIZE - 1]
    typed = io.StringIO()
    with contextlib.redirect_stdout(typed):
        read.inspect_types()
    assert "CSLayout" not in typed.getvalue() and "getattr" not in typed.getvalue()
