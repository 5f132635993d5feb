"""Tests of the distortion metrics against cases with known answers."""
import math
import time

import numpy as np
import pytest
import trimesh

from meshmark import attacks, metrics
from meshmark.errors import ParameterError


def sphere(subdivisions=3):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int64)


def grid(size=20):
    """A flat unit square in z = 0, split into 2 * size**2 triangles."""
    x, y = np.meshgrid(np.linspace(0, 1, size + 1), np.linspace(0, 1, size + 1))
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    corner = (np.arange(size)[:, None] * (size + 1) + np.arange(size)).ravel()
    above = corner + size + 1
    faces = np.concatenate(
        [np.column_stack([corner, corner + 1, above + 1]), np.column_stack([corner, above + 1, above])]
    )
    return vertices, faces


def diagonal(vertices):
    return np.linalg.norm(np.ptp(vertices, axis=0))


def load(path):
    mesh = trimesh.load(path, force="mesh", process=False, maintain_order=True)
    return np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int64)


def test_identical_meshes_give_zero():
    vertices, faces = sphere()
    assert metrics.vertex_rmse(vertices, vertices) == 0
    assert metrics.hausdorff(vertices, faces, vertices.copy(), faces.copy()) == 0
    assert metrics.mrms(vertices, faces, vertices, faces) == 0
    assert metrics.psnr(vertices, vertices) == math.inf
    expected = {"rms": 0, "mrms": 0, "hausdorff": 0, "psnr": math.inf}
    assert metrics.distortion(vertices, faces, vertices, faces) == expected


def test_same_surface_with_other_triangulation_is_near_zero():
    vertices, faces = sphere(2)
    reordered = attacks.apply("reorder", vertices, faces, seed=1)
    assert metrics.hausdorff(vertices, faces, *reordered) < 1e-9
    assert metrics.mrms(vertices, faces, *reordered) < 1e-9


@pytest.mark.parametrize("offset", [1e-4, 1e-2])
def test_plane_offset_gives_offset_over_diagonal(offset):
    vertices, faces = grid()
    moved = vertices + [0, 0, offset]
    diagonal = math.sqrt(2)  # of the original, flat square
    assert metrics.mrms(vertices, faces, moved, faces) == pytest.approx(offset / diagonal, rel=1e-6)
    assert metrics.hausdorff(vertices, faces, moved, faces) == pytest.approx(offset / diagonal, rel=1e-6)


def test_vertex_rmse_is_exact_on_a_known_displacement():
    vertices, _ = sphere(2)
    displacement = np.zeros_like(vertices)
    displacement[::2] = [3e-3, 4e-3, 0]  # length 5e-3 on half of the vertices
    expected = math.sqrt(len(displacement[::2]) * 25e-6 / len(vertices)) / diagonal(vertices)
    assert metrics.vertex_rmse(vertices, vertices + displacement) == pytest.approx(expected, rel=1e-12)


def test_psnr_is_twenty_log_of_diagonal_over_rmse():
    vertices, _ = sphere(2)
    moved = vertices + np.random.default_rng(0).normal(scale=1e-3, size=vertices.shape)
    diag = np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))
    rmse = np.sqrt(np.mean(np.sum((moved - vertices) ** 2, axis=1)))
    assert metrics.psnr(vertices, moved) == pytest.approx(20 * np.log10(diag / rmse), rel=1e-12)
    rmse_relative = metrics.vertex_rmse(vertices, moved)
    assert metrics.psnr(vertices, moved) == pytest.approx(-20 * np.log10(rmse_relative))


def test_scaled_sphere_distance_matches_the_radius_change():
    vertices, faces = sphere(4)
    grown = vertices * 1.01
    # Between the two polyhedra the gap is 0.01 times the local radius, at most 0.01.
    expected = 0.01 / diagonal(vertices)
    assert metrics.hausdorff(vertices, faces, grown, faces) == pytest.approx(expected, rel=0.02)
    assert metrics.mrms(vertices, faces, grown, faces) == pytest.approx(expected, rel=0.02)


def test_hausdorff_is_symmetric_and_sees_a_missing_part():
    vertices, faces = sphere(3)
    cropped = attacks.apply("crop:ratio=0.3,normal=0,0,1", vertices, faces)
    # From the cropped part to the whole sphere every distance is 0; the other way it is not.
    forward = metrics.hausdorff(vertices, faces, *cropped)
    backward = metrics.hausdorff(*cropped, vertices, faces)
    assert forward > 0.1
    # Both directions find the same largest gap; each divides it by its first mesh's diagonal.
    assert forward * diagonal(vertices) == pytest.approx(backward * diagonal(cropped[0]), rel=0.05)
    assert metrics.mrms(vertices, faces, *cropped) > 0.01


def test_hausdorff_is_at_least_mrms():
    vertices, faces = sphere(3)
    noisy = attacks.apply("noise:0.002", vertices, faces)
    assert metrics.hausdorff(vertices, faces, *noisy) >= metrics.mrms(vertices, faces, *noisy) > 0


def test_distortion_reports_all_keys_and_none_for_other_vertex_counts():
    vertices, faces = sphere(3)
    noisy = attacks.apply("noise:0.001", vertices, faces)
    result = metrics.distortion(vertices, faces, *noisy, samples=20_000)
    assert set(result) == {"rms", "mrms", "hausdorff", "psnr"}
    assert result["rms"] == metrics.vertex_rmse(vertices, noisy[0])
    assert result["mrms"] == metrics.mrms(vertices, faces, *noisy, samples=20_000)
    assert result["hausdorff"] == metrics.hausdorff(vertices, faces, *noisy, samples=20_000)
    simplified = attacks.apply("simplify:0.5", vertices, faces)
    other = metrics.distortion(vertices, faces, *simplified)
    assert other["rms"] is None and other["psnr"] is None and other["mrms"] > 0


def test_surface_metrics_are_deterministic_for_a_seed():
    vertices, faces = sphere(3)
    simplified = attacks.apply("simplify:0.7", vertices, faces)
    first = metrics.distortion(vertices, faces, *simplified, seed=3)
    assert metrics.distortion(vertices, faces, *simplified, seed=3) == first
    other_seed = metrics.distortion(vertices, faces, *simplified, seed=4)
    assert other_seed["mrms"] == pytest.approx(first["mrms"], rel=0.05)


def test_metrics_are_relative_to_the_original_diagonal():
    vertices, faces = sphere(3)
    noisy = attacks.apply("noise:0.001", vertices, faces)[0]
    # Scaling both meshes leaves every relative metric unchanged.
    rmse = metrics.vertex_rmse(vertices, noisy)
    assert metrics.vertex_rmse(10 * vertices, 10 * noisy) == pytest.approx(rmse)
    assert metrics.mrms(10 * vertices, faces, 10 * noisy, faces) == pytest.approx(
        metrics.mrms(vertices, faces, noisy, faces), rel=1e-6
    )


def test_bad_inputs_raise_parameter_error():
    vertices, faces = sphere(1)
    with pytest.raises(ParameterError, match="same vertex count"):
        metrics.vertex_rmse(vertices, vertices[:-1])
    with pytest.raises(ParameterError, match="zero bounding-box diagonal"):
        metrics.psnr(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ParameterError, match="indices"):
        metrics.hausdorff(vertices, faces + 1000, vertices, faces)
    with pytest.raises(ParameterError, match="samples"):
        metrics.mrms(vertices, faces, vertices + 1, faces, samples=-1)


def test_watermark_sized_noise_on_a_real_mesh_is_measured_quickly(shared_mesh):
    vertices, faces = load(shared_mesh("bunny_lowres.off"))
    noisy = attacks.apply("noise:0.0005", vertices, faces)
    start = time.perf_counter()
    result = metrics.distortion(vertices, faces, *noisy)
    assert time.perf_counter() - start < 2.0
    # Uniform noise of half-width a*r per axis moves a vertex by a*r on average (RMS);
    # the surface moves less, since only the normal component counts.
    mean_distance = np.linalg.norm(vertices - vertices.mean(axis=0), axis=1).mean()
    assert result["rms"] == pytest.approx(0.0005 * mean_distance / diagonal(vertices), rel=0.05)
    assert 0 < result["mrms"] < result["rms"] < result["hausdorff"]
    assert result["psnr"] == pytest.approx(-20 * np.log10(result["rms"]))


def test_one_huge_polygon_is_not_measured_instead_of_exhausting_memory():
    """Regression: one OBJ polygon of N corners, fanned, filled MeshLab's face grid quadratically
    (N = 10^5: 17 GB, 4 minutes; 2 x 10^5: std::bad_alloc). Now refused at once, in O(N)."""
    from meshmark.metrics import Unmeasurable, grid_entries

    n = 200_000
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    vertices = np.column_stack([np.cos(t), np.sin(t), 0.1 * np.sin(7 * t)])
    faces = np.column_stack([np.zeros(n - 2, int), np.arange(1, n - 1), np.arange(2, n)])
    started = time.perf_counter()
    with pytest.raises(Unmeasurable, match="long thin faces"):
        metrics.distortion(vertices, faces, vertices * 1.0001, faces)
    assert time.perf_counter() - started < 5
    from meshmark.demo import demo_mesh

    ordinary_v, ordinary_f = demo_mesh(subdivisions=4)
    assert grid_entries(ordinary_v, ordinary_f) < 6 * len(ordinary_f)  # ordinary meshes: 2 to 6 per face


def _used(vertices, faces):
    """The mesh without vertices no face uses (MeshLab would sample those as points too)."""
    used = np.unique(faces)
    index = np.full(len(vertices), -1)
    index[used] = np.arange(len(used))
    return vertices[used], index[faces]


def _meshlab_dense(va, fa, vb, fb, samples=1_000_000):
    """MRMS and Hausdorff from MeshLab's own sampling (get_hausdorff_distance): the RMS over
    `samples` area-uniform points of each surface, the maximum over those and every vertex."""
    import pymeshlab

    (va, fa), (vb, fb) = _used(va, fa), _used(vb, fb)
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(va, fa))
    meshset.add_mesh(pymeshlab.Mesh(vb, fb))
    rms, largest = [], []
    for sampled, target in ((0, 1), (1, 0)):
        reach = pymeshlab.PercentageValue(10)
        faces = meshset.get_hausdorff_distance(sampledmesh=sampled, targetmesh=target, samplevert=False,
                                               sampleface=True, samplenum=samples, maxdist=reach)
        vertices = meshset.get_hausdorff_distance(sampledmesh=sampled, targetmesh=target, samplevert=True,
                                                  sampleface=False, samplenum=len(va), maxdist=reach)
        rms.append(faces["RMS"])
        largest.append(max(faces["max"], vertices["max"]))
    return max(rms) / diagonal(va), max(largest) / diagonal(va)


@pytest.mark.parametrize("name", ["bunny.obj", "horse.ply", "venus_head.stl", "dragon.obj", "dragon_10k.obj",
                                  "fandisk.obj", "spot.obj", "teapot.obj", "bunny_lowres.off"])
def test_embedding_distortion_agrees_with_meshlab_dense_sampling(shared_mesh, name):
    """What embed reports (metrics.moved_distortion, from the shared faces and the moves) is
    within 2 % of MeshLab's sampling of 10^6 points per surface plus every vertex."""
    import meshmark
    from meshmark import io

    mesh = io.load_mesh(shared_mesh(name))
    marked = meshmark.embed(mesh, "metrics test")
    assert "surface_method" not in marked.distortion
    expected_mrms, expected_hausdorff = _meshlab_dense(mesh.vertices, mesh.faces, marked.vertices, mesh.faces)
    assert marked.distortion["mrms"] == pytest.approx(expected_mrms, rel=0.02)
    assert marked.distortion["hausdorff"] == pytest.approx(expected_hausdorff, rel=0.02)


def test_moved_distortion_matches_known_answers_and_falls_back_beyond_the_fans():
    vertices, faces = grid()
    moved = vertices + [0, 0, 1e-4]
    result = metrics.moved_distortion(vertices, moved, faces)
    assert result["surface_method"] == "fan"
    assert result["mrms"] == pytest.approx(1e-4 / math.sqrt(2), rel=1e-9)
    assert result["hausdorff"] == pytest.approx(1e-4 / math.sqrt(2), rel=1e-9)
    # A sphere scaled: every point moves by the radius change (less the chord's sag).
    sphere_v, sphere_f = sphere(4)
    scaled = metrics.moved_distortion(sphere_v, sphere_v * 1.001, sphere_f)
    assert scaled["hausdorff"] == pytest.approx(0.001 / diagonal(sphere_v), rel=1e-6)
    assert scaled["mrms"] == pytest.approx(0.001 / diagonal(sphere_v), rel=1e-3)
    # Moves beyond the fans' size: the nearest point is elsewhere, so the sampled metric is used.
    far = metrics.moved_distortion(vertices, vertices + [0.2, 0, 0], faces)
    assert far["surface_method"] == "sampled"
    assert far["hausdorff"] == pytest.approx(metrics.hausdorff(vertices, faces, vertices + [0.2, 0, 0], faces))
    assert metrics.moved_distortion(vertices, vertices.copy(), faces)["mrms"] == 0
