"""Linear smoothing on a triangle mesh, and the detector's answer to it.

Laplacian, Taubin and most other smoothing filters move every vertex by a fixed linear
combination of its neighbours, the same for x, y and z. A smoothed copy of a watermarked mesh is
then ``p(M) (original + watermark) = p(M) original + p(M) watermark`` for some polynomial ``p`` in
a mesh operator ``M``. Smoothing moves the original itself by far more than the watermark (about
ten times after 50 Laplacian iterations at the benchmark's lambda of 0.03); that change, not the
loss of watermark energy, is what drowns the watermark. The detector has the original, so it can
compute ``p(M) original`` for many filters, fit the suspect by a combination of them, and subtract
the fit: what is left is ``p(M) watermark`` plus a small fitting error.

The fit uses powers of two lazy random walks (uniform and cotangent weights), which span the
polynomial filters of both weightings up to a high degree. It is made twice: the second time
each vertex weighs by the inverse of what the first fit left near it, so that where a smoother
outside the family moved the surface most (curved parts) does not decide the fit of the flat
parts. It uses only the original and the suspect, never the key, so it changes no false-positive
probability: the chips stay independent of whatever the fit leaves.

The fits also hold the changes of one non-linear smoother, the cotangent Laplacian whose weights
are made again from the vertices at every step (as MeshLab's and most tools' cotangent smoothing
does): on a curved scan its response departs from any power of the original's fixed-weight walk
by more than the mark (:func:`remade_cotangent_changes`); and of a feature-preserving one, the
two-step smoother (Taubin 2001; Belyaev and Ohtake 2003) whose normal smoothing averages each
face with the faces sharing a vertex with it that are stored at or before it
(:func:`two_step_smoothing`, :func:`two_step_changes`): its output depends on the order of the
faces by about its own size, and the original's face order is the suspect's. The fit on the
vertices holds the remade cotangent changes always and the two-step ones when the rest leaves
much of the change (:data:`TWO_STEP_GATE`); the fit along the rays holds those the fit on the
vertices held, after it was taken out. On request (``regions``), the fit on the vertices is made
again with local coefficients, each column times each of a few smooth weights over the surface
(:func:`region_weights`); off by default, measured and not adopted (``docs/scheme.md``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse

from ._threads import on_threads
from .geometry import bbox_diagonal, locality_order

try:  # the kernel behind scipy's `csr_matrix @ dense`, called with an output made once
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # another scipy: `@` (the same sums)
    _csr_matvecs = None

# Powers of the lazy walks (I + P) / 2 that make up the fit. Power 64 of the uniform walk is
# about 1,000 Laplacian iterations at lambda 0.03; denser low powers follow light smoothing.
POWERS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)
# A suspect is treated as smoothed only if one step of the uniform walk explains this share of
# its deviation from the original (noise, quantisation and the watermark itself explain ~0).
GATE_SHARE = 0.005
# The test looks at no more vertices than this (an even stride of them on larger meshes).
GATE_VERTICES = 100_000
# ... and the whole fit this share: otherwise the suspect is left as it is.
MIN_EXPLAINED = 0.1
# Changes with an RMS below this share of the bbox diagonal are float rounding, not smoothing.
ROUNDING = 1e-12
# The least-squares fit needs no more rows than this many vertices (a deterministic stride).
FIT_VERTICES = 200_000
# The fit along the rays first takes the walks' powers up to the first of these depths, and goes to
# the next one only while the powers the last one added cut the first fit's residual (on its
# stride of rows) by at least DEPTH_GAIN of it: a copy whose change only a deep smoothing explains
# gets every power, a lightly smoothed or simplified one stops early (a quarter of the products).
RAY_DEPTHS = (16, 32, 64)
DEPTH_GAIN = 1e-3
# The fit is made a second time with each row weighted by the inverse of the first fit's local
# squared residual: its mean over this many steps of the lazy uniform walk, plus this share of
# its median (so that a spot the first fit met exactly gets no unbounded weight).
REWEIGHT_STEPS = 8
REWEIGHT_FLOOR = 0.01
# The fit on the vertices also holds the change the cotangent Laplacian with remade weights
# (a full step to the weighted neighbours' mean, weights unclipped) makes to the original after
# each of these step counts.
REMADE_STEPS = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20)
# The fit on the vertices also holds the changes of the two-step smoother (normal smoothing over a
# one-sided, storage-order neighbourhood, then a vertex fit; :func:`two_step_smoothing`) after
# each of these outer step counts, at this threshold (degrees) and these inner step counts.
TWO_STEP_STEPS = (1, 2, 3, 4)
TWO_STEP_THRESHOLD = 60.0
TWO_STEP_NORMAL_STEPS = 20
TWO_STEP_FIT_STEPS = 20
# ... but only when the fit without them leaves more than this share of the suspect's change
# (of unmarked copies, MeshLab's linear and cotangent smoothers leave at most 0.17 of it on
# bunny, horse and venus_head, its two-step smoothing at least 0.48, a smoothing plus noise
# ~0.9; the mark adds what no smoothing explains, so a lightly smoothed marked copy passes too).
TWO_STEP_GATE = 0.3


def umbrella(n, faces):
    """Sparse (n, n) operator giving each vertex the mean of its neighbours (uniform weights).

    A vertex without neighbours maps to itself, so the Laplacian leaves it in place.

    Examples
    --------
    >>> import numpy as np
    >>> walk = umbrella(3, np.array([[0, 1, 2]]))
    >>> walk @ np.array([0.0, 3.0, 6.0])
    array([4.5, 3. , 1.5])
    """
    faces = np.asarray(faces, dtype=np.int64)
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges = edges[edges[:, 0] != edges[:, 1]]  # degenerate faces must not add self-loops
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    adjacency.data[:] = 1.0  # an edge shared by several faces counts once
    return _row_normalised(adjacency)


def cotangent(vertices, faces):
    """Sparse (n, n) operator giving each vertex the cotangent-weighted mean of its neighbours.

    Negative weights (opposite angles summing past 180 degrees) are clipped to zero, so the
    operator stays an averaging one; vertices without a positive weight map to themselves.
    """
    return _row_normalised(_cotangent_weights(vertices, faces))


def _cotangent_weights(vertices, faces):
    """The clipped cotangent weight of each directed edge, (n, n) CSR with sorted indices and
    duplicates summed (zero weights kept)."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    rows, cols, weights = [], [], []
    for corner, cot in enumerate(_signed_cotangents(vertices, faces)):  # the angle at k faces edge ij
        i, j = faces[:, corner], faces[:, (corner + 1) % 3]
        rows += [i, j]
        cols += [j, i]
        weights += [cot, cot]
    weights = np.maximum(np.concatenate(weights), 0.0)
    return scipy.sparse.csr_matrix((weights, (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _row_normalised(matrix):
    degree = np.asarray(matrix.sum(axis=1)).ravel()
    isolated = ~(degree > 0)
    inverse = np.where(isolated, 0.0, 1.0 / np.where(isolated, 1.0, degree))
    return (scipy.sparse.diags(inverse) @ matrix + scipy.sparse.diags(isolated.astype(float))).tocsr()


@dataclass
class Cancellation:
    """What :func:`cancel_smoothing` did.

    ``vertices`` is the suspect with the fitted smoothing of the original taken out (the suspect
    itself when ``applied`` is False); ``explained`` is the share of the suspect's squared
    deviation from the original that the fit explains.
    """

    vertices: np.ndarray
    applied: bool
    explained: float
    two_step: bool = False  # whether the fit held :func:`two_step_changes` (see TWO_STEP_GATE)
    regions: bool = False  # whether the fit had local coefficients (see REGION_GATE)


def lazy_walks(vertices, faces):
    """The two smoothing families the fits use: ``(I + P) / 2`` for the uniform and the
    cotangent averaging operator ``P`` (build once per original, reuse for every suspect).

    Both are made from one sparse matrix of the faces' directed edges (the cotangent weights'
    own), whose pattern the uniform operator shares, with the arithmetic of
    ``_lazy(umbrella(...))`` and ``_lazy(cotangent(...))``: the same matrices, bit for bit."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    if len(faces) == 0:
        return [_lazy(umbrella(n, faces)), _lazy(cotangent(vertices, faces))]
    weights = _cotangent_weights(vertices, faces)
    rows = np.repeat(np.arange(n), np.diff(weights.indptr))
    cols = weights.indices
    # Uniform: each edge once, no self-loops (a degenerate face's), all of weight 1.
    uniform = rows != cols
    return [_lazy_of(n, rows[uniform], cols[uniform], np.ones(int(uniform.sum()))),
            _lazy_of(n, rows, cols, weights.data)]


def _lazy_of(n, rows, cols, values):
    """``_lazy(_row_normalised(M))`` for the (n, n) matrix ``M`` of entries ``values`` at the
    sorted, distinct ``(rows, cols)``, explicit zeros included, with scipy's arithmetic: row sums
    by scipy, zero products dropped as its sparse products drop them, entries in column order."""
    matrix = scipy.sparse.csr_matrix((values, cols, np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))])),
                                     shape=(n, n))
    matrix.has_sorted_indices = True
    degree = np.asarray(matrix.sum(axis=1)).ravel()
    isolated = ~(degree > 0)
    inverse = np.where(isolated, 0.0, 1.0 / np.where(isolated, 1.0, degree))
    walk = inverse[rows] * values
    off = (walk != 0) & (rows != cols)
    # The diagonal: 1 (the identity) plus the walk's own entry there, if any.
    diagonal = np.zeros(n)
    own = (walk != 0) & (rows == cols)
    diagonal[rows[own]] = walk[own]
    diagonal = np.where(isolated, diagonal + 1.0, diagonal)  # diags(isolated) added to the walk
    present = isolated.copy()
    present[rows[own]] = True
    diagonal = np.where(present, 1.0 + diagonal, 1.0)
    rows, cols, walk = rows[off], cols[off], walk[off]
    # Each row's diagonal goes after its entries left of it: position = entry index + row.
    before = np.bincount(rows[cols < rows], minlength=n)
    counts = np.bincount(rows, minlength=n)
    indptr = np.concatenate([[0], np.cumsum(counts + 1)])
    size = indptr[-1]
    data, indices = np.empty(size), np.empty(size, dtype=np.int32 if n < 2**31 else np.int64)
    slot = np.arange(len(rows)) + rows + (cols > rows)
    data[slot], indices[slot] = 0.5 * (0.0 + walk), cols
    place = indptr[:-1] + before
    data[place], indices[place] = 0.5 * diagonal, np.arange(n)
    lazy = scipy.sparse.csr_matrix((data, indices, indptr), shape=(n, n))
    lazy.has_sorted_indices = True
    return lazy


def _smoothing_columns(walks, original, column):
    """``column(change)`` of each change of :func:`_smoothings`, in its order, each walk's
    powers on a thread of their own (:func:`meshmark._threads.on_threads`)."""
    per_walk = on_threads([lambda walk=walk: [column(change) for change in _smoothings([walk], original)]
                            for walk in walks])
    return [values for columns in per_walk for values in columns]


def cancel_smoothing(suspect, original, faces, walks=None, step=None, reweight=True, remade=None, two_step=None,
                     regions=0):
    """Take the smoothing of the original out of a suspect that shares its connectivity.

    Parameters
    ----------
    suspect, original : (n, 3) float arrays
        The suspect, registered into the original's frame, and the original; row i of both is
        the same vertex.
    faces : (m, 3) int array
        The connectivity both share.
    walks : list of sparse matrices, or a callable returning it, optional
        :func:`lazy_walks` of the original; a callable is called only if the suspect looks
        smoothed (building them costs about a second per million vertices).
    step : (n, 3) float array, optional
        :func:`first_step` of the original, when already computed.
    reweight : bool
        Fit a second time with each vertex weighted by the inverse of the first fit's local
        squared residual (:data:`REWEIGHT_STEPS`).
    remade : list of (n, 3) arrays, or a callable returning it, optional
        :func:`remade_cotangent_changes` of the original, more columns of the fit; a callable
        is called only if the suspect looks smoothed; None makes them here (then), ``[]`` fits
        without them.
    two_step : list of (n, 3) arrays, or a callable returning it, optional
        :func:`two_step_changes` of the original, more columns of a second fit made only if the
        first (walks and ``remade``) leaves more than :data:`TWO_STEP_GATE` of the change; a
        callable is called only then; None makes them here (then), ``[]`` never fits them.
    regions : int
        When more than 1 and the fit (with the two-step columns if made) leaves more than
        :data:`REGION_GATE` of the change, fit again with local coefficients: every column times
        each of ``regions`` smooth weights (:func:`region_weights`). Off (0) by default:
        measured on MeshLab's smoothers, it gains on some and loses on others
        (``docs/scheme.md``, "Local coefficients: measured, not adopted").

    Returns
    -------
    Cancellation
        ``original + (suspect - fit)`` where the fit is the least-squares combination of the
        original, its smoothings and a translation; unchanged unless the suspect looks smoothed.

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> sphere = trimesh.creation.icosphere(subdivisions=3)
    >>> original = sphere.vertices * (1 + 0.05 * np.sin(7 * sphere.vertices[:, :1]))
    >>> mark = 1e-4 * np.random.default_rng(0).choice([-1.0, 1.0], size=(len(original), 1)) * original
    >>> walk = umbrella(len(original), sphere.faces)
    >>> smoothed = original + mark
    >>> for _ in range(50):
    ...     smoothed = smoothed + 0.03 * (walk @ smoothed - smoothed)
    >>> result = cancel_smoothing(smoothed, original, sphere.faces)
    >>> result.applied, result.explained > 0.9
    (True, True)
    """
    suspect = np.asarray(suspect, dtype=float)
    original = np.asarray(original, dtype=float)
    deviation = suspect - original
    total = float(np.sum(deviation**2))
    unchanged = Cancellation(suspect, False, 0.0)
    if len(faces) == 0 or _at_rounding_level(total, deviation.size // 3, original):
        return unchanged
    step = first_step(original, faces) if step is None else step
    # The test's sums on the vertices the step moves (an even stride of them on a large mesh):
    # the others add nothing to them but time. Its share is still of the whole deviation.
    probe, flat = step.any(axis=1), deviation.ravel()
    if _explained(deviation[probe], [step[probe]], float(flat @ flat)) < GATE_SHARE:
        return unchanged
    walks = _walks(walks, original, faces)
    # Differences from the original are small, so float32 keeps them to ~1e-7 of their size
    # (far below the watermark) at half the memory of a million-vertex fit.
    templates = _smoothing_columns(walks, original, lambda change: change.astype(np.float32))
    if remade is None:
        remade = remade_cotangent_changes(original, faces)
    templates += [change.astype(np.float32) for change in (remade() if callable(remade) else remade)]
    rows = np.arange(0, len(original), max(1, -(-len(original) // FIT_VERTICES)))
    target = suspect[rows].ravel()

    def fit(templates):
        columns = [original[rows]] + [t[rows] for t in templates] + [_unit_translation(len(rows), axis)
                                                                     for axis in range(3)]
        design = np.stack([c.ravel() for c in columns], axis=1).astype(float)
        coefficients, *_ = np.linalg.lstsq(design, target, rcond=None)
        residual = deviation - _vertex_change(coefficients, original, templates)
        return design, residual, 1.0 - float(np.sum(residual**2)) / total

    design, residual, explained = fit(templates)
    # The two-step smoother's columns cost a minute on a million vertices: made only for a
    # suspect that the linear and cotangent family leaves far from explained.
    used_two_step = False
    if 1.0 - explained > TWO_STEP_GATE and not (isinstance(two_step, (list, tuple)) and len(two_step) == 0):
        more = two_step_changes(original, faces) if two_step is None else two_step() if callable(two_step) else two_step
        if len(more):
            templates = templates + [change.astype(np.float32) for change in more]
            design, residual, explained = fit(templates)
            used_two_step = True
    if explained < MIN_EXPLAINED:
        return Cancellation(suspect, False, explained, used_two_step)
    # Local coefficients (opt-in): every column times each of a few smooth, spatially compact
    # weights summing to one (:func:`region_weights`), so that a smoother whose strength varies
    # over the surface is fitted region by region; only when the global fit leaves much of the
    # change (:data:`REGION_GATE`).
    if regions > 1 and 1.0 - explained > REGION_GATE:
        regional = _RegionalFit(original, templates, regions)
        coefficients = regional.solve(target=deviation)
        residual = deviation - regional.change(coefficients)
        explained = 1.0 - float(np.sum(residual**2)) / total
        if not reweight:
            return Cancellation(original + residual, True, explained, used_two_step, regions=True)
        level = _local_level(np.sum(residual**2, axis=1), np.ones(len(original), dtype=bool), walks[0])
        coefficients = regional.solve(target=deviation, level=level)
        residual = deviation - regional.change(coefficients)
        return Cancellation(original + residual, True, 1.0 - float(np.sum(residual**2)) / total, used_two_step,
                            regions=True)
    if not reweight:
        return Cancellation(original + residual, True, explained, used_two_step)
    # An operator outside the family leaves far more where it moved the surface most (curved
    # parts): fitted again with those rows weighted down, the fit follows the flat parts, where
    # the mark is left, instead of spending itself on the curved ones.
    level = _local_level(np.sum(residual**2, axis=1), np.ones(len(original), dtype=bool), walks[0])
    root = _row_weights(np.repeat(level[rows], 3))
    coefficients, *_ = np.linalg.lstsq(design * root[:, None], target * root, rcond=None)
    residual = deviation - _vertex_change(coefficients, original, templates)
    return Cancellation(original + residual, True, 1.0 - float(np.sum(residual**2)) / total, used_two_step)


# The fit with local coefficients (cancel_smoothing's ``regions``, off by default): made only when
# the global fit leaves more than REGION_GATE of the change, on an even stride of at most
# REGION_VERTICES vertices.
REGION_GATE = 0.3
REGION_VERTICES = 25_000
# Rows of the regional design made at a time (its normal equations are summed chunk by chunk).
REGION_CHUNK = 4096


def region_weights(vertices, count, sample=20_000, iterations=10):
    """``count`` smooth weights on the vertices, each spatially compact, summing to one at every
    vertex: normalised Gaussians about k-means centres of the vertex positions (deterministic:
    farthest-point starts from the vertex nearest the centroid, then Lloyd steps, on an even
    stride of at most ``sample`` vertices), of width half the mean distance between nearest
    centres. A smooth partition of unity leaves no step at a region's border, as hard cuts do.

    Returns
    -------
    (n, count) float array

    Examples
    --------
    >>> import numpy as np
    >>> points = np.random.default_rng(0).normal(size=(500, 3))
    >>> weights = region_weights(points, 4)
    >>> weights.shape, bool(np.allclose(weights.sum(axis=1), 1.0))
    ((500, 4), True)
    """
    points = np.asarray(vertices, dtype=float)
    count = max(1, min(int(count), len(points)))
    chosen = points[:: max(1, -(-len(points) // sample))]
    first = int(np.argmin(np.sum((chosen - chosen.mean(axis=0)) ** 2, axis=1)))
    centres = [chosen[first]]
    nearest = np.sum((chosen - centres[0]) ** 2, axis=1)
    while len(centres) < count:
        centres.append(chosen[int(np.argmax(nearest))])
        nearest = np.minimum(nearest, np.sum((chosen - centres[-1]) ** 2, axis=1))
    centres = np.array(centres)
    for _ in range(iterations):
        label = np.argmin(_squared_distances(chosen, centres), axis=1)
        for k in range(count):
            if np.any(label == k):
                centres[k] = chosen[label == k].mean(axis=0)
    if count == 1:
        return np.ones((len(points), 1))
    gaps = np.sqrt(_squared_distances(centres, centres))
    np.fill_diagonal(gaps, np.inf)
    width = 0.5 * float(np.mean(gaps.min(axis=1)))
    squared = _squared_distances(points, centres)
    weights = np.exp(-(squared - squared.min(axis=1, keepdims=True)) / (2.0 * max(width, 1e-300) ** 2))
    return weights / weights.sum(axis=1, keepdims=True)


def _squared_distances(points, centres):
    return np.maximum(np.sum(points**2, axis=1)[:, None] - 2.0 * points @ centres.T + np.sum(centres**2, axis=1)[None],
                      0.0)


class _RegionalFit:
    """The least-squares fit of :func:`cancel_smoothing` with local coefficients: each column of
    the global fit (the original, the smoothings in ``templates``, three translations) times each
    of :func:`region_weights`, so ``regions * (4 + len(templates))`` coefficients shared by x, y
    and z. The normal equations are summed over chunks of an even stride of the vertices (no
    design held whole: a million-vertex mesh's would take gigabytes) and solved by least squares
    (tiny directions of near-collinear columns cut off); the fitted change is made per column as
    a per-vertex coefficient field, ``weights @ coefficients``."""

    def __init__(self, original, templates, regions):
        self._original = original
        self._templates = templates
        self._weights = region_weights(original, regions)
        self._rows = np.arange(0, len(original), max(1, -(-len(original) // REGION_VERTICES)))

    def _columns(self, rows):
        """(len(rows), 3) blocks of the unweighted columns, in coefficient order."""
        columns = [self._original[rows]] + [np.asarray(t[rows], dtype=float) for t in self._templates]
        for axis in range(3):
            unit = np.zeros((len(rows), 3))
            unit[:, axis] = 1.0
            columns.append(unit)
        return columns

    def solve(self, target, level=None):
        """Coefficients fitting ``target`` (the suspect's deviation; the original's own column
        absorbs its ``+ original``), rows weighted as :func:`_row_weights` of ``level`` if given;
        coefficient ``i * regions + r`` is column ``i``'s in region ``r``."""
        regions = self._weights.shape[1]
        size = regions * (4 + len(self._templates))
        gram, moments = np.zeros((size, size)), np.zeros(size)
        root_all = None if level is None else _row_weights(level[self._rows])
        for start in range(0, len(self._rows), REGION_CHUNK):
            rows = self._rows[start : start + REGION_CHUNK]
            columns = np.stack(self._columns(rows), axis=2)  # (rows, 3, columns)
            values = target[rows] + self._original[rows]
            if root_all is not None:
                root = root_all[start : start + REGION_CHUNK][:, None]
                columns, values = columns * root[:, :, None], values * root
            design = (columns[:, :, :, None] * self._weights[rows][:, None, None, :]).reshape(3 * len(rows), size)
            gram += design.T @ design
            moments += design.T @ values.ravel()
        scale = np.sqrt(np.where(np.diag(gram) > 0, np.diag(gram), 1.0))
        solution, *_ = np.linalg.lstsq(gram / np.outer(scale, scale), moments / scale, rcond=1e-12)
        return solution / scale

    def change(self, coefficients):
        """The fitted smoothing minus the original, on every vertex."""
        regions = self._weights.shape[1]
        fitted = np.zeros_like(self._original)
        everything = np.arange(len(self._original))
        index = 0
        for part in self._columns(everything):
            field = self._weights @ coefficients[index : index + regions]
            fitted += field[:, None] * part
            index += regions
        return fitted - self._original


def remade_cotangent_changes(vertices, faces, steps=REMADE_STEPS):
    """The changes the cotangent Laplacian makes to ``vertices`` when its weights are made again
    from the current vertices at every step: each step moves every vertex all the way to the
    mean of its neighbours weighted by ``cot(alpha) + cot(beta)`` of the current angles
    (negative weights kept: the operator most tools apply), one change after each step count in
    ``steps`` (float32, as the fit holds its columns).

    A vertex whose weights do not sum to a positive value (no neighbour, or obtuse angles
    cancelling them) stays where it is for that step. The iteration stops early, keeping the
    changes made so far, if a step leaves any non-finite coordinate or moves a vertex farther
    than the bounding-box diagonal (degenerate triangles can make such a smoother diverge).

    Examples
    --------
    >>> import trimesh
    >>> sphere = trimesh.creation.icosphere(subdivisions=2)
    >>> bumpy = sphere.vertices * (1 + 0.05 * np.sin(5 * sphere.vertices[:, :1]))
    >>> changes = remade_cotangent_changes(bumpy, sphere.faces)
    >>> len(changes), changes[0].shape, bool(np.all(np.isfinite(changes[-1])))
    (11, (162, 3), True)
    """
    original = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return []
    limit = bbox_diagonal(original)
    pattern = _EdgePattern(faces, len(original))  # the same sparsity at every step: made once
    current, out = original, []
    for count in range(1, max(steps) + 1):
        weights = pattern.matrix(_signed_cotangents(current, faces))
        degree = np.asarray(weights.sum(axis=1)).ravel()
        moves = degree > 0
        inverse = np.where(moves, 1.0 / np.where(moves, degree, 1.0), 0.0)
        moved = scipy.sparse.diags(inverse) @ (weights @ current) + np.where(moves, 0.0, 1.0)[:, None] * current
        if not np.all(np.isfinite(moved)) or not np.max(np.abs(moved - original), initial=0.0) <= limit:
            break
        current = moved
        if count in steps:
            out.append((current - original).astype(np.float32))
    return out


def two_step_changes(vertices, faces, steps=TWO_STEP_STEPS, threshold=TWO_STEP_THRESHOLD,
                     normal_steps=TWO_STEP_NORMAL_STEPS, fit_steps=TWO_STEP_FIT_STEPS):
    """The changes the two-step smoother (:func:`two_step_smoothing`) makes to ``vertices``, one
    after each outer step count in ``steps`` (float32, as the fit holds its columns).

    Examples
    --------
    >>> import trimesh
    >>> sphere = trimesh.creation.icosphere(subdivisions=2)
    >>> bumpy = sphere.vertices * (1 + 0.05 * np.sin(5 * sphere.vertices[:, :1]))
    >>> changes = two_step_changes(bumpy, sphere.faces)
    >>> len(changes), changes[0].shape, changes[0].dtype
    (4, (162, 3), dtype('float32'))
    """
    original = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return []
    out = []
    for count, current in enumerate(_TwoStep(original, faces, threshold).run(original, max(steps), normal_steps,
                                                                            fit_steps), start=1):
        if not np.all(np.isfinite(current)):
            break
        if count in steps:
            out.append((current - original).astype(np.float32))
    return out


def two_step_smoothing(vertices, faces, steps=1, threshold=TWO_STEP_THRESHOLD, normal_steps=TWO_STEP_NORMAL_STEPS,
                       fit_steps=TWO_STEP_FIT_STEPS):
    """Feature-preserving two-step smoothing (Taubin 2001; Belyaev and Ohtake 2003): the face
    normals are smoothed, then the vertices are moved so that the faces follow them.

    Each of ``steps`` outer steps takes the unit normals of the current faces and smooths them
    ``normal_steps`` times, each time all at once from the previous ones: the new normal of face
    ``f`` is the normalised sum of the normals ``n_g`` of the faces ``g`` that share a vertex with
    ``f`` *and come at or before it in the storage order* (``g <= f``; ``f`` itself included),
    weighted by ``max(n_f . n_g - s, 0)^2`` with ``s = max(cos(threshold), 0)`` (normals farther
    apart than ``threshold`` degrees are not averaged, so creases are kept). Then ``fit_steps``
    times every vertex ``p`` moves, all at once, by the mean over its faces (one term per corner)
    of ``n_f (n_f . (c_f - p))``, ``c_f`` the face's current centroid: towards the planes through
    the centroids that the smoothed normals span.

    The one-sided neighbourhood makes the result depend on the order of the faces (by about the
    size of the change itself on a scan), not on the order of the vertices nor on the order of
    the corners within a face. A face of zero area has no normal: it adds nothing and gets none.

    Parameters
    ----------
    vertices : (n, 3) float array
    faces : (m, 3) int array
    steps, normal_steps, fit_steps : int
        Outer steps, normal smoothings and vertex fits per outer step.
    threshold : float
        Degrees.

    Returns
    -------
    (n, 3) float array
        The smoothed vertices (unreferenced vertices unchanged).

    Examples
    --------
    >>> import trimesh
    >>> sphere = trimesh.creation.icosphere(subdivisions=2)
    >>> bumpy = sphere.vertices * (1 + 0.05 * np.sin(5 * sphere.vertices[:, :1]))
    >>> smoothed = two_step_smoothing(bumpy, sphere.faces)
    >>> reordered = two_step_smoothing(bumpy, sphere.faces[::-1])  # the same faces, stored backwards
    >>> change = np.abs(smoothed - bumpy).max()
    >>> bool(np.abs(reordered - smoothed).max() > 0.1 * change)
    True
    """
    current = np.array(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return current
    for current in _TwoStep(current, faces, threshold).run(current, steps, normal_steps, fit_steps):
        pass
    return current


class _TwoStep:
    """What :func:`two_step_smoothing` needs of the connectivity, made once: the CSR pattern of each
    face's one-sided neighbourhood (the faces sharing a vertex with it, at or before it in storage
    order), the vertex-face incidence (one entry per corner, repeated corners summed) and each
    vertex's corner count.

    The work is done with the vertices and the faces renamed in a locality order
    (:func:`meshmark.geometry.locality_order` of the points and of the face centroids): each face's
    neighbours then lie near it in memory, which makes the gathers and products of a million-vertex
    mesh several times faster when its file lists the faces in no spatial order. The one-sided
    neighbourhood is still that of the storage order: only the names change. :meth:`run` takes
    and gives vertices in the caller's order."""

    def __init__(self, vertices, faces, threshold):
        vertices = np.asarray(vertices, dtype=float)
        n, m = len(vertices), len(faces)
        index = np.int32 if max(n, m) < 2**31 else np.int64
        self._vertex_order = locality_order(vertices)
        vertex_rank = np.empty(n, dtype=np.int64)
        vertex_rank[self._vertex_order] = np.arange(n)
        face_order = locality_order(vertices[faces].mean(axis=1))
        self._faces = vertex_rank[faces[face_order]].astype(index)
        # Face by vertex (a repeated corner counted twice), and vertex by face.
        by_face = scipy.sparse.csr_matrix((np.ones(3 * m), self._faces.ravel(), np.arange(0, 3 * m + 1, 3, dtype=index)),
                                          shape=(m, n))
        self._by_face = by_face
        self._incidence = by_face.T.tocsr()
        self._incidence.sum_duplicates()
        self._count = np.asarray(self._incidence.sum(axis=1)).ravel()
        shared = by_face @ self._incidence  # face by face: the faces sharing a vertex (itself included)
        rows = np.repeat(np.arange(m, dtype=index), np.diff(shared.indptr))
        # One-sided in the storage order: g is f's neighbour only if it is stored at or before f.
        keep = face_order[shared.indices] <= face_order[rows]
        self._rows, self._indices = rows[keep], shared.indices[keep].astype(index)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(self._rows, minlength=m))]).astype(index)
        self._shape = (m, m)
        self._sigma = max(0.0, float(np.cos(np.radians(threshold))))
        # Buffers of the normal smoothing, made once: the weights, a chunk of each pair's two
        # normals and their cosines, and two outputs used in turn.
        chunk = min(self.CHUNK, len(self._indices))
        self._weights = np.empty(len(self._indices))
        self._buffers = np.empty((2, chunk, 3)), np.empty(chunk)
        self._summed = [np.empty((m, 3)), np.empty((m, 3))]

    # Neighbour pairs whose cosines are made at a time.
    CHUNK = 1 << 15

    def run(self, vertices, steps, normal_steps, fit_steps):
        """The vertices after each outer step (a generator; arrays in the caller's order)."""
        current = np.asarray(vertices, dtype=float)[self._vertex_order]
        for _ in range(steps):
            current = self._step(current, normal_steps, fit_steps)
            out = np.empty_like(current)
            out[self._vertex_order] = current
            yield out

    def _step(self, vertices, normal_steps, fit_steps):
        a, b, c = (np.take(vertices, self._faces[:, k], axis=0) for k in range(3))
        normals = _unit_rows(np.cross(b - a, c - a))
        del a, b, c
        for _ in range(normal_steps):
            normals = self._smooth(normals)
        # n n^T / 3 of each face (xx, yy, zz, xy, xz, yz), fixed while the vertices follow the
        # normals, and the sum of n n^T over each vertex's corners.
        x, y, z = normals.T
        outer = np.column_stack([x * x, y * y, z * z, x * y, x * z, y * z])
        own = np.ascontiguousarray((self._incidence @ outer).T)
        outer = np.ascontiguousarray(outer.T / 3.0)
        has = self._count > 0
        inverse = np.where(has, 1.0 / np.where(has, self._count, 1.0), 0.0)[:, None]
        sums, pulls, held = np.empty((len(self._faces), 3)), np.empty((len(self._faces), 3)), np.empty_like(vertices)
        pull, vertices = np.empty_like(vertices), np.array(vertices)
        for _ in range(fit_steps):
            # Each vertex p moves by the mean over its corners of n n^T (centroid - p).
            _symmetric_times(outer, _product_into(self._by_face, vertices, sums), pulls)
            _product_into(self._incidence, pulls, pull)
            pull -= _symmetric_times(own, vertices, held)
            pull *= inverse
            vertices += pull
        return vertices

    def _smooth(self, normals):
        # The cosines of the neighbour pairs a cache-sized chunk at a time, into buffers made once
        # (a million-vertex mesh has 1.4e7 pairs: whole-array temporaries cost more in page faults
        # than in arithmetic), then one product into a buffer of its own.
        (near, far), cosine = self._buffers
        for start in range(0, len(self._weights), self.CHUNK):
            rows, cols = self._rows[start : start + self.CHUNK], self._indices[start : start + self.CHUNK]
            count = len(rows)
            np.take(normals, rows, axis=0, out=near[:count])
            np.take(normals, cols, axis=0, out=far[:count])
            part = cosine[:count]
            np.einsum("ij,ij->i", near[:count], far[:count], out=part)
            part -= self._sigma
            np.maximum(part, 0.0, out=part)
            np.square(part, out=self._weights[start : start + count])
        matrix = scipy.sparse.csr_matrix((self._weights, self._indices, self._indptr), shape=self._shape)
        # Two output buffers in turn: the product never writes into the normals it reads.
        out = self._summed[0] if normals is not self._summed[0] else self._summed[1]
        summed = _product_into(matrix, np.ascontiguousarray(normals), out)
        length = np.sqrt(np.einsum("ij,ij->i", summed, summed))
        summed /= np.where(length > 0, length, np.inf)[:, None]
        return summed


def _symmetric_times(entries, vectors, out):
    """Row i of ``out``: the symmetric 3 x 3 matrix of column i of ``entries`` (rows xx, yy, zz,
    xy, xz, yz) times ``vectors[i]``; returns ``out``."""
    xx, yy, zz, xy, xz, yz = entries
    px, py, pz = (np.ascontiguousarray(column) for column in vectors.T)
    out[:, 0] = xx * px + xy * py + xz * pz
    out[:, 1] = xy * px + yy * py + yz * pz
    out[:, 2] = xz * px + yz * py + zz * pz
    return out


def _unit_rows(vectors):
    """Each row divided by its length; rows of length 0 stay 0."""
    length = np.sqrt(np.einsum("ij,ij->i", vectors, vectors))
    return vectors / np.where(length > 0, length, np.inf)[:, None]


def _signed_cotangents(vertices, faces):
    """``cot`` of the angle opposite each directed edge of each face, unclipped, one array per
    corner ``c`` (the angle at corner ``c + 2`` faces edge ``(c, c + 1)``), in the order
    :class:`_EdgePattern` lists the edges; a degenerate face (zero area) gives 0."""
    # Each corner's coordinates gathered once (np.take: faster than fancy indexing), not twice
    # per angle.
    points = [np.take(vertices, faces[:, corner], axis=0) for corner in range(3)]
    cotangents = []
    for corner in range(3):
        a, b = points[corner] - points[(corner + 2) % 3], points[(corner + 1) % 3] - points[(corner + 2) % 3]
        sine = np.linalg.norm(np.cross(a, b), axis=1)
        cotangents.append(np.einsum("ij,ij->i", a, b) / np.where(sine > 0, sine, np.inf))
    return cotangents


class _EdgePattern:
    """The (n, n) CSR pattern of a mesh's edges, each edge ``(i, j)`` of each face entered at
    ``(i, j)`` and ``(j, i)``, and where each entry's value goes in it: a matrix of new values on
    the same pattern is one ``np.bincount`` instead of a COO-to-CSR conversion (0.26 s against
    2.4 s a step at 10^6 vertices, measured by hand). Entries meeting at one position are summed as scipy sums duplicates (an
    interior edge of a manifold mesh has two, whose sum does not depend on their order)."""

    def __init__(self, faces, n):
        rows, cols, self._keep = [], [], []
        for corner in range(3):
            i, j = faces[:, corner], faces[:, (corner + 1) % 3]
            keep = i != j
            self._keep.append(keep)
            rows += [i[keep], j[keep]]
            cols += [j[keep], i[keep]]
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        key = rows * n + cols
        unique, self._position = np.unique(key, return_inverse=True)
        self._indices = (unique % n).astype(np.int32 if n < 2**31 else np.int64)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(unique // n, minlength=n))]).astype(self._indices.dtype)
        self._shape = (n, n)

    def matrix(self, cotangents):
        """The CSR matrix with ``cot`` of each face's corner at its opposite edge, both ways."""
        values = np.concatenate([part for cot, keep in zip(cotangents, self._keep) for part in (cot[keep], cot[keep])])
        data = np.bincount(self._position.ravel(), weights=values, minlength=len(self._indices))
        return scipy.sparse.csr_matrix((data, self._indices, self._indptr), shape=self._shape)


def _signed_cotangent_weights(vertices, faces):
    """``cot(alpha) + cot(beta)`` of each edge (the angles opposite it in its faces), unclipped,
    as an (n, n) CSR matrix; a degenerate face (zero area) adds nothing. What
    :func:`remade_cotangent_changes` makes at each step (``benchmarks/smoothing_ideas.py`` uses it
    alone)."""
    return _EdgePattern(faces, len(vertices)).matrix(_signed_cotangents(vertices, faces))


def _vertex_change(coefficients, original, templates):
    """The fit minus the original, on every vertex, for the columns of :func:`cancel_smoothing`."""
    change = (coefficients[0] - 1.0) * original + coefficients[-3:]
    for weight, template in zip(coefficients[1:-3], templates):
        change += weight * template
    return change


def _local_level(values, known, walk, steps=REWEIGHT_STEPS):
    """The mean of ``values`` over the ``known`` vertices near each vertex (``steps`` of the
    averaging operator ``walk``); 0 where no known vertex is near."""
    def spread(vector):
        for _ in range(steps):
            vector = walk @ vector
        return vector

    # Two chains of products that do not depend on each other: each on a core of its own.
    total, count = on_threads([lambda: spread(np.where(known, values, 0.0)), lambda: spread(known.astype(float))])
    return np.where(count > 0, total / np.where(count > 0, count, 1.0), 0.0)


def _row_weights(level, floor=REWEIGHT_FLOOR):
    """Square roots of the least-squares row weights for rows of local squared residual ``level``."""
    typical = float(np.median(level))
    if not typical > 0:
        return np.ones(len(level))
    return 1.0 / np.sqrt(level + floor * typical)


def first_step(vertices, faces, max_vertices=GATE_VERTICES):
    """One step of the lazy uniform walk, ``((I + P) / 2 - I) vertices``, from the vertex-face
    incidence (an edge inside the mesh is met through both its faces, one on the boundary once:
    close enough to ask of a suspect whether it looks smoothed, and several times cheaper than
    :func:`lazy_walks`). On more than ``max_vertices`` vertices only an even stride of them gets
    its step (the others zero): the test needs no more. Build once per original and pass it to
    the cancel functions."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    chosen = np.zeros(n, dtype=bool)
    chosen[:: max(1, -(-n // max_vertices))] = True
    if not chosen.all():  # every face of a chosen vertex
        faces = faces[chosen[faces[:, 0]] | chosen[faces[:, 1]] | chosen[faces[:, 2]]]
    flat = faces.ravel()
    counts = np.bincount(flat, minlength=n)
    # Over a vertex's faces, the two other corners: the face sums minus the vertex itself. A
    # bincount adds each vertex's faces in face order, as the incidence matrix's product did (the
    # same sums, with no sort of the incidence); gathers from contiguous coordinate rows.
    corners = np.ascontiguousarray(faces.T)
    sums = np.empty((int(chosen.sum()), 3))
    for axis, row in enumerate(np.ascontiguousarray(vertices.T)):
        face_sums = row[corners[0]] + row[corners[1]] + row[corners[2]]
        sums[:, axis] = np.bincount(flat, weights=np.repeat(face_sums, 3), minlength=n)[chosen]
    count, own = counts[chosen][:, None], vertices[chosen]
    neighbours = sums - count * own
    mean = np.where(count > 0, neighbours / np.maximum(2 * count, 1), own)
    step = np.zeros_like(vertices)
    step[chosen] = 0.5 * (mean - own)
    return step


def _walks(walks, original, faces):
    if walks is None:
        return lazy_walks(original, faces)
    return walks() if callable(walks) else walks


def _smoothings(walks, original):
    """The change each power in :data:`POWERS` of each walk makes to the original, one at a time
    (a million-vertex mesh holds few of them at once)."""
    for walk in walks:
        power, smoothed = 0, original
        for target in POWERS:
            while power < target:
                smoothed, power = walk @ smoothed, power + 1
            yield smoothed - original


def depth_count(power):
    """How many of :data:`POWERS` are at most ``power`` (the ``depth`` of :func:`ray_fields`)."""
    return sum(1 for each in POWERS if each <= power)


def ray_fields(walks, original, rays, normals, rows, stop=None, progress=None, which=None, depth=None):
    """The smoothing columns of :func:`cancel_along_rays` on the vertices ``rows`` (indices; the
    ones whose deviation may be measured), all of them depending on the original alone: row k of
    the ``(len(walks) * len(POWERS), len(rows))`` result is the change of the distance along each
    ray that the k-th change of :func:`_smoothings` makes, bit for bit.

    The products are made with the vertices in a locality order (:func:`meshmark.geometry.locality_order`), where
    each row's neighbours are near it in memory: a product of a million-vertex walk then takes
    about half the time. Each row keeps its entries in their order, so every sum is the walk's.
    The walks' products are made in turn, one of each at a time, so that work stopped part of the
    way has taken every walk equally far (the threads that go on from there get equal shares).
    ``stop`` (a ``threading.Event``), once set, ends the work early: None is returned.
    ``progress`` (a dict), when given, keeps what is made as it is made (the locality order made
    once for all walks, each walk's state by its index, each table once made), and a call given
    the same dict goes on from there: other threads can take over work that was stopped, one walk
    each (``which``: the indices of the walks whose tables are wanted, every walk by default).
    ``depth`` (a count of :data:`POWERS`, all by default) makes only the table rows of the first
    ``depth`` powers: with ``progress`` given, the walks' states are kept there, and a deeper call
    goes on from them."""
    progress = {} if progress is None else progress
    depth = len(POWERS) if depth is None else min(int(depth), len(POWERS))
    order, rank, start, along, wanted = fields_context(original, rays, normals, rows, progress)
    which = range(len(walks)) if which is None else which

    def stopped():
        return stop is not None and stop.is_set()

    states, spares = {}, {}

    def advance(k):
        # One product of walk k and the table rows it completes: True once its table is made.
        # Work that may be stopped keeps its state in `progress` after each product, replaced
        # whole and in a fresh array, so that whoever goes on reads one that holds together; a
        # stopped thread stores nothing more (a state it stores as it stops has the same values).
        # Work nobody stops keeps its state to itself, its products going into two arrays of its
        # own in turn. The table's rows are filled in place.
        state = states.get(k) or progress.get(k)
        if state is None:
            state = (_reordered(walks[k], order, rank), 0, start, 0, np.empty((len(POWERS), len(wanted))))
            if stop is not None:  # the walk's copy in locality order is not made again by whoever goes on
                progress[k] = state
        ordered, power, smoothed, done, table = state
        if done >= depth:  # as deep as asked (made by an earlier call)
            states[k] = state
            return True
        if power < POWERS[done]:
            if stop is None:
                spare = spares.setdefault(k, (np.empty_like(start), np.empty_like(start)))
                smoothed = _product_into(ordered, smoothed, spare[0] if smoothed is not spare[0] else spare[1])
            else:
                smoothed = ordered @ smoothed
            power += 1
            if stopped():
                return None
        while done < len(POWERS) and power == POWERS[done]:
            table[done] = np.einsum("ij,ij->i", smoothed - start, along)[wanted]
            done += 1
        if done < len(POWERS):
            states[k] = (ordered, power, smoothed, done, table)
            if stop is not None:
                progress[k] = states[k]
            return done >= depth
        progress[("table", k)] = table  # kept before the state goes, so a reader finds one of them
        progress.pop(k, None)  # the walk's copy and its last power are not kept
        states.pop(k, None)
        return True

    pending = [k for k in which if ("table", k) not in progress]
    while pending:
        for k in list(pending):
            if stopped():
                return None
            finished = advance(k)
            if finished is None:
                return None
            if finished:
                pending.remove(k)
    # Walks made only part of the way: their states kept, for a deeper call to go on from.
    progress.update(states)
    made = [progress[("table", k)][:depth] if ("table", k) in progress else progress[k][4][:depth] for k in which]
    return made[0] if len(made) == 1 else np.concatenate(made) if made else np.zeros((0, len(wanted)))


def _product_into(walk, x, out):
    """``walk @ x`` for a CSR ``walk`` and a C-contiguous (n, k) float ``x``, written into the
    C-contiguous ``out``: scipy's own kernel of that product, so the same sums to the bit, without
    the fresh zeroed (n, k) array each product of ``@`` takes (pages the system must clear)."""
    if _csr_matvecs is None or walk.dtype != np.float64 or x.dtype != np.float64:
        out[...] = walk @ x
        return out
    out.fill(0.0)
    try:
        _csr_matvecs(walk.shape[0], walk.shape[1], x.shape[1], walk.indptr, walk.indices, walk.data, x.ravel(),
                     out.ravel())
    except (TypeError, ValueError):  # a private function: a scipy that changed its arguments gets `@`
        out[...] = walk @ x
    return out


def fields_context(original, rays, normals, rows, progress):
    """What :func:`ray_fields` needs for every walk (the locality order, its inverse, the
    original and the rays' ``along`` vectors in it, and where ``rows`` lie in it), made once and
    kept in ``progress``."""
    if "context" not in progress:
        original = np.asarray(original, dtype=float)
        order = locality_order(original)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        with np.errstate(divide="ignore", invalid="ignore"):  # rays beside their surface are never measured
            along = _along(rays[order], normals[order])
        progress["context"] = (order, rank, original[order], along, rank[np.asarray(rows, dtype=np.int64)])
    return progress["context"]


def _reordered(walk, order, rank):
    """``walk`` with its rows and columns in ``order`` (``rank`` its inverse): rows taken in that
    order, column indices renamed, each row's entries left in their order (so its products sum
    exactly as the walk's do)."""
    walk = walk.tocsr()
    lengths = np.diff(walk.indptr)[order]
    indptr = np.concatenate([[0], np.cumsum(lengths)])
    # Positions of each taken row's entries, row by row.
    entries = np.repeat(walk.indptr[order] - indptr[:-1], lengths) + np.arange(indptr[-1])
    reordered = scipy.sparse.csr_matrix((walk.data[entries], rank[walk.indices[entries]].astype(walk.indices.dtype),
                                         indptr.astype(walk.indptr.dtype)), shape=walk.shape)
    reordered.has_sorted_indices = False  # renamed columns are out of order; the product does not mind
    return reordered


def _lazy(walk):
    """(I + walk) / 2: the same smoothing family with a spectrum in [0, 1], so powers decay
    instead of oscillating."""
    return (0.5 * (scipy.sparse.identity(walk.shape[0], format="csr") + walk)).tocsr()


def _at_rounding_level(total, count, original):
    """A change whose RMS is at the level of float rounding (``ROUNDING`` of the diagonal) is
    no smoothing: fitting it would "explain" rounding noise."""
    return not total > 0 or math.sqrt(total / max(count, 1)) <= ROUNDING * bbox_diagonal(original)


def _unit_translation(n, axis):
    column = np.zeros((n, 3))
    column[:, axis] = 1.0
    return column


def _explained(deviation, templates, total=None):
    """Share of ``deviation``'s squared norm (or of ``total``, that of a deviation these rows
    are part of) that the span of ``templates`` explains (normal equations: the templates are
    few, the rows many)."""
    flat = deviation.ravel()
    design = np.stack([t.ravel() for t in templates], axis=1)
    gram, moments = design.T @ design, design.T @ flat
    if not np.any(gram):
        return 0.0
    coefficients = np.linalg.lstsq(gram, moments, rcond=None)[0]
    return float(moments @ coefficients) / (float(flat @ flat) if total is None else total)


@dataclass
class RayCancellation:
    """What :func:`cancel_along_rays` did: ``deviation`` with the fitted smoothing taken out
    (unchanged when ``applied`` is False) and the share of its squared size the fit explains."""

    deviation: np.ndarray
    applied: bool
    explained: float


def cancel_along_rays(deviation, known, original, faces, rays, normals, walks=None, step=None, reweight=True,
                      fields=None, remade=(), depths=RAY_DEPTHS):
    """Take the smoothing of the original out of deviations measured along rays.

    Works for any suspect, whatever its connectivity: the fit is made on what detection
    measures, the suspect's distance along each original vertex's ray minus the original's.
    A displacement ``d`` of the surface at a vertex moves that distance by about
    ``(d . normal) / (ray . normal)``, so each smoothing of the original becomes one such
    field, and the fit combines them with a scale and a translation.

    Parameters
    ----------
    deviation : (n,) float array
        Suspect minus original along each vertex's ray; only ``known`` entries are used.
    known : (n,) bool array
        Vertices whose deviation is measured and believed.
    original : (n, 3) float array
        The original's vertices; ``faces`` its connectivity.
    rays, normals : (n, 3) float arrays
        Unit ray direction and unit surface normal at each vertex (``|ray . normal|`` well
        above zero where ``known``).
    walks : list of sparse matrices, or a callable returning it, optional
        :func:`lazy_walks` of the original; a callable is called only if the suspect looks
        smoothed (building them costs about a second per million vertices).
    step : (n, 3) float array, optional
        :func:`first_step` of the original, when already computed.
    reweight : bool
        Fit a second time with each ray weighted by the inverse of the first fit's local
        squared residual, as :func:`cancel_smoothing` does.
    fields : callable, optional
        Called only if the suspect looks smoothed: ``(rows, tables)``, :func:`ray_fields` of the
        original on the sorted vertex indices ``rows`` (every ``known`` vertex among them), one
        table per walk in order, made once per original; or None to have them made here.
    remade : list of (n, 3) arrays, or a callable returning it
        Changes of the original whose along-ray fields are more columns of the fit (detection
        passes those the fit on the vertices held, after it took them out: what
        that fit leaves along the rays is read better with them); a callable is called only if
        the suspect looks smoothed. Empty by default.
    depths : tuple of int
        The largest power of the walks the fit takes, shallowest first: it goes from one to the
        next only while the powers the last one added cut its first fit's residual by
        :data:`DEPTH_GAIN` of it (the first one tested against the powers up to half of it);
        ``(POWERS[-1],)`` takes every power at once.

    Returns
    -------
    RayCancellation
    """
    deviation = np.asarray(deviation, dtype=float)
    known = np.asarray(known, dtype=bool) & np.isfinite(deviation)
    unchanged = RayCancellation(deviation, False, 0.0)
    measured = deviation[known]
    total = float(measured @ measured)
    if len(faces) == 0 or known.sum() < 64 or _at_rounding_level(total, len(measured), original):
        return unchanged
    step = first_step(original, faces) if step is None else step
    # The test's sums on the vertices the step moves, as for cancel_smoothing: gathering the
    # others cost more than the test.
    probe = known & step.any(axis=1)
    if _explained(deviation[probe], [_ray_field(step[probe], rays[probe], normals[probe])], total) < GATE_SHARE:
        return unchanged
    along = _along(rays[known], normals[known])

    def field(displacement):
        return np.einsum("ij,ij->i", displacement[known], along)

    walks = _walks(walks, original, faces)
    if fields is None:  # the tables made here, one walk on each core, deeper as the fit asks
        rows, local = np.flatnonzero(known), {}
        fields_context(original, rays, normals, rows, local)

        def fields(depth=None):
            return rows, on_threads([lambda k=k: ray_fields(walks, original, rays, normals, rows, progress=local,
                                                            which=[k], depth=depth) for k in range(len(walks))])

    scale = np.einsum("ij,ij->i", original[known] - original[known].mean(axis=0), along)
    extra = [field(change) for change in (remade() if callable(remade) else remade)]
    # 28 to 39 coefficients need far fewer rows than a million: fitted on an even stride of them (as
    # cancel_smoothing's), the fit is taken out of every row.
    stride = max(1, -(-len(measured) // FIT_VERTICES))
    sample = measured[::stride]

    def design_of(depth):
        """The design with each walk's first ``depth`` powers (the scale and translation first, the
        remade smoother's fields last), filled block by block: the values stacking the columns
        gives, in a third of its time; and how many columns each table gave."""
        rows, tables = fields(depth)
        position = np.searchsorted(rows, np.flatnonzero(known))
        design = np.empty((len(position), 4 + sum(len(table) for table in tables) + len(extra)))
        design[:, 0], design[:, 1:4] = scale, along  # scale, translation
        start = 4
        for table in tables:
            design[:, start : start + len(table)] = table[:, position].T
            start += len(table)
        for column in extra:
            design[:, start] = column
            start += 1
        return design, [len(table) for table in tables]

    def first_fit(rows_of_design):
        coefficients, *_ = np.linalg.lstsq(rows_of_design, sample, rcond=None)
        left = sample - rows_of_design @ coefficients
        return coefficients, float(left @ left)

    # As deep as the change asks (RAY_DEPTHS): the first depth is tested against the powers up to
    # half of it, each next one against the one before.
    counts = [depth_count(depth) for depth in depths]
    previous = None
    for number, count in enumerate(counts):
        design, lengths = design_of(count)
        coefficients, left = first_fit(design[::stride])
        if number == len(counts) - 1:
            break
        if previous is None:
            half = depth_count(depths[0] // 2)
            keep, start = list(range(4)), 4
            for length in lengths:
                keep += list(range(start, start + min(half, length)))
                start += length
            keep += list(range(start, design.shape[1]))
            previous = first_fit(design[::stride][:, keep])[1]
        # (A fit already at the level of rounding goes no deeper for gains in the rounding.)
        if not previous - left >= DEPTH_GAIN * max(previous, 1e-9 * float(sample @ sample)):
            break
        previous = left
    del extra
    residual = measured - design @ coefficients
    explained = 1.0 - float(residual @ residual) / total
    if explained < MIN_EXPLAINED:
        return RayCancellation(deviation, False, explained)
    if not reweight:
        out = deviation.copy()
        out[known] = residual
        return RayCancellation(out, True, explained)
    # Fitted again with the rows weighted down where the first fit left most (as on the vertices).
    squared = np.zeros(len(original))
    squared[known] = residual**2
    root = _row_weights(_local_level(squared, known, walks[0])[known])[::stride]
    coefficients, *_ = np.linalg.lstsq(design[::stride] * root[:, None], measured[::stride] * root, rcond=None)
    residual = measured - design @ coefficients
    out = deviation.copy()
    out[known] = residual
    return RayCancellation(out, True, 1.0 - float(residual @ residual) / total)


def _along(rays, normals):
    """``normal / (ray . normal)`` per vertex: ``d . along`` is the change of the distance along
    the ray that a displacement ``d`` of the surface makes (to first order)."""
    return normals / np.einsum("ij,ij->i", rays, normals)[:, None]


def _ray_field(displacement, rays, normals):
    """The change of the distance along each ray that a displacement of the surface makes."""
    return np.einsum("ij,ij->i", displacement, _along(rays, normals))
