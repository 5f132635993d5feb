"""Small geometry helpers shared by the pipeline, written once.

Many helpers take and return coordinates as ``(3, k)`` arrays, one row per axis: gathers and
arithmetic on contiguous rows are several times faster than on ``(k, 3)`` arrays, which matters
at millions of vertices.

Examples
--------
>>> import numpy as np
>>> vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
>>> faces = np.array([[0, 1, 2]])
>>> bool(bbox_diagonal(vertices) == np.sqrt(2))
True
>>> a, b, c = corners(vertices, faces)
>>> unit_normals(cross(b - a, c - a))[:, 0]
array([0., 0., 1.])
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


#: Coordinates beyond this overflow double precision in the pipeline's products of up to four
#: of them (squared face areas); a mesh smaller than its inverse underflows the same way.
#: Checked before any computation.
LARGEST_COORDINATE = 1e70


def range_problem(vertices):
    """Why double precision cannot compute with these (n, 3) finite coordinates, or None: a
    coordinate beyond `LARGEST_COORDINATE` (products overflow), or a mesh smaller than its
    inverse (products underflow). Nothing is squared here.

    >>> range_problem(np.array([[0.0, 0, 0], [1, 2, 3]])) is None
    True
    >>> range_problem(np.array([[0.0, 0, 0], [1e200, 0, 0]]))
    'coordinates reach 1.0e+200: beyond 1e+70 the products of coordinates overflow double precision; rescale the mesh'
    """
    if len(vertices) == 0:
        return None
    vertices = np.asarray(vertices, dtype=float)
    largest = float(max(-vertices.min(), vertices.max()))  # the largest |coordinate|, no (n, 3) temporary
    if largest > LARGEST_COORDINATE:
        return (f"coordinates reach {largest:.1e}: beyond {LARGEST_COORDINATE:.0e} the products of coordinates "
                "overflow double precision; rescale the mesh")
    extent = float(bbox_extents(vertices).max())
    if 0 < extent < 1 / LARGEST_COORDINATE:
        return (f"the mesh is only {extent:.1e} across: below {1 / LARGEST_COORDINATE:.0e} the products of its "
                "sizes underflow double precision; rescale the mesh")
    return None


def same_array(a, b):
    """``np.array_equal(a, b)``, at once when both are the same array: detection asks it of one
    (m, 3) face array several times, each full comparison a pass over every face.

    >>> faces = np.array([[0, 1, 2]]); same_array(faces, faces), same_array(faces, faces[:, ::-1])
    (True, False)
    """
    return a is b or bool(np.array_equal(a, b))


def bbox_diagonal(vertices):
    """Length of the bounding-box diagonal of (n, 3) points (0 for no points)."""
    if len(vertices) == 0:
        return 0.0
    return float(np.linalg.norm(bbox_extents(vertices)))


def bbox_extents(vertices):
    """``np.ptp(vertices, axis=0)`` of (n, 3) points, along the rows of the transpose: reducing an
    (n, 3) array over axis 0 is 10 x slower."""
    coordinates = np.ascontiguousarray(np.asarray(vertices, dtype=float).T)
    return coordinates.max(axis=1) - coordinates.min(axis=1)


def corners(vertices, faces):
    """The three corners of every face, each a (3, m) array of x, y and z rows."""
    coordinates = np.ascontiguousarray(np.asarray(vertices, dtype=float).T)
    return [np.take(coordinates, corner, axis=1) for corner in np.ascontiguousarray(np.asarray(faces).T)]


def cross(u, v):
    """Cross products of (3, k) arrays of vectors (the arithmetic of ``np.cross``)."""
    out = np.empty_like(u)
    for axis, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
        np.subtract(u[i] * v[j], u[j] * v[i], out=out[axis])
    return out


def dot(u, v):
    """Dot products of (3, k) arrays of vectors."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def length(vectors):
    """Euclidean lengths of a (3, k) array of vectors."""
    return np.sqrt(vectors[0] ** 2 + vectors[1] ** 2 + vectors[2] ** 2)


def unit_normals(vectors):
    """Unit vectors along a (3, k) array of vectors; zero where a vector is zero (a degenerate
    face's cross product)."""
    size = length(vectors)
    size[size == 0] = 1.0
    return vectors / size


def vertex_normals(face_vectors, faces, n):
    """Unit sum, at each of ``n`` vertices, of the (3, m) ``face_vectors`` of its faces; zero
    for vertices that no face uses.

    With unit face normals this is the area-independent average normal; with normals times
    areas it is the area-weighted one.
    """
    normals = np.zeros((3, n))
    face_corners = np.ascontiguousarray(np.asarray(faces).T)
    for axis in range(3):
        for corner in face_corners:  # bincount is much faster than np.add.at
            normals[axis] += np.bincount(corner, weights=face_vectors[axis], minlength=n)
    return unit_normals(normals)


def boundary_edges(faces, n):
    """Edges used by only one triangle, as (k, 2) vertex pairs (smaller index first)."""
    faces = np.asarray(faces)
    m = len(faces)
    keys = np.empty(3 * m, dtype=np.int64)
    for k in range(3):  # the edges (0, 1), (1, 2), (2, 0) of each face, built in place
        a, b = faces[:, k], faces[:, (k + 1) % 3]
        key = keys[k * m : (k + 1) * m]
        np.minimum(a, b, out=key, casting="unsafe")
        key *= n
        key += np.maximum(a, b)
    keys.sort()
    lone = np.ones(len(keys), dtype=bool)  # a key equal to neither neighbour occurs once
    lone[1:] &= keys[1:] != keys[:-1]
    lone[:-1] &= keys[:-1] != keys[1:]
    keys = keys[lone]
    return np.stack([keys // n, keys % n], axis=1)


def boundary_vertices(faces, n):
    """Vertices on an edge used by only one triangle."""
    return np.unique(boundary_edges(faces, n))


@dataclass
class Welded:
    """A mesh with exactly coincident vertices merged, so that seam and triangle-soup copies of a
    point move together (separately watermarked copies would crack the surface).

    Examples
    --------
    >>> soup = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    >>> welded = Welded.of(soup, np.array([[0, 1, 2], [3, 4, 5]]))
    >>> len(welded.vertices), welded.faces.tolist(), welded.inverse.tolist()
    (4, [[0, 1, 2], [1, 3, 2]], [0, 1, 2, 1, 3, 2])
    """

    vertices: np.ndarray
    faces: np.ndarray
    inverse: np.ndarray  # welded index of every original vertex

    def merge(self, vertices):
        """Per welded vertex, the mean of the rows of ``vertices`` that it merged (``vertices``
        has the unwelded mesh's rows, e.g. a copy whose seams have come apart)."""
        counts = np.bincount(self.inverse, minlength=len(self.vertices))[:, None]
        merged = np.stack([np.bincount(self.inverse, weights=vertices[:, axis], minlength=len(self.vertices))
                           for axis in range(3)], axis=1)
        return merged / counts

    @classmethod
    def of(cls, vertices, faces):
        # Exact duplicates share their bit pattern: group rows by a hash of their bytes, then
        # confirm equality, which is much faster than np.unique(axis=0) on millions of rows.
        # + 0.0 turns -0.0 into 0.0: the same point must give the same bits.
        bits = np.ascontiguousarray(vertices + 0.0).view(np.uint64)
        keys = (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) ^ bits[:, 2]
        # Most meshes have no duplicates, which a plain sort shows several times faster than the
        # stable argsort that grouping needs.
        ordered = np.sort(keys)
        if not np.any(ordered[1:] == ordered[:-1]):
            return cls(vertices, faces, np.arange(len(vertices)))
        order = np.argsort(keys, kind="stable")
        same_key = keys[order][1:] == keys[order][:-1]
        # Confirm equality only where the keys agree.
        pair = np.flatnonzero(same_key)
        same_row = np.zeros_like(same_key)
        same_row[pair] = np.all(vertices[order[pair + 1]] == vertices[order[pair]], axis=1)
        if np.any(same_key & ~same_row):  # a hash collision: fall back to the exact method
            return cls._by_sorting(vertices, faces)
        # Each group's representative is its first row in file order (the stable sort keeps it).
        group = np.concatenate([[0], np.cumsum(~same_row)])
        first_of_group = order[np.concatenate([[True], ~same_row])]
        return cls._from_groups(vertices, faces, order, group, first_of_group)

    @classmethod
    def _by_sorting(cls, vertices, faces):
        _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(inverse.ravel(), kind="stable")
        return cls._from_groups(vertices, faces, order, inverse.ravel()[order], first)

    @classmethod
    def _from_groups(cls, vertices, faces, order, group, first_of_group):
        # Number groups by first appearance, so the welded mesh keeps the file's order.
        rank = np.empty(len(first_of_group), dtype=np.int64)
        rank[np.argsort(first_of_group, kind="stable")] = np.arange(len(first_of_group))
        inverse = np.empty(len(vertices), dtype=np.int64)
        inverse[order] = rank[group]
        welded = vertices[np.sort(first_of_group)]
        return cls(welded, inverse[faces] if len(faces) else faces, inverse)


def locality_order(vertices):
    """An order of the vertices along a Morton (Z-order) curve of a 1024^3 grid over their box:
    vertices near each other in space are mostly near each other in the order."""
    vertices = np.asarray(vertices, dtype=float)
    if len(vertices) == 0:
        return np.zeros(0, dtype=np.int64)
    low, size = vertices.min(axis=0), float(np.max(np.ptp(vertices, axis=0)))
    cells = np.clip((vertices - low) * (1023.0 / size if size > 0 else 0.0), 0, 1023).astype(np.int64)
    code = np.zeros(len(vertices), dtype=np.int64)
    for axis in range(3):
        x = cells[:, axis]
        x = (x | (x << 16)) & 0x30000FF
        x = (x | (x << 8)) & 0x300F00F
        x = (x | (x << 4)) & 0x30C30C3
        x = (x | (x << 2)) & 0x9249249
        code |= x << axis
    return np.argsort(code, kind="stable")


def sorted_query(tree, points, **options):
    """``tree.query(points, **options)``, the points taken in a locality order: neighbouring
    queries walk the same nodes of the tree, which stay in cache (20,000 suspect points on the
    tree of a 10^6-vertex original: 0.064 s instead of 0.094 s on one core). Each answer is the
    one its point gets alone, put back in the given order."""
    points = np.asarray(points)
    order = locality_order(points)
    answers = tree.query(points[order], **options)
    back = []
    for answer in answers:
        given = np.empty_like(answer)
        given[order] = answer
        back.append(given)
    return tuple(back)
