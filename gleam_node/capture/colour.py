"""The sRGB transfer curve (IEC 61966-2-1), both ways, on arrays of values in [0, 1].

One definition for everything that decodes 8-bit camera and file images or encodes previews.
Both keep the input's float dtype (callers pick the precision; lookup tables use float64).
"""

from __future__ import annotations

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
