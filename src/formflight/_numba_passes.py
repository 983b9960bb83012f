"""What formflight changes in numba's compiler, installed when numba is first imported for
formflight (:func:`formflight._jit.activate`): a rewrite that folds layout offsets to
constants before typing, and the mark on numba's propagation of a callee's exception that
lets its reference-count pruning work. Neither changes the arithmetic of any kernel.
"""

from __future__ import annotations

import operator
from typing import Any

from llvmlite import ir as llvm_ir
from numba.core import callconv, ir
from numba.core.rewrites import Rewrite, register_rewrite

from .layout import _LayoutMethods


@register_rewrite("before-inference")
class _FoldLayoutOffsets(Rewrite):
    """``LAYOUT.FIELD`` in a compiled function -> the constant offset, before typing, and the
    sums of such constants (``CS.REF + CH.OUT1 + 1``) -> one constant.

    numba would otherwise type each access as an attribute of a constant named tuple, lower
    it as a value extracted from a constant struct and type every addition of two offsets:
    the same machine code once LLVM has folded it, but typing and lowering work: a cold
    compile of the simulator in one process took 12.4-12.5 s without the rewrite against
    11.2-12.0 s with it (two interleaved pairs). With it the IR is what literal offsets gave
    (the layouts: :mod:`formflight.layout`)."""

    def match(self, func_ir: Any, block: Any, typemap: Any, calltypes: Any) -> bool:
        self.func_ir = func_ir
        self.block = block
        self.layouts = {}
        for inst in block.body:
            if isinstance(inst, ir.Assign) and isinstance(inst.value, ir.Expr) and inst.value.op == "getattr":
                try:
                    base = func_ir.get_definition(inst.value.value)
                except KeyError:
                    continue
                if isinstance(base, (ir.Global, ir.FreeVar)) and isinstance(base.value, _LayoutMethods):
                    self.layouts[inst.value.value.name] = base.value
        return bool(self.layouts)

    def apply(self) -> Any:
        consts: dict[str, int] = {}  # variables of this block that hold a known int
        touched: set[str] = set(self.layouts)  # variables whose only reads may be folded away
        for inst in self.block.body:
            if not isinstance(inst, ir.Assign):
                continue
            v = inst.value
            if isinstance(v, ir.Const) and type(v.value) is int:
                consts[inst.target.name] = v.value
            elif isinstance(v, ir.Expr) and v.op == "getattr" and v.value.name in self.layouts:
                off = getattr(self.layouts[v.value.name], v.attr, None)
                if type(off) is int:
                    inst.value = ir.Const(off, v.loc)
                    consts[inst.target.name] = off
            elif (
                isinstance(v, ir.Expr)
                and v.op in ("binop", "inplace_binop")
                and v.fn in (operator.add, operator.sub)
                and v.lhs.name in consts
                and v.rhs.name in consts
                and (v.lhs.name in touched or v.rhs.name in touched)
            ):
                a, b = consts[v.lhs.name], consts[v.rhs.name]
                inst.value = ir.Const(a + b if v.fn is operator.add else a - b, v.loc)
                consts[inst.target.name] = inst.value.value
                touched |= {v.lhs.name, v.rhs.name, inst.target.name}
        # the loads of the layouts and the partial sums are dead now: drop them, so that
        # they are neither typed nor lowered (numba's temporaries, "$...", are assigned once)
        used = {
            var.name
            for blk in self.func_ir.blocks.values()
            for i in blk.body
            for var in i.list_vars()
            if not (isinstance(i, ir.Assign) and i.target.name == var.name)
        }
        self.block.body = [
            i
            for i in self.block.body
            if not (
                isinstance(i, ir.Assign)
                and i.target.name in touched
                and i.target.name.startswith("$")
                and i.target.name not in used
            )
        ]
        return self.block


_propagate = callconv.CPUCallConv.return_status_propagate


def _return_status_propagate(self: Any, builder: Any, status: Any) -> None:
    """numba's propagation of a callee's exception (``CPUCallConv.return_status_propagate``),
    with its store of the exception marked ``numba_exception_output`` as numba marks the
    store of its own ``raise``.

    numba's reference-count pruning (``fanout_raise``) drops an array's increment and
    decrements when every path without the decrement raises; it knows a raising path by
    that mark. Unmarked, every call of a compiled function that could raise (any call
    numba does not inline) kept the reference counts of all the caller's arrays, paid at
    every call: in the mocap delivery stage, about 5 % of the paper loop. Only the mark is
    added (nothing else of numba's code changes): on the raising path nothing is
    decremented, with or without pruning, as for numba's own ``raise``."""
    block = builder.block
    start = len(block.instructions)
    _propagate(self, builder, status)
    excinfo = self._get_excinfo_argument(builder.function)
    for inst in block.instructions[start:]:
        if isinstance(inst, llvm_ir.StoreInstr) and inst.operands[1] is excinfo:
            inst.set_metadata("numba_exception_output", builder.module.add_metadata([llvm_ir.IntType(1)(1)]))


callconv.CPUCallConv.return_status_propagate = _return_status_propagate  # type: ignore[method-assign]
