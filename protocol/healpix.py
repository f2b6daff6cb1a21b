"""HEALPix in the nested scheme (Górski et al. 2005), pure numpy: directions <-> pixel indices.

The sphere is cut into ``12 * nside**2`` pixels of equal area (``nside = 2**order``), numbered so
that pixels close in index are close on the sphere (a Z-order curve inside each of the 12 base
pixels): sorting directions by index groups neighbours, which is what the ``hpx_lc_rice`` sample
encoding relies on (protocol.dense). The index of a direction and the centre of a pixel are the
ones of the HEALPix reference library (``healpy.vec2pix(nside, x, y, z, nest=True)`` /
``healpy.pix2vec(nside, pix, nest=True)``), with theta measured from +z and phi from +x towards +y.

Arrays: directions (N, 3) float (any non-zero length), indices (N,) int64 in [0, 12 nside^2).
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_ORDER", "pixel_count", "directions_to_pixels", "pixels_to_directions"]

MAX_ORDER = 13  # nside 8192: 805 M pixels, 0.007 deg; indices fit 30 bits

# Per base pixel: its ring index in units of nside (north row 2, equator 3, south 4) and its
# longitude index in units of pi/4 (the reference library's jrll / jpll tables).
_JRLL = np.array([2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4], np.int64)
_JPLL = np.array([1, 3, 5, 7, 0, 2, 4, 6, 1, 3, 5, 7], np.int64)


def pixel_count(order: int) -> int:
    """12 * nside^2 for nside = 2**order."""
    return 12 << (2 * int(order))


def _check_order(order: int) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 0 <= order <= MAX_ORDER:
        raise ValueError(f"HEALPix order must be an int in [0, {MAX_ORDER}], got {order!r}")
    return int(order)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Bits 0..15 of ``v`` to the even bit positions 0..30 (Morton interleave)."""
    v = v.astype(np.int64) & 0xFFFF
    v = (v | (v << 8)) & 0x00FF00FF
    v = (v | (v << 4)) & 0x0F0F0F0F
    v = (v | (v << 2)) & 0x33333333
    v = (v | (v << 1)) & 0x55555555
    return v


def _compress_bits(v: np.ndarray) -> np.ndarray:
    """Inverse of _spread_bits: the even bits of ``v`` packed into bits 0..15."""
    v = v.astype(np.int64) & 0x55555555
    v = (v | (v >> 1)) & 0x33333333
    v = (v | (v >> 2)) & 0x0F0F0F0F
    v = (v | (v >> 4)) & 0x00FF00FF
    v = (v | (v >> 8)) & 0x0000FFFF
    return v


def directions_to_pixels(directions: np.ndarray, order: int) -> np.ndarray:
    """(N, 3) directions -> (N,) int64 nested pixel indices at ``nside = 2**order``."""
    order = _check_order(order)
    nside = 1 << order
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    norm = np.sqrt((d * d).sum(axis=1))
    z = np.clip(d[:, 2] / norm, -1.0, 1.0)
    phi = np.arctan2(d[:, 1], d[:, 0])
    za = np.abs(z)
    tt = np.mod(phi * (2.0 / np.pi), 4.0)  # in [0, 4)
    tt = np.where(tt >= 4.0, 0.0, tt)  # mod of a tiny negative rounds up to 4.0
    # Equatorial zone (|z| <= 2/3): the two edge-line indices.
    t1 = nside * (0.5 + tt)
    t2 = nside * (z * 0.75)
    jp = (t1 - t2).astype(np.int64)
    jm = (t1 + t2).astype(np.int64)
    ifp = jp >> order
    ifm = jm >> order
    face_eq = np.where(ifp == ifm, ifp | 4, np.where(ifp < ifm, ifp, ifm + 8))
    ix_eq = jm & (nside - 1)
    iy_eq = nside - (jp & (nside - 1)) - 1
    # Polar caps: sin(theta) directly near the poles, where 1 - |z| loses its digits.
    ntt = np.minimum(3, tt.astype(np.int64))
    tp = tt - ntt
    sth = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2) / norm
    tmp = np.where(za < 0.99, nside * np.sqrt(3.0 * np.maximum(1.0 - za, 0.0)), nside * sth / np.sqrt((1.0 + za) / 3.0))
    jp_p = np.minimum((tp * tmp).astype(np.int64), nside - 1)
    jm_p = np.minimum(((1.0 - tp) * tmp).astype(np.int64), nside - 1)
    north = z >= 0
    face_p = np.where(north, ntt, ntt + 8)
    ix_p = np.where(north, nside - jm_p - 1, jp_p)
    iy_p = np.where(north, nside - jp_p - 1, jm_p)
    polar = za > 2.0 / 3.0
    face = np.where(polar, face_p, face_eq)
    ix = np.where(polar, ix_p, ix_eq)
    iy = np.where(polar, iy_p, iy_eq)
    return (face << (2 * order)) + _spread_bits(ix) + (_spread_bits(iy) << 1)


def pixels_to_directions(pixels: np.ndarray, order: int, dtype=np.float64) -> np.ndarray:
    """(N,) nested pixel indices (taken modulo the pixel count) -> (N, 3) unit pixel centres."""
    order = _check_order(order)
    nside = 1 << order
    npix = pixel_count(order)
    p = np.mod(np.asarray(pixels, dtype=np.int64).reshape(-1), npix)
    face = p >> (2 * order)
    within = p & ((1 << (2 * order)) - 1)
    ix = _compress_bits(within)
    iy = _compress_bits(within >> 1)
    jr = (_JRLL[face] << order) - ix - iy - 1  # ring index of the centre, 1 .. 4 nside - 1
    fact2 = 4.0 / npix
    fact1 = (nside << 1) * fact2
    north = jr < nside
    south = jr > 3 * nside
    nr = np.where(north, jr, np.where(south, 4 * nside - jr, nside))
    cap = (nr * nr).astype(np.float64) * fact2  # 1 - |z| in the caps
    z = np.where(north, 1.0 - cap, np.where(south, cap - 1.0, (2 * nside - jr) * fact1))
    sth = np.where(north | south, np.sqrt(np.maximum(cap * (2.0 - cap), 0.0)), np.sqrt(np.maximum(1.0 - z * z, 0.0)))
    tmp = _JPLL[face] * nr + ix - iy
    tmp = np.where(tmp < 0, tmp + 8 * nr, tmp)
    phi = np.where(nr == nside, 0.75 * (np.pi / 2) * tmp * fact1, (0.5 * (np.pi / 2) * tmp) / np.maximum(nr, 1))
    out = np.empty((p.size, 3), dtype=dtype)
    out[:, 0] = sth * np.cos(phi)
    out[:, 1] = sth * np.sin(phi)
    out[:, 2] = z
    return out
