"""Quality metrics against ground truth: known values for each metric."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.mapping import cubemap
from gleam_node.outputs import metrics


def _env(face_size=32):
    d = cubemap.face_texel_directions(face_size).astype(np.float64)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    light = np.array([0.0, 0.6, 0.8])
    val = 0.5 + 0.3 * d[..., 2:3] + 50.0 * (d @ light > np.cos(np.radians(6)))[..., None]
    return (val * np.array([1.0, 0.9, 0.8])).astype(np.float32)


def test_identical_maps():
    truth = _env()
    assert metrics.rmse(truth, truth) == 0.0 and metrics.rmse(truth, truth, log=True) == 0.0
    assert metrics.psnr(truth, truth) == float("inf")
    q = metrics.compare(truth, truth)
    assert q["psnr_linear_db"] is None and q["rmse"] == 0.0  # inf -> None, JSON-ready
    assert q["dominant_light_error_deg"] == 0.0 and q["sh9_irradiance_relative_error"] == 0.0
    assert "coverage" not in q


def test_rmse_and_psnr_known_values():
    truth = np.ones((6, 16, 16, 3), np.float32)
    est = truth * 1.1
    assert metrics.rmse(est, truth) == pytest.approx(0.1, rel=1e-5)
    # Peak = 99th percentile of the truth = 1, so PSNR = 20 log10(1 / 0.1) = 20 dB.
    assert metrics.psnr(est, truth) == pytest.approx(20.0, rel=1e-4)
    # Log space: a uniform 10 % error is ln(1.1) whatever the level.
    assert metrics.rmse(est * 100, truth * 100, log=True) == pytest.approx(np.log(1.1), rel=1e-3)


def test_errors_are_solid_angle_weighted():
    r = 16
    truth = np.zeros((6, r, r, 3), np.float32)
    est = truth.copy()
    est[4, 0, 0] = 1.0  # a corner texel (small solid angle)
    corner = metrics.rmse(est, truth)
    est = truth.copy()
    est[4, r // 2, r // 2] = 1.0  # a centre texel (larger solid angle)
    assert metrics.rmse(est, truth) > corner * 1.5


def test_truth_of_another_size_is_resampled():
    truth = _env(64)
    assert metrics.rmse(metrics.resample_faces(truth, 32), truth) == pytest.approx(0.0, abs=1e-6)


def _coverage_reference(directions, within_deg, face_size):
    """The definition, by brute force: texel centres within within_deg of a sample snapped to the 4x
    finer grid (every texel against every occupied fine texel)."""
    d = np.asarray(directions, dtype=np.float64)
    d = d[np.linalg.norm(d, axis=1) > 0]
    fine = 4 * face_size
    f, i, j = cubemap.directions_to_texels(d, fine)
    occupied = metrics._unit_texel_directions(fine)[np.unique((f * fine + i) * fine + j)]
    grid = metrics._unit_texel_directions(face_size)
    dots = metrics._dot3(grid[:, None, :], occupied[None, :, :])
    return (dots >= np.cos(np.radians(within_deg))).any(axis=1).reshape(6, face_size, face_size)


@settings(max_examples=25, deadline=None)
@given(
    st.integers(1, 400),
    st.sampled_from([0.0, 1.0, 2.5, 5.0, 9.5, 25.0]),
    st.sampled_from([4, 6, 8, 32]),
    st.integers(0, 2**32 - 1),
)
def test_coverage_mask_is_the_brute_force_definition(n, within_deg, face_size, seed):
    """The neighbour table (made once; the brute force cost ~1 s and ~55 MB a call at 32 texels) and
    the chunked path beyond 10 degrees give exactly the definition's texels."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[: n // 3, 2] = np.abs(d[: n // 3, 2]) + 2.0  # a cluster, as one view's samples are
    np.testing.assert_array_equal(
        metrics.coverage_mask(d, within_deg, face_size=face_size), _coverage_reference(d, within_deg, face_size)
    )


def test_coverage():
    assert metrics.coverage(np.zeros((0, 3))) == 0.0
    cap = metrics.coverage(np.array([[0.0, 0.0, 1.0]]), within_deg=20.0)
    assert cap == pytest.approx((1 - np.cos(np.radians(20))) / 2, rel=0.1)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    assert metrics.coverage(d, within_deg=5.0) > 0.999
    upper = d[d[:, 2] > 0]
    assert metrics.coverage(upper, within_deg=5.0) == pytest.approx(0.5 + np.sin(np.radians(5)) / 2, abs=0.02)
    with pytest.raises(metrics.MetricsInputError, match="within_deg"):
        metrics.coverage(d, within_deg=-1.0)


def test_dominant_light_error_and_sh9_error_of_a_rotated_map():
    truth = _env()
    # Rotating the environment 90 degrees about z moves the light from (0, .6, .8) to (-.6, 0, .8).
    rotated = cubemap.rotate_cubemap(truth, np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]))
    expected = np.degrees(np.arccos(0.8 * 0.8))
    assert metrics.dominant_light_error_deg(rotated, truth) == pytest.approx(expected, abs=1.0)
    assert metrics.sh9_irradiance_relative_error(rotated, truth) > 0.1
    assert metrics.sh9_irradiance_relative_error(truth * 1.02, truth) == pytest.approx(0.02, rel=1e-3)


def test_compare_reports_everything_with_samples():
    truth = _env()
    q = metrics.compare(truth * 1.05, truth, np.array([[0.0, 0.0, 1.0]]))
    assert set(q) == {
        "rmse",
        "rmse_log",
        "psnr_linear_db",
        "psnr_log_db",
        "dominant_light_error_deg",
        "sh9_irradiance_relative_error",
        "coverage",
        "coverage_within_deg",
        "sh9_band_power_errors",
        "sh9_band_power_max_error",
        "bright_energy_share",
        "bright_energy_share_truth",
        "bright_energy_share_ratio",
    }
    assert 0 < q["coverage"] < 0.01 and q["psnr_linear_db"] > 0
    # A gain changes no band-power ratio and no energy share.
    assert q["sh9_band_power_max_error"] == pytest.approx(0.0, abs=1e-6)
    assert q["bright_energy_share_ratio"] == pytest.approx(1.0)


def test_band_powers_and_bright_share_see_a_clipped_sun():
    truth = _env()
    # The light clipped at 4x the sky, as an 8-bit frame leaves it: the map is less directional
    # (band powers above 0 fall) and its brightest 2 % hold less of the energy.
    q = metrics.compare(np.minimum(truth, 4.0), truth)
    p1, p2 = q["sh9_band_power_errors"]["P1/P0"], q["sh9_band_power_errors"]["P2/P0"]
    assert max(p1) < 0 and max(p2) < 0 and q["sh9_band_power_max_error"] == pytest.approx(-min(p1 + p2))
    assert q["bright_energy_share_ratio"] < 0.9
    np.testing.assert_allclose(metrics.sh9_band_powers(np.eye(9)[:, :3]), [[1, 0, 0], [0, 1, 1], [0, 0, 0]])


def test_the_reference_replaces_the_coarse_truth_for_light_and_sh9():
    truth = _env()
    ref = metrics.truth_reference(truth)
    assert metrics.compare(truth, truth, reference=ref)["dominant_light_error_deg"] == pytest.approx(0.0, abs=1e-6)
    turned = metrics.TruthReference(ref.sh9 * 1.1, -ref.light_direction, ref.bright_share / 2)
    q = metrics.compare(truth, truth, reference=turned)
    assert q["dominant_light_error_deg"] == pytest.approx(180.0, abs=1e-3)
    assert q["sh9_irradiance_relative_error"] == pytest.approx(0.1 / 1.1, rel=1e-6)
    assert q["bright_energy_share_ratio"] == pytest.approx(2.0)


def test_downsampling_keeps_a_small_suns_energy():
    sun = np.array([0.3, -0.2, 0.93])
    sun /= np.linalg.norm(sun)
    d, w = cubemap.texel_geometry(256)
    faces = (1.0 + 5e4 * (d @ sun > np.cos(np.radians(0.25))))[:, None] * np.ones(3)
    faces = faces.reshape(6, 256, 256, 3).astype(np.float32)
    full = float((faces[..., 0].reshape(-1) * w).sum())
    for size in (32, 48, 64):
        small = metrics.resample_faces(faces, size)
        kept = float((small[..., 0] * cubemap.texel_solid_angles(size)).sum())
        assert kept == pytest.approx(full, rel=2e-3 if size == 48 else 1e-6), size


def test_bad_shapes_raise():
    with pytest.raises(metrics.MetricsInputError, match="faces"):
        metrics.rmse(np.zeros((6, 4, 5, 3)), np.zeros((6, 4, 5, 3)))
