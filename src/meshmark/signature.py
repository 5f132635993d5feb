"""Shape signatures: which original in a catalogue a suspect copy was made from.

Arrays in, arrays out (no files). A signature must not change when a copy is rotated, scaled
uniformly, moved, re-ordered or converted to another format, must change little under the
attacks the detector survives (noise, quantization, smoothing, simplification, remeshing,
subdivision) and must still find a copy of which up to half was cut away. The one used here
is a set of spherical-harmonic shape descriptors of the whole surface and of its parts:

1. **The surface as a measure** (:func:`surface_points`): every triangle contributes its area
   at its centroid, triangles larger than the voxel size are split first, and the points are
   merged in voxels whose size follows from the surface area (about ``points`` voxels). This is
   a deterministic quadrature of the surface, so the signature does not depend on the vertex or
   face order, on the file format or (much) on the tessellation; random sampling (as in Osada
   et al.'s shape distributions) leaves a noise of 0.03-0.09 in the distance between two copies
   of one mesh, this quadrature 0.002-0.01.
2. **Parts** (:func:`part_groups`): the whole surface and, for ``directions`` directions spread
   over the sphere, the share ``fractions`` of the surface area farthest along each direction
   (one side of a plane). A copy cut by a plane is compared with the part of the original it
   resembles most; this is the "signatures of parts" answer to cropping, as
   :mod:`meshmark.registration` compares a suspect with parts of the original.
3. **A descriptor per part**, in the part's own frame (centroid, RMS radius): by default
   ``sh``, the rotation-invariant energies of the spherical-harmonic expansion of the surface
   in concentric shells (Kazhdan, Funkhouser and Rusinkiewicz 2003: for each shell and degree
   l, the norm of the degree-l component). The alternatives ``cdh`` (the histogram of distances
   to the centroid) and ``d2`` (the distribution of distances between points, Osada et al.
   2002) are registered in :data:`DESCRIPTORS` for comparison; ``benchmarks/find_original.py``
   measures all three. Every descriptor is a distribution (non-negative, sums to 1).
4. **Distance**: the Hellinger distance (Euclidean between square roots) of the suspect's
   descriptor to the nearest part of an original (:func:`nearest_part_distances`); then, for
   the best candidates only, to the nearest point of the small convex hulls spanned by
   neighbouring parts (:func:`refined_distance`), which follows a cut whose direction or share
   falls between the stored ones.
5. **The suspect's own cut** (:func:`describe_query`): a copy cut by a plane has a planar
   boundary loop (:func:`cut_planes`). Its descriptor is compared with parts cut along only 42
   stored directions, and a part's descriptor moves fast with the cut's direction (measured
   on horse, suzanne, beetle and cheburashka: the part along the true direction lies 0.004-0.05
   from the copy, the part along the nearest stored direction, 8-17 degrees off, 0.02-0.25).
   So the query also describes pieces of the suspect cut off by planes tilted 0-16 degrees
   from its own cut and moved just past its rim: each such piece is exactly the original's
   part along the tilted direction, one of which comes within a few degrees of a stored one.
   The best of those distances counts for the best candidates (:data:`CUT_SHORTLIST`).

A signature is ``1 + directions * len(fractions)`` descriptors; :func:`encode` stores the
square roots in one byte each (127 x 28 = 3,556 bytes with the defaults).

Examples
--------
>>> import numpy as np
>>> from meshmark.demo import demo_mesh
>>> from meshmark import attacks
>>> vertices, faces = demo_mesh(subdivisions=4)
>>> spec = SignatureSpec()
>>> stored = encode(describe(vertices, faces, spec))
>>> stored.shape, stored.dtype
((127, 28), dtype('uint8'))
>>> moved = attacks.apply("similarity+reorder", vertices, faces, seed=3)
>>> query = describe_suspect(*moved, spec)
>>> float(nearest_part_distances(query, stored[None])[0]) < 0.02
True
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import nnls
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull

from ._threads import pool_threads
from .errors import ParameterError
from .geometry import bbox_diagonal, boundary_edges, corners, cross, dot
from .registry import Registry

__all__ = [
    "DESCRIPTORS",
    "SignatureSpec",
    "describe",
    "describe_query",
    "describe_suspect",
    "cut_planes",
    "Query",
    "decode",
    "encode",
    "nearest_cut_distances",
    "nearest_part_distances",
    "query_distances",
    "part_groups",
    "refined_distance",
    "surface_points",
]

#: Stored descriptors are square roots scaled to 0..255 (one byte each).
ENCODING_SCALE = 255.0
# Triangles split into at most this many pieces per edge (a huge CAD face is then still
# spread over many voxels, not lumped at its centroid).
_MAX_SPLIT = 64
# Query distances are computed over blocks of about this many stored bytes (about 1.6 MB as
# float32, which stays in a CPU cache level: against 10^5 originals blocks of 100 originals
# were 3-4 times faster than blocks of 2,000).
_CHUNK_BYTES = 400_000

# The suspect's cut (``describe_query``): pieces cut off by planes tilted by these angles
# (degrees) from a planar boundary loop's plane, with this many directions around it at each
# angle, kept when they hold at least CUT_MIN_KEEP of the suspect's area; measured on the crop
# 30 % copies of the 17 shared originals (``docs/catalogue.md``): 0-16 degrees in steps of 4
# found more originals first on fresh copies (seeds 3-5) than 0-10 or 0-15 in steps of 5.
CUT_ANGLES = (0.0, 4.0, 8.0, 12.0, 16.0)
CUT_AZIMUTHS = (1, 6, 10, 14, 18)
CUT_MIN_KEEP = 0.6
#: Originals (nearest by the whole suspect) that are also compared with the cut pieces.
CUT_SHORTLIST = 200
# A boundary loop is a cut when it has at least this many vertices, spans at least this share
# of the suspect's diagonal and lies this flat (out-of-plane spread over in-plane spread).
_CUT_MIN_VERTICES = 12
_CUT_MIN_SPAN = 0.05
_CUT_FLATNESS = 0.05
_CUT_FIT_VERTICES = 20_000
_CUT_SAME_PLANE = np.cos(np.radians(5.0))  # loops whose planes are this parallel (and 1 % apart) are one cut
#: Cuts whose pieces a query describes (the widest first): 49 pieces each.
CUT_PLANES = 1


def _chunk(stored):
    """Originals per block of :data:`_CHUNK_BYTES`."""
    per = int(np.prod(np.shape(stored)[1:], dtype=np.int64)) or 1
    return max(1, _CHUNK_BYTES // per)


@dataclass(frozen=True)
class SignatureSpec:
    """What a signature is made of; stored in the index, so that queries use the same.

    Attributes
    ----------
    descriptor : str
        A name in :data:`DESCRIPTORS`: ``sh`` (default), ``cdh`` or ``d2``.
    points : int
        About this many quadrature points (voxels) on the surface.
    directions : int
        Plane directions for the parts (0: the whole surface only, a global signature).
    fractions : tuple of float
        Shares of the surface area each part keeps, on the far side of its plane.
    shells : tuple of float
        Inner radii (over the RMS radius) of the shells after the first, for ``sh``.
    degrees : int
        Spherical-harmonic degrees 0 .. degrees-1, for ``sh``.
    bins : int
        Histogram bins, for ``cdh`` and ``d2``.
    """

    descriptor: str = "sh"
    points: int = 4096
    directions: int = 42
    fractions: tuple = (0.55, 0.7, 0.85)
    shells: tuple = (0.6, 1.0, 1.4)
    degrees: int = 7
    bins: int = 40

    def __post_init__(self):
        object.__setattr__(self, "fractions", tuple(float(f) for f in self.fractions))
        object.__setattr__(self, "shells", tuple(float(s) for s in self.shells))
        if self.descriptor not in DESCRIPTORS:
            raise ParameterError(f"unknown signature descriptor {self.descriptor!r}; known: {', '.join(DESCRIPTORS.names())}")
        if not 64 <= self.points <= 1_000_000:
            raise ParameterError(f"signature points must be in [64, 1000000], got {self.points}")
        if not 0 <= self.directions <= 1000:
            raise ParameterError(f"signature directions must be in [0, 1000], got {self.directions}")
        if any(not 0 < f < 1 for f in self.fractions):
            raise ParameterError(f"signature fractions must lie in (0, 1), got {self.fractions}")
        if list(self.shells) != sorted(self.shells) or any(s <= 0 for s in self.shells):
            raise ParameterError(f"signature shells must be increasing positive radii, got {self.shells}")
        if not 1 <= self.degrees <= 32 or not 4 <= self.bins <= 1024:
            raise ParameterError("signature degrees must be in [1, 32] and bins in [4, 1024]")

    @property
    def parts(self) -> int:
        """Descriptors per signature: the whole plus one per (direction, fraction)."""
        return 1 + self.directions * (len(self.fractions) if self.directions else 0)

    @property
    def size(self) -> int:
        """Numbers per descriptor."""
        return DESCRIPTORS.get(self.descriptor).size(self)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["fractions"], out["shells"] = list(self.fractions), list(self.shells)
        return out

    @classmethod
    def from_dict(cls, data) -> "SignatureSpec":
        try:
            return cls(**data)
        except TypeError as error:
            raise ParameterError(f"malformed signature parameters ({error})") from None


# --------------------------------------------------------------------------- the surface


def surface_points(vertices, faces, points=4096):
    """A deterministic quadrature of the surface: about ``points`` weighted points.

    Parameters
    ----------
    vertices : (n, 3) array_like
    faces : (m, 3) array_like of int
    points : int
        Target number of points; the voxel size is ``sqrt(area / points)``, so the count does
        not depend on the scale or the tessellation (thin or flat shapes get as many points as
        round ones).

    Returns
    -------
    points : (k, 3) ndarray
        Area-weighted mean position of the surface in each occupied voxel.
    weights : (k,) ndarray
        Surface area in each voxel, summing to 1.

    Raises
    ------
    ParameterError
        The mesh has no triangle of positive area.
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    # Coordinate-major, as geometry's helpers are: every array below is one contiguous row per
    # coordinate (gathering and combining (m, 3) rows is 3-5 x slower on 10^5+ faces), with the
    # arithmetic of np.cross and np.linalg.norm, so the bits are those of the row-wise forms.
    a, b, c = corners(vertices, faces)
    u, w = b - a, c - a
    normal = cross(u, w)
    areas = 0.5 * np.sqrt(dot(normal, normal))
    good = np.isfinite(areas) & (areas > 0)
    if not good.any():
        raise ParameterError("the mesh has no triangle of positive area: it has no surface to describe")
    if not good.all():
        a, b, c, u, w, areas = a[:, good], b[:, good], c[:, good], u[:, good], w[:, good], areas[good]
    total = areas.sum()
    step = np.sqrt(total / points)
    # sqrt is monotonic, so the longest edge's length is the root of the largest square.
    longest = np.sqrt(np.maximum.reduce([dot(u, u), dot(c - b, c - b), dot(w, w)]))
    splits = np.clip(np.ceil(longest / step).astype(np.int64), 1, _MAX_SPLIT)
    single = splits == 1
    centres = (a + b + c) / 3
    centres, weights = [centres if single.all() else centres[:, single]], [areas[single]]
    for k in np.unique(splits[~single]):
        chosen = splits == k
        along_b, along_c = _subtriangle_centroids(int(k))
        ca, cb, cc = a[:, chosen].T, b[:, chosen].T, c[:, chosen].T
        pieces = (ca[:, None, :] + along_b[None, :, None] * (cb - ca)[:, None, :]
                  + along_c[None, :, None] * (cc - ca)[:, None, :])
        centres.append(pieces.reshape(-1, 3).T)
        weights.append(np.repeat(areas[chosen] / (k * k), k * k))
    centres, weights = np.concatenate(centres, axis=1), np.concatenate(weights)
    cells = [np.floor((row - row.min()) / step).astype(np.int64) for row in centres]
    span = [int(cell.max()) + 1 for cell in cells]
    keys = (cells[0] * span[1] + cells[1]) * span[2] + cells[2]
    voxel = _dense_ranks(keys, span[0] * span[1] * span[2])
    mass = np.bincount(voxel, weights)
    merged = np.stack([np.bincount(voxel, weights * row) for row in centres], axis=1) / mass[:, None]
    return merged, mass / mass.sum()


def _dense_ranks(keys, bound):
    """The rank of each key among the distinct keys (``np.unique``'s inverse), for keys in
    ``[0, bound)``: by counting when the range is small (no sort), else by sorting."""
    if bound > 4 * len(keys) + (1 << 20):
        return np.unique(keys, return_inverse=True)[1].reshape(-1)
    occupied = np.bincount(keys, minlength=bound) > 0
    return (np.cumsum(occupied) - 1)[keys]


def _subtriangle_centroids(k):
    """Barycentric (u, w) of the centroids of the k*k triangles of a k-fold edge split."""
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    up = (i + j) <= k - 1
    down = (i + j) <= k - 2
    u = np.concatenate([i[up] + 1 / 3, i[down] + 2 / 3]) / k
    w = np.concatenate([j[up] + 1 / 3, j[down] + 2 / 3]) / k
    return u, w


def sphere_directions(count):
    """``count`` unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    r = np.sqrt(1 - z * z)
    angle = np.pi * (1 + 5**0.5) * i
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], axis=1)


def part_groups(points, weights, directions, fractions):
    """The points of the whole surface and of every part, concatenated.

    Part ``1 + d * len(fractions) + f`` is the share ``fractions[f]`` of the surface area
    farthest along direction ``d`` of :func:`sphere_directions`; group 0 is the whole.

    Returns
    -------
    index : (N,) ndarray of int
        Point indices, group after group.
    labels : (N,) ndarray of int
        The group of each entry of ``index``.
    count : int
        Number of groups.
    """
    index, labels = [np.arange(len(points))], [np.zeros(len(points), dtype=np.int64)]
    group = 1
    if directions:
        centre = weights @ points
        heights = (points - centre) @ sphere_directions(directions).T
        order = np.argsort(-heights, axis=0, kind="stable")
        kept = np.cumsum(weights[order], axis=0)
        for d in range(directions):
            for share in fractions:
                n = min(int(np.searchsorted(kept[:, d], share)) + 1, len(points))
                index.append(order[:n, d])
                labels.append(np.full(n, group, dtype=np.int64))
                group += 1
    return np.concatenate(index), np.concatenate(labels), group


def _normalised(points, weights, labels, count):
    """Each group in its own frame: centred on its centroid, divided by its RMS radius; the
    weights of each group sum to 1."""
    mass = np.bincount(labels, weights, count)
    centres = np.stack([np.bincount(labels, weights * points[:, axis], count) for axis in range(3)], axis=1)
    centres /= mass[:, None]
    offsets = points - centres[labels]
    radius = np.sqrt(np.bincount(labels, weights * np.einsum("ij,ij->i", offsets, offsets), count) / mass)
    radius = np.where(radius > 0, radius, 1.0)
    return offsets / radius[labels][:, None], weights / mass[labels]


# --------------------------------------------------------------------------- descriptors


@dataclass(frozen=True)
class Descriptor:
    """A registered descriptor: ``compute(offsets, weights, labels, count, spec) -> (count,
    size)`` on normalised groups, every row a distribution; ``size(spec)`` its length."""

    name: str
    compute: object = field(repr=False)
    size: object = field(repr=False)


def _descriptor(name, entry):
    if isinstance(entry, Descriptor):
        return entry
    raise TypeError(f"descriptor {name!r} must be a meshmark.signature.Descriptor, got {entry!r}")


#: Descriptors by name: ``sh``, ``cdh``, ``d2`` (and entry points of ``meshmark.signatures``).
DESCRIPTORS = Registry("signature descriptor", entry_points="meshmark.signatures", make=_descriptor)


def _soft_histogram(values, low, high, bins, weights, labels, count):
    """Per-group histograms with linear interpolation between bin centres, each summing to 1."""
    t = (np.clip(values, low, high) - low) / (high - low) * (bins - 1)
    left = np.floor(t).astype(np.int64)
    right = np.minimum(left + 1, bins - 1)
    share = t - left
    flat = labels * bins
    out = np.bincount(flat + left, weights * (1 - share), count * bins) + np.bincount(flat + right, weights * share, count * bins)
    out = out.reshape(count, bins)
    return out / np.maximum(out.sum(axis=1, keepdims=True), 1e-300)


def _sh_energies(offsets, weights, labels, count, spec):
    """Rotation-invariant spherical-harmonic energies per (group, shell, degree).

    For every shell and degree l, ``sqrt(sum_m |sum_i w_i Y_lm(u_i)|^2)`` over the points i of
    the shell (u_i their directions from the centroid); orthonormal harmonics from the usual
    three-term recurrence, so nothing overflows at any degree.
    """
    edges = np.asarray(spec.shells)
    shells = len(edges) + 1
    degrees = spec.degrees
    radius = np.sqrt(np.einsum("ij,ij->i", offsets, offsets))
    safe = np.maximum(radius, 1e-12)
    x = offsets[:, 2] / safe
    zr, zi = offsets[:, 0] / safe, offsets[:, 1] / safe
    cell = labels * shells + np.searchsorted(edges, radius, side="right")
    cells = count * shells
    energy = np.zeros((cells, degrees))
    # The weighted sum over the points of each (group, shell) cell, as one sparse product for
    # all the harmonics of one order m (faster than a bincount per harmonic).
    summing = csr_matrix((weights, (cell, np.arange(len(cell)))), shape=(cells, len(cell)))
    # One harmonic per row: every write below is contiguous (a column per harmonic was strided
    # and cost 1.7 x the time), and the same operations in the same order give the same bits.
    rows = np.empty((2 * degrees, len(x)))
    scratch = np.empty(len(x))

    pr = np.full(len(x), 1 / np.sqrt(4 * np.pi))
    pi = np.zeros(len(x))
    for m in range(degrees):
        if m:  # P_m^m e^{i m phi} from P_{m-1}^{m-1}: multiply by -sqrt((2m+1)/2m) sin(theta) e^{i phi}
            factor = -np.sqrt((2 * m + 1) / (2 * m))
            pr, pi = factor * (zr * pr - zi * pi), factor * (zr * pi + zi * pr)
        weight = 1.0 if m == 0 else 2.0  # m and -m have equal magnitudes
        k = degrees - m  # degrees m .. degrees-1: real parts in rows 0..k-1, imaginary k..2k-1
        block = rows[:2 * k]
        block[0], block[k] = pr, pi
        if m + 1 < degrees:
            scale = np.sqrt(2 * m + 3) * x
            np.multiply(scale, pr, out=block[1])
            np.multiply(scale, pi, out=block[k + 1])
            for degree in range(m + 2, degrees):
                a = np.sqrt((4 * degree * degree - 1) / (degree * degree - m * m))
                b = np.sqrt(((degree - 1) ** 2 - m * m) / (4 * (degree - 1) ** 2 - 1))
                for row in (degree - m, k + degree - m):  # a * (x * P_{l-1} - b * P_{l-2})
                    np.multiply(x, block[row - 1], out=scratch)
                    np.subtract(scratch, b * block[row - 2], out=scratch)
                    np.multiply(a, scratch, out=block[row])
        sums = np.stack([summing @ row for row in block], axis=1)  # a row at a time: block.T would be copied
        energy[:, m:] += weight * (sums[:, :k] ** 2 + sums[:, k:] ** 2)
    out = np.sqrt(energy).reshape(count, shells * degrees)
    return out / np.maximum(out.sum(axis=1, keepdims=True), 1e-300)


def _centroid_distances(offsets, weights, labels, count, spec):
    """Histogram of distances to the centroid (over the RMS radius), on [0, 2.5]."""
    radius = np.sqrt(np.einsum("ij,ij->i", offsets, offsets))
    return _soft_histogram(radius, 0.0, 2.5, spec.bins, weights, labels, count)


def _pair_distances(offsets, weights, labels, count, spec):
    """D2: the distribution of distances between two points of the surface (over the RMS
    radius, on [0, 4]), exact over all pairs of a coarser merge (cells of 1/6 of the radius),
    so that it carries no sampling noise."""
    out = np.empty((count, spec.bins))
    for group in range(count):
        mine = labels == group
        cells = np.floor(offsets[mine] * 3).astype(np.int64)
        cells -= cells.min(axis=0)
        span = cells.max(axis=0) + 1
        keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
        _, merged = np.unique(keys, return_inverse=True)
        w = np.bincount(merged, weights[mine])
        p = np.stack([np.bincount(merged, weights[mine] * offsets[mine][:, axis]) for axis in range(3)], axis=1) / w[:, None]
        distances = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=-1)).ravel()
        pairs = np.outer(w, w).ravel()
        out[group] = _soft_histogram(distances, 0.0, 4.0, spec.bins, pairs, np.zeros(len(pairs), dtype=np.int64), 1)[0]
    return out


DESCRIPTORS.add("sh", Descriptor("sh", _sh_energies, lambda spec: (len(spec.shells) + 1) * spec.degrees))
DESCRIPTORS.add("cdh", Descriptor("cdh", _centroid_distances, lambda spec: spec.bins))
DESCRIPTORS.add("d2", Descriptor("d2", _pair_distances, lambda spec: spec.bins))


# --------------------------------------------------------------------------- signatures


def describe(vertices, faces, spec=SignatureSpec()):
    """The signature of an original: the descriptors of its whole surface and of its parts.

    Returns
    -------
    (spec.parts, spec.size) ndarray of float
        Row 0 is the whole surface; every row is a distribution.
    """
    points, weights = surface_points(vertices, faces, spec.points)
    index, labels, count = part_groups(points, weights, spec.directions, spec.fractions)
    offsets, w = _normalised(points[index], weights[index], labels, count)
    return DESCRIPTORS.get(spec.descriptor).compute(offsets, w, labels, count, spec)


@dataclass(frozen=True)
class Query:
    """A suspect's descriptors, as square roots: ``whole`` (size,) of its whole surface, and
    ``cuts`` (k, size) of the pieces cut off along its own planar cuts (k = 0 for a copy
    without a planar boundary); see :func:`describe_query`."""

    whole: np.ndarray
    cuts: np.ndarray


def cut_planes(vertices, faces):
    """The planes of a mesh's planar boundary loops (where a copy was cut by a plane).

    Vertices at one position count as one (an STL file repeats them). A loop counts when it has
    at least 12 vertices, spans at least 5 % of the diagonal and at least half of it is flat: its
    spread out of its best-fitting plane under 5 % of its spread in it (a cut that met a hole of
    the original is one loop, part of it off the plane). Loops in one plane (a cut through two
    limbs) are one cut.

    Returns
    -------
    list of (normal, rim)
        The widest cut first. ``normal`` (3,) unit, pointing from the plane into the mesh
        (towards its centroid); ``rim`` (k, 3) the loops' vertices on the plane.
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    diagonal = bbox_diagonal(vertices)
    if not len(faces) or not diagonal > 0:
        return []
    if not _unbalanced(faces, len(vertices)).any():
        return []  # closed as it is (the test below); welding only joins vertices, so it stays closed
    # Welded by position on a grid of 2^-20 of the diagonal (three 21-bit keys fit one int64), not
    # exactly as geometry.Welded does for embedding: an STL copy repeats every vertex, and a copy
    # written with fewer digits (or a seam of the original) has near-duplicates that an exact
    # weld would leave as boundary edges.
    cells = np.floor((vertices - vertices.min(axis=0)) / diagonal * (1 << 20)).astype(np.int64)
    _, first, welded = np.unique((cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2],
                                 return_index=True, return_inverse=True)
    points, faces = vertices[first], welded.reshape(-1)[faces]
    # Vertices on a boundary first, in O(n): around an inner vertex of an oriented surface every
    # neighbour is reached once by an edge leaving it and once by an edge arriving, so random
    # weights of the neighbours cancel; elsewhere they do not (almost surely; a boundary vertex
    # missed by a coincidence of the weights only breaks a cut's rim). The edge search then
    # sorts the edges of the faces at such vertices (a few hundred at a cut) instead of all.
    suspicious = _unbalanced(faces, len(points))
    if not suspicious.any():
        return []
    # Every face of an edge between two such vertices is kept, so those edges are counted right.
    edges = boundary_edges(faces[suspicious[faces].any(axis=1)], len(points))
    edges = edges[suspicious[edges].all(axis=1)]
    if not len(edges):
        return []
    a, b = edges[:, 0], edges[:, 1]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(points), len(points)))
    _, loop = connected_components(graph, directed=False)
    on = np.unique(np.concatenate([a, b]))
    centre = points.mean(axis=0)
    # Only loops long enough to be a cut are looked at (a copy whose triangles share no vertex
    # has one tiny loop per triangle).
    sizes = np.bincount(loop[on])
    long_enough = np.flatnonzero(sizes >= _CUT_MIN_VERTICES)
    members = on[np.isin(loop[on], long_enough)]
    order = np.argsort(loop[members], kind="stable")
    members = members[order]
    starts = np.searchsorted(loop[members], long_enough)
    ends = np.append(starts[1:], len(members))
    flat = [plane for start, end in zip(starts, ends)
            for plane in [_flat_part(points[members[start:end]], diagonal)] if plane is not None]
    # Loops in one plane are one cut (a cut through two limbs leaves two loops): their rims join.
    flat.sort(key=lambda plane: -plane[0])
    groups = []  # (normal, a point of the plane, rims), widest first
    for _, normal, rim in flat:
        same = [g for g in groups if abs(g[0] @ normal) >= _CUT_SAME_PLANE
                and abs((rim.mean(axis=0) - g[1]) @ g[0]) <= 0.01 * diagonal]
        if same:
            same[0][2].append(rim)
        else:
            groups.append((normal, rim.mean(axis=0), [rim]))
    out = []
    for normal, _, rims in groups:
        rim = np.concatenate(rims)
        out.append((normal if (centre - rim.mean(axis=0)) @ normal >= 0 else -normal, rim))
    return out


def _unbalanced(faces, count):
    """Vertices that may lie on a boundary (see :func:`cut_planes`): True where random weights
    of the neighbours reached by edges leaving a vertex and by edges arriving at it differ."""
    weight = np.random.default_rng(0).random(count)
    tails, heads = faces.reshape(-1), faces[:, [1, 2, 0]].reshape(-1)
    balance = np.bincount(tails, weight[heads], count) - np.bincount(heads, weight[tails], count)
    return np.abs(balance) > 1e-9


def _flat_part(rim, diagonal):
    """``(in-plane spread, normal, the loop's vertices on the plane)`` when most of a boundary
    loop lies in one plane (a cut that met a hole of the original joins its loop: the plane is
    fitted again to the nearest 70 % until it is flat), else None."""
    if len(rim) < _CUT_MIN_VERTICES:
        return None
    # The plane of a loop of more than _CUT_FIT_VERTICES is fitted to an even stride of them: a
    # cracked copy (a triangle soup subdivided) is one boundary of 10^5 vertices, whose four
    # SVDs cost more than the rest of the query.
    stride = -(-len(rim) // _CUT_FIT_VERTICES)
    kept = rim[::stride]
    for _ in range(4):
        middle = kept.mean(axis=0)
        _, spread, axes = np.linalg.svd(kept - middle, full_matrices=False)
        distance = np.abs((rim - middle) @ axes[2])
        if spread[2] <= _CUT_FLATNESS * spread[:2].mean():
            break
        kept = rim[distance <= np.quantile(distance, 0.7)][::stride]
    else:
        return None
    in_plane = spread[:2].mean() / np.sqrt(len(kept))
    on_plane = rim[distance <= 3 * spread[2] / np.sqrt(len(kept)) + 1e-12 * diagonal]
    if len(on_plane) < max(_CUT_MIN_VERTICES, len(rim) // 2) or in_plane < _CUT_MIN_SPAN * diagonal:
        return None
    return in_plane, axes[2], on_plane


def _tilted(normal):
    """Unit directions within CUT_ANGLES of ``normal``."""
    side = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    side /= np.linalg.norm(side)
    other = np.cross(normal, side)
    out = []
    for angle, count in zip(np.radians(CUT_ANGLES), CUT_AZIMUTHS):
        for turn in 2 * np.pi * np.arange(count) / count:
            out.append(np.cos(angle) * normal + np.sin(angle) * (np.cos(turn) * side + np.sin(turn) * other))
    return np.array(out)


def describe_query(vertices, faces, spec=SignatureSpec()) -> Query:
    """A suspect's descriptors: its whole surface, and the pieces cut off along its own cuts.

    For each planar boundary loop (:func:`cut_planes`) and each direction ``d`` within 16
    degrees of the loop's normal (:data:`CUT_ANGLES`), the piece of the suspect beyond a plane
    of normal ``d`` moved just past the whole rim; kept when it holds at least
    :data:`CUT_MIN_KEEP` of the suspect's area. Where the original continued beyond the cut,
    that piece is the original's part along ``d`` exactly (the plane meets the surface only
    inside the suspect), so one of the tilted pieces is close to a stored part.
    """
    points, weights = surface_points(vertices, faces, spec.points)
    whole = _whole(points, weights, spec)
    groups = []
    for normal, rim in cut_planes(vertices, faces)[:CUT_PLANES]:
        for direction in _tilted(normal):
            kept = np.flatnonzero(points @ direction >= (rim @ direction).max())
            if weights[kept].sum() >= CUT_MIN_KEEP:
                groups.append(kept)
    if not groups:
        return Query(whole, np.zeros((0, len(whole))))
    index = np.concatenate(groups)
    labels = np.repeat(np.arange(len(groups)), [len(g) for g in groups])
    offsets, w = _normalised(points[index], weights[index], labels, len(groups))
    return Query(whole, np.sqrt(DESCRIPTORS.get(spec.descriptor).compute(offsets, w, labels, len(groups), spec)))


def nearest_cut_distances(cuts, stored):
    """Distance from the nearest of a suspect's cut pieces to the nearest part of each original:
    ``(n,)`` for ``stored`` (n, parts, size) uint8 and ``cuts`` (k, size) square roots
    (infinite when ``k`` is 0)."""
    stored = np.asarray(stored)
    cuts = np.asarray(cuts, dtype=np.float32)
    if not len(cuts):
        return np.full(len(stored), np.inf, dtype=np.float32)
    parts = decode(stored).reshape(-1, stored.shape[-1])
    squared = (np.einsum("ij,ij->i", parts, parts)[:, None] - 2 * parts @ cuts.T
               + np.einsum("ij,ij->i", cuts, cuts)[None, :])
    return np.sqrt(np.maximum(squared.reshape(len(stored), -1).min(axis=1), 0))


def query_distances(query, stored, spec, norms=None, rerank=50):
    """A suspect's distance to every original, as a catalogue query ranks them.

    Every original by its nearest part (:func:`nearest_part_distances`); the ``rerank`` nearest
    also by the refined distance (:func:`refined_distance`); when ``query`` is a :class:`Query`
    with cut pieces, the :data:`CUT_SHORTLIST` nearest also by those
    (:func:`nearest_cut_distances`). Each original keeps the smallest of its distances.

    Parameters
    ----------
    query : Query or (size,) array
        :func:`describe_query` of the suspect, or a whole-surface descriptor alone.
    stored : (n, parts, size) uint8
    spec : SignatureSpec
    norms : (n, parts) float32, optional
        :func:`squared_norms` of ``stored``.
    rerank : int

    Returns
    -------
    (n,) ndarray of float
    """
    whole, cuts = (query.whole, query.cuts) if isinstance(query, Query) else (query, ())
    distances = nearest_part_distances(whole, stored, norms).astype(float)
    count = min(len(stored), max(rerank or 0, CUT_SHORTLIST if len(cuts) else 0))
    if not count:
        return distances
    shortlist = np.argpartition(distances, count - 1)[:count] if count < len(stored) else np.arange(len(stored))
    shortlist = shortlist[np.lexsort((shortlist, distances[shortlist]))]
    if rerank:
        first = shortlist[:rerank]
        distances[first] = [refined_distance(whole, stored[i], spec) for i in first]
    if len(cuts):
        distances[shortlist] = np.minimum(distances[shortlist], nearest_cut_distances(cuts, stored[shortlist]))
    return distances


def describe_suspect(vertices, faces, spec=SignatureSpec()):
    """The descriptor of a suspect's whole surface (it is compared with every part), as
    square roots (the space :func:`nearest_part_distances` measures in)."""
    return _whole(*surface_points(vertices, faces, spec.points), spec)


def _whole(points, weights, spec):
    """The square-root descriptor of a whole quadrature."""
    labels = np.zeros(len(points), dtype=np.int64)
    offsets, w = _normalised(points, weights, labels, 1)
    return np.sqrt(DESCRIPTORS.get(spec.descriptor).compute(offsets, w, labels, 1, spec)[0])


def encode(signature):
    """A signature as bytes: the square root of each value times 255, rounded."""
    return np.round(np.sqrt(np.clip(signature, 0, 1)) * ENCODING_SCALE).astype(np.uint8)


def decode(stored):
    """Square roots of the stored values (float32), the inverse of :func:`encode` up to its rounding."""
    return np.asarray(stored, dtype=np.float32) / np.float32(ENCODING_SCALE)


def squared_norms(stored):
    """Squared lengths of every stored descriptor, ``(n, parts)`` float32, for the fast query."""
    out = np.empty(stored.shape[:2], dtype=np.float32)
    chunk = _chunk(stored)
    for start in range(0, len(stored), chunk):
        block = decode(stored[start:start + chunk])
        out[start:start + chunk] = np.einsum("npd,npd->np", block, block)
    return out


def nearest_part_distances(query, stored, norms=None):
    """Hellinger distance from a suspect to the nearest part of each original.

    Parameters
    ----------
    query : (size,) array
        :func:`describe_suspect` of the suspect.
    stored : (n, parts, size) uint8
        :func:`encode` of the originals' signatures.
    norms : (n, parts) float32, optional
        :func:`squared_norms` of ``stored`` (computed here if not given; an index keeps them).

    Returns
    -------
    (n,) ndarray of float32
        ``min over parts of ||query - sqrt(part)||``, the Hellinger distance times sqrt 2.
    """
    stored = np.asarray(stored)
    if norms is None:
        norms = squared_norms(stored)
    query = np.asarray(query, dtype=np.float32)
    length = float(query @ query)
    scaled = query * np.float32(-2 / ENCODING_SCALE)  # decode folded into the query: one pass less
    out = np.empty(len(stored), dtype=np.float32)
    parts, size = stored.shape[1:]
    chunk = _chunk(stored)

    def scan(first, last):
        for start in range(first, last, chunk):
            end = min(start + chunk, last)
            squared = stored[start:end].reshape(-1, size).astype(np.float32) @ scaled
            squared += norms[start:end].reshape(-1)
            out[start:end] = squared.reshape(-1, parts).min(axis=1)

    # A large index is scanned by a thread per core (numpy's conversions and BLAS release the
    # GIL; each thread writes its own rows, so the result is the same): 0.14 -> 0.09 s at 10^5.
    threads = pool_threads()
    threads = (os.cpu_count() or 1) if threads < 1 else threads
    blocks = -(-len(stored) // chunk)
    if threads > 1 and blocks >= 8 * threads:
        bounds = [min(len(stored), chunk * (blocks * k // (4 * threads))) for k in range(4 * threads + 1)]
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(scan, bounds[:-1], bounds[1:]))
    else:
        scan(0, len(stored))
    return np.sqrt(np.maximum(out + np.float32(length), 0))


def _neighbourhoods(spec):
    """The small sets of parts whose convex hulls :func:`refined_distance` searches: for every
    triangle of neighbouring directions, the parts of two neighbouring fractions (the largest
    fraction with the whole surface)."""
    cached = _NEIGHBOURHOODS.get(spec)
    if cached is not None:
        return cached
    sets = []
    shares = len(spec.fractions)
    if spec.directions >= 4:
        triangles = ConvexHull(sphere_directions(spec.directions)).simplices
        order = np.argsort(spec.fractions)
        for triangle in triangles:
            for k in range(shares):
                rows = [1 + d * shares + order[k] for d in triangle]
                rows += [1 + d * shares + order[k + 1] for d in triangle] if k + 1 < shares else [0]
                sets.append(rows)
    # One array, every set padded to the longest by repeating its first part (which leaves its
    # hull as it is).
    width = max((len(rows) for rows in sets), default=0)
    sets = np.array([rows + rows[:1] * (width - len(rows)) for rows in sets], dtype=np.int64).reshape(-1, width)
    _NEIGHBOURHOODS[spec] = sets
    return sets


_NEIGHBOURHOODS = {}


def refined_distance(query, stored, spec):
    """Distance from a suspect to the nearest point of the convex hulls of neighbouring parts
    of one original (and to its nearest part, if that is closer).

    A cut whose direction or share lies between the stored ones gives a descriptor between
    theirs; the hull of the six nearest stored parts (three directions, two shares) holds an
    approximation of it. Non-negative least squares with weights summing to one find the
    nearest hull point. Hulls are visited nearest bounding ball first, and the search stops at
    the first whose ball (or linear span) is farther than the best distance found (no nearer
    point can be in it), so the result is that of visiting every hull; a millisecond or two per
    original, so it re-ranks the best candidates of :func:`nearest_part_distances`, not the
    whole catalogue.
    """
    parts = decode(stored).astype(float)
    query = np.asarray(query, dtype=float)
    best = float(np.sqrt(((parts - query) ** 2).sum(axis=1)).min())
    sets = _neighbourhoods(spec)
    if not len(sets):
        return best
    members = parts[sets]  # (sets, rows, size)
    centres = members.mean(axis=1)
    radii = np.sqrt(((members - centres[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
    lower = np.sqrt(((centres - query) ** 2).sum(axis=1)) - radii
    # A second lower bound, where the ball's does not already rule a hull out: the distance to
    # the parts' linear span (which holds the hull). One batched QR for all such hulls leaves a
    # few least-squares searches per original instead of a few hundred (the same
    # result: no hull nearer than the best is ever skipped; the margin covers the QR's rounding).
    near = np.flatnonzero(lower < best)
    if len(near):
        frame, _ = np.linalg.qr(members[near].transpose(0, 2, 1))
        inside = np.einsum("kdr,d->kr", frame, query)
        span = np.sqrt(np.maximum(query @ query - np.einsum("kr,kr->k", inside, inside), 0)) - 1e-9
        lower[near] = np.maximum(lower[near], span)
    # Rows of the least-squares system: the descriptor, then a heavy row for sum(weights) = 1.
    heavy = 100.0
    target = np.concatenate([query, [heavy]])
    for k in np.argsort(lower, kind="stable"):
        if lower[k] >= best:
            break
        basis = np.vstack([members[k].T, np.full(members.shape[1], heavy)])
        weights, _ = nnls(basis, target)
        best = min(best, float(np.linalg.norm(members[k].T @ weights - query)))
    return best
