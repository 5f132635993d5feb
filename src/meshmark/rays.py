"""Ray casting on a triangle mesh, in double precision: where does the ray from a centre through
each of many target points meet a surface? (The paper's resampling step, section 3.2 a, is built
on it in ``resample.py``.)

Embree finds which triangle a ray meets; the hit is then recomputed in double precision on that
triangle, because embree works in float32 and the watermark is about 1e-4 of the model's size.
The scene is built in robust mode: the default mode misses many rays aimed exactly at vertices and
edges. Each vertex is cast twice, from just inside and just outside it, and the hit nearest to the
vertex is kept. Rays that still miss, or whose hit lies too far away, slipped through a vertex or
an edge: they are intersected exactly, in double precision, with the triangles near their target.
"""
from __future__ import annotations

import os
from functools import cached_property

import numpy as np

from . import _embree
from ._threads import pool_threads
from .errors import ParameterError
from .geometry import cross, dot, locality_order, sorted_query

# Rays are cast from this far (as a fraction of the bbox diagonal) on either side of the vertex.
_OFFSET = 1e-6
# Exact intersections are computed this many triangles (or rays) at a time: enough to amortise
# numpy's per-call cost, few enough that the temporaries stay in cache and memory stays bounded.
_CHUNK = 65_536
_RAY_CHUNK = 20_000
_FAN_CHUNK = 8_192


#: A suspect vertex within this share of its norm of its target's ray lies on that ray for
#: `Surface.fan_hits` (rounding of a move along the ray is about 1e-16 of it).
ON_RAY = 1e-12


def _along_ray(vertices, index, centre, unit):
    """Distance along each unit ray (k, 3) from ``centre`` of the vertex ``index`` of that ray, and
    the vertex's distance from the ray, one coordinate at a time."""
    along = np.zeros(len(index))
    offsets = []
    for axis in range(3):
        w = np.take(vertices[:, axis], index) - centre[axis]
        offsets.append(w)
        along += w * unit[:, axis]
    off = np.zeros(len(index))
    for axis in range(3):
        off += (offsets[axis] - along * unit[:, axis]) ** 2
    return along, np.sqrt(off)


class Surface:
    """A triangle mesh prepared once for many ray queries (double-precision hits).

    Parameters
    ----------
    vertices : (n, 3) float array
    faces : (m, 3) int array
    origin : (3,) array, optional
        Coordinates are shifted by this point before they go to embree (float32), so that
        precision is best near it. Use the centre the rays start from.
    """

    def __init__(self, vertices, faces, origin=None):
        vertices = np.asarray(vertices, dtype=float)
        faces = np.asarray(faces, dtype=np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ParameterError("ray casting needs a mesh with triangle faces; this one has none")
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=float)
        self._given = vertices  # shifted on first use (`vertices`): the on-ray hits need no copy
        self.faces = faces
        self._scene = None  # built on first use: uploading geometry to embree is slow
        self._tree = None
        self._incidence = None

    @cached_property
    def vertices(self):
        """The vertices shifted by `origin`, float64, (n, 3)."""
        return self._given - self.origin

    @cached_property
    def _coordinates(self):
        # One row per axis, (3, n), and one row per corner, (3, m): gathers and arithmetic on
        # contiguous rows are several times faster than on (n, 3) arrays.
        return np.ascontiguousarray(self.vertices.T)

    @cached_property
    def _face_rows(self):
        return np.ascontiguousarray(self.faces.T)

    def _terms(self, centre, triangle):
        """The ray-independent terms of the Moller-Trumbore test of ``triangle`` (an index array
        or a slice) for rays from ``centre``, as (3, k) arrays ``w, r, q`` and a (k,) array
        ``e2.q``. The determinant and the barycentric coordinates of a ray ``d`` are then the
        dot products of ``d`` with ``w``, ``r`` and ``q`` (scalar triple products rearranged),
        so each ray costs three dot products instead of two cross products."""
        a, b, c = (np.take(self._coordinates, self._face_rows[k, triangle], axis=1) for k in range(3))
        return self._terms_of(centre, a, b, c)

    @staticmethod
    def _terms_of(centre, a, b, c):
        """`_terms` of the triangles with corners ``a, b, c`` ((3, k) rows)."""
        e1, e2, s = b - a, c - a, centre[:, None] - a
        q = cross(s, e1)
        return cross(e2, e1), cross(e2, s), q, dot(e2, q)

    @staticmethod
    def _hits(terms, directions, tol=1e-9):
        """Ray parameter where each line from the centre along ``directions`` (3, k) meets its
        triangle, NaN where it passes outside (with a tolerance that keeps hits exactly on an
        edge or a vertex)."""
        w, r, q, numerator = terms
        determinant = dot(directions, w)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = 1.0 / determinant
            u = f * dot(directions, r)
            v = f * dot(directions, q)
            t = f * numerator
            inside = (determinant != 0) & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t > 0)
        return np.where(inside, t, np.nan)

    def _cast(self, origins, directions, order=None):
        """First hit of each ray (origins shifted already): triangle index, or -1. ``order``: a
        permutation of the rays that puts neighbours together (packets of them cast faster)."""
        if self._scene is None:
            self._scene = _embree.scene(self.vertices.astype(np.float32), self.faces)
        # On every core allowed (MESHMARK_THREADS): a cast is on detection's critical path.
        threads = pool_threads() if pool_threads() > 0 else (os.cpu_count() or 1)
        return self._scene.intersect(origins.astype(np.float32), directions.astype(np.float32), order=order,
                                     threads=threads)

    def _exact_distance(self, origins, directions, triangle):
        """Ray parameter of the hit on the plane of ``triangle``, in float64 (``origins`` and
        ``directions`` (k, 3)). The corners are gathered from contiguous coordinate rows and
        crossed as (3, k) rows (the arithmetic of ``np.cross``), several times faster than
        from (n, 3) rows; the dot products stay einsum's (its order of summing)."""
        a, b, c = (np.take(self._coordinates, np.take(self._face_rows[k], triangle), axis=1) for k in range(3))
        normal = np.ascontiguousarray(cross(b - a, c - a).T)
        denominator = np.einsum("ij,ij->i", directions, normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("ij,ij->i", np.ascontiguousarray(a.T) - origins, normal) / denominator
        return t

    def _local_pairs(self, points, neighbours, reach=None):
        """(ray, triangle) pairs: every triangle around the suspect vertices nearest each point.
        With ``reach``, points farther than ``reach`` plus the longest edge from every suspect
        vertex get none: a triangle around any vertex lies at least that far from them."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            import scipy.sparse

            self._tree = cKDTree(self.vertices)
            # Each vertex's corners in face order: a CSR matrix of the corners by vertex is a
            # stable counting sort (what a stable argsort gives, in a fraction of its time).
            flat = self.faces.ravel()
            incidence = scipy.sparse.csr_matrix((np.ones(len(flat), dtype=np.int8), (flat, np.arange(len(flat)))),
                                                shape=(len(self.vertices), len(flat)))
            self._incidence = (incidence.indptr.astype(np.int64), incidence.indices // 3)
        starts, triangles = self._incidence
        k = min(neighbours, len(self.vertices))
        owners = np.arange(len(points))
        if reach is not None:
            # A bounded query ends early where an unbounded one searches far (points in a
            # cropped-off part cost ~25 times more); the others get the unbounded query's
            # neighbours, the same as without reach.
            bound = np.nextafter(reach + self._longest_edge, np.inf)
            distance, _ = sorted_query(self._tree, points, k=1, distance_upper_bound=bound, workers=pool_threads())
            owners = np.flatnonzero(np.isfinite(distance))
            points = points[owners]
        _, nearest = sorted_query(self._tree, points, k=k, workers=pool_threads())  # one core per job under --jobs
        nearest = np.asarray(nearest).reshape(len(points), -1)
        owner = np.repeat(owners, nearest.shape[1])
        vertex = nearest.ravel()
        counts = starts[vertex + 1] - starts[vertex]
        ray = np.repeat(owner, counts)
        # Positions of each vertex's incident triangles in the CSR list, for all at once.
        offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        return ray, triangles[np.repeat(starts[vertex], counts) + offsets]

    @cached_property
    def _longest_edge(self):
        """Length of the suspect's longest edge: no point of a triangle is farther from its corners."""
        longest = 0.0
        for i in range(3):
            a, b = self._face_rows[i], self._face_rows[(i + 1) % 3]
            squared = sum((np.take(row, a) - np.take(row, b)) ** 2 for row in self._coordinates)
            longest = max(longest, float(np.max(squared, initial=0.0)))
        return float(np.sqrt(longest))

    def _local_exact(self, centre, directions, rho, neighbours=8, reach=None):
        """Double-precision intersection of each line through the centre with the triangles near
        its target, for rays embree let slip (through a vertex or an edge of the suspect).
        Returns the ray parameter of the hit nearest the target and its triangle (NaN, -1: none);
        with ``reach``, hits farther than it from the target may be left out."""
        targets = centre + directions * rho[:, None]
        ray, triangle = self._local_pairs(targets, neighbours, reach)
        t = self._hits(self._terms(centre, triangle), directions[ray].T)
        inside = np.isfinite(t)
        ray, triangle, t = ray[inside], triangle[inside], t[inside]
        gap = np.abs(t - rho[ray])
        order = np.lexsort((gap, ray))
        first = order[np.concatenate([[True], np.diff(ray[order]) > 0])] if len(order) else order
        distance = np.full(len(rho), np.nan)
        found = np.full(len(rho), -1, dtype=np.int64)
        distance[ray[first]] = t[first]
        found[ray[first]] = triangle[first]
        return distance, found

    def fan_hits(self, centre, targets, vertex_of_target):
        """Where the ray through each target meets the fan of a given suspect vertex.

        When the suspect has the original's connectivity (unattacked, noised, smoothed,
        quantized, moved), the ray through original vertex ``i`` meets the fan of suspect vertex
        ``i``; testing every triangle against the rays of its own three corners finds all such
        hits exactly, with no acceleration structure. Returns distances from the centre (NaN
        where the fan is missed).
        """
        given_centre = np.asarray(centre, dtype=float)
        centre = given_centre - self.origin
        offset = np.asarray(targets, dtype=float) - self.origin - centre
        rho = np.linalg.norm(offset, axis=1)
        unit = offset / np.where(rho > 0, rho, 1.0)[:, None]
        vertex_of_target = np.asarray(vertex_of_target)
        # A suspect vertex on its target's ray (a copy moved only along the rays, as embedding
        # moves it) is where that ray meets its fan: its distance along the ray is the hit.
        along, off_ray = _along_ray(self._given, vertex_of_target, given_centre, unit)
        on_ray = (rho > 0) & (off_ray <= ON_RAY * rho)
        result = np.where(on_ray, along, np.nan)
        rest = np.flatnonzero(~on_ray & (rho > 0))
        if not len(rest):
            return result
        # Each suspect vertex's coordinates and the ray of its target beside them, (n, 6) (zero
        # rays, never a hit, for the others): one gather per corner fetches both.
        table = np.zeros((len(self._given), 6))
        table[:, :3] = self.__dict__.get("vertices", self._given)  # shifted here, not kept twice
        if "vertices" not in self.__dict__:
            table[:, :3] -= self.origin
        table[vertex_of_target[rest], 3:] = unit[rest]
        faces = self.faces
        if len(rest) < len(rho):  # only the fans of the remaining vertices
            wanted = np.zeros(len(self._given), dtype=bool)
            wanted[vertex_of_target[rest]] = True
            faces = faces[wanted[faces[:, 0]] | wanted[faces[:, 1]] | wanted[faces[:, 2]]]
        distance = np.full(len(self._given), np.nan)
        for start in range(0, len(faces), _FAN_CHUNK):
            rows = np.ascontiguousarray(faces[start : start + _FAN_CHUNK].T)
            gathered = [np.take(table, corner, axis=0).T for corner in rows]
            a, b, c = (np.ascontiguousarray(g[:3]) for g in gathered)
            terms = self._terms_of(centre, a, b, c)
            for vertex, g in zip(rows, gathered):
                t = self._hits(terms, np.ascontiguousarray(g[3:]))
                hit = np.isfinite(t)
                # A fold-free fan is pierced once; hits on shared edges agree to rounding.
                distance[vertex[hit]] = t[hit]
        result[rest] = distance[vertex_of_target[rest]]
        return result

    def cast_through(self, centre, targets, diagonal, accept=None, reach=None):
        """Hits of the rays from ``centre`` through ``targets`` that lie nearest to each target.

        A ray aimed exactly at a vertex or an edge of the suspect can slip through it and meet
        another sheet of the surface; targets whose nearest hit is farther than ``accept`` (or
        that have none) are intersected exactly with the triangles near them.

        Parameters
        ----------
        centre : (3,) array
        targets : (n, 3) array
        diagonal : float
            Size of the model, sets the small offsets used around each target.
        accept : float, optional
            Distance from the target (model units) within which a hit needs no retry.
        reach : float, optional
            Distance from the target beyond which a hit is of no use to the caller: the retry
            skips targets that no triangle comes that close to (a cropped-off part), whose
            search for near triangles costs most, keeping the hit embree gave them.

        Returns
        -------
        ndarray (n,)
            Distance from the centre to the chosen hit along each ray (NaN where none).
        """
        centre = np.asarray(centre, dtype=float) - self.origin
        targets = np.asarray(targets, dtype=float) - self.origin
        offset = targets - centre
        rho = np.linalg.norm(offset, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            directions = offset / rho[:, None]
        n = len(targets)
        best = np.full(n, np.inf)
        distance = np.full(n, np.nan)
        triangle = np.full(n, -1, dtype=np.int64)
        pending = np.flatnonzero(rho > 0)
        eps = _OFFSET * diagonal
        d = directions[pending]
        target = targets[pending]
        r = rho[pending]
        order = locality_order(target)  # both casts' rays, neighbours together
        for sign in (1.0, -1.0):
            # Outward from just inside the target, then inward from just outside it.
            start = target - sign * eps * d
            ray = sign * d
            found = self._cast(start, ray, order)
            ok = found >= 0
            t = np.full(len(pending), np.nan)
            t[ok] = self._exact_distance(start[ok], ray[ok], found[ok])
            along = np.einsum("ij,ij->i", start + t[:, None] * ray - centre, d)
            ok &= np.isfinite(along) & (along > 0)
            gap = np.abs(along - r)
            better = ok & (gap < best[pending])
            index = pending[better]
            best[index] = gap[better]
            distance[index] = along[better]
            triangle[index] = found[better]
        retry = pending[(triangle[pending] < 0) | (best[pending] > (np.inf if accept is None else accept))]
        for chunk in np.array_split(retry, max(1, len(retry) // _RAY_CHUNK)):
            if not len(chunk):
                continue
            along, found = self._local_exact(centre, directions[chunk], rho[chunk], reach=reach)
            gap = np.abs(along - rho[chunk])
            better = (found >= 0) & ~(gap >= best[chunk])
            index = chunk[better]
            distance[index] = along[better]
            triangle[index] = found[better]
        return distance

