import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gleam_node.mapping import cubemap

unit_vectors = arrays(np.float64, (16, 3), elements=st.floats(-1, 1)).filter(
    lambda a: np.all(np.linalg.norm(a, axis=1) > 1e-3)
)


@given(unit_vectors)
@settings(max_examples=200, deadline=None)
def test_face_st_round_trip(d):
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    face, s, t = cubemap.directions_to_face_st(d)
    np.testing.assert_allclose(cubemap.face_st_to_directions(face, s, t), d, atol=1e-12)


def test_face_table_matches_opengl():
    # Centre of each face points along its axis; s right and t down as in the OpenGL table.
    centre = cubemap.face_st_to_directions(np.arange(6), np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(centre, [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    # +X face, s = +1 (right edge) leans towards -z; t = +1 (bottom) leans towards -y.
    d = cubemap.face_st_to_directions(np.array([0, 0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]))
    assert d[0, 2] < 0 and d[1, 1] < 0


def test_texel_solid_angles_sum_to_sphere():
    for r in (1, 16, 64):
        assert cubemap.texel_solid_angles(r).sum() == pytest.approx(4 * np.pi, rel=1e-12)


def test_texel_directions_map_back_to_their_texels():
    r = 16
    dirs = cubemap.face_texel_directions(r).reshape(-1, 3)
    face, row, col = cubemap.directions_to_texels(dirs, r)
    expect = np.indices((6, r, r)).reshape(3, -1)
    np.testing.assert_array_equal(np.stack([face, row, col]), expect)


def test_sample_cubemap_returns_texel_values_at_centres():
    rng = np.random.default_rng(1)
    faces = rng.random((6, 8, 8, 3)).astype(np.float32)
    dirs = cubemap.face_texel_directions(8)
    np.testing.assert_allclose(cubemap.sample_cubemap(faces, dirs), faces, atol=1e-5)


@pytest.mark.parametrize("up", ["z", "y"])
def test_equirect_round_trip(up):
    h = 32
    dirs = cubemap.equirect_directions(h, up=up)
    x, y = cubemap.directions_to_equirect_xy(dirs.reshape(-1, 3), h, up=up)
    jj, ii = np.meshgrid(np.arange(2 * h), np.arange(h))
    np.testing.assert_allclose(x, jj.ravel(), atol=1e-9)
    np.testing.assert_allclose(y, ii.ravel(), atol=1e-9)
    up_axis = {"z": 2, "y": 1}[up]
    assert np.allclose(dirs[0, :, up_axis], np.cos(np.pi * 0.5 / h))  # row 0 is straight up


def test_y_up_equirect_agrees_with_rotated_target_frame():
    h = 16
    d_target = cubemap.equirect_directions(h, up="z")
    d_yup = cubemap.equirect_directions(h, up="y")
    np.testing.assert_allclose(d_target @ cubemap.TARGET_TO_Y_UP.T, d_yup, atol=1e-12)


def test_smooth_function_survives_cube_equirect_cube():
    r = 64
    dirs = cubemap.face_texel_directions(r)
    faces = (1.5 + dirs[..., :1] + 0.5 * dirs[..., 2:]).astype(np.float32)
    back = cubemap.equirect_to_cubemap(cubemap.cubemap_to_equirect(faces, 128), r)
    assert np.abs(back - faces).max() < 0.05


def test_rotate_cubemap_permutation_is_exact():
    rng = np.random.default_rng(2)
    faces = rng.random((6, 8, 8, 3)).astype(np.float32)
    rotated = cubemap.rotate_cubemap(faces, cubemap.TARGET_TO_Y_UP)
    d = rng.normal(size=(50, 3))
    np.testing.assert_allclose(
        cubemap.sample_cubemap(rotated, d @ cubemap.TARGET_TO_Y_UP.T, bilinear=False),
        cubemap.sample_cubemap(faces, d, bilinear=False),
    )
    back = cubemap.rotate_cubemap(rotated, cubemap.TARGET_TO_Y_UP.T)
    np.testing.assert_array_equal(back, faces)


def test_pisa_faces_follow_the_documented_convention(shared_data):
    import cv2

    names = cubemap.FACE_FILE_NAMES
    faces = np.stack(
        [
            cv2.imread(str(shared_data / "cubes" / "pisaHDR" / f"{n}.hdr"), cv2.IMREAD_UNCHANGED)[..., ::-1]
            for n in names
        ]
    )
    r = faces.shape[1]
    # Adjacent faces agree across their shared edge: +X's right column meets -Z's left column.
    px_right = faces[0, :, -1]
    nz_left = faces[5, :, 0]
    other = faces[4, :, 0]  # +Z left column is far from +X's right edge
    assert np.abs(px_right - nz_left).mean() < 0.5 * np.abs(px_right - other).mean()
    assert r == 256
