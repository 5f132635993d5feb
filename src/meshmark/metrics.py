"""Geometric distortion between an original mesh and a modified one.

Every distance is divided by the bounding-box diagonal of the ORIGINAL mesh (the first
argument), so values are comparable across models; a watermark moving vertices by about
1e-4 of the diagonal gives values of that order.

Surface distances (:func:`hausdorff`, :func:`mrms`) are estimated Metro-style, by sampling
each surface and measuring the exact distance of each sample to the other surface:

* samples: ``samples`` points drawn uniformly on the surface (a face chosen with
  probability proportional to its area, then a uniform point in it), from a generator
  seeded with ``seed``, plus every vertex used by a face;
* distance: exact point-to-triangle distance to the other mesh, computed by MeshLab
  (pymeshlab's ``compute_scalar_by_distance_from_another_mesh_per_vertex``);
* a one-sided RMS uses the area-uniform samples only (it estimates a surface integral,
  which vertex samples would bias towards densely meshed regions); a one-sided maximum
  uses the vertices as well, where the largest deviations usually sit.

When the second mesh is the first with its vertices moved a little (same faces, as embedding
makes it), :func:`moved_distortion` measures the same quantities from what that knows, with no
sampling and no search structure (see its docstring); its error against MeshLab's sampling is
tested on the shared meshes (``tests/test_metrics.py``).
"""
from __future__ import annotations

import math

import numpy as np

from .errors import ParameterError
from .geometry import bbox_diagonal

__all__ = ["vertex_rmse", "psnr", "hausdorff", "mrms", "distortion", "moved_distortion", "grid_entries", "Unmeasurable"]

DEFAULT_SAMPLES = 100_000
#: The memory bound of a surface distance: MeshLab files every face in each cell of a uniform
#: grid (about one cell per face) that its bounding box meets, so a mesh of long thin faces
#: (one polygon of 10^5 corners, fanned) fills it quadratically: 17 GB and 4 minutes. Distances
#: are measured only when the grid holds at most this many entries per face (ordinary meshes
#: need 2 to 6; the shared meshes 1.9 to 3.1), plus `GRID_ENTRIES_FLOOR`: at about 20 bytes per
#: entry (``benchmarks/grid_memory.py``), 320 bytes per face and 20 MB.
GRID_ENTRIES_PER_FACE = 16
GRID_ENTRIES_FLOOR = 1_000_000
BYTES_PER_GRID_ENTRY = 20


class Unmeasurable(ParameterError):
    """A surface distance that cannot be measured within the memory bound (`grid_entries`)."""


def grid_entries(vertices, faces):
    """How many (face, cell) entries MeshLab's uniform face grid would hold for this mesh: the
    number of cells each face's bounding box meets, summed, on a grid of about one cell per
    face over the mesh's bounding box (thin dimensions, under 1e-4 of the diagonal, get one
    cell). Linear in the number of faces; what `distortion` checks before measuring.

    Examples
    --------
    >>> t = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    >>> polygon = np.column_stack([np.cos(t), np.sin(t), 0.1 * np.sin(7 * t)])
    >>> fan = np.column_stack([np.zeros(1998, int), np.arange(1, 1999), np.arange(2, 2000)])
    >>> grid_entries(polygon, fan) > 100 * len(fan)   # one polygon, fanned: quadratic
    True
    """
    vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    if len(faces) == 0:
        return 0
    low, size = vertices.min(axis=0), np.ptp(vertices, axis=0)
    live = size > 1e-4 * np.linalg.norm(size)
    dims = np.ones(3)
    if live.any():
        per_unit = (len(faces) / np.prod(size[live])) ** (1.0 / live.sum())
        dims[live] = np.maximum(1.0, np.floor(size[live] * per_unit))
    cell = np.where(live, size / dims, 1.0)
    entries = np.ones(len(faces))
    for axis in np.flatnonzero(live):  # one axis at a time: O(faces) memory
        corner = vertices[faces, axis]
        first = np.floor((corner.min(axis=1) - low[axis]) / cell[axis])
        last = np.floor((corner.max(axis=1) - low[axis]) / cell[axis])
        entries *= np.minimum(last - first + 1, dims[axis])
    return float(entries.sum())


def _check_measurable(vertices, faces, which):
    entries = grid_entries(vertices, faces)
    allowed = GRID_ENTRIES_PER_FACE * len(faces) + GRID_ENTRIES_FLOOR
    if entries > allowed:
        raise Unmeasurable(
            f"surface distances not measured: {which} long thin faces would fill MeshLab's face grid "
            f"with {entries:.1e} entries (about {entries * BYTES_PER_GRID_ENTRY / 1e9:.1f} GB; the bound is {allowed:.1e})")


def _vertices(vertices, name="vertices"):
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ParameterError(f"{name} must have shape (n, 3) with n >= 1, got {vertices.shape}")
    return vertices


def _faces(faces, n, name="faces"):
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.dtype.kind not in "iu":
        raise ParameterError(f"{name} must be integers of shape (m, 3) with m >= 1, got {faces.shape}")
    if faces.min() < 0 or faces.max() >= n:
        raise ParameterError(f"{name} indices must be in [0, {n - 1}]")
    return faces.astype(np.int64)


def _diagonal(vertices):
    diagonal = bbox_diagonal(vertices)  # np.linalg.norm(np.ptp(vertices, axis=0)), 5 x faster
    if diagonal == 0:
        raise ParameterError("the original mesh has a zero bounding-box diagonal (all vertices coincide)")
    return diagonal


def _displacement_rms(v_a, v_b):
    """RMS length of the per-vertex displacement, in the units of the mesh."""
    v_a, v_b = _vertices(v_a, "v_a"), _vertices(v_b, "v_b")
    if v_a.shape != v_b.shape:
        raise ParameterError(
            f"vertex-wise metrics need the same vertex count, got {len(v_a)} and {len(v_b)}"
        )
    return float(np.sqrt(np.mean(np.sum((v_a - v_b) ** 2, axis=1)))), _diagonal(v_a)


def vertex_rmse(v_a, v_b):
    """Root mean square of the per-vertex distances, divided by the diagonal of ``v_a``.

    ``sqrt(mean_i |a_i - b_i|^2) / diag(a)``, vertices matched by index.

    Parameters
    ----------
    v_a : (n, 3) array_like
        Original vertices.
    v_b : (n, 3) array_like
        Modified vertices, same count and order.

    Returns
    -------
    float
    """
    rms, diagonal = _displacement_rms(v_a, v_b)
    return rms / diagonal


def vertex_figures(v_original, v_modified):
    """``rms`` (:func:`vertex_rmse`), ``psnr`` (:func:`psnr`) and ``max`` (the longest vertex
    displacement / the diagonal), from one pass over the displacements: the same values as the
    three computed apart.

    Examples
    --------
    >>> a = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]); b = a + [[0, 0, 0.1], [0, 0, 0], [0, 0, 0]]
    >>> figures = vertex_figures(a, b)
    >>> figures["rms"] == vertex_rmse(a, b), figures["psnr"] == psnr(a, b)
    (True, True)
    >>> figures["max"] == float(np.linalg.norm(b - a, axis=1).max()) / math.sqrt(2.0)
    True
    """
    v_a, v_b = _vertices(v_original, "v_a"), _vertices(v_modified, "v_b")
    if v_a.shape != v_b.shape:
        raise ParameterError(
            f"vertex-wise metrics need the same vertex count, got {len(v_a)} and {len(v_b)}"
        )
    squared = np.sum((v_a - v_b) ** 2, axis=1)  # as _displacement_rms and np.linalg.norm sum them
    rms, diagonal = float(np.sqrt(np.mean(squared))), _diagonal(v_a)
    return {"rms": rms / diagonal, "psnr": math.inf if rms == 0 else 20.0 * math.log10(diagonal / rms),
            # sqrt is monotone and correctly rounded: the root of the largest is the largest root
            "max": float(np.sqrt(squared.max())) / diagonal}


def psnr(v_original, v_modified):
    """Peak signal-to-noise ratio of a vertex displacement, in dB.

    ``PSNR = 20 * log10(diag / RMSE)``, where ``diag`` is the bounding-box diagonal of the
    original and ``RMSE = sqrt(mean_i |v_i - v'_i|^2)`` is the root mean square length of
    the displacement of vertex i (vertices matched by index). Equivalently
    ``-20 * log10(vertex_rmse(v_original, v_modified))``. Identical vertices give ``inf``.

    Parameters
    ----------
    v_original, v_modified : (n, 3) array_like

    Returns
    -------
    float
    """
    rms, diagonal = _displacement_rms(v_original, v_modified)
    return math.inf if rms == 0 else 20.0 * math.log10(diagonal / rms)


def _surface_samples(vertices, faces, count, rng):
    """Area-uniform points on the surface, and the vertices used by the faces."""
    corners = vertices[faces]
    edges_1, edges_2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    areas = 0.5 * np.linalg.norm(np.cross(edges_1, edges_2), axis=1)
    used = vertices[np.unique(faces)]
    total = areas.sum()
    if count == 0 or total == 0:
        return np.empty((0, 3)), used
    chosen = np.searchsorted(np.cumsum(areas) / total, rng.random(count), side="right")
    chosen = np.minimum(chosen, len(faces) - 1)  # guards the last bin against rounding
    # Uniform barycentric coordinates: the square-root trick (Turk 1990).
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    weights = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    return np.einsum("ij,ijk->ik", weights, corners[chosen]), used


def _distance_to_surface(points, vertices, faces, origin):
    """Exact unsigned distance of each point to the triangle mesh (MeshLab's face grid)."""
    # Shift both next to the origin first: MeshLab's grid then keeps more precision.
    points, vertices = points - origin, vertices - origin
    # The search radius must exceed every possible distance, or far points get clipped.
    reach = 4.0 * max(np.abs(points).max(), np.abs(vertices).max()) + 1.0
    import pymeshlab  # here: only this fallback needs MeshLab (0.1-0.2 s to import)

    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=points))
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
    meshset.compute_scalar_by_distance_from_another_mesh_per_vertex(
        measuremesh=0, refmesh=1, signeddist=False, maxdist=pymeshlab.PureValue(reach)
    )
    return np.abs(meshset.mesh(0).vertex_scalar_array())


def _surface_distances(va, fa, vb, fb, samples, seed):
    """One-sided (max, rms) from a to b and from b to a, in mesh units, and diag(a)."""
    va, vb = _vertices(va, "va"), _vertices(vb, "vb")
    fa, fb = _faces(fa, len(va), "fa"), _faces(fb, len(vb), "fb")
    samples = int(samples)
    if samples < 0:
        raise ParameterError(f"samples must be >= 0, got {samples}")
    diagonal = _diagonal(va)
    if va.shape == vb.shape and fa.shape == fb.shape and np.array_equal(va, vb) and np.array_equal(fa, fb):
        return (0.0, 0.0), (0.0, 0.0), diagonal  # identical: exactly 0, not sampling noise
    _check_measurable(va, fa, "its")
    _check_measurable(vb, fb, "the modified mesh's")
    origin = 0.5 * (va.min(axis=0) + va.max(axis=0))
    rng = np.random.default_rng(seed)
    result = []
    for (vs, fs), (vt, ft) in (((va, fa), (vb, fb)), ((vb, fb), (va, fa))):
        on_faces, on_vertices = _surface_samples(vs, fs, samples, rng)
        # One query for both kinds of samples: MeshLab builds its search grid once.
        distances = _distance_to_surface(np.concatenate([on_faces, on_vertices]), vt, ft, origin)
        d_faces = distances[: len(on_faces)]
        rms_from = d_faces if len(d_faces) else distances  # a zero-area surface has only vertices
        result.append((float(distances.max()), float(np.sqrt(np.mean(rms_from**2)))))
    return result[0], result[1], diagonal


def hausdorff(va, fa, vb, fb, *, samples=DEFAULT_SAMPLES, seed=0):
    """Symmetric Hausdorff distance between two surfaces, divided by the diagonal of mesh a.

    ``max(max_{p in A} d(p, B), max_{q in B} d(q, A)) / diag(a)``, estimated on
    ``samples`` area-uniform points of each surface plus its vertices (see the module
    docstring).

    Parameters
    ----------
    va, fa : array_like
        Original mesh: (n, 3) vertices, (m, 3) triangles.
    vb, fb : array_like
        Modified mesh; any vertex count and connectivity.
    samples : int, optional
        Area-uniform samples per surface (default 100 000).
    seed : int, optional
        Seed of the sampling; the result is deterministic for a given seed.

    Returns
    -------
    float
    """
    (max_ab, _), (max_ba, _), diagonal = _surface_distances(va, fa, vb, fb, samples, seed)
    return max(max_ab, max_ba) / diagonal


def mrms(va, fa, vb, fb, *, samples=DEFAULT_SAMPLES, seed=0):
    """Maximum root mean square surface distance (Wang et al. 2010), over diag of mesh a.

    ``max(RMS(A -> B), RMS(B -> A)) / diag(a)``, where ``RMS(A -> B)`` is the root mean
    square distance from the points of surface A to surface B, estimated on ``samples``
    area-uniform points of A (see the module docstring).

    Parameters
    ----------
    va, fa, vb, fb, samples, seed
        As in :func:`hausdorff`.

    Returns
    -------
    float
    """
    (_, rms_ab), (_, rms_ba), diagonal = _surface_distances(va, fa, vb, fb, samples, seed)
    return max(rms_ab, rms_ba) / diagonal


def distortion(va, fa, vb, fb, *, samples=DEFAULT_SAMPLES, seed=0):
    """All metrics at once, sharing one surface sampling.

    Parameters
    ----------
    va, fa : array_like
        Original mesh.
    vb, fb : array_like
        Modified mesh.
    samples, seed
        As in :func:`hausdorff`.

    Returns
    -------
    dict
        ``rms`` (:func:`vertex_rmse`), ``mrms``, ``hausdorff`` (relative to the original's
        diagonal) and ``psnr`` (dB). ``rms`` and ``psnr`` match vertices by index, so they
        are None when the vertex counts differ.

    Raises
    ------
    Unmeasurable
        A mesh's faces would need more than the memory bound (`GRID_ENTRIES_PER_FACE`); so
        do :func:`hausdorff` and :func:`mrms`.
    """
    (max_ab, rms_ab), (max_ba, rms_ba), diagonal = _surface_distances(va, fa, vb, fb, samples, seed)
    same_count = len(va) == len(vb)
    return {
        "rms": vertex_rmse(va, vb) if same_count else None,
        "mrms": max(rms_ab, rms_ba) / diagonal,
        "hausdorff": max(max_ab, max_ba) / diagonal,
        "psnr": psnr(va, vb) if same_count else None,
    }


#: Faces per chunk of :func:`moved_distortion`: the temporaries stay in cache and memory bounded.
_CHUNK = 8_192
#: :func:`moved_distortion` rests on the nearest point of the other surface lying in a vertex's
#: own fan, which a vertex that moved by less than its smallest altitude in its fan guarantees
#: (other sheets of the surface aside); it stays within 1 % of MeshLab's dense sampling well
#: beyond that (the 10^6 bunny watermarked at 10 x the default strength: 68 % of the vertices
#: moved farther than that altitude, 1.8 % farther than 4 x it; MRMS +0.76 %, Hausdorff exact).
#: It falls back to :func:`distortion` (sampling, MeshLab) when more than `RING_MISS_SHARE` of
#: the vertices moved farther than `RING_REACH` times that altitude (a fanned polygon's long thin
#: faces, a displacement far beyond the mesh's own scale).
RING_REACH = 4.0
RING_MISS_SHARE = 0.1


def _point_triangle(p, a, b, c):
    """Exact distance from each point ``p`` to its triangle ``a, b, c`` (all (3, k) rows). ``p -
    a`` is meant to be small (``a`` the corner that corresponds to ``p``), so signs are accurate."""
    ap, e0, e1 = p - a, b - a, c - a
    normal = _cross(e0, e1)
    squared = _dot(normal, normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = _dot(_cross(ap, e1), normal) / squared  # weight of b of the projection of p
        v = _dot(_cross(e0, ap), normal) / squared  # weight of c
        plane = np.abs(_dot(ap, normal)) / np.sqrt(squared)
    inside = (squared > 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    distance = np.where(inside, plane, np.inf)
    out = np.flatnonzero(~inside)
    if len(out):  # the nearest point is on the boundary: the nearest of the three edges
        best = np.full(len(out), np.inf)
        for start, end in ((a, b), (b, c), (c, a)):
            s, e = start[:, out], end[:, out] - start[:, out]
            q = p[:, out] - s
            ee = _dot(e, e)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.clip(np.where(ee > 0, _dot(q, e) / ee, 0.0), 0.0, 1.0)
            r = q - t * e
            best = np.minimum(best, np.sqrt(_dot(r, r)))
        distance[out] = best
    return distance


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _cross(u, v):
    return np.stack([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def _incident(faces, vertices, n):
    """The faces incident to any of ``vertices`` (a boolean mask over ``n``), and the mask."""
    chosen = np.zeros(n, dtype=bool)
    chosen[vertices] = True
    return np.flatnonzero(chosen[faces[:, 0]] | chosen[faces[:, 1]] | chosen[faces[:, 2]]), chosen


def moved_distortion(va, vb, faces):
    """:func:`distortion` of a mesh whose vertices moved a little, keeping its faces (what
    embedding makes): the same figures, measured from what the shared connectivity gives.

    * one-sided RMS (MRMS is the larger): the exact surface integral of the squared distance from
      each triangle of one mesh to the plane of its own triangle on the other, over the area.
      That signed distance is linear over the triangle, so the integral has a closed form
      (``area / 6 * (s0^2 + s1^2 + s2^2 + s0 s1 + s1 s2 + s2 s0)`` from the corners' distances):
      no sampling noise;
    * one-sided maximum (Hausdorff is the larger): the exact distance from each vertex to the
      other mesh's fan of the same vertex (its incident triangles), the largest over vertices.
      It lies between the smallest distance to the fan's planes and the vertex's own move, so it
      is computed only for the vertices whose move reaches the largest of those lower bounds.

    Both rest on the nearest point of the other surface lying in the vertex's own fan (see
    `RING_REACH`): when more than `RING_MISS_SHARE` of the vertices moved farther than
    `RING_REACH` times their smallest altitude in their fan, this falls back to
    :func:`distortion` (sampling, MeshLab). Linear in the faces, in chunks, with no
    search structure. Against MeshLab's dense sampling (``get_hausdorff_distance``, 10^6 points
    on each surface and every vertex) MRMS and Hausdorff agree within 2 % on the shared meshes
    (``tests/test_metrics.py``).

    Parameters
    ----------
    va, vb : (n, 3) array_like
        The vertices before and after; ``faces`` index both.
    faces : (m, 3) array_like

    Returns
    -------
    dict
        As :func:`distortion`, plus ``surface_method``: ``"fan"`` or ``"sampled"`` (the fallback).
    """
    va, vb = _vertices(va, "va"), _vertices(vb, "vb")
    if va.shape != vb.shape:
        raise ParameterError(f"moved_distortion needs the same vertices, got {len(va)} and {len(vb)}")
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.dtype.kind not in "iu":
        raise ParameterError(f"faces must be integers of shape (m, 3) with m >= 1, got {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(va):
        raise ParameterError(f"faces indices must be in [0, {len(va) - 1}]")
    diagonal = _diagonal(va)
    n = len(va)
    step = np.sqrt(np.sum((vb - va) ** 2, axis=1))
    result = {"rms": float(np.sqrt(np.mean(step**2))) / diagonal}
    result["psnr"] = math.inf if result["rms"] == 0 else 20.0 * math.log10(1.0 / result["rms"])
    # Both meshes' coordinates side by side: one gather per corner fetches a vertex before and
    # after (one cache line), then each chunk is turned into rows, one axis per row.
    both = np.concatenate([va, vb], axis=1)
    far = np.zeros(n, dtype=bool)  # moved by more than RING_REACH x an altitude of the fan
    used = np.zeros(n, dtype=bool)
    integral, area = {"ab": 0.0, "ba": 0.0}, {"ab": 0.0, "ba": 0.0}
    for start in range(0, len(faces), _CHUNK):
        chunk = np.ascontiguousarray(faces[start : start + _CHUNK].T)
        a, b = _gather(both, chunk)
        moved = [a[k] - b[k] for k in range(3)]
        normals = {"a": _cross(a[1] - a[0], a[2] - a[0]), "b": _cross(b[1] - b[0], b[2] - b[0])}
        sizes = {side: np.sqrt(_dot(normal, normal)) for side, normal in normals.items()}
        for side, here, there, sign in (("ab", "a", "b", 1.0), ("ba", "b", "a", -1.0)):
            # Each corner's signed distance to the plane of the other's triangle: linear over the
            # face (a degenerate triangle of the other: the corner's distance to its own copy).
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = sign / sizes[there]
                s = [_dot(m, normals[there]) * scale for m in moved]
            flat = np.flatnonzero(sizes[there] == 0)
            for k in range(3 if len(flat) else 0):
                s[k][flat] = np.sqrt(_dot(moved[k][:, flat], moved[k][:, flat]))
            face_area = 0.5 * sizes[here]
            # s0^2 + s1^2 + s2^2 + s0 s1 + s1 s2 + s2 s0 = ((s0 + s1 + s2)^2 + s0^2 + s1^2 + s2^2) / 2
            total = s[0] + s[1] + s[2]
            integral[side] += float(np.dot(face_area, total * total + s[0] * s[0] + s[1] * s[1] + s[2] * s[2])) / 12.0
            area[side] += float(face_area.sum())
        for k in range(3):
            used[chunk[k]] = True
            opposite = a[(k + 2) % 3] - a[(k + 1) % 3]
            # step > altitude = |normal| / |opposite|, without dividing by a zero edge
            beyond = np.take(step, chunk[k]) * np.sqrt(_dot(opposite, opposite)) > RING_REACH * sizes["a"]
            far[chunk[k][beyond]] = True
    if np.count_nonzero(far) > RING_MISS_SHARE * np.count_nonzero(used):
        surface = distortion(va, faces, vb, faces)
        return {**result, "mrms": surface["mrms"], "hausdorff": surface["hausdorff"], "surface_method": "sampled"}
    rms = [math.sqrt(max(integral[side], 0.0) / area[side]) if area[side] > 0 else float(np.sqrt(np.mean(step[used] ** 2)))
           for side in ("ab", "ba")]
    result["mrms"] = max(rms) / diagonal
    result["hausdorff"] = max(_largest_fan_distance(both, faces, step, used, False),
                              _largest_fan_distance(both, faces, step, used, True)) / diagonal
    result["surface_method"] = "fan"
    return result


#: How many of the farthest-moved vertices give :func:`_largest_fan_distance` its first bound.
_PROBES = 1_000


def _gather(both, chunk):
    """The corners of a chunk of faces (3, k) on both meshes, as lists of three (3, k) rows."""
    corners = [np.take(both, corner, axis=0).T for corner in chunk]
    return [np.ascontiguousarray(c[:3]) for c in corners], [np.ascontiguousarray(c[3:]) for c in corners]


def _largest_fan_distance(both, faces, step, used, swap):
    """The largest over vertices of the exact distance from a vertex of one mesh (``swap``: the
    second) to the other's fan of the same vertex. That distance is at most the vertex's move (its
    copy lies on the fan), so once the farthest-moved vertices give a first largest distance,
    only vertices that moved at least that far can beat it: two exact passes over few fans."""
    vertices = np.flatnonzero(used)
    if not len(vertices):
        return 0.0
    probes = vertices[np.argpartition(step[vertices], -min(_PROBES, len(vertices)))[-_PROBES:]]
    floor = float(_fan_distances(both, faces, probes, swap).max())
    candidates = vertices[step[vertices] >= floor]
    return max(floor, float(_fan_distances(both, faces, candidates, swap).max())) if len(candidates) else floor


def _fan_distances(both, faces, vertices, swap):
    """Exact distance from each of ``vertices`` of one mesh to the other's fan of it."""
    incident, chosen = _incident(faces, vertices, len(both))
    nearest = np.full(len(both), np.inf)
    for start in range(0, len(incident), _CHUNK):
        chunk = np.ascontiguousarray(faces[incident[start : start + _CHUNK]].T)
        here, there = _gather(both, chunk)
        if swap:
            here, there = there, here
        for k in range(3):
            wanted = np.flatnonzero(chosen[chunk[k]])
            if not len(wanted):
                continue
            corner = [there[(k + j) % 3][:, wanted] for j in range(3)]
            np.minimum.at(nearest, chunk[k][wanted], _point_triangle(here[k][:, wanted], *corner))
    return nearest[vertices]
