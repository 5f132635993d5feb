"""The vertex correspondence of a suspect that has the original's triangles in another order.

File converters and mesh libraries often renumber the vertices and store the faces in another
order without changing a single triangle. Such a copy has the original's connectivity, but
compared array to array it looks like a new one, and the detector would read it only along the
rays (``resample.py``). :func:`match_vertices` recovers the renumbering of a registered suspect
(in the original's frame) and proves it: the suspect's faces, renamed through it, must be the
original's faces exactly, as a multiset of unordered triples, and the map must be a bijection.
Any doubt leaves the suspect as it is, so a wrong correspondence is never accepted.

The candidate map is the nearest original vertex of each suspect vertex (a KD-tree). A
smoothed copy moves vertices by up to about a vertex spacing of a dense scan, so some nearest
neighbours are wrong: every vertex of a face that does not map onto an original face is unset,
and the unset ones are set again from their set neighbours over the faces (the third corner of a
face whose other two are set is one of the two original vertices opposite their edge).

:func:`same_triangles` is the exact test on its own; ``resample.py`` uses it to know that a
suspect whose faces are stored in another order still has the original's connectivity.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import same_array, sorted_query
from ._threads import pool_threads

# Faces of a sample whose renamed corners are checked before the whole map is made: below this
# share mapping onto original faces the suspect is taken as another connectivity at once.
PROBE_FACES = 1_000
PROBE_SHARE = 0.5
# Rounds of setting unset vertices from their neighbours, at most.
MAX_ROUNDS = 1_000
# Queries of more faces than this are sorted first.
_SORT_QUERIES = 10_000
# Rings of faces unset around the wrong vertices: one repair with each, at most.
REPAIR_RINGS = (1, 2, 4)


@dataclass(frozen=True, eq=False)
class Match:
    """A proven vertex correspondence (:func:`match_vertices`).

    Attributes
    ----------
    order : ndarray (n,) int
        The suspect vertex of each original vertex: ``suspect_vertices[order]`` is the suspect
        in the original's vertex order.
    faces : ndarray (m, 3) int
        The suspect's faces in its own storage order and corner order, their corners named by
        original vertex numbers (what an order-dependent smoother saw).
    identity : bool
        Whether the suspect's vertices were already in the original's order.
    repaired : int
        Suspect vertices whose nearest original vertex was not their match (set from the faces).
    """

    order: np.ndarray
    faces: np.ndarray
    identity: bool
    repaired: int = 0


class Triangles:
    """A face array as a sorted multiset of triangles, made once for many tests.

    Each face becomes one int64 key: its sorted corners as ``(a * n + b) * n + c`` when that fits
    (else ``rank(a * n + b) * n + c``, the rank among this array's distinct corner pairs: exact
    for any mesh whose face and vertex counts are below 3e9), times two, plus its orientation
    (whether, read from its smallest corner on, the next corner is smaller than the last one).
    """

    def __init__(self, faces, n):
        self.n = int(n)
        self._direct = self.n < 2**20  # 2 n**3 < 2**63
        self._pairs = None
        if not self._direct:
            rows = _sorted_rows(faces)
            self._pairs = np.unique(rows[:, 0] * self.n + rows[:, 1])
        keys = self.keys_of(faces)
        keys.sort()
        self.keys = keys
        self.count = len(keys)

    def keys_of(self, faces, reverse=False):
        """The keys of other faces on the same vertices (-1 for a face whose corner pair no
        face of this array has: it cannot be one of them); ``reverse`` reads each face the other
        way round."""
        rows = _sorted_rows(faces)
        pairs = rows[:, 0] * self.n + rows[:, 1]
        if self._direct:
            keys = pairs * self.n + rows[:, 2]
        else:
            where = np.minimum(np.searchsorted(self._pairs, pairs), max(len(self._pairs) - 1, 0))
            known = self._pairs[where] == pairs if len(self._pairs) else np.zeros(len(pairs), dtype=bool)
            keys = np.where(known, where * self.n + rows[:, 2], -1)
        return np.where(keys >= 0, 2 * keys + (_orientation(faces) ^ reverse), -1)

    def contains(self, faces, oriented=True, reverse=False):
        """Whether each face is one of these: wound the same way (``oriented``; the other way
        with ``reverse``), or in any way."""
        keys = self.keys_of(faces, reverse)
        if not oriented:
            keys &= ~1  # the first of the two keys a triangle can have
        if not self.count:
            return np.zeros(len(keys), dtype=bool)
        # Sorted queries walk the sorted keys in step: several times faster than random ones on
        # a million faces (the search starts from the last one's place).
        order = np.argsort(keys) if len(keys) > _SORT_QUERIES else slice(None)
        where = np.minimum(np.searchsorted(self.keys, keys[order]), self.count - 1)
        found = np.empty_like(keys)
        found[order] = self.keys[where]
        return (keys >= 0) & ((found == keys) if oriented else ((found >> 1) == (keys >> 1)))

    def equals(self, faces, oriented=False, reverse=False):
        """Whether ``faces`` are these faces as a multiset: of triangles wound the same way
        (``oriented``; the other way with ``reverse``), or of unordered triples."""
        faces = np.asarray(faces)
        if len(faces) != self.count:
            return False
        keys = self.keys_of(faces, reverse)
        keys.sort()
        if oriented:
            return bool(np.array_equal(keys, self.keys))
        return bool(np.array_equal(keys >> 1, self.keys >> 1))


def same_triangles(faces, reference_faces, n, reference=None):
    """Whether two face arrays on ``n`` vertices hold the same triangles (unordered corners, any
    face order; a repeated face counts as often as it is repeated).

    Parameters
    ----------
    faces, reference_faces : (m, 3) int arrays
    n : int
        Vertex count of both.
    reference : Triangles, optional
        ``Triangles(reference_faces, n)``, when already made.

    Examples
    --------
    >>> import numpy as np
    >>> faces = np.array([[0, 1, 2], [2, 1, 3]])
    >>> same_triangles(faces[::-1, [1, 2, 0]], faces, 4), same_triangles([[0, 1, 3], [2, 1, 3]], faces, 4)
    (True, False)
    """
    faces, reference_faces = np.asarray(faces), np.asarray(reference_faces)
    if faces.shape != reference_faces.shape:
        return False
    if same_array(faces, reference_faces):
        return True
    return (reference or Triangles(reference_faces, n)).equals(faces)


def match_vertices(vertices, faces, reference_vertices, reference_faces, reference=None, tree=None):
    """The correspondence of a suspect whose triangles are the reference's, renumbered and
    stored in another order, proven exactly; None when there is none (or it cannot be found).

    Parameters
    ----------
    vertices, faces : arrays
        The suspect, registered into the reference's frame.
    reference_vertices, reference_faces : arrays
        The original (welded, as the detector reads it).
    reference : Triangles, optional
        ``Triangles(reference_faces, len(reference_vertices))``, when already made.
    tree : scipy.spatial.cKDTree, or a callable returning it, optional
        Of ``reference_vertices``, when already made (a callable is called only when the
        vertices are not in the reference's order).

    Returns
    -------
    Match or None
        None unless the suspect has the reference's vertex and face counts, every vertex
        matches one reference vertex and the renamed faces are the reference's faces exactly.

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> sphere = trimesh.creation.icosphere(subdivisions=2)
    >>> rng = np.random.default_rng(0)
    >>> order = rng.permutation(len(sphere.vertices))
    >>> renamed = np.argsort(order)[sphere.faces][rng.permutation(len(sphere.faces))]
    >>> suspect = sphere.vertices[order]
    >>> match = match_vertices(suspect, renamed, sphere.vertices, sphere.faces)
    >>> bool(np.array_equal(suspect[match.order], sphere.vertices)), match.identity
    (True, False)
    >>> match_vertices(suspect, renamed[1:], sphere.vertices, sphere.faces) is None
    True
    """
    vertices = np.asarray(vertices, dtype=float)
    reference_vertices = np.asarray(reference_vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    reference_faces = np.asarray(reference_faces, dtype=np.int64)
    n, m = len(reference_vertices), len(reference_faces)
    if len(vertices) != n or faces.shape != reference_faces.shape or n == 0 or m == 0:
        return None
    if faces.min() < 0 or faces.max() >= n:
        return None
    reference = reference or Triangles(reference_faces, n)
    probe = faces[np.linspace(0, m - 1, min(m, PROBE_FACES)).astype(np.int64)]
    # The cheap case first: the vertices kept their numbers (only the faces moved, or nothing).
    if reference.contains(probe, oriented=False).all() and reference.equals(faces):
        return Match(np.arange(n), faces, True)
    if tree is None:
        from scipy.spatial import cKDTree  # loaded only when a suspect may be renumbered

        tree = cKDTree(reference_vertices, balanced_tree=False, compact_nodes=False)
    elif callable(tree):
        tree = tree()
    # A probe of the nearest-neighbour map first: a suspect of another connectivity with the same
    # counts (rare) is turned away for the price of the tree. The probe also tells whether the
    # suspect's faces are wound the original's way or all the other way (a mirrored file).
    corners, inverse = np.unique(probe, return_inverse=True)
    near = tree.query(vertices[corners], workers=1)[1][inverse.reshape(probe.shape)]
    kept, turned = (np.mean(reference.contains(near, reverse=r)) for r in (False, True))
    if max(kept, turned) < PROBE_SHARE:
        return None
    reverse = bool(turned > kept)
    nearest = sorted_query(tree, vertices, workers=pool_threads())[1].astype(np.int64)
    assigned = _repaired(nearest, faces, reference_faces, reference, vertices, reference_vertices, reverse)
    if assigned is None:
        return None
    renamed = assigned[faces]
    if not reference.equals(renamed, oriented=True, reverse=reverse):
        return None
    order = np.empty(n, dtype=np.int64)
    order[assigned] = np.arange(n)
    return Match(order, renamed, False, int(np.count_nonzero(assigned != nearest)))


def _repaired(nearest, faces, reference_faces, reference, vertices, reference_vertices, reverse):
    """The nearest-neighbour map made a bijection that takes every face onto a reference face
    wound as all are (``reverse``: the other way), or None.

    The vertices of faces it does not map so, and of targets it gives twice, are unset with the
    ring of faces around them, and set again from their neighbours over the faces; if that
    leaves faces that do not map, their vertices are unset with a wider ring, and so on."""
    n = len(nearest)
    assigned = nearest.copy()
    # Vertices in no face are matched last, among the reference's own such vertices: no face
    # checks them, and their nearest neighbours may be any vertex of the surface.
    loose = np.bincount(faces.ravel(), minlength=n) == 0
    assigned[loose] = -1
    wrong = ~reference.contains(assigned[faces], reverse=reverse)
    for rings in REPAIR_RINGS:
        in_faces = np.flatnonzero(~loose)
        used = assigned[in_faces]
        twice = np.bincount(used[used >= 0], minlength=n) > 1
        bad = np.zeros(n, dtype=bool)
        bad[faces[wrong].ravel()] = True
        bad[in_faces[(used >= 0) & twice[np.maximum(used, 0)]]] = True
        if not bad.any() and not (assigned < 0).any():
            return assigned
        if not bad.any():
            break  # only vertices in no face are left
        # A wrong vertex can sit in faces that still map (two corners of a triangle exchanged
        # by a smoothing that shrank it): its neighbours are unset too.
        for _ in range(rings):
            bad[faces[bad[faces].any(axis=1)].ravel()] = True
        assigned[bad] = -1
        # Only a free reference vertex (taken by no set vertex) can be an unset vertex's match:
        # the faces without one can give none, and the table is made of the others alone.
        free = np.ones(n, dtype=bool)
        free[assigned[assigned >= 0]] = False
        opposite = _Opposites(reference_faces[free[reference_faces].any(axis=1)], n)
        _spread(assigned, faces, opposite, vertices, reference_vertices)
        # Only the faces of the vertices set again can have changed (a face with a vertex left
        # unset maps onto none: it is unset again, with a wider ring).
        touched = bad[faces].any(axis=1)
        wrong[touched] = ~reference.contains(assigned[faces[touched]], reverse=reverse)
    else:
        if wrong.any():
            return None
    if (assigned < 0).any():
        # Vertices in no face: the free reference vertices, by distance (nothing checks these;
        # a vertex in no face carries no evidence either).
        rest = np.flatnonzero(assigned < 0)
        taken = np.zeros(n, dtype=bool)
        taken[assigned[assigned >= 0]] = True
        free = np.flatnonzero(~taken)
        if len(rest) != len(free):
            return None
        assigned[rest] = free[_nearest_assignment(vertices[rest], reference_vertices[free])]
    if np.bincount(assigned, minlength=n).max() != 1:
        return None
    return assigned


def _spread(assigned, faces, opposite, vertices, reference_vertices):
    """Set unset vertices (-1) from their set neighbours over the faces, in place: the free corner
    of a face whose other two are set is the one free reference vertex opposite their edge, or
    (when no face points at a single one) the nearer of two free ones."""
    n = len(assigned)
    taken = np.zeros(n, dtype=bool)
    taken[assigned[assigned >= 0]] = True
    # Only faces with an unset corner can set one; the list shrinks as vertices are set.
    open_faces = faces[(assigned[faces] < 0).any(axis=1)]
    for _ in range(MAX_ROUNDS):
        mapped = assigned[open_faces]
        count = (mapped < 0).sum(axis=1)
        open_faces, mapped, count = open_faces[count > 0], mapped[count > 0], count[count > 0]
        one = count == 1
        if not one.any():
            return
        rows, mapped_one = open_faces[one], mapped[one]
        corner = np.argmax(mapped_one < 0, axis=1)
        index = np.arange(len(rows))
        vertex = rows[index, corner]
        a, b = mapped_one[index, (corner + 1) % 3], mapped_one[index, (corner + 2) % 3]
        first, second = opposite.of(a, b)
        first = np.where((first >= 0) & ~taken[np.maximum(first, 0)], first, -1)
        second = np.where((second >= 0) & ~taken[np.maximum(second, 0)], second, -1)
        single = (first >= 0) != (second >= 0)
        chosen = _without_conflicts(vertex[single], np.where(first >= 0, first, second)[single], None)
        if chosen is None:
            both = (first >= 0) & (second >= 0)
            if not both.any():
                return
            v, f, s = vertex[both], first[both], second[both]
            df = np.sum((vertices[v] - reference_vertices[f]) ** 2, axis=1)
            ds = np.sum((vertices[v] - reference_vertices[s]) ** 2, axis=1)
            chosen = _without_conflicts(v, np.where(df <= ds, f, s), np.minimum(df, ds))
            if chosen is None:
                return
        assigned[chosen[0]] = chosen[1]
        taken[chosen[1]] = True


def _nearest_assignment(points, targets):
    """A bijection of points onto as many targets by mutual nearest neighbours: each round pairs
    every point and target that are each other's nearest among those left (the closest pair left
    always is one), until none is left."""
    from scipy.spatial import cKDTree

    pick = np.full(len(points), -1, dtype=np.int64)
    left_points, left_targets = np.arange(len(points)), np.arange(len(targets))
    while len(left_points):
        to_target = cKDTree(targets[left_targets]).query(points[left_points])[1]
        to_point = cKDTree(points[left_points]).query(targets[left_targets])[1]
        mutual = to_point[to_target] == np.arange(len(left_points))
        pick[left_points[mutual]] = left_targets[to_target[mutual]]
        left_targets = np.delete(left_targets, to_target[mutual])
        left_points = left_points[~mutual]
    return pick


def _without_conflicts(vertex, candidate, distance):
    """Proposals (suspect vertex, reference vertex) kept only where they are unambiguous: with no
    ``distance``, a vertex given two different candidates or a candidate given two vertices drops
    out; with one, the nearest proposal of each candidate and vertex wins. None if none is left."""
    if not len(vertex):
        return None
    if distance is None:
        size = int(max(vertex.max(), candidate.max())) + 1
        pairs = np.unique(vertex * size + candidate)
        v, c = pairs // size, pairs % size
        once_v = np.unique(v, return_counts=True)
        once_c = np.unique(c, return_counts=True)
        keep = (np.isin(v, once_v[0][once_v[1] == 1])) & (np.isin(c, once_c[0][once_c[1] == 1]))
    else:
        order = np.argsort(distance, kind="stable")
        v, c = vertex[order], candidate[order]
        keep = np.zeros(len(v), dtype=bool)
        keep[np.unique(c, return_index=True)[1]] = True
        first_v = np.zeros(len(v), dtype=bool)
        first_v[np.unique(v, return_index=True)[1]] = True
        keep &= first_v
    if not keep.any():
        return None
    return v[keep], c[keep]


class _Opposites:
    """The vertices opposite each edge in some faces (two on a manifold edge, one on a boundary)."""

    def __init__(self, faces, n):
        self.n = n
        a, b, c = faces.T
        low = np.concatenate([np.minimum(a, b), np.minimum(b, c), np.minimum(c, a)])
        high = np.concatenate([np.maximum(a, b), np.maximum(b, c), np.maximum(c, a)])
        keys = low * n + high
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.opposite = np.concatenate([c, a, b])[order]

    def of(self, a, b):
        """The first two vertices opposite each edge (a, b) in these faces, -1 where there are
        fewer; an edge with more (non-manifold) gives -1 twice, so nothing is set across it."""
        keys = np.minimum(a, b) * self.n + np.maximum(a, b)
        low = np.searchsorted(self.keys, keys, side="left")
        high = np.searchsorted(self.keys, keys, side="right")
        count = high - low
        last = max(len(self.keys) - 1, 0)
        first = np.where((count >= 1) & (count <= 2), self.opposite[np.minimum(low, last)], -1)
        second = np.where(count == 2, self.opposite[np.minimum(low + 1, last)], -1)
        return first, second


def _orientation(faces):
    """Per face, read from its smallest corner on: whether the next corner is smaller than the
    last one (the same for a face and its rotations, the other for the face turned over). Of
    three distinct corners read in a cycle, two steps go up on one way round, one on the other."""
    faces = np.asarray(faces, dtype=np.int64)
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ups = (a < b).astype(np.int64) + (b < c) + (c < a)
    return (ups == 2).astype(np.int64)


def _sorted_rows(faces):
    """Each face's corners in ascending order, int64."""
    faces = np.asarray(faces, dtype=np.int64)
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    low = np.minimum(np.minimum(a, b), c)
    high = np.maximum(np.maximum(a, b), c)
    return np.stack([low, a + b + c - low - high, high], axis=1)
