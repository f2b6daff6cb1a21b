"""Cube-map composition: numba == numpy reference, IDW/NN definitions, seams, reconstruction quality."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gleam_node
from gleam_node.mapping import compose, cubemap, envmaps
from gleam_node.outputs import metrics
from gleam_node.mapping.compose import ComposeInputError, compose_cubemap, compose_cubemap_reference


def _random_dirs(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _corner_heavy_dirs(rng, n):
    """Directions bunched near cube edges and corners, where projection and dedup matter."""
    base = rng.choice([-1.0, 1.0], size=(n, 3))
    base[rng.random(n) < 0.5, rng.integers(0, 3)] *= rng.random() * 0.9
    return base + rng.normal(scale=0.05, size=(n, 3))


def _assert_same(a, b):
    assert a.sample_count == b.sample_count
    assert a.faces.shape == b.faces.shape and a.faces.dtype == np.float32
    assert np.array_equal(a.idw_mask, b.idw_mask)
    np.testing.assert_allclose(a.faces, b.faces, rtol=1e-6, atol=0)


@pytest.mark.parametrize("mode", compose.MODES)
@pytest.mark.parametrize("radius", [0, 1, 3, 16])
@pytest.mark.parametrize("face_size", [16, 32])
@pytest.mark.parametrize("n", [1, 7, 600])
def test_numba_matches_numpy_reference(radius, face_size, n, mode):
    rng = np.random.default_rng(1000 * radius + 10 * face_size + n)
    for dirs in (_random_dirs(rng, n), _corner_heavy_dirs(rng, n)):
        rad = rng.random((n, 3)).astype(np.float32) * 10
        # Mean mode: some samples with a known solid angle, some without (point samples).
        solid = np.where(rng.random(n) < 0.5, rng.random(n) * 1e-3, np.nan).astype(np.float32)
        kw = dict(face_size=face_size, radius_texels=radius, mode=mode, solid_angle_sr=solid)
        a = compose_cubemap(dirs, rad, **kw)
        b = compose_cubemap_reference(dirs, rad, **kw)
        _assert_same(a, b)
        assert a.idw_mask.any()
        assert np.all(np.isfinite(a.faces))


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(0, 60),
    radius=st.integers(0, 5),
    seed=st.integers(0, 2**31 - 1),
    at_centres=st.booleans(),
)
def test_numba_matches_numpy_property(n, radius, seed, at_centres):
    rng = np.random.default_rng(seed)
    dirs = _corner_heavy_dirs(rng, n) if seed % 2 else _random_dirs(rng, n)
    if at_centres and n:
        # Exact texel centres exercise the d = 0 rule.
        texels = cubemap.face_texel_directions(16).reshape(-1, 3)
        dirs[: n // 2] = texels[rng.integers(0, len(texels), n // 2)]
    rad = rng.random((n, 3)).astype(np.float32)
    for mode in compose.MODES:
        _assert_same(
            compose_cubemap(dirs, rad, face_size=16, radius_texels=radius, mode=mode),
            compose_cubemap_reference(dirs, rad, face_size=16, radius_texels=radius, mode=mode),
        )


@pytest.mark.parametrize("backend", compose.BACKENDS)
def test_empty_input_gives_zero_faces_and_empty_mask(backend):
    res = compose_cubemap(np.zeros((0, 3)), np.zeros((0, 3)), face_size=16, backend=backend)
    assert res.faces.shape == (6, 16, 16, 3) and res.faces.dtype == np.float32
    assert not res.faces.any() and not res.idw_mask.any() and res.sample_count == 0


@pytest.mark.parametrize("backend", compose.BACKENDS)
@pytest.mark.parametrize("radius", [0, 2])
def test_texel_sums_with_no_weight_anywhere_finish_as_a_zero_map(backend, radius):
    # A fused kernel may hand over all-zero sums; the push-pull fill has nothing to start from.
    n = 6 * 16 * 16
    res = compose.finish_texel_sums(np.zeros((2, n)), np.zeros((2, n, 5)), 16, radius, backend, 0)
    assert res.faces.shape == (6, 16, 16, 3) and not res.faces.any() and not res.idw_mask.any()


@pytest.mark.parametrize("backend", compose.BACKENDS)
@pytest.mark.parametrize("radius", [0, 2])
def test_single_sample_fills_everything(backend, radius):
    colour = np.array([[0.25, 2.0, 7.5]], np.float32)
    res = compose_cubemap(np.array([[0.3, -0.2, 0.9]]), colour, face_size=32, radius_texels=radius, backend=backend)
    assert np.all(res.faces == colour[0])
    # Interior sample: its own texel, or the 13 texels of a radius-2 Manhattan diamond.
    assert res.idw_mask.sum() == (1 if radius == 0 else 13)


def test_radius_zero_weights_by_inverse_manhattan_distance():
    r = 16
    face, i, j = 4, 5, 9  # +Z face
    step = 2.0 / r
    s0, t0 = cubemap.texel_centres_st(r)[j], cubemap.texel_centres_st(r)[i]
    # Two samples inside one texel, offset (in texels) by (0.2, 0.1) and (-0.3, 0.3).
    offsets = np.array([[0.2, 0.1], [-0.3, 0.3]])  # (d_col, d_row)
    s = s0 + offsets[:, 0] * step
    t = t0 + offsets[:, 1] * step
    dirs = cubemap.face_st_to_directions(np.full(2, face), s, t)
    rad = np.array([[1.0, 0, 0], [0, 1.0, 0]], np.float32)
    res = compose_cubemap(dirs, rad, face_size=r, mode="thesis")
    d = np.abs(offsets).sum(axis=1)
    w = 1.0 / d
    np.testing.assert_allclose(res.faces[face, i, j], (w[:, None] * rad).sum(0) / w.sum(), rtol=1e-5)
    assert res.idw_mask.sum() == 1


def test_exact_hit_takes_the_sample_value():
    r = 16
    centre = cubemap.face_texel_directions(r)[2, 3, 4]  # +Y face texel centre
    near = cubemap.face_st_to_directions(
        np.array([2]), np.array([cubemap.texel_centres_st(r)[4] + 0.02]), np.array([cubemap.texel_centres_st(r)[3]])
    )[0]
    dirs = np.stack([near, centre])
    rad = np.array([[5.0, 5.0, 5.0], [1.0, 2.0, 3.0]], np.float32)
    for backend in compose.BACKENDS:
        res = compose_cubemap(dirs, rad, face_size=r, radius_texels=1, backend=backend, mode="thesis")
        np.testing.assert_array_equal(res.faces[2, 3, 4], rad[1])


def test_nearest_neighbour_fill_uses_grid_steps_and_lowest_index_ties():
    r = 16
    tex = cubemap.face_texel_directions(r)
    # Two samples on +Z at columns 2 and 12 of row 8: columns < 7 are nearer to the first.
    dirs = np.stack([tex[4, 8, 2], tex[4, 8, 12]])
    rad = np.array([[1.0, 0, 0], [0, 1.0, 0]], np.float32)
    res = compose_cubemap(dirs, rad, face_size=r, mode="thesis")
    assert np.all(res.faces[4, 8, :7] == rad[0]) and np.all(res.faces[4, 8, 8:] == rad[1])
    # Column 7 is 5 steps from both: the tie goes to the lower flat index (the first sample's texel).
    assert np.all(res.faces[4, 8, 7] == rad[0])


def _edge_texels(face_size):
    """For each of the 24 face sides: (face, rows, cols) of its texels and their neighbours across."""
    r = face_size
    c = cubemap.texel_centres_st(r)
    k = np.arange(r)
    out = []
    for f in range(6):
        for rows, cols, s, t in (
            (np.zeros(r, int), k, c, np.full(r, -1 - 1 / r)),
            (np.full(r, r - 1), k, c, np.full(r, 1 + 1 / r)),
            (k, np.zeros(r, int), np.full(r, -1 - 1 / r), c[k]),
            (k, np.full(r, r - 1), np.full(r, 1 + 1 / r), c[k]),
        ):
            s_ = c[cols] if s is c else s
            other = cubemap.directions_to_texels(cubemap.face_st_to_directions(np.full(r, f), s_, t), r)
            out.append(((f, rows, cols), other))
    return out


def test_twelve_edges_each_appear_twice_and_are_symmetric():
    sides = _edge_texels(16)
    pairs = {tuple(sorted((a[0], int(b[0][0])))) for a, b in sides}
    assert len(pairs) == 12
    adjacency = compose._adjacency(16)
    # Every neighbour relation across a seam is mutual.
    for texel in range(adjacency.shape[0]):
        for nbr in adjacency[texel]:
            assert texel in adjacency[nbr]


@pytest.mark.parametrize("backend", compose.BACKENDS)
def test_idw_neighbourhood_crosses_every_edge(backend):
    r = 16
    tex = cubemap.face_texel_directions(r)
    for (f, rows, cols), (of, orow, ocol) in _edge_texels(r):
        mid = r // 2
        d = tex[f, rows[mid], cols[mid]][None]
        res = compose_cubemap(d, np.ones((1, 3), np.float32), face_size=r, radius_texels=2, backend=backend)
        assert res.idw_mask[f, rows[mid], cols[mid]]
        assert res.idw_mask[of[mid], orow[mid], ocol[mid]], f"radius-2 IDW did not cross face {f}'s edge"
        assert res.idw_mask.sum() == 13  # the diamond, projected without loss or double counting


@pytest.mark.parametrize("backend", compose.BACKENDS)
def test_idw_neighbourhood_reaches_all_three_faces_at_every_corner(backend):
    for corner in itertools.product((-1.0, 1.0), repeat=3):
        d = np.array([corner]) * (1 + np.array([[1e-3, 2e-3, 0.0]]))
        res = compose_cubemap(d, np.ones((1, 3), np.float32), face_size=16, radius_texels=2, backend=backend)
        faces_reached = set(np.flatnonzero(res.idw_mask.any(axis=(1, 2))))
        expected = {0 if corner[0] > 0 else 1, 2 if corner[1] > 0 else 3, 4 if corner[2] > 0 else 5}
        assert faces_reached == expected, corner


def _smooth_env(d):
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([1.5 + 0.8 * x + 0.3 * y * z, 1.0 + 0.5 * y * y - 0.4 * z, 0.8 + 0.6 * z + 0.2 * x * y], -1)


def test_dense_samples_of_a_smooth_environment_reconstruct_it_without_seams():
    """60k samples, 6x32^2, radius 1: PSNR 61.2 dB measured (asserted > 55), no seam step at any edge."""
    r = 32
    rng = np.random.default_rng(7)
    dirs = _random_dirs(rng, 60_000)
    res = compose_cubemap(dirs, _smooth_env(dirs).astype(np.float32), face_size=r, radius_texels=1)
    truth = _smooth_env(cubemap.face_texel_directions(r).astype(np.float64)).astype(np.float32)
    assert res.idw_mask.all()
    assert metrics.psnr(res.faces, truth) > 55.0
    # Seams: the step across each of the 24 face sides is like the step between interior neighbours.
    interior = np.abs(np.diff(res.faces, axis=2)).mean()
    for (f, rows, cols), (of, orow, ocol) in _edge_texels(r):
        across = np.abs(res.faces[f, rows, cols] - res.faces[of, orow, ocol]).mean()
        assert across < 2.5 * interior, (f, across, interior)


@pytest.mark.realdata
def test_samples_drawn_from_pisa_recompose_it(shared_data):
    truth = envmaps.load_environment(shared_data / "cubes" / "pisaHDR", face_size=64)
    rng = np.random.default_rng(3)
    dirs = _random_dirs(rng, 150_000)
    rad = cubemap.sample_cubemap(truth, dirs)
    res = compose_cubemap(dirs, rad, face_size=64, radius_texels=0)
    q = metrics.compare(res.faces, truth, dirs)
    # Measured: PSNR 36.9 dB (linear), 35.3 dB (log), SH9 irradiance error 0.04 %, light 1.6 deg.
    assert q["psnr_linear_db"] > 34.0
    assert q["psnr_log_db"] > 33.0
    assert q["sh9_irradiance_relative_error"] < 0.003
    assert q["dominant_light_error_deg"] < 5.0
    assert q["coverage"] > 0.999


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(face_size=8), "face_size"),
        (dict(face_size=1024), "face_size"),
        (dict(face_size=16.0), "face_size"),
        (dict(radius_texels=-1), "radius_texels"),
        (dict(radius_texels=17, face_size=16), "radius_texels"),
        (dict(backend="cuda"), "backend"),
    ],
)
def test_bad_arguments_raise_one_line_errors(kwargs, match):
    with pytest.raises(ComposeInputError, match=match) as info:
        compose_cubemap(np.ones((2, 3)), np.ones((2, 3)), **kwargs)
    assert "\n" not in str(info.value)


def test_bad_arrays_raise():
    with pytest.raises(ComposeInputError, match="does not match"):
        compose_cubemap(np.ones((2, 3)), np.ones((3, 3)))
    with pytest.raises(ComposeInputError, match="finite"):
        compose_cubemap(np.array([[np.nan, 0, 1]]), np.ones((1, 3)))
    with pytest.raises(ComposeInputError, match="zero vector"):
        compose_cubemap(np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(ComposeInputError, match=r"\(N, 3\)"):
        compose_cubemap(np.ones((2, 2)), np.ones((2, 2)))


def test_package_exports_and_warm_up():
    compose.warm_up()
    assert gleam_node.compose_cubemap is compose_cubemap
    assert gleam_node.ComposeResult is compose.ComposeResult


@pytest.mark.parametrize("face_size", [16, 64])
def test_numba_matches_numpy_for_footprints_of_every_width(face_size):
    # Footprint sides from far below a texel to the cap: the inline split (side <= 1 texel, one
    # neighbour row and column at most), the general splat (wider) and points of unknown solid
    # angle, in dense runs (samples in image order share texels) and scattered.
    rng = np.random.default_rng(face_size)
    n = 3000
    dirs = np.concatenate(
        [
            _corner_heavy_dirs(rng, n // 2),
            np.cumsum(rng.normal(scale=0.01, size=(n // 2, 3)), 0) + np.array([0.3, 0.2, 1.0]),
        ]
    )
    texel_sr = (2.0 / face_size) ** 2
    side = np.exp(rng.uniform(np.log(1e-3), np.log(6.0), n))
    solid = (side * side * texel_sr).astype(np.float32)
    solid[rng.random(n) < 0.1] = np.nan
    rad = rng.random((n, 3)).astype(np.float32) * 10
    kw = dict(face_size=face_size, radius_texels=0, solid_angle_sr=solid)
    _assert_same(compose_cubemap(dirs, rad, **kw), compose_cubemap_reference(dirs, rad, **kw))


@pytest.mark.parametrize("radius", [0, 1])
def test_bad_sample_is_named_and_huge_finite_values_are_kept(radius):
    rng = np.random.default_rng(radius)
    dirs = _random_dirs(rng, 700).astype(np.float32)
    rad = rng.random((700, 3)).astype(np.float32)
    solid = np.full(700, 1e-4, np.float32)
    bad = dirs.copy()
    bad[613, 1] = np.inf  # far from the start: the reported index is the sample's own
    with pytest.raises(ComposeInputError, match="sample 613 "):
        compose_cubemap(bad, rad, face_size=16, radius_texels=radius, solid_angle_sr=solid)
    # Finite values whose sum overflows float64 are valid samples.
    huge = rad.copy()
    huge[5] = np.float32(3e38)
    big_dirs = dirs.astype(np.float64)
    big_dirs[5] *= 1e308 / np.abs(big_dirs[5]).max()
    kw = dict(face_size=16, radius_texels=radius, solid_angle_sr=solid)
    a = compose_cubemap(big_dirs, huge, **kw)
    assert np.isinf(a.faces).any() or np.nanmax(a.faces) > 1e30


@pytest.mark.parametrize("side_texels", [0.2, 0.9])
def test_numpy_texel_sums_equal_the_kernels_in_blocks(monkeypatch, side_texels):
    # Footprints mostly inside their texel (the split computed on the split samples only) or mostly
    # split (computed on every sample), a few wider than a texel, and blocks of 700 samples: the raw
    # texel sums are the kernel's (up to summation order); without centroids only those stay zero.
    rng = np.random.default_rng(int(side_texels * 10))
    n, face_size = 5000, 32
    dirs = np.cumsum(rng.normal(scale=0.004, size=(n, 3)), 0) + np.array([0.3, 0.2, 1.0])
    dirs[: n // 5] = _corner_heavy_dirs(rng, n // 5)
    texel_sr = (2.0 / face_size) ** 2
    side = np.full(n, side_texels)
    side[rng.random(n) < 0.05] = 2.5
    solid = (side * side * texel_sr).astype(np.float32)
    solid[rng.random(n) < 0.1] = np.nan
    rad = (rng.random((n, 3)) * 10).astype(np.float32)
    wsum = np.zeros((2, 6 * face_size * face_size))
    acc = np.zeros((2, 6 * face_size * face_size, 5))
    kernel = compose._kernels()._texel_mean_kernel
    none = np.zeros(0, np.float32)
    assert (
        kernel(dirs, rad, solid, True, face_size, compose._texel_sr_flat(face_size), wsum, acc, True, none, False) == -1
    )
    w2 = np.zeros_like(wsum)
    acc2 = np.zeros_like(acc)
    assert (
        kernel(dirs, rad, solid, True, face_size, compose._texel_sr_flat(face_size), w2, acc2, False, none, False) == -1
    )
    # Per-sample weights (compose_views): every share times its sample's, in both.
    weight = rng.choice(np.float32([0.125, 1.0, 6.5]), n)
    w4, acc4 = np.zeros_like(wsum), np.zeros_like(acc)
    assert (
        kernel(dirs, rad, solid, True, face_size, compose._texel_sr_flat(face_size), w4, acc4, True, weight, True) == -1
    )
    w4_np, acc4_np = compose._texel_means_numpy(dirs, rad, solid, face_size, weight=weight)
    np.testing.assert_allclose(w4_np, w4, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(acc4_np, acc4, rtol=1e-12, atol=1e-15)
    monkeypatch.setattr(compose, "_BLOCK_SAMPLES", 700)
    w_np, acc_np = compose._texel_means_numpy(dirs, rad, solid, face_size)
    np.testing.assert_allclose(w_np, wsum, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(acc_np, acc, rtol=1e-12, atol=1e-15)
    w3, acc3 = compose._texel_means_numpy(dirs, rad, solid, face_size, centroids=False)
    np.testing.assert_array_equal(w3, w_np)
    np.testing.assert_array_equal(acc3[..., :3], acc_np[..., :3])
    assert not acc3[..., 3:].any()
    # the kernel without centroids: the same sums, bit for bit, and its centroid sums left at zero
    np.testing.assert_array_equal(w2, wsum)
    np.testing.assert_array_equal(acc2[..., :3], acc[..., :3])
    assert not acc2[..., 3:].any()


def _push_pull_kernel(values, known, r):
    out = np.empty((6 * r * r, 3), np.float32)
    compose._kernels()._push_pull_sparse_kernel(
        values, known, r, *compose._fine_level_1d(r), *compose._pyramid_flat(r), compose._adjacency(1), out
    )
    return out


def test_push_pull_keeps_known_texels_so_a_full_map_skips_it():
    # finish_texel_sums returns a map every texel of which was reached as it is, without the
    # push-pull: both push-pulls keep known texels, bit for bit.
    r = 16
    rng = np.random.default_rng(3)
    values = rng.random((6 * r * r, 3)) * 100.0
    known = rng.random(6 * r * r) < 0.7
    out = _push_pull_kernel(values, known, r)
    np.testing.assert_array_equal(out[known], values[known].astype(np.float32))
    filled = compose._push_pull(values, known, r)
    np.testing.assert_array_equal(filled[known], values[known])
    full = np.ones(6 * r * r, bool)
    np.testing.assert_array_equal(_push_pull_kernel(values, full, r), values.astype(np.float32))


@pytest.mark.parametrize("r", [16, 17, 31])
@pytest.mark.parametrize("share", [0.002, 0.3, 0.97])
def test_push_pull_kernel_equals_the_numpy_push_pull(r, share):
    # Even and odd face sizes (the finest level's 2 x 2 sums and its general scatter), a few known
    # texels (every level pulled) and nearly all (the push stops at the first full level); the
    # kernel reads the values of known texels only.
    rng = np.random.default_rng(int(share * 1000) + r)
    values = rng.random((6 * r * r, 3)) * 100.0
    known = rng.random(6 * r * r) < share
    known[0] = True
    stale = values.copy()
    stale[~known] = np.nan
    np.testing.assert_allclose(
        _push_pull_kernel(stale, known, r), compose._push_pull(values, known, r).astype(np.float32), rtol=1e-6, atol=0
    )


def test_the_reused_workspace_leaves_no_trace_between_maps():
    # The per-thread workspace is zero between calls (each kernel resets what it wrote): a map is
    # the same before and after other maps (other radii, sizes, an error mid-way), bit for bit,
    # and as a fresh process would compose it (the numpy reference, within its tolerance).
    rng = np.random.default_rng(8)
    dirs, rad = _random_dirs(rng, 3000), (rng.random((3000, 3)) * 5).astype(np.float32)
    kw = dict(face_size=32, radius_texels=3)
    first = compose_cubemap(dirs, rad, **kw)
    compose_cubemap(_corner_heavy_dirs(rng, 500), rad[:500], face_size=32, radius_texels=1)
    compose_cubemap(dirs[:100], rad[:100], face_size=16, radius_texels=5)
    bad = rad.copy()
    bad[2000] = np.nan
    with pytest.raises(ComposeInputError, match="sample 2000 "):
        compose_cubemap(dirs, bad, **kw)
    again = compose_cubemap(dirs, rad, **kw)
    np.testing.assert_array_equal(again.faces, first.faces)
    np.testing.assert_array_equal(again.idw_mask, first.idw_mask)
    _assert_same(again, compose_cubemap_reference(dirs, rad, **kw))
    ws = compose._workspace(32)
    assert not ws.wsum2.any() and not ws.acc2.any() and not ws.idw_sums.any()


@pytest.mark.parametrize("face_size", [31, 64])
def test_point_samples_after_footprints_leave_the_workspace_zero(face_size):
    # Without solid angles the blend skips set 0 (it holds nothing); a map of footprints before
    # must have left it zero. A hemisphere (one ball's view) at radius 4: most diamonds lie wholly
    # on their face (the one-loop path), the far hemisphere comes from the push-pull; an odd face
    # size takes the push's general path.
    rng = np.random.default_rng(face_size)
    dirs = _random_dirs(rng, 4000)
    dirs[:, 2] = np.abs(dirs[:, 2])
    rad = (rng.random((4000, 3)) * 5).astype(np.float32)
    solid = np.full(4000, 2 * np.pi / 4000, np.float32)
    kw = dict(face_size=face_size, radius_texels=4)
    with_solid = compose_cubemap(dirs, rad, solid_angle_sr=solid, **kw)
    points = compose_cubemap(dirs, rad, **kw)
    ws = compose._workspace(face_size)
    assert not ws.wsum2.any() and not ws.acc2.any() and not ws.idw_sums.any()
    _assert_same(points, compose_cubemap_reference(dirs, rad, **kw))
    _assert_same(with_solid, compose_cubemap_reference(dirs, rad, solid_angle_sr=solid, **kw))
    assert not points.idw_mask[5].all()  # (the push-pull filled texels the IDW did not reach)


def test_threads_compose_with_their_own_workspaces():
    import concurrent.futures

    rng = np.random.default_rng(9)
    jobs = [(_random_dirs(rng, 2000), (rng.random((2000, 3)) * 5).astype(np.float32)) for _ in range(4)]
    serial = [compose_cubemap(d, v, face_size=32, radius_texels=2).faces for d, v in jobs]
    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        for _ in range(3):
            threaded = list(pool.map(lambda job: compose_cubemap(*job, face_size=32, radius_texels=2).faces, jobs))
            for a, b in zip(serial, threaded):
                np.testing.assert_array_equal(a, b)


def _fibonacci(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@pytest.mark.parametrize("mode", compose.MODES)
def test_clipped_samples_are_a_floor_and_are_marked(mode):
    """A lower bound is never pulled down by a darker unclipped sample, and texels whose value is a
    lower bound are marked (both backends alike)."""
    r = 16
    centre = cubemap.face_texel_directions(r)
    a, b, c = centre[4, 8, 8], centre[4, 8, 2], centre[0, 3, 3]  # three texels, apart
    d = np.array([a, a * 1.0001 + 1e-4, b, c], np.float64)
    rad = np.array([[1.0] * 3, [50.0] * 3, [60.0] * 3, [2.0] * 3], np.float32)
    clipped = np.array([False, True, True, False])
    kw = dict(face_size=r, radius_texels=0, mode=mode, clipped=clipped)
    for res in (compose_cubemap(d, rad, **kw), compose_cubemap_reference(d, rad, **kw)):
        assert res.faces[4, 8, 8, 0] >= 50.0  # a's clipped 50 is not averaged down with its 1
        # Marked: b (only clipped) and a (its value is the clipped one's); not c (unclipped only).
        assert res.clipped_mask[4, 8, 2] and res.clipped_mask[4, 8, 8] and not res.clipped_mask[0, 3, 3]
        assert res.clipped_texels == 2
    plain = compose_cubemap(d, rad, face_size=r, radius_texels=0, mode=mode)
    assert plain.clipped_mask is None and plain.faces[4, 8, 8, 0] < 50.0


@pytest.mark.parametrize("radius", [0, 2])
def test_keep_bright_energy_keeps_a_sun_in_one_sample(radius):
    """A sun in one pixel's sample keeps its energy exactly whatever its share of a texel's weight
    (a plain texel mean keeps its share of the weight instead), and both backends agree."""
    n, r = 6000, 32
    d = _fibonacci(n)
    solid = np.full(n, 4.0 * np.pi / n, np.float32)  # each sample a bit under half a texel
    rad = np.ones((n, 3), np.float32)
    sun = 1234
    rad[sun] = 1e5
    energy = float((rad[:, 0] * solid).sum())
    w = cubemap.texel_solid_angles(r)[..., None]
    kw = dict(face_size=r, radius_texels=radius, solid_angle_sr=solid, keep_bright_energy=True)
    kept = compose_cubemap(d, rad, **kw)
    ref = compose_cubemap_reference(d, rad, **kw)
    np.testing.assert_allclose(kept.faces, ref.faces, rtol=1e-5)
    assert float((kept.faces[..., :1] * w).sum()) == pytest.approx(energy, rel=2e-3)
    mean = compose_cubemap(d, rad, face_size=r, radius_texels=radius, solid_angle_sr=solid)
    assert abs(float((mean.faces[..., :1] * w).sum()) / energy - 1.0) > 0.02
    # Smooth light is the same either way.
    flat = compose_cubemap(d, np.ones((n, 3), np.float32), **kw)
    np.testing.assert_allclose(flat.faces, 1.0, rtol=1e-5)


def test_a_peers_bright_point_does_not_add_to_a_sun_the_node_measured():
    """Points (no solid angle) keep the plain blend, except where samples of known solid angle
    measured the bright light: there a peer's one-pixel sun would stand for the rest of a texel."""
    n, r = 6000, 32
    d = _fibonacci(n)
    solid = np.full(n, 4.0 * np.pi / n, np.float32)
    rad = np.ones((n, 3), np.float32)
    sun = 1234
    rad[sun] = 1e5
    peers = _fibonacci(700)  # a peer's list: points, its own sun sample beside ours
    peer_rad = np.ones((700, 3), np.float32)
    near = int(np.argmax(peers @ d[sun]))
    peers[near] = d[sun] * 0.999 + 0.001 * peers[near]
    peer_rad[near] = 1e5
    dd = np.concatenate([d, peers])
    rr = np.concatenate([rad, peer_rad])
    ss = np.concatenate([solid, np.full(700, np.nan, np.float32)])
    w = cubemap.texel_solid_angles(r)[..., None]
    kept = compose_cubemap(dd, rr, face_size=r, radius_texels=2, solid_angle_sr=ss, keep_bright_energy=True)
    np.testing.assert_allclose(
        kept.faces,
        compose_cubemap_reference(
            dd, rr, face_size=r, radius_texels=2, solid_angle_sr=ss, keep_bright_energy=True
        ).faces,
        rtol=1e-5,
    )
    energy = float((rad[:, 0] * solid).sum())
    assert float((kept.faces[..., :1] * w).sum()) == pytest.approx(energy, rel=0.01)
    # Only points: keep_bright_energy changes nothing (the blend is linear in the radiance).
    only = dict(face_size=r, radius_texels=2, solid_angle_sr=np.full(700, np.nan, np.float32))
    np.testing.assert_allclose(
        compose_cubemap(peers, peer_rad, keep_bright_energy=True, **only).faces,
        compose_cubemap(peers, peer_rad, **only).faces,
        rtol=1e-5,
    )


def test_idw_numpy_in_blocks_of_samples_gives_the_same_sums_bit_for_bit(monkeypatch):
    rng = np.random.default_rng(11)
    r, radius, n = 12, 3, 700
    face = rng.integers(0, 6, n).astype(np.int64)
    row, col = rng.uniform(-0.5, r - 0.5, n), rng.uniform(-0.5, r - 0.5, n)
    col[:50] = np.round(col[:50])  # exact hits (d below EXACT_HIT_TEXELS) among them
    row[:50] = np.round(row[:50])
    rad = rng.random((n, 3)).astype(np.float32)
    args = (face, row, col, rad, compose._diamond_offsets(radius), compose._extended_grid(r, radius))
    whole = compose._idw_numpy(*args, r, radius, 6 * r * r)
    monkeypatch.setattr(compose, "_IDW_BLOCK_SAMPLES", 64)  # 11 blocks, the last short
    blocked = compose._idw_numpy(*args, r, radius, 6 * r * r)
    for a, b in zip(whole, blocked, strict=True):
        np.testing.assert_array_equal(a, b)


def test_wide_footprints_in_blocks_are_the_whole_arrays_pairs_bit_for_bit(monkeypatch):
    rng = np.random.default_rng(12)
    r, n = 16, 900
    w = np.full(n, 4 * np.pi / (6 * r * r))
    sp = w * rng.uniform(1.5, 9.0, n)  # footprints 1.2-3 texels wide
    row, col = rng.uniform(-0.5, r - 0.5, n), rng.uniform(-0.5, r - 0.5, n)
    face = rng.integers(0, 6, n).astype(np.int64)
    whole = compose._wide_footprints(row, col, sp, w, face, r)
    assert whole[0].size > 4 * n  # several texels a footprint
    monkeypatch.setattr(compose, "_FOOTPRINT_BLOCK", 128)  # 8 blocks, the last short
    blocked = compose._wide_footprints(row, col, sp, w, face, r)
    for a, b in zip(whole, blocked, strict=True):
        np.testing.assert_array_equal(a, b)
