"""Shared geometry helpers: bbox diagonal, (3, k) vector arithmetic, normals, boundaries, welding."""
import numpy as np
import pytest
import trimesh

from meshmark.demo import demo_mesh
from meshmark.geometry import (
    Welded,
    bbox_diagonal,
    boundary_vertices,
    corners,
    cross,
    dot,
    unit_normals,
    vertex_normals,
)

# One unit square in the z = 0 plane, as two triangles sharing the diagonal 0-2.
SQUARE = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
SQUARE_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def _normals(vertices, faces):
    a, b, c = corners(vertices, faces)
    return vertex_normals(unit_normals(cross(b - a, c - a)), faces, len(vertices))


def test_bbox_diagonal_is_the_length_of_the_box_diagonal_and_zero_without_points():
    points = np.array([[1.0, 2, 3], [4, 6, 15], [2, 3, 4]])  # extents 3, 4, 12
    assert bbox_diagonal(points) == 13.0
    assert bbox_diagonal(np.empty((0, 3))) == 0.0
    assert bbox_diagonal([]) == 0.0


def test_cross_and_dot_match_numpy_on_random_vectors():
    rng = np.random.default_rng(1)
    u, v = rng.normal(size=(2, 3, 1000))
    np.testing.assert_allclose(cross(u, v), np.cross(u.T, v.T).T, rtol=0, atol=1e-14)
    np.testing.assert_allclose(dot(u, v), np.einsum("ij,ij->j", u, v), rtol=0, atol=1e-13)


def test_unit_normals_are_unit_length_and_zero_for_zero_vectors():
    vectors = np.array([[3.0, 0.0, 0.0, 1.0], [4.0, 0.0, 0.0, 1.0], [0.0, 0.0, 5.0, 1.0]])
    normals = unit_normals(vectors)
    assert np.all(np.isfinite(normals))
    np.testing.assert_array_equal(normals[:, 1], [0.0, 0.0, 0.0])  # a degenerate face's normal
    np.testing.assert_allclose(np.linalg.norm(normals[:, [0, 2, 3]], axis=0), 1.0, rtol=1e-15)
    np.testing.assert_allclose(normals[:, 0], [0.6, 0.8, 0.0])


@pytest.mark.parametrize("mesh", ["cube", "blob"])
def test_vertex_normals_point_outward_and_are_unit(mesh):
    if mesh == "cube":
        box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
        vertices, faces = np.asarray(box.vertices), np.asarray(box.faces)
        centre = np.zeros(3)
    else:
        vertices, faces = demo_mesh(subdivisions=3)
        centre = vertices.mean(axis=0)
    normals = _normals(vertices, faces)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=0), 1.0, rtol=1e-12)
    assert np.all(dot(normals, (vertices - centre).T) > 0)


def test_vertex_normals_are_zero_for_vertices_no_face_uses():
    vertices = np.vstack([SQUARE, [[5.0, 5, 5]]])
    normals = _normals(vertices, SQUARE_FACES)
    np.testing.assert_array_equal(normals[:, 4], 0.0)
    np.testing.assert_allclose(normals[:, :4].T, [[0, 0, 1]] * 4)


def test_boundary_vertices_of_a_square_are_all_four_and_a_closed_blob_has_none():
    assert boundary_vertices(SQUARE_FACES, 4).tolist() == [0, 1, 2, 3]
    _, faces = demo_mesh(subdivisions=2)
    assert len(boundary_vertices(faces, faces.max() + 1)) == 0


def test_boundary_vertices_leave_out_the_centre_of_a_closed_fan():
    # A hexagon fanned around its centre (vertex 0): only the rim is on the boundary.
    faces = np.array([[0, 1 + k, 1 + (k + 1) % 6] for k in range(6)])
    assert boundary_vertices(faces, 7).tolist() == [1, 2, 3, 4, 5, 6]


def test_a_triangle_soup_welds_to_shared_vertices_with_the_same_triangles():
    vertices, faces = demo_mesh(subdivisions=2)
    soup = vertices[faces].reshape(-1, 3)
    soup_faces = np.arange(len(soup)).reshape(-1, 3)
    welded = Welded.of(soup, soup_faces)
    assert len(welded.vertices) == len(vertices)
    assert len(np.unique(welded.vertices, axis=0)) == len(welded.vertices)
    # Every triangle keeps its corners, now indexed into the shared vertices.
    np.testing.assert_array_equal(welded.vertices[welded.faces], vertices[faces])
    np.testing.assert_array_equal(welded.vertices[welded.inverse], soup)


def test_welded_vertices_keep_the_file_order_of_first_appearance():
    soup = np.array([[2.0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], [2, 0, 0], [3, 0, 0]])
    welded = Welded.of(soup, np.array([[0, 1, 2], [3, 4, 5]]))
    assert welded.vertices.tolist() == [[2, 0, 0], [0, 0, 0], [1, 0, 0], [3, 0, 0]]
    assert welded.inverse.tolist() == [0, 1, 2, 1, 0, 3]
    assert welded.faces.tolist() == [[0, 1, 2], [1, 0, 3]]
    # The exact fallback (used on a hash collision) gives the same welding.
    exact = Welded._by_sorting(soup, np.array([[0, 1, 2], [3, 4, 5]]))
    assert exact.vertices.tolist() == welded.vertices.tolist()
    assert exact.inverse.tolist() == welded.inverse.tolist()


def test_a_mesh_without_duplicates_is_kept_with_the_identity_inverse():
    vertices, faces = demo_mesh(subdivisions=2)
    welded = Welded.of(vertices, faces)
    np.testing.assert_array_equal(welded.vertices, vertices)
    np.testing.assert_array_equal(welded.faces, faces)
    np.testing.assert_array_equal(welded.inverse, np.arange(len(vertices)))


def test_merge_averages_the_copies_of_each_welded_vertex():
    soup = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    welded = Welded.of(soup, np.array([[0, 1, 2], [3, 4, 5]]))
    opened = soup.copy()
    opened[1] += [0.0, 0.2, 0.0]  # the two copies of (1, 0, 0) come apart
    opened[3] += [0.0, -0.1, 0.4]
    merged = welded.merge(opened)
    assert merged.shape == (4, 3)
    np.testing.assert_allclose(merged[welded.inverse[1]], [1.0, 0.05, 0.2])
    np.testing.assert_array_equal(merged[welded.inverse[0]], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(merged[welded.inverse[4]], [1.0, 1.0, 0.0])


def test_signed_zeros_are_the_same_point_and_weld():
    soup = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [-0.0, 0, 0], [1, 1, 0], [0, 1, 0]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    assert len(Welded._by_sorting(soup, faces).vertices) == 4
    assert len(Welded.of(soup, faces).vertices) == 4


@pytest.mark.parametrize("scale", [1e100, 1e300, 1e-300, 1e-100])
def test_coordinates_double_precision_cannot_compute_with_are_named(scale):
    """Regression: meshes scaled by 1e100..1e300 printed numpy overflow warnings before the error,
    and a suspect scaled by 1e-300 ended in 'internal error: ValueError'."""
    from meshmark.geometry import range_problem

    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]) * scale
    problem = range_problem(vertices)
    assert problem and "rescale the mesh" in problem
    assert range_problem(vertices / scale * 1e60) is None and range_problem(vertices / scale * 1e-60) is None


def test_sorted_query_gives_each_point_the_answer_it_gets_alone():
    from scipy.spatial import cKDTree

    from meshmark.geometry import sorted_query

    rng = np.random.default_rng(2)
    tree = cKDTree(rng.random((5000, 3)))
    points = rng.random((3000, 3)) * 1.2 - 0.1
    for options in ({}, {"k": 3}, {"k": 1, "distance_upper_bound": 0.02}):
        expected = tree.query(points, **options)
        got = sorted_query(tree, points, **options)
        for a, b in zip(got, expected):
            np.testing.assert_array_equal(a, b)


def test_locality_order_puts_neighbours_together():
    from meshmark.geometry import locality_order

    rng = np.random.default_rng(1)
    points = rng.random((20000, 3))
    order = locality_order(points)
    assert sorted(order) == list(range(len(points)))
    step = np.linalg.norm(np.diff(points[order], axis=0), axis=1)
    random_step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert np.median(step) < 0.2 * np.median(random_step)
