"""What numba does not emit by itself, for the per-sample kernel loops of sampling (and mapping):
``select(cond, a, b)`` (``a if cond else b`` without a branch; numba lowers a conditional
expression to control flow) and ``sqrt(x)`` (the ``llvm.sqrt`` intrinsic; numba calls libm's sqrt,
which the vectoriser will not touch), so loops stay branch-free and vectorise; both are exact
(IEEE select, correctly rounded square root). And ``prefer_wide_vectors()``, so they vectorise
with the CPU's widest vectors.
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


@intrinsic
def prefer_wide_vectors(typingctx):
    """Let LLVM vectorise the loops of the function that calls it with the widest vectors the CPU
    has: the function attribute ``"prefer-vector-width"="512"`` (LLVM's default on CPUs with
    AVX-512 is 256-bit; measured 10-20 % faster for the sphere geometry and texel passes). No
    effect on CPUs without AVX-512; the results are the same (no reassociation)."""

    def codegen(context, builder, sig, args):
        # A string attribute: llvmlite's FunctionAttributes.add accepts only the names it knows, so
        # it goes into the underlying set; an llvmlite without that set just keeps LLVM's default.
        attributes = builder.function.attributes
        if isinstance(attributes, set):
            set.add(attributes, '"prefer-vector-width"="512"')
        return context.get_dummy_value()

    return types.none(), codegen
