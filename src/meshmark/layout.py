"""The layout of one original mesh (paper section 3.1): centroid, sections, sort and knots.

Vertex norms ``rho`` about the surface centroid (eq. 11), ``S`` sections of equal (theta, phi)
range (or equal-area bands), each section's norms sorted ascending (the permutation is kept)
with Hartley-Judd knots over the sorted sequence, and every section's wavelet operators built
in one batch. Built from the original alone, so the detector rebuilds exactly what the embedder
used. Analysis (the level-``L`` details of a per-vertex norm change) lives here too, since it
is the layout's transform; the way back is ``synthesis.py``.

Examples
--------
>>> from meshmark.demo import demo_mesh
>>> vertices, faces = demo_mesh()
>>> layout = Layout(vertices, faces, sections=50, level=3)
>>> len(layout.sections) + len(layout.skipped)
50
>>> layout.details(layout.rho).shape == (layout.n_slots,)
True
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from . import bnbw
from .errors import ParameterError
from .geometry import bbox_diagonal, corners, cross, length, unit_normals, vertex_normals
from .smoothing import first_step, lazy_walks

LAYOUTS = ("angle", "area")
_FACE_CHUNK = 8_192


def surface_centroid(vertices, faces):
    """Area-weighted centroid of the surface; the vertex mean for a point cloud."""
    return _centroid_and_area_vectors(vertices, faces)[0]


def _centroid_and_area_vectors(vertices, faces):
    """The area-weighted centroid, and each face's cross product of two edges as a (3, m) array
    (None for a point cloud), which the readability test reuses instead of gathering again."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces)
    if len(faces) == 0:
        return vertices.mean(axis=0), None
    m = len(faces)
    area_vectors = np.empty((3, m))
    area = np.empty(m)
    running = np.zeros((3, 1))
    coordinates = np.ascontiguousarray(vertices.T)
    # In chunks of faces whose temporaries stay in cache, with the same arithmetic per face as
    # on whole rows, so every value is the same to the bit. The weighted corners are summed in
    # face order (as the sum over the rows of an (m, 3) array did before): a cumulative sum
    # along each row, carried from chunk to chunk.
    for start in range(0, m, _FACE_CHUNK):
        chunk = slice(start, start + _FACE_CHUNK)
        a, b, c = (np.take(coordinates, corner, axis=1) for corner in np.ascontiguousarray(faces[chunk].T))
        vectors = area_vectors[:, chunk]
        vectors[...] = cross(b - a, c - a)
        area[chunk] = 0.5 * length(vectors)
        weighted = (a + b + c) / 3.0 * area[chunk]
        running = np.cumsum(np.concatenate([running, weighted], axis=1), axis=1)[:, -1:]
    total = area.sum()
    if not total > 0:
        return vertices[np.unique(faces)].mean(axis=0), area_vectors
    return running[:, 0] / total, area_vectors


def section_grid(count):
    """(rows in phi, columns in theta) with rows * columns == count, columns about 2 x rows."""
    rows = max(r for r in range(1, int(math.isqrt(count)) + 1) if count % r == 0 and r * r * 2 <= max(count, 2))
    return rows, count // rows


def check_int(name, value, low, high):
    """Raise ParameterError unless ``value`` is an integer in ``[low, high]``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ParameterError(f"{name} must be an integer from {low} to {high}, got {value!r}")


@dataclass
class Section:
    index: int
    vertices: np.ndarray  # vertex indices sorted by ascending rho (the sort permutation)


class Layout:
    """Sections, sort orders and wavelet bases of one original mesh: what embedding and detection
    share.

    ``bases`` holds the wavelet operators of all sections in one batch (:class:`bnbw.Bases`), and
    ``packed`` the sections' vertices in that batch's order: section after section, each sorted
    by ascending norm. Slot ``j`` of the pooled level-``L`` details belongs to the section whose
    ``slot_bounds`` interval holds it.
    """

    def __init__(self, vertices, faces, sections=50, level=3, order=4, layout="angle"):
        check_int("sections", sections, 1, 100_000)
        check_int("level", level, 1, 12)
        check_int("order", order, 2, 12)
        if layout not in LAYOUTS:
            raise ParameterError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
        vertices = np.asarray(vertices, dtype=float)
        faces = np.asarray(faces, dtype=np.int64)
        self.vertices = vertices
        self.faces = faces
        self.level, self.order = level, order
        self._readable = None  # resample.readable_vertices, made once
        self.n = len(vertices)
        self.diagonal = bbox_diagonal(vertices)
        self.centre, self._area_vectors = _centroid_and_area_vectors(vertices, faces)
        self._offsets = vertices - self.centre
        self.rho = np.linalg.norm(self._offsets, axis=1)
        if not (np.isfinite(self.diagonal) and np.all(np.isfinite(self.rho))):
            raise ParameterError("coordinates are too large: vertex norms overflow double precision")
        # Only vertices on the surface carry the mark (files may hold unreferenced ones).
        used = np.flatnonzero(np.bincount(faces.ravel(), minlength=self.n)) if len(faces) else np.arange(self.n)
        used = used[self.rho[used] > 0]
        self.used = used
        everything = len(used) == self.n  # then used is arange(n): no need to gather
        x, y, z = (self.offsets if everything else self.offsets[used]).T
        theta = np.arctan2(y, x)
        phi = np.arccos(np.clip(z / (self.rho if everything else self.rho[used]), -1.0, 1.0))
        rows, columns = section_grid(sections)
        if layout == "angle":
            row = np.minimum((phi / math.pi * rows).astype(np.int64), rows - 1)
        else:  # equal-area bands: equal steps in cos(phi)
            row = np.minimum(((1.0 - np.cos(phi)) / 2.0 * rows).astype(np.int64), rows - 1)
        column = np.minimum(((theta + math.pi) / (2 * math.pi) * columns).astype(np.int64), columns - 1)
        label = row * columns + column
        # Group by section, then sort each section by rho (both stable: ties keep index order).
        # This is what np.lexsort((rho, label)) gives, 3 x faster: numpy sorts 16-bit integers
        # by radix, and small sorts stay in cache.
        by_section = np.argsort(label.astype(np.uint16) if sections <= 1 << 16 else label, kind="stable")
        bounds = np.searchsorted(label[by_section], np.arange(sections + 1))
        minimum = bnbw.min_length(order, level)
        self.sections: list[Section] = []
        self.skipped: list[dict] = []
        knots = []
        for s in range(sections):
            members = used[by_section[bounds[s] : bounds[s + 1]]]
            members = members[_stable_argsort(self.rho[members])]
            if len(members) < minimum:
                self.skipped.append({"section": s, "vertices": int(len(members))})
                continue
            knots.append(bnbw.hartley_judd(self.rho[members], order))
            self.sections.append(Section(s, members))
        if not self.sections:
            raise ParameterError(
                f"no section has the {minimum} vertices that level {level} and order {order} need "
                f"({len(used)} vertices in {sections} sections); use fewer sections or a lower level"
            )
        # All sections' transforms in one batch: one build instead of one per section and level.
        self.bases = bnbw.Bases(knots, order, level)
        self.packed = np.concatenate([sec.vertices for sec in self.sections])
        # Each section's vertices are a view of its run of `packed`: the indices once, not twice.
        start = 0
        for sec in self.sections:
            sec.vertices = self.packed[start : start + len(sec.vertices)]
            start += len(sec.vertices)
        self.slot_bounds = np.concatenate([[0], np.cumsum(self.bases.detail_lengths)])

    @property
    def offsets(self):
        """``vertices - centre``, (n, 3): kept until `rays` are made from it, then made again
        when asked for (the same values), so a layout does not hold both."""
        return self._offsets if self._offsets is not None else self.vertices - self.centre

    @property
    def n_slots(self):
        return int(self.slot_bounds[-1])

    def details(self, rho_change):
        """Level-L detail coefficients of a per-vertex norm change, pooled over sections."""
        return self.bases.analyze_detail(rho_change[self.packed])

    @functools.cached_property
    def original_details(self):
        """Level-L details of the original's own norms (the paper's rule modulates these)."""
        return self.details(self.rho)

    def section_of_slots(self):
        return np.repeat([sec.index for sec in self.sections], np.diff(self.slot_bounds))

    @functools.cached_property
    def rays(self):
        """Unit direction from the centre through each vertex, (n, 3) (zero where none)."""
        offsets, self._offsets = self.offsets, None
        if len(self.used) == self.n:  # everything used: divide in place
            offsets /= self.rho[:, None]
            return offsets
        rays = np.zeros_like(self.vertices)
        rays[self.used] = offsets[self.used] / self.rho[self.used, None]
        return rays

    @functools.cached_property
    def face_normals(self):
        """Unit normals of the faces, (3, m) (zero for degenerate faces), made in place of the
        faces' cross products, which nothing else needs (one (3, m) array less); after
        :meth:`release_face_normals`, made again from the faces (the same values)."""
        vectors, self._area_vectors = self._area_vectors, None
        if vectors is None and len(self.faces):  # released: the same arithmetic again
            vectors = _centroid_and_area_vectors(self.vertices, self.faces)[1]
        if vectors is None:  # a point cloud
            return unit_normals(np.zeros((3, 0)))
        size = length(vectors)
        size[size == 0] = 1.0
        vectors /= size
        return vectors

    def release_face_normals(self):
        """Drop the face normals (48 bytes per face) once the vertex normals are made from them:
        detection needs them only for the readability test."""
        self.vertex_normals  # noqa: B018 (made first: it needs them)
        self.__dict__.pop("face_normals", None)
        self._area_vectors = None

    @functools.cached_property
    def vertex_normals(self):
        """Unit average of the unit normals of each vertex's faces, (3, n)."""
        return vertex_normals(self.face_normals, self.faces, self.n)

    @functools.cached_property
    def walks(self):
        """The original's smoothing operators for the detector's fits, built on first use."""
        return lazy_walks(self.vertices, self.faces)

    @functools.cached_property
    def first_step(self):
        """One step of the original's uniform smoothing: the detector's test for a smoothed copy."""
        return first_step(self.vertices, self.faces)


def _stable_argsort(values):
    """``np.argsort(values, kind="stable")``, three times faster when no two values are equal:
    then numpy's vectorised quicksort gives the same, unique order."""
    order = np.argsort(values)
    ordered = values[order]
    if np.any(ordered[1:] == ordered[:-1]):
        return np.argsort(values, kind="stable")
    return order
