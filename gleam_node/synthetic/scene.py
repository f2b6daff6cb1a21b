"""A synthetic camera feed with ground truth: a chrome ball above its ArUco marker in a known HDR room.

The scene (target frame, z up): a table plane z = 0 in a plain colour, a white paper square with the
ArUco marker (DICT_4X4_50 id 0, the rig of ``target.synthetic_target()``) at the origin, and a
chrome sphere held above the marker. Everything else is the environment, a function of direction
only (lights at infinity): procedural by default (sky gradient, a sun with a clear dominant
direction, four coloured walls, a warm lamp that can switch off at ``lamp_off_s``) or a cubemap
(``env=PATH`` through ``gleam_node.mapping.envmaps.load_environment``).

With a target file (``synthetic:target=FILE``, or ``gleam-node run --camera synthetic --target FILE``)
the scene draws that target instead: its marker (dictionary, id, side) and its object, a sphere or a
mesh (drawn by gleam_node.synthetic.mesh); the orbit then centres between the marker and the object.

The ball's reflections look up the environment along the reflected direction and ignore the table,
so ``ground_truth_radiance(d, t)`` is exactly what a perfect sampler sees along d (times the ball's
reflectance and the sensor's exposure, which the sampler divides out / the frame's truth reports).

Rendering is vectorised: the paper and marker are drawn with one perspective warp supersampled 4x
and box-filtered (so corners land with sub-pixel accuracy for ArUco), the ball analytically over its
bounding box with pixels that average over their area where the light changes across them
(gleam_node.synthetic.pixels; ``pixel_area=0`` for centre rays only), the rest is one colour (or the environment where rays point above the horizon).
"""

from __future__ import annotations

import functools
import logging
import math
import pathlib
import threading
import time
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

from gleam_node.mapping import cubemap
from gleam_node.capture.frame import CameraError, CameraSource, Frame, frame_from_rgb8
from gleam_node.capture.colour import linear_to_srgb
from gleam_node.capture.intrinsics import Intrinsics, intrinsics_from_fov
from gleam_node.synthetic.pixels import area_sampled
from gleam_node.pose.target import (
    MeshObject,
    Target,
    load_target,
    SYNTHETIC_MARKER_SIDE_M,
    SYNTHETIC_REFLECTANCE,
    SYNTHETIC_SPHERE_CENTRE_M,
    SYNTHETIC_SPHERE_RADIUS_M,
    aruco_dictionary,
)

log = logging.getLogger(__name__)

_SKY_BAND_ROWS = 64
_SHADE_CHUNK_RAYS = 16384

_PAPER_SCALE = 1.6  # white paper side / marker side: ArUco needs a quiet zone around the border
_TEXTURE_CELL_PX = 32  # texels per marker bit
_SUPERSAMPLE = 4  # at most, per axis, for the paper/marker warp
_TABLE_RGB = np.array([0.32, 0.20, 0.11], dtype=np.float32)  # wood, linear
_PAPER_RGB = np.array([0.80, 0.80, 0.78], dtype=np.float32)
_INK_RGB = np.array([0.025, 0.025, 0.025], dtype=np.float32)
LOOK_AT_M = np.array([0.0, 0.0, 0.08])  # orbit centre: between the marker and the ball
FULL_FACE_SIZE = 256  # the procedural room's full-resolution faces (texels of ~0.35 degrees)
_MIN_MIP_SIZE = 4  # a cube-map environment's coarsest mip level
FOOTPRINT_EDGE_RATIO = 4.0  # pixels.area_sampled's refinement threshold where lookups average footprints


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _positive(text: str, key: str) -> float:
    """A finite number > 0 of a synthetic option, else ValueError naming the option."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"synthetic option {key}: {text!r} is not a number > 0")
    return value


def _room_gains(text: str) -> tuple[tuple[str, tuple[float, float, float]], ...]:
    """``id@r:g:b/id@g/...`` -> ((id, (r, g, b)), ...); ValueError on a bad entry."""
    out = []
    for entry in filter(None, text.split("/")):
        node, _, gain = entry.partition("@")
        values = tuple(_positive(v, "room_gains") for v in gain.split(":"))
        if not node or len(values) not in (1, 3):
            raise ValueError
        out.append((node, values * 3 if len(values) == 1 else values))
    return tuple(out)


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _unit_from_az_el(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


@dataclass(frozen=True)
class ProceduralEnvironment:
    """Radiance (linear RGB) as a function of direction and time; target frame, z up.

    The sun is a 2.5-degree-radius disk of radiance ``sun_radiance`` (far above 8-bit white), so it
    dominates the lighting; the lamp is a warm 6-degree disk that is off from ``lamp_off_s`` on.
    """

    sun_azimuth_deg: float = 40.0
    sun_elevation_deg: float = 50.0
    sun_radius_deg: float = 2.5
    sun_radiance: float = 250.0
    lamp_azimuth_deg: float = 215.0
    lamp_elevation_deg: float = 12.0
    lamp_radius_deg: float = 6.0
    lamp_radiance: float = 4.0
    lamp_off_s: float | None = None

    @property
    def sun_direction(self) -> np.ndarray:
        return _unit_from_az_el(self.sun_azimuth_deg, self.sun_elevation_deg)

    @property
    def lamp_direction(self) -> np.ndarray:
        return _unit_from_az_el(self.lamp_azimuth_deg, self.lamp_elevation_deg)

    def lamp_on(self, time_s: float) -> bool:
        return self.lamp_off_s is None or time_s < self.lamp_off_s

    def radiance(self, directions: np.ndarray, time_s: float = 0.0) -> np.ndarray:
        """Radiance (N, 3) float32 along unit directions (N, 3)."""
        d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        x, y, z = d[:, 0], d[:, 1], d[:, 2]
        up = np.clip(z, 0.0, 1.0)[:, None]
        sky = np.array([0.55, 0.62, 0.75], np.float32) + (
            np.array([0.10, 0.22, 0.60], np.float32) - np.array([0.55, 0.62, 0.75], np.float32)
        ) * np.sqrt(up)
        floor = np.array([0.16, 0.15, 0.13], np.float32) * (0.7 + 0.3 * np.clip(-z, 0.0, 1.0))[:, None]
        col = np.where((z >= 0)[:, None], sky, floor)
        # Four walls around the horizon, colours blended smoothly by azimuth (cos^4 lobes).
        wall_cols = np.array(
            [[0.55, 0.12, 0.08], [0.10, 0.42, 0.12], [0.10, 0.16, 0.55], [0.55, 0.48, 0.10]], np.float32
        )
        c, s = np.array([1, 0, -1, 0], np.float32), np.array([0, 1, 0, -1], np.float32)
        hx = x[:, None] * c + y[:, None] * s  # cos of azimuth difference times horizontal length
        lobes = np.maximum(hx, 0.0) ** 4 + 1e-6
        wall = (lobes @ wall_cols) / lobes.sum(axis=1, keepdims=True)
        band = _smoothstep(0.40, 0.25, np.abs(z))[:, None]
        col = col + (wall - col) * band
        col = col + self._disk(d, self.sun_direction, self.sun_radius_deg, 0.5) * (
            self.sun_radiance * np.array([1.0, 0.95, 0.85], np.float32)
        )
        if self.lamp_on(time_s):
            col = col + self._disk(d, self.lamp_direction, self.lamp_radius_deg, 1.0) * (
                self.lamp_radiance * np.array([1.0, 0.7, 0.4], np.float32)
            )
        return col.astype(np.float32, copy=False)

    @staticmethod
    def _disk(d: np.ndarray, centre: np.ndarray, radius_deg: float, edge_deg: float) -> np.ndarray:
        cos_a = d @ centre.astype(np.float32)
        lo, hi = math.cos(math.radians(radius_deg + edge_deg)), math.cos(math.radians(radius_deg - edge_deg))
        return _smoothstep(lo, hi, cos_a)[:, None]


@dataclass(frozen=True, eq=False)
class CubemapEnvironment:
    """An environment given as cubemap faces (6, R, R, 3) float32 in the target frame.

    ``radiance(d, t, footprint_sr)``: bilinear at the faces' resolution, or, given each ray's
    footprint (the solid angle a pixel's ray stands for), its average over about that much: the
    faces' solid-angle means at half, a quarter, ... the size (mip levels, made once), trilinear
    between the two levels around the footprint. So a pixel that reflects a light smaller than
    itself holds its share of it, as a sensor's pixel would.
    """

    faces: np.ndarray
    source: str = ""

    @functools.cached_property
    def _levels(self) -> list[np.ndarray]:
        levels = [np.ascontiguousarray(self.faces, dtype=np.float32)]
        while levels[-1].shape[1] >= 2 * _MIN_MIP_SIZE:
            levels.append(cubemap.downsample_faces(levels[-1], levels[-1].shape[1] // 2))
        return levels

    def radiance(self, directions: np.ndarray, time_s: float = 0.0, footprint_sr=None) -> np.ndarray:
        d = np.asarray(directions).reshape(-1, 3)
        if footprint_sr is None:
            return cubemap.sample_cubemap(self.faces, d)
        levels = self._levels
        size = self.faces.shape[1]
        mean_texel_sr = 4.0 * np.pi / (6.0 * size * size)
        fp = np.broadcast_to(np.asarray(footprint_sr, dtype=np.float64).reshape(-1), (d.shape[0],))
        level = np.clip(0.5 * np.log2(np.maximum(fp, 1e-30) / mean_texel_sr), 0.0, len(levels) - 1.0)
        lo = np.minimum(np.floor(level).astype(np.intp), len(levels) - 1)
        frac = (level - lo).astype(np.float32)[:, None]
        out = np.empty((d.shape[0], self.faces.shape[3]), np.float32)
        for k in np.unique(lo):
            sel = lo == k
            a = cubemap.sample_cubemap(levels[k], d[sel])
            if k + 1 < len(levels):
                a += frac[sel] * (cubemap.sample_cubemap(levels[k + 1], d[sel]) - a)
            out[sel] = a
        return out


def load_environment_file(path: str | pathlib.Path) -> CubemapEnvironment:
    """An environment file as a CubemapEnvironment, via gleam_node.mapping.envmaps (helper D's loader)."""
    from gleam_node.mapping.envmaps import load_environment

    return CubemapEnvironment(np.asarray(load_environment(path), dtype=np.float32), source=str(path))


def look_at_pose(camera_position_m: np.ndarray, look_at_m: np.ndarray = LOOK_AT_M) -> tuple[np.ndarray, np.ndarray]:
    """(rvec, tvec) (solvePnP convention) of an OpenCV camera at a position looking at a point, z up."""
    pos = np.asarray(camera_position_m, dtype=np.float64)
    forward = np.asarray(look_at_m, dtype=np.float64) - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:  # looking straight down: pick any right
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])  # rows: camera axes in the target frame
    rvec, _ = cv2.Rodrigues(rot)
    return rvec.reshape(3), -rot @ pos


def orbit_position(
    azimuth_deg: float, elevation_deg: float, distance_m: float, look_at_m: np.ndarray = LOOK_AT_M
) -> np.ndarray:
    return np.asarray(look_at_m, dtype=np.float64) + distance_m * _unit_from_az_el(azimuth_deg, elevation_deg)


class SyntheticScene:
    """The chrome-ball rig in an environment; renders linear radiance images and gives ground truth."""

    def __init__(
        self,
        environment: ProceduralEnvironment | CubemapEnvironment | None = None,
        *,
        marker_side_m: float = SYNTHETIC_MARKER_SIDE_M,
        sphere_centre_m=SYNTHETIC_SPHERE_CENTRE_M,
        sphere_radius_m: float = SYNTHETIC_SPHERE_RADIUS_M,
        reflectance=SYNTHETIC_REFLECTANCE,
        dictionary: str = "DICT_4X4_50",
        marker_id: int = 0,
        target: Target | None = None,
        pixel_area: bool = True,
        marker: bool = True,
    ) -> None:
        self.environment = environment if environment is not None else ProceduralEnvironment()
        self.marker = bool(marker)  # False: blank paper, so a camera finds no marker (its pose fails)
        self.mesh_object: MeshObject | None = None
        self.look_at_m = LOOK_AT_M
        self.pixel_area = bool(pixel_area)  # False: one ray per object pixel (exact values at pixel centres)
        if target is not None:  # the target file's marker and object replace the built-in rig
            if target.marker is None:
                raise ValueError(
                    f"target {target.target_id!r}: the synthetic scene draws marker targets only "
                    "(not [board] or [static_pose])"
                )
            dictionary, marker_id, marker_side_m = (
                target.marker.dictionary,
                target.marker.marker_id,
                target.marker.side_m,
            )
            reflectance = target.reflectance
            if isinstance(target.obj, MeshObject):
                self.mesh_object = target.obj
            else:
                sphere_centre_m, sphere_radius_m = target.obj.centre_m, target.obj.radius_m
            self.look_at_m = 0.5 * np.asarray(target.obj.bounding_centre_m, dtype=np.float64)
        self.marker_side_m = float(marker_side_m)
        self.sphere_centre_m = np.asarray(sphere_centre_m, dtype=np.float64)
        self.sphere_radius_m = float(sphere_radius_m)
        self.reflectance = np.asarray(reflectance, dtype=np.float32)
        self.paper_side_m = self.marker_side_m * _PAPER_SCALE
        self._texture = self._paper_texture(dictionary, marker_id)
        self._full_cache: dict[tuple[int, bool], np.ndarray] = {}
        self._full_lock = threading.Lock()  # the node scores its map in a worker thread

    # --- ground truth ---------------------------------------------------------------------------
    def ground_truth_radiance(self, directions: np.ndarray, time_s: float = 0.0) -> np.ndarray:
        """Environment radiance (N, 3) float32 along unit target-frame directions (N, 3)."""
        return self.environment.radiance(np.asarray(directions, dtype=np.float32).reshape(-1, 3), time_s)

    def ground_truth_range(
        self, directions: np.ndarray, half_angle_deg: float, time_s: float = 0.0, ring_points: int = 12
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-direction (min, max) (N, 3) float32 of the environment over a cone around each direction.

        Scores samples whose directions carry a known angular uncertainty (pose error): the centre plus
        rings at half and the full half-angle, ``ring_points`` each.
        """
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        ref = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        u = np.cross(d, ref)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(d, u)
        lo = hi = self.ground_truth_radiance(d, time_s)
        for frac in (0.5, 1.0):
            a = math.radians(half_angle_deg * frac)
            for phi in np.linspace(0.0, 2.0 * np.pi, ring_points, endpoint=False):
                q = math.cos(a) * d + math.sin(a) * (math.cos(phi) * u + math.sin(phi) * v)
                val = self.ground_truth_radiance(q, time_s)
                lo, hi = np.minimum(lo, val), np.maximum(hi, val)
        return lo, hi

    def environment_faces(self, time_s: float = 0.0) -> np.ndarray:
        """The environment at full resolution: faces (6, N, N, 3) float32, read-only, target frame.

        A cube-map environment's own faces (an HDRI at its native size, converted so that it keeps
        its light: gleam_node.mapping.envmaps); the procedural room at ``FULL_FACE_SIZE`` (texels of
        0.35 degrees, point-sampled: its lights have 0.5-degree soft edges, so that is their mean
        within 0.1 %). The scene's SH9, dominant light and energy shares come from these, not from
        a coarse map.
        """
        env = self.environment
        if isinstance(env, CubemapEnvironment):
            return env.faces
        key = (FULL_FACE_SIZE, env.lamp_on(time_s))  # the procedural room changes only with its lamp
        with self._full_lock:
            faces = self._full_cache.get(key)
            if faces is None:
                dirs = cubemap.face_texel_directions(FULL_FACE_SIZE).reshape(-1, 3)
                faces = self.ground_truth_radiance(dirs, time_s).reshape(6, FULL_FACE_SIZE, FULL_FACE_SIZE, 3)
                faces.setflags(write=False)
                self._full_cache[key] = faces
        return faces

    def ground_truth_cubemap(
        self, face_size: int, time_s: float = 0.0, *, supersample: int | None = None
    ) -> np.ndarray:
        """Faces (6, R, R, 3) float32 of the environment: each texel the solid-angle average of the
        full-resolution environment over it (``environment_faces``; every texel keeps the integral
        of radiance x solid angle it covers, a small sun included). ``supersample=k``: instead the
        plain mean of the environment at k x k points per texel (k = 1: its texel centres)."""
        if supersample is not None:
            n = face_size * supersample
            dirs = cubemap.face_texel_directions(n).reshape(-1, 3)
            values = self.ground_truth_radiance(dirs, time_s).reshape(
                6, face_size, supersample, face_size, supersample, 3
            )
            return values.mean(axis=(2, 4)).astype(np.float32)
        full = self.environment_faces(time_s)
        if face_size <= full.shape[1]:
            return cubemap.downsample_faces(full, face_size)
        dirs = cubemap.face_texel_directions(face_size).reshape(-1, 3)  # finer than the source: bilinear
        return self.ground_truth_radiance(dirs, time_s).reshape(6, face_size, face_size, 3)

    # --- rendering ------------------------------------------------------------------------------
    def _paper_texture(self, dictionary: str, marker_id: int) -> np.ndarray:
        marker_px = 6 * _TEXTURE_CELL_PX  # 4x4 bits + 1-bit black border each side
        marker = cv2.aruco.generateImageMarker(aruco_dictionary(dictionary), marker_id, marker_px, borderBits=1)
        paper_px = int(round(marker_px * _PAPER_SCALE))
        margin = (paper_px - marker_px) // 2
        paper_px = marker_px + 2 * margin
        self.paper_side_m = self.marker_side_m * paper_px / marker_px
        ink = np.zeros((paper_px, paper_px), np.float32)
        if self.marker:
            ink[margin : margin + marker_px, margin : margin + marker_px] = (marker < 128).astype(np.float32)
        return (_PAPER_RGB + ink[..., None] * (_INK_RGB - _PAPER_RGB)).astype(np.float32)

    def render(
        self, camera_pose: tuple[np.ndarray, np.ndarray], intrinsics: Intrinsics, time_s: float = 0.0
    ) -> np.ndarray:
        """Linear radiance image (H, W, 3) float32 seen by a camera at pose (rvec, tvec).

        Intrinsics must have no distortion (the synthetic camera is an ideal pinhole).
        """
        if intrinsics.has_distortion:
            raise ValueError("SyntheticScene.render draws through an ideal pinhole; give intrinsics without distortion")
        rvec, tvec = (np.asarray(v, dtype=np.float64).reshape(3) for v in camera_pose)
        rot, _ = cv2.Rodrigues(rvec)
        w, h = intrinsics.width, intrinsics.height
        kmat = intrinsics.camera_matrix
        image = np.empty((h, w, 3), np.float32)
        image[:] = _TABLE_RGB
        cam_pos = -rot.T @ tvec
        self._draw_sky(image, rot, cam_pos, intrinsics, time_s)
        self._draw_paper(image, rot, tvec, kmat)
        if self.mesh_object is not None:
            from gleam_node.synthetic.mesh import draw_mesh

            draw_mesh(
                image,
                self.mesh_object,
                self.reflectance,
                self.environment,
                rot,
                tvec,
                intrinsics,
                time_s,
                pixel_area=self.pixel_area,
            )
        else:
            self._draw_sphere(image, rot, tvec, intrinsics, time_s)
        return image

    def _draw_sky(self, image, rot, cam_pos, intrinsics, time_s) -> None:
        # Rays pointing above the horizon never hit the table; they see the environment.
        h, w = image.shape[:2]
        kinv = np.linalg.inv(intrinsics.camera_matrix)
        # z (up) component of a target-frame ray = row 2 of R^T times K^-1 [x y 1]; linear in x, y.
        a = rot.T[2] @ kinv  # (3,)
        corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], np.float64) @ a
        if np.all(corners < 0):
            return
        to_target = (rot.T @ kinv).T
        xs = np.arange(w)
        # In bands of rows: the rays of a whole 1080p sky were ~50 MB of float64 scratch at once.
        for y0 in range(0, h, _SKY_BAND_ROWS):
            ys = np.arange(y0, min(h, y0 + _SKY_BAND_ROWS))[:, None]
            up = a[0] * xs + a[1] * ys + a[2] >= 0
            if not np.any(up):
                continue
            yy, xx = np.nonzero(up)
            yy += y0
            rays = np.stack([xx, yy, np.ones_like(xx)], axis=-1).astype(np.float64) @ to_target
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            image[yy, xx] = self.environment.radiance(rays, time_s)

    def _draw_paper(self, image, rot, tvec, kmat) -> None:
        h, w = image.shape[:2]
        half = self.paper_side_m / 2
        corners = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
        cam = corners @ rot.T + tvec
        if np.any(cam[:, 2] <= 1e-6):
            return
        proj = cam @ kmat.T
        px = proj[:, :2] / proj[:, 2:]
        x0, y0 = max(int(math.floor(px[:, 0].min())) - 1, 0), max(int(math.floor(px[:, 1].min())) - 1, 0)
        x1, y1 = min(int(math.ceil(px[:, 0].max())) + 2, w), min(int(math.ceil(px[:, 1].max())) + 2, h)
        if x1 <= x0 or y1 <= y0:
            return
        n = self._texture.shape[0]
        s = self.paper_side_m / n
        # texture texel centre (u, v) -> table point (X, Y): X = (u + .5) s - half, Y = half - (v + .5) s
        a = np.array([[s, 0, 0.5 * s - half], [0, -s, half - 0.5 * s], [0, 0, 1]])
        hom = kmat @ np.column_stack([rot[:, 0], rot[:, 1], tvec]) @ a  # texel -> image pixel
        # Supersample where the texture is minified (small, far markers); up close it is magnified
        # and bilinear filtering already gives sub-pixel edges.
        extent_px = max(x1 - x0, y1 - y0)
        ss = int(np.clip(math.ceil(2.0 * n / max(extent_px, 1)), 1, _SUPERSAMPLE))
        # image pixel -> supersampled pixel of the bbox: X' = S (x - x0 + 0.5) - 0.5
        b = np.array([[ss, 0, ss * (0.5 - x0) - 0.5], [0, ss, ss * (0.5 - y0) - 0.5], [0, 0, 1]])
        m = b @ hom
        big = cv2.warpPerspective(
            self._texture,
            m,
            (ss * (x1 - x0), ss * (y1 - y0)),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=tuple(float(c) for c in _TABLE_RGB),
        )
        image[y0:y1, x0:x1] = big if ss == 1 else cv2.resize(big, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)

    def sphere_footprint(self, rot, tvec, intrinsics: Intrinsics) -> tuple[int, int, int, int] | None:
        """Pixel bbox (x0, y0, x1, y1), end-exclusive, containing the ball's image; None if off-screen."""
        return sphere_bbox(self.sphere_centre_m, self.sphere_radius_m, rot, tvec, intrinsics)

    def _draw_sphere(self, image, rot, tvec, intrinsics, time_s) -> None:
        box = self.sphere_footprint(rot, tvec, intrinsics)
        if box is None:
            return
        x0, y0, x1, y1 = box
        centre_cam = rot @ self.sphere_centre_m + tvec
        kinv = np.linalg.inv(intrinsics.camera_matrix)

        footprints = isinstance(self.environment, CubemapEnvironment) and self.pixel_area
        pixel_sr = 1.0 / (float(intrinsics.camera_matrix[0, 0]) * float(intrinsics.camera_matrix[1, 1]))
        r2 = self.sphere_radius_m**2

        def shade(px: np.ndarray, py: np.ndarray, area) -> tuple[np.ndarray, np.ndarray]:
            if px.size > _SHADE_CHUNK_RAYS:  # in chunks: a 1080p ball's rays took ~26 MB of scratch at once
                area = np.broadcast_to(area, px.shape)
                parts = [
                    shade(px[i : i + _SHADE_CHUNK_RAYS], py[i : i + _SHADE_CHUNK_RAYS], area[i : i + _SHADE_CHUNK_RAYS])
                    for i in range(0, px.size, _SHADE_CHUNK_RAYS)
                ]
                return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
            rays = np.stack([px, py, np.ones_like(px)], axis=-1) @ kinv.T
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            hit, normal, valid = ray_sphere(rays, centre_cam, self.sphere_radius_m)
            rgb = np.zeros((px.size, 3), np.float32)
            d, n = rays[valid], normal[valid]
            refl = d - 2.0 * np.sum(d * n, axis=1, keepdims=True) * n
            if footprints:
                # A mirror sphere maps image area to reflected solid angle at 4 t^2 / r^2 per unit of
                # the camera's solid angle (t: distance to the hit; cos^3 of the off-axis angle: a
                # pixel's solid angle), whatever the incidence.
                t2 = np.sum(hit[valid] ** 2, axis=1)
                fp = 4.0 * np.broadcast_to(area, px.shape)[valid] * pixel_sr * d[:, 2] ** 3 * t2 / r2
                rgb[valid] = self.environment.radiance(refl @ rot, time_s, fp)
            else:
                rgb[valid] = self.environment.radiance(refl @ rot, time_s)  # R^T r for row vectors
            return rgb, valid

        # Each pixel averages the light over its area, as a sensor's does (gleam_node.synthetic.pixels).
        # A footprint lookup is already the pixel's mean up to the mip's blur: refine only where the
        # light jumps (a sun, a lamp), not at every texture edge of an HDRI.
        ratio = (FOOTPRINT_EDGE_RATIO if footprints else None) if self.pixel_area else np.inf
        values, drawn = area_sampled(shade, x0, y0, x1, y1, edge_ratio=ratio)
        region = image[y0:y1, x0:x1]
        region[drawn] = values[drawn] * self.reflectance


def sphere_bbox(centre_m, radius_m, rot, tvec, intrinsics: Intrinsics):
    """Conservative pixel bbox (x0, y0, x1, y1) end-exclusive of a sphere's image, or None."""
    c = rot @ np.asarray(centre_m, dtype=np.float64) + tvec
    if c[2] <= radius_m * 1.05:
        return None
    offs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64) * radius_m
    pts = c + offs
    if np.any(pts[:, 2] <= 1e-6):
        return None
    if intrinsics.has_distortion:
        img, _ = cv2.projectPoints(
            pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.camera_matrix, intrinsics.dist_coeffs
        )
        img = img.reshape(-1, 2)
    else:
        p = pts @ intrinsics.camera_matrix.T
        img = p[:, :2] / p[:, 2:]
    x0 = max(int(math.floor(img[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(img[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(img[:, 0].max())) + 2, intrinsics.width)
    y1 = min(int(math.ceil(img[:, 1].max())) + 2, intrinsics.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def ray_sphere(rays: np.ndarray, centre: np.ndarray, radius: float):
    """Nearest hits of unit rays (N, 3) from the origin on a sphere: (hit (N,3), normal (N,3), valid (N,))."""
    b = rays @ centre  # t^2 - 2 b t + |c|^2 - r^2 = 0
    disc = b * b - (centre @ centre - radius * radius)
    valid = disc > 0.0
    t = b - np.sqrt(np.where(valid, disc, 0.0))
    valid &= t > 0
    hit = rays * t[:, None]
    normal = (hit - centre) / radius
    return hit, normal, valid


# --- sensor and the camera source -----------------------------------------------------------------

_SRGB_LEVELS = 4096
_SRGB_CHUNK = 1 << 18


def _linear_to_srgb8_lut() -> np.ndarray:
    x = np.linspace(0.0, 1.0, _SRGB_LEVELS)
    return np.clip(np.round(linear_to_srgb(x) * 255.0), 0, 255).astype(np.uint8)


_TO_SRGB8 = _linear_to_srgb8_lut()


def linear_to_srgb8(image: np.ndarray) -> np.ndarray:
    """8-bit sRGB (same shape) uint8 of linear values; clips to [0, 1] (12-bit quantisation first)."""
    # In float32 and np.take: the same values at a seventh of the cost (8-bit cameras are the demo's
    # default, and a bracketing node encodes a frame per update); in chunks, as np.take turns its
    # indices into int64 (a whole 1080p frame's were 50 MB).
    flat = np.ascontiguousarray(image).reshape(-1)
    out = np.empty(flat.shape, np.uint8)
    for start in range(0, flat.size, _SRGB_CHUNK):
        idx = np.multiply(flat[start : start + _SRGB_CHUNK], np.float32(_SRGB_LEVELS - 1), dtype=np.float32)
        idx += np.float32(0.5)
        np.clip(idx, 0, _SRGB_LEVELS - 1, out=idx)
        out[start : start + _SRGB_CHUNK] = np.take(_TO_SRGB8, idx.astype(np.uint16))
    return out.reshape(np.shape(image))


@dataclass(frozen=True)
class SyntheticConfig:
    """Options of the ``synthetic:k=v,...`` camera spec (units in the names)."""

    azimuth_deg: float = 30.0
    elevation_deg: float = 35.0
    distance_m: float = 0.5
    width: int = 640
    height: int = 480
    fov_deg: float = 60.0
    fps: float = 15.0  # 0 = as fast as frames are read
    jitter_deg: float = 0.0  # hand-held shake, rotation amplitude
    exposure: float = 1.0
    # Cycled frame by frame (``exposures=1,0.0625,0.0039`` or ``1:0.0625:0.0039``): a bracketing
    # camera; each frame reports its exposure. Overrides ``exposure``.
    exposures: tuple[float, ...] | None = None
    # Per-channel sensor gain / white balance the node does not know (``gain=1:0.5:2`` or one
    # number): devices that disagree, as real ones do.
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise: float = 0.0  # standard deviation of additive sensor noise, linear units
    # The exposures set_exposure can reach (a camera's shortest and longest, on the exposure scale;
    # a webcam at f/2, 100 us .. 200 ms, is about 0.026 .. 51): asked for more, it clamps.
    min_exposure: float = 2.0**-20
    max_exposure: float = 2.0**6
    ldr: bool = False  # True: 8-bit sRGB output like a webcam (the sun clips); False: linear float HDR
    pixel_area: bool = True  # object pixels average over their area (as a sensor's); False: centre rays only
    marker: bool = True  # False: the paper shows no marker (a camera that cannot see its target's marker)
    # Scoring only: the true colour gains of the room's synthetic cameras by node id
    # (``room_gains=node-0@1:1:1/node-1@0.6:0.8:1.3``), so a node whose map is on the room's
    # reference (it samples nothing itself, gleam_node.mapping.gains) is scored on that reference.
    room_gains: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    env: str | None = None
    target: str | None = None  # a target TOML: draw its marker and object instead of the built-in rig
    lamp_off_s: float | None = None
    # Where the procedural room's lamp hangs (ProceduralEnvironment's defaults): a bench can put it
    # where only some cameras' views of the target reach.
    lamp_azimuth_deg: float = 215.0
    lamp_elevation_deg: float = 12.0
    seed: int = 0
    orbit_deg_per_s: float = 0.0
    epoch_s: float | None = None  # unix time of scene time 0 (shared by nodes of one demo)

    @classmethod
    def from_options(cls, text: str) -> SyntheticConfig:
        """Parse "k=v,k=v" (after "synthetic:"); ValueError naming the bad option."""
        kwargs: dict = {}
        types = {f.name: f.type for f in fields(cls)}
        aliases = {
            "azimuth": "azimuth_deg",
            "elevation": "elevation_deg",
            "distance": "distance_m",
            "fov": "fov_deg",
            "jitter": "jitter_deg",
            "orbit": "orbit_deg_per_s",
        }
        for part in filter(None, (p.strip() for p in text.split(","))):
            if "=" not in part and "exposures" in kwargs and _is_number(part):
                kwargs["exposures"] += (_positive(part, "exposures"),)  # "exposures=a,b,c" continues
                continue
            if "=" not in part:
                raise ValueError(f"synthetic option {part!r} is not key=value")
            key, value = (s.strip() for s in part.split("=", 1))
            key = aliases.get(key, key)
            if key not in types:
                raise ValueError(f"unknown synthetic option {key!r} (known: {', '.join(types)})")
            kind = types[key]
            try:
                if key in ("exposures", "gain"):
                    values = tuple(_positive(v, key) for v in value.split(":"))
                    if key == "gain":
                        if len(values) not in (1, 3):
                            raise ValueError
                        values = values * 3 if len(values) == 1 else values
                    kwargs[key] = values
                elif key in ("env", "target"):
                    kwargs[key] = value
                elif key == "room_gains":
                    kwargs[key] = _room_gains(value)
                elif key in ("ldr", "pixel_area", "marker"):
                    if value.lower() not in ("1", "0", "true", "false", "on", "off", "yes", "no"):
                        raise ValueError
                    kwargs[key] = value.lower() in ("1", "true", "on", "yes")
                elif "int" in str(kind) and "float" not in str(kind):
                    kwargs[key] = int(value)
                else:
                    kwargs[key] = float(value)
                    if not math.isfinite(kwargs[key]):
                        raise ValueError
            except ValueError:
                raise ValueError(f"synthetic option {key}={value!r} is not a valid value") from None
        cfg = cls(**kwargs)
        if cfg.width < 16 or cfg.height < 16 or cfg.width > 8192 or cfg.height > 8192:
            raise ValueError(f"synthetic size {cfg.width}x{cfg.height} out of range (16..8192)")
        if not 1.0 <= cfg.fov_deg <= 150.0:
            raise ValueError(f"synthetic fov_deg={cfg.fov_deg} out of range (1..150)")
        if cfg.distance_m <= 0.2:
            raise ValueError(
                f"synthetic distance_m={cfg.distance_m} too close (the ball is 0.2 m away from the orbit centre)"
            )
        if not -10.0 <= cfg.elevation_deg <= 89.0:
            raise ValueError(f"synthetic elevation_deg={cfg.elevation_deg} out of range (-10..89)")
        if cfg.elevation_deg > 55.0:
            log.warning("synthetic elevation %.0f deg: above ~55 deg the ball hides the marker", cfg.elevation_deg)
        if cfg.fps < 0 or cfg.exposure <= 0 or cfg.noise < 0 or cfg.jitter_deg < 0:
            raise ValueError("synthetic fps, noise, jitter_deg must be >= 0 and exposure > 0")
        if not 0 < cfg.min_exposure <= cfg.max_exposure:
            raise ValueError(
                f"synthetic min_exposure={cfg.min_exposure:g} and max_exposure={cfg.max_exposure:g}: "
                "need 0 < min_exposure <= max_exposure"
            )
        return cfg


class SyntheticCamera(CameraSource):
    """A CameraSource rendering the synthetic scene live (paced at ``fps``, wall-clock capture times).

    ``frame_at(time_s)`` renders deterministically at a given scene time (tests and benchmarks).
    """

    is_live = True

    def __init__(
        self, config: SyntheticConfig, *, size: tuple[int, int] | None = None, fps: float | None = None
    ) -> None:
        if size is not None:
            config = replace(config, width=int(size[0]), height=int(size[1]))
        if fps is not None:
            config = replace(config, fps=float(fps))
        self.config = config
        if config.env:
            env = load_environment_file(config.env)
        else:
            env = ProceduralEnvironment(
                lamp_off_s=config.lamp_off_s,
                lamp_azimuth_deg=config.lamp_azimuth_deg,
                lamp_elevation_deg=config.lamp_elevation_deg,
            )
        self.target = load_target(config.target) if config.target else None  # None: the built-in rig
        self.scene = SyntheticScene(env, target=self.target, pixel_area=config.pixel_area, marker=config.marker)
        self.intrinsics = intrinsics_from_fov(config.fov_deg, config.width, config.height)
        self.epoch_s = time.time() if config.epoch_s is None else float(config.epoch_s)
        self._index = 0
        self._manual_exposure: float | None = None
        self._next_due = time.monotonic()
        self._closed = threading.Event()
        rng = np.random.default_rng(config.seed)
        self._jitter_phases = rng.uniform(0, 2 * np.pi, size=(3, 3))
        self._noise_rng = rng
        self._noise_bank = None
        if config.noise > 0:
            # One frame of noise plus a margin, read at a random offset per frame: fresh Gaussian draws
            # per frame would cost more than the render itself.
            n = config.width * config.height * 3 + 65536
            self._noise_bank = rng.standard_normal(n, dtype=np.float32) * np.float32(config.noise)

    def default_intrinsics(self) -> Intrinsics:
        return self.intrinsics

    @property
    def colour_gain(self) -> np.ndarray:
        """The camera's per-channel gain (3,) that its node does not know: its maps are on truth x gain."""
        return np.asarray(self.config.gain, dtype=np.float32)

    def room_reference_gain(self, nodes) -> np.ndarray | None:
        """The room's colour reference (3,) in truth units for a map on the reference of ``nodes``'
        cameras (their geometric mean, gleam_node.mapping.gains), from ``room_gains``; None unless
        every one of them is listed there."""
        known = dict(self.config.room_gains)
        nodes = list(nodes)
        if not nodes or any(n not in known for n in nodes):
            return None
        return np.exp(np.mean(np.log([known[n] for n in nodes]), axis=0)).astype(np.float32)

    def pose_at(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera pose (rvec, tvec) at scene time: orbit plus smooth hand-held rotation jitter."""
        cfg = self.config
        look_at = self.scene.look_at_m
        pos = orbit_position(cfg.azimuth_deg + cfg.orbit_deg_per_s * time_s, cfg.elevation_deg, cfg.distance_m, look_at)
        rvec, tvec = look_at_pose(pos, look_at)
        if cfg.jitter_deg > 0:
            # Sum of three incommensurate sines per axis: smooth, bounded by jitter_deg.
            freqs = np.array([0.7, 1.9, 4.3])
            wobble = np.sin(2 * np.pi * freqs[None, :] * time_s + self._jitter_phases).sum(axis=1) / 3.0
            delta, _ = cv2.Rodrigues(np.radians(cfg.jitter_deg) * wobble)
            rot, _ = cv2.Rodrigues(rvec)
            rot = delta @ rot  # rotate about the camera centre: position stays
            cam_pos = pos
            rvec = cv2.Rodrigues(rot)[0].reshape(3)
            tvec = -rot @ cam_pos
        return rvec, tvec

    def frame_at(self, time_s: float, *, index: int = 0, capture_time_s: float | None = None) -> Frame:
        """The frame at scene time ``time_s`` (deterministic for a given config and seed)."""
        cfg = self.config
        rvec, tvec = self.pose_at(time_s)
        radiance = self.scene.render((rvec, tvec), self.intrinsics, time_s)
        exposure = self.exposure_for(index)
        scale = np.asarray(cfg.gain, dtype=np.float32) * np.float32(exposure)
        image = radiance  # this frame's own array (render made it): scaled in place, not copied
        if np.any(scale != 1.0):
            image *= scale
        if self._noise_bank is not None:
            n = image.size
            start = int(self._noise_rng.integers(0, self._noise_bank.size - n))
            image += self._noise_bank[start : start + n].reshape(image.shape)
        truth = {
            "rvec": rvec,
            "tvec": tvec,
            "time_s": float(time_s),
            "exposure": float(exposure),
            "camera_position_m": -cv2.Rodrigues(rvec)[0].T @ tvec,
        }
        capture = self.epoch_s + time_s if capture_time_s is None else capture_time_s
        if cfg.ldr:
            rgb8 = linear_to_srgb8(image)
            del image, radiance  # before the linear frame is made from the 8-bit one (25 MB at 1080p)
            return frame_from_rgb8(rgb8, capture_time_s=capture, index=index, truth=truth, exposure=exposure)
        image = image.astype(np.float32, copy=False)
        return Frame(
            image=np.maximum(image, 0.0, out=image),
            capture_time_s=capture,
            index=index,
            is_hdr=True,
            saturated=None,
            truth=truth,
            exposure=exposure,
        )

    def exposure_for(self, index: int) -> float:
        """The exposure of frame ``index``: set_exposure's value, else the exposures cycle, else exposure."""
        if self._manual_exposure is not None:
            return self._manual_exposure
        cycle = self.config.exposures
        return float(cycle[index % len(cycle)]) if cycle else float(self.config.exposure)

    @property
    def exposure_range(self) -> tuple[float, float]:
        """(shortest, longest) exposure ``set_exposure`` reaches, on the frames' exposure scale."""
        return float(self.config.min_exposure), float(self.config.max_exposure)

    def set_exposure(self, exposure: float) -> float:
        """Manual exposure for the next frames (as a webcam's driver setting), clamped to
        ``exposure_range`` as a driver clamps it; returns what was set."""
        if not (math.isfinite(exposure) and exposure > 0):
            raise CameraError(f"synthetic camera: exposure {exposure!r} must be a number > 0")
        lo, hi = self.exposure_range
        self._manual_exposure = min(max(float(exposure), lo), hi)
        return self._manual_exposure

    def read(self) -> Frame:
        if self._closed.is_set():
            raise CameraError("synthetic camera is closed")
        if self.config.fps > 0:
            wait = self._next_due - time.monotonic()
            if wait > 0 and self._closed.wait(wait):
                raise CameraError("synthetic camera is closed")
            self._next_due = max(self._next_due + 1.0 / self.config.fps, time.monotonic() - 1.0 / self.config.fps)
        now = time.time()
        frame = self.frame_at(now - self.epoch_s, index=self._index, capture_time_s=now)
        self._index += 1
        return frame

    def close(self) -> None:
        self._closed.set()


def open_synthetic(spec: str, *, size=None, fps=None, target_path=None) -> CameraSource:
    """The synthetic source for a ``synthetic[:k=v,...]`` camera spec; CameraError for bad options.

    target_path (the node's --target) is drawn unless the spec names its own ``target=``.
    """
    options = spec.split(":", 1)[1] if ":" in spec else ""
    try:
        cfg = SyntheticConfig.from_options(options)
    except ValueError as exc:
        raise CameraError(f"--camera {spec}: {exc}") from None
    from_target_flag = cfg.target is None and target_path is not None
    if from_target_flag:
        cfg = replace(cfg, target=str(target_path))
    from gleam_node.pose.target import TargetError

    try:
        return SyntheticCamera(cfg, size=size, fps=fps)
    except Exception as exc:  # an env= or target= file that its loader rejects
        if isinstance(exc, CameraError) or (from_target_flag and isinstance(exc, TargetError)):
            raise  # --target's file: its error names the file, and --camera is not to blame
        raise CameraError(f"--camera {spec}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
