"""Preparing a suspect: registered into the welded original's frame and indexing."""
import numpy as np
import pytest

from meshmark.demo import demo_mesh
from meshmark.geometry import Welded, bbox_diagonal
from meshmark.registration import Similarity
from meshmark.suspect import no_registration, prepare_suspect


def _rotation(axis, degrees):
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    angle = np.radians(degrees)
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


MOVE = Similarity(_rotation([1.0, 2.0, 3.0], 70.0), 3.0, np.array([0.5, -1.0, 2.0]))


@pytest.fixture(scope="module")
def blob():
    return demo_mesh(subdivisions=4)


@pytest.fixture(scope="module")
def seamed(blob):
    """The blob with every third face given its own copies of its corners (UV-seam-like)."""
    vertices, faces = blob
    chosen = np.arange(0, len(faces), 3)
    copied = np.unique(faces[chosen])
    index = np.arange(len(vertices))
    index[copied] = len(vertices) + np.arange(len(copied))
    seamed_faces = faces.copy()
    seamed_faces[chosen] = index[faces[chosen]]
    return np.vstack([vertices, vertices[copied]]), seamed_faces


def test_a_moved_copy_comes_back_onto_the_original_with_the_motion_reported(blob):
    vertices, faces = blob
    out_vertices, out_faces, report, seam_fit = prepare_suspect(MOVE.apply(vertices), faces, vertices, faces)
    assert np.max(np.abs(out_vertices - vertices)) <= 1e-9 * bbox_diagonal(vertices)
    np.testing.assert_array_equal(out_faces, faces)
    # The report is the transform that maps the suspect back: the same angle, the inverse scale.
    assert report["rotation_degrees"] == pytest.approx(70.0, abs=1e-6)
    assert report["scale"] == pytest.approx(1 / 3, rel=1e-9)
    assert report["rms"] <= 1e-9 and report["overlap"] == 1.0
    assert seam_fit is None


def test_without_registration_the_suspect_is_left_untouched(blob):
    vertices, faces = blob
    suspect = MOVE.apply(vertices)
    out_vertices, out_faces, report, seam_fit = prepare_suspect(suspect, faces, vertices, faces, registration=False)
    np.testing.assert_array_equal(out_vertices, suspect)
    np.testing.assert_array_equal(out_faces, faces)
    assert report == no_registration()
    assert seam_fit is None


def test_a_copy_of_a_seamed_original_comes_back_welded(blob, seamed):
    vertices, _ = blob
    seamed_vertices, seamed_faces = seamed
    welded = Welded.of(seamed_vertices, seamed_faces)
    assert len(seamed_vertices) > len(welded.vertices) == len(vertices)
    out_vertices, out_faces, report, _ = prepare_suspect(MOVE.apply(seamed_vertices), seamed_faces,
                                                        seamed_vertices, seamed_faces)
    assert out_vertices.shape == welded.vertices.shape
    np.testing.assert_array_equal(out_faces, welded.faces)
    assert np.max(np.abs(out_vertices - welded.vertices)) <= 1e-9 * bbox_diagonal(vertices)
    assert report["scale"] == pytest.approx(1 / 3, rel=1e-9)


def test_a_seamed_copy_whose_seams_opened_is_merged_to_the_mean_of_its_copies(seamed):
    seamed_vertices, seamed_faces = seamed
    welded = Welded.of(seamed_vertices, seamed_faces)
    opened = seamed_vertices.copy()
    copies = np.flatnonzero(np.bincount(welded.inverse)[welded.inverse] > 1)
    opened[copies] += np.random.default_rng(0).normal(scale=1e-5, size=(len(copies), 3))
    out_vertices, out_faces, _, _ = prepare_suspect(opened, seamed_faces, seamed_vertices, seamed_faces,
                                                    registration=False)
    np.testing.assert_array_equal(out_faces, welded.faces)
    np.testing.assert_allclose(out_vertices, welded.merge(opened), rtol=0, atol=1e-12)


def test_the_welded_original_passed_in_gives_the_same_suspect(seamed):
    seamed_vertices, seamed_faces = seamed
    suspect = MOVE.apply(seamed_vertices)
    given = prepare_suspect(suspect, seamed_faces, seamed_vertices, seamed_faces,
                            Welded.of(seamed_vertices, seamed_faces))
    computed = prepare_suspect(suspect, seamed_faces, seamed_vertices, seamed_faces)
    np.testing.assert_array_equal(given[0], computed[0])
    np.testing.assert_array_equal(given[1], computed[1])


def test_a_moved_copy_of_a_seamed_original_reports_no_smoothing_taken_out(seamed):
    seamed_vertices, seamed_faces = seamed
    *_, seam_fit = prepare_suspect(MOVE.apply(seamed_vertices), seamed_faces, seamed_vertices, seamed_faces)
    assert seam_fit is None


def test_reports_without_registration_do_not_share_state(blob):
    vertices, faces = blob
    first = prepare_suspect(vertices, faces, vertices, faces, registration=False)[2]
    first["translation"][0] = 99.0  # a caller editing its own report
    second = prepare_suspect(vertices, faces, vertices, faces, registration=False)[2]
    assert second["translation"] == [0.0, 0.0, 0.0]


def _renumbered(vertices, faces, seed=0):
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(vertices))  # suspect vertex i is original vertex order[i]
    return vertices[order], np.argsort(order)[faces][rng.permutation(len(faces))], order


def test_a_renumbered_copy_comes_back_in_the_original_vertex_order_with_its_own_face_order(blob):
    vertices, faces = blob
    suspect, suspect_faces, order = _renumbered(vertices, faces)
    moved, moved_faces, report, _ = prepare_suspect(MOVE.apply(suspect), suspect_faces, vertices, faces)
    assert report["renumbered"] is True
    assert np.max(np.abs(moved - vertices)) <= 1e-9 * bbox_diagonal(vertices)
    # The suspect's faces in its own storage order, named by original vertices.
    np.testing.assert_array_equal(moved_faces, order[suspect_faces])


def test_a_copy_of_another_connectivity_with_the_same_counts_keeps_its_own_numbering(blob):
    vertices, faces = blob
    suspect, suspect_faces, _ = _renumbered(vertices, faces)
    suspect_faces = suspect_faces.copy()
    suspect_faces[0, 2] = (suspect_faces[0, 2] + 1) % len(vertices)  # one face changed
    moved, moved_faces, report, _ = prepare_suspect(suspect, suspect_faces, vertices, faces)
    assert "renumbered" not in report
    assert moved_faces is suspect_faces or np.array_equal(moved_faces, suspect_faces)
    assert np.max(np.abs(moved - suspect)) <= 1e-9 * bbox_diagonal(vertices)


def test_a_renumbered_copy_of_a_seamed_original_is_read_on_the_files_mesh_and_welded():
    """teapot.obj has UV seams (3644 file vertices, 3241 welded): a renumbered copy of the file
    is matched on the file's mesh (the seam copies share positions: the faces tell them apart)
    and welded as a copy with the file's own connectivity is."""
    from meshmark import attacks
    from meshmark.io import load_mesh

    from .meshes import shared_mesh_path

    mesh = load_mesh(shared_mesh_path("teapot.obj"))
    welded = Welded.of(mesh.vertices, mesh.faces)
    assert len(welded.vertices) < len(mesh.vertices)
    suspect, suspect_faces = attacks.apply("reorder", mesh.vertices, mesh.faces, seed=0)
    vertices, faces, report, _ = prepare_suspect(suspect, suspect_faces, mesh.vertices, mesh.faces, welded)
    assert report["renumbered"] is True and faces is welded.faces
    assert np.max(np.abs(vertices - welded.vertices)) <= 1e-12 * bbox_diagonal(welded.vertices)
