"""The LLVM operations of the kernels (gleam_node.sampling.llvm_ops): exact, and the vector-width
hint reaches LLVM without changing a result."""

from __future__ import annotations

import numba as nb
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.sampling.llvm_ops import prefer_wide_vectors, select, sqrt


@nb.njit
def _branch_free(x, lim):
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = select(x[i] > lim, sqrt(x[i]), -x[i])
    return out


@nb.njit
def _wide(x, lim):
    prefer_wide_vectors()
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = select(x[i] > lim, sqrt(x[i]), -x[i])
    return out


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-1e300, 1e300), min_size=1, max_size=200), st.floats(-10, 10))
def test_select_and_sqrt_are_exact_and_the_hint_changes_nothing(values, lim):
    x = np.array(values)
    with np.errstate(invalid="ignore"):
        want = np.where(x > lim, np.sqrt(x), -x)  # NaN below zero, as IEEE sqrt
    np.testing.assert_array_equal(_branch_free(x, lim), want)
    np.testing.assert_array_equal(_wide(x, lim), want)


def test_the_vector_width_hint_is_in_the_function_llvm_compiles():
    _wide(np.ones(4), 0.0)
    (ir,) = _wide.inspect_llvm().values()
    assert '"prefer-vector-width"="512"' in ir
    _branch_free(np.ones(4), 0.0)
    (plain,) = _branch_free.inspect_llvm().values()
    assert "prefer-vector-width" not in plain
