"""Quality of an estimated environment against ground truth.

All errors are solid-angle weighted over cube-map texels (every direction counts equally,
whatever the face resolution) and taken over the three channels.

- ``rmse(est, truth)``: sqrt of the weighted mean squared error of linear radiance.
- ``rmse(est, truth, log=True)``: the same on ``ln(x + eps)``, ``eps = LOG_EPS_OF_MEAN`` x the
  truth's mean radiance (a floor that keeps black texels finite and is scale-invariant).
- ``psnr(est, truth)``: ``10 log10(peak^2 / mse)`` dB with ``peak`` = the truth's solid-angle
  weighted 99th-percentile channel value. HDR maps have tiny, very bright lights; using the max
  would let a sun pixel dominate the scale and make every estimate look excellent.
- ``psnr(..., log=True)``: on the log values above, ``peak`` = the range (max - min) of the
  truth's log values.
- ``coverage(sample_directions, within_deg)``: fraction of the sphere's solid angle within
  ``within_deg`` of a sample, measured on the texel centres of a cube map (``face_size`` 32 by
  default, texels of about 2.8°). Samples are first snapped to a fine texel grid (half a texel of
  a 4x finer grid, ~0.35° at 32) so thousands of nearly equal samples cost one dot product each.
- ``dominant_light_error_deg``: angle between ``lighting.dominant_light`` directions.
- ``sh9_irradiance_relative_error``: RMS over all normals of the SH9 irradiance error, divided by
  the RMS of the truth's SH9 irradiance.
- ``bright_energy_share(faces, 0.02)``: the share of a map's energy (luminance x solid angle) in its
  brightest 2 % of solid angle — how much of the light a map puts into its sources (a clipped sun
  spreads into the sky and this falls).
- ``sh9_band_powers``: ``P_l = sum_m L_lm^2`` per band and channel; ``band_power_ratio_errors``
  compares P1/P0 and P2/P0 (how directional the light is; independent of a camera's gain).
- ``truth_reference(full_faces)``: SH9, dominant light and bright share of the truth from the
  environment at full resolution; ``compare(..., reference=)`` scores against it.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from gleam_node.mapping import cubemap, lighting

log = logging.getLogger(__name__)

LOG_EPS_OF_MEAN = 1e-3
PSNR_PEAK_PERCENTILE = 99.0
COVERAGE_FACE_SIZE = 32
DEFAULT_WITHIN_DEG = 5.0
_FINE = 4  # samples are snapped to a grid this many times finer than the coverage texels
_NEAR_MAX_DEG = 10.0  # beyond: near blocks are most blocks; the chunked brute force is quicker
_CHUNK = 64


class MetricsInputError(ValueError):
    """Arrays of the wrong shape for a metric (the message says which)."""


def _faces(x: np.ndarray, where: str) -> np.ndarray:
    return cubemap.check_faces(x, where, MetricsInputError, np.float64)


def resample_faces(faces: np.ndarray, face_size: int) -> np.ndarray:
    """Faces (6, face_size, face_size, C) float32: solid-angle weighted texel means down (each
    texel keeps the light it covers, ``cubemap.downsample_faces``), bilinear up, per face."""
    f = np.asarray(faces, dtype=np.float32)
    if f.shape[1] == face_size:
        return f
    if face_size < f.shape[1]:
        return cubemap.downsample_faces(f, face_size)
    out = np.stack([cv2.resize(face, (face_size, face_size), interpolation=cv2.INTER_LINEAR) for face in f])
    return out.reshape(6, face_size, face_size, -1)


def _pair(estimate: np.ndarray, truth: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    est = _faces(estimate, where)
    tru = _faces(truth, where)
    if tru.shape != est.shape:
        tru = resample_faces(tru, est.shape[1]).astype(np.float64)
    w = cubemap.texel_solid_angles(est.shape[1])[..., None] / (4.0 * np.pi)
    return est, tru, np.broadcast_to(w, est.shape)


def _log_values(est: np.ndarray, tru: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    eps = max(LOG_EPS_OF_MEAN * float((np.maximum(tru, 0) * w).sum() / w.sum()), 1e-12)
    return np.log(np.maximum(est, 0) + eps), np.log(np.maximum(tru, 0) + eps)


def _mse(est, tru, w) -> float:
    return float(((est - tru) ** 2 * w).sum() / w.sum())


def rmse(estimate: np.ndarray, truth: np.ndarray, *, log: bool = False) -> float:
    """Solid-angle weighted RMSE of faces (6, R, R, 3) (truth resampled to the estimate's size)."""
    est, tru, w = _pair(estimate, truth, "rmse")
    if log:
        est, tru = _log_values(est, tru, w)
    return float(np.sqrt(_mse(est, tru, w)))


def _weighted_percentile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    order = np.argsort(values, axis=None)
    v = values.ravel()[order]
    cw = np.cumsum(weights.ravel()[order])
    return float(v[min(np.searchsorted(cw, q / 100.0 * cw[-1]), v.size - 1)])


def psnr(estimate: np.ndarray, truth: np.ndarray, *, log: bool = False) -> float:
    """PSNR in dB (peak defined in the module docstring); inf for a perfect estimate."""
    est, tru, w = _pair(estimate, truth, "psnr")
    if log:
        est, tru = _log_values(est, tru, w)
        peak = float(tru.max() - tru.min())
    else:
        peak = _weighted_percentile(tru, w, PSNR_PEAK_PERCENTILE)
    mse = _mse(est, tru, w)
    if mse == 0.0:
        return float("inf")
    if peak <= 0.0:
        return float("-inf")
    return float(10.0 * np.log10(peak * peak / mse))


def coverage_mask(
    sample_directions: np.ndarray, within_deg: float = DEFAULT_WITHIN_DEG, *, face_size: int = COVERAGE_FACE_SIZE
) -> np.ndarray:
    """Texels (6, R, R) bool whose centre is within within_deg of any sample direction (N, 3)."""
    if not within_deg >= 0:
        raise MetricsInputError(f"coverage: within_deg must be >= 0, got {within_deg}")
    d = np.asarray(sample_directions, dtype=np.float64).reshape(-1, 3)
    d = d[np.linalg.norm(d, axis=1) > 0]
    covered = np.zeros(6 * face_size * face_size, dtype=bool)
    if d.shape[0] == 0:
        return covered.reshape(6, face_size, face_size)
    # Samples snapped to a 4x finer texel grid: one per fine texel.
    fine = _FINE * face_size
    f, i, j = cubemap.directions_to_texels(d, fine)
    occupied = np.unique((f * fine + i) * fine + j)
    within_deg = float(min(within_deg, 180.0))
    grid = _unit_texel_directions(face_size)
    fine_dirs = _unit_texel_directions(fine)
    cos_limit = np.cos(np.radians(within_deg))
    if within_deg <= _NEAR_MAX_DEG and face_size % 2 == 0:
        # The fine texels in reach of each texel, from a table made once per size and angle (a brute
        # force against every occupied fine texel cost ~1 s and ~55 MB of scratch at 32 texels a face).
        indptr, indices = _coverage_neighbours(face_size, within_deg)
        has_sample = np.zeros(fine_dirs.shape[0], dtype=bool)
        has_sample[occupied] = True
        rows = np.flatnonzero(np.diff(indptr))  # texels with a fine texel in reach
        if rows.size:
            covered[rows] = np.logical_or.reduceat(has_sample[indices], indptr[rows])
        return covered.reshape(6, face_size, face_size)
    # Wide angles: most texels are covered by the first samples, so test the rest against them in chunks.
    fine_dirs = fine_dirs[occupied]
    for start in range(0, fine_dirs.shape[0], _CHUNK):
        todo = ~covered
        if not todo.any():
            break
        covered[todo] = (_dot3(grid[todo][:, None, :], fine_dirs[None, start : start + _CHUNK, :]) >= cos_limit).any(
            axis=1
        )
    return covered.reshape(6, face_size, face_size)


@functools.lru_cache(maxsize=4)
def _coverage_neighbours(face_size: int, within_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """CSR rows (indptr (T+1,) int64, indices int32) of the fine texels (a 4x finer grid) whose centres
    are within within_deg of each texel's centre (``_dot3 >= cos(within_deg)``, float64): ~1.3 M
    entries (5 MB) at 32 texels a face and 5°.

    Per block of 2 x 2 texels the candidates are the fine texels of the blocks near it: from a block's
    centre to its texel, to a fine texel in reach, to that one's texel and to its block, each step is
    at most the angle added to ``reach``, so the blocks left out hold nothing in reach."""
    fine = _FINE * face_size
    texels, fines = _unit_texel_directions(face_size), _unit_texel_directions(fine)
    blocks = _unit_texel_directions(face_size // 2)
    block_texels, texel_spread = _children(face_size // 2, blocks, texels, 2)
    texel_fines, fine_spread = _children(face_size, texels, fines, _FINE)
    block_fines = texel_fines[block_texels].reshape(blocks.shape[0], -1).astype(np.int32)  # (blocks, 64)
    cos_reach = np.cos(min(np.pi, np.radians(within_deg) + 2.0 * texel_spread + fine_spread + 1e-9))
    cos_limit = np.cos(np.radians(within_deg))
    rows: list[np.ndarray] = [np.empty(0, np.int32)] * texels.shape[0]
    for b in range(blocks.shape[0]):
        g = block_texels[b]
        candidates = block_fines[_dot3(blocks, blocks[b]) >= cos_reach].reshape(-1)
        k, c = np.nonzero(_dot3(texels[g][:, None, :], fines[candidates][None, :, :]) >= cos_limit)
        for texel, part in zip(g, np.split(candidates[c], np.cumsum(np.bincount(k, minlength=g.size))[:-1])):
            rows[texel] = part  # np.nonzero lists k in order: a texel's fine texels are one slice
    indptr = np.concatenate([[0], np.cumsum([r.size for r in rows])]).astype(np.int64)
    indices = np.concatenate(rows)
    indptr.setflags(write=False)
    indices.setflags(write=False)
    return indptr, indices


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products over the last axis (3) of broadcast arrays, always summed in the same order."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


@functools.lru_cache(maxsize=8)
def _unit_texel_directions(face_size: int) -> np.ndarray:
    """Read-only unit texel-centre directions (6 R R, 3) float64 (cached: every coverage uses them)."""
    d = cubemap.face_texel_directions(face_size).reshape(-1, 3).astype(np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d.setflags(write=False)
    return d


def _children(face_size: int, parent_dirs: np.ndarray, child_dirs: np.ndarray, factor: int) -> tuple[np.ndarray, float]:
    """((parents, factor²) texels of a grid ``factor`` times finer inside each texel of ``face_size``,
    the largest angle between a texel's centre and one of its children's)."""
    n = factor * face_size
    f, i, j = np.unravel_index(np.arange(6 * n * n), (6, n, n))
    parent = (f * face_size + i // factor) * face_size + j // factor
    children = np.argsort(parent, kind="stable").reshape(-1, factor * factor)
    spread = float(np.arccos(np.clip(_dot3(parent_dirs[parent], child_dirs), -1.0, 1.0)).max())
    return children, spread


def coverage(
    sample_directions: np.ndarray, within_deg: float = DEFAULT_WITHIN_DEG, *, face_size: int = COVERAGE_FACE_SIZE
) -> float:
    """Fraction in [0, 1] of the sphere's solid angle within within_deg of a sample (N, 3)."""
    mask = coverage_mask(sample_directions, within_deg, face_size=face_size).reshape(-1)
    _, w = cubemap.texel_geometry(face_size)
    return min(float(w[mask].sum() / (4.0 * np.pi)), 1.0)


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two non-zero 3-vectors."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def dominant_light_error_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Angle (deg) between the dominant-light directions of estimate and truth faces."""
    return angle_between_deg(
        lighting.dominant_light(_faces(estimate, "dominant_light_error_deg")).direction,
        lighting.dominant_light(_faces(truth, "dominant_light_error_deg")).direction,
    )


def sh9_irradiance_relative_error(estimate: np.ndarray, truth: np.ndarray, *, face_size: int = 16) -> float:
    """RMS SH9-irradiance error over all normals / RMS truth irradiance (0 = identical)."""
    e = lighting.sh9_coefficients(_faces(estimate, "sh9_irradiance_relative_error"))
    t = lighting.sh9_coefficients(_faces(truth, "sh9_irradiance_relative_error"))
    return _sh9_irradiance_error(e, t, face_size)


def _sh9_irradiance_error(e: np.ndarray, t: np.ndarray, face_size: int = 16) -> float:
    normals, w = cubemap.texel_geometry(face_size)
    normals = normals.astype(np.float64)
    ee = lighting.sh9_irradiance(e, normals)
    tt = lighting.sh9_irradiance(t, normals)
    num = float(((ee - tt) ** 2 * w[:, None]).sum())
    den = float((tt**2 * w[:, None]).sum())
    if den == 0.0:
        return 0.0 if num == 0.0 else float("inf")
    return float(np.sqrt(num / den))


def bright_energy_share(faces: np.ndarray, solid_angle_fraction: float = 0.02) -> float:
    """Share in [0, 1] of the map's energy in its brightest ``solid_angle_fraction`` of the sphere."""
    if not 0.0 < solid_angle_fraction <= 1.0:
        raise MetricsInputError(f"bright_energy_share: fraction must be in (0, 1], got {solid_angle_fraction}")
    f = _faces(faces, "bright_energy_share")
    lum = np.maximum(lighting.luminance(f), 0.0).reshape(-1)
    w = cubemap.texel_solid_angles(f.shape[1]).reshape(-1)
    order = np.argsort(-lum, kind="stable")
    n = int(np.searchsorted(np.cumsum(w[order]), solid_angle_fraction * 4.0 * np.pi)) + 1
    total = float((lum * w).sum())
    return float((lum[order[:n]] * w[order[:n]]).sum() / total) if total > 0 else 0.0


def sh9_band_powers(coeffs: np.ndarray) -> np.ndarray:
    """Power per SH band and channel (3, C) float64 of SH9 coefficients (9, C): ``P_l = sum_m L_lm^2``
    for l = 0, 1, 2. P1/P0 and P2/P0 say how directional the light is, whatever its scale or gain."""
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != 9:
        raise MetricsInputError(f"sh9_band_powers: coefficients must be (9, C), got {c.shape}")
    return np.stack([(c[0:1] ** 2).sum(axis=0), (c[1:4] ** 2).sum(axis=0), (c[4:9] ** 2).sum(axis=0)])


def band_power_ratio_errors(estimate_coeffs: np.ndarray, truth_coeffs: np.ndarray) -> np.ndarray:
    """Relative errors (2, C) of P1/P0 and P2/P0 per channel: ``(P_l/P_0)_est / (P_l/P_0)_truth - 1``."""
    pe, pt = sh9_band_powers(estimate_coeffs), sh9_band_powers(truth_coeffs)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = (pe[1:] / pe[:1]) / (pt[1:] / pt[:1])
    return ratio - 1.0


@dataclass(frozen=True)
class TruthReference:
    """What the scores compare against, taken once from an environment at full resolution (not from
    a coarse map, where a sun's few texels move its direction and its share): SH9 (9, 3), the
    dominant light's direction (3,), and the energy share of the brightest 2 % of solid angle."""

    sh9: np.ndarray
    light_direction: np.ndarray
    bright_share: float


def truth_reference(faces: np.ndarray, gain: np.ndarray | None = None) -> TruthReference:
    """The TruthReference of full-resolution faces (6, N, N, 3) (times a per-channel ``gain``)."""
    f = _faces(faces, "truth_reference")
    if gain is not None:
        f = f * np.asarray(gain, dtype=np.float64).reshape(1, 1, 1, 3)
    return TruthReference(
        lighting.sh9_coefficients(f),
        lighting.dominant_light(f).direction,
        bright_energy_share(f, BRIGHT_SHARE_FRACTION),
    )


BRIGHT_SHARE_FRACTION = 0.02


def compare(
    estimate_faces: np.ndarray,
    truth_faces: np.ndarray,
    sample_directions: np.ndarray | None = None,
    *,
    within_deg: float = DEFAULT_WITHIN_DEG,
    reference: TruthReference | None = None,
) -> dict:
    """All metrics in one dict; coverage only when sample directions are given.

    ``reference`` (``truth_reference`` of the environment at full resolution): the SH9, dominant
    light and bright share of the truth come from it instead of from ``truth_faces``.
    Besides the errors above: ``sh9_band_power_errors`` ({"P1/P0": [r, g, b], "P2/P0": [r, g, b]},
    relative), their largest magnitude ``sh9_band_power_max_error``, and ``bright_energy_share`` of
    the estimate against ``bright_energy_share_truth`` (``bright_energy_share_ratio`` = their ratio).
    JSON-ready: a non-finite value (PSNR of a perfect estimate) is reported as None. Of the two
    PSNRs read ``psnr_log_db``: ``psnr_linear_db`` of an HDR map is ruled by its few sun texels and is
    often negative for a good map.
    """
    est = _faces(estimate_faces, "compare")
    ref = reference if reference is not None else truth_reference(truth_faces)
    est_sh9 = lighting.sh9_coefficients(est)
    bands = band_power_ratio_errors(est_sh9, ref.sh9)
    share = bright_energy_share(est, BRIGHT_SHARE_FRACTION)
    out = {
        "rmse": rmse(estimate_faces, truth_faces),
        "rmse_log": rmse(estimate_faces, truth_faces, log=True),
        "psnr_linear_db": psnr(estimate_faces, truth_faces),
        "psnr_log_db": psnr(estimate_faces, truth_faces, log=True),
        "dominant_light_error_deg": angle_between_deg(lighting.dominant_light(est).direction, ref.light_direction),
        "sh9_irradiance_relative_error": _sh9_irradiance_error(est_sh9, ref.sh9),
        "sh9_band_power_max_error": float(np.max(np.abs(bands))) if np.all(np.isfinite(bands)) else float("inf"),
        "bright_energy_share": share,
        "bright_energy_share_truth": ref.bright_share,
        "bright_energy_share_ratio": share / ref.bright_share if ref.bright_share > 0 else float("nan"),
    }
    if sample_directions is not None:
        out["coverage"] = coverage(sample_directions, within_deg)
        out["coverage_within_deg"] = float(within_deg)
    out = {k: (v if np.isfinite(v) else None) for k, v in out.items()}
    out["sh9_band_power_errors"] = {
        name: [float(x) if np.isfinite(x) else None for x in row] for name, row in zip(("P1/P0", "P2/P0"), bands)
    }
    return out
