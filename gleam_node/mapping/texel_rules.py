"""Constants of the composition's definitions, shared by its numpy code and its numba kernels."""

EXACT_HIT_TEXELS = 1e-6
# Footprint side limits, texels: below, a sample is a point in one texel; above, it is capped (the
# rim of a ball, where one pixel sees many degrees, spreads no further than this).
MIN_FOOTPRINT_TEXELS = 1e-3
MAX_FOOTPRINT_TEXELS = 4.0
