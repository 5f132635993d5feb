"""Ray casting in double precision: where the ray from a centre through each target meets a surface."""
import numpy as np
import pytest

from meshmark.demo import demo_mesh
from meshmark.errors import ParameterError
from meshmark.geometry import bbox_diagonal
from meshmark.layout import surface_centroid
from meshmark.rays import Surface


@pytest.fixture(scope="module")
def blob():
    vertices, faces = demo_mesh(subdivisions=4)  # 2562 vertices
    centre = surface_centroid(vertices, faces)
    return vertices, faces, centre, bbox_diagonal(vertices)


def _radially_moved(vertices, centre, amount):
    offsets = vertices - centre
    return vertices + amount * offsets / np.linalg.norm(offsets, axis=1)[:, None]


def test_rays_through_the_vertices_hit_at_the_vertex_distance(blob):
    vertices, faces, centre, diagonal = blob
    rho = np.linalg.norm(vertices - centre, axis=1)
    surface = Surface(vertices, faces, origin=centre)
    cast = surface.cast_through(centre, vertices, diagonal)
    fan = surface.fan_hits(centre, vertices, np.arange(len(vertices)))
    # Every ray is aimed exactly at a vertex, the case embree misses most: none may be lost.
    np.testing.assert_allclose(cast, rho, rtol=1e-12, atol=0)
    np.testing.assert_allclose(fan, rho, rtol=1e-12, atol=0)


def test_a_suspect_moved_outward_radially_is_hit_that_much_farther(blob):
    vertices, faces, centre, diagonal = blob
    rho = np.linalg.norm(vertices - centre, axis=1)
    shift = 1e-3 * diagonal
    surface = Surface(_radially_moved(vertices, centre, shift), faces, origin=centre)
    cast = surface.cast_through(centre, vertices, diagonal)
    fan = surface.fan_hits(centre, vertices, np.arange(len(vertices)))
    np.testing.assert_allclose(cast - rho, shift, rtol=0, atol=1e-12 * diagonal)
    np.testing.assert_allclose(fan - rho, shift, rtol=0, atol=1e-12 * diagonal)


def test_a_target_with_no_surface_around_its_ray_gives_nan():
    # One square at z = 1; rays from the origin.
    square = np.array([[-1.0, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]])
    surface = Surface(square, np.array([[0, 1, 2], [0, 2, 3]]))
    targets = np.array([[0.0, 0, 0.5], [0.0, 0, -1], [3, 0, 1]])  # through it, away from it, beside it
    distance = surface.cast_through(np.zeros(3), targets, diagonal=4.0)
    assert distance[0] == pytest.approx(1.0, rel=1e-15)
    assert np.isnan(distance[1]) and np.isnan(distance[2])


def test_fan_hits_is_nan_where_the_ray_misses_the_given_vertex_fan():
    square = np.array([[-1.0, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]])
    surface = Surface(square, np.array([[0, 1, 2], [0, 2, 3]]))
    # Vertex 1 is only in the triangle below the diagonal y = x; vertex 3 only in the one above.
    targets = np.array([[0.5, -0.5, 1.0], [0.5, -0.5, 1.0]])
    distance = surface.fan_hits(np.zeros(3), targets, np.array([1, 3]))
    assert distance[0] == pytest.approx(np.sqrt(1.5), rel=1e-15)
    assert np.isnan(distance[1])


def test_coordinates_far_from_the_origin_keep_double_precision_with_origin_at_the_centre(blob):
    vertices, faces, centre, diagonal = blob
    far = np.array([1e6, -2e6, 3e6])
    vertices, centre = vertices + far, centre + far
    rho = np.linalg.norm(vertices - centre, axis=1)
    cast = Surface(vertices, faces, origin=centre).cast_through(centre, vertices, diagonal)
    np.testing.assert_allclose(cast, rho, rtol=1e-12, atol=0)
    # Without the origin, embree's float32 coordinates lose the surface at this offset.
    unshifted = Surface(vertices, faces).cast_through(centre, vertices, diagonal)
    assert not np.allclose(unshifted, rho, rtol=1e-6, atol=0, equal_nan=False)


def test_a_mesh_without_triangles_is_refused():
    with pytest.raises(ParameterError, match="triangle faces"):
        Surface(np.zeros((3, 3)), np.empty((0, 3), dtype=int))


def test_fan_hits_of_vertices_on_their_rays_equal_the_intersections(blob, monkeypatch):
    """A suspect moved only along the rays (as embedding moves it): its vertex on each ray is
    taken as the hit, which agrees with intersecting the fan to rounding; off the rays the fans
    are intersected."""
    from meshmark import rays

    vertices, faces, centre, _ = blob
    rng = np.random.default_rng(1)
    moved = centre + (vertices - centre) * (1 + 1e-4 * rng.standard_normal(len(vertices)))[:, None]
    index = np.arange(len(vertices))
    shortcut = Surface(moved, faces, origin=centre).fan_hits(centre, vertices, index)
    monkeypatch.setattr(rays, "ON_RAY", -1.0)  # never on the ray: every fan intersected
    intersected = Surface(moved, faces, origin=centre).fan_hits(centre, vertices, index)
    assert np.isfinite(shortcut).all()
    np.testing.assert_allclose(shortcut, intersected, rtol=1e-13, atol=0)
    np.testing.assert_allclose(shortcut, np.linalg.norm(moved - centre, axis=1), rtol=1e-14)
    monkeypatch.setattr(rays, "ON_RAY", 1e-12)
    off = moved + 1e-3 * bbox_diagonal(vertices) * rng.standard_normal(moved.shape)
    mixed = Surface(off, faces, origin=centre).fan_hits(centre, vertices, index)
    monkeypatch.setattr(rays, "ON_RAY", -1.0)
    np.testing.assert_array_equal(mixed, Surface(off, faces, origin=centre).fan_hits(centre, vertices, index))


def test_the_retry_skips_targets_out_of_reach_and_finds_the_same_hits_within_it(blob):
    vertices, faces, centre, diagonal = blob
    kept = faces[vertices[faces].mean(axis=1)[:, 0] > centre[0]]  # half of the blob cut off
    cropped = _radially_moved(vertices, centre, 1e-4 * diagonal)
    reach = 0.01 * diagonal
    full = Surface(cropped, kept, origin=centre).cast_through(centre, vertices, diagonal, accept=1e-5 * diagonal)
    reached = Surface(cropped, kept, origin=centre).cast_through(centre, vertices, diagonal, accept=1e-5 * diagonal,
                                                                  reach=reach)
    rho = np.linalg.norm(vertices - centre, axis=1)
    within = np.abs(full - rho) <= reach
    assert within.sum() > 0.3 * len(vertices)
    assert np.array_equal(full[within], reached[within])
    assert not np.any(np.abs(reached[~within] - rho[~within]) <= reach)
