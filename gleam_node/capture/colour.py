"""The sRGB transfer curve (IEC 61966-2-1), both ways, on arrays of values in [0, 1].

One definition for everything that decodes 8-bit camera and file images or encodes previews.
Both keep the input's float dtype (callers pick the precision; lookup tables use float64).
"""

from __future__ import annotations

import functools

import numpy as np


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """Linear values (same shape and float dtype) of sRGB-encoded values in [0, 1]."""
    v = np.asarray(encoded)
    if not np.issubdtype(v.dtype, np.floating):
        v = v.astype(np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """sRGB-encoded values (same shape and float dtype) of linear values in [0, 1] (clip first)."""
    v = np.asarray(linear)
    if not np.issubdtype(v.dtype, np.floating):
        v = v.astype(np.float64)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1.0 / 2.4) - 0.055)


def _code_of(x: np.ndarray) -> np.ndarray:
    """8-bit code of linear values in [0, 1], computed as the encoders always did (in x's dtype)."""
    return np.round(linear_to_srgb(x) * 255.0)


@functools.cache
def _srgb8_tables(dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(code of each cell of LUT_CELLS, threshold above each code) for ``linear_to_srgb8`` in dtype.

    The thresholds are exact: for code k, the smallest value of the dtype whose ``_code_of`` is
    above k, found by bisection on the bit patterns (positive floats sort like their bits).
    """
    ftype = np.dtype(dtype)
    itype = np.dtype(f"u{ftype.itemsize}")
    target = np.arange(1, 256, dtype=np.float64)
    lo = np.zeros(255, itype)  # code(lo) < target
    hi = np.full(255, np.array(1.0, ftype).view(itype), itype)  # code(hi) >= target
    while np.any(hi - lo > 1):
        mid = lo + (hi - lo) // 2
        above = _code_of(mid.view(ftype)) >= target
        hi = np.where(above, mid, hi)
        lo = np.where(above, lo, mid)
    thresholds = np.append(hi.view(ftype), np.array(np.inf, ftype))  # code 255 has nothing above
    cells = (np.arange(_LUT_CELLS, dtype=np.float64) / _LUT_CELLS).astype(ftype)
    return np.searchsorted(thresholds, cells, side="right").astype(np.uint8), thresholds


# Cells of the coarse table: narrower than the closest two thresholds (~3e-4 apart near black),
# so a cell holds at most one and one comparison corrects its code.
_LUT_CELLS = 8192


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """uint8 sRGB codes (same shape) of linear float values in [0, 1] (clip first; finite).

    Equal to ``np.round(linear_to_srgb(v) * 255)`` in v's float dtype, value for value, at a fraction
    of its cost (a table look-up and one comparison instead of a power): the encoders of PNG outputs
    and previews use it.
    """
    v = np.asarray(linear)
    if v.dtype not in (np.float32, np.float64):
        v = v.astype(np.float64)
    codes, thresholds = _srgb8_tables(v.dtype.str)
    flat = v.reshape(-1)
    out = np.empty(flat.shape, np.uint8)
    for b0 in range(0, flat.size, _BLOCK):  # blocks: a few hundred kB of temporaries, not 3 x 8 B/value
        block = flat[b0 : b0 + _BLOCK]
        cell = np.minimum((block * _LUT_CELLS).astype(np.intp), _LUT_CELLS - 1)
        code = codes[cell]
        code += block >= thresholds[code]
        out[b0 : b0 + _BLOCK] = code
    return out.reshape(v.shape)


_BLOCK = 1 << 15
