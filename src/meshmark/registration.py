"""Bring a suspect mesh back into the original's frame before non-blind detection.

The suspect may have been rotated, uniformly scaled, translated, re-ordered, noised,
smoothed, quantized, re-meshed or cropped. :func:`register` estimates the similarity
transform (rotation, uniform scale, translation) that maps the suspect's vertices onto
the original's surface, in three stages:

1. **Coarse starts.** Area-weighted moments (centroid, RMS radius, principal axes) of
   the suspect are matched against moments of the whole original *and* of many parts of
   it (one side of a plane, the inside or outside of a ball), because a cropped suspect
   only resembles a part. Each part gives the proper sign/permutation assignments of the
   principal axes (all 24 for the whole original; swaps only between axes of similar
   spread for parts); the identity is a start too. All starts are scored on a few
   suspect points, and rounds of cheap batched ICP on subsamples narrow the best
   distinct ones down to one.
2. **Fine ICP.** The winner is refined with trimmed point-to-plane ICP whose update
   includes the scale (a linearised similarity), against a dense set of points on the
   original surface that carry exact face (or vertex) normals.
3. **Exact finish.** If most suspect vertices then sit on original vertices (an exact
   or a lightly watermarked copy), closed-form Umeyama fits on nearest-vertex pairs take
   the transform to machine precision.

A fast identity check comes first: a suspect that already lies on the original's
vertices (within 1e-6 of the diagonal) is refined from the identity only, and one made
of the original's very vertices gets the exact identity.
"""

import contextlib
from dataclasses import dataclass
from itertools import permutations, product

import numpy as np

from .errors import ParameterError
from .geometry import bbox_diagonal, corners, cross, length, same_array, sorted_query, unit_normals, vertex_normals
from ._threads import pool_threads

# Sizes of the point sets used by the stages; chosen so that 2-million-vertex meshes
# register in seconds while the fine stage still averages over many points.
_COARSE_SAMPLES = 20_000  # original surface samples for scoring and cheap ICP
_MOMENT_SAMPLES = 5_000  # of those, used for the moments of parts
_DENSE_POINTS = 200_000  # surface points (vertices + samples) for the fine ICP
_FINE_POINTS = 20_000  # suspect vertices in the fine ICP and the exact finish
_SCORE_POINTS = 128  # suspect vertices used to score every coarse start
_MOMENT_FACES = 200_000  # faces used for surface moments

# Coarse search.
_PLANE_DIRECTIONS = 200
_BALL_SEEDS = 60
_KEPT_FRACTIONS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9)
_KEPT_PARTS = 300  # parts whose moment shape is closest to the suspect's
_AXIS_SWAP_RATIO = 1.4  # principal axes whose spreads differ by less may be swapped
# Rounds of cheap ICP on the coarse samples. The best-scoring distinct starts enter the
# first round; each round is (iterations, suspect points, starts that go on).
_FIRST_POOL = 256
_ROUNDS = [(4, 200, 16), (10, 1_000, 4), (20, 1_000, 1)]
_DISTINCT_DEGREES = 20  # starts closer than this (and in scale and position) are duplicates
_COARSE_TOLERANCE = 1e-6
_SEARCH_BOUND = 0.2  # of the suspect's RMS radius: farther points count as unmatched

# ICP.
_TRIM_FACTOR = 3.0  # pairs farther than this times the median residual are ignored ...
_KEEP_QUANTILE = 0.9  # ... unless they are among the closest 90 %
_SCORE_QUANTILE = 0.9  # scores average the best 90 %, so outliers do not decide
_POINT_WEIGHT_COARSE = 0.1  # point-to-point share: keeps far starts from sliding
_POINT_WEIGHT_FINE = 0.01
_MAX_STEP_ANGLE = 0.3  # radians per ICP step; larger linearised steps overshoot
_MAX_STEP_SCALE = 0.2
_STALL_ITERATIONS = 5  # stop when this many steps in a row are no smaller than the smallest

# Identity check and exact finish.
_IDENTITY_TOLERANCE = 1e-6  # of the diagonal
_ALREADY_ALIGNED = 1e-3  # identity start scoring below this skips the coarse rounds
_EXACT_MEDIAN = 0.2  # exact finish if the median vertex distance is below this * edge
_EXACT_PAIR = 0.3  # ... using the pairs closer than this * median edge length
_EXACT_ITERATIONS = 20  # at most this many fits; exact pairs settle after one or two
_FLOOR = 1e-9  # of the diagonal: trim distances never go below it


@dataclass(frozen=True, eq=False)
class Similarity:
    """A rotation, uniform scale and translation: ``x -> scale * R x + translation``.

    Parameters
    ----------
    rotation : numpy.ndarray
        (3, 3) proper rotation matrix.
    scale : float
        Positive uniform scale factor.
    translation : numpy.ndarray
        (3,) translation, applied after rotation and scaling.
    """

    rotation: np.ndarray
    scale: float
    translation: np.ndarray

    def __post_init__(self):
        # Store read-only float copies, so that a frozen transform really cannot change.
        rotation = np.array(self.rotation, dtype=float)
        translation = np.array(self.translation, dtype=float)
        if rotation.shape != (3, 3) or translation.shape != (3,):
            raise ParameterError(
                "a Similarity needs a (3, 3) rotation and a (3,) translation, "
                f"got {rotation.shape} and {translation.shape}"
            )
        rotation.flags.writeable = translation.flags.writeable = False
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "translation", translation)

    @classmethod
    def identity(cls):
        """Return the identity transform (exactly)."""
        return cls(np.eye(3), 1.0, np.zeros(3))

    def apply(self, points):
        """Transform points.

        Parameters
        ----------
        points : array_like
            (n, 3) or (3,) coordinates.

        Returns
        -------
        numpy.ndarray
            ``scale * points @ rotation.T + translation``, same shape as `points`.
        """
        points = np.asarray(points, dtype=float)
        # Row by row of the rotation, not a matrix product: threaded BLAS is no faster on an
        # (n, 3) x (3, 3) product, and 10 x slower on a busy machine (0.25 s for 10^6 points).
        flat = points.reshape(-1, 3)
        scaled = self.scale * np.ascontiguousarray(flat.T)
        out = np.empty_like(flat)
        for axis, (r, t) in enumerate(zip(self.rotation, self.translation)):
            out[:, axis] = r[0] * scaled[0] + r[1] * scaled[1] + r[2] * scaled[2] + t
        return out.reshape(points.shape)

    @property
    def angle_degrees(self):
        """Rotation angle in degrees, in [0, 180].

        Computed with ``atan2`` from both the trace and the skew part, which stays
        accurate near 0 and 180 degrees where ``arccos`` of the trace does not.
        """
        r = self.rotation
        cos = (np.trace(r) - 1.0) / 2.0
        skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
        sin = np.linalg.norm(skew) / 2.0
        return float(np.degrees(np.arctan2(sin, cos)))

    def inverse(self):
        """Return the transform that undoes this one."""
        rotation = self.rotation.T
        scale = 1.0 / self.scale
        return Similarity(rotation, scale, -scale * rotation @ self.translation)

    def after(self, first):
        """Return the composition that applies `first`, then this transform."""
        return Similarity(
            self.rotation @ first.rotation,
            self.scale * first.scale,
            self.scale * self.rotation @ first.translation + self.translation,
        )


@dataclass(frozen=True, eq=False)
class Registration:
    """Result of :func:`register`.

    Attributes
    ----------
    transform : Similarity
        Maps SUSPECT coordinates into the ORIGINAL's frame.
    rms : float
        Trimmed RMS distance of the registered suspect points to the original surface,
        as a fraction of the original's bounding-box diagonal.
    overlap : float
        Share of the suspect points whose distance is within the trim distance.
    iterations : int
        Iterations of the final refinement (fine ICP plus exact finish).
    candidates_tried : int
        Number of coarse starts that were scored (1 when the identity check passed).
    alternatives : tuple of Similarity
        Other transforms that fit the suspect as well as `transform` because the original
        maps onto itself under a rotation (a plate, a box, a part with a two-fold axis):
        geometry cannot choose between them, so detection tries each (see
        :func:`symmetric_alternatives`). Empty for an asymmetric original.
    """

    transform: Similarity
    rms: float
    overlap: float
    iterations: int
    candidates_tried: int
    alternatives: tuple = ()


def register(
    suspect_vertices,
    suspect_faces,
    original_vertices,
    original_faces,
    *,
    max_iterations=100,
    tolerance=1e-10,
    rng=None,
    symmetric=True,
):
    """Find the similarity transform that maps a suspect mesh onto the original.

    Parameters
    ----------
    suspect_vertices : array_like
        (n, 3) suspect vertex coordinates.
    suspect_faces : array_like or None
        (m, 3) suspect triangles. Used for area-weighted moments; may be empty or None
        for a bare point set, in which case every vertex weighs the same.
    original_vertices : array_like
        (N, 3) original vertex coordinates.
    original_faces : array_like
        (M, 3) original triangles; the original must have a surface.
    max_iterations : int, optional
        Iteration limit of the fine ICP.
    tolerance : float, optional
        The fine ICP stops when a step moves points by less than this fraction of
        their RMS radius.
    rng : None, int or numpy.random.Generator, optional
        Randomness for surface sampling and subsampling. ``None`` uses a fixed seed,
        so results are reproducible.
    symmetric : bool, optional
        Also look for the other transforms a symmetry of the original allows
        (:attr:`Registration.alternatives`).

    Returns
    -------
    Registration
        The transform (suspect -> original frame) and quality measures; `rms` and
        `overlap` are measured on up to 20 000 randomly chosen suspect vertices.

    Raises
    ------
    ParameterError
        For empty, non-finite or badly shaped input, out-of-range face indices, an
        original without surface area, or invalid options.

    Notes
    -----
    The search assumes the suspect is (a possibly re-meshed, noisy part of) the
    original's surface. A part without distinguishing shape, such as a piece of a
    surface of revolution, has no unique registration. Uniform noise biases the
    scale slightly on curved surfaces (about 0.2 % at 1.2 % noise on a coarse mesh),
    and a watermark that moves vertices outward on average is partly taken up by the
    scale.
    """
    suspect = _as_points("suspect_vertices", suspect_vertices)
    original = _as_points("original_vertices", original_vertices)
    suspect_faces = _as_faces("suspect_faces", suspect_faces, len(suspect), required=False)
    original_faces = _as_faces("original_faces", original_faces, len(original), required=True)
    if not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise ParameterError(f"max_iterations must be a positive integer, got {max_iterations!r}")
    if not isinstance(tolerance, (int, float, np.number)) or not (np.isfinite(tolerance) and tolerance > 0):
        raise ParameterError(f"tolerance must be a positive number, got {tolerance!r}")
    rng = np.random.default_rng(0 if rng is None else rng)
    if suspect_faces is not None and len(suspect) == len(original) and same_array(suspect_faces, original_faces):
        return _by_correspondence(suspect, original)

    target = _Target(original, original_faces, rng)
    fine = suspect[_subsample(len(suspect), _FINE_POINTS, rng)]

    identity = _identity_check(target, suspect, fine)
    if identity == "exact":  # the suspect is made of the original's own vertices
        return Registration(Similarity.identity(), 0.0, 1.0, 0, 1)
    if identity == "near":
        start, tried = Similarity.identity(), 1
    else:
        start, tried = _coarse_start(target, suspect, suspect_faces, fine, rng)

    refined, iterations = _icp(
        target.dense, fine, _Batch.of(start), max_iterations, tolerance, _POINT_WEIGHT_FINE, target.floor
    )
    transform = refined.similarity(0)
    transform, extra = _exact_finish(target, fine, transform)
    residual = target.dense.residuals(transform.apply(fine))
    trim = max(_TRIM_FACTOR * np.median(residual), target.floor)
    inside = residual <= trim
    rms = float(np.sqrt(np.mean(residual[inside] ** 2)) / target.diagonal)
    alternatives = symmetric_alternatives(target, fine, transform, rng) if symmetric else ()
    return Registration(transform, rms, float(np.mean(inside)), iterations + extra, tried, alternatives)


# --------------------------------------------------------------------------- symmetry

# A pose whose distances to the original (99th percentile, and the farthest point) are within
# this factor of the registered pose's fits as well.
_SYMMETRY_FACTOR = 1.5
# Turns about an axis of (nearly) equal spreads: every 360/n degrees for n up to this.
_MAX_FOLD = 12
_EQUAL_SPREAD = 1.05
_SYMMETRY_PROBE = 1_000
_MAX_ALTERNATIVES = 24
_POSE_QUANTILE = 0.99


def _self_maps(target):
    """Candidate proper rotations about the original's surface centroid that may map it onto
    itself: the 24 proper signed permutations of its principal axes and, about an axis whose
    two other spreads are (nearly) equal, every turn by a multiple of 360/n degrees (n <= 12).
    The identity is left out."""
    values, axes = _principal_axes(target.moments[1])
    proper = _MAP_DETS > 0
    rotations = [axes @ m @ axes.T for m in _AXIS_MAPS[proper]]
    for axis in range(3):
        others = [values[i] for i in range(3) if i != axis]
        if max(others) > _EQUAL_SPREAD * max(min(others), 1e-300):
            continue
        turns = {round(360.0 * j / n, 9) % 360.0 for n in range(3, _MAX_FOLD + 1) for j in range(1, n)}
        for degrees in sorted(turns):
            rotations.append(_rotations_from_vectors(np.radians(degrees) * axes[:, axis][None])[0])
    rotations = np.array(rotations)
    keep = np.abs(rotations - np.eye(3)).max(axis=(1, 2)) > 1e-9
    return rotations[keep]


def _surface_distances(target, points, bound):
    """Each point's distance to the nearest dense original point, at most `bound`. Untrimmed
    and point-to-point, unlike the ICP residual: it sees a plate's rim stick out when the plate
    is turned in its own plane."""
    return np.minimum(_query(target.dense.tree, points, distance_upper_bound=bound)[0], bound)


def symmetric_alternatives(target, fine, transform, rng):
    """Transforms other than `transform` that fit the suspect points `fine` as well.

    A rotation S about the original's centroid that maps the original onto itself gives a
    second registration ``S o transform`` with the same residual: a square plate turned by
    90 degrees, a part with a two-fold axis turned by 180. The watermark is not symmetric, so
    only one of them reads it; geometry cannot tell which, and detection tries each. Each
    candidate (:func:`_self_maps`) is kept when, in the suspect's units (so that shrinking
    cannot help), the 99th percentile of 1,000 suspect points' distances to the original
    (:func:`_surface_distances`) and the farthest of all `fine` points are within
    ``_SYMMETRY_FACTOR`` of the registered pose's, after the exact finish, and it is more
    than a degree from every pose kept. There is no ICP: on a thin part a point-to-plane fit
    slides in the part's plane, and a turn that maps the original's vertices onto its vertices
    snaps exactly in the exact finish. At most ``_MAX_ALTERNATIVES`` (the best fits).
    """
    rotations = _self_maps(target)
    if not len(rotations):
        return ()
    probe = fine[_subsample(len(fine), _SYMMETRY_PROBE, rng)]
    registered = transform.apply(probe)
    radius = float(np.sqrt(np.mean(np.sum((registered - registered.mean(axis=0)) ** 2, axis=1))))
    bound = _SEARCH_BOUND * radius
    centroid = target.moments[0]
    moved = np.einsum("kij,nj->kni", rotations, registered - centroid) + centroid
    distances = _surface_distances(target, np.vstack([registered[None], moved]).reshape(-1, 3), bound)
    quantiles = np.quantile(distances.reshape(len(rotations) + 1, -1), _POSE_QUANTILE, axis=1) / transform.scale
    limit = _SYMMETRY_FACTOR * quantiles[0] + target.floor
    scores = quantiles[1:]
    # The cheap filter's survivors: the farthest of all the fine points must fit too (the
    # corners of a square plate turned by 98 degrees are few but stick out).
    farthest = _surface_distances(target, transform.apply(fine), bound).max() / transform.scale
    kept = [transform]
    for k in np.argsort(scores):
        if len(kept) > _MAX_ALTERNATIVES or scores[k] > limit:
            break
        turned = Similarity(rotations[k], 1.0, centroid - rotations[k] @ centroid).after(transform)
        if _surface_distances(target, turned.apply(fine), bound).max() / turned.scale > (
                _SYMMETRY_FACTOR * farthest + target.floor):
            continue
        candidate, _ = _exact_finish(target, fine, turned)
        if all(candidate.after(other.inverse()).angle_degrees > 1.0 for other in kept):
            kept.append(candidate)
    return tuple(kept[1:])


# --------------------------------------------------------------------------- input


def _as_points(name, values):
    """`values` as a finite (n, 3) float array with n >= 3, or ParameterError."""
    try:
        points = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as error:
        raise ParameterError(f"{name} must be an (n, 3) array of numbers: {error}") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise ParameterError(f"{name} must have shape (n, 3), got {points.shape}")
    if len(points) < 3:
        raise ParameterError(f"{name} needs at least 3 vertices, got {len(points)}")
    if not np.all(np.isfinite(points)):
        raise ParameterError(f"{name} contains NaN or infinite coordinates")
    return points


def _as_faces(name, values, vertex_count, required):
    """`values` as an (m, 3) int64 array of valid indices (may be empty unless required)."""
    if values is None:
        values = np.zeros((0, 3), dtype=np.int64)
    faces = np.asarray(values)
    if faces.size == 0:
        if required:
            raise ParameterError(f"{name} is empty; the original needs triangles")
        return np.zeros((0, 3), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ParameterError(f"{name} must have shape (m, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        if not np.all(np.isfinite(faces)) or np.any(faces != np.round(faces)):
            raise ParameterError(f"{name} must contain integer vertex indices")
    faces = np.asarray(faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= vertex_count:
        raise ParameterError(f"{name} indices must lie in [0, {vertex_count - 1}]")
    return faces


def _kd_tree(points, **options):
    """scipy's cKDTree, imported on first use: embedding's read-back, which never registers,
    does not pay for importing scipy.spatial (about 0.1 s)."""
    from scipy.spatial import cKDTree

    return cKDTree(points, **options)


# Batches larger than this are queried in a locality order and on every core allowed.
_SORTED_QUERIES = 5_000


def _query(tree, points, **options):
    """Nearest-neighbour query; threads only pay off for large batches."""
    if len(points) <= _SORTED_QUERIES:
        return tree.query(points, workers=1, **options)
    return sorted_query(tree, points, workers=pool_threads(), **options)



def _subsample(count, limit, rng):
    """Indices of at most `limit` of `count` items, without repetition."""
    if count <= limit:
        return np.arange(count)
    return rng.choice(count, size=limit, replace=False)


# --------------------------------------------------------------------------- geometry


def _face_geometry(vertices, faces):
    """Unit face normals (m, 3) and face areas (m,)."""
    a, b, c = corners(vertices, faces)
    face_cross = cross(b - a, c - a)
    return unit_normals(face_cross).T, length(face_cross) / 2.0


def _vertex_normals(vertex_count, faces, face_normals, areas):
    """Area-weighted unit vertex normals (n, 3); zero for vertices that no face uses."""
    weighted = np.ascontiguousarray((face_normals * areas[:, None]).T)
    return np.ascontiguousarray(vertex_normals(weighted, faces, vertex_count).T)


def _sample_surface(vertices, faces, areas, count, rng):
    """`count` points uniformly distributed over the surface, and their face indices."""
    cumulative = np.cumsum(areas)
    face = np.searchsorted(cumulative, rng.random(count) * cumulative[-1], side="right")
    face = np.minimum(face, len(faces) - 1)
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1.0  # fold the unit square onto the triangle
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    a, b, c = (vertices[faces[face, k]] for k in range(3))
    return a + u[:, None] * (b - a) + v[:, None] * (c - a), face


def _surface_moments(vertices, faces, rng, areas=None):
    """Area-weighted centroid and covariance of the surface (vertex-weighted without area).

    Large meshes use a random subset of faces: the coarse stage needs only a few digits.
    """
    origin = vertices.mean(axis=0)  # moments about a nearby point avoid cancellation
    vertices = vertices - origin
    if len(faces) > _MOMENT_FACES:
        some = _subsample(len(faces), _MOMENT_FACES, rng)
        faces, areas = faces[some], None if areas is None else areas[some]
    if len(faces):
        if areas is None:
            areas = _face_geometry(vertices, faces)[1]
        total = areas.sum()
        if total > 0:
            # Exact moments of a uniform density on each triangle:
            # E[x] = s / 3 and E[x x^T] = (a a^T + b b^T + c c^T + s s^T) / 12, s = a + b + c.
            w = areas / total
            face_corners = corners(vertices, faces)
            face_corners.append(face_corners[0] + face_corners[1] + face_corners[2])
            centroid = face_corners[3] @ w / 3.0
            second = sum((p * w) @ p.T for p in face_corners) / 12.0
            return origin + centroid, second - np.outer(centroid, centroid)
    return origin, vertices.T @ vertices / len(vertices)


def _principal_axes(covariance):
    """Eigenvalues (descending) and matching eigenvectors (columns)."""
    values, vectors = np.linalg.eigh(covariance)
    return values[::-1], vectors[:, ::-1]


def _axis_maps():
    """The 48 signed permutation matrices M, with M[i, order[i]] = +-1.

    Returns the matrices, their determinants, their orders and whether the order is
    the identity.
    """
    maps, orders = [], []
    for order in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), order] = signs
            maps.append(m)
            orders.append(order)
    orders = np.array(orders)
    return np.array(maps), np.round(np.linalg.det(maps)), orders, np.all(orders == np.arange(3), axis=1)


_AXIS_MAPS, _MAP_DETS, _MAP_ORDERS, _MAP_KEEPS_ORDER = _axis_maps()


def _fibonacci_sphere(count):
    """Nearly uniform unit directions."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (1.0 + 5**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _rotations_from_vectors(omegas):
    """Rotation matrices of (k, 3) rotation vectors (Rodrigues)."""
    angle = np.linalg.norm(omegas, axis=1)
    axis = np.divide(omegas, angle[:, None], out=np.zeros_like(omegas), where=angle[:, None] > 0)
    kx = np.zeros((len(omegas), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    kx -= kx.transpose(0, 2, 1)
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + sin * kx + (1.0 - cos) * kx @ kx


def _by_correspondence(suspect, original):
    """Register a suspect that keeps the original's connectivity by its vertex pairs.

    Row i of both is the same vertex, so a closed-form fit on the pairs is exact and needs no
    search; ICP could slide along a symmetry of the shape (a smoothed, shrunken sphere turned
    by 0.7 degrees). Pairs far beyond the median (an edited region) are left out of a second fit.
    """
    diagonal = bbox_diagonal(original)
    if np.array_equal(suspect, original):
        return Registration(Similarity.identity(), 0.0, 1.0, 0, 1)
    # One coordinate per row, (3, n), made once for both fits and their residuals.
    source, target = np.ascontiguousarray(suspect.T), np.ascontiguousarray(original.T)
    transform = _umeyama_rows(source, target)
    residual = _pair_distances(transform, source, target)
    inside = residual <= max(_TRIM_FACTOR * np.median(residual), 1e-12 * diagonal)
    if inside.sum() >= 3 and not inside.all():
        # (compress keeps the rows contiguous, as the fit's sums want; [:, inside] would not)
        transform = _umeyama_rows(np.compress(inside, source, axis=1), np.compress(inside, target, axis=1),
                                  scratch=True)
        residual = _pair_distances(transform, source, target)
    unmoved = _pair_distances(Similarity.identity(), source, target)
    if _indistinguishable_from_identity(unmoved, residual, inside):
        # What the fit found is the mark's own pull on the least squares, not a transform: the
        # copy stays exactly where it is (and on its rays, which resampling then reads directly).
        transform, residual = Similarity.identity(), unmoved
        inside = residual <= max(_TRIM_FACTOR * np.median(residual), 1e-12 * diagonal)
    rms = float(np.sqrt(np.mean(residual[inside] ** 2)) / diagonal) if diagonal > 0 else 0.0
    return Registration(transform, rms, float(np.mean(inside)), 1, 1)


#: F statistic (7 and 3k - 7 degrees of freedom) below which a fitted similarity is no better than
#: leaving the copy where it is. Isotropic noise exceeds it with probability about 1e-4; the
#: mark itself gives 0.1-0.5 on unattacked copies of the shared meshes (at 1e-4 and 1e-5).
IDENTITY_F = 4.0


def _indistinguishable_from_identity(unmoved, residual, inside):
    """Whether the similarity whose pair distances are ``residual`` explains no more of the
    pairs' distances ``unmoved`` (the copy left where it is) than chance would: an F test of the
    fit's 7 parameters against the identity, over the ``inside`` pairs. Then any misalignment left
    is of the order of the fit's own error, and the copy need not move."""
    kept = int(np.count_nonzero(inside))
    if kept * 3 <= 7 + 1:
        return False
    fitted = float(np.sum(residual[inside] ** 2))
    left = float(np.sum(unmoved[inside] ** 2))
    if fitted == 0.0:
        return left == 0.0
    return (left - fitted) / 7.0 <= IDENTITY_F * fitted / (3 * kept - 7)


def _pair_distances(transform, source, target):
    """``|transform(source) - target|`` of paired (3, n) rows: the arithmetic of
    ``Similarity.apply`` and ``np.linalg.norm`` on (n, 3) rows, without their (n, 3) copies."""
    scaled = transform.scale * source
    squares = np.zeros(source.shape[1])
    for r, t, y in zip(transform.rotation, transform.translation, target):
        d = r[0] * scaled[0] + r[1] * scaled[1] + r[2] * scaled[2] + t - y
        squares += d * d
    return np.sqrt(squares)


def _umeyama(source, target):
    """Least-squares similarity mapping `source` points onto paired `target` points."""
    # Coordinates as rows, (3, n): sums along contiguous rows are several times faster than
    # over the rows of an (n, 3) array (and pairwise, so more accurate).
    return _umeyama_rows(np.ascontiguousarray(source.T), np.ascontiguousarray(target.T))


def _umeyama_rows(source, target, scratch=False):
    """:func:`_umeyama` of points given as (3, n) rows; with ``scratch`` they are the caller's
    copies, centred in place (two (3, n) arrays fewer at once)."""
    # Means are taken relative to a member point: far from the origin, rounding in a
    # plain mean would go straight into the translation.
    source_ref, target_ref = source[:, 0].copy(), target[:, 0].copy()
    if scratch:
        x, y = source, target
        x -= source_ref[:, None]
        y -= target_ref[:, None]
    else:
        x = source - source_ref[:, None]
        y = target - target_ref[:, None]
    source_mean, target_mean = x.mean(axis=1), y.mean(axis=1)
    x -= source_mean[:, None]
    y -= target_mean[:, None]
    u, singular, vt = np.linalg.svd(y @ x.T)
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])  # no reflection
    rotation = (u * signs) @ vt
    scale = float(singular @ signs / np.sum(x * x))
    translation = target_ref - scale * rotation @ source_ref
    translation = translation + (target_mean - scale * rotation @ source_mean)
    return Similarity(rotation, scale, translation)


# --------------------------------------------------------------------------- original


class _SurfacePoints:
    """Points on the original surface with the normal of the surface there, in a KD-tree.

    Points without a normal (unused vertices) are matched point-to-point.
    """

    def __init__(self, points, normals, tree=None):
        self.points = points
        self.normals = normals
        self.has_normal = np.any(normals != 0, axis=1)
        self.tree = _kd_tree(points, balanced_tree=False, compact_nodes=False) if tree is None else tree

    def match(self, query, bound=np.inf):
        """Nearest surface point of each query point: residuals, offsets, normals, flags.

        Points with no surface point within `bound` get residual `bound`, a zero offset
        and no normal; bounding the search keeps far-off starts cheap.
        """
        distance, index = _query(self.tree, query, distance_upper_bound=bound)
        found = index < len(self.points)
        index = np.where(found, index, 0)
        offset = np.where(found[:, None], query - self.points[index], 0.0)
        normal = self.normals[index]
        has_normal = self.has_normal[index] & found
        plane = np.abs(np.einsum("ij,ij->i", offset, normal))
        return np.where(has_normal, plane, np.minimum(distance, bound)), offset, normal, has_normal

    def residuals(self, query, bound=np.inf):
        """Point-to-plane distance of each query point (point-to-point without a normal)."""
        return self.match(query, bound)[0]


#: While a :func:`shared_targets` block runs: the `_Target`s built in it, by original and
#: random state, so that registration and the affine fit of one suspect prepare the original once.
_SHARED = None


@contextlib.contextmanager
def shared_targets():
    """Within this block, a `_Target` of the same original arrays (the same objects) built from
    a generator in the same state is built once: later ones copy it and leave the generator in
    the state building it left, so every result is what building it again would give."""
    global _SHARED
    outer = _SHARED
    _SHARED = {} if outer is None else outer
    try:
        yield
    finally:
        _SHARED = outer


class _Target:
    """The original prepared once: trees, normals, samples and moments."""

    def __init__(self, vertices, faces, rng):
        key = None
        if _SHARED is not None:
            key = (id(vertices), id(faces), repr(rng.bit_generator.state))
            known = _SHARED.get(key)
            if known is not None and known[1] is vertices and known[2] is faces:
                self.__dict__.update(known[0].__dict__)
                rng.bit_generator.state = known[3]
                return
        self._build(vertices, faces, rng)
        if key is not None:
            _SHARED[key] = (self, vertices, faces, rng.bit_generator.state)

    def _build(self, vertices, faces, rng):
        self.vertices = vertices
        self.diagonal = bbox_diagonal(vertices)
        if self.diagonal == 0:
            raise ParameterError("original_vertices are all at one point")
        self.floor = _FLOOR * self.diagonal
        face_normals, areas = _face_geometry(vertices, faces)
        if areas.sum() <= 0:
            raise ParameterError("original_faces have no surface area")
        vertex_normals = _vertex_normals(len(vertices), faces, face_normals, areas)
        self.vertex_tree = _kd_tree(vertices, balanced_tree=False, compact_nodes=False)

        # Fine stage: vertices (exact copies land on them) plus surface samples carrying
        # their face's normal, so that point-to-plane distances are exact for re-meshed
        # suspects; a dense original needs no samples.
        extra = max(0, _DENSE_POINTS - len(vertices))
        if extra:
            samples, face = _sample_surface(vertices, faces, areas, extra, rng)
            self.dense = _SurfacePoints(
                np.vstack([vertices, samples]), np.vstack([vertex_normals, face_normals[face]])
            )
        else:
            self.dense = _SurfacePoints(vertices, vertex_normals, self.vertex_tree)

        samples, face = _sample_surface(vertices, faces, areas, _COARSE_SAMPLES, rng)
        self.coarse = _SurfacePoints(samples, face_normals[face])

        some = faces[_subsample(len(faces), 100_000, rng)]
        self.edge = float(np.median(np.linalg.norm(vertices[some[:, [1, 2, 0]]] - vertices[some], axis=2)))
        self.moments = _surface_moments(vertices, faces, rng, areas)


def _part_moments(points):
    """Centroids and covariances of parts of a sampled surface.

    Parts are the points on one side of a plane and the points inside or outside a
    ball, each keeping one of several fractions, because a cropped suspect resembles
    such a part rather than the whole.
    """
    keys = [points @ d for d in _fibonacci_sphere(_PLANE_DIRECTIONS)]
    for seed in _farthest_points(points, _BALL_SEEDS):
        distance = np.linalg.norm(points - seed, axis=1)
        keys += [distance, -distance]
    # Per point: x, y, z and the products x x^T (about the mean, against cancellation);
    # prefix sums in each key's order give every part's moments.
    origin = points.mean(axis=0)
    p = points - origin
    features = np.hstack([p, (p[:, :, None] * p[:, None, :]).reshape(-1, 9)])
    kept = np.round(np.array(_KEPT_FRACTIONS) * len(points)).astype(int)
    sums = np.array([np.cumsum(features[np.argsort(key)], axis=0)[kept - 1] for key in keys])
    sums = (sums / kept[:, None]).reshape(-1, 12)
    centroids = sums[:, :3]
    covariances = sums[:, 3:].reshape(-1, 3, 3) - centroids[:, :, None] * centroids[:, None, :]
    return origin + centroids, covariances


def _farthest_points(points, count):
    """`count` well-spread points (greedy farthest-point selection)."""
    chosen = [0]
    distance = np.linalg.norm(points - points[0], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


# --------------------------------------------------------------------------- stages


def _identity_check(target, suspect, fine):
    """'exact' if every suspect vertex is an original vertex, 'near' if the suspect lies
    within the identity tolerance of the original's vertices, else None."""
    distance = _query(target.vertex_tree, fine[:2_000])[0]
    if distance.max() > _IDENTITY_TOLERANCE * target.diagonal:
        return None
    if distance.max() == 0 and _query(target.vertex_tree, suspect)[0].max() == 0:
        return "exact"
    return "near"


def _coarse_start(target, suspect, faces, fine, rng):
    """Best start: moment-matched candidates, narrowed down by rounds of cheap ICP.

    Returns the start and the number of candidates scored.
    """
    centroid, covariance = _surface_moments(suspect, faces, rng)
    values, axes = _principal_axes(covariance)
    radius = float(np.sqrt(values.sum()))
    probe = fine[_subsample(len(fine), _SCORE_POINTS, rng)]
    # A suspect that lies on the original's surface, e.g. a watermarked copy that was
    # not moved, needs no search (surface distances, not distances to samples).
    if _scores(target.dense.residuals(probe)[None], np.ones(1), radius)[0] < _ALREADY_ALIGNED:
        return Similarity.identity(), 1

    starts = _moment_starts(target, centroid, values, axes)
    # Raw scores are weak evidence for starts that are off by ten degrees, so many
    # starts get a few ICP iterations and the better ones survive to longer rounds.
    chosen = _distinct(starts, _raw_scores(target.coarse, probe, starts, radius), _FIRST_POOL, radius)
    survivors = starts
    for iterations, size, keep in _ROUNDS:
        points = fine[_subsample(len(fine), size, rng)]
        survivors = survivors.take(chosen)
        bound = _SEARCH_BOUND * radius * np.median(survivors.scales)
        survivors, _ = _icp(
            target.coarse, points, survivors, iterations,
            _COARSE_TOLERANCE, _POINT_WEIGHT_COARSE, target.floor, bound,
        )
        residuals = target.coarse.residuals(survivors.apply(points).reshape(-1, 3), bound)
        scores = _scores(residuals.reshape(len(survivors), -1), survivors.scales, radius)
        chosen = _distinct(survivors, scores, keep, radius)
    return survivors.similarity(chosen[0]), len(starts)


def _moment_starts(target, centroid, values, axes):
    """Starts that map the suspect's moments onto those of the original or of its parts.

    `centroid`, `values` (descending) and `axes` (columns) are the suspect's moments.
    The identity comes first.
    """
    signature = values / values.sum()  # moment shape, independent of scale and pose

    # The whole original first, then the parts whose moment shape is closest.
    part_centroids, part_covariances = _part_moments(target.coarse.points[:_MOMENT_SAMPLES])
    part_values, part_axes = np.linalg.eigh(part_covariances)
    part_values, part_axes = part_values[:, ::-1], part_axes[:, :, ::-1]
    part_signatures = part_values / part_values.sum(axis=1, keepdims=True)
    best = np.argsort(np.abs(part_signatures - signature).sum(axis=1))[:_KEPT_PARTS]
    whole_values, whole_axes = _principal_axes(target.moments[1])
    centroids = np.vstack([target.moments[0], part_centroids[best]])
    spreads = np.concatenate([[whole_values.sum()], part_values[best].sum(axis=1)])
    all_axes = np.concatenate([whole_axes[None], part_axes[best]])
    signatures = np.vstack([whole_values / whole_values.sum(), part_signatures[best]])

    # Proper assignments of the suspect's axes to each part's axes: any sign, but the
    # axes may only swap when their spreads are similar, which keeps the count low.
    # The whole original tries all 24.
    log_mismatch = np.abs(
        np.log(np.maximum(signatures[:, None, :], 1e-12)) - np.log(np.maximum(signature[_MAP_ORDERS], 1e-12))
    ).max(axis=2)
    proper = (np.linalg.det(all_axes)[:, None] * np.linalg.det(axes) * _MAP_DETS) > 0
    plausible = (log_mismatch < np.log(_AXIS_SWAP_RATIO)) | _MAP_KEEPS_ORDER
    plausible[0] = True
    part, map_index = np.nonzero(proper & plausible)
    rotations = all_axes[part] @ _AXIS_MAPS[map_index] @ axes.T
    scales = np.sqrt(spreads[part] / values.sum())
    translations = centroids[part] - scales[:, None] * (rotations @ centroid)
    return _Batch(
        np.concatenate([np.eye(3)[None], rotations]),
        np.concatenate([[1.0], scales]),
        np.concatenate([np.zeros((1, 3)), translations]),
    )


class _Batch:
    """Several similarity transforms as stacked arrays, for vectorised ICP."""

    def __init__(self, rotations, scales, translations):
        self.rotations, self.scales, self.translations = rotations, scales, translations

    @classmethod
    def of(cls, transform):
        return cls(transform.rotation[None], np.array([transform.scale]), transform.translation[None])

    def __len__(self):
        return len(self.scales)

    def take(self, index):
        """The transforms at `index` (a copy)."""
        return _Batch(self.rotations[index].copy(), self.scales[index].copy(), self.translations[index].copy())

    def put(self, index, other):
        """Overwrite the transforms at `index` with those of `other`."""
        self.rotations[index], self.scales[index], self.translations[index] = (
            other.rotations, other.scales, other.translations
        )

    def after(self, first):
        """Pairwise composition: apply `first`, then these transforms."""
        return _Batch(
            self.rotations @ first.rotations,
            self.scales * first.scales,
            self.scales[:, None] * np.einsum("kij,kj->ki", self.rotations, first.translations) + self.translations,
        )

    def similarity(self, k):
        return Similarity(self.rotations[k], float(self.scales[k]), self.translations[k])

    def apply(self, points):
        """(k, n, 3): every transform applied to the same points."""
        moved = np.einsum("kij,nj->kni", self.rotations, points)
        return self.scales[:, None, None] * moved + self.translations[:, None]


def _scores(residuals, scales, radius):
    """Trimmed RMS residual of each start in the suspect's own units, per RMS radius.

    Measuring in suspect units keeps a start from scoring well just by shrinking the
    suspect; trimming keeps outliers and cropped-away parts from deciding.
    """
    kept = np.sort(residuals, axis=1)[:, : max(1, int(_SCORE_QUANTILE * residuals.shape[1]))]
    return np.sqrt(np.mean(kept**2, axis=1)) / (scales * radius)


def _raw_scores(surface, probe, starts, radius):
    """Score every start by nearest-sample distances, in one batched query."""
    moved = starts.apply(probe).reshape(-1, 3)
    bound = _SEARCH_BOUND * radius * np.median(starts.scales)
    distance = _query(surface.tree, moved, distance_upper_bound=bound)[0]
    return _scores(np.minimum(distance, bound).reshape(len(starts), -1), starts.scales, radius)


def _distinct(starts, scores, count, radius):
    """Indices of the `count` best-scoring starts, skipping near-duplicates of chosen ones."""
    chosen = []
    for index in np.argsort(scores):
        if chosen:
            # cos of the angle between rotations a and b is (trace(a b^T) - 1) / 2.
            cos = (np.einsum("ij,kij->k", starts.rotations[index], starts.rotations[chosen]) - 1) / 2
            same = (
                (cos > np.cos(np.radians(_DISTINCT_DEGREES)))
                & (np.abs(np.log(starts.scales[chosen] / starts.scales[index])) < 0.1)
                & (np.linalg.norm(starts.translations[chosen] - starts.translations[index], axis=1)
                   < 0.1 * radius * starts.scales[index])
            )
            if same.any():
                continue
        chosen.append(index)
        if len(chosen) == count:
            break
    return np.array(chosen)


def _icp(surface, points, starts, iterations, tolerance, point_weight, floor, bound=np.inf):
    """Trimmed point-to-plane ICP with scale, for a batch of starts at once.

    Returns the refined batch and the number of iterations run. Each start stops on
    its own when its step falls below `tolerance` (relative to the points' RMS radius).
    Points farther than `bound` from the surface are ignored.
    """
    current = starts.take(slice(None))  # a copy, updated in place
    active = np.ones(len(starts), dtype=bool)
    smallest = np.full(len(starts), np.inf)
    stalled = np.zeros(len(starts), dtype=int)
    done = 0
    while done < iterations and active.any():
        done += 1
        k = np.flatnonzero(active)
        moved = current.take(k).apply(points)
        residual, offset, normal, has_normal = surface.match(moved.reshape(-1, 3), bound)
        residual, has_normal = residual.reshape(moved.shape[:2]), has_normal.reshape(moved.shape[:2])
        offset, normal = offset.reshape(moved.shape), normal.reshape(moved.shape)
        # The suspect should lie on the original, so most of its points must be fitted:
        # never trim more than a tenth; this keeps ICP out of partial-fit minima.
        trim = np.maximum(_TRIM_FACTOR * np.median(residual, axis=1), np.quantile(residual, _KEEP_QUANTILE, axis=1))
        trim = np.maximum(trim, floor)
        weight = ((residual <= trim[:, None]) & (residual < bound)).astype(float)
        # A start that lost (almost) all its points has nothing left to fit: drop it.
        lost = weight.sum(axis=1) < 10
        active[k[lost]] = False
        if lost.all():
            break
        k, moved, offset, normal, has_normal, weight = (
            a[~lost] for a in (k, moved, offset, normal, has_normal, weight)
        )
        step, size = _similarity_steps(moved, offset, normal, has_normal, weight, point_weight)
        current.put(k, step.after(current.take(k)))
        # On noisy data, switching nearest neighbours end in a small limit cycle
        # instead of a fixed point: a start also stops once its steps stop shrinking.
        improved = size < smallest[k]
        smallest[k] = np.where(improved, size, smallest[k])
        stalled[k] = np.where(improved, 0, stalled[k] + 1)
        active[k] = (size >= tolerance) & (stalled[k] < _STALL_ITERATIONS)
    return current, done


def _similarity_steps(moved, offset, normal, has_normal, weight, point_weight):
    """One Gauss-Newton step of the point-to-plane + point-to-point similarity fit.

    For each start the update is ``y -> c + (1 + sigma) R(omega) (y - c) + tau`` about
    the weighted centroid c, solved in units of the points' RMS radius so that the
    seven unknowns are of similar size. A small point-to-point term keeps the problem
    well posed where the surface is flat; points without a normal use it fully.
    Returns the steps as a batch and their sizes.
    """
    total = weight.sum(axis=1)
    centre = np.einsum("kn,kni->ki", weight, moved) / total[:, None]
    p = moved - centre[:, None]
    unit = np.sqrt(np.einsum("kn,kni,kni->k", weight, p, p) / total)
    unit[unit == 0] = 1.0
    p, e = p / unit[:, None, None], offset / unit[:, None, None]

    # Point-to-plane rows: n . (e + omega x p + tau + sigma p), unknowns (omega, tau, sigma).
    plane = np.concatenate([np.cross(p, normal), normal, np.sum(normal * p, axis=2)[..., None]], axis=2)
    weighted = plane * (weight * has_normal)[..., None]
    hessian = weighted.transpose(0, 2, 1) @ plane
    gradient = np.einsum("kni,kn->ki", weighted, np.sum(normal * e, axis=2))

    # Point-to-point rows, one per axis: e_a + (omega x p)_a + tau_a + sigma p_a.
    point_weight = weight * np.where(has_normal, point_weight, 1.0)
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    zero, one = np.zeros_like(px), np.ones_like(px)
    rows = (
        (zero, pz, -py, one, zero, zero, px),
        (-pz, zero, px, zero, one, zero, py),
        (py, -px, zero, zero, zero, one, pz),
    )
    for axis, row in enumerate(rows):
        row = np.stack(row, axis=2)
        weighted = row * point_weight[..., None]
        hessian += weighted.transpose(0, 2, 1) @ row
        gradient += np.einsum("kni,kn->ki", weighted, e[..., axis])

    hessian += 1e-12 * np.trace(hessian, axis1=1, axis2=2)[:, None, None] * np.eye(7)  # rank guard only
    theta = -np.linalg.solve(hessian, gradient[..., None])[..., 0]

    # Limit far-from-linear steps; near convergence they are tiny and untouched.
    angle, sigma = np.linalg.norm(theta[:, :3], axis=1), np.abs(theta[:, 6])
    theta /= np.maximum(np.maximum(angle / _MAX_STEP_ANGLE, sigma / _MAX_STEP_SCALE), 1.0)[:, None]
    rotation = _rotations_from_vectors(theta[:, :3])
    scale = 1.0 + theta[:, 6]
    translation = centre + theta[:, 3:6] * unit[:, None] - scale[:, None] * np.einsum("kij,kj->ki", rotation, centre)
    return _Batch(rotation, scale, translation), np.linalg.norm(theta, axis=1)


def _exact_finish(target, points, transform):
    """Umeyama on nearest-vertex pairs when the suspect's vertices sit on the original's.

    For an exact copy the pairs are the true correspondences and the fit is exact to
    machine precision, which point-to-plane ICP only approaches. Returns the transform
    and the number of fits; fitting stops once the pairs no longer change.
    """
    distance, index = _query(target.vertex_tree, transform.apply(points))
    if np.median(distance) >= _EXACT_MEDIAN * target.edge:
        return transform, 0
    fits, previous = 0, None
    while fits < _EXACT_ITERATIONS:
        pair = distance < _EXACT_PAIR * target.edge
        partners = np.where(pair, index, -1)
        if pair.sum() < 3 or (previous is not None and np.array_equal(partners, previous)):
            break
        transform = _umeyama(points[pair], target.vertices[index[pair]])
        fits, previous = fits + 1, partners
        distance, index = _query(target.vertex_tree, transform.apply(points))
    return transform, fits
