"""Environment-map loading: every supported layout, seams, frames, and errors (real data where present)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gleam_node.mapping import cubemap, envmaps, lighting
from gleam_node.mapping.envmaps import EnvironmentFileError, load_environment


def _seam_steps(faces):
    """Per face side (24): mean |log1p| step across the seam, and the larger of the steps to the
    next texel inward on either side of it (real probes have rough regions, e.g. the rim of the
    angular map that became the back face)."""
    r = faces.shape[1]
    c = cubemap.texel_centres_st(r)
    k = np.arange(r)
    lf = np.log1p(np.maximum(faces, 0))
    out = []
    for f in range(6):
        for rows, cols, s, t, inward in (
            (np.zeros(r, int), k, c, np.full(r, -1 - 1 / r), (1, 0)),
            (np.full(r, r - 1), k, c, np.full(r, 1 + 1 / r), (-1, 0)),
            (k, np.zeros(r, int), np.full(r, -1 - 1 / r), c, (0, 1)),
            (k, np.full(r, r - 1), np.full(r, 1 + 1 / r), c, (0, -1)),
        ):
            of, orow, ocol = cubemap.directions_to_texels(cubemap.face_st_to_directions(np.full(r, f), s, t), r)
            across = np.abs(lf[f, rows, cols] - lf[of, orow, ocol]).mean()
            inner = np.abs(lf[f, rows, cols] - lf[f, rows + inward[0], cols + inward[1]]).mean()
            out.append([f, across, inner, int(of[0])])
    # Two faces share exactly one edge: the partner side is the one of face `of` facing back to f.
    inner_of = {(f, of): inner for f, _, inner, of in out}
    return [(f, across, max(inner, inner_of[(of, f)])) for f, across, inner, of in out]


SOURCES = [
    "probes/grace_cross.hdr",
    "probes/stpeters_cross.hdr",
    "probes/stpeters_probe.jpg",
    "cubes/pisaHDR",
    "cubes/Bridge2",
    "equirect/venice_sunset_1k.hdr",
    "equirect/royal_esplanade_1k.hdr",
]


@pytest.mark.realdata
@pytest.mark.parametrize("name", SOURCES)
def test_every_layout_loads_with_continuous_seams(shared_data, name):
    faces = load_environment(shared_data / name, face_size=64)
    assert faces.shape == (6, 64, 64, 3) and faces.dtype == np.float32
    assert np.all(np.isfinite(faces)) and faces.min() >= 0 and faces.max() > 0
    for f, across, inner in _seam_steps(faces):
        # A mis-oriented face shows up as a step several times the interior gradient.
        assert across < 2.0 * inner + 0.01, (name, f, across, inner)


@pytest.mark.realdata
def test_a_wrongly_oriented_face_is_caught_by_the_seam_check(shared_data):
    faces = load_environment(shared_data / "probes" / "grace_cross.hdr", face_size=64)
    faces[4] = faces[4, ::-1]  # flip +Z upside down
    assert any(across > 2.0 * inner + 0.01 for _, across, inner in _seam_steps(faces))


@pytest.mark.realdata
def test_vertical_cross_at_native_size_copies_cells_exactly(shared_data):
    path = shared_data / "probes" / "grace_cross.hdr"
    cross = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
    faces = load_environment(path, frame="file")
    c = cross.shape[1] // 3
    assert faces.shape == (6, c, c, 3)
    same = dict(rtol=1e-4, atol=1e-6)  # bilinear taps land on pixel centres up to rounding
    np.testing.assert_allclose(faces[4], cross[c : 2 * c, c : 2 * c], **same)  # front = +Z
    np.testing.assert_allclose(faces[0], cross[c : 2 * c, 2 * c : 3 * c], **same)  # right = +X
    np.testing.assert_allclose(faces[5], cross[3 * c : 4 * c, c : 2 * c][::-1, ::-1], **same)  # back, upside down
    assert faces.max() == pytest.approx(cross.max())


@pytest.mark.realdata
def test_angular_map_agrees_with_the_cross_of_the_same_probe(shared_data):
    # The probe JPEG is a tone-mapped preview: compare ranks (Spearman), which tone mapping keeps.
    # Measured 0.994; mirroring x drops it to about 0.6.
    probe = load_environment(shared_data / "probes" / "stpeters_probe.jpg", face_size=32)
    cross = load_environment(shared_data / "probes" / "stpeters_cross.hdr", face_size=32)
    assert probe.max() <= 1.0 + 1e-6  # 8-bit sRGB linearised to [0, 1]
    a = np.argsort(np.argsort(lighting.luminance(probe).ravel()))
    b = np.argsort(np.argsort(lighting.luminance(cross).ravel()))
    assert np.corrcoef(a, b)[0, 1] > 0.97


@pytest.mark.realdata
def test_y_up_sources_are_rotated_into_the_z_up_target_frame(shared_data):
    pisa = load_environment(shared_data / "cubes" / "pisaHDR", face_size=32)
    original_py = cv2.imread(str(shared_data / "cubes" / "pisaHDR" / "py.hdr"), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
    original_py = cv2.resize(original_py, (32, 32), interpolation=cv2.INTER_AREA)
    # The renderer's +Y (the sky) is the target frame's +Z (out of the marker, up in the room).
    assert lighting.luminance(pisa[4]).mean() > lighting.luminance(pisa[5]).mean()
    y_up_again = cubemap.rotate_cubemap(pisa, cubemap.TARGET_TO_Y_UP)
    np.testing.assert_allclose(y_up_again[2], original_py, rtol=1e-5, atol=1e-6)
    venice = load_environment(shared_data / "equirect" / "venice_sunset_1k.hdr", face_size=32)
    assert lighting.dominant_light(venice).direction[2] > 0  # the sun is above the horizon


@pytest.mark.realdata
def test_probes_are_turned_upright_in_the_target_frame(shared_data):
    path = shared_data / "probes" / "grace_cross.hdr"
    in_file = load_environment(path, face_size=32, frame="file")
    in_target = load_environment(path, face_size=32)
    # The probe's up (+y) is the target frame's up (+z), exactly (an axis permutation).
    np.testing.assert_array_equal(in_target, cubemap.rotate_cubemap(in_file, cubemap.TARGET_TO_Y_UP.T))
    up = np.array([[0.0, 0.0, 1.0]])
    np.testing.assert_allclose(
        cubemap.sample_cubemap(in_target, up), cubemap.sample_cubemap(in_file, up @ cubemap.TARGET_TO_Y_UP.T)
    )


def test_exr_environment_loads_as_linear_hdr(tmp_path):
    from gleam_node.capture.exr import write_exr

    d = cubemap.equirect_directions(32, up="y")
    sky = (1.0 + 50.0 * np.clip(d[..., 1:2], 0, None) ** 8) * np.array([0.5, 0.7, 1.0])  # bright zenith
    path = tmp_path / "sky.exr"
    write_exr(path, sky)
    faces = load_environment(path, face_size=16)
    assert faces.max() > 10.0  # HDR values survive
    assert lighting.dominant_light(faces).direction[2] > 0.9  # the y-up file's zenith is target +z


@pytest.mark.realdata
def test_equirect_and_face_folder_conventions_agree(shared_data, tmp_path):
    pisa_y_up = cubemap.rotate_cubemap(load_environment(shared_data / "cubes" / "pisaHDR", 64), cubemap.TARGET_TO_Y_UP)
    equirect = cubemap.cubemap_to_equirect(pisa_y_up, 256, up="y")  # a y-up HDRI of the same scene
    path = tmp_path / "pisa_equirect.hdr"
    assert cv2.imwrite(str(path), equirect[:, :, ::-1].astype(np.float32))
    via_equirect = load_environment(path, face_size=64)
    via_folder = load_environment(shared_data / "cubes" / "pisaHDR", face_size=64)
    rel = np.abs(via_equirect - via_folder).mean() / via_folder.mean()
    assert rel < 0.05


@pytest.mark.realdata
def test_ldr_faces_are_linearised(shared_data):
    faces = load_environment(shared_data / "cubes" / "Bridge2", face_size=32)
    srgb = cv2.imread(str(shared_data / "cubes" / "Bridge2" / "posx.jpg"))[:, :, ::-1] / 255.0
    assert faces.max() <= 1.0 + 1e-6
    assert faces.mean() < srgb.mean()  # linear values of mid-tones are darker than their codes
    np.testing.assert_allclose(envmaps.srgb_to_linear(np.array([0.0, 0.5, 1.0])), [0.0, 0.214041, 1.0], rtol=1e-5)


def test_errors_name_the_file_and_the_problem(tmp_path):
    cases = []
    cases.append((tmp_path / "missing.hdr", "no such file"))
    odd = tmp_path / "odd.hdr"
    cv2.imwrite(str(odd), np.ones((10, 17, 3), np.float32))
    cases.append((odd, "cannot tell the layout"))
    probe = tmp_path / "thing_probe.hdr"
    cv2.imwrite(str(probe), np.ones((10, 12, 3), np.float32))
    cases.append((probe, "must be square"))
    corrupt = tmp_path / "corrupt.hdr"
    corrupt.write_bytes(b"not an image at all")
    cases.append((corrupt, "cannot decode"))
    folder = tmp_path / "faces"
    folder.mkdir()
    cv2.imwrite(str(folder / "px.png"), np.zeros((16, 16, 3), np.uint8))
    cases.append((folder, "six faces"))
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    cases.append((text, "unsupported file type"))
    for path, problem in cases:
        with pytest.raises(EnvironmentFileError) as info:
            load_environment(path)
        message = str(info.value)
        assert str(path) in message and problem in message and "\n" not in message


def test_corrupt_exr_says_so_in_one_line(tmp_path):
    path = tmp_path / "sky.exr"
    path.write_bytes(b"\x76\x2f\x31\x01" + b"\x00" * 64)  # EXR magic, no valid content
    with pytest.raises(EnvironmentFileError) as info:
        load_environment(path)
    assert str(path) in str(info.value)
    assert ("OpenEXR" in str(info.value)) or ("cannot decode" in str(info.value))


def test_face_size_is_validated(tmp_path):
    with pytest.raises(EnvironmentFileError, match="face_size"):
        load_environment(tmp_path, face_size=8)
