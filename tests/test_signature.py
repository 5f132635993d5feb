"""Shape signatures: invariant to pose, order and format; stable under attacks; a crop still
finds its original; the stored form and the fast distances are what they claim."""
import numpy as np
import pytest

from meshmark import attacks, io, signature as sg
from meshmark.demo import demo_mesh
from meshmark.errors import ParameterError
from tests.meshes import shared_mesh_path

SPEC = sg.SignatureSpec()


@pytest.fixture(scope="module")
def blob():
    return demo_mesh(subdivisions=4, seed=3)


def distance(query, signature):
    return float(sg.nearest_part_distances(query, sg.encode(signature)[None])[0])


def test_the_quadrature_is_a_measure_that_ignores_the_order_of_faces_and_vertices(blob):
    vertices, faces = blob
    points, weights = sg.surface_points(vertices, faces, 2000)
    assert weights.sum() == pytest.approx(1.0) and np.all(weights > 0)
    assert 1000 <= len(points) <= 6000  # about the target, whatever the tessellation
    moved = attacks.apply("reorder", vertices, faces, seed=1)
    again, weights_again = sg.surface_points(*moved, 2000)
    order, order_again = np.lexsort(points.T), np.lexsort(again.T)
    assert np.allclose(points[order], again[order_again], atol=1e-12)
    assert np.allclose(weights[order], weights_again[order_again], atol=1e-15)


def test_big_triangles_are_split_so_a_coarse_copy_weighs_the_same_surface():
    # One big square as 2 triangles and as 800: the same measure.
    coarse = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]])
    fine = attacks.apply("subdivide:method=midpoint,iterations=4", *coarse)
    for mesh in (coarse, fine):
        points, weights = sg.surface_points(*mesh, 400)
        assert len(points) >= 300
        assert weights @ points == pytest.approx([0.5, 0.5, 0.0], abs=1e-9)


def test_voxels_are_ranked_as_sorting_would_whether_counted_or_sorted():
    rng = np.random.default_rng(4)
    for bound in (50, 10**9):  # a small grid is counted, a huge one sorted
        keys = rng.integers(0, bound, 5000)
        expected = np.unique(keys, return_inverse=True)[1]
        assert np.array_equal(sg._dense_ranks(keys, bound), expected)


def test_a_mesh_with_degenerate_triangles_weighs_only_its_surface(blob):
    vertices, faces = blob
    padded = np.concatenate([faces, [[0, 0, 1], [2, 2, 2], [3, 4, 3]]])  # no area: ignored
    for got, expected in zip(sg.surface_points(vertices, padded, 2000), sg.surface_points(vertices, faces, 2000)):
        assert np.array_equal(got, expected)


def test_a_mesh_without_area_is_refused():
    with pytest.raises(ParameterError, match="no triangle of positive area"):
        sg.surface_points(np.zeros((3, 3)), np.array([[0, 1, 2]]))


def test_the_signature_ignores_rotation_scale_translation_order_and_format(blob, tmp_path):
    vertices, faces = blob
    stored = sg.describe(vertices, faces, SPEC)
    assert stored.shape == (SPEC.parts, SPEC.size) == (127, 28)
    assert np.allclose(stored.sum(axis=1), 1.0) and np.all(stored >= 0)
    moved = attacks.apply("similarity:scale=7+reorder", vertices, faces, seed=5)
    assert distance(sg.describe_suspect(*moved, SPEC), stored) < 0.02
    for name in ("copy.ply", "copy.obj", "copy.off"):
        written = io.load_mesh(io.write_mesh(tmp_path / name, vertices, faces))
        assert np.array_equal(sg.describe(written.vertices, written.faces, SPEC), stored)


@pytest.mark.parametrize("spec", ["noise:0.003", "simplify:0.7", "quantize:8", "smooth:iterations=30",
                                  "subdivide:method=loop"])
def test_attacks_the_detector_survives_move_the_signature_little(blob, spec):
    vertices, faces = blob
    stored = sg.describe(vertices, faces, SPEC)
    attacked = attacks.apply(spec + "+similarity", vertices, faces, seed=2)
    other = sg.describe(*demo_mesh(subdivisions=4, seed=11), SPEC)
    query = sg.describe_suspect(*attacked, SPEC)
    assert distance(query, stored) < 0.06 < distance(query, other)


def test_a_cropped_copy_matches_a_part_far_better_than_the_whole(blob):
    vertices, faces = blob
    stored = sg.describe(vertices, faces, SPEC)
    cropped = attacks.apply("crop:0.4+similarity", vertices, faces, seed=4)
    query = sg.describe_suspect(*cropped, SPEC)
    whole_only = np.linalg.norm(query - np.sqrt(stored[0]))
    assert distance(query, stored) < whole_only / 2


def test_an_attacked_renamed_copy_of_a_shared_mesh_finds_its_original_first():
    names = ["spot.obj", "teapot.obj", "bunny_lowres.off", "fandisk.obj", "../catalogue/cow.obj",
             "../catalogue/homer.obj", "../catalogue/cheburashka.obj"]
    meshes = [io.load_mesh(shared_mesh_path(name)) for name in names]
    stored = np.stack([sg.encode(sg.describe(m.vertices, m.faces, SPEC)) for m in meshes])
    for target, chain in ((0, "crop:0.3+noise:0.003"), (4, "simplify:0.7"), (5, "crop:0.3")):
        copy = attacks.apply(chain + "+similarity+reorder", meshes[target].vertices, meshes[target].faces, seed=9)
        query = sg.describe_suspect(*copy, SPEC)
        ranked = np.argsort(sg.nearest_part_distances(query, stored))
        assert ranked[0] == target, (names[target], chain, [names[i] for i in ranked[:3]])


def test_stored_bytes_round_trip_to_within_their_rounding(blob):
    signature = sg.describe(*blob, SPEC)
    stored = sg.encode(signature)
    assert stored.dtype == np.uint8 and stored.nbytes == 127 * 28
    assert np.abs(sg.decode(stored) - np.sqrt(signature)).max() <= 0.5 / 255 + 1e-7


def test_the_fast_distance_is_the_nearest_part_in_hellinger_distance():
    rng = np.random.default_rng(0)
    stored = rng.integers(0, 256, size=(2500, 7, 12), dtype=np.uint8)  # more than one chunk
    query = rng.random(12).astype(np.float32)
    brute = np.sqrt(((sg.decode(stored) - query) ** 2).sum(axis=-1)).min(axis=1)
    assert np.allclose(sg.nearest_part_distances(query, stored), brute, atol=1e-4)


def test_the_refined_distance_is_never_worse_than_the_nearest_part_and_finds_a_cut_in_between(blob):
    vertices, faces = blob
    stored = sg.encode(sg.describe(vertices, faces, SPEC))
    # A cut along a direction between the stored ones, keeping a share between the stored ones.
    cropped = attacks.apply("crop:ratio=0.28,normal=0.3,-0.8,0.52", vertices, faces)
    query = sg.describe_suspect(*cropped, SPEC)
    nearest = float(sg.nearest_part_distances(query, stored[None])[0])
    refined = sg.refined_distance(query, stored, SPEC)
    assert refined <= nearest + 1e-6 and refined < 0.9 * nearest


def test_the_refined_distance_is_that_of_searching_every_hull(blob):
    from scipy.optimize import nnls

    vertices, faces = blob
    stored = sg.encode(sg.describe(vertices, faces, SPEC))
    parts = sg.decode(stored).astype(float)
    for seed, attack in enumerate(["crop:ratio=0.28,normal=0.3,-0.8,0.52", "noise:amplitude=0.003", "smooth:iterations=10"]):
        query = sg.describe_suspect(*attacks.apply(attack, vertices, faces, seed=seed), SPEC)
        every = [np.sqrt(((parts - query) ** 2).sum(axis=1)).min()]
        for rows in sg._neighbourhoods(SPEC):  # the same least squares, on every hull
            weights, _ = nnls(np.vstack([parts[rows].T, np.full(len(rows), 100.0)]), np.append(query, 100.0))
            every.append(np.linalg.norm(parts[rows].T @ weights - query))
        assert sg.refined_distance(query, stored, SPEC) == pytest.approx(min(every), abs=1e-12)


def test_the_alternatives_are_registered_distributions_and_unknown_ones_are_refused(blob):
    assert {"sh", "cdh", "d2"} <= set(sg.DESCRIPTORS.names())
    for name in ("cdh", "d2"):
        spec = sg.SignatureSpec(descriptor=name, directions=0)
        signature = sg.describe(*blob, spec)
        assert signature.shape == (1, spec.bins) and np.allclose(signature.sum(axis=1), 1)
    with pytest.raises(ParameterError, match="unknown signature descriptor"):
        sg.SignatureSpec(descriptor="lightfield")
    with pytest.raises(ParameterError, match="fractions"):
        sg.SignatureSpec(fractions=(0.5, 1.2))
    assert sg.SignatureSpec.from_dict(SPEC.to_dict()) == SPEC


def _angle(a, b):
    return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def test_a_plane_cut_is_found_with_its_normal_pointing_into_the_copy(blob):
    vertices, faces = blob
    assert sg.cut_planes(vertices, faces) == []  # closed: nothing was cut
    normal = np.array([0.3, -0.8, 0.52])
    cropped = attacks.apply("crop:ratio=0.3,normal=0.3,-0.8,0.52", vertices, faces)
    (found, rim), = sg.cut_planes(*cropped)
    assert _angle(found, normal) < 3 and len(rim) >= 12


def test_a_copy_that_repeats_its_vertices_per_triangle_shows_the_same_cut(blob):
    # As an STL file stores it: every triangle has three vertices of its own.
    vertices, faces = attacks.apply("crop:ratio=0.3,normal=1,0,0", *blob)
    unwelded = vertices[faces.reshape(-1)], np.arange(3 * len(faces)).reshape(-1, 3)
    (found, _), = sg.cut_planes(*unwelded)
    assert _angle(found, [1, 0, 0]) < 3


def test_the_cut_pieces_bring_a_copy_cut_between_the_stored_directions_nearer_its_original(blob):
    vertices, faces = blob
    stored = sg.encode(sg.describe(vertices, faces, SPEC))
    # The direction farthest from every stored one (of many tried): the worst case for parts.
    stored_directions = sg.sphere_directions(SPEC.directions)
    tried = sg.sphere_directions(2000)
    normal = tried[np.argmin((tried @ stored_directions.T).max(axis=1))]
    spec = "crop:ratio=0.3,normal=" + ",".join(f"{x:.6f}" for x in normal)
    cropped = attacks.apply(spec + "+similarity", vertices, faces, seed=5)
    query = sg.describe_query(*cropped, SPEC)
    assert len(query.cuts) > 10
    whole = float(sg.nearest_part_distances(query.whole, stored[None])[0])
    cut = float(sg.nearest_cut_distances(query.cuts, stored[None])[0])
    assert cut < 0.6 * whole
    distances = sg.query_distances(query, stored[None], SPEC)
    assert distances[0] <= min(cut, sg.refined_distance(query.whole, stored, SPEC)) + 1e-6


def test_a_copy_without_a_cut_is_queried_by_its_whole_surface_alone(blob):
    query = sg.describe_query(*attacks.apply("noise:0.003+similarity", *blob, seed=1), SPEC)
    assert query.cuts.shape == (0, SPEC.size)
    assert np.allclose(query.whole, sg.describe_suspect(*attacks.apply("noise:0.003+similarity", *blob, seed=1), SPEC))
    assert np.isinf(sg.nearest_cut_distances(query.cuts, sg.encode(sg.describe(*blob, SPEC))[None])).all()


def test_a_cut_whose_rim_has_more_vertices_than_the_plane_fit_uses_is_found():
    # An open tube, 25,000 vertices around each rim: the plane is fitted to a stride of them.
    count = 25_000
    angle = 2 * np.pi * np.arange(count) / count
    ring = np.stack([np.cos(angle), np.sin(angle), np.zeros(count)], axis=1)
    vertices = np.concatenate([ring, ring + [0, 0, 1.5]])
    i, j = np.arange(count), (np.arange(count) + 1) % count
    faces = np.concatenate([np.stack([i, j, i + count], axis=1), np.stack([j, j + count, i + count], axis=1)])
    planes = sg.cut_planes(vertices, faces)
    assert len(planes) == 2 and all(len(rim) == count for _, rim in planes)
    assert sorted(round(float(normal[2]), 9) for normal, _ in planes) == [-1.0, 1.0]


def test_a_cut_through_a_hole_of_the_original_is_still_found(blob):
    vertices, faces = blob
    normal = np.array([0.0, 0.6, 0.8])
    height = vertices @ normal
    level = np.quantile(height, 0.3)  # where crop:0.3 along this normal will cut
    # A hole in the original, straddling that level.
    centre = vertices[np.argmin(np.abs(height - level) + 10 * (vertices[:, 0] < 0))]
    near = np.linalg.norm(vertices - centre, axis=1) < 0.15 * np.linalg.norm(np.ptp(vertices, axis=0))
    holed = faces[~near[faces].any(axis=1)]
    cropped = attacks.apply("crop:ratio=0.3,normal=0,0.6,0.8", vertices, holed)
    (found, rim), = sg.cut_planes(*cropped)
    assert _angle(found, normal) < 3
    assert np.abs(rim @ normal - level).max() < 0.05 * np.linalg.norm(np.ptp(vertices, axis=0))


def test_a_large_index_scanned_by_threads_gives_the_serial_distances(monkeypatch):
    rng = np.random.default_rng(1)
    stored = rng.integers(0, 256, size=(80_000, 7, 12), dtype=np.uint8)  # 17 blocks: threads scan it
    query = rng.random(12).astype(np.float32)
    monkeypatch.setenv("MESHMARK_THREADS", "2")
    threaded = sg.nearest_part_distances(query, stored)
    monkeypatch.setenv("MESHMARK_THREADS", "1")
    serial = sg.nearest_part_distances(query, stored)
    assert np.array_equal(threaded, serial)
    brute = np.sqrt(((sg.decode(stored[:500]) - query) ** 2).sum(axis=-1)).min(axis=1)
    assert np.allclose(threaded[:500], brute, atol=1e-4)
