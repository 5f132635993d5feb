"""What a richer fitted family buys against MeshLab's smoothers, read in the level-L details
(issue 15): the share of the mark left, the residual the fit leaves, and the slot statistic.

Run: python benchmarks/template_retention.py --mesh bunny.obj [--mesh-dir /work/shared/meshes]
     [--attacks "meshlab_laplacian:10;meshlab_twostep:1"] [--variants "walks;shipped;twostep;oracle;oracleperm"]
     [--key "unmodelled trial 0"]

The mesh is marked at MRMS 1e-4 (additive, 64 bits above 12,000 vertices, else 16, as
``unmodelled_attacks.py``); each attack runs on the marked copy and on the unmarked original
(seed 0), both are resampled by the detector (``resample.resample``, slot weights as shipped) with
the vertex fit's family set by the variant:

- ``walks``: the lazy walks' powers only (the detector before ``remade_cotangent_changes``);
- ``cotangent``: the walks and the remade cotangent columns (the detector before
  ``two_step_changes``);
- ``shipped``: the detector as it is;
- ``twostep``: shipped, plus the changes of the detector's own normal-based two-step smoother
  (``smoothing_ideas.two_step``, thresholds 45, 60, 75 degrees, 1 to 4 outer steps; on the
  vertices and along the rays);
- ``oracle``: shipped, plus the attack itself applied to the original (the control) as one more
  column: not a detector (it knows the attacker's operator and code), the ceiling of any
  family that models the attack;
- ``oracleperm``: the same, but the attack run on the original with its faces in another order
  (MeshLab's own code, the same parameters).

Per row: ``keep`` = ``<D_m - D_c, E> / <E, E>``, ``resid`` = RMS(D_c) / RMS(E), ``z`` =
``<D_m, sign E> / |D_m|`` and the control's ``z`` (``D_m``, ``D_c`` the marked and unmarked copies'
level-L details, ``E`` the embedded change of them; 1e-6 needs ``|z|`` >= 5.51), and the share of
the change each fit explained.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import smoothing_ideas  # noqa: E402

from meshmark import api, attacks, io, payload, resample, schemes, smoothing  # noqa: E402
from meshmark.keys import as_key  # noqa: E402
from meshmark.modulation import pattern  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default="bunny.obj")
    parser.add_argument("--mesh-dir", default="/work/shared/meshes")
    parser.add_argument("--attacks", default="meshlab_laplacian:10;meshlab_twostep:1")
    parser.add_argument("--variants", default="walks;shipped;twostep;oracle;oracleperm")
    parser.add_argument("--key", default="unmodelled trial 0")
    args = parser.parse_args(argv)
    original = io.load_mesh(Path(args.mesh_dir) / args.mesh)
    bits = 64 if len(original.vertices) > 12_000 else 16
    key = as_key(args.key)
    marked = api.embed_within_mrms(original, key, 1e-4, bits=bits)
    params = marked.record["params"]
    layout = schemes.get("bnbw").prepare_original(original.vertices, original.faces, params)
    embedded = params["scale"] * pattern(layout, key, payload.key_bits(key, bits).bits, "additive")
    signs = np.sign(embedded)
    vertices, faces = np.asarray(original.vertices, dtype=float), np.asarray(original.faces)
    order = np.random.default_rng(1).permutation(len(faces))
    shipped_remade, shipped_two_step = resample._layout_remade, resample._layout_two_step
    print(f"`python benchmarks/template_retention.py --mesh {args.mesh} --attacks \"{args.attacks}\" "
          f"--variants \"{args.variants}\"`\n")
    print("| mesh | attack | variant | keep | resid / mark | z | control z | explained (marked) | explained (control) |")
    print("|---|---|---|---:|---:|---:|---:|---|---|")
    for spec in args.attacks.split(";"):
        v, f = attacks.apply(spec, marked.vertices, original.faces, seed=0)
        cv, cf = attacks.apply(spec, original.vertices, original.faces, seed=0)
        for variant in args.variants.split(";"):
            resample.cancel_smoothing, resample.cancel_along_rays, smoothing._smoothing_columns = smoothing_ideas._SHIPPED
            resample._layout_remade = (lambda layout: []) if variant == "walks" else shipped_remade
            resample._layout_two_step = (lambda layout: []) if variant in ("walks", "cotangent") else shipped_two_step
            if variant == "twostep":
                smoothing_ideas.use_twostep()
            elif variant == "oracle":
                smoothing_ideas.use_templates(lambda o, fa, cv=cv: [cv - vertices])
            elif variant == "oracleperm":
                permuted = attacks.apply(spec, vertices, faces[order], seed=0)[0]
                smoothing_ideas.use_templates(lambda o, fa, permuted=permuted: [permuted - vertices])
            started = time.perf_counter()
            read = resample.resample(v, f, layout, params["peak"], resample.DetectorOptions())
            control = resample.resample(cv, cf, layout, params["peak"], resample.DetectorOptions())
            dm, dc = read.details, control.details
            keep = float((dm - dc) @ embedded / (embedded @ embedded))
            resid = float(np.sqrt(np.mean(dc**2)) / np.sqrt(np.mean(embedded**2)))
            z = float(dm @ signs / np.sqrt(np.sum(dm**2)))
            zc = float(dc @ signs / np.sqrt(np.sum(dc**2)))
            shares = lambda c: ", ".join(f"{k} {x:.2f}" for k, x in c.items())  # noqa: E731
            print(f"| {args.mesh} | `{spec}` | {variant} | {keep:.3f} | {resid:.2f} | {z:.2f} | {zc:.2f} | "
                  f"{shares(read.cancelled)} | {shares(control.cancelled)} |", flush=True)
            del started
    resample._layout_remade, resample._layout_two_step = shipped_remade, shipped_two_step


if __name__ == "__main__":
    main()
