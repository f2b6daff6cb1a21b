"""Mesh ray casting: gleam's numba BVH against a numpy brute force and Embree (when installed), and
mesh sampling with the BVH forced (the path of platforms without embreex wheels)."""

from __future__ import annotations

import logging
import math
import sys

import numpy as np
import pytest
import trimesh

from gleam_node.sampling import raycast


def _scene_mesh():
    a = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    b = trimesh.creation.box(extents=(0.05, 0.02, 0.08))
    b.apply_translation([0.07, 0.0, 0.0])
    c = trimesh.creation.annulus(r_min=0.02, r_max=0.05, height=0.03)  # concave: rays hit it twice
    c.apply_translation([-0.03, 0.06, 0.01])
    return trimesh.util.concatenate([a, b, c])


def _rays(n: int, seed: int):
    rng = np.random.default_rng(seed)
    origins = rng.uniform(-0.15, 0.15, size=(n, 3))
    targets = rng.uniform(-0.06, 0.06, size=(n, 3))  # mostly towards the geometry
    d = targets - origins
    return origins, d / np.linalg.norm(d, axis=1, keepdims=True)


def test_bvh_matches_brute_force_nearest_hits():
    mesh = _scene_mesh()
    bvh = raycast.BvhRayCaster(mesh.vertices, mesh.faces)
    origins, dirs = _rays(3000, 1)
    ref, dist = raycast.ray_triangle_reference(origins, dirs, mesh.vertices, mesh.faces)
    got = bvh.intersects_first(origins, dirs)
    assert 0.3 < np.mean(ref >= 0) < 0.95  # the test sees hits and misses
    same = got == ref
    # A ray through a shared edge may take either neighbour: those differ only by triangle, not distance.
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    for k in np.flatnonzero(~same):
        assert got[k] >= 0 and ref[k] >= 0, k
        _, t_alt = raycast.ray_triangle_reference(origins[k], dirs[k], tri[got[k]].reshape(3, 3), [[0, 1, 2]])
        assert math.isclose(t_alt[0], dist[k], rel_tol=1e-9, abs_tol=1e-12)
    assert np.mean(same) > 0.999
    np.testing.assert_array_equal(bvh.intersects_any(origins, dirs), ref >= 0)


def test_bvh_counts_hits_only_ahead_and_on_both_faces():
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    bvh = raycast.BvhRayCaster(mesh.vertices, mesh.faces)
    origins = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [3.0, 3.0, 0.0]])
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    # outside looking in, inside looking out (a back face), outside looking away, beside the box
    np.testing.assert_array_equal(bvh.intersects_any(origins, dirs), [True, True, False, False])
    first = bvh.intersects_first(origins[:2], dirs[:2])
    normals = np.asarray(mesh.face_normals)[first]
    np.testing.assert_allclose(normals, [[0, 0, -1], [0, 0, 1]], atol=1e-12)
    assert raycast.BvhRayCaster(np.zeros((0, 3)), np.zeros((0, 3), int)).intersects_any(origins, dirs).sum() == 0


@pytest.mark.skipif(not raycast.embree_available(), reason="embreex not installed")
def test_bvh_agrees_with_embree():
    mesh = _scene_mesh()
    origins, dirs = _rays(4000, 2)
    embree = raycast.ray_caster(mesh, "embree")
    bvh = raycast.ray_caster(mesh, "bvh")
    a, b = embree.intersects_any(origins, dirs), bvh.intersects_any(origins, dirs)
    assert np.mean(a == b) > 0.998  # Embree runs in float32: rays grazing an edge may differ


def test_auto_falls_back_without_embreex_and_says_so_once(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "embreex", None)  # import embreex -> ImportError
    monkeypatch.setattr(raycast, "_reported", False)
    monkeypatch.delenv(raycast.ENV_VAR, raising=False)
    mesh = trimesh.creation.icosphere(subdivisions=1)
    with caplog.at_level(logging.INFO, logger=raycast.__name__):
        assert isinstance(raycast.ray_caster(mesh), raycast.BvhRayCaster)
        assert isinstance(raycast.ray_caster(mesh), raycast.BvhRayCaster)
    said = [r.getMessage() for r in caplog.records if "embreex is not installed" in r.getMessage()]
    assert len(said) == 1
    # Issue 26: the hint named 'gleam[embree]', an unrelated PyPI project; gleam installs from a clone.
    assert '".[embree]"' in said[0] and "gleam[embree]" not in said[0], said
    with pytest.raises(RuntimeError, match="embreex is not installed") as refused:
        raycast.ray_caster(mesh, "embree")
    assert '".[embree]"' in str(refused.value)
    monkeypatch.setenv(raycast.ENV_VAR, "fast")
    with pytest.raises(ValueError, match="GLEAM_MESH_RAYS"):
        raycast.ray_caster(mesh)
