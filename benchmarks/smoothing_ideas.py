"""Ideas for smoothing the detector does not model, measured against MeshLab's filters (issue 15).

Run: python benchmarks/smoothing_ideas.py --idea {none,nonlazy,regions,adaptive,irls,twostep,recot,normal,radial,
     euclidean,bins} [--mesh bunny.obj] [--bins 6]
     [--window 32] [--key k]
     [--attacks "meshlab_laplacian:10;meshlab_twostep:1;smooth:50"]

Each idea replaces or extends the detector's vertex smoothing fit (``meshmark.smoothing``) for
this process only; the mesh is marked at MRMS 1e-4 (key "k"), attacked (seed 0) and detected;
the unmarked original, attacked the same way, is the control. Ideas:

- ``none``: the detector as shipped;
- ``nonlazy``: the fit's templates also hold powers 1-20 of the plain (not lazy) uniform and
  cotangent walks ``P`` (MeshLab's Laplacian moves each vertex fully to its neighbours' mean,
  whose high-frequency modes oscillate under ``P`` and are damped by the lazy walks);
- ``regions``: the fit (all templates) made again per angular cell about the centroid (5 x 10
  cells), so that a smoother whose strength varies over the surface can be followed;
- ``irls``: the fits (on the vertices and along the rays) made again, weighted by the inverse of
  the first fit's local squared residual (8 steps of the uniform walk), so that the curved parts
  the smoother moved most do not decide the fit of the flat ones; read with ``--window`` too.
  This is how the reweighting was first measured; ``smoothing.py`` now ships it (on the fit's own
  rows), so today this idea adds one more reweighted fit, on every vertex, on top of it;
- ``twostep``: the fits (on the vertices and along the rays) also hold the changes the
  detector's own feature-preserving smoother makes to the original (:func:`two_step`, normal
  smoothing with a thresholded angle weight, then the vertices moved to fit the normals; its
  own numpy code, not MeshLab's), after 1 to ``--ts-steps`` outer steps at each threshold of
  ``--ts-thresholds`` (degrees), as more templates beside the lazy walks' powers;
- ``recot``: the fits also hold the changes of the cotangent Laplacian with its weights made
  again from the moved vertices at every step (``recot_changes``: steps of 1 and 0.5, weights
  clipped at 0 by default; the detector now ships the unclipped full-step version,
  ``smoothing.remade_cotangent_changes``, so on today's detector this idea adds to it);
  ``twostep+recot`` both;
- ``adaptive``: after a smoothing fit, each slot weighted by the inverse of the local variance
  of the details over ``--window`` slots on either side (``resample.noise_weights``), since
  what the fit leaves varies strongly over the surface.

Ideas for smoothers the fit knows nothing of (bilateral denoising, MeshLab's depth smoothing,
two-step smoothing at other settings), each adding templates to the shipped fits:

- ``normal``: the walks' changes projected on the original's area-weighted vertex normals
  (feature-preserving smoothers move vertices along the normal, Laplacians also across it);
- ``radial``: the walks' changes projected on the directions from the layout's centre (the
  centroid of the surface) through each vertex, the rays the mark is read along (a smoother
  that moves vertices along lines of sight from a point near the centre, such as MeshLab's depth
  smoothing with its default viewpoint on a mesh centred at the origin, moves them there);
- ``euclidean``: the changes of 1, 2, 4 and 8 steps of averaging with Gaussian weights over the
  Euclidean ball of twice ``sigma`` (1 and 2 mean edge lengths), and their normal projections
  (bilateral denoising averages over such a ball, not over rings of the connectivity);
- ``bins``: every template of the vertex fit split into ``--bins`` copies, each non-zero only on
  the vertices of one quantile of the curvature (the normal component of one lazy uniform
  step), so the fit's coefficients may follow a smoother whose strength depends on the
  curvature (a feature-preserving one).
"""
from __future__ import annotations

import argparse

import numpy as np
import scipy.sparse

import meshmark
from meshmark import api, attacks, io, resample, smoothing

NONLAZY = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20)
# The detector's fits as shipped (the ideas replace them in this process).
_SHIPPED = (smoothing.cancel_smoothing, smoothing.cancel_along_rays, smoothing._smoothing_columns)


def _face_normals(vertices, faces):
    normal = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    length = np.linalg.norm(normal, axis=1)
    return normal / np.where(length > 0, length, 1.0)[:, None]


def two_step(vertices, faces, threshold=60.0, steps=3, normal_steps=20, fit_steps=20, power=2):
    """Normal-based two-step smoothing (Taubin 2001; Belyaev and Ohtake 2003), written here from
    the method, in numpy: each outer step smooths the unit face normals ``normal_steps`` times
    (each face's new normal the normalised sum of the normals of the faces sharing a vertex with
    it, itself included, weighted by ``(cos - cos(threshold))^power`` where the cosine is at
    least ``cos(threshold)``, else 0), then moves every vertex ``fit_steps`` times by the mean
    over its faces of ``n_f (n_f . (centroid_f - v))``, so that the faces follow their smoothed
    normals. Returns the vertices after each outer step (a list of ``steps`` arrays)."""
    vertices = np.array(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    n, count_faces = len(vertices), len(faces)
    incidence = scipy.sparse.csr_matrix((np.ones(3 * count_faces), (faces.ravel(), np.repeat(np.arange(count_faces), 3))),
                                        shape=(n, count_faces))
    incidence.data[:] = 1.0
    pairs = (incidence.T @ incidence).tocoo()
    rows, cols = pairs.row, pairs.col
    count = np.asarray(incidence.sum(axis=1)).ravel()
    has = (count > 0)[:, None]
    sigma = max(0.0, float(np.cos(np.radians(threshold))))
    out = []
    for _ in range(steps):
        normal = _face_normals(vertices, faces)
        for _ in range(normal_steps):
            cosine = np.clip(np.einsum("ij,ij->i", normal[rows], normal[cols]), 1e-4, 1.0)
            weight = np.where(cosine >= sigma, (cosine - sigma) ** power, 0.0)
            summed = scipy.sparse.csr_matrix((weight, (rows, cols)), shape=(count_faces, count_faces)) @ normal
            length = np.linalg.norm(summed, axis=1)
            normal = summed / np.where(length > 0, length, 1.0)[:, None]
        outer = (incidence @ (normal[:, :, None] * normal[:, None, :]).reshape(count_faces, 9)).reshape(n, 3, 3)
        for _ in range(fit_steps):
            offset = np.einsum("ij,ij->i", normal, vertices[faces].mean(axis=1))
            move = (incidence @ (normal * offset[:, None]) - np.einsum("ijk,ik->ij", outer, vertices))
            vertices = vertices + np.where(has, move / np.maximum(count, 1)[:, None], 0.0)
        out.append(vertices.copy())
    return out


_TWO_STEP_MADE = {}
# Steps after which the re-weighted cotangent Laplacian's change is a template.
RECOT_STEPS = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20)


def _cotangent_step(vertices, faces, clip):
    if clip:
        return smoothing.cotangent(vertices, faces)
    # Unclipped: cot(alpha) + cot(beta) as they are; a vertex whose weights do not sum above 0
    # stays where it is.
    weights = smoothing._signed_cotangent_weights(vertices, faces)
    degree = np.asarray(weights.sum(axis=1)).ravel()
    good = degree > 1e-12 * np.abs(weights).sum(axis=1).A.ravel()
    inverse = np.where(good, 1.0 / np.where(good, degree, 1.0), 0.0)
    return (scipy.sparse.diags(inverse) @ weights + scipy.sparse.diags((~good).astype(float))).tocsr()


def recot_changes(original, faces, lams=(1.0, 0.5), steps=RECOT_STEPS, clip=True):
    """The changes the cotangent Laplacian makes to the original when its (clipped) cotangent
    weights are made again from the current vertices at every step (``smoothing.cotangent``;
    vertex moved a share ``lam`` of the way to its weighted neighbours' mean), after each step
    count in ``steps``: a non-linear smoother, unlike the fixed-weight walks the fit holds."""
    key = ("recot", original.shape, original[:4].tobytes(), len(faces), lams, steps, clip)
    if key not in _TWO_STEP_MADE:
        out = []
        for lam in lams:
            vertices = np.array(original, dtype=float)
            for step in range(1, max(steps) + 1):
                vertices = vertices + lam * (_cotangent_step(vertices, faces, clip) @ vertices - vertices)
                if step in steps:
                    out.append(vertices - original)
        _TWO_STEP_MADE[key] = out
    return _TWO_STEP_MADE[key]


def _two_step_changes(original, faces, threshold, steps):
    """The changes :func:`two_step` makes to the original after 1 to ``steps`` outer steps, made
    once per original, threshold and step count in this process."""
    key = (original.shape, original[:4].tobytes(), len(faces), threshold, steps)
    if key not in _TWO_STEP_MADE:
        _TWO_STEP_MADE[key] = [smoothed - original for smoothed in two_step(original, faces, threshold=threshold, steps=steps)]
    return _TWO_STEP_MADE[key]


def use_twostep(thresholds=(45.0, 60.0, 75.0), steps=4):
    """Fits (on the vertices and along the rays) with the original's own two-step smoothings as
    more templates."""
    use_templates(lambda original, faces: [change for threshold in thresholds
                                           for change in _two_step_changes(original, faces, threshold, steps)])


def use_templates(changes, rays=True):
    """Fits (on the vertices and along the rays) with ``changes(original, faces)``, a list of
    (n, 3) changes of the original, as more templates beside the walks' powers (a fresh
    replacement of the shipped fits each call)."""
    smoothing._smoothing_columns = _SHIPPED[2]
    vertex_fit, ray_fit = _SHIPPED[0], _SHIPPED[1]
    shipped_columns = _SHIPPED[2]
    context = {}
    along_too = rays

    def columns(walks, original, column):
        extra = [column(change) for change in changes(original, context["faces"])]
        return shipped_columns(walks, original, column) + extra

    def on_vertices(suspect, original, faces, walks=None, step=None, **kw):
        context["faces"] = faces
        return vertex_fit(suspect, original, faces, walks=walks, step=step, **kw)

    def along_rays(deviation, known, original, faces, rays, normals, walks=None, step=None, fields=None, **kw):
        def more(depth=None):
            rows, tables = fields(depth)
            along = smoothing._along(rays[rows], normals[rows])
            extra = np.stack([np.einsum("ij,ij->i", change[rows], along) for change in changes(original, faces)])
            return rows, list(tables) + [extra]
        context["faces"] = faces
        return ray_fit(deviation, known, original, faces, rays, normals, walks=walks, step=step,
                       fields=more if fields is not None and along_too else fields, **kw)

    smoothing._smoothing_columns = columns
    resample.cancel_smoothing, resample.cancel_along_rays = on_vertices, along_rays


def use_nonlazy():
    shipped = smoothing._smoothings

    def templates(walks, original):
        yield from shipped(walks, original)
        for walk in walks:
            step = (2 * walk - scipy.sparse.identity(walk.shape[0], format="csr")).tocsr()
            power, smoothed = 0, original
            for target in NONLAZY:
                while power < target:
                    smoothed, power = step @ smoothed, power + 1
                yield smoothed - original

    smoothing._smoothings = templates


def use_regions(rows=5, cols=10):
    shipped = smoothing.cancel_smoothing

    def regional(suspect, original, faces, walks=None, step=None):
        first = shipped(suspect, original, faces, walks=walks, step=step)
        if not first.applied:
            return first
        deviation = suspect - original
        templates = list(smoothing._smoothings(smoothing._walks(walks, original, faces), original))
        c = original - original.mean(axis=0)
        r = np.linalg.norm(c, axis=1)
        theta = np.arctan2(c[:, 1], c[:, 0])
        phi = np.arccos(np.clip(c[:, 2] / np.maximum(r, 1e-300), -1, 1))
        region = (np.minimum((phi / np.pi * rows).astype(int), rows - 1) * cols
                  + np.minimum(((theta + np.pi) / (2 * np.pi) * cols).astype(int), cols - 1))
        change = np.zeros_like(original)
        for k in np.unique(region):
            chosen = region == k
            columns = ([original[chosen]] + [t[chosen] for t in templates]
                       + [smoothing._unit_translation(chosen.sum(), a) for a in range(3)])
            design = np.stack([x.ravel() for x in columns], axis=1)
            coefficients, *_ = np.linalg.lstsq(design, suspect[chosen].ravel(), rcond=None)
            change[chosen] = (design @ coefficients).reshape(-1, 3) - original[chosen]
        residual = deviation - change
        explained = 1 - float(np.sum(residual**2)) / float(np.sum(deviation**2))
        return smoothing.Cancellation(original + residual, True, explained)

    resample.cancel_smoothing = regional


def _local_level(values, known, walk, steps=8):
    """The mean of ``values`` over the ``known`` vertices near each vertex (``steps`` of ``walk``)."""
    total, count = np.where(known, values, 0.0), known.astype(float)
    for _ in range(steps):
        total, count = walk @ total, walk @ count
    return total / np.maximum(count, 1e-12)


def _reweighted(design, target, level):
    """Least squares again with rows weighted by the inverse of their local residual level."""
    typical = float(np.median(level))
    root = 1.0 / np.sqrt(level + 0.01 * typical)
    coefficients, *_ = np.linalg.lstsq(design * root[:, None], target * root, rcond=None)
    return design @ coefficients


def use_irls():
    vertex_fit, ray_fit = smoothing.cancel_smoothing, smoothing.cancel_along_rays

    def on_vertices(suspect, original, faces, walks=None, step=None):
        first = vertex_fit(suspect, original, faces, walks=walks, step=step)
        if not first.applied:
            return first
        walks = smoothing._walks(walks, original, faces)
        residual = first.vertices - original
        level = _local_level(np.sum(residual**2, axis=1), np.ones(len(original), bool), walks[0])
        templates = list(smoothing._smoothings(walks, original))
        columns = [original] + templates + [smoothing._unit_translation(len(original), a) for a in range(3)]
        design = np.stack([c.ravel() for c in columns], axis=1)
        fit = _reweighted(design, suspect.ravel(), np.repeat(level, 3)).reshape(-1, 3)
        deviation = suspect - original
        residual = suspect - fit
        explained = 1 - float(np.sum(residual**2)) / float(np.sum(deviation**2))
        return smoothing.Cancellation(original + residual, True, explained)

    def along_rays(deviation, known, original, faces, rays, normals, walks=None, step=None):
        first = ray_fit(deviation, known, original, faces, rays, normals, walks=walks, step=step)
        if not first.applied:
            return first
        known = np.asarray(known, bool) & np.isfinite(deviation)
        walks = smoothing._walks(walks, original, faces)
        level = _local_level(np.where(known, first.deviation, 0.0) ** 2, known, walks[0])[known]
        along = normals[known] / np.einsum("ij,ij->i", rays[known], normals[known])[:, None]
        columns = [np.einsum("ij,ij->i", original[known] - original[known].mean(axis=0), along)]
        columns += [along[:, a] for a in range(3)]
        columns += [np.einsum("ij,ij->i", c[known], along) for c in smoothing._smoothings(walks, original)]
        design = np.stack(columns, axis=1)
        measured = deviation[known]
        residual = measured - _reweighted(design, measured, level)
        out = deviation.copy()
        out[known] = residual
        return smoothing.RayCancellation(out, True, 1 - float(residual @ residual) / float(measured @ measured))

    resample.cancel_smoothing, resample.cancel_along_rays = on_vertices, along_rays


def _vertex_normals(original, faces):
    corner_normals = np.cross(original[faces[:, 1]] - original[faces[:, 0]], original[faces[:, 2]] - original[faces[:, 0]])
    normals = np.zeros_like(original)
    for k in range(3):
        np.add.at(normals, faces[:, k], corner_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)


def _projected(directions, changes):
    return [directions * np.einsum("ij,ij->i", change, directions)[:, None] for change in changes]


def _walk_changes(original, faces):
    return list(smoothing._smoothings(smoothing.lazy_walks(original, faces), original))


def normal_changes(original, faces):
    return _projected(_vertex_normals(original, faces), _walk_changes(original, faces))


def radial_changes(original, faces):
    from meshmark.layout import _centroid_and_area_vectors  # the layout's centre
    offsets = original - _centroid_and_area_vectors(original, faces)[0]
    return _projected(offsets / np.maximum(np.linalg.norm(offsets, axis=1, keepdims=True), 1e-300),
                      _walk_changes(original, faces))


def euclidean_changes(original, faces, sigmas=(1.0, 2.0), steps=(1, 2, 4, 8)):
    import scipy.spatial
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    mean_edge = float(np.mean(np.linalg.norm(original[edges[:, 0]] - original[edges[:, 1]], axis=1)))
    tree, normals, out = scipy.spatial.cKDTree(original), _vertex_normals(original, faces), []
    for sigma in sigmas:
        pairs = tree.sparse_distance_matrix(tree, 2 * sigma * mean_edge, output_type="coo_matrix").tocsr()
        pairs.data = np.exp(-0.5 * (pairs.data / (sigma * mean_edge)) ** 2)
        pairs = pairs + scipy.sparse.identity(len(original), format="csr")
        average = scipy.sparse.diags(1.0 / np.asarray(pairs.sum(axis=1)).ravel()) @ pairs
        smoothed = original
        for count in range(1, max(steps) + 1):
            smoothed = average @ smoothed
            if count in steps:
                out += [smoothed - original] + _projected(normals, [smoothed - original])
    return out


def use_bins(bins):
    """The vertex fit's templates, each split over ``bins`` curvature quantiles."""
    shipped_columns, vertex_fit, shipped_remade = _SHIPPED[2], _SHIPPED[0], resample._layout_remade
    context = {}

    def masks(original):
        if context.get("of") is not original:
            faces = context["faces"]
            change = smoothing.first_step(original, faces, max_vertices=len(original))
            curvature = np.abs(np.einsum("ij,ij->i", change, _vertex_normals(original, faces)))
            label = np.searchsorted(np.quantile(curvature, np.linspace(0, 1, bins + 1)[1:-1]), curvature)
            context.update(of=original, masks=[(label == b).astype(np.float32)[:, None] for b in range(bins)])
        return context["masks"]

    def columns(walks, original, column):
        return [t * m for t in shipped_columns(walks, original, column) for m in masks(original)]

    def remade(layout):
        return [t * m for t in shipped_remade(layout) for m in masks(layout.vertices)]

    def on_vertices(suspect, original, faces, **kw):
        context["faces"] = faces
        return vertex_fit(suspect, original, faces, **kw)

    smoothing._smoothing_columns, resample._layout_remade, resample.cancel_smoothing = columns, remade, on_vertices


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--idea", choices=("none", "nonlazy", "regions", "adaptive", "irls", "twostep", "recot",
                                           "twostep+recot", "normal", "radial", "euclidean", "bins"), default="none")
    parser.add_argument("--bins", type=int, default=6, help="bins: curvature quantiles")
    parser.add_argument("--ts-thresholds", default="45,60,75", help="twostep: thresholds in degrees, comma-separated")
    parser.add_argument("--ts-steps", type=int, default=4, help="twostep: outer steps (templates after each)")
    parser.add_argument("--window", default="32", help="adaptive: half-widths, comma-separated")
    parser.add_argument("--key", default="k")
    parser.add_argument("--mesh", default="bunny.obj")
    parser.add_argument("--mesh-dir", default="../shared/meshes")
    parser.add_argument("--attacks", default="meshlab_laplacian:10;meshlab_laplacian:10,cotangent=false;"
                                              "meshlab_twostep:1;smooth:50")
    args = parser.parse_args(argv)
    {"none": lambda: None, "nonlazy": use_nonlazy, "regions": use_regions, "adaptive": lambda: None, "irls": use_irls,
     "twostep": lambda: use_twostep(tuple(float(t) for t in args.ts_thresholds.split(",")), args.ts_steps),
     "recot": lambda: use_templates(recot_changes),
     "normal": lambda: use_templates(normal_changes), "radial": lambda: use_templates(radial_changes),
     "euclidean": lambda: use_templates(euclidean_changes), "bins": lambda: use_bins(args.bins),
     "twostep+recot": lambda: use_templates(lambda o, f: recot_changes(o, f) + [
         c for t in args.ts_thresholds.split(",") for c in _two_step_changes(o, f, float(t), args.ts_steps)])}[args.idea]()
    # The other ideas are read with the detector's own slot weights (its default window).
    windows = [int(w) for w in args.window.split(",")] if args.idea in ("adaptive", "irls") else [None]
    original = io.load_mesh(f"{args.mesh_dir}/{args.mesh}")
    bits = 64 if len(original.vertices) > 12_000 else 16
    marked = api.embed_within_mrms(original, args.key, 1e-4, bits=bits)
    print(f"| idea | mesh | attack | BER | p | polarity | detected | control p | control detected | share explained |")
    print("|---|---|---|---:|---:|---|---|---:|---|---|")
    for spec in args.attacks.split(";"):
        v, f = attacks.apply(spec, marked.vertices, original.faces, seed=0)
        cv, cf = attacks.apply(spec, original.vertices, original.faces, seed=0)
        for window in windows:  # the attack once, read with each window
            detector = resample.DetectorOptions() if window is None else resample.DetectorOptions(noise_window=window)
            report = meshmark.detect((v, f), original, args.key, record=marked.record, detector=detector)
            control = meshmark.detect((cv, cf), original, args.key, record=marked.record, detector=detector)
            shares = ", ".join(f"{k} {v:.2f}" for k, v in (report.evidence.get("smoothing_cancelled") or {}).items())
            idea = f"{args.idea} {window}" if args.idea in ("adaptive", "irls") else args.idea
            print(f"| {idea} | {args.mesh} | `{spec}` | {report.ber:.3f} | {report.p_false_positive:.1e} | "
                  f"{report.polarity or '-'} | {report.detected} | {control.p_false_positive:.1e} | {control.detected} | {shares} |",
                  flush=True)

if __name__ == "__main__":
    main()
