"""Tests of the attack registry and of each attack's promised behaviour."""
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from meshmark import attacks
from meshmark.errors import MeshmarkError, ParameterError

# One spec per attack and variant; remesh is kept short, it is the slow one.
SPECS = [
    "noise",
    "noise:0.002,distribution=gaussian,relative_to=max",
    "smooth",
    "taubin",
    "quantize",
    "similarity",
    "reorder",
    "subdivide:midpoint",
    "subdivide:loop",
    "subdivide:sqrt3",
    "simplify",
    "remesh:0.05,iterations=2",
    "crop",
    "crop:0.2,mode=region",
    "affine",
    "affine:singular_values=0.7,1.4,1,reflect=true",
    "meshlab_laplacian",
    "meshlab_twostep:1",
    "meshlab_taubin",
    "bilateral",
    "bilateral:iterations=1,radius=2,sigma_s=0.01",
    "meshlab_hc_laplacian",
    "meshlab_scale_laplacian",
    "meshlab_surface_preserving",
    "meshlab_depth:viewpoint=0,0,5",
    "isosurface:24",
    "poisson:6",
]


def sphere(subdivisions=3):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int64)


def load(path):
    mesh = trimesh.load(path, force="mesh", process=False, maintain_order=True)
    return np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int64)


def roughness(vertices):
    """Noise on a sphere: the spread of the vertex radii relative to their mean."""
    radii = np.linalg.norm(vertices, axis=1)
    return radii.std() / radii.mean()


def canonical_triangles(vertices, faces):
    """Sorted triangles as corner coordinates, each cyclically rotated to its smallest corner:
    independent of vertex and face numbering, but sensitive to winding."""
    corners = vertices[faces]  # (m, 3, 3)
    keys = [tuple(map(tuple, c)) for c in corners]
    rotated = [min(k[i:] + k[:i] for i in range(3)) for k in keys]
    return sorted(rotated)


def test_every_registered_attack_is_covered_by_the_specs():
    assert {attacks.parse(spec)[0][0] for spec in SPECS} == set(attacks.ATTACKS)


@pytest.mark.parametrize("spec", SPECS)
def test_attack_returns_valid_float64_mesh_without_touching_inputs(spec):
    vertices, faces = sphere()
    vertices.flags.writeable = False  # an in-place change would raise
    faces.flags.writeable = False
    before = vertices.copy(), faces.copy()
    new_vertices, new_faces = attacks.apply(spec, vertices, faces, seed=3)
    assert new_vertices.dtype == np.float64 and new_vertices.ndim == 2 and new_vertices.shape[1] == 3
    assert new_faces.dtype == np.int64 and new_faces.ndim == 2 and new_faces.shape[1] == 3
    assert len(new_faces) > 0
    assert new_faces.min() >= 0 and new_faces.max() < len(new_vertices)
    assert np.all(np.isfinite(new_vertices))
    assert np.array_equal(vertices, before[0]) and np.array_equal(faces, before[1])


@pytest.mark.parametrize("spec", SPECS)
def test_same_seed_gives_identical_results(spec):
    vertices, faces = sphere(2)
    first = attacks.apply(spec, vertices, faces, seed=11)
    second = attacks.apply(spec, vertices, faces, seed=11)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])


def test_different_seeds_give_different_noise():
    vertices, faces = sphere(2)
    assert not np.array_equal(
        attacks.apply("noise", vertices, faces, seed=1)[0], attacks.apply("noise", vertices, faces, seed=2)[0]
    )


@pytest.mark.parametrize("relative_to", ["mean", "max"])
def test_uniform_noise_reaches_but_never_exceeds_its_amplitude(relative_to):
    vertices, faces = sphere(4)
    vertices = vertices * [1.0, 2.0, 0.5] + 3.0  # off-centre and anisotropic, so mean != max
    amplitude = 0.003
    noisy, _ = attacks.noise(
        vertices, faces, rng=np.random.default_rng(0), amplitude=amplitude, relative_to=relative_to
    )
    distances = np.linalg.norm(vertices - vertices.mean(axis=0), axis=1)
    bound = amplitude * (distances.mean() if relative_to == "mean" else distances.max())
    largest = np.abs(noisy - vertices).max()
    assert largest <= bound
    assert largest > 0.99 * bound


def test_gaussian_noise_has_the_requested_standard_deviation():
    vertices, faces = sphere(4)
    noisy, _ = attacks.apply("noise:0.01,distribution=gaussian", vertices, faces)
    expected = 0.01 * np.linalg.norm(vertices - vertices.mean(axis=0), axis=1).mean()
    assert np.std(noisy - vertices) == pytest.approx(expected, rel=0.03)


@pytest.mark.parametrize("bits", [7, 9])
def test_quantize_leaves_at_most_two_to_the_bits_values_per_axis(bits):
    vertices, faces = sphere(5)  # 10242 vertices: far more than 2**bits distinct values
    quantized, _ = attacks.quantize(vertices, faces, rng=np.random.default_rng(0), bits=bits)
    for axis in range(3):
        assert len(np.unique(quantized[:, axis])) <= 2**bits
    step = np.ptp(vertices, axis=0) / (2**bits - 1)
    assert np.all(np.abs(quantized - vertices) <= step / 2 + 1e-12)


@settings(max_examples=30, deadline=None)
@given(
    points=st.lists(
        st.tuples(*[st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)] * 3),
        min_size=1,
        max_size=200,
    ),
    bits=st.integers(7, 16),
)
def test_quantize_keeps_the_bounding_box_and_the_level_count(points, bits):
    vertices = np.array(points, dtype=np.float64)
    no_faces = np.zeros((0, 3), np.int64)
    quantized, _ = attacks.quantize(vertices, no_faces, rng=np.random.default_rng(0), bits=bits)
    for axis in range(3):
        assert len(np.unique(quantized[:, axis])) <= 2**bits
    assert np.allclose(quantized.min(axis=0), vertices.min(axis=0))
    assert np.allclose(quantized.max(axis=0), vertices.max(axis=0))


@pytest.mark.parametrize(
    "spec", ["similarity", "similarity:angle=40,axis=1,2,3,scale=2.5,translation=1,-2,0.5"]
)
def test_similarity_preserves_pairwise_distance_ratios(spec):
    vertices, faces = sphere(2)
    moved, _ = attacks.apply(spec, vertices, faces, seed=5)
    pairs = np.random.default_rng(0).integers(0, len(vertices), size=(500, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    before = np.linalg.norm(vertices[pairs[:, 0]] - vertices[pairs[:, 1]], axis=1)
    after = np.linalg.norm(moved[pairs[:, 0]] - moved[pairs[:, 1]], axis=1)
    ratios = after / before
    assert np.allclose(ratios, ratios[0], rtol=1e-10)
    if "scale" in spec:
        assert ratios[0] == pytest.approx(2.5)


def test_similarity_with_given_parameters_is_exact():
    vertices = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    faces = np.array([[0, 1, 2]])
    moved, _ = attacks.similarity(
        vertices, faces, rng=np.random.default_rng(0),
        angle=90, axis=[0, 0, 1], scale=2, translation=[1, 1, 1],
    )
    assert np.allclose(moved, [[1, 3, 1], [-1, 1, 1], [1, 1, 3]])


def test_reorder_preserves_the_set_of_triangles():
    vertices, faces = sphere(2)
    shuffled, shuffled_faces = attacks.apply("reorder", vertices, faces, seed=4)
    assert not np.array_equal(shuffled, vertices)
    assert sorted(map(tuple, shuffled)) == sorted(map(tuple, vertices))
    assert canonical_triangles(shuffled, shuffled_faces) == canonical_triangles(vertices, faces)


def test_simplify_half_leaves_about_half_the_faces(shared_mesh):
    vertices, faces = load(shared_mesh("bunny_lowres.off"))
    _, simplified = attacks.apply("simplify:ratio=0.5", vertices, faces)
    assert len(simplified) / len(faces) == pytest.approx(0.5, abs=0.03)


@pytest.mark.parametrize("mode", ["plane", "region"])
def test_crop_removes_the_requested_share_of_vertices(mode):
    vertices, faces = sphere(4)
    cropped, cropped_faces = attacks.apply(f"crop:ratio=0.3,mode={mode}", vertices, faces, seed=2)
    assert 1 - len(cropped) / len(vertices) == pytest.approx(0.3, abs=0.02)
    assert np.array_equal(np.unique(cropped_faces), np.arange(len(cropped)))  # no unreferenced vertex


def test_crop_plane_with_given_normal_removes_the_lowest_side():
    vertices, faces = sphere(4)
    cropped, _ = attacks.crop(vertices, faces, rng=np.random.default_rng(0), ratio=0.5, normal=[0, 0, 1])
    assert cropped[:, 2].min() >= np.median(vertices[:, 2]) - 1e-12


def test_crop_region_removes_a_ball():
    vertices, faces = sphere(4)
    cropped, _ = attacks.crop(vertices, faces, rng=np.random.default_rng(0), ratio=0.3, mode="region")
    kept = np.isin(vertices.view([("", float)] * 3).ravel(), cropped.view([("", float)] * 3).ravel())
    removed, remaining = vertices[~kept], vertices[kept]
    # Some removed vertex is the centre: every removed vertex is nearer to it than any kept one.
    inner = np.linalg.norm(removed[:, None] - removed[None], axis=2).max(axis=1)
    outer = np.linalg.norm(removed[:, None] - remaining[None], axis=2).min(axis=1)
    assert np.any(inner <= outer)


@pytest.mark.parametrize("method, factor", [("midpoint", 4), ("loop", 4), ("sqrt3", 3)])
def test_subdivision_multiplies_the_faces(method, factor):
    vertices, faces = sphere(2)
    new_vertices, new_faces = attacks.apply(f"subdivide:{method}", vertices, faces)
    assert len(new_faces) == factor * len(faces)
    mesh = trimesh.Trimesh(new_vertices, new_faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.euler_number == 2


def test_sqrt3_twice_gives_nine_times_the_faces_and_keeps_open_boundaries():
    vertices, faces = attacks.apply("crop:0.3", *sphere(3), seed=0)
    new_vertices, new_faces = attacks.apply("subdivide:sqrt3,iterations=2", vertices, faces)
    assert len(new_faces) == 9 * len(faces)
    mesh = trimesh.Trimesh(new_vertices, new_faces, process=False)
    assert mesh.is_winding_consistent and np.all(mesh.area_faces > 0)


def test_midpoint_subdivision_accepts_a_non_manifold_mesh():
    # Three triangles on one edge: MeshLab's filter refuses this mesh.
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], dtype=float)
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    _, new_faces = attacks.apply("subdivide:midpoint", vertices, faces)
    assert len(new_faces) == 12
    assert len(attacks.apply("subdivide:sqrt3", vertices, faces)[1]) == 9
    with pytest.raises(MeshmarkError, match="manifold"):  # Loop is MeshLab's, which refuses
        attacks.apply("subdivide:loop", vertices, faces)


@pytest.mark.parametrize("spec, most", [("smooth:10", 0.85), ("smooth:30", 0.6), ("taubin:10", 0.6)])
def test_smoothing_reduces_roughness(spec, most):
    vertices, faces = attacks.apply("noise:0.01", *sphere(3), seed=0)
    smoothed, _ = attacks.apply(spec, vertices, faces)
    assert roughness(smoothed) < most * roughness(vertices)


def test_taubin_shrinks_less_than_laplacian_smoothing():
    vertices, faces = sphere(3)
    laplacian, _ = attacks.apply("smooth:iterations=50,lam=0.5", vertices, faces)
    taubin, _ = attacks.apply("taubin:50", vertices, faces)
    radius = lambda v: np.linalg.norm(v, axis=1).mean()  # noqa: E731
    assert abs(1 - radius(taubin)) < abs(1 - radius(laplacian))


def test_parse_reads_chains_positional_values_and_vectors():
    assert attacks.parse("simplify:ratio=0.5+noise:amplitude=0.003") == [
        ("simplify", {"ratio": 0.5}),
        ("noise", {"amplitude": 0.003}),
    ]
    assert attacks.parse("noise:0.003") == [("noise", {"amplitude": 0.003})]
    assert attacks.parse("smooth:10") == [("smooth", {"iterations": 10})]
    assert attacks.parse("reorder + subdivide:sqrt3") == [("reorder", {}), ("subdivide", {"method": "sqrt3"})]
    assert attacks.parse("similarity:axis=0,0,1,angle=30") == [
        ("similarity", {"axis": [0, 0, 1], "angle": 30})
    ]
    assert attacks.parse("noise:1e+3,distribution=gaussian") == [
        ("noise", {"amplitude": 1000.0, "distribution": "gaussian"})
    ]
    assert attacks.parse("simplify:0.5,preserve_topology=false") == [
        ("simplify", {"ratio": 0.5, "preserve_topology": False})
    ]


def test_chain_applies_its_steps_in_order():
    vertices, faces = sphere(3)
    spec = "simplify:ratio=0.5+noise:amplitude=0.003"
    chained, chained_faces = attacks.apply(spec, vertices, faces, seed=7)
    simplified, simplified_faces = attacks.apply("simplify:ratio=0.5", vertices, faces)
    assert np.array_equal(chained_faces, simplified_faces)
    bound = 0.003 * np.linalg.norm(simplified - simplified.mean(axis=0), axis=1).mean()
    assert 0 < np.abs(chained - simplified).max() <= bound
    # Parsed steps are accepted too.
    again = attacks.apply(attacks.parse(spec), vertices, faces, seed=7)
    assert np.array_equal(again[0], chained)


def test_registry_lookup_and_defaults():
    attack = attacks.get("smooth")
    assert attack.params == {"iterations": 10, "lam": 0.03}
    assert attack.main == "iterations" and attack.summary
    vertices, faces = sphere(2)
    direct = attacks.smooth(vertices, faces, rng=np.random.default_rng(0))  # registered defaults apply
    assert np.array_equal(direct[0], attack(vertices, faces)[0])


@pytest.mark.parametrize(
    "spec, words",
    [
        ("blur", ["unknown attack", "noise", "smooth"]),
        ("noise:strength=1", ["unknown parameter", "amplitude"]),
        ("noise:amplitude=2", ["amplitude", "[0, 1]"]),
        ("noise:distribution=pink", ["distribution", "uniform", "gaussian"]),
        ("quantize:6", ["bits", "[7, 16]"]),
        ("quantize:8.5", ["bits", "integer"]),
        ("smooth:-1", ["iterations", "[0, 10000]"]),
        ("simplify:0.99", ["ratio", "[0, 0.95]"]),
        ("simplify:preserve_boundary=maybe", ["preserve_boundary", "true or false"]),
        ("crop:ratio=0.3,mode=region,normal=0,0,1", ["normal", "plane"]),
        ("similarity:scale=0", ["scale", "(0, 1000]"]),
        ("similarity:axis=0,0,0", ["axis", "non-zero"]),
        ("subdivide:butterfly", ["method", "sqrt3"]),
        ("remesh:0", ["edge_length", "[0.001, 0.5]"]),
        ("reorder:1", ["takes no parameters"]),
        ("bilateral:radius=0", ["radius", "(0, 10]"]),
        ("bilateral:iterations=1.5", ["iterations", "integer"]),
        ("noise:amplitude=0.1,amplitude=0.2", ["twice"]),
        ("", ["non-empty"]),
    ],
)
def test_bad_names_and_parameters_raise_parameter_error(spec, words):
    vertices, faces = sphere(1)
    with pytest.raises(ParameterError) as raised:
        attacks.apply(spec, vertices, faces)
    assert isinstance(raised.value, ValueError)
    for word in words:
        assert word in str(raised.value)


def test_bad_mesh_arrays_raise_parameter_error():
    vertices, faces = sphere(1)
    with pytest.raises(ParameterError, match="face indices"):
        attacks.apply("noise", vertices, faces + len(vertices))
    with pytest.raises(ParameterError, match="shape"):
        attacks.apply("noise", vertices[:, :2], faces)


def test_attacks_run_on_a_real_mesh(shared_mesh):
    vertices, faces = load(shared_mesh("bunny_lowres.off"))
    for spec in SPECS:
        new_vertices, new_faces = attacks.apply(spec, vertices, faces, seed=1)
        assert new_faces.min() >= 0 and new_faces.max() < len(new_vertices), spec


def test_affine_is_the_map_its_singular_values_and_reflection_say():
    vertices, faces = sphere(2)
    moved, moved_faces = attacks.apply("affine:singular_values=0.7,1.4,1,translation=1,2,3", vertices, faces, seed=5)
    matrix, *_ = np.linalg.lstsq(np.hstack([vertices, np.ones((len(vertices), 1))]), moved, rcond=None)
    assert np.allclose(np.linalg.svd(matrix[:3].T, compute_uv=False), [1.4, 1.0, 0.7])
    assert np.allclose(matrix[3], [1, 2, 3]) and np.array_equal(moved_faces, faces)
    mirrored, mirrored_faces = attacks.apply("affine:reflect=true", vertices, faces, seed=5)
    matrix, *_ = np.linalg.lstsq(np.hstack([vertices, np.ones((len(vertices), 1))]), mirrored, rcond=None)
    assert np.linalg.det(matrix[:3]) < 0
    # Faces keep facing outwards: the volume stays positive.
    assert trimesh.Trimesh(mirrored, mirrored_faces, process=False).volume > 0


@pytest.mark.parametrize("spec", ["meshlab_laplacian:10", "meshlab_taubin", "meshlab_hc_laplacian:3",
                                  "meshlab_scale_laplacian"])
def test_meshlab_laplacian_like_smoothers_reduce_roughness_and_keep_connectivity(spec):
    vertices, faces = sphere(4)
    noisy, _ = attacks.apply("noise:0.01", vertices, faces, seed=1)
    smoothed, smoothed_faces = attacks.apply(spec, noisy, faces)
    assert np.array_equal(smoothed_faces, faces)
    assert roughness(smoothed) < 0.7 * roughness(noisy)


def test_meshlab_two_step_smoothing_keeps_the_faces_of_a_box_flat_where_laplacian_rounds_them():
    """Feature-preserving: the noisy faces of a box get flatter, its 90 degree edges are kept,
    while the Laplacian rounds them off; connectivity and unreferenced vertices are kept."""
    box = trimesh.creation.box()
    for _ in range(4):
        box = box.subdivide()
    vertices = np.vstack([box.vertices, [[5.0, 5.0, 5.0]]])  # unreferenced: MeshLab needs it taken out
    faces = np.array(box.faces, dtype=np.int64)
    noisy, _ = attacks.apply("noise:0.01", vertices, faces, seed=2)
    noisy[-1] = vertices[-1]

    def off_the_planes(v):  # mean distance to the nearest face plane of the box
        return np.abs(np.abs(v[:-1]) - 0.5).min(axis=1).mean()

    smoothed, smoothed_faces = attacks.apply("meshlab_twostep:1", noisy, faces)
    assert np.array_equal(smoothed_faces, faces) and np.array_equal(smoothed[-1], vertices[-1])
    assert off_the_planes(smoothed) < 0.7 * off_the_planes(noisy)
    assert off_the_planes(attacks.apply("meshlab_laplacian:10", noisy, faces)[0]) > off_the_planes(noisy)


def test_bilateral_denoising_flattens_the_noisy_faces_of_a_box_and_keeps_its_edges():
    """Feature-preserving: the noise on the faces of a box goes down, its 90 degree edges stay
    sharp (Laplacian smoothing of the same strength rounds them), the connectivity is kept."""
    box = trimesh.creation.box()
    for _ in range(4):
        box = box.subdivide()
    vertices, faces = np.array(box.vertices, dtype=np.float64), np.array(box.faces, dtype=np.int64)
    noisy, _ = attacks.apply("noise:0.005", vertices, faces, seed=3)

    def off_the_planes(v):  # mean distance to the nearest face plane of the box
        return np.abs(np.abs(v) - 0.5).min(axis=1).mean()

    def corner_pull(v):  # how far the 8 corners moved inwards
        corner = np.abs(vertices).min(axis=1) > 0.49
        return np.mean(np.linalg.norm(vertices[corner] - v[corner], axis=1))

    denoised, denoised_faces = attacks.apply("bilateral:iterations=3", noisy, faces)
    assert np.array_equal(denoised_faces, faces)
    assert off_the_planes(denoised) < 0.7 * off_the_planes(noisy)
    laplacian, _ = attacks.apply("smooth:iterations=10,lam=0.5", noisy, faces)
    assert corner_pull(denoised) < 0.5 * corner_pull(laplacian)


def test_meshlab_hc_laplacian_is_not_the_plain_laplacian():
    """HC corrects each uniform step towards the previous positions: another operator (on a unit
    sphere both shrink by about 1 % a step, measured, but the moves differ)."""
    vertices, faces = sphere(3)
    noisy, _ = attacks.apply("noise:0.01", vertices, faces, seed=3)
    hc = attacks.apply("meshlab_hc_laplacian", noisy, faces)[0] - noisy
    plain = attacks.apply("meshlab_laplacian:1,cotangent=false", noisy, faces)[0] - noisy
    assert np.linalg.norm(hc - plain) > 0.1 * np.linalg.norm(plain)


def test_meshlab_hc_laplacian_runs_the_filter_as_often_as_asked():
    vertices, faces = sphere(3)
    noisy, _ = attacks.apply("noise:0.01", vertices, faces, seed=3)
    once = attacks.apply("meshlab_hc_laplacian", noisy, faces)[0]
    twice = attacks.apply("meshlab_hc_laplacian:2", noisy, faces)[0]
    assert np.allclose(attacks.apply("meshlab_hc_laplacian", once, faces)[0], twice)
    assert not np.allclose(once, twice)


def test_meshlab_surface_preserving_laplacian_moves_more_with_a_larger_angle():
    """Feature-preserving: at MeshLab's 0.5 degrees a noisy sphere's vertices mostly stay, at
    30 degrees they are smoothed; the connectivity and unreferenced vertices are kept."""
    vertices, faces = sphere(4)
    vertices = np.vstack([vertices, [[5.0, 5.0, 5.0]]])  # unreferenced
    noisy, _ = attacks.apply("noise:0.01", vertices, faces, seed=1)
    noisy[-1] = vertices[-1]
    small, small_faces = attacks.apply("meshlab_surface_preserving", noisy, faces)
    large, _ = attacks.apply("meshlab_surface_preserving:iterations=3,angle=30", noisy, faces)
    assert np.array_equal(small_faces, faces) and np.array_equal(small[-1], vertices[-1])
    assert np.abs(large - noisy).sum() > 3 * np.abs(small - noisy).sum()
    assert roughness(large[:-1]) < 0.7 * roughness(noisy[:-1])


def test_meshlab_depth_smoothing_moves_vertices_only_along_the_lines_of_sight():
    vertices, faces = sphere(4)
    noisy, _ = attacks.apply("noise:0.01", vertices, faces, seed=1)
    viewpoint = np.array([0.0, 0.0, 5.0])
    smoothed, smoothed_faces = attacks.apply("meshlab_depth:viewpoint=0,0,5", noisy, faces)
    assert np.array_equal(smoothed_faces, faces)
    moves, sight = smoothed - noisy, noisy - viewpoint
    sight /= np.linalg.norm(sight, axis=1, keepdims=True)
    assert np.linalg.norm(moves, axis=1).max() > 1e-3
    assert np.linalg.norm(np.cross(moves, sight), axis=1).max() < 1e-6 * max(1.0, np.abs(moves).max())
    assert roughness(smoothed) < roughness(noisy)


@pytest.mark.parametrize("spec, tolerance", [("isosurface:32", 0.01), ("poisson:7", 0.01)])
def test_function_space_reextraction_gives_a_new_mesh_on_the_same_surface(spec, tolerance):
    vertices, faces = sphere(4)
    new_vertices, new_faces = attacks.apply(spec, vertices, faces)
    assert len(new_vertices) != len(vertices)
    radii = np.linalg.norm(new_vertices, axis=1)
    assert np.abs(radii - 1).max() < tolerance * 3 and np.abs(radii - 1).mean() < tolerance
    assert trimesh.Trimesh(new_vertices, new_faces, process=False).volume > 0  # outward faces


def test_isosurface_of_a_closed_mesh_is_closed():
    vertices, faces = sphere(3)
    new_vertices, new_faces = attacks.apply("isosurface:20", vertices, faces)
    mesh = trimesh.Trimesh(new_vertices, new_faces, process=False)
    assert len(mesh.edges_unique) * 2 == len(mesh.edges)  # every edge in exactly two faces


def test_quantize_leaves_an_axis_too_thin_for_a_finite_step_as_it_is():
    vertices = np.array([[0.0, 0, 0], [5e-324, 0, 1.0], [0, 1, 0.5]])
    quantized, _ = attacks.quantize(vertices, np.zeros((0, 3), np.int64), rng=np.random.default_rng(0), bits=8)
    assert np.all(np.isfinite(quantized)) and np.array_equal(quantized[:, 0], vertices[:, 0])
