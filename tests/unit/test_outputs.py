"""Outputs load back with the documented layout, in either frame; every file is written atomically."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from gleam_node.mapping import cubemap, envmaps, lighting
from gleam_node.outputs import files as outputs
from gleam_node.mapping.compose import ComposeResult, compose_cubemap
from gleam_node.outputs.files import OutputError, write_bytes_atomic, write_json_atomic, write_outputs

R = 32


def _result():
    d = cubemap.face_texel_directions(R).astype(np.float64)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    light = np.array([0.6, 0.0, 0.8])
    faces = 0.2 + 0.1 * d[..., 2:3] + 30.0 * (d @ light > np.cos(np.radians(8)))[..., None]
    faces = (faces * np.array([1.0, 0.5, 0.25])).astype(np.float32)
    mask = np.zeros((6, R, R), bool)
    mask[4, :10] = True
    return ComposeResult(faces, mask, 123)


def _no_temp_files(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")] == []


def test_target_frame_outputs_load_back(tmp_path):
    res = _result()
    paths = write_outputs(
        tmp_path,
        res,
        time_s=12.5,
        sample_count=123,
        nodes=["b", "a"],
        exposure=0.5,
        extra_metadata={"policy": "coverage-4"},
    )
    names = {
        "cubemap.npz",
        "px.png",
        "nx.png",
        "py.png",
        "ny.png",
        "pz.png",
        "nz.png",
        "cross.png",
        "equirect.hdr",
        "sh9.json",
        "light.json",
    }
    assert set(paths) == names and all(paths[n].is_file() for n in names) and _no_temp_files(tmp_path)

    with np.load(paths["cubemap.npz"], allow_pickle=False) as data:
        np.testing.assert_array_equal(data["faces"], res.faces)
        assert data["faces"].dtype == np.float32
        np.testing.assert_array_equal(data["idw_mask"], res.idw_mask)
        meta = json.loads(str(data["metadata"]))
    assert meta["face_order"] == ["+X", "-X", "+Y", "-Y", "+Z", "-Z"] and meta["frame"] == "target"
    assert meta["time_s"] == 12.5 and meta["sample_count"] == 123 and meta["nodes"] == ["a", "b"]
    assert meta["policy"] == "coverage-4" and meta["png_exposure"] == 0.5

    pz = cv2.imread(str(paths["pz.png"]))
    assert pz.shape == (R, R, 3) and pz.dtype == np.uint8
    np.testing.assert_array_equal(pz[:, :, ::-1], outputs.to_srgb8(res.faces[4], 0.5))
    cross = cv2.imread(str(paths["cross.png"]))[:, :, ::-1]
    assert cross.shape == (3 * R, 4 * R, 3)
    np.testing.assert_array_equal(cross[R : 2 * R, R : 2 * R], pz[:, :, ::-1])  # +Z in the centre
    np.testing.assert_array_equal(cross[0:R, R : 2 * R], cv2.imread(str(paths["py.png"]))[:, :, ::-1])
    assert not cross[:R, :R].any()

    equirect = cv2.imread(str(paths["equirect.hdr"]), cv2.IMREAD_UNCHANGED)
    assert equirect.shape == (2 * R, 4 * R, 3) and equirect.dtype == np.float32
    rgb = equirect[:, :, ::-1]
    expected = cubemap.cubemap_to_equirect(res.faces, 2 * R)
    # RGBE shares one exponent per pixel: error up to ~1/128 of the pixel's largest channel.
    assert np.all(np.abs(rgb - expected) <= expected.max(axis=-1, keepdims=True) / 128 + 1e-6)
    assert rgb[..., 0].mean() > 2 * rgb[..., 2].mean()  # red stays red: BGR handled

    sh = json.loads(paths["sh9.json"].read_text())
    assert sh["order"] == ["L00", "L1-1", "L10", "L11", "L2-2", "L2-1", "L20", "L21", "L22"]
    assert sh["frame"] == "target"
    np.testing.assert_allclose(sh["coefficients"], lighting.sh9_coefficients(res.faces), rtol=1e-12)

    light = json.loads(paths["light.json"].read_text())
    direction = np.array(light["main_light"]["direction"])
    assert np.degrees(np.arccos(direction @ np.array([0.6, 0.0, 0.8]))) < 1.0
    assert light["main_light"]["colour"] == pytest.approx([1.0, 0.5, 0.25], rel=0.02)
    assert light["main_light"]["angular_size_deg"] == pytest.approx(16.0, rel=0.15)
    assert len(light["ambient"]["spherical_harmonics"]) == 9
    main = light["main_light"]
    assert "radiance_rgb" not in main and "irradiance_rgb" not in main


@pytest.mark.parametrize("radiance", [(100.0, 0.0, 0.0), (40.0, 40.0, 40.0)], ids=["red", "white"])
def test_light_json_integrated_rgb_is_the_per_channel_integral(tmp_path, radiance):
    # A small source of known radiance on a black sky: its integral is radiance x its solid angle,
    # per channel (colour x intensity is not: pure red gave 0.2126 of the red integral).
    d, w = cubemap.texel_geometry(R)
    inside = d @ np.array([0.0, 0.6, 0.8]) >= np.cos(np.radians(6))
    faces = np.where(inside[:, None], np.asarray(radiance, np.float32), 0.0).reshape(6, R, R, 3).astype(np.float32)
    expected = np.asarray(radiance) * w[inside].sum()
    paths = write_outputs(
        tmp_path, ComposeResult(faces, np.ones((6, R, R), bool), 1), time_s=0.0, sample_count=1, nodes=["a"]
    )
    main = json.loads(paths["light.json"].read_text())["main_light"]
    np.testing.assert_allclose(main["integrated_rgb"], expected, rtol=1e-4, atol=1e-9)
    assert main["solid_angle_sr"] == pytest.approx(w[inside].sum(), rel=1e-5)


def test_y_up_frame_rotates_everything(tmp_path):
    res = _result()
    paths = write_outputs(tmp_path, res, time_s=1.0, sample_count=5, nodes=["a"], frame="y-up")
    t = cubemap.TARGET_TO_Y_UP
    with np.load(paths["cubemap.npz"]) as data:
        np.testing.assert_array_equal(data["faces"], cubemap.rotate_cubemap(res.faces, t))
        assert data["idw_mask"].sum() == res.idw_mask.sum()
        # Target +Z (out of the marker) is the renderer's +Y: (s, -t, 1) -> (s, 1, t), rows unchanged.
        assert data["idw_mask"][2, :10].all()
        meta = json.loads(str(data["metadata"]))
    assert meta["frame"] == "y_up" and "y-up" in meta["frame_description"]
    light = json.loads(paths["light.json"].read_text())
    assert light["frame"] == "y_up"
    np.testing.assert_allclose(light["main_light"]["direction"], t @ np.array([0.6, 0.0, 0.8]), atol=0.02)
    # Loading our own y-up npz brings it back into the target frame.
    np.testing.assert_allclose(envmaps.load_environment(paths["cubemap.npz"]), res.faces)


def test_auto_exposure_maps_the_99th_percentile_to_white(tmp_path):
    res = _result()
    exposure = outputs.auto_exposure(res.faces)
    assert 1.0 < exposure < 10.0  # set by the 0.1..0.3 background, not by the 30x light
    meta = json.loads(
        str(np.load(write_outputs(tmp_path, res, time_s=0, sample_count=0, nodes=[])["cubemap.npz"])["metadata"])
    )
    assert meta["png_exposure"] == pytest.approx(exposure)


def test_writer_crash_leaves_no_partial_file(tmp_path):
    target = tmp_path / "light.json"
    write_json_atomic(target, {"old": True})

    def crash_half_way(f):
        f.write(b'{"new": tr')
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        outputs._write_atomic(target, crash_half_way)
    assert json.loads(target.read_text()) == {"old": True}  # old content intact, never half-written
    assert _no_temp_files(tmp_path)
    with pytest.raises(RuntimeError):
        outputs._write_atomic(tmp_path / "fresh.bin", crash_half_way)
    assert not (tmp_path / "fresh.bin").exists() and _no_temp_files(tmp_path)


def test_crash_during_write_outputs_keeps_every_file_whole(tmp_path, monkeypatch):
    res = _result()
    write_outputs(tmp_path, res, time_s=1.0, sample_count=1, nodes=["a"])
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    original = outputs.write_bytes_atomic

    def failing(path, data):
        if path.name == "equirect.hdr":
            # Crash after part of the data went out.
            return outputs._write_atomic(path, lambda f: (f.write(data[: len(data) // 2]), 1 / 0))
        return original(path, data)

    monkeypatch.setattr(outputs, "write_bytes_atomic", failing)
    changed = ComposeResult(res.faces * 2, res.idw_mask, 2)
    with pytest.raises(ZeroDivisionError):
        write_outputs(tmp_path, changed, time_s=2.0, sample_count=2, nodes=["a"])
    assert _no_temp_files(tmp_path)
    assert (tmp_path / "equirect.hdr").read_bytes() == before["equirect.hdr"]
    for p in tmp_path.iterdir():  # every file is either the old one or a whole new one
        if p.suffix == ".png":
            assert cv2.imread(str(p)) is not None
    with np.load(tmp_path / "cubemap.npz") as data:
        assert json.loads(str(data["metadata"]))["sample_count"] == 2


def test_small_helpers_and_errors(tmp_path):
    write_bytes_atomic(tmp_path / "sub" / "x.bin", b"abc")
    assert (tmp_path / "sub" / "x.bin").read_bytes() == b"abc"
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "bad.json", {"x": float("nan")})
    assert not (tmp_path / "bad.json").exists()
    res = _result()
    with pytest.raises(OutputError, match="frame"):
        write_outputs(tmp_path, res, time_s=0, sample_count=0, nodes=[], frame="z_up")
    with pytest.raises(OutputError, match="exposure"):
        write_outputs(tmp_path, res, time_s=0, sample_count=0, nodes=[], exposure=-1.0)


def test_outputs_of_a_real_composition(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    res = compose_cubemap(d, np.abs(d).astype(np.float32), face_size=16)
    paths = write_outputs(tmp_path, res, time_s=0.0, sample_count=res.sample_count, nodes=["n1"])
    with np.load(paths["cubemap.npz"]) as data:
        assert data["faces"].shape == (6, 16, 16, 3) and data["idw_mask"].dtype == bool


def test_outputs_are_readable_by_other_users_as_umask_allows(tmp_path):
    import os
    import stat

    path = tmp_path / "x.json"
    write_json_atomic(path, {"a": 1})
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_srgb8_table_equals_the_curve_value_for_value(dtype):
    from gleam_node.capture.colour import _srgb8_tables, linear_to_srgb, linear_to_srgb8

    thresholds = _srgb8_tables(np.dtype(dtype).str)[1][:-1]
    rng = np.random.default_rng(3)
    v = np.concatenate(
        [
            rng.random(200_000),
            rng.random(50_000) ** 6,  # near black, where the curve is steepest
            thresholds,
            np.nextafter(thresholds, np.array(0, dtype)),  # each side of every code's edge
            [0.0, 1.0],
        ]
    ).astype(dtype)
    expected = np.round(linear_to_srgb(v) * 255.0).astype(np.uint8)
    np.testing.assert_array_equal(linear_to_srgb8(v), expected)
    np.testing.assert_array_equal(linear_to_srgb8(v.reshape(-1, 2)), expected.reshape(-1, 2))


def test_remap_lookup_matches_sample_cubemap_at_face_edges_and_seams():
    rng = np.random.default_rng(4)
    faces = rng.random((6, 9, 9, 3)).astype(np.float32) * np.float32(50.0)
    d = rng.normal(size=(40, 70, 3))
    d[0, :6] = [[1, 1, 1], [1, -1, 0], [0, 1, -1], [-1, 0, 0], [0, 0, 1], [1, 1e-9, -1]]  # corners, seams, centres
    got = outputs.remap_cubemap(faces, d)
    want = cubemap.sample_cubemap(faces, d.reshape(-1, 3)).reshape(got.shape)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)  # (float32 texel coordinates)


@pytest.mark.parametrize("height, up", [(37, "z"), (37, "y"), (200, "z")])
def test_remap_equirect_in_row_blocks_is_the_whole_images_lookup_bit_for_bit(height, up):
    # 200: blocks of 40 rows; 37: rows that do not divide the block, the last block short.
    rng = np.random.default_rng(5)
    faces = rng.random((6, 11, 11, 3)).astype(np.float32) * np.float32(20.0)
    rotation = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    whole = cubemap.equirect_directions(height, up=up)
    np.testing.assert_array_equal(outputs.remap_equirect(faces, height, up), outputs.remap_cubemap(faces, whole))
    np.testing.assert_array_equal(
        outputs.remap_equirect(faces, height, up, rotation), outputs.remap_cubemap(faces, whole @ rotation)
    )
    rows = cubemap.equirect_directions(height, up=up, rows=slice(3, 9))
    np.testing.assert_array_equal(rows, whole[3:9])
