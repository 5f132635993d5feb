"""Smoothing cancellation: a smoothed copy of a watermarked mesh still decodes, an unsmoothed
suspect is left exactly as it is, and an unmarked smoothed copy is still not detected."""
import numpy as np
import pytest
import trimesh

import meshmark
from meshmark import attacks
from meshmark.smoothing import cancel_along_rays, cancel_smoothing, cotangent, umbrella

KEY = "smoothing tests key"


@pytest.fixture(scope="module")
def bumpy():
    """A 10,242-vertex sphere with relief at several scales, like a scanned object."""
    sphere = trimesh.creation.icosphere(subdivisions=5)
    v = sphere.vertices
    rng = np.random.default_rng(3)
    relief = 0.08 * np.sin(5 * v[:, 0]) * np.cos(4 * v[:, 1]) + 0.004 * rng.standard_normal(len(v))
    return v * (1 + relief)[:, None], np.asarray(sphere.faces)


@pytest.fixture(scope="module")
def marked(bumpy):
    return meshmark.embed(bumpy, KEY, bits=16)


def test_walks_average_neighbours_and_keep_constants(bumpy):
    vertices, faces = bumpy
    for walk in (umbrella(len(vertices), faces), cotangent(vertices, faces)):
        assert np.allclose(walk @ np.ones(len(vertices)), 1.0)
        assert walk.min() >= 0.0


@pytest.mark.parametrize("spec", ["smooth:iterations=50,lam=0.03", "taubin:iterations=10"])
def test_a_smoothed_watermarked_copy_decodes(bumpy, marked, spec):
    vertices, faces = attacks.apply(spec, marked.vertices, bumpy[1])
    report = meshmark.detect((vertices, faces), bumpy, KEY, record=marked.record)
    assert report.detected and report.ber <= 0.05
    assert report.evidence["smoothing_cancelled"]["vertices"] > 0.5


@pytest.mark.parametrize("spec", ["none", "noise:amplitude=0.005", "quantize:bits=8"])
def test_an_unsmoothed_suspect_is_left_exactly_as_it_is(bumpy, marked, spec):
    vertices = marked.vertices if spec == "none" else attacks.apply(spec, marked.vertices, bumpy[1])[0]
    result = cancel_smoothing(vertices, bumpy[0], bumpy[1])
    assert not result.applied and result.vertices is vertices or np.array_equal(result.vertices, vertices)


def test_an_exact_copy_of_the_original_is_untouched(bumpy):
    result = cancel_smoothing(bumpy[0].copy(), bumpy[0], bumpy[1])
    assert not result.applied and np.array_equal(result.vertices, bumpy[0])


def test_a_smoothed_unmarked_copy_is_not_detected(bumpy, marked):
    vertices, faces = attacks.apply("smooth:iterations=50,lam=0.03", bumpy[0], bumpy[1])
    report = meshmark.detect((vertices, faces), bumpy, KEY, record=marked.record)
    assert not report.detected


def test_a_smoothed_copy_with_the_wrong_key_is_not_detected(bumpy, marked):
    vertices, faces = attacks.apply("smooth:iterations=50,lam=0.03", marked.vertices, bumpy[1])
    report = meshmark.detect((vertices, faces), bumpy, "another key", record=marked.record)
    assert not report.detected


def test_a_copy_smoothed_with_its_seams_open_still_decodes(bumpy):
    # Game assets duplicate vertices along UV seams; a smoothing of the file's mesh pulls the two
    # sides of a seam apart, which the welded mesh the mark lives on cannot express.
    vertices, faces = bumpy
    quadrant = np.all((vertices[faces][:, :, 0] > 0) & (vertices[faces][:, :, 1] > 0), axis=1)
    copies = np.unique(faces[quadrant])
    remap = np.arange(len(vertices))
    remap[copies] = len(vertices) + np.arange(len(copies))
    seamed_faces = faces.copy()
    seamed_faces[quadrant] = remap[faces[quadrant]]
    seamed = (np.concatenate([vertices, vertices[copies]]), seamed_faces)
    marked = meshmark.embed(seamed, KEY, bits=16)
    assert marked.info["welded_vertices"] == len(vertices)
    smoothed = attacks.apply("taubin:iterations=10", marked.vertices, seamed_faces)
    report = meshmark.detect(smoothed, seamed, KEY, record=marked.record)
    assert report.detected and report.ber <= 0.05
    assert report.evidence["smoothing_cancelled"]["file vertices"] > 0.5


def test_the_reweighted_fit_follows_the_quiet_parts_that_a_strong_local_change_spoils(bumpy):
    """A smoothing the family spans, plus a much larger change on one cap that it does not: the
    first fit bends towards the cap; the reweighted one leaves far less on the rest."""
    vertices, faces = bumpy
    walk = umbrella(len(vertices), faces)
    smoothed = vertices.copy()
    for _ in range(20):
        smoothed = smoothed + 0.1 * (walk @ smoothed - smoothed)
    cap = vertices[:, 2] > 0.8
    smoothed[cap] += 0.05 * np.sin(40 * vertices[cap, :1]) * vertices[cap]
    quiet = vertices[:, 2] < 0.6
    left = {}
    for reweight in (False, True):
        fit = cancel_smoothing(smoothed, vertices, faces, reweight=reweight)
        assert fit.applied
        left[reweight] = np.sqrt(np.mean(np.sum((fit.vertices - vertices)[quiet] ** 2, axis=1)))
    assert left[True] < 0.5 * left[False]


def test_the_reweighted_fit_along_rays_follows_the_quiet_parts_too(bumpy):
    vertices, faces = bumpy
    walk = umbrella(len(vertices), faces)
    smoothed = vertices.copy()
    for _ in range(20):
        smoothed = smoothed + 0.1 * (walk @ smoothed - smoothed)
    centre = vertices.mean(axis=0)
    rays = (vertices - centre) / np.linalg.norm(vertices - centre, axis=1)[:, None]
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    along = normals / np.einsum("ij,ij->i", rays, normals)[:, None]
    deviation = np.einsum("ij,ij->i", smoothed - vertices, along)
    cap = vertices[:, 2] > 0.8
    deviation[cap] += 0.05 * np.sin(40 * vertices[cap, 0])
    quiet = vertices[:, 2] < 0.6
    known = np.abs(np.einsum("ij,ij->i", rays, normals)) > 0.25
    left = {}
    for reweight in (False, True):
        fit = cancel_along_rays(deviation, known, vertices, faces, rays, normals, reweight=reweight)
        assert fit.applied
        left[reweight] = np.sqrt(np.mean(fit.deviation[quiet & known] ** 2))
    assert left[True] < 0.5 * left[False]


def test_lazy_walks_are_the_lazy_umbrella_and_cotangent_operators_bit_for_bit(bumpy):
    from meshmark.smoothing import _lazy, lazy_walks

    vertices, faces = bumpy
    # Isolated vertices, a degenerate face and an edge of three faces as well.
    extra = len(vertices)
    vertices = np.vstack([vertices, np.random.default_rng(0).normal(size=(5, 3))])
    faces = np.vstack([faces, [[extra, extra, extra + 1], [0, 1, extra + 2], [0, 1, extra + 3]]])
    for built, expected in zip(lazy_walks(vertices, faces),
                               (_lazy(umbrella(len(vertices), faces)), _lazy(cotangent(vertices, faces)))):
        expected.sort_indices()
        assert np.array_equal(built.indptr, expected.indptr)
        assert np.array_equal(built.indices, expected.indices)
        assert np.array_equal(built.data, expected.data)


def _ray_fields_case(bumpy, stride):
    """The walks, rays, normals and rows of a ray-fields test, and the fields it must give: each
    smoothing's change turned into its along-ray field on every ``stride``-th vertex."""
    from meshmark.smoothing import _along, _smoothings, lazy_walks

    vertices, faces = bumpy
    walks = lazy_walks(vertices, faces)
    rays = vertices / np.linalg.norm(vertices, axis=1)[:, None]
    normals = rays + 0.1 * np.sin(vertices)
    rows = np.arange(0, len(vertices), stride)
    along = _along(rays[rows], normals[rows])
    expected = np.array([np.einsum("ij,ij->i", change[rows], along) for change in _smoothings(walks, vertices)])
    return vertices, walks, rays, normals, rows, expected


def test_ray_fields_are_the_fields_of_the_smoothings_and_go_on_after_a_stop(bumpy):
    import threading

    from meshmark.smoothing import POWERS, ray_fields

    vertices, walks, rays, normals, rows, expected = _ray_fields_case(bumpy, 3)
    assert np.array_equal(ray_fields(walks, vertices, rays, normals, rows), expected)
    stop, progress = threading.Event(), {}
    stop.set()  # stopped before anything: None, and nothing kept but the shared context
    assert ray_fields(walks[:1], vertices, rays, normals, rows, stop=stop, progress=progress) is None
    # A thread stopped part of the way leaves its state; another goes on from it.
    class AfterProducts:
        def __init__(self, count):
            self.count = count

        def is_set(self):
            self.count -= 1
            return self.count < 0

    progress = {}
    assert ray_fields(walks[1:], vertices, rays, normals, rows, stop=AfterProducts(15), progress=progress) is None
    assert 0 < progress[0][1] < POWERS[-1]  # the power reached
    resumed = ray_fields(walks[1:], vertices, rays, normals, rows, progress=progress)
    assert np.array_equal(resumed, expected[len(POWERS):])
    assert 0 not in progress  # nothing of the walk kept once its table is made
    # Both walks stopped part of the way have gone equally far, and one thread per walk goes on.
    progress = {}
    assert ray_fields(walks, vertices, rays, normals, rows, stop=AfterProducts(41), progress=progress) is None
    assert abs(progress[0][1] - progress[1][1]) <= 1 and progress[0][1] > 5
    each = [ray_fields(walks, vertices, rays, normals, rows, progress=progress, which=[k]) for k in (1, 0)]
    assert np.array_equal(np.concatenate(each[::-1]), expected)
    assert np.array_equal(ray_fields(walks, vertices, rays, normals, rows, progress=progress), expected)  # kept


def test_ray_fields_made_to_a_depth_go_on_deeper_from_where_they_got(bumpy):
    from meshmark.smoothing import POWERS, depth_count, ray_fields

    vertices, walks, rays, normals, rows, expected = _ray_fields_case(bumpy, 2)
    per_walk = len(POWERS)
    progress = {}
    shallow = depth_count(16)
    made = ray_fields(walks, vertices, rays, normals, rows, progress=progress, depth=shallow)
    assert np.array_equal(made, np.concatenate([expected[:shallow], expected[per_walk:per_walk + shallow]]))
    assert progress[0][1] == 16 and progress[1][1] == 16  # each walk's state kept at the power reached
    deeper = ray_fields(walks, vertices, rays, normals, rows, progress=progress, which=[1], depth=depth_count(32))
    assert np.array_equal(deeper, expected[per_walk:per_walk + depth_count(32)]) and progress[1][1] == 32
    assert np.array_equal(ray_fields(walks, vertices, rays, normals, rows, progress=progress), expected)
    assert 0 not in progress and 1 not in progress  # nothing of the walks kept once their tables are made


def test_the_fit_along_rays_goes_only_as_deep_as_the_change_asks(bumpy):
    from meshmark import smoothing
    from meshmark.smoothing import _along, lazy_walks

    vertices, faces = bumpy
    rng = np.random.default_rng(2)
    rays = vertices / np.linalg.norm(vertices, axis=1)[:, None]
    normals = rays + 0.05 * rng.standard_normal(vertices.shape)
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    walks = lazy_walks(vertices, faces)
    asked = []
    shipped = smoothing.ray_fields

    def counting(*args, depth=None, **kwargs):
        asked.append(depth)
        return shipped(*args, depth=depth, **kwargs)

    def deviation_of(steps):
        smoothed = vertices.copy()
        for _ in range(steps):
            smoothed = walks[0] @ smoothed
        change = np.einsum("ij,ij->i", smoothed - vertices, _along(rays, normals))
        return change + 1e-3 * np.std(change) * rng.standard_normal(len(change))  # and a mark

    known = np.ones(len(vertices), dtype=bool)
    try:
        smoothing.ray_fields = counting
        light = smoothing.cancel_along_rays(deviation_of(2), known, vertices, faces, rays, normals, walks=walks)
        light_depths, asked[:] = set(asked), []
        deep = smoothing.cancel_along_rays(deviation_of(40), known, vertices, faces, rays, normals, walks=walks)
        deep_depths = set(asked)
    finally:
        smoothing.ray_fields = shipped
    assert light.applied and light.explained > 0.99 and light_depths == {smoothing.depth_count(16)}
    assert deep.applied and deep.explained > 0.99 and max(deep_depths) > smoothing.depth_count(16)


def test_the_fit_along_rays_with_fields_made_ahead_is_the_fit_without(bumpy, marked):
    from meshmark.smoothing import _along, lazy_walks, ray_fields

    vertices, faces = bumpy
    rng = np.random.default_rng(1)
    rays = vertices / np.linalg.norm(vertices, axis=1)[:, None]
    normals = rays + 0.05 * rng.standard_normal(vertices.shape)
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    walk = umbrella(len(vertices), faces)
    smoothed = vertices.copy()
    for _ in range(30):
        smoothed = smoothed + 0.03 * (walk @ smoothed - smoothed)
    deviation = np.einsum("ij,ij->i", smoothed - vertices, _along(rays, normals))
    known = rng.random(len(vertices)) < 0.9
    rows = np.flatnonzero(rng.random(len(vertices)) < 0.95)
    known &= np.isin(np.arange(len(vertices)), rows)
    walks = lazy_walks(vertices, faces)
    table = ray_fields(walks, vertices, rays, normals, rows)
    made = cancel_along_rays(deviation, known, vertices, faces, rays, normals, walks=walks,
                             fields=lambda depth=None: (rows, [table[:12][:depth], table[12:][:depth]]))
    plain = cancel_along_rays(deviation, known, vertices, faces, rays, normals, walks=walks)
    assert made.applied and plain.applied
    assert np.array_equal(made.deviation, plain.deviation) and made.explained == plain.explained


def test_the_fit_follows_a_cotangent_laplacian_whose_weights_are_made_again_every_step(bumpy):
    """MeshLab's cotangent Laplacian makes its weights again from the moved vertices at every
    step; no power of the original's fixed-weight walks follows that on a curved surface (the
    fit leaves 1e-3 of the change here), the remade smoother's own changes do (below 1e-4)."""
    original, faces = bumpy
    smoothed, _ = attacks.apply("meshlab_laplacian:10", original, faces, seed=0)
    fit = cancel_smoothing(smoothed, original, faces)
    without = cancel_smoothing(smoothed, original, faces, remade=[])
    assert fit.applied and 1.0 - fit.explained <= 1e-4
    left = np.sqrt(np.mean((fit.vertices - original) ** 2))
    assert left <= 0.3 * np.sqrt(np.mean((without.vertices - original) ** 2))


def test_remade_cotangent_changes_stop_before_a_step_that_diverges():
    """A sliver whose obtuse angles make the signed weights cancel must not give inf or NaN
    columns: the iteration keeps what it made before such a step."""
    from meshmark.smoothing import remade_cotangent_changes

    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1e-9, 0], [0.5, -1, 0], [0.5, 0.5, 1]])
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4]])
    changes = remade_cotangent_changes(vertices, faces)
    assert all(np.all(np.isfinite(change)) for change in changes)
    diagonal = np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))
    assert all(np.max(np.abs(change)) <= diagonal for change in changes)


def test_weights_on_the_edge_pattern_equal_the_matrix_built_from_its_entries(bumpy):
    """The remade smoother sums each step's cotangents into an edge pattern made once: the same
    CSR matrix, bit for bit, as scipy's conversion of the entries (a degenerate face's self-edge
    left out)."""
    import scipy.sparse

    from meshmark.smoothing import _EdgePattern, _signed_cotangents

    vertices, faces = bumpy
    faces = np.vstack([faces, [[3, 3, 7]]])  # a degenerate face: no self-loop enters the matrix
    cotangents = _signed_cotangents(vertices, faces)
    rows, cols, values = [], [], []
    for corner, cot in enumerate(cotangents):
        i, j = faces[:, corner], faces[:, (corner + 1) % 3]
        keep = i != j
        rows += [i[keep], j[keep]]
        cols += [j[keep], i[keep]]
        values += [cot[keep], cot[keep]]
    want = scipy.sparse.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
                                   shape=(len(vertices),) * 2)
    got = _EdgePattern(faces, len(vertices)).matrix(cotangents)
    assert got.diagonal().tolist() == [0.0] * len(vertices)
    for name in ("indptr", "indices", "data"):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name


def test_region_weights_are_a_smooth_partition_of_unity(bumpy):
    """Each weight is at least 0, all of a vertex's sum to 1, each region is the largest weight
    somewhere, and the weights change little between neighbours (no hard cut)."""
    from meshmark.smoothing import region_weights

    vertices, faces = bumpy
    weights = region_weights(vertices, 8)
    assert weights.shape == (len(vertices), 8) and np.all(weights >= 0)
    assert np.allclose(weights.sum(axis=1), 1.0)
    assert set(np.argmax(weights, axis=1)) == set(range(8))
    edges = faces[:, [0, 1]]
    assert np.abs(weights[edges[:, 0]] - weights[edges[:, 1]]).max() < 0.2


def test_the_fit_with_local_coefficients_follows_a_smoother_whose_strength_varies_over_the_surface(bumpy):
    """A Laplacian whose step grows from 0 on one side of the shape to 0.6 on the other is no
    polynomial of any walk: the global fit leaves far more than the kept mark; fitted with
    coefficients per region (``regions=8``) it leaves less than half of that."""
    vertices, faces = bumpy
    mark = 2e-4 * np.random.default_rng(0).choice([-1.0, 1.0], size=(len(vertices), 1)) * vertices
    walk = umbrella(len(vertices), faces)
    step = np.where(vertices[:, :1] > 0.3, 0.6, 0.0) * np.clip(2 * vertices[:, :1], 0, 1)

    def smooth(x):
        for _ in range(30):
            x = x + step * (walk @ x - x)
        return x

    suspect, kept = smooth(vertices + mark), smooth(vertices + mark) - smooth(vertices)
    left = {}
    for regions in (0, 8):
        fit = cancel_smoothing(suspect, vertices, faces, remade=[], two_step=[], regions=regions)
        assert fit.applied and fit.regions == (regions > 1)
        left[regions] = np.linalg.norm(fit.vertices - vertices - kept) / np.linalg.norm(kept)
    assert left[8] < 0.5 * left[0]  # measured: 47 -> 17 times the kept mark


def test_local_coefficients_are_off_by_default_and_behind_their_gate(bumpy):
    """Without ``regions`` nothing changes; with it, a smoothing the global fit explains (Wang's
    Laplacian) does not reach the regional fit and is fitted exactly as without it."""
    vertices, faces = bumpy
    smoothed, _ = attacks.apply("smooth:iterations=10,lam=0.1", vertices, faces)
    default = cancel_smoothing(smoothed, vertices, faces, remade=[], two_step=[])
    gated = cancel_smoothing(smoothed, vertices, faces, remade=[], two_step=[], regions=8)
    assert not default.regions and not gated.regions
    assert np.array_equal(default.vertices, gated.vertices)
