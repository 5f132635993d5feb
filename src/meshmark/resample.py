"""Resampling (paper section 3.2 a, DESIGN.md detection step 2): the suspect's norm along the ray
from the original's centroid through each original vertex.

This is the key-independent half of non-blind detection: resample once, then decode with as
many keys as wanted. On the way it decides which vertices can give evidence at all
(:func:`readable_vertices`), takes out what the original's own smoothings explain (the
detector's fits, ``smoothing.py``), rejects hits on other sheets of the surface, and weights
each vertex as the matched filter for noise wants (and, after a smoothing fit, each slot by the
inverse of its neighbours' detail variance, :func:`noise_weights`).

The detector's stages are switched by :class:`DetectorOptions`, whose defaults are the detector
as shipped; ``benchmarks/detector_ablation.py`` measures each stage by turning it off.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .correspondence import Triangles
from .geometry import boundary_vertices, dot, same_array
from .rays import Surface
from ._threads import lower_priority, on_threads
from .smoothing import (POWERS, RAY_DEPTHS, cancel_along_rays, cancel_smoothing, depth_count, fields_context,
                        lazy_walks, ray_fields, remade_cotangent_changes, two_step_changes)

# A vertex is read only if its ray meets its own triangle fan on the original, at an angle
# with |cos(ray, normal)| at least this (silhouettes seen from the centre cannot be read).
MIN_COSINE = 0.25
MIN_FAN_COSINE = 0.05
# Resampled hits farther from the original than min(this share of the diagonal, OUTLIER_FACTOR
# times the median deviation) are other sheets of the surface, not the vertex's own.
MAX_DEVIATION = 0.01
OUTLIER_FACTOR = 10.0
ROUNDING = 1e-12
_FACE_CHUNK = 8_192
_FIELDS_GUARD = threading.Lock()  # makes each layout's _Once once


@dataclass(frozen=True)
class DetectorOptions:
    """Stages of the detector, each on by default.

    Attributes
    ----------
    cancel_on_vertices : bool
        Fit smoothings of the original to a same-connectivity suspect and take them out.
    cancel_along_rays : bool
        The same on the resampled deviations, for any connectivity.
    cosine_weight_power : float
        Evidence weight ``|cos(ray, normal)| ** p``; 2 is the inverse of the noise variance
        along the ray (the matched filter), 0 weights every vertex alike.
    noise_window : int
        When a smoothing fit was taken out on the vertices, weight each slot by the inverse of the local
        variance of the details, over this many slots on either side in its section (the slot
        itself left out; :func:`noise_weights`); 0 leaves the slots unweighted. With 16 the
        slot bound of MeshLab's cotangent Laplacian (10 steps) went from 1e-5 to 1e-14 on bunny
        and from 1e-22 to 1e-71 on horse, and no smoothing the fit models lost more than 3 % of
        its log10 p (``docs/scheme.md``, "Which operators the detector models").
    fit_regions : int
        Regions of the fit on the vertices with local coefficients
        (:func:`meshmark.smoothing.cancel_smoothing`'s ``regions``); 0, the default, fits global
        coefficients only (local ones were measured and not adopted: ``docs/scheme.md``, "Local
        coefficients: measured, not adopted").
    """

    cancel_on_vertices: bool = True
    cancel_along_rays: bool = True
    cosine_weight_power: float = 2
    noise_window: int = 16
    fit_regions: int = 0


@dataclass
class Resampled:
    """A suspect resampled on the original's rays: everything detection needs but the key."""

    deviation: np.ndarray  # suspect norm minus original norm along each vertex's ray (NaN: no hit)
    readable: np.ndarray  # vertices that can be read on any close copy
    valid: np.ndarray  # readable vertices whose hit is believable
    gone: np.ndarray  # readable vertices whose ray meets no suspect surface
    # Level-L details of the weighted believable deviations, pooled over sections (and slot-weighted
    # after a smoothing fit).
    details: np.ndarray
    timing: dict
    # Share of the suspect's change that fitted smoothings of the original explained and that
    # was taken out, by stage ("vertices", "rays"); empty when nothing was.
    cancelled: dict = field(default_factory=dict)


def readable_vertices(layout):
    """Vertices that any close copy lets us read: the ray from the centre through the vertex
    meets the surface at an angle with ``|cos(ray, normal)| >= MIN_COSINE``, every triangle of
    the vertex's fan faces the ray the same way (on a fold seen from the centre, a ray passing a
    hair beside the vertex misses the fan and meets another sheet), and the vertex is not on a
    boundary (where a ray can slip off the edge). Then the ray through the vertex pierces its
    own fan on the original and on every close copy, which needs no ray casting to check.

    Made once per layout (a copy each time): the face normals it needs are released after it."""
    known = getattr(layout, "_readable", None)
    if known is not None:
        return known.copy()
    readable = np.zeros(layout.n, dtype=bool)
    faces = layout.faces
    if len(faces) == 0:
        return readable
    used = layout.used
    # Geometry one coordinate per row, (3, n) and (3, m): whole-array passes stay contiguous.
    rays = np.array(layout.rays.T, order="C")  # a copy, turned in place below
    face_normals, normals = layout.face_normals, layout.vertex_normals
    along = dot(normals, rays)
    # Each ray turned to face the way its vertex normal does (a sign, so the products with it
    # are those of multiplying the dot products after): one gather per corner, not two.
    rays *= np.sign(along)
    folded = np.zeros(layout.n, dtype=bool)
    # In chunks of faces whose temporaries stay in cache (several times faster than whole rows).
    for start in range(0, len(faces), _FACE_CHUNK):
        corners = np.ascontiguousarray(faces[start : start + _FACE_CHUNK].T)
        chunk_normals = face_normals[:, start : start + _FACE_CHUNK]
        for v in corners:
            face_cos = dot(chunk_normals, np.take(rays, v, axis=1))
            folded[v[face_cos < MIN_FAN_COSINE]] = True
    layout.release_face_normals()  # nothing after this test needs them
    readable[used] = (np.abs(along[used]) >= MIN_COSINE) & ~folded[used]
    readable[boundary_vertices(faces, layout.n)] = False
    layout._readable = readable.copy()
    return readable


def resample(suspect_vertices, suspect_faces, layout, peak, options=DetectorOptions(), readable=None):
    """The suspect's deviation from the original along each original vertex's ray.

    Parameters
    ----------
    suspect_vertices, suspect_faces : arrays
        The suspect, already in the original's frame.
    layout : Layout
        The original's layout.
    peak : float
        The watermark's largest displacement / bbox diagonal (from the record): a genuine copy
        lies within about this of the original, plus the attack.
    options : DetectorOptions
    readable : ndarray (n,) bool, optional
        :func:`readable_vertices` of the layout, when already known.

    Returns
    -------
    Resampled
    """
    started = time.perf_counter()
    readable = readable_vertices(layout) if readable is None else readable
    readable_done = time.perf_counter()  # counted as resampling, not smoothing
    suspect_faces = np.asarray(suspect_faces)
    same_order = len(suspect_vertices) == layout.n and same_array(suspect_faces, layout.faces)
    # The original's triangles stored in another order (a renumbered copy put back into the
    # original's vertex order, ``suspect.py``) are its connectivity too.
    same_connectivity = same_order or (len(suspect_vertices) == layout.n and suspect_faces.shape == layout.faces.shape
                                       and _layout_triangles(layout).equals(suspect_faces))
    if same_connectivity and not same_order:
        # Fields made in case for another connectivity (api.detect starts them for any other face
        # array): this copy is read on its vertices, and they would only take a core from that fit.
        ahead = layout.__dict__.get("_fields_stop")
        if ahead is not None:
            ahead.set()
    # The two-step smoother's output depends on the face order: its columns in the suspect's, made
    # (once) only if a fit asks for them.
    two_step_columns = (lambda: _layout_two_step(layout)) if same_order else _Once().get_later(
        "two_step", lambda: two_step_changes(layout.vertices, suspect_faces))
    # Smoothing moves the original far more than the mark: what a fit of the original's own
    # smoothings explains is taken out, exactly on the vertices when the suspect keeps the
    # connectivity, else along the rays after resampling (shares of the change, by stage).
    cancelled, two_step = {}, False
    if same_connectivity and options.cancel_on_vertices:
        fit = cancel_smoothing(suspect_vertices, layout.vertices, layout.faces, walks=lambda: _layout_walks(layout),
                               step=layout.first_step, remade=lambda: _layout_remade(layout),
                               two_step=two_step_columns, regions=options.fit_regions)
        if fit.applied:
            suspect_vertices, cancelled["vertices"], two_step = fit.vertices, fit.explained, fit.two_step
    smoothed = time.perf_counter()
    surface = Surface(suspect_vertices, suspect_faces, origin=layout.centre)
    # Only readable vertices can give evidence, so only their rays are cast.
    read = np.flatnonzero(readable)
    # A genuine copy lies within the watermark's peak plus the attack of the original.
    accept = max(2.0 * peak, 1e-5) * layout.diagonal
    targets = layout.vertices[read]
    distance = np.full(len(read), np.nan)
    if same_connectivity:
        # Same connectivity: each ray meets the fan of its own vertex, found exactly.
        distance = surface.fan_hits(layout.centre, targets, read)
    retry = ~(np.abs(distance - layout.rho[read]) <= accept)
    if retry.any():
        # Hits farther than MAX_DEVIATION are never valid (below): no retry needs to find them.
        distance[retry] = surface.cast_through(layout.centre, targets[retry], layout.diagonal, accept=accept,
                                               reach=MAX_DEVIATION * layout.diagonal)
    del targets  # (k, 3): not held through the rest
    deviation = np.full(layout.n, np.nan)
    deviation[read] = distance
    deviation -= layout.rho  # in place: the same values as (resampled - rho)
    del distance
    finite = readable & np.isfinite(deviation)
    median = float(np.median(np.abs(deviation[finite]))) if finite.any() else 0.0
    # Genuine deviations are the watermark plus the attack; much larger ones are hits on
    # another sheet of the surface.
    peak_distance = peak * layout.diagonal
    limit = min(MAX_DEVIATION * layout.diagonal,
                max(OUTLIER_FACTOR * median, 2.0 * peak_distance, 1e-9 * layout.diagonal))
    valid = finite & (np.abs(deviation) <= limit)
    rays = layout.rays
    normals = layout.vertex_normals.T  # the same values, built once for readable_vertices
    fit = (cancel_along_rays(deviation, valid, layout.vertices, layout.faces, rays, normals,
                             walks=lambda: _layout_walks(layout), step=layout.first_step,
                             fields=lambda depth=None: smoothing_fields(layout, depth=depth),
                             # After a fit on the vertices (a smoother that kept the connectivity)
                             # the rays read what it left with the non-linear smoothers' columns
                             # that fit held.
                             remade=(lambda: _layout_remade(layout) + (two_step_columns() if two_step else []))
                             if "vertices" in cancelled else (),
                             # A copy the vertex fit found smoothed gets every power at once; one of
                             # another connectivity only as deep as its change asks.
                             depths=(POWERS[-1],) if "vertices" in cancelled else RAY_DEPTHS)
           if options.cancel_along_rays else None)
    stop = layout.__dict__.get("_fields_stop")
    if stop is not None:  # fields made ahead for this suspect (api.detect) are needed no more
        stop.set()
    if fit is not None and fit.applied:
        deviation, cancelled["rays"] = fit.deviation, fit.explained
    # Deviations at the level of float rounding are no evidence: an exact copy of the
    # original must give exactly zero scores, not bits decided by rounding noise.
    evidence = valid & (np.abs(deviation) > ROUNDING * layout.diagonal)
    # Noise displaces the surface along its normal, which moves the hit along a ray by
    # 1/cos(ray, normal) as much, while the mark moves it by the same amount everywhere:
    # weighting each vertex by cos^2, the inverse of its noise variance, is the matched filter.
    weight = np.abs(np.einsum("ij,ij->i", rays, normals)) ** options.cosine_weight_power
    change = np.where(evidence, deviation * weight / np.mean(weight[evidence]) if evidence.any() else 0.0, 0.0)
    details = layout.details(change)
    # Only after a fit on the vertices (a smoother that kept the connectivity): on copies only the
    # fit along the rays took out (crop with noise, simplification) the weights cost evidence
    # (dragon_10k, crop 70 % + noise 0.3 %: correlation 0.8 -> 0.68, `tests/bench/test_targets.py`).
    if "vertices" in cancelled and options.noise_window > 0:
        details = details * noise_weights(details, layout.slot_bounds, options.noise_window)
    return Resampled(
        deviation=deviation,
        readable=readable,
        valid=valid,
        gone=readable & ~np.isfinite(deviation),
        details=details,
        timing={"smoothing": smoothed - readable_done,
                "resample": readable_done - started + time.perf_counter() - smoothed},
        cancelled=cancelled,
    )


def smoothing_fields(layout, stop=None, depth=None):
    """:func:`meshmark.smoothing.ray_fields` of the layout's original on its readable vertices, as
    ``(rows, tables)`` (one table per walk, of its first ``depth`` powers, all by default) for
    ``cancel_along_rays``, made once per layout (a deeper call goes on from a shallower one).

    Detection may make them ahead (``stop`` given), at a low priority, on the thread that
    prepared the layout, while it registers and resamples a suspect of another connectivity;
    ``stop``, once set, ends that early and None is returned; made ahead, only the first of the
    fit's depths is made (``smoothing.RAY_DEPTHS``: more only if the fit asks). Made ahead, the walks' products go
    in turn, so a resampling that needs the tables before they are made finds every walk equally
    far: it stops that thread, does not wait for it (a thread of low priority may be slow to
    end), and goes on from where it got, each walk's table on a core of its own. The walks are
    made by the first thread to ask for them; a resampling that finds them still being made
    ahead builds them itself."""
    if stop is not None:
        lower_priority()  # made in case: the suspect's registration and resampling come first
        if stop.is_set():
            return None
    else:
        ahead = layout.__dict__.get("_fields_stop")
        if ahead is not None:
            ahead.set()
    once = _made_once(layout)
    waits = stop is not None  # the thread making ahead waits for the resampling, not the other way
    walks = once.get("walks", lambda: _walks_of(layout), wait=waits)
    rows = np.flatnonzero(readable_vertices(layout))
    normals = layout.vertex_normals.T
    # Shared by every thread that makes part of the tables: the locality order made once.
    progress = once.get("progress", dict)
    fields_context(layout.vertices, layout.rays, normals, rows, progress)

    if stop is not None:  # in case: the fit's first depth
        depth = depth_count(RAY_DEPTHS[0])

    def tables(which=None):
        return ray_fields(walks, layout.vertices, layout.rays, normals, rows, stop=stop, progress=progress,
                          which=which, depth=depth)

    if stop is not None:
        made = tables()
        return None if made is None else (rows, np.split(made, len(walks)))
    return rows, on_threads([lambda k=k: tables([k]) for k in range(len(walks))])


def _layout_walks(layout):
    """The layout's smoothing walks, built once whichever thread asks first (the others wait)."""
    return _made_once(layout).get("walks", lambda: _walks_of(layout))


def _layout_remade(layout):
    """The layout's :func:`meshmark.smoothing.remade_cotangent_changes`, made once whichever
    thread asks first (the others wait)."""
    return _made_once(layout).get("remade", lambda: remade_cotangent_changes(layout.vertices, layout.faces))


def _layout_two_step(layout):
    """The layout's :func:`meshmark.smoothing.two_step_changes`, made once whichever thread asks
    first (the others wait)."""
    return _made_once(layout).get("two_step", lambda: two_step_changes(layout.vertices, layout.faces))


def _layout_triangles(layout):
    """The layout's faces as :class:`meshmark.correspondence.Triangles`, made once."""
    return _made_once(layout).get("triangles", lambda: Triangles(layout.faces, layout.n))


def _walks_of(layout):
    # Not through the cached property: Python 3.11 locks one while it is computed, so a thread
    # could not build the walks while another builds them ahead.
    known = layout.__dict__.get("walks")
    return known if known is not None else lazy_walks(layout.vertices, layout.faces)


def _made_once(layout):
    with _FIELDS_GUARD:
        return layout.__dict__.setdefault("_made_once", _Once())


class _Once:
    """Values made once, by the first thread to ask for each; the others asking meanwhile wait
    for it, or (``wait=False``) make it as well, the first one made being kept. A maker that
    gives None (stopped) leaves the value to the next one to ask."""

    def __init__(self):
        self._lock = threading.Lock()
        self._made = {}

    def get_later(self, name, make):
        """A callable that gets ``name`` (:meth:`get`) when called."""
        return lambda: self.get(name, make)

    def get(self, name, make, wait=True):
        while True:
            with self._lock:
                entry = self._made.get(name)
                if entry is None:
                    entry = self._made[name] = (threading.Event(), [None])
                    mine = True
                elif entry[1][0] is not None:
                    return entry[1][0]
                else:
                    mine = False
            done, box = entry
            if not mine and wait:
                done.wait()
                if box[0] is not None:
                    return box[0]
                continue  # its maker stopped or failed: asked again, so made here
            value = None
            try:
                value = make()
            finally:
                with self._lock:
                    if value is not None and box[0] is None:
                        box[0] = value
                        self._made[name] = entry
                    if box[0] is None and mine and self._made.get(name) is entry:
                        del self._made[name]
                    if box[0] is not None or mine:
                        done.set()
            return value


def noise_weights(details, slot_bounds, half_width, floor=1.0):
    """Inverse-variance weight of each slot, the variance estimated from its neighbours.

    What a smoothing fit leaves of an operator it does not model is far larger where the
    smoother moved the surface most (curved parts) than on flat ones, so the details' noise
    level varies strongly from slot to slot; the matched filter for such noise divides each
    slot by its variance. The variance of slot ``j`` is the mean square of the details of the
    slots ``j - half_width .. j + half_width`` of its own section that were read (non-zero
    details; slots of a section lie in ascending norm, so neighbours are close on the surface),
    ``j`` itself left out: a weight made
    from a slot's own value would favour slots whose noise happens to cancel the mark.

    The weights use the details only, never the key, so under the null hypothesis every
    evidence term is still a key-drawn fair sign times a magnitude that does not depend on the
    key, and the sign-flip bound (``statistics.sign_flip_bound``) stays exact.

    Parameters
    ----------
    details : ndarray (slots,)
        The level-L details, pooled over sections.
    slot_bounds : ndarray (sections + 1,) int
        Where each section's slots start and end.
    half_width : int
        Neighbours on either side.
    floor : float
        Share of the median variance added to every variance. The variance is that of the
        details, mark included, and where a smoother left little of the original's change it
        also left little of the mark: weights that grow without bound there would favour slots
        that carry nothing (at 1e-3 the modelled smoothings lost up to half their log10 p; at 1
        none lost more than 3 %).

    Returns
    -------
    ndarray (slots,)
        Positive weights with mean 1.

    Examples
    --------
    >>> import numpy as np
    >>> details = np.array([1.0, -1.0, 1.0, 10.0, -10.0, 10.0])
    >>> w = noise_weights(details, np.array([0, 3, 6]), 1)
    >>> bool(w[0] > 2 * w[3])
    True
    """
    details = np.asarray(details, dtype=float)
    n = len(details)
    if n == 0:
        return np.ones(0)
    section = np.repeat(np.arange(len(slot_bounds) - 1), np.diff(slot_bounds))
    start, stop = slot_bounds[section], slot_bounds[section + 1]
    index = np.arange(n)
    low, high = np.maximum(index - half_width, start), np.minimum(index + half_width + 1, stop)
    # A zero detail is a slot with nothing read (cropped, unreadable), not a quiet one: only the
    # read neighbours count, else the slots beside a cropped part would get unbounded weights.
    read = details != 0
    sums = np.concatenate([[0.0], np.cumsum(details**2)])
    counts = np.concatenate([[0], np.cumsum(read)])
    count = counts[high] - counts[low] - read
    variance = np.where(count > 0, (sums[high] - sums[low] - details**2) / np.maximum(count, 1), np.nan)
    known = np.isfinite(variance) & read
    typical = float(np.median(variance[known])) if known.any() else 0.0
    if not typical > 0:
        return np.ones(n)
    variance = np.where(np.isfinite(variance), variance, typical)  # no read neighbour: the typical level
    weight = 1.0 / (np.maximum(variance, 0.0) + floor * typical)
    return weight / weight.mean()
