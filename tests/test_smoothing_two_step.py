"""The two-step smoother the detector fits (``smoothing.two_step_smoothing``): face normals
smoothed over a one-sided neighbourhood in storage order, then the vertices fitted to them."""
import numpy as np
import pytest
import trimesh

from meshmark import attacks
from meshmark.smoothing import cancel_smoothing, remade_cotangent_changes, two_step_changes, two_step_smoothing


@pytest.fixture(scope="module")
def bumpy():
    """A 642-vertex sphere with relief and a little noise."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v = sphere.vertices
    rng = np.random.default_rng(5)
    relief = 0.06 * np.sin(4 * v[:, 0]) * np.cos(3 * v[:, 2]) + 0.003 * rng.standard_normal(len(v))
    return v * (1 + relief)[:, None], np.asarray(sphere.faces)


def _unit(vectors):
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def _reference(vertices, faces, steps, threshold, normal_steps, fit_steps):
    """The method face by face and vertex by vertex, in plain loops."""
    vertices = np.array(vertices, dtype=float)
    sigma = max(np.cos(np.radians(threshold)), 0.0)
    faces_of = [[] for _ in vertices]
    for f, face in enumerate(faces):
        for v in face:
            faces_of[v].append(f)
    before = [sorted({g for v in face for g in faces_of[v] if g <= f}) for f, face in enumerate(faces)]
    for _ in range(steps):
        p = vertices[faces]
        normals = _unit(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
        for _ in range(normal_steps):
            new = np.empty_like(normals)
            for f, near in enumerate(before):
                total = np.zeros(3)
                for g in near:
                    total += max(normals[f] @ normals[g] - sigma, 0.0) ** 2 * normals[g]
                new[f] = total / np.linalg.norm(total)
            normals = new
        for _ in range(fit_steps):
            centroids = vertices[faces].mean(axis=1)
            moved = vertices.copy()
            for v, near in enumerate(faces_of):
                if near:
                    moved[v] += np.mean([normals[f] * (normals[f] @ (centroids[f] - vertices[v])) for f in near], axis=0)
            vertices = moved
    return vertices


def _rms(x):
    return float(np.sqrt(np.mean(np.sum(np.asarray(x, dtype=float) ** 2, axis=1))))


@pytest.mark.parametrize("threshold", [30.0, 60.0, 180.0])
def test_two_step_smoothing_is_the_method_written_out_in_loops(bumpy, threshold):
    vertices, faces = bumpy
    got = two_step_smoothing(vertices, faces, steps=2, threshold=threshold, normal_steps=3, fit_steps=2)
    want = _reference(vertices, faces, 2, threshold, 3, 2)
    assert _rms(got - want) <= 1e-12 * _rms(want - vertices)


def test_the_result_depends_on_the_face_order_not_on_the_vertex_or_corner_order(bumpy):
    vertices, faces = bumpy
    smoothed = two_step_smoothing(vertices, faces)
    change = _rms(smoothed - vertices)
    rng = np.random.default_rng(0)
    # Vertices renamed (faces following them): the same smoothing.
    order = rng.permutation(len(vertices))
    rank = np.argsort(order)
    renamed = two_step_smoothing(vertices[order], rank[faces])
    assert _rms(renamed[rank] - smoothed) <= 1e-12 * change
    # Each face's corners rotated: the same smoothing (to rounding).
    rotated = two_step_smoothing(vertices, np.roll(faces, 1, axis=1))
    assert _rms(rotated - smoothed) <= 1e-10 * change
    # The faces stored in another order: another smoothing, by a sizeable share of the change.
    reordered = two_step_smoothing(vertices, faces[rng.permutation(len(faces))])
    assert _rms(reordered - smoothed) >= 0.05 * change


def test_two_step_smoothing_takes_noise_out_of_the_normals_of_a_flat_patch():
    n = 30
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    flat = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    faces = np.vstack([np.column_stack([a, a + 1, a + n + 1]), np.column_stack([a, a + n + 1, a + n])])
    noisy = flat + [0, 0, 0.05] * np.random.default_rng(1).standard_normal((n * n, 1))

    def normal_error(vertices):  # mean angle between each face's normal and the plane's
        p = vertices[faces]
        return float(np.mean(np.arccos(np.clip(_unit(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))[:, 2], -1, 1))))

    smoothed = two_step_smoothing(noisy, faces)
    assert normal_error(smoothed) <= 0.3 * normal_error(noisy)
    # The vertices move along the normals only: the patch stays where it was in x and y.
    assert np.max(np.abs(smoothed[:, :2] - flat[:, :2])) <= 0.05


def test_two_step_changes_shapes_and_edge_cases(bumpy):
    vertices, faces = bumpy
    changes = two_step_changes(vertices, faces, steps=(1, 3), normal_steps=2, fit_steps=2)
    assert len(changes) == 2 and all(c.shape == vertices.shape and c.dtype == np.float32 for c in changes)
    third = two_step_smoothing(vertices, faces, steps=3, normal_steps=2, fit_steps=2) - vertices
    assert np.allclose(changes[1], third, rtol=0, atol=1e-6 * np.abs(third).max())
    assert two_step_changes(vertices, np.zeros((0, 3), dtype=int)) == []
    # An unreferenced vertex stays; a face of zero area gives no NaN.
    extra = np.vstack([vertices, [[5.0, 5.0, 5.0]]])
    degenerate = np.vstack([faces, [[0, 0, 1]]])
    moved = two_step_smoothing(extra, degenerate)
    assert np.all(np.isfinite(moved)) and np.array_equal(moved[-1], extra[-1])
    assert np.array_equal(two_step_smoothing(vertices, faces, steps=0), vertices)


def test_the_smoother_is_the_benchmarks_two_step_attack(bumpy):
    """The registered attack ``meshlab_twostep`` (MeshLab's filter, run through pymeshlab) makes
    the change the smoother makes with the same parameters, to rounding."""
    vertices, faces = bumpy
    for steps in (1, 3):
        attacked, _ = attacks.apply(f"meshlab_twostep:{steps}", vertices, faces, seed=0)
        ours = two_step_smoothing(vertices, faces, steps=steps)
        assert _rms(ours - attacked) <= 1e-9 * _rms(attacked - vertices)


def test_the_fit_follows_two_step_smoothing(bumpy):
    """Without the two-step columns the fit leaves a large share of the smoother's change; with
    them, almost none."""
    original, faces = bumpy
    smoothed, _ = attacks.apply("meshlab_twostep:3", original, faces, seed=0)
    fit = cancel_smoothing(smoothed, original, faces)
    without = cancel_smoothing(smoothed, original, faces, two_step=[])
    assert fit.applied and fit.two_step and not without.two_step and 1.0 - fit.explained <= 1e-6
    left = _rms(fit.vertices - original)
    assert left <= 0.01 * _rms(without.vertices - original)


def test_the_two_step_columns_are_made_only_for_a_suspect_the_rest_leaves_far_from_explained(bumpy):
    original, faces = bumpy
    made = []

    def two_step():
        made.append(True)
        return two_step_changes(original, faces)

    for spec in ("smooth:iterations=10,lam=0.1", "meshlab_laplacian:10"):
        smoothed, _ = attacks.apply(spec, original, faces, seed=0)
        fit = cancel_smoothing(smoothed, original, faces, two_step=two_step)
        assert fit.applied and not fit.two_step
    assert not made
    smoothed, _ = attacks.apply("meshlab_twostep:1", original, faces, seed=0)
    assert cancel_smoothing(smoothed, original, faces, two_step=two_step).two_step and made == [True]


def test_faces_turned_over_all_alike_give_the_same_smoothing_but_some_turned_over_another(bumpy):
    """The winding enters only through the sign of each face normal: every face turned over
    changes nothing (each normal and its neighbours' flip together), some turned over change the
    smoothing by about its size (their cosines with their neighbours change sign). The detector
    makes its columns from the suspect's faces as stored, winding included."""
    vertices, faces = bumpy
    smoothed = two_step_smoothing(vertices, faces)
    change = _rms(smoothed - vertices)
    assert _rms(two_step_smoothing(vertices, faces[:, ::-1]) - smoothed) <= 1e-10 * change
    some = faces.copy()
    some[::2] = some[::2, ::-1]
    assert _rms(two_step_smoothing(vertices, some) - smoothed) >= 0.3 * change
