"""Ideas for smoothing the detector does not model, measured against MeshLab's filters (issue 15).

Run: python benchmarks/smoothing_ideas.py --idea {none,nonlazy,regions,adaptive} [--mesh bunny.obj]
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
- ``adaptive``: after a smoothing fit, each slot weighted by the inverse of the local variance
  of the details over ``--window`` slots on either side (``resample.noise_weights``), since
  what the fit leaves varies strongly over the surface.
"""
from __future__ import annotations

import argparse

import numpy as np
import scipy.sparse

import meshmark
from meshmark import api, attacks, io, resample, smoothing

NONLAZY = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20)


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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--idea", choices=("none", "nonlazy", "regions", "adaptive", "irls"), default="none")
    parser.add_argument("--window", default="32", help="adaptive: half-widths, comma-separated")
    parser.add_argument("--key", default="k")
    parser.add_argument("--mesh", default="bunny.obj")
    parser.add_argument("--mesh-dir", default="../shared/meshes")
    parser.add_argument("--attacks", default="meshlab_laplacian:10;meshlab_laplacian:10,cotangent=false;"
                                              "meshlab_twostep:1;smooth:50")
    args = parser.parse_args(argv)
    {"none": lambda: None, "nonlazy": use_nonlazy, "regions": use_regions, "adaptive": lambda: None, "irls": use_irls}[args.idea]()
    windows = [int(w) for w in args.window.split(",")] if args.idea in ("adaptive", "irls") else [0]
    original = io.load_mesh(f"{args.mesh_dir}/{args.mesh}")
    bits = 64 if len(original.vertices) > 12_000 else 16
    marked = api.embed_within_mrms(original, args.key, 1e-4, bits=bits)
    print(f"| idea | mesh | attack | BER | p | detected | control detected | share explained |")
    print("|---|---|---|---:|---:|---|---|---|")
    for spec in args.attacks.split(";"):
        v, f = attacks.apply(spec, marked.vertices, original.faces, seed=0)
        cv, cf = attacks.apply(spec, original.vertices, original.faces, seed=0)
        for window in windows:  # the attack once, read with each window
            detector = resample.DetectorOptions(noise_window=window)
            report = meshmark.detect((v, f), original, args.key, record=marked.record, detector=detector)
            control = meshmark.detect((cv, cf), original, args.key, record=marked.record, detector=detector)
            shares = ", ".join(f"{k} {v:.2f}" for k, v in (report.evidence.get("smoothing_cancelled") or {}).items())
            idea = f"{args.idea} {window}" if args.idea in ("adaptive", "irls") else args.idea
            print(f"| {idea} | {args.mesh} | `{spec}` | {report.ber:.3f} | {report.p_false_positive:.1e} | "
                  f"{report.detected} | {control.detected} | {shares} |", flush=True)

if __name__ == "__main__":
    main()
