"""Mirror and diffuse spheres, tone mapping and the comparison sheet (gleam_node.outputs.preview)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.mapping import cubemap
from gleam_node.outputs import preview

# A distinct colour per face: +X red, -X cyan, +Y green, -Y magenta, +Z blue, -Z yellow.
FACE_COLOURS = np.array([[1, 0, 0], [0, 1, 1], [0, 1, 0], [1, 0, 1], [0, 0, 1], [1, 1, 0]], dtype=np.float32)


def coloured_faces(face_size: int = 16) -> np.ndarray:
    return np.broadcast_to(FACE_COLOURS[:, None, None, :], (6, face_size, face_size, 3)).copy()


def face_of(direction) -> int:
    return int(cubemap.directions_to_face_st(np.asarray([direction], dtype=np.float64))[0][0])


def test_mirror_sphere_reflects_the_viewer_at_the_centre_and_up_at_45_degrees():
    size = 101  # odd: pixel 50 is the exact centre
    view_from = (0.0, -1.0, 0.0)
    image = preview.render_mirror_sphere(coloured_faces(), size, view_from=view_from, up=(0, 0, 1))
    # Centre normal = view direction: the ray comes straight back, showing what is behind the viewer.
    np.testing.assert_allclose(image[50, 50], FACE_COLOURS[face_of(view_from)], atol=1e-5)
    # A normal 45 degrees up (w = sin 45) reflects the view ray straight up (+Z, blue).
    row = int(round((1.0 - math.sin(math.radians(45))) * size / 2 - 0.5))
    np.testing.assert_allclose(image[row, 50], FACE_COLOURS[4], atol=1e-5)
    # 45 degrees to the right: reflects towards +X (right of a viewer at -y looking along +y).
    col = int(round((1.0 + math.sin(math.radians(45))) * size / 2 - 0.5))
    np.testing.assert_allclose(image[50, col], FACE_COLOURS[0], atol=1e-5)
    # Corners are outside the sphere.
    np.testing.assert_allclose(image[0, 0], preview.BACKGROUND_LINEAR)


@settings(max_examples=25, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.integers(8, 40))
def test_sphere_normals_are_unit_inside_and_face_the_viewer(x, y, z, size):
    view = np.array([x, y, z])
    if np.linalg.norm(view) < 0.1 or np.linalg.norm(np.cross(view, [0, 0, 1])) < 0.1:
        return  # degenerate view or view parallel to up
    normals, mask = preview.sphere_normals(size, view_from=view, up=(0, 0, 1))
    assert mask.sum() > 0.6 * size * size  # pi/4 of the square, minus edge pixels
    n = normals[mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    assert np.all(n @ (view / np.linalg.norm(view)) >= -1e-9)
    assert not normals[~mask].any()


def test_mirror_sphere_of_a_uniform_environment_is_uniform():
    faces = np.full((6, 8, 8, 3), 0.5, dtype=np.float32)
    image = preview.render_mirror_sphere(faces, 32)
    _, mask = preview.sphere_normals(32)
    np.testing.assert_allclose(image[mask], 0.5, atol=1e-6)


def test_diffuse_sphere_of_a_uniform_environment_is_albedo_times_radiance():
    faces = np.full((6, 16, 16, 3), 2.0, dtype=np.float32)
    image = preview.render_diffuse_sphere(faces, 32, albedo=0.5)
    _, mask = preview.sphere_normals(32)
    np.testing.assert_allclose(image[mask], 1.0, rtol=0.02)


def test_diffuse_sphere_is_brighter_on_the_side_facing_the_light():
    faces = np.full((6, 16, 16, 3), 0.05, dtype=np.float32)
    faces[4] = 5.0  # +Z face lit: light from above
    image = preview.render_diffuse_sphere(faces, 41, view_from=(0, -1, 0), up=(0, 0, 1))
    top, bottom = image[3, 20], image[37, 20]
    assert np.all(top > 5 * bottom)


def test_bad_faces_raise_a_preview_error():
    with pytest.raises(preview.PreviewError, match=r"\(6, R, R, 3\)"):
        preview.render_mirror_sphere(np.zeros((5, 8, 8, 3)), 16)
    with pytest.raises(preview.PreviewError, match="exposure"):
        preview.tonemap_srgb8(np.zeros((2, 3)), exposure=float("nan"))


def test_tonemap_is_monotone_bounded_and_srgb_at_the_ends():
    x = np.linspace(0.0, 1000.0, 2001)[:, None].repeat(3, axis=1)
    out = preview.tonemap_srgb8(x, exposure=1.0)
    assert out.dtype == np.uint8
    assert out[0].tolist() == [0, 0, 0]
    assert np.all(np.diff(out[:, 0].astype(int)) >= 0)
    assert out[-1, 0] >= 254
    # Reinhard at L = 1 gives 0.5 linear -> sRGB 0.7354 -> 188.
    assert abs(int(preview.tonemap_srgb8(np.ones((1, 3)), 1.0)[0, 0]) - 188) <= 1
    # Non-finite values are black, not an exception.
    bad = preview.tonemap_srgb8(np.array([[np.nan, np.inf, -1.0]]), 1.0)
    assert bad.tolist() == [[0, 0, 0]]


def test_auto_exposure_puts_the_log_average_at_the_key():
    image = np.full((4, 4, 3), 8.0)
    assert preview.auto_exposure(image, key=0.25) == pytest.approx(0.25 / 8.0, rel=1e-5)
    assert preview.auto_exposure(np.zeros((2, 2, 3))) == 1.0


def test_comparison_sheet_has_one_band_per_row_and_survives_png():
    truth = coloured_faces(16)
    dark = truth * 0.1
    rows = [
        preview.PreviewRow(("ground truth", "synthetic scene"), truth),
        preview.PreviewRow(("node-0", "coverage 50%"), dark),
        preview.PreviewRow(("node-1", "no outputs"), None),
    ]
    tile = 48
    sheet = preview.comparison_sheet(rows, tile_px=tile, title="gleam demo", label_width_px=200)
    assert sheet.dtype == np.uint8 and sheet.shape[2] == 3
    assert sheet.shape[1] == 200 + 6 * tile + 5 * 8
    header_h, pad = 56, 8
    assert sheet.shape[0] == header_h + 3 * (tile + pad) + pad
    x0 = 200 + pad

    def band(k):
        return sheet[header_h + k * (tile + pad) : header_h + k * (tile + pad) + tile, x0 : x0 + 2 * tile]

    # Same exposure for every row: the 10x darker estimate is visibly darker than the truth.
    assert band(0).mean() > band(1).mean() + 30
    # The equirect's centre column is +x (red) in the truth row.
    centre = band(0)[tile // 2, tile]
    assert centre[0] > 200 and centre[1] < 60 and centre[2] < 60
    # A missing estimate leaves the background (plus a text label), not an image.
    assert band(2).mean() < 60
    # Error column: empty for the reference, bright for the 10x darker estimate (|ln 0.1| = 2.3).
    xe = x0 + 4 * tile + 3 * pad

    def error(k):
        return sheet[header_h + k * (tile + pad) : header_h + k * (tile + pad) + tile, xe : xe + 2 * tile]

    assert np.all(error(0) == 32)
    assert error(1).mean() > 150
    decoded = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(preview.encode_png(sheet), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )
    np.testing.assert_array_equal(decoded, sheet)


def test_log_error_is_zero_for_equal_images_and_ln_of_the_ratio_otherwise():
    truth = np.full((4, 8, 3), 2.0)
    np.testing.assert_allclose(preview.log_error_image(truth, truth), 0.0, atol=1e-12)
    np.testing.assert_allclose(preview.log_error_image(truth * 4.0, truth), math.log(4.0), rtol=1e-3)
    colours = preview.error_colours(np.array([0.0, 10.0]))
    assert colours[0].sum() < 20 and colours[1].sum() > 500  # inferno: black ... pale yellow
    with pytest.raises(preview.PreviewError, match="shape"):
        preview.log_error_image(truth, truth[:2])


def test_write_comparison_png_writes_the_file(tmp_path):
    path = preview.write_comparison_png(
        tmp_path / "comparison.png", [preview.PreviewRow(("truth",), coloured_faces(8))], tile_px=32
    )
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 32


def test_the_ball_preview_from_the_crop_the_ball_mode_keeps_equals_the_whole_photos():
    from gleam_node.capture.frame import frame_from_rgb8
    from gleam_node.photo.ballmode import _preview_crop

    rng = np.random.default_rng(5)
    levels = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
    linear = frame_from_rgb8(levels, capture_time_s=0.0, index=0)
    deferred = frame_from_rgb8(levels, capture_time_s=0.0, index=0, linear=False)  # a one-shot's photo
    photo = linear.image
    faces = coloured_faces(16)
    for x, y, r in ((200.3, 140.7, 60.2), (30.5, 280.2, 45.0)):  # inside, and cut by the frame's corner
        circle = type("Circle", (), {"x": x, "y": y, "r": r})()
        whole = preview.ball_beside_photo(photo, (x, y, r), faces, tile_px=96)
        for frame in (linear, deferred):
            crop, x0, y0 = _preview_crop(frame, circle)
            assert crop.size < photo.size
            cut = preview.ball_beside_photo(crop, (x - x0, y - y0, r), faces, tile_px=96)
            assert np.abs(whole.astype(int) - cut.astype(int)).max() <= 1
