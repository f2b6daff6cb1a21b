"""Timing helper shared by the module benchmarks (imported as a sibling: bench/ is the scripts' path)."""

from __future__ import annotations

import statistics
import timeit


def median_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` single calls, ms (timeit: GC off while timing)."""
    return 1e3 * statistics.median(timeit.repeat(fn, number=1, repeat=repeats))
