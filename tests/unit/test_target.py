"""Target TOML files: the examples load; bad files give one line naming the file and the field."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
import trimesh

from gleam_node.pose.target import MeshObject, SphereObject, TargetError, load_target, synthetic_target

EXAMPLES = pathlib.Path(__file__).resolve().parents[2] / "gleam_node" / "examples"


def test_examples_load():
    ball = load_target(EXAMPLES / "target-chrome-ball.toml")
    assert ball.target_id == "chrome-ball" and isinstance(ball.obj, SphereObject)
    assert ball.marker.dictionary == "DICT_4X4_50" and ball.marker.side_m == pytest.approx(0.10)
    fig = load_target(EXAMPLES / "target-figurine.toml")
    assert isinstance(fig.obj, MeshObject) and len(fig.obj.mesh.faces) > 1000
    # the transform moved the figurine 10 cm along +y and it stands on the table (z >= 0)
    assert fig.obj.mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-6)
    assert fig.obj.mesh.bounds.mean(axis=0)[1] == pytest.approx(0.10, abs=1e-6)
    rig = load_target(EXAMPLES / "target-static-rig.toml")
    assert rig.static_pose is not None and rig.marker is None


def test_synthetic_target():
    t = synthetic_target()
    assert t.target_id == "chrome-ball"
    assert (t.marker.dictionary, t.marker.marker_id) == ("DICT_4X4_50", 0)
    assert t.obj.centre_m[2] - t.obj.radius_m > 0.05  # the ball floats above the marker


BALL = """
target_id = "ball"
reflectance = [0.9, 0.9, 0.9]
[marker]
dictionary = "DICT_4X4_50"
id = 3
side_m = 0.1
[object]
type = "sphere"
radius_m = 0.04
centre_m = [0, 0, 0.1]
"""


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda s: s.replace('target_id = "ball"', 'target_id = "bad id!"'), "target_id"),
        (lambda s: s.replace('target_id = "ball"\n', ""), "target_id: missing"),
        (lambda s: s.replace("[0.9, 0.9, 0.9]", "[0.9, 1.5, 0.9]"), "reflectance"),
        (lambda s: s.replace("[0.9, 0.9, 0.9]", "[0.9, 0.9]"), "reflectance"),
        (lambda s: s.replace("DICT_4X4_50", "DICT_9X9_1"), "marker.dictionary"),
        (lambda s: s.replace("id = 3", "id = 50"), "marker.id"),
        (lambda s: s.replace("side_m = 0.1", "side_m = -0.1"), "marker.side_m"),
        (lambda s: s.replace("side_m = 0.1", "side_m = 0.1\ncolour = 3"), "marker.colour: unknown field"),
        (lambda s: s.replace('type = "sphere"', 'type = "cube"'), "object.type"),
        (lambda s: s.replace("radius_m = 0.04\n", ""), "object.radius_m: missing"),
        (lambda s: s.replace("[0, 0, 0.1]", '"up"'), "object.centre_m"),
        (lambda s: s.split("[object]")[0], "object"),
        (lambda s: s + "[static_pose]\nrvec = [0, 0, 0]\ntvec = [0, 0, 1]\n", "exactly one of"),
        (lambda s: s.replace("[marker]", "[mraker]"), "exactly one of"),
        (lambda s: s + "\nwat = [", "not valid TOML"),
    ],
)
def test_bad_targets_name_file_and_field(tmp_path, edit, needle):
    path = tmp_path / "target.toml"
    path.write_text(edit(BALL))
    with pytest.raises(TargetError) as info:
        load_target(path)
    msg = str(info.value)
    assert "\n" not in msg and "target.toml" in msg and needle in msg, msg


def test_static_pose_behind_camera(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(
        'target_id = "rig"\n[static_pose]\nrvec = [0, 0, 0]\ntvec = [0, 0, -1]\n'
        '[object]\ntype = "sphere"\nradius_m = 0.05\ncentre_m = [0, 0, 0]\n'
    )
    with pytest.raises(TargetError, match="static_pose.*behind"):
        load_target(path)


def test_mesh_target_files(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=40.0)  # millimetres
    mesh.export(tmp_path / "ball.ply")
    body = (
        'target_id = "m"\n[marker]\nid = 0\nside_m = 0.1\n[object]\ntype = "mesh"\nfile = "ball.ply"\n'
        "scale = 0.001\nrotation_deg = [90, 0, 0]\ntranslation_m = [0, 0, 0.1]\n"
    )
    (tmp_path / "m.toml").write_text(body)
    t = load_target(tmp_path / "m.toml")
    assert t.obj.bounding_radius_m == pytest.approx(0.04, rel=1e-3)
    np.testing.assert_allclose(t.obj.bounding_centre_m, [0, 0, 0.1], atol=1e-6)
    (tmp_path / "m.toml").write_text(body.replace("ball.ply", "missing.stl"))
    with pytest.raises(TargetError, match=r"m\.toml: object\.file: mesh file not found"):
        load_target(tmp_path / "m.toml")
    (tmp_path / "junk.stl").write_bytes(b"\x00garbage" * 3)
    (tmp_path / "m.toml").write_text(body.replace("ball.ply", "junk.stl"))
    with pytest.raises(TargetError) as info:
        load_target(tmp_path / "m.toml")
    assert "object.file" in str(info.value) and "\n" not in str(info.value)
    (tmp_path / "m.toml").write_text(
        body.replace("scale = 0.001\n", "scale = 0.001\nmatrix = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n")
    )
    with pytest.raises(TargetError, match="either matrix"):
        load_target(tmp_path / "m.toml")


def test_board_target(tmp_path):
    path = tmp_path / "board.toml"
    path.write_text(
        'target_id = "b"\n[board]\nsquares_x = 5\nsquares_y = 7\nsquare_m = 0.04\nmarker_m = 0.02\n'
        '[object]\ntype = "sphere"\nradius_m = 0.04\ncentre_m = [0, 0, 0.1]\n'
    )
    t = load_target(path)
    assert t.board.squares_x == 5
    # board frame -> target frame: the board's centre is the origin, z out of the board
    corners = np.array([[0.0, 0.0, 0.0], [0.2, 0.28, 0.0], [0.0, 0.0, -0.01]])
    np.testing.assert_allclose(t.board.to_target_frame(corners), [[-0.1, 0.14, 0], [0.1, -0.14, 0], [-0.1, 0.14, 0.01]])
    path.write_text(path.read_text().replace("marker_m = 0.02", "marker_m = 0.05"))
    with pytest.raises(TargetError, match="board.marker_m"):
        load_target(path)


def test_missing_target_file():
    with pytest.raises(TargetError, match="not found"):
        load_target("/nonexistent/target.toml")
