"""numba kernels of ``gleam_node.capture.bracket.merge_bracket`` (its ``backend="numba"``).

A module of its own because the explicit signatures compile (or load from numba's cache) when it is
imported: only the numba backend imports it, so a node on the numpy kernels never waits for them.
``bracket._merge_float32`` does the same float32 operations in numpy (the tests compare them).
"""

from __future__ import annotations

import numba as nb
import numpy as np

# One pass per frame over its pixels (numpy would need ~10 full-image temporaries per frame, which
# cost more than rendering the frame); numba releases the GIL.
_F3 = nb.float32[:, :, ::1]
_B2 = nb.boolean[:, ::1]


@nb.njit(
    nb.void(_F3, _F3, _B2, _F3, nb.uint8[:, :, ::1], nb.boolean, _B2, nb.boolean, nb.float32, nb.float32[::1]),
    cache=True,
    nogil=True,
)
def accumulate(num, den, clipped, image, levels, use_levels, saturated, use_saturated, t, hat):  # pragma: no cover
    h, w = image.shape[0], image.shape[1]
    for y in range(h):
        for x in range(w):
            if use_saturated and saturated[y, x]:
                continue
            clipped[y, x] = False
            for c in range(3):
                weight = hat[levels[y, x, c]] if use_levels else np.float32(1.0)
                if weight > 0:
                    # w = hat * t and the value is image / t: w * value = hat * image.
                    num[y, x, c] += weight * image[y, x, c]
                    den[y, x, c] += weight * t


@nb.njit(nb.void(_F3, _F3, _B2, _F3, nb.float32, _F3, nb.float32, _F3), cache=True, nogil=True)
def finish(num, den, clipped, short_image, short_t, long_image, long_t, out):  # pragma: no cover
    h, w = out.shape[0], out.shape[1]
    for y in range(h):
        for x in range(w):
            for c in range(3):
                if den[y, x, c] > 0:
                    out[y, x, c] = num[y, x, c] / den[y, x, c]
                elif clipped[y, x]:
                    out[y, x, c] = short_image[y, x, c] / short_t
                else:
                    out[y, x, c] = long_image[y, x, c] / long_t
