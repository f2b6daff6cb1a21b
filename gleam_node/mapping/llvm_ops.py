"""Two LLVM operations numba does not emit by itself, so that per-sample kernel loops stay branch-free
and vectorise: ``select(cond, a, b)`` (``a if cond else b`` without a branch; numba lowers a conditional
expression to control flow) and ``sqrt(x)`` (the ``llvm.sqrt`` intrinsic; numba calls libm's sqrt,
which the vectoriser will not touch). Both are exact: IEEE select and correctly rounded square root.
"""

from __future__ import annotations

from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic


@intrinsic
def select(typingctx, cond, a, b):
    """``a if cond else b`` as one LLVM select (both sides are evaluated; neither may raise)."""
    if not isinstance(cond, types.Boolean):
        return None
    res = typingctx.unify_types(a, b)
    if not isinstance(res, (types.Integer, types.Float, types.Boolean)):
        return None

    def codegen(context, builder, sig, args):
        c, x, y = args
        return builder.select(c, context.cast(builder, x, a, res), context.cast(builder, y, b, res))

    return res(cond, a, b), codegen


@intrinsic
def sqrt(typingctx, x):
    """The correctly rounded square root of a float64 (NaN below zero), as ``llvm.sqrt.f64``."""
    if not isinstance(x, (types.Float, types.Integer)):
        return None

    def codegen(context, builder, sig, args):
        fn = builder.module.declare_intrinsic("llvm.sqrt", [ir.DoubleType()])
        return builder.call(fn, [context.cast(builder, args[0], x, types.float64)])

    return types.float64(x), codegen
