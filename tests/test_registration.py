"""Tests for meshmark.registration: recovering the similarity that moved a suspect copy."""

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from meshmark.errors import ParameterError
from meshmark.registration import Registration, Similarity, register


def _rotation(axis, degrees):
    """Proper rotation about `axis` by `degrees` (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    angle = np.radians(degrees)
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _random_similarity(rng, degrees=None, scale=None):
    """A similarity with a random axis; random angle and log-uniform scale in [0.1, 10] unless given."""
    degrees = rng.uniform(0, 180) if degrees is None else degrees
    scale = float(np.exp(rng.uniform(np.log(0.1), np.log(10)))) if scale is None else scale
    return Similarity(_rotation(rng.normal(size=3), degrees), scale, rng.normal(size=3) * 3)


def _bumpy_ellipsoid():
    """An icosphere made asymmetric: unequal axes plus two smooth bumps at unrelated spots."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    unit = np.asarray(sphere.vertices)
    height = np.ones(len(unit))
    for centre, amplitude in (([0.6, 0.5, 0.6], 0.25), ([-0.7, 0.2, -0.4], 0.15)):
        centre = np.array(centre) / np.linalg.norm(centre)
        height += amplitude * np.exp(-np.sum((unit - centre) ** 2, axis=1) / 0.1)
    return unit * [1.0, 0.8, 0.6] * height[:, None], np.asarray(sphere.faces)


def _load(path):
    mesh = trimesh.load(path, force="mesh", process=False, maintain_order=True)
    return np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces)


def _diagonal(vertices):
    return np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))


def _shuffled(vertices, faces, rng):
    """The same mesh with vertices and faces in a new order."""
    order = rng.permutation(len(vertices))
    new_index = np.argsort(order)
    return vertices[order], new_index[faces][rng.permutation(len(faces))]


def _crop(vertices, faces, removed, rng):
    """Remove the `removed` share of vertices on one side of a random plane; re-index faces."""
    direction = rng.normal(size=3)
    height = vertices @ direction
    keep = height > np.quantile(height, removed)
    new_index = np.full(len(vertices), -1)
    new_index[keep] = np.arange(keep.sum())
    return vertices[keep], new_index[faces[np.all(keep[faces], axis=1)]], keep


def _noisy(vertices, share, rng):
    """Uniform noise up to `share` of the largest vertex distance to the centre."""
    radius = np.max(np.linalg.norm(vertices - vertices.mean(axis=0), axis=1))
    return vertices + rng.uniform(-1, 1, vertices.shape) * share * radius


def _errors(registration, truth, points):
    """RMS and max distance (per diagonal) of points sent original -> suspect -> back,
    and the rotation error in degrees."""
    back = registration.transform.apply(truth.apply(points))
    distance = np.linalg.norm(back - points, axis=1) / _diagonal(points)
    residual = Similarity(registration.transform.rotation @ truth.rotation, 1.0, np.zeros(3))
    return np.sqrt(np.mean(distance**2)), distance.max(), residual.angle_degrees


# --------------------------------------------------------------------------- Similarity


@settings(max_examples=30, deadline=None)
@given(
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
    degrees=st.floats(0, 180),
    log_scale=st.floats(np.log(0.1), np.log(10)),
)
def test_similarity_inverse_undoes_apply_and_reports_its_angle(axis, degrees, log_scale):
    transform = Similarity(_rotation(axis, degrees), float(np.exp(log_scale)), np.array([1.0, -2.0, 3.0]))
    points = np.random.default_rng(0).normal(size=(20, 3))
    assert np.allclose(transform.inverse().apply(transform.apply(points)), points, atol=1e-9)
    assert transform.angle_degrees == pytest.approx(degrees, abs=1e-6)


def test_similarity_apply_matches_its_formula():
    transform = Similarity(_rotation([0, 0, 1], 90), 2.0, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(transform.apply([[1.0, 0.0, 0.0]]), [[1.0, 2.0, 0.0]])
    assert Similarity.identity().angle_degrees == 0.0


# --------------------------------------------------------------------------- exact copies


@pytest.mark.parametrize(("degrees", "scale"), [(180.0, 0.1), (None, 10.0)])
def test_exact_similarity_copy_of_generated_mesh_is_recovered_to_machine_precision(degrees, scale):
    rng = np.random.default_rng(1)
    vertices, faces = _bumpy_ellipsoid()
    truth = _random_similarity(rng, degrees, scale)
    suspect, suspect_faces = _shuffled(truth.apply(vertices), faces, rng)
    registration = register(suspect, suspect_faces, vertices, faces)
    assert isinstance(registration, Registration)
    _, worst, _ = _errors(registration, truth, vertices)
    assert worst < 1e-9
    assert registration.rms < 1e-9
    assert registration.overlap > 0.99


@pytest.mark.parametrize(("name", "scale"), [("bunny.obj", 10.0), ("horse.ply", 0.1)])
def test_exact_similarity_copy_of_shared_mesh_is_recovered_to_machine_precision(shared_mesh, name, scale):
    rng = np.random.default_rng(2)
    vertices, faces = _load(shared_mesh(name))
    truth = _random_similarity(rng, scale=scale)
    suspect, suspect_faces = _shuffled(truth.apply(vertices), faces, rng)
    _, worst, _ = _errors(register(suspect, suspect_faces, vertices, faces), truth, vertices)
    assert worst < 1e-9


def test_suspect_equal_to_original_gives_exactly_the_identity():
    vertices, faces = _bumpy_ellipsoid()
    registration = register(vertices.copy(), faces, vertices, faces)
    assert registration.transform.angle_degrees == 0.0
    assert registration.transform.scale == 1.0
    assert np.array_equal(registration.transform.rotation, np.eye(3))
    assert np.array_equal(registration.transform.translation, np.zeros(3))
    assert registration.rms == 0.0
    assert registration.candidates_tried == 1


def test_watermark_sized_displacements_barely_disturb_the_registration(shared_mesh):
    """Radial +-1e-4 diagonal moves (the watermark's size) must not be absorbed by the fit."""
    rng = np.random.default_rng(3)
    vertices, faces = _load(shared_mesh("bunny.obj"))
    outward = vertices - vertices.mean(axis=0)
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    marked = vertices + outward * rng.choice([-1.0, 1.0], len(vertices))[:, None] * 1e-4 * _diagonal(vertices)
    truth = _random_similarity(rng)
    rms, _, _ = _errors(register(truth.apply(marked), faces, vertices, faces), truth, vertices)
    assert rms < 1e-5


def _radially_marked(vertices, rng, size=1e-4):
    outward = vertices - vertices.mean(axis=0)
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    return vertices + outward * rng.choice([-1.0, 1.0], len(vertices))[:, None] * size * _diagonal(vertices)


def test_copy_left_in_place_keeps_exactly_its_coordinates():
    """A marked copy nobody moved fits a similarity only as far as the mark pulls the least
    squares: that is no better than chance, so the copy is not moved (exactly the identity)."""
    vertices, faces = _bumpy_ellipsoid()
    marked = _radially_marked(vertices, np.random.default_rng(5))
    registration = register(marked, faces, vertices, faces)
    assert np.array_equal(registration.transform.rotation, np.eye(3))
    assert registration.transform.scale == 1.0
    assert np.array_equal(registration.transform.translation, np.zeros(3))
    assert np.array_equal(registration.transform.apply(marked), marked)


@pytest.mark.parametrize("move", ["rotation", "scale", "translation"])
def test_a_move_far_smaller_than_the_mark_is_still_undone(move):
    """A real move of a fifth of the mark's size is far beyond chance on 2,562 pairs: it is fitted."""
    vertices, faces = _bumpy_ellipsoid()
    rng = np.random.default_rng(6)
    marked = _radially_marked(vertices, rng)
    step = 2e-5 * _diagonal(vertices)  # the mark moves vertices by 1e-4 of the diagonal
    radius = np.linalg.norm(vertices - vertices.mean(axis=0), axis=1).max()
    truth = {"rotation": Similarity(_rotation([1.0, 2.0, 3.0], np.degrees(step / radius)), 1.0, np.zeros(3)),
             "scale": Similarity(np.eye(3), 1.0 + step / radius, np.zeros(3)),
             "translation": Similarity(np.eye(3), 1.0, np.array([step, 0.0, 0.0]))}[move]
    registration = register(truth.apply(marked), faces, vertices, faces)
    assert registration.transform.scale != 1.0 or registration.transform.angle_degrees > 0
    left = np.linalg.norm(registration.transform.apply(truth.apply(marked)) - marked, axis=1).max()
    assert left < 0.2 * step


# --------------------------------------------------------------------------- attacked copies


def test_noisy_copy_registers_well_below_the_noise(shared_mesh):
    rng = np.random.default_rng(4)
    vertices, faces = _load(shared_mesh("bunny.obj"))
    truth = _random_similarity(rng)
    registration = register(truth.apply(_noisy(vertices, 0.003, rng)), faces, vertices, faces)
    rms, _, degrees = _errors(registration, truth, vertices)
    assert rms < 1e-3
    assert degrees < 0.5


def test_simplified_copy_registers(shared_mesh):
    pymeshlab = pytest.importorskip("pymeshlab")
    rng = np.random.default_rng(5)
    vertices, faces = _load(shared_mesh("bunny.obj"))
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertices, faces))
    meshes.meshing_decimation_quadric_edge_collapse(targetfacenum=int(0.3 * len(faces)))
    simple = meshes.current_mesh()
    truth = _random_similarity(rng)
    registration = register(truth.apply(simple.vertex_matrix()), simple.face_matrix(), vertices, faces)
    rms, _, degrees = _errors(registration, truth, vertices)
    assert rms < 1e-3
    assert degrees < 0.5


@pytest.mark.parametrize(("name", "removed"), [("bunny.obj", 0.5), ("bunny.obj", 0.7), ("horse.ply", 0.7)])
def test_cropped_copy_registers(shared_mesh, name, removed):
    rng = np.random.default_rng(6)
    vertices, faces = _load(shared_mesh(name))
    kept_vertices, kept_faces, kept = _crop(vertices, faces, removed, rng)
    truth = _random_similarity(rng)
    registration = register(truth.apply(kept_vertices), kept_faces, vertices, faces)
    rms, _, degrees = _errors(registration, truth, vertices[kept])
    assert rms < 1e-3
    assert degrees < 0.5
    assert registration.overlap > 0.9


def test_cropped_noisy_copy_registers(shared_mesh):
    rng = np.random.default_rng(7)
    vertices, faces = _load(shared_mesh("horse.ply"))
    kept_vertices, kept_faces, kept = _crop(vertices, faces, 0.6, rng)
    truth = _random_similarity(rng)
    registration = register(truth.apply(_noisy(kept_vertices, 0.003, rng)), kept_faces, vertices, faces)
    rms, _, degrees = _errors(registration, truth, vertices[kept])
    assert rms < 1e-3
    assert degrees < 0.5


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "change",
    [
        {"suspect_vertices": np.zeros((0, 3))},
        {"original_vertices": np.zeros((0, 3))},
        {"original_faces": np.zeros((0, 3), dtype=int)},
        {"suspect_vertices": np.full((10, 3), np.nan)},
        {"original_vertices": np.array([[0.0, 0.0, np.inf]] * 10)},
        {"suspect_vertices": np.zeros((10, 2))},
        {"original_faces": np.array([[0, 1, 10**6]])},
        {"suspect_faces": np.array([[0, 1, -1]])},
        {"original_faces": np.array([[0, 1, 2.5]])},
        {"max_iterations": 0},
        {"tolerance": -1.0},
    ],
)
def test_bad_input_raises_parameter_error(change):
    vertices, faces = _bumpy_ellipsoid()
    arguments = {
        "suspect_vertices": vertices,
        "suspect_faces": faces,
        "original_vertices": vertices,
        "original_faces": faces,
    }
    options = {key: change.pop(key) for key in ("max_iterations", "tolerance") if key in change}
    arguments.update(change)
    with pytest.raises(ParameterError):
        register(*arguments.values(), **options)


def test_original_without_surface_area_raises_parameter_error():
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    with pytest.raises(ParameterError):
        register(flat, None, flat, np.array([[0, 1, 2], [1, 2, 3]]))


def _box(extents=(1.0, 0.6, 0.3), size=0.05):
    box = trimesh.creation.box(extents=extents).subdivide_to_size(size)
    return np.asarray(box.vertices, float), np.asarray(box.faces)


def test_a_box_fits_in_each_of_its_four_poses_and_registration_lists_the_other_three():
    """A 1 x 0.6 x 0.3 box maps onto itself by a half turn about each of its axes: geometry
    cannot choose, so the three other poses come back as alternatives (each a half turn away)."""
    vertices, faces = _box()
    move = _random_similarity(np.random.default_rng(5), scale=2.0)
    order = np.random.default_rng(6).permutation(len(vertices))
    inverse = np.argsort(order)
    result = register(move.apply(vertices)[order], inverse[faces], vertices, faces)
    assert len(result.alternatives) == 3
    relative = [alternative.after(result.transform.inverse()) for alternative in result.alternatives]
    assert all(abs(turn.angle_degrees - 180.0) < 1e-6 for turn in relative)
    # One of the four poses is the move undone, to machine precision.
    errors = [np.abs(pose.after(move).rotation - np.eye(3)).max() for pose in (result.transform, *result.alternatives)]
    assert min(errors) < 1e-9


def test_an_asymmetric_shape_has_no_alternative_pose():
    vertices, faces = _bumpy_ellipsoid()
    move = _random_similarity(np.random.default_rng(7))
    order = np.random.default_rng(8).permutation(len(vertices))
    assert register(move.apply(vertices)[order], np.argsort(order)[faces], vertices, faces).alternatives == ()
    assert register(move.apply(vertices), faces, vertices, faces, symmetric=False).alternatives == ()
