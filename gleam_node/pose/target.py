"""Targets: the reflective object and how its pose is known (marker, ChArUco board or static pose).

A target file is TOML (see gleam_node/examples/*.toml)::

    target_id = "chrome-ball"            # 1-64 chars of [A-Za-z0-9_.-]
    reflectance = [0.85, 0.85, 0.85]     # specular reflectance (RGB) divided out of every sample

    [marker]                             # exactly one of [marker], [board], [static_pose]
    dictionary = "DICT_4X4_50"
    id = 0
    side_m = 0.10                        # black square edge, metres

    [board]                              # ChArUco; target frame = board centre, x right, y up, z out
    dictionary = "DICT_4X4_50"
    squares_x = 5
    squares_y = 7
    square_m = 0.04
    marker_m = 0.02

    [static_pose]                        # as cv2.solvePnP returns it: x_cam = R(rvec) x_target + tvec
    rvec = [0.0, 0.0, 0.0]
    tvec = [0.0, 0.0, 0.5]

    [object]
    type = "sphere"
    radius_m = 0.04
    centre_m = [0.0, 0.0, 0.16]

    [object]                             # or a mesh loaded with trimesh (OBJ/STL/PLY/GLB)
    type = "mesh"
    file = "figurine.stl"                # relative to the TOML file
    scale = 0.001                        # file units -> metres (applied first)
    rotation_deg = [90, 0, 0]            # about x, then y, then z of the target frame
    translation_m = [0, 0, 0.02]         # or `matrix = [[...4x4...]]` instead of the three above
    occluder_file = "stand.stl"          # optional: non-reflective geometry that blocks rays
    smooth_normals = true                # barycentric vertex normals (default true)

The target frame is the marker's frame as OpenCV's ArUco defines it: origin at the marker centre, x
right, y up along the marker image, z out of the marker.
"""

from __future__ import annotations

import difflib
import math
import os
import pathlib
import re
import tomllib
from dataclasses import dataclass, field

import cv2
import numpy as np

_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

# The synthetic scene's rig (also used by gleam_node.synthetic): a 10 cm marker on the table and a
# 4 cm-radius chrome ball held 16 cm above its centre, high enough that the marker stays visible from
# elevations up to about 55 degrees. The same rig as examples/target-chrome-ball.toml, and so the same
# target id: a synthetic node and a node with that file share samples.
SYNTHETIC_TARGET_ID = "chrome-ball"
# Markers of targets default to MARKER_DICTIONARY; ChArUco boards (calibration, [board] targets) to
# another dictionary, so a board in view is never taken for a target's marker.
MARKER_DICTIONARY = "DICT_4X4_50"
BOARD_DICTIONARY = "DICT_5X5_100"
SYNTHETIC_MARKER_SIDE_M = 0.10
SYNTHETIC_SPHERE_RADIUS_M = 0.04
SYNTHETIC_SPHERE_CENTRE_M = (0.0, 0.0, 0.16)
SYNTHETIC_REFLECTANCE = (0.85, 0.85, 0.85)


class TargetError(Exception):
    """Bad target description; the message is one line naming the file and the field."""


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined ArUco dictionary called ``name`` (e.g. "DICT_4X4_50"); ValueError if unknown."""
    key = str(name).upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    value = getattr(cv2.aruco, key, None)
    if not isinstance(value, int):
        raise ValueError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50, DICT_6X6_250, DICT_APRILTAG_36h11)")
    return cv2.aruco.getPredefinedDictionary(value)


def dictionary_size(name: str) -> int:
    return int(aruco_dictionary(name).bytesList.shape[0])


@dataclass(frozen=True)
class MarkerSpec:
    dictionary: str
    marker_id: int
    side_m: float

    def object_points(self) -> np.ndarray:
        """(4, 3) float32 corners in the target frame, in ArUco's order (TL, TR, BR, BL)."""
        h = self.side_m / 2.0
        return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float32)


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board (OpenCV's layout). Its target frame is centred, x right, y up, z out."""

    dictionary: str = BOARD_DICTIONARY
    squares_x: int = 5
    squares_y: int = 7
    square_m: float = 0.04
    marker_m: float = 0.02

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, aruco_dictionary(self.dictionary)
        )

    def to_target_frame(self, board_points: np.ndarray) -> np.ndarray:
        """Board-frame points (N, 3) (OpenCV: origin top-left, x right, y down, z in) -> target frame."""
        p = np.asarray(board_points, dtype=np.float64).reshape(-1, 3)
        w, h = self.squares_x * self.square_m, self.squares_y * self.square_m
        return np.stack([p[:, 0] - w / 2, h / 2 - p[:, 1], -p[:, 2]], axis=-1)


@dataclass(frozen=True)
class SphereObject:
    radius_m: float
    centre_m: np.ndarray  # (3,) float64, target frame

    @property
    def bounding_centre_m(self) -> np.ndarray:
        return self.centre_m

    @property
    def bounding_radius_m(self) -> float:
        return self.radius_m


@dataclass(frozen=True, eq=False)
class MeshObject:
    """A reflective mesh in the target frame (already transformed, metres)."""

    mesh: object  # trimesh.Trimesh
    occluder: object | None = None  # trimesh.Trimesh: blocks rays, gives no samples
    smooth_normals: bool = True
    source: str = ""
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def bounding_centre_m(self) -> np.ndarray:
        return np.asarray(self.mesh.bounding_sphere.primitive.center, dtype=np.float64)

    @property
    def bounding_radius_m(self) -> float:
        return float(self.mesh.bounding_sphere.primitive.radius)


@dataclass(frozen=True, eq=False)
class Target:
    target_id: str
    marker: MarkerSpec | None
    board: BoardSpec | None
    static_pose: tuple[np.ndarray, np.ndarray] | None
    obj: SphereObject | MeshObject
    reflectance: np.ndarray  # (3,) float32
    source: str = ""


def synthetic_target() -> Target:
    """The rig that gleam_node.synthetic renders: DICT_4X4_50 id 0, 10 cm, ball r = 4 cm at z = 16 cm."""
    return Target(
        target_id=SYNTHETIC_TARGET_ID,
        marker=MarkerSpec("DICT_4X4_50", 0, SYNTHETIC_MARKER_SIDE_M),
        board=None,
        static_pose=None,
        obj=SphereObject(SYNTHETIC_SPHERE_RADIUS_M, np.array(SYNTHETIC_SPHERE_CENTRE_M, dtype=np.float64)),
        reflectance=np.array(SYNTHETIC_REFLECTANCE, dtype=np.float32),
        source="synthetic",
    )


# --- TOML parsing -------------------------------------------------------------------------------


class _Fields:
    """Typed reads from one TOML table with errors naming file and field."""

    def __init__(self, path: pathlib.Path, table: dict, prefix: str) -> None:
        self.path, self.table, self.prefix = path, table, prefix
        self.used: set[str] = set()

    def fail(self, name: str, what: str) -> TargetError:
        return TargetError(f"{self.path}: {self.prefix}{name}: {what}")

    def has(self, name: str) -> bool:
        return name in self.table

    def get(self, name: str, default=...):
        self.used.add(name)
        if name not in self.table:
            if default is ...:
                typo = difflib.get_close_matches(name, [k for k in self.table if k not in self.used], n=1, cutoff=0.6)
                raise self.fail(name, f"missing (is {self.prefix}{typo[0]} a typo of it?)" if typo else "missing")
            return default
        return self.table[name]

    def number(self, name: str, default=..., *, positive: bool = False) -> float:
        value = self.get(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(name, f"expected a number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(name, f"must be > 0, got {value!r}")
        return float(value)

    def integer(self, name: str, default=..., *, minimum: int | None = None) -> int:
        value = self.get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.fail(name, f"must be >= {minimum}, got {value}")
        return int(value)

    def string(self, name: str, default=...) -> str:
        value = self.get(name, default)
        if not isinstance(value, str) or not value:
            raise self.fail(name, f"expected a non-empty string, got {value!r}")
        return value

    def vector(self, name: str, n: int, default=...) -> np.ndarray:
        value = self.get(name, default)
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(name, f"expected {n} numbers, got {value!r}") from None
        if arr.shape != (n,) or not np.all(np.isfinite(arr)) or any(isinstance(v, bool) for v in np.ravel(value)):
            raise self.fail(name, f"expected {n} finite numbers, got {value!r}")
        return arr

    def check_unknown(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            close = difflib.get_close_matches(unknown[0], sorted(self.used), n=1, cutoff=0.6)
            raise self.fail(
                unknown[0], f"unknown field (did you mean {self.prefix}{close[0]}?)" if close else "unknown field"
            )


def _table(f: _Fields, name: str) -> dict | None:
    value = f.get(name, None)
    if value is not None and not isinstance(value, dict):
        raise f.fail(name, "expected a table ([" + name + "])")
    return value


def _dictionary(f: _Fields, default: str) -> str:
    name = f.string("dictionary", default)
    try:
        aruco_dictionary(name)
    except ValueError as exc:
        raise f.fail("dictionary", str(exc)) from None
    return name


def _rotation_xyz_deg(angles_deg: np.ndarray) -> np.ndarray:
    ax, ay, az = np.radians(angles_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _load_mesh(path: pathlib.Path, f: _Fields, field_name: str):
    import trimesh

    file = f.string(field_name)
    mesh_path = (path.parent / file).resolve()
    if not mesh_path.is_file():
        raise f.fail(field_name, f"mesh file not found: {mesh_path}")
    try:
        loaded = trimesh.load(str(mesh_path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for bad files
        raise f.fail(
            field_name,
            f"cannot load mesh {mesh_path.name}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
        ) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise f.fail(field_name, f"{mesh_path.name} contains no triangles")
    return loaded


def _mesh_transform(f: _Fields) -> np.ndarray:
    if f.has("matrix"):
        for other in ("scale", "rotation_deg", "translation_m"):
            if f.has(other):
                raise f.fail(other, "give either matrix or scale/rotation_deg/translation_m, not both")
        value = f.get("matrix")
        try:
            m = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise f.fail("matrix", "expected a 4x4 array of numbers") from None
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise f.fail("matrix", f"expected a 4x4 array of finite numbers, got shape {m.shape}")
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise f.fail("matrix", "last row must be [0, 0, 0, 1]")
        return m
    scale = f.number("scale", 1.0, positive=True)
    rot = _rotation_xyz_deg(f.vector("rotation_deg", 3, [0.0, 0.0, 0.0]))
    trans = f.vector("translation_m", 3, [0.0, 0.0, 0.0])
    m = np.eye(4)
    m[:3, :3] = rot * scale
    m[:3, 3] = trans
    return m


def _parse_object(path: pathlib.Path, table: dict) -> SphereObject | MeshObject:
    f = _Fields(path, table, "object.")
    kind = f.string("type")
    if kind == "sphere":
        radius = f.number("radius_m", positive=True)
        centre = f.vector("centre_m", 3)
        f.check_unknown()
        return SphereObject(radius, centre)
    if kind == "mesh":
        mesh = _load_mesh(path, f, "file")
        transform = _mesh_transform(f)
        if abs(np.linalg.det(transform[:3, :3])) < 1e-18:
            raise f.fail("matrix", "transform is singular")
        mesh.apply_transform(transform)
        occluder = None
        if f.has("occluder_file"):
            occluder = _load_mesh(path, f, "occluder_file")
            occluder.apply_transform(transform)
        smooth = f.get("smooth_normals", True)
        if not isinstance(smooth, bool):
            raise f.fail("smooth_normals", f"expected true or false, got {smooth!r}")
        f.check_unknown()
        return MeshObject(mesh=mesh, occluder=occluder, smooth_normals=smooth, source=str(path))
    raise f.fail("type", f'expected "sphere" or "mesh", got {kind!r}')


def load_target(path: str | os.PathLike) -> Target:
    """Parse a target TOML file. Raises TargetError("<file>: <field>: <problem>") on bad input."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise TargetError(f"{path}: target file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise TargetError(f"{path}: not valid TOML ({exc})") from None
    top = _Fields(path, data, "")
    target_id = top.string("target_id")
    if not _ID_RE.match(target_id):
        raise top.fail("target_id", f"must be 1-64 characters of [A-Za-z0-9_.-], got {target_id!r}")
    reflectance = top.vector("reflectance", 3, [1.0, 1.0, 1.0])
    if np.any(reflectance <= 0) or np.any(reflectance > 1.0):
        raise top.fail("reflectance", f"each channel must be in (0, 1], got {reflectance.tolist()}")

    marker = board = static_pose = None
    sources = [name for name in ("marker", "board", "static_pose") if name in data]
    if len(sources) != 1:
        raise TargetError(
            f"{path}: give exactly one of [marker], [board], [static_pose] (found {', '.join(sources) or 'none'})"
        )
    if (t := _table(top, "marker")) is not None:
        f = _Fields(path, t, "marker.")
        name = _dictionary(f, MARKER_DICTIONARY)
        marker_id = f.integer("id", minimum=0)
        if marker_id >= dictionary_size(name):
            raise f.fail("id", f"{marker_id} is not in {name} (ids 0..{dictionary_size(name) - 1})")
        marker = MarkerSpec(name, marker_id, f.number("side_m", positive=True))
        f.check_unknown()
    if (t := _table(top, "board")) is not None:
        f = _Fields(path, t, "board.")
        board = BoardSpec(
            dictionary=_dictionary(f, BOARD_DICTIONARY),
            squares_x=f.integer("squares_x", minimum=2),
            squares_y=f.integer("squares_y", minimum=2),
            square_m=f.number("square_m", positive=True),
            marker_m=f.number("marker_m", positive=True),
        )
        if board.marker_m >= board.square_m:
            raise f.fail("marker_m", f"must be smaller than square_m ({board.square_m})")
        needed = (board.squares_x * board.squares_y) // 2
        if needed > dictionary_size(board.dictionary):
            raise f.fail("dictionary", f"{board.dictionary} has fewer than the {needed} markers the board needs")
        f.check_unknown()
    if (t := _table(top, "static_pose")) is not None:
        f = _Fields(path, t, "static_pose.")
        rvec, tvec = f.vector("rvec", 3), f.vector("tvec", 3)
        f.check_unknown()
        static_pose = (rvec, tvec)
    obj_table = _table(top, "object")
    if obj_table is None:
        raise top.fail("object", 'missing ([object] with type = "sphere" or "mesh")')
    obj = _parse_object(path, obj_table)
    top.check_unknown()
    if static_pose is not None:
        # The object must be in front of the camera, or every frame would silently give nothing.
        r, _ = cv2.Rodrigues(static_pose[0])
        z = (r @ obj.bounding_centre_m + static_pose[1])[2]
        if z <= 0:
            raise TargetError(f"{path}: static_pose: the object is behind the camera (z = {z:.3f} m)")
    return Target(
        target_id=target_id,
        marker=marker,
        board=board,
        static_pose=static_pose,
        obj=obj,
        reflectance=reflectance.astype(np.float32),
        source=str(path),
    )
