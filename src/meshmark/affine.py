"""Affine registration: undo an invertible affine map (anisotropic scale, shear, reflection) that
a similarity cannot.

CAD and slicing tools scale parts per axis in one click; a similarity-only registration then
leaves a residual of several per cent of the diagonal and the detector reads noise. The
similarity stays the default model and the first try (``registration.register``); the affine
model is used only when the data says the map is not a similarity:

1. The similarity result is refined as a general affine map (trimmed point-to-plane ICP with a
   12-parameter update; on a suspect with the original's connectivity, the closed-form least
   squares fit on the vertex pairs).
2. If that fit is poor (a large affine map can take the similarity search to a wrong pose, and a
   reflection is no rotation at all), the suspect and the original are whitened by their surface
   moments, which turns any affine map between them into an orthogonal one; the similarity search
   runs on the whitened pair (and on the mirrored whitened suspect, for a reflection), and the
   result, mapped back, is refined as in 1.
3. The affine map replaces the similarity only if it fits the suspect at least ``GAIN`` times
   better (trimmed RMS distance to the original surface, measured in the suspect's own units so
   that shrinking the suspect cannot help) and its singular values stay within ``MAX_CONDITION``
   of each other. Noise, smoothing and remeshing leave a residual that an affine map cannot
   explain much better than a similarity; an affine map leaves one that it explains to the noise
   level.

No step sees the key, so the false-positive bound of the decision stays exact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import bbox_diagonal, same_array
from .registration import (Similarity, _query, _subsample, _surface_moments, _Target,
                           _TRIM_FACTOR, _KEEP_QUANTILE, _POINT_WEIGHT_FINE, _SCORE_QUANTILE, _SEARCH_BOUND, register)

# The affine fit must beat the similarity's trimmed RMS residual by this factor ...
GAIN = 2.0
# ... with singular values no farther apart than this ratio (a map that flattens the suspect
# can fit a surface patch arbitrarily well).
MAX_CONDITION = 4.0
# A similarity whose residual is above this share of the diagonal gets the whitened starts too,
# unless an affine fit from its pose is already this many times better.
POOR_FIT = 2e-3
CLEAR = 10.0
# The refinement from the similarity's own pose stops after its coarse iterations (on a tenth of
# the points) when they fit those points less than this many times better than the similarity
# does: the fine iterations only polish a converged fit, and no polish takes it the rest of the way
# to GAIN (a map that is not a similarity fits many times better already there).
EARLY_GAIN = GAIN ** 0.5
_ITERATIONS = 100
_TOLERANCE = 1e-10
_MAX_STEP = 0.2  # largest linear change per ICP step (Frobenius norm)
_FINE_POINTS = 20_000
_DECISION_PAIRS = 100_000  # vertex pairs the same-connectivity decision is made on (_by_pairs)


@dataclass(frozen=True, eq=False)
class Affine:
    """``x -> matrix @ x + translation``: maps suspect coordinates into the original's frame."""

    matrix: np.ndarray
    translation: np.ndarray

    @classmethod
    def of(cls, similarity):
        return cls(similarity.scale * similarity.rotation, similarity.translation)

    def apply(self, points):
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, 3)
        columns = np.ascontiguousarray(flat.T)
        out = np.empty_like(flat)
        for axis, (row, t) in enumerate(zip(self.matrix, self.translation)):
            out[:, axis] = row[0] * columns[0] + row[1] * columns[1] + row[2] * columns[2] + t
        return out.reshape(points.shape)

    @property
    def singular_values(self):
        return np.linalg.svd(self.matrix, compute_uv=False)

    def report(self):
        """The registration report's fields: the rotation and the mean scale of the nearest
        similarity (polar decomposition), and the map itself."""
        u, s, vt = np.linalg.svd(self.matrix)
        rotation = u @ vt
        reflected = bool(np.linalg.det(rotation) < 0)
        if reflected:
            rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
        return {
            "rotation_degrees": float(Similarity(rotation, 1.0, np.zeros(3)).angle_degrees),
            "scale": float(np.prod(s) ** (1 / 3)),
            "translation": [float(t) for t in self.translation],
            "model": "affine",
            "matrix": [[float(x) for x in row] for row in self.matrix],
            "singular_values": [float(x) for x in s],
            "reflected": reflected,
        }


@dataclass(frozen=True, eq=False)
class AffineFit:
    """What :func:`fit_affine` found: the map (None when the similarity stays), the trimmed RMS
    residuals of both models as fractions of the diagonal, and the starts tried."""

    transform: Affine | None
    similarity_rms: float
    affine_rms: float
    starts: int


def fit_affine(suspect_vertices, suspect_faces, original_vertices, original_faces, similarity, *, rng=None):
    """Decide whether the suspect is an affine (not similar) image of the original, and find the map.

    Parameters
    ----------
    suspect_vertices, suspect_faces, original_vertices, original_faces : arrays
        As for :func:`meshmark.registration.register`.
    similarity : Similarity
        The similarity registration of the suspect (suspect -> original).

    Returns
    -------
    AffineFit
        ``transform`` is the affine map to use instead of the similarity, or None.
    """
    suspect = np.asarray(suspect_vertices, dtype=float)
    original = np.asarray(original_vertices, dtype=float)
    faces = None if suspect_faces is None else np.asarray(suspect_faces)
    rng = np.random.default_rng(0 if rng is None else rng)
    start = Affine.of(similarity)
    if faces is not None and len(suspect) == len(original) and same_array(faces, original_faces):
        return _by_pairs(suspect, original, start)
    target = _Target(original, np.asarray(original_faces, dtype=np.int64), rng)
    fine = suspect[_subsample(len(suspect), _FINE_POINTS, rng)]
    radius = _radius(fine)
    base = _score(target, fine, start, radius)
    candidates = [_refine(target, fine, start, against=start)]
    scores = [_score(target, fine, candidates[0], radius) if _well_conditioned(candidates[0]) else np.inf]
    # A poor similarity gets the whitened starts, unless the refined one already fits CLEAR
    # times better (a small affine map, found from the similarity's pose).
    if (base > POOR_FIT * target.diagonal or base > GAIN * scores[0]) and not scores[0] * CLEAR <= base:
        for mirrored in (False, True):
            whitened = _whitened_start(suspect, faces, target, original, original_faces, mirrored, rng)
            if whitened is not None:
                candidates.append(_refine(target, fine, whitened))
                scores.append(_score(target, fine, candidates[-1], radius) if _well_conditioned(candidates[-1]) else np.inf)
                if scores[-1] * CLEAR <= base:
                    break
    starts = len(candidates)
    best = int(np.argmin(scores))
    chosen = candidates[best] if scores[best] * GAIN <= base else None
    return AffineFit(chosen, base / target.diagonal, scores[best] / target.diagonal, starts)


def _radius(points):
    return float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))


def _well_conditioned(transform):
    s = transform.singular_values
    return s[-1] > 0 and s[0] / s[-1] <= MAX_CONDITION


def _mean_scale(transform):
    return float(abs(np.linalg.det(transform.matrix)) ** (1 / 3))


def _score(target, points, transform, radius):
    """Trimmed RMS point-to-plane residual, in the suspect's units times the similarity's mean
    scale (so shrinking the suspect does not score better), as a distance in the original."""
    residual = target.dense.residuals(transform.apply(points))
    kept = np.sort(residual)[: max(1, int(_SCORE_QUANTILE * len(residual)))]
    return float(np.sqrt(np.mean(kept**2))) / max(_mean_scale(transform), 1e-300)


def _by_pairs(suspect, original, start):
    """Same connectivity: the closed-form affine fit on the vertex pairs, against the similarity.

    The decision is made on an even stride of about ``_DECISION_PAIRS`` pairs: 12 parameters need
    far fewer rows than a 10^6-vertex mesh has, and ``GAIN`` tests a ratio of two RMS residuals,
    which the stride estimates closely. Only a map chosen there is fitted (and decided) again on
    all pairs, so the map used is the fit of every pair, as before."""
    diagonal = bbox_diagonal(original)  # np.ptp over axis 0 is 10 x slower
    stride = max(1, len(suspect) // _DECISION_PAIRS)
    fit = _pairs_decision(suspect[::stride], original[::stride], start, diagonal)
    if fit.transform is not None and stride > 1:
        fit = _pairs_decision(suspect, original, start, diagonal)
    return fit


def _pairs_decision(suspect, original, start, diagonal):
    """The affine fit of the pairs and whether it beats the similarity ``start`` (:func:`_by_pairs`)."""

    def rms(transform, inside=None):
        residual = np.linalg.norm(transform.apply(suspect) - original, axis=1)
        inside = residual <= max(_TRIM_FACTOR * np.median(residual), 1e-12 * diagonal) if inside is None else inside
        return float(np.sqrt(np.mean(residual[inside] ** 2))), inside

    base, inside = rms(start)
    fitted = _least_squares(suspect[inside], original[inside])
    residual, inside = rms(fitted)
    fitted = _least_squares(suspect[inside], original[inside])
    score = rms(fitted, inside)[0] / max(_mean_scale(fitted), 1e-300)
    base /= max(_mean_scale(start), 1e-300)
    chosen = fitted if _well_conditioned(fitted) and score * GAIN <= base else None
    return AffineFit(chosen, base / diagonal, score / diagonal, 1)


def _least_squares(source, target):
    """The affine map taking paired ``source`` points onto ``target`` (least squares)."""
    s_ref, t_ref = source.mean(axis=0), target.mean(axis=0)
    x, y = source - s_ref, target - t_ref
    solution, *_ = np.linalg.lstsq(x, y, rcond=None)  # x @ solution = y
    matrix = solution.T
    return Affine(matrix, t_ref - matrix @ s_ref)


def _whitened_start(suspect, faces, target, original, original_faces, mirrored, rng):
    """An affine start from the similarity registration of the moment-whitened suspect onto the
    moment-whitened original (mirrored first, for a reflection)."""
    s_centre, s_cov = _surface_moments(suspect, faces if faces is not None else np.zeros((0, 3), np.int64), rng)
    o_centre, o_cov = target.moments
    try:
        s_half_inv = _power(s_cov, -0.5)
        o_half, o_half_inv = _power(o_cov, 0.5), _power(o_cov, -0.5)
    except np.linalg.LinAlgError:
        return None
    flip = np.diag([-1.0, 1.0, 1.0]) if mirrored else np.eye(3)
    to_white = flip @ s_half_inv
    white_suspect = (suspect - s_centre) @ to_white.T
    white_original = (original - o_centre) @ o_half_inv.T
    white_faces = faces if faces is None or not mirrored else faces[:, ::-1]
    try:
        found = register(white_suspect, white_faces, white_original, original_faces, rng=rng).transform
    except Exception:  # a degenerate whitened pair: no start from here
        return None
    # original = o_centre + o_half (k R to_white (s - s_centre) + t)
    matrix = o_half @ (found.scale * found.rotation) @ to_white
    translation = o_centre + o_half @ found.translation - matrix @ s_centre
    return Affine(matrix, translation)


def _power(covariance, exponent):
    values, vectors = np.linalg.eigh(covariance)
    if not np.all(values > 1e-300):
        raise np.linalg.LinAlgError("singular moments")
    return (vectors * values**exponent) @ vectors.T


def _refine(target, points, start, against=None):
    """Trimmed point-to-plane ICP over general affine maps from ``start``, then, when the suspect's
    vertices sit on the original's, least-squares fits on nearest-vertex pairs. With ``against``
    (the similarity, as an Affine), the iterations on all the points are left out when those on a
    tenth of them fit those points less than ``EARLY_GAIN`` times better than it (the map would
    not be chosen)."""
    current = start
    # Most iterations on a tenth of the points, the last ones on all of them.
    # (far points are not searched for: a bounded query is much cheaper than a long one).
    coarse = points[:: max(1, len(points) // 2_000)]
    bound = _SEARCH_BOUND * _radius(target.vertices)
    current = _icp(target, coarse, current, _ITERATIONS, bound)
    if against is None or not _score(target, coarse, current, 1.0) * EARLY_GAIN > _score(target, coarse, against, 1.0):
        current = _icp(target, points, current, 20, bound)
    return _pairs_finish(target, points, current)


def _icp(target, points, current, iterations, bound):
    smallest, stalled = np.inf, 0
    for _ in range(iterations):
        moved = current.apply(points)
        residual, offset, normal, has_normal = target.dense.match(moved, bound)
        trim = max(_TRIM_FACTOR * np.median(residual), np.quantile(residual, _KEEP_QUANTILE), target.floor)
        weight = ((residual <= trim) & (residual < bound)).astype(float)
        if weight.sum() < 12:
            break
        step, size = _affine_step(moved, offset, normal, has_normal, weight)
        current = Affine(step.matrix @ current.matrix, step.matrix @ current.translation + step.translation)
        if size < smallest:
            smallest, stalled = size, 0
        else:
            stalled += 1
        if size < _TOLERANCE or stalled >= 5:
            break
    return current


def _pairs_finish(target, points, transform):
    """Least-squares affine fits on nearest-vertex pairs when most suspect vertices sit on the
    original's (an affine image of the original's own vertices): exact, as ICP only approaches."""
    distance, index = _query(target.vertex_tree, transform.apply(points))
    if np.median(distance) >= 0.2 * target.edge:
        return transform
    previous = None
    for _ in range(20):
        pair = distance < 0.3 * target.edge
        partners = np.where(pair, index, -1)
        if pair.sum() < 12 or (previous is not None and np.array_equal(partners, previous)):
            break
        transform, previous = _least_squares(points[pair], target.vertices[index[pair]]), partners
        distance, index = _query(target.vertex_tree, transform.apply(points))
    return transform


def _affine_step(moved, offset, normal, has_normal, weight):
    """One Gauss-Newton step ``y -> y + B (y - c) + tau`` of the trimmed point-to-plane fit (with a
    small point-to-point share that keeps flat regions well posed), in units of the points' RMS
    radius. Returns the step as an Affine and its size."""
    total = weight.sum()
    centre = weight @ moved / total
    p = moved - centre
    unit = float(np.sqrt(weight @ np.sum(p * p, axis=1) / total)) or 1.0
    p, e = p / unit, offset / unit
    # Point-to-plane rows: n . e + sum_ij n_i B_ij p_j + n . tau.
    plane = np.concatenate([(normal[:, :, None] * p[:, None, :]).reshape(-1, 9), normal], axis=1)
    w_plane = weight * has_normal
    hessian = (plane * w_plane[:, None]).T @ plane
    gradient = (plane * w_plane[:, None]).T @ np.sum(normal * e, axis=1)
    w_point = weight * np.where(has_normal, _POINT_WEIGHT_FINE, 1.0)
    for axis in range(3):
        row = np.zeros((len(p), 12))
        row[:, 3 * axis: 3 * axis + 3] = p
        row[:, 9 + axis] = 1.0
        hessian += (row * w_point[:, None]).T @ row
        gradient += (row * w_point[:, None]).T @ e[:, axis]
    hessian += 1e-12 * np.trace(hessian) * np.eye(12)
    theta = -np.linalg.solve(hessian, gradient)
    b, tau = theta[:9].reshape(3, 3), theta[9:]
    size = float(np.linalg.norm(theta))
    shrink = max(1.0, np.linalg.norm(b) / _MAX_STEP)
    b, tau = b / shrink, tau / shrink
    linear = np.eye(3) + b
    return Affine(linear, centre + unit * tau - linear @ centre), size
