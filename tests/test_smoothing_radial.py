"""The fit's columns for smoothing along the rays only (``smoothing.radial_changes``)."""
import numpy as np
import pytest
import trimesh

import meshmark
from meshmark import api, attacks, io, smoothing


def irregular_bumpy_sphere(jitter=0.04):
    """A bumpy sphere whose vertices are spread unevenly over it, so that a Laplacian step also
    moves them along the surface, which a smoothing along the rays does not."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    vertices = np.array(sphere.vertices)
    shift = np.random.default_rng(0).normal(size=vertices.shape) * jitter
    shift -= vertices * np.einsum("ij,ij->i", shift, vertices)[:, None]
    vertices = vertices + shift
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    bumps = 1 + 0.05 * np.sin(5 * vertices[:, :1]) + 0.03 * np.cos(7 * vertices[:, 1:2])
    return vertices * bumps, np.array(sphere.faces)


def smoothed_along_rays(vertices, faces, rays, steps=3):
    walk = smoothing.umbrella(len(vertices), faces)
    for _ in range(steps):
        step = walk @ vertices - vertices
        vertices = vertices + rays * np.einsum("ij,ij->i", step, rays)[:, None]
    return vertices


def test_radial_changes_are_the_walks_changes_along_the_rays():
    original, faces = irregular_bumpy_sphere()
    rays = original / np.linalg.norm(original, axis=1, keepdims=True)
    walks = smoothing.lazy_walks(original, faces)
    radial = smoothing.radial_changes(walks, original, rays)
    full = list(smoothing._smoothings(walks, original))
    assert len(radial) == len(full) == 2 * len(smoothing.POWERS)
    for along, change in zip(radial, full):
        assert along.dtype == np.float32
        assert np.allclose(np.cross(along, rays), 0, atol=1e-7)
        assert np.allclose(np.einsum("ij,ij->i", along, rays), np.einsum("ij,ij->i", change, rays), atol=1e-7)


def test_a_smoothing_along_the_rays_only_is_fitted_with_the_radial_columns(monkeypatch):
    original, faces = irregular_bumpy_sphere()
    rays = original / np.linalg.norm(original, axis=1, keepdims=True)
    suspect = smoothed_along_rays(original, faces, rays)
    without = smoothing.cancel_smoothing(suspect, original, faces, two_step=[])
    monkeypatch.setattr(smoothing, "TWO_STEP_GATE", 0.0)  # the gated columns, whatever the first fit leaves
    radial = smoothing.radial_changes(smoothing.lazy_walks(original, faces), original, rays)
    fitted = smoothing.cancel_smoothing(suspect, original, faces, two_step=radial)
    # Not exact (each step projects the walk's change of the moved vertices, not of the original),
    # but the share left is cut more than tenfold: 0.155 -> 0.011 of the change.
    assert without.explained < 0.9
    assert fitted.two_step and 1 - fitted.explained < 0.1 * (1 - without.explained)


def test_venus_after_meshlab_depth_smoothing_from_its_centre_is_detected(shared_mesh):
    """MeshLab's depth smoothing seen from the origin, the centre of venus_head: it moves the
    vertices along the rays the mark is read on. Missed (BER 0.30, p 3e-4) without the radial
    columns; with them BER 0.05, p 1e-23 (key "unmodelled trial 0")."""
    original = io.load_mesh(shared_mesh("venus_head.ply"))
    marked = api.embed_within_mrms(original, "unmodelled trial 0", 1e-4, bits=64)
    vertices, faces = attacks.apply("meshlab_depth", marked.vertices, original.faces, seed=0)
    report = meshmark.detect((vertices, faces), original, "unmodelled trial 0", record=marked.record)
    assert report.detected and report.ber <= 0.1
    control, _ = attacks.apply("meshlab_depth", original.vertices, original.faces, seed=0)
    assert not meshmark.detect((control, faces), original, "unmodelled trial 0", record=marked.record).detected
