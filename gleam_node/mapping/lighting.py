"""Lighting summaries of a cube map: SH9 radiance coefficients, SH irradiance, the dominant light.

Frame: everything here is computed in the frame of the faces given (the cube's axes). For gleam's
cube maps that is the target frame (z out of the marker); for a Debevec probe loaded by
``envmaps.load_environment`` it is the probe frame, which is the frame Ramamoorthi & Hanrahan
2001 used (their published coefficients are reproduced up to exposure by the tests).

SH9 follows Ramamoorthi & Hanrahan 2001 exactly: order L00, L1-1, L10, L11, L2-2, L2-1, L20, L21,
L22 with the real basis
``Y00 = 0.282095``, ``Y1-1 = 0.488603 y``, ``Y10 = 0.488603 z``, ``Y11 = 0.488603 x``,
``Y2-2 = 1.092548 xy``, ``Y2-1 = 1.092548 yz``, ``Y20 = 0.315392 (3z^2 - 1)``,
``Y21 = 1.092548 xz``, ``Y22 = 0.546274 (x^2 - y^2)``, and ``L_lm = sum L(d) Y_lm(d) dOmega`` over
texels with their exact solid angles (``sh9_coefficients``), or over samples with the solid angle
each covers (``sh9_from_samples``). The dominant light integrates texels by their exact solid
angles too; composition (mode "mean") makes a texel the solid-angle weighted mean of its samples,
so a small bright source keeps its energy and size instead of spreading.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from gleam_node.mapping import cubemap

log = logging.getLogger(__name__)

SH9_ORDER = ("L00", "L1-1", "L10", "L11", "L2-2", "L2-1", "L20", "L21", "L22")
# Irradiance constants of Ramamoorthi & Hanrahan 2001, eq. 13.
C1, C2, C3, C4, C5 = 0.429043, 0.511664, 0.743125, 0.886227, 0.247708
LUMINANCE_RGB = np.array([0.2126, 0.7152, 0.0722])

# dominant_light parameters: the coarse face size used to find the peak (a small blur), the face
# size the light is chosen at, the cone around the peak searched for the light, and the fraction of
# the peak that still counts as the light.
PEAK_FACE_SIZE = 16
LIGHT_FACE_SIZE = 32
LIGHT_SEARCH_HALF_ANGLE_DEG = 25.0
LIGHT_THRESHOLD_OF_PEAK = 0.5


class LightingInputError(ValueError):
    """Faces or coefficients of the wrong shape (the message says which)."""


def _check_faces(faces: np.ndarray, where: str) -> np.ndarray:
    return cubemap.check_faces(faces, where, LightingInputError)


def sh9_basis(directions: np.ndarray) -> np.ndarray:
    """Real SH basis (N, 9) float64 at unit directions (N, 3), Ramamoorthi & Hanrahan's order."""
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack(
        [
            np.full_like(x, 0.282095),
            0.488603 * y,
            0.488603 * z,
            0.488603 * x,
            1.092548 * x * y,
            1.092548 * y * z,
            0.315392 * (3.0 * z * z - 1.0),
            1.092548 * x * z,
            0.546274 * (x * x - y * y),
        ],
        axis=-1,
    )


@functools.lru_cache(maxsize=8)
def _weighted_basis(face_size: int) -> np.ndarray:
    """Y_lm(texel) * solid angle, (6 R R, 9) float64, read-only."""
    d, solid_angles = cubemap.texel_geometry(face_size)  # (cached, shared with the other integrals)
    out = sh9_basis(d) * solid_angles[:, None]
    out.setflags(write=False)
    return out


def sh9_coefficients(faces: np.ndarray) -> np.ndarray:
    """SH9 radiance coefficients (9, 3) float64 (RGB) of faces (6, R, R, 3), in the faces' frame."""
    f = _check_faces(faces, "sh9_coefficients")
    return _weighted_basis(f.shape[1]).T @ f.reshape(-1, 3).astype(np.float64)


def sh9_from_samples(directions: np.ndarray, radiance: np.ndarray, solid_angle_sr: np.ndarray) -> np.ndarray:
    """SH9 radiance coefficients (9, 3) float64 straight from samples, each weighted by the solid
    angle it covers (``Samples.solid_angle_sr``): ``L_lm = sum L_i Y_lm(d_i) dOmega_i``.

    The samples' own solid angles, not a texel grid, so a small bright source counts exactly as
    much as it lights; directions the samples do not cover count as black.
    """
    d = np.asarray(directions, dtype=np.float64)
    rad = np.asarray(radiance, dtype=np.float64)
    w = np.asarray(solid_angle_sr, dtype=np.float64).reshape(-1)
    if d.ndim != 2 or d.shape[1] != 3 or rad.shape != d.shape or w.shape != (d.shape[0],):
        raise LightingInputError(
            f"sh9_from_samples: directions {d.shape}, radiance {rad.shape} and "
            f"solid angles {w.shape} must be (N, 3), (N, 3), (N,)"
        )
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return (sh9_basis(d) * w[:, None]).T @ rad


def sh9_irradiance(coeffs: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance (N, 3) float64 at unit normals (N, 3) from SH9 coefficients (9, 3).

    Ramamoorthi & Hanrahan 2001 eq. 13 (the quadratic form with c1..c5); the same units as
    integrating radiance times cos over the hemisphere (a white diffuse surface reflects E / pi).
    """
    c = np.asarray(coeffs, dtype=np.float64)
    if c.shape != (9, 3):
        raise LightingInputError(f"sh9_irradiance: coefficients must be (9, 3), got {c.shape}")
    n = np.asarray(normals, dtype=np.float64)
    x, y, z = n[..., 0:1], n[..., 1:2], n[..., 2:3]
    L00, L1m1, L10, L11, L2m2, L2m1, L20, L21, L22 = c
    return (
        C1 * L22 * (x * x - y * y)
        + C3 * L20 * z * z
        + C4 * L00
        - C5 * L20
        + 2.0 * C1 * (L2m2 * x * y + L21 * x * z + L2m1 * y * z)
        + 2.0 * C2 * (L11 * x + L1m1 * y + L10 * z)
    )


@dataclass(frozen=True)
class DominantLight:
    """The brightest compact light of an environment, in the faces' frame.

    direction (3,) unit, pointing from the scene to the light; colour (3,) RGB with max channel 1;
    intensity: the light's integrated luminance (sum of luminance x solid angle over its region,
    i.e. its illuminance on a surface facing it); angular_size_deg: apex angle of a cone with the
    region's solid angle; ambient (3,): mean radiance of everything else (solid-angle weighted);
    solid_angle_sr: the region's solid angle; integrated_rgb (3,): the light's radiance integrated
    over its solid angle, per channel (sum of radiance x solid angle: the irradiance it gives a
    surface facing it, for a small light). colour x intensity is *not* this: colour is normalised
    to its largest channel and intensity is the luminance of integrated_rgb.
    """

    direction: np.ndarray
    colour: np.ndarray
    intensity: float
    angular_size_deg: float
    ambient: np.ndarray
    solid_angle_sr: float
    integrated_rgb: np.ndarray
    lower_bound: bool = False  # the light's region holds clipped texels: its intensity is a lower bound


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance (...) of linear RGB (..., 3)."""
    return np.asarray(rgb, dtype=np.float64) @ LUMINANCE_RGB


def _brightest_source(
    chosen: np.ndarray, dirs: np.ndarray, energy: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """(the connected part of ``chosen`` (texels of a size² cube) whose texels and the ring around
    them hold the most energy, that part grown by the ring): two lights 20 degrees apart are two
    sources, and the main light is one of them, not the midpoint between them where there is none."""
    idx = np.flatnonzero(chosen)
    near_cos = np.cos(np.radians(1.5 * 90.0 / size))  # 8-neighbours are within 1.42 texel pitches
    adjacent = dirs[idx] @ dirs[idx].T >= near_cos
    label = np.full(idx.size, -1)
    for start in range(idx.size):
        if label[start] >= 0:
            continue
        label[start] = start
        todo = [start]
        while todo:
            k = todo.pop()
            for m in np.flatnonzero(adjacent[k] & (label < 0)):
                label[m] = start
                todo.append(m)

    def with_ring(lab: int) -> np.ndarray:  # a group and the texels next to it: all of a source
        return (dirs @ dirs[idx[label == lab]].T >= near_cos).any(axis=1)

    # A source's energy counted with its ring: a sun split over four texels, a quarter of it
    # each, must not lose to a dimmer one that happens to fill a texel.
    best = max(set(label.tolist()), key=lambda lab: float(energy[with_ring(lab)].sum()))
    part = np.zeros_like(chosen)
    part[idx[label == best]] = True
    return part, with_ring(best)


def dominant_light(faces: np.ndarray, clipped_mask: np.ndarray | None = None) -> DominantLight:
    """Find the dominant light of faces (6, R, R, 3); ``clipped_mask`` (6, R, R) bool marks texels
    whose value is a lower bound (``lower_bound`` is set when the light holds any).

    The light is chosen on the faces' solid-angle means at ``LIGHT_FACE_SIZE`` (texels of about
    2.8 degrees; maps that are coarser stay as they are), so a map and a finer one of the same
    light choose the same light: at full resolution a sun's brightest texels alone pass half its
    peak and its glow drops out, at 32² the glow is in.

    1. Blur a little: area-average the faces down to 16² and take the brightest texel's direction.
    2. Within a 25° cone around it, the analysis texels at least half as bright as the brightest
       analysis texel in that cone; of these, the connected group that holds the most energy is
       the light (two lights make two groups), with every texel of the faces next to it at least
       half as bright as the faces' brightest there.
    3. Direction = mean direction of the faces' own texels in the light and the ring around it,
       weighted by their luminance above the ring's median times their solid angle (at full
       resolution: a small sun's centre; at 32²: between the texels it lights); colour and
       intensity from their integrated radiance; the angular size from the light's texels that
       are at least half as bright as its brightest; ambient = mean radiance of all other texels.
    An environment with no light at all returns +z, zero intensity and zero ambient.
    """
    f = _check_faces(faces, "dominant_light").astype(np.float32)
    r = f.shape[1]
    d, w = cubemap.texel_geometry(r)
    rad = f.reshape(-1, 3).astype(np.float64)
    lum = np.maximum(luminance(rad), 0.0)
    coarse_size = min(PEAK_FACE_SIZE, r)
    coarse = np.stack([cv2.resize(face, (coarse_size, coarse_size), interpolation=cv2.INTER_AREA) for face in f])
    coarse_lum = luminance(coarse.reshape(-1, 3))
    if not np.any(coarse_lum > 0):
        return DominantLight(np.array([0.0, 0.0, 1.0]), np.ones(3), 0.0, 0.0, np.zeros(3), 0.0, np.zeros(3))
    coarse_dirs, _ = cubemap.texel_geometry(coarse_size)
    peak_dir = coarse_dirs[int(np.argmax(coarse_lum))]
    a = min(LIGHT_FACE_SIZE, r)
    if a == r:
        a_lum, a_dirs, in_a = lum, d, np.arange(d.shape[0])
    else:
        a_lum = np.maximum(luminance(cubemap.downsample_faces(f, a).reshape(-1, 3)), 0.0)
        a_dirs = cubemap.texel_geometry(a)[0]
        fa, ia, ja = cubemap.directions_to_texels(d, a)  # the analysis texel holding each texel
        in_a = (fa * a + ia) * a + ja
    window = a_dirs @ peak_dir >= np.cos(np.radians(LIGHT_SEARCH_HALF_ANGLE_DEG))
    peak = a_lum[window].max() if np.any(window) else 0.0
    chosen = window & (a_lum >= LIGHT_THRESHOLD_OF_PEAK * peak) & (a_lum > 0)
    if not np.any(chosen):
        chosen = window
    a_w = cubemap.texel_geometry(a)[1]
    chosen, grown = _brightest_source(chosen, a_dirs, a_lum * a_w, a)
    region = chosen[in_a]
    near = grown[in_a]
    if a != r:  # and the faces' own texels there at least half as bright as their peak (a disc's rim)
        region |= near & (lum >= LIGHT_THRESHOLD_OF_PEAK * lum[near].max()) & (lum > 0)
    # Direction: the centroid of the light's excess over its surroundings (the ring's median) in the
    # light and its ring, so a sun between texels is placed between them, not at the brighter's centre.
    ring = near & ~region
    floor = float(np.median(lum[ring])) if np.any(ring) else 0.0
    weights = (np.maximum(lum - floor, 0.0) * w)[near]
    if not weights.sum() > 0:
        weights = (lum * w)[near]
    mean_dir = (d[near] * weights[:, None]).sum(axis=0)
    norm = np.linalg.norm(mean_dir)
    direction = mean_dir / norm if norm > 0 else peak_dir.copy()
    integrated = (rad[region] * w[region, None]).sum(axis=0)
    top = integrated.max()
    colour = integrated / top if top > 0 else np.ones(3)
    core = region & (lum >= LIGHT_THRESHOLD_OF_PEAK * lum[region].max()) if a != r else region
    omega = float(w[core].sum())
    # Cone of solid angle omega: omega = 2 pi (1 - cos(half_angle)).
    half_angle = np.arccos(np.clip(1.0 - omega / (2.0 * np.pi), -1.0, 1.0))
    rest = ~region
    rest_omega = w[rest].sum()
    ambient = (rad[rest] * w[rest, None]).sum(axis=0) / rest_omega if rest_omega > 0 else np.zeros(3)
    return DominantLight(
        direction=direction,
        colour=colour,
        intensity=float(luminance(integrated)),
        angular_size_deg=float(np.degrees(2.0 * half_angle)),
        ambient=ambient,
        solid_angle_sr=omega,
        integrated_rgb=integrated,
        lower_bound=clipped_mask is not None and bool(np.asarray(clipped_mask, bool).reshape(-1)[region].any()),
    )
