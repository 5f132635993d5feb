"""Where a smoother's inverted reading comes from (issue 15: venus_head after MeshLab's cotangent
Laplacian x10 reads the mark with the wrong sign): the smoother, the detector's fits, or the
analysis.

Run: python benchmarks/inversion_probe.py [--mesh venus_head] [--attack meshlab_laplacian:10]
     [--key "unmodelled trial 0"] [--steps 10]

The mesh is marked at MRMS 1e-4 (additive, 64 bits above 12,000 vertices, else 16, as
``unmodelled_attacks.py``). ``E`` is the embedded change of the level-L details and ``e`` its
per-vertex norm change. Each row is one way of reading "what the smoother left of the mark", the
difference between the smoothed marked copy and the smoothed original (same attack, same seed),
as a per-vertex norm change ``d`` (the vertex change's component along the original's ray) or
directly as details ``D``; printed:

- ``keep (vertices)``: ``<d, e> / <e, e>``, the share of the mark left per vertex, before any
  wavelet analysis;
- ``keep (details)``: ``<A d, E> / <E, E>`` (``A`` the level-L analysis), or ``<D, E> / <E, E>``
  for the rows read by the detector's resampling.

Rows: the attack itself read exactly on the vertices; the same read by the detector's
resampling without fits, with the smoothing fit on the vertices only, and in full (fits and
slot weights); and the smoother rebuilt with the package's own clipped cotangent operator ``P``
(``smoothing.cotangent``), ``x <- P(x) x`` for ``--steps`` steps with ``P`` made again from the
current vertices at every step, then with ``P`` frozen at the original's (the smoother's
linear part alone), and frozen at the marked copy's.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from meshmark import api, attacks, io, payload, schemes
from meshmark.keys import as_key
from meshmark.modulation import pattern
from meshmark.resample import DetectorOptions, resample
from meshmark.smoothing import cancel_smoothing, cotangent, first_step, lazy_walks
from meshmark.synthesis import norm_change


def radial(layout, change):
    """Per-vertex norm change of a vertex change as the rays read it, to first order: the
    surface's move along the normal over the ray's cosine with it, ``(d . n) / (ray . n)`` (a
    move within the surface changes nothing the rays see)."""
    normals = layout.vertex_normals.T
    along = np.einsum("ij,ij->i", layout.rays, normals)
    return np.einsum("ij,ij->i", change, normals) / np.where(np.abs(along) > 1e-3, along, np.inf)


def projected(layout, change):
    """The vertex change's component along the original's ray (what the vertex itself moved
    radially, sliding within the surface included)."""
    return np.einsum("ij,ij->i", change, layout.rays)


def own_cotangent(vertices, faces, steps, frozen=None):
    """``steps`` full steps of the clipped cotangent average, the operator made from ``frozen``
    (fixed) or from the current vertices at every step."""
    x = vertices.copy()
    walk = cotangent(frozen, faces) if frozen is not None else None
    for _ in range(steps):
        x = (walk if walk is not None else cotangent(x, faces)) @ x
    return x


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default="venus_head")
    parser.add_argument("--attack", default="meshlab_laplacian:10")
    parser.add_argument("--key", default="unmodelled trial 0")
    parser.add_argument("--steps", type=int, default=10, help="steps of the package's own cotangent smoother")
    parser.add_argument("--mesh-dir", default=str(Path(__file__).resolve().parents[2] / "shared" / "meshes"))
    args = parser.parse_args(argv)
    original = io.load_mesh(next(Path(args.mesh_dir).glob(f"{args.mesh}.*")))
    bits = 64 if len(original.vertices) > 12_000 else 16
    key = as_key(args.key)
    marked = api.embed_within_mrms(original, key, 1e-4, bits=bits)
    params = marked.record["params"]
    scheme = schemes.get("bnbw")
    layout = scheme.prepare_original(original.vertices, original.faces, params)
    if layout.n != len(original.vertices) or len(marked.vertices) != layout.n:
        raise SystemExit(f"{args.mesh}: the layout's vertices are not the file's (welded); this probe needs them equal")
    o, m, faces = layout.vertices, marked.vertices, layout.faces
    E = params["scale"] * pattern(layout, key, payload.key_bits(key, bits).bits, "additive")
    e = norm_change(layout, E)
    used = np.zeros(layout.n, dtype=bool)
    used[np.unique(faces)] = True

    def keeps(d=None, D=None):
        kv = "" if d is None else f"{float(d[used] @ e[used] / (e[used] @ e[used])):.3f}"
        D = layout.details(d) if D is None else D
        return kv, f"{float(D @ E / (E @ E)):.3f}"

    print(f"`python benchmarks/inversion_probe.py --mesh {args.mesh} --attack {args.attack} --key \"{args.key}\"`\n")
    print(f"{args.mesh}: {layout.n} vertices, {layout.n_slots} slots, {bits} bits, mark RMS "
          f"{np.sqrt(np.mean(e**2)) / layout.diagonal:.2e} of the diagonal\n")
    print("| reading of (smoothed marked - smoothed original) | keep (vertices) | keep (details) |")
    print("|---|---:|---:|")
    print("| the mark itself, unsmoothed | %s | %s |" % keeps(radial(layout, m - o)))
    sm, _ = attacks.apply(args.attack, m, faces, seed=0)
    so, _ = attacks.apply(args.attack, o, faces, seed=0)
    print(f"| `{args.attack}`, vertex moves projected on the rays | %s | %s |" % keeps(projected(layout, sm - so)))
    print(f"| `{args.attack}`, exact on the vertices, along the rays to first order | %s | %s |" % keeps(radial(layout, sm - so)))
    walks, step = lazy_walks(o, faces), first_step(o, faces)
    for reweight in (False, True):
        fm = cancel_smoothing(sm, o, faces, walks=walks, step=step, reweight=reweight)
        fo = cancel_smoothing(so, o, faces, walks=walks, step=step, reweight=reweight)
        label = "reweighted" if reweight else "unweighted"
        print(f"| the detector's vertex fit ({label}) of the marked copy minus that of the original, along the rays "
              f"| %s | %s |" % keeps(radial(layout, (sm - fm.vertices) - (so - fo.vertices))))
        print(f"| what that fit leaves, along the rays | %s | %s |" % keeps(radial(layout, fm.vertices - fo.vertices)))
    for label, options in (("no fits, no slot weights", DetectorOptions(cancel_on_vertices=False, cancel_along_rays=False, noise_window=0)),
                           ("vertex fit only", DetectorOptions(cancel_along_rays=False, noise_window=0)),
                           ("fits, no slot weights", DetectorOptions(noise_window=0)),
                           ("full detector (fits and slot weights)", DetectorOptions())):
        dm = resample(sm, faces, layout, params["peak"], options)
        dc = resample(so, faces, layout, params["peak"], options)
        print(f"| `{args.attack}`, detector's resampling, {label} | | %s |" % keeps(D=dm.details - dc.details)[1])
    for label, frozen in (("made again every step", None), ("frozen at the original", o), ("frozen at the marked copy", m)):
        d = radial(layout, own_cotangent(m, faces, args.steps, frozen) - own_cotangent(o, faces, args.steps, frozen))
        print(f"| own clipped cotangent x{args.steps}, operator {label} | %s | %s |" % keeps(d))


if __name__ == "__main__":
    main()
