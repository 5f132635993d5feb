"""Affine registration: an anisotropically scaled, sheared or mirrored copy comes back, and a
similar one keeps the similarity."""
import numpy as np
import pytest

import meshmark
from meshmark import attacks
from meshmark.affine import fit_affine
from meshmark.demo import demo_mesh
from meshmark.geometry import bbox_diagonal
from meshmark.registration import Similarity, register
from meshmark.suspect import prepare_suspect


@pytest.fixture(scope="module")
def blob():
    return demo_mesh(subdivisions=4)


def _fit(suspect, faces, blob):
    similarity = register(suspect, faces, *blob).transform
    return fit_affine(suspect, faces, *blob, similarity)


@pytest.mark.parametrize("spec", ["affine:singular_values=0.7,1.4,1", "affine:singular_values=1,1.05,0.95",
                                  "affine:singular_values=1.4,0.7,0.8,reflect=true"])
def test_an_affine_copy_with_the_original_connectivity_comes_back_exactly(blob, spec):
    vertices, faces = blob
    moved, moved_faces = attacks.apply(spec, vertices, faces, seed=4)
    back, back_faces, report, _ = prepare_suspect(moved, moved_faces, vertices, faces)
    assert report["model"] == "affine"
    assert np.abs(back - vertices).max() < 1e-9 * bbox_diagonal(vertices)


@pytest.fixture(scope="module")
def small_blob():
    return demo_mesh(subdivisions=3)


def test_an_affine_copy_in_another_order_comes_back_onto_the_original(small_blob):
    vertices, faces = small_blob
    moved, moved_faces = attacks.apply("affine:singular_values=0.7,1.4,1+reorder", vertices, faces, seed=4)
    # From a poor similarity (the identity), as a large map leaves the similarity search: the
    # whitened start finds the map.
    fit = fit_affine(moved, moved_faces, vertices, faces, Similarity.identity())
    assert fit.transform is not None and fit.similarity_rms > 100 * fit.affine_rms
    back = fit.transform.apply(moved)
    # Every vertex lands on an original vertex (the copy is a permutation of them).
    distance = np.min(np.linalg.norm(back[:200, None] - vertices[None], axis=2), axis=1)
    assert distance.max() < 1e-9 * bbox_diagonal(vertices)


@pytest.mark.parametrize("spec", ["similarity", "noise:0.003", "smooth:30", "subdivide:loop", "simplify:0.5"])
def test_copies_a_similarity_explains_keep_the_similarity(blob, spec):
    vertices, faces = blob
    moved, moved_faces = attacks.apply(spec, vertices, faces, seed=4)
    assert _fit(moved, moved_faces, blob).transform is None


def test_a_watermarked_copy_scaled_per_axis_is_read_as_well_as_the_copy_itself(blob):
    original = blob
    marked = meshmark.embed(original, "affine test", bits=16, measure=False)
    plain = meshmark.detect((marked.vertices, original[1]), original, "affine test", record=marked.record)
    moved = attacks.apply("affine:singular_values=0.8,1.25,1+noise:0.001", marked.vertices, original[1], seed=1)
    report = meshmark.detect(moved, original, "affine test", record=marked.record)
    assert report.registration["model"] == "affine"
    assert report.ber == plain.ber == 0 and report.detected


@pytest.mark.parametrize("spec", ["similarity", "noise:0.003", "smooth:30", "affine:singular_values=1,1.05,0.95",
                                  "affine:singular_values=0.8,1.25,1+noise:0.001",
                                  "affine:singular_values=1.4,0.7,0.8,reflect=true"])
def test_the_same_connectivity_decision_on_a_stride_of_pairs_is_that_of_all_pairs(blob, spec, monkeypatch):
    from meshmark import affine

    vertices, faces = blob
    moved, _ = attacks.apply(spec, vertices, faces, seed=4)
    start = affine.Affine.of(register(moved, faces, vertices, faces).transform)
    full = affine._pairs_decision(moved, vertices, start, bbox_diagonal(vertices))
    monkeypatch.setattr(affine, "_DECISION_PAIRS", 200)  # a stride of 12 on this blob's 2,562 vertices
    strided = affine._by_pairs(moved, vertices, start)
    assert (strided.transform is None) == (full.transform is None) == spec.startswith(("similarity", "noise", "smooth"))
    if full.transform is not None:  # the map chosen is the fit of all pairs
        assert np.array_equal(strided.transform.matrix, full.transform.matrix)
        assert np.array_equal(strided.transform.translation, full.transform.translation)
        assert strided.affine_rms == full.affine_rms and strided.similarity_rms == full.similarity_rms
