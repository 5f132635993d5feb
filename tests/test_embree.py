"""Embree scenes: the ctypes backend sharing numpy arrays gives embreex's triangle for every ray."""
import os
import sys
import threading

import numpy as np
import pytest

from meshmark import _embree
from meshmark.demo import demo_mesh
from meshmark.geometry import locality_order
from meshmark.layout import surface_centroid
from meshmark.rays import Surface


@pytest.fixture(scope="module")
def blob():
    vertices, faces = demo_mesh(subdivisions=5)  # 10,242 vertices
    return vertices, faces, surface_centroid(vertices, faces)


def _rays(vertices, centre, rng):
    """Rays as rays.py casts them: from just inside and just outside each vertex (aimed exactly
    at vertices, the hardest case), from beside them, and some from far outside, some missing."""
    offset = vertices - centre
    d = offset / np.linalg.norm(offset, axis=1)[:, None]
    eps = 1e-6 * np.linalg.norm(np.ptp(vertices, axis=0))
    jitter = vertices + rng.normal(scale=1e-3, size=vertices.shape)
    far = centre + 10 * rng.normal(size=(2000, 3))
    origins = np.concatenate([vertices - eps * d, vertices + eps * d, jitter, far])
    directions = np.concatenate([d, -d, -d, rng.normal(size=(2000, 3))])
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    return origins.astype(np.float32), directions.astype(np.float32)


def _shared_scene_expected():
    """embreex wheels for Linux and macOS ship the library where library_path looks."""
    import embreex

    folder = os.path.dirname(os.path.dirname(embreex.__file__))
    return os.path.isdir(os.path.join(folder, "embreex.libs")) or os.path.isdir(
        os.path.join(os.path.dirname(embreex.__file__), ".dylibs"))


def test_the_library_embreex_ships_is_found_and_used():
    if not _shared_scene_expected():
        pytest.skip("this embreex has no bundled library")
    vertices, faces = demo_mesh(subdivisions=2)
    assert _embree.library_path() is not None
    assert isinstance(_embree.scene(vertices, faces), _embree.SharedScene)


def test_shared_scene_meets_the_same_triangle_as_embreex_for_every_ray(blob):
    vertices, faces, centre = blob
    if _embree.library_path() is None:
        pytest.skip("no Embree library to call")
    rng = np.random.default_rng(3)
    origins, directions = _rays(vertices - centre, np.zeros(3), rng)
    v32 = (vertices - centre).astype(np.float32)
    expected = _embree.EmbreexScene(v32, faces).intersect(origins, directions)
    shared = _embree.scene(v32, faces)
    assert isinstance(shared, _embree.SharedScene)
    assert (expected >= 0).sum() > len(vertices) and (expected < 0).sum() > 100  # hits and misses
    np.testing.assert_array_equal(shared.intersect(origins, directions), expected)
    # Packed in a locality order, on two threads, or a count that leaves a packet part empty.
    order = locality_order(origins)
    np.testing.assert_array_equal(shared.intersect(origins, directions, order=order), expected)
    np.testing.assert_array_equal(shared.intersect(origins, directions, order=order, threads=2), expected)
    np.testing.assert_array_equal(shared.intersect(origins[:37], directions[:37]), expected[:37])
    assert shared.intersect(origins[:0], directions[:0]).shape == (0,)


def test_shared_scene_reads_the_arrays_it_keeps_not_the_callers(blob):
    vertices, faces, centre = blob
    if _embree.library_path() is None:
        pytest.skip("no Embree library to call")
    v32 = (vertices - centre).astype(np.float32)
    given = faces.copy()
    shared = _embree.scene(v32, given)
    origins, directions = _rays(vertices - centre, np.zeros(3), np.random.default_rng(4))
    before = shared.intersect(origins, directions)
    v32[:] = 0.0  # the caller's arrays may change or go: the scene holds its own copies
    given[:] = 0
    np.testing.assert_array_equal(shared.intersect(origins, directions), before)


def test_without_the_library_scenes_are_embreex_ones(blob, monkeypatch):
    vertices, faces, centre = blob
    monkeypatch.setattr(_embree, "library_path", lambda: None)
    monkeypatch.setattr(_embree, "_LOADED", {})
    scene = _embree.scene((vertices - centre).astype(np.float32), faces)
    assert isinstance(scene, _embree.EmbreexScene)
    # And the rays still find their hits through it.
    surface = Surface(vertices, faces, origin=centre)
    rho = np.linalg.norm(vertices - centre, axis=1)
    np.testing.assert_allclose(surface.cast_through(centre, vertices, 1.0), rho, rtol=1e-12)
    assert isinstance(surface._scene, _embree.EmbreexScene)


def test_casts_on_two_threads_at_once_give_the_same_triangles(blob):
    # Each packet's call releases the GIL: two threads may cast in one scene together.
    vertices, faces, centre = blob
    if _embree.library_path() is None:
        pytest.skip("no Embree library to call")
    v32 = (vertices - centre).astype(np.float32)
    shared = _embree.scene(v32, faces)
    origins, directions = _rays(vertices - centre, np.zeros(3), np.random.default_rng(5))
    expected = shared.intersect(origins, directions)
    results = [None, None]

    def cast(i):
        results[i] = shared.intersect(origins, directions)

    workers = [threading.Thread(target=cast, args=(i,)) for i in range(2)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    for result in results:
        np.testing.assert_array_equal(result, expected)


def _cast_in_a_scene_of_its_own(rays):
    vertices, faces, origins, directions = rays
    scene = _embree.scene(vertices, faces)
    return type(scene).__name__, scene.intersect(origins, directions, threads=2), os.getpid() in _embree._LOADED


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork is a Linux start method here")
def test_a_forked_child_casts_in_a_device_of_its_own(blob):
    import multiprocessing

    vertices, faces, centre = blob
    if _embree.library_path() is None:
        pytest.skip("no Embree library to call")
    v32 = (vertices - centre).astype(np.float32)
    origins, directions = _rays(vertices - centre, np.zeros(3), np.random.default_rng(6))
    rays = (v32, faces, origins, directions)
    expected = _cast_in_a_scene_of_its_own(rays)  # the parent's device exists before the fork
    with multiprocessing.get_context("fork").Pool(1) as pool:
        name, found, own_device = pool.apply_async(_cast_in_a_scene_of_its_own, (rays,)).get(timeout=120)
    assert name == "SharedScene" == expected[0] and own_device
    np.testing.assert_array_equal(found, expected[1])
