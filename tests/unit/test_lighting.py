"""SH9 (against Ramamoorthi & Hanrahan's published tables), SH irradiance and the dominant light."""

from __future__ import annotations

import numpy as np
import pytest

from gleam_node.mapping import cubemap, envmaps, lighting
from gleam_node.mapping.lighting import LightingInputError, dominant_light, sh9_coefficients, sh9_irradiance

# Ramamoorthi & Hanrahan, "An efficient representation for irradiance environment maps", SIGGRAPH
# 2001, Figure 2: lighting coefficients L_lm (RGB) in the order L00, L1-1, L10, L11, L2-2, L2-1,
# L20, L21, L22. (Copies elsewhere often swap L2-2 and L2-1; the test below shows the swap fails.)
# Ramamoorthi & Hanrahan 2001, as tabulated to seven digits in the OpenGL Shading Language book
# (order L00, L1-1, L10, L11, L2-2, L2-1, L20, L21, L22).
GRACE_CATHEDRAL = np.array(
    [
        [0.78908, 0.43710, 0.54161],
        [0.39499, 0.34989, 0.60488],
        [-0.33974, -0.18236, -0.26940],
        [-0.29213, -0.05562, 0.00944],
        [-0.11141, -0.05090, -0.12231],
        [-0.26240, -0.22401, -0.47479],
        [-0.15570, -0.09471, -0.14733],
        [0.56014, 0.21444, 0.13915],
        [0.21205, -0.05432, -0.30374],
    ]
)
ST_PETERS = np.array(
    [
        [0.3623915, 0.2624130, 0.2326261],
        [0.1759130, 0.1436267, 0.1260569],
        [-0.0247311, -0.0101253, -0.0010745],
        [0.0346500, 0.0223184, 0.0101350],
        [0.0198140, 0.0144073, 0.0043987],
        [-0.0469596, -0.0254485, -0.0117786],
        [-0.0898667, -0.0760911, -0.0740964],
        [0.0050194, 0.0038841, 0.0001374],
        [-0.0818750, -0.0321501, 0.0033399],
    ]
)


def _fit(coeffs, published):
    """Residual after one global scale (fitted on L00, the data's exposure differs from the paper's)."""
    scale = published[0].sum() / coeffs[0].sum()
    return scale, np.abs(coeffs * scale - published).max()


@pytest.mark.realdata
@pytest.mark.parametrize(
    "name, published, expected_scale, max_residual",
    [("grace_cross.hdr", GRACE_CATHEDRAL, 0.078, 0.0045), ("stpeters_cross.hdr", ST_PETERS, 0.100, 0.0007)],
)
def test_sh9_of_real_probes_matches_the_published_coefficients(
    shared_data, name, published, expected_scale, max_residual
):
    coeffs = sh9_coefficients(envmaps.load_environment(shared_data / "probes" / name, frame="file"))
    scale, residual = _fit(coeffs, published)
    assert scale == pytest.approx(expected_scale, rel=0.02)
    # Measured 0.0039 (Grace) and 0.00055 (St. Peter's), as shared/data/README.md reports.
    assert residual < max_residual, residual
    swapped = coeffs[[0, 1, 2, 3, 5, 4, 6, 7, 8]]
    assert _fit(swapped, published)[1] > 0.05
    flipped_y = coeffs * np.array([1, -1, 1, 1, -1, -1, 1, 1, 1])[:, None]
    assert _fit(flipped_y, published)[1] > 0.05


def _fn_faces(fn, face_size=32):
    d = cubemap.face_texel_directions(face_size).astype(np.float64)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return fn(d).astype(np.float32), d


def test_constant_environment():
    faces, _ = _fn_faces(lambda d: np.ones(d.shape))
    c = sh9_coefficients(faces)
    np.testing.assert_allclose(c[0], 4 * np.pi * 0.282095, rtol=1e-5)  # = sqrt(4 pi)
    np.testing.assert_allclose(c[1:], 0.0, atol=1e-6)
    # Uniform unit radiance gives irradiance pi on every normal.
    np.testing.assert_allclose(sh9_irradiance(c, np.array([[0, 0, 1.0], [0.6, 0.8, 0]])), np.pi, rtol=1e-4)


def test_irradiance_of_a_band_limited_environment_equals_brute_force():
    # Radiance of SH order <= 2 is reproduced exactly by SH9, so eq. 13 must match direct integration.
    def env(d):
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        return np.stack([2 + x + 0.5 * y * z, 1.5 + 0.7 * z * z - 0.3 * y, 1 + 0.4 * x * y + 0.2 * (x * x - y * y)], -1)

    faces, d = _fn_faces(env, 48)
    coeffs = sh9_coefficients(faces)
    w = cubemap.texel_solid_angles(48).reshape(-1)
    normals = np.array([[0, 0, 1.0], [1, 0, 0], [0, -1, 0], [0.48, 0.6, -0.64]])
    cos = np.maximum(normals @ d.reshape(-1, 3).T, 0.0)
    brute = (cos * w) @ faces.reshape(-1, 3)
    np.testing.assert_allclose(sh9_irradiance(coeffs, normals), brute, rtol=2e-3)


def test_sh9_basis_axes():
    # L1-1 goes with y, L10 with z, L11 with x.
    c = sh9_coefficients(_fn_faces(lambda d: np.repeat(1 + d[..., 1:2], 3, -1))[0])
    assert c[1, 0] > 1.0 and abs(c[2, 0]) < 1e-4 and abs(c[3, 0]) < 1e-4


def _disc_light_env(direction, half_angle_deg, radiance, ambient, face_size=64):
    def env(d):
        inside = d @ direction >= np.cos(np.radians(half_angle_deg))
        return np.where(inside[..., None], radiance, ambient)

    return _fn_faces(env, face_size)[0]


def test_dominant_light_of_a_disc_light():
    direction = np.array([0.3, -0.5, 0.8])
    direction /= np.linalg.norm(direction)
    faces = _disc_light_env(direction, 5.0, np.array([90.0, 60.0, 30.0]), np.array([0.1, 0.2, 0.3]))
    light = dominant_light(faces)
    assert np.degrees(np.arccos(np.clip(light.direction @ direction, -1, 1))) < 0.5
    np.testing.assert_allclose(light.colour, [1.0, 2 / 3, 1 / 3], rtol=0.02)
    assert light.angular_size_deg == pytest.approx(10.0, rel=0.1)
    omega = 2 * np.pi * (1 - np.cos(np.radians(5.0)))
    assert light.intensity == pytest.approx(lighting.luminance(np.array([90.0, 60.0, 30.0])) * omega, rel=0.1)
    np.testing.assert_allclose(light.ambient, [0.1, 0.2, 0.3], rtol=0.02)


def test_dominant_light_of_a_black_environment():
    light = dominant_light(np.zeros((6, 16, 16, 3), np.float32))
    assert light.intensity == 0.0 and np.all(light.ambient == 0)


def test_bad_shapes_raise():
    with pytest.raises(LightingInputError, match="faces"):
        sh9_coefficients(np.zeros((5, 16, 16, 3)))
    with pytest.raises(LightingInputError, match="coefficients"):
        sh9_irradiance(np.zeros((4, 3)), np.zeros((1, 3)))
