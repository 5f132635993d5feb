"""The vertex correspondence of a copy with the original's triangles renumbered and stored in
another order (``meshmark.correspondence``): recovered and proven exactly, or refused."""
import numpy as np
import pytest

from meshmark import attacks
from meshmark.correspondence import Triangles, match_vertices, same_triangles
from meshmark.demo import demo_mesh
from meshmark.geometry import Welded
from meshmark.io import load_mesh

from .meshes import shared_mesh_path


@pytest.fixture(scope="module")
def blob():
    return demo_mesh(subdivisions=4)  # 2562 vertices


def _renumbered(vertices, faces, seed=0):
    """The copy ``attacks.reorder`` makes, and the suspect vertex of each original vertex."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(vertices))  # suspect vertex i is original vertex order[i]
    rank = np.argsort(order)
    return vertices[order], rank[faces][rng.permutation(len(faces))], rank


def test_a_renumbered_copy_is_matched_back_exactly(blob):
    vertices, faces = blob
    suspect, suspect_faces, truth = _renumbered(vertices, faces)
    match = match_vertices(suspect, suspect_faces, vertices, faces)
    assert match is not None and not match.identity and match.repaired == 0
    np.testing.assert_array_equal(match.order, truth)
    np.testing.assert_array_equal(suspect[match.order], vertices)
    # The faces in the suspect's own order, named by original vertices.
    np.testing.assert_array_equal(match.faces, np.argsort(truth)[suspect_faces])


def test_a_copy_in_the_original_vertex_order_is_the_identity_and_needs_no_tree(blob):
    vertices, faces = blob
    shuffled = faces[np.random.default_rng(1).permutation(len(faces))]

    def no_tree():
        raise AssertionError("the identity needs no nearest neighbours")

    match = match_vertices(vertices + 1e-4, shuffled, vertices, faces, tree=no_tree)
    assert match.identity
    np.testing.assert_array_equal(match.order, np.arange(len(vertices)))
    assert match.faces is shuffled or np.array_equal(match.faces, shuffled)


def test_a_renumbered_and_smoothed_copy_is_matched_though_nearest_neighbours_are_wrong(blob):
    vertices, faces = blob
    suspect, suspect_faces, truth = _renumbered(vertices, faces)
    # Strong enough that many vertices end nearer another original vertex than their own.
    smoothed, _ = attacks.apply("smooth:iterations=30,lam=0.5", suspect, suspect_faces, seed=0)
    nearest = np.argmin(np.linalg.norm(smoothed[:, None, :] - vertices[None, :, :], axis=2), axis=1)
    assert np.count_nonzero(nearest != np.argsort(truth)) > 20
    match = match_vertices(smoothed, suspect_faces, vertices, faces)
    assert match is not None and match.repaired > 20
    np.testing.assert_array_equal(match.order, truth)


def test_a_renumbered_two_step_smoothed_scan_is_matched_exactly():
    """A real scan (bunny, with holes and vertices in no face), renumbered and then smoothed by
    MeshLab's two-step filter: every vertex in a face gets its own original vertex."""
    mesh = load_mesh(shared_mesh_path("bunny.obj"))
    welded = Welded.of(mesh.vertices, mesh.faces)
    vertices, faces = welded.vertices, welded.faces
    suspect, suspect_faces, truth = _renumbered(vertices, faces)
    smoothed, _ = attacks.apply("meshlab_twostep:3", suspect, suspect_faces, seed=0)
    match = match_vertices(smoothed, suspect_faces, vertices, faces)
    assert match is not None and match.repaired > 100
    in_faces = np.bincount(faces.ravel(), minlength=len(vertices)) > 0
    np.testing.assert_array_equal(match.order[in_faces], truth[in_faces])


@pytest.mark.parametrize("change", ["one face changed", "one face missing", "a vertex more", "a simplified copy",
                                    "another connectivity of the same counts"])
def test_a_copy_without_the_original_triangles_is_not_matched(blob, change):
    vertices, faces = blob
    suspect, suspect_faces, _ = _renumbered(vertices, faces)
    if change == "one face changed":
        suspect_faces = suspect_faces.copy()
        suspect_faces[7, 2] = (suspect_faces[7, 2] + 1) % len(vertices)
    elif change == "one face missing":
        suspect_faces = suspect_faces[1:]
    elif change == "a vertex more":
        suspect = np.vstack([suspect, [[9.0, 9.0, 9.0]]])
    elif change == "a simplified copy":
        suspect, suspect_faces = attacks.apply("simplify:ratio=0.5", suspect, suspect_faces, seed=0)
    else:
        # Each pair of faces across an edge turned into the other pair: the counts stay.
        suspect_faces = _flipped_edges(suspect_faces, count=50)
    assert match_vertices(suspect, suspect_faces, vertices, faces) is None


def _flipped_edges(faces, count):
    """``count`` interior edges flipped (disjoint pairs of faces)."""
    faces = faces.copy()
    used = np.zeros(len(faces), dtype=bool)
    edges = {}
    for f, face in enumerate(faces):
        for k in range(3):
            edges.setdefault(tuple(sorted((face[k], face[(k + 1) % 3]))), []).append(f)
    flipped = 0
    for (a, b), pair in edges.items():
        if flipped == count or len(pair) != 2 or used[pair].any():
            continue
        f, g = pair
        c = [v for v in faces[f] if v not in (a, b)][0]
        d = [v for v in faces[g] if v not in (a, b)][0]
        faces[f], faces[g] = [a, d, c], [b, c, d]
        used[pair] = True
        flipped += 1
    return faces


def test_two_corners_of_a_triangle_exchanged_are_no_match(blob):
    """Exchanging the places of two vertices of a triangle that is a mesh of its own (in a
    renumbered copy) keeps the unordered triple of nearest neighbours: the winding tells it apart,
    so the copy is refused, not matched wrongly."""
    vertices, faces = blob
    island = np.array([[10.0, 0.0, 0.0], [10.1, 0.0, 0.0], [10.0, 0.1, 0.0]])
    original = np.vstack([vertices, island])
    n = len(vertices)
    original_faces = np.vstack([faces, [[n, n + 1, n + 2]]])
    suspect, suspect_faces, truth = _renumbered(original, original_faces)
    suspect[truth[[n, n + 1]]] = suspect[truth[[n + 1, n]]]  # positions exchanged, the face kept
    match = match_vertices(suspect, suspect_faces, original, original_faces)
    # Either refused, or matched with the island's two vertices where they are (never the swap).
    assert match is None or np.array_equal(suspect[match.order][n:], island)


def test_a_mirrored_copy_with_every_face_turned_over_is_matched(blob):
    vertices, faces = blob
    suspect, suspect_faces, truth = _renumbered(vertices, faces)
    match = match_vertices(suspect, suspect_faces[:, ::-1], vertices, faces)
    np.testing.assert_array_equal(match.order, truth)


def test_same_triangles_ignores_face_and_corner_order_and_counts_repeats(blob):
    _, faces = blob
    n = faces.max() + 1
    shuffled = np.roll(faces[np.random.default_rng(2).permutation(len(faces))], 1, axis=1)
    assert same_triangles(shuffled, faces, n) and same_triangles(shuffled[:, ::-1], faces, n)
    repeated = faces.copy()
    repeated[0] = repeated[1]
    assert not same_triangles(repeated, faces, n) and not same_triangles(faces[1:], faces, n)


@pytest.mark.parametrize("n", [3000, 2**21])  # one key per face, and the ranked corner pairs
def test_triangle_keys_are_exact_for_small_and_large_vertex_counts(blob, n):
    _, faces = blob
    triangles = Triangles(faces, n)
    shuffled = faces[::-1, [2, 0, 1]]
    assert triangles.equals(shuffled) and triangles.equals(shuffled, oriented=True)
    assert not triangles.equals(shuffled[:, ::-1], oriented=True)
    assert triangles.equals(shuffled[:, ::-1], oriented=True, reverse=True)
    other = faces.copy()
    other[3] = [0, 1, 2999]
    assert not triangles.equals(other)
    contained = triangles.contains(other, oriented=False)
    assert not contained[3] and contained[np.arange(len(faces)) != 3].all()
