"""How much of the mark an unmodelled smoother leaves in the level-L details, and under how much
residual, as the analysis level and the section count change (issue 15: "make the mark live where
smoothing cannot reach").

Run: python benchmarks/level_retention.py --mesh bunny --settings 3x50,5x50,6x100,7x50
     [--attacks "meshlab_laplacian:10;meshlab_twostep:1;meshlab_twostep:3"] [--key "unmodelled trial 0"]

A setting ``LxS`` is level L over S sections. Per setting the mesh is marked at MRMS 1e-4
(additive, 64 bits above 12,000 vertices, else 16, as ``unmodelled_attacks.py``); each attack runs
on the marked copy and on the unmarked original (seed 0), and both are resampled by the detector
(its smoothing fits included), without and with the slot weights (``noise_window`` 0 and 16).
``D_m`` and ``D_c`` are the two copies' level-L details and ``E`` the embedded change of them.
Printed per attack:

- ``keep``: ``<D_m - D_c, E> / <E, E>``, the share of the embedded mark left (the smoother is
  nearly linear, so ``D_m - D_c`` is what it left of the mark);
- ``resid``: RMS of ``D_c`` over RMS of ``E``, what the fit leaves of the original's own change,
  relative to the mark;
- ``z``: ``<D_m, sign E> / |D_m|``, the self-normalised sum of all slots with the known signs (the
  detector's slot statistic with equal weights; 1e-6 needs about 5.4: the verdict takes twice
  the smaller of the bit and slot p-values, the slot one exp(-z^2 / 2) by Hoeffding).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from meshmark import api, attacks, io, payload, schemes
from meshmark.keys import as_key
from meshmark.modulation import pattern
from meshmark.resample import DetectorOptions, resample


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default="bunny")
    parser.add_argument("--settings", default="3x50,5x50,6x100,7x50")
    parser.add_argument("--attacks", default="meshlab_laplacian:10;meshlab_twostep:1;meshlab_twostep:3")
    parser.add_argument("--key", default="unmodelled trial 0")
    parser.add_argument("--mesh-dir", default=str(Path(__file__).resolve().parents[2] / "shared" / "meshes"))
    args = parser.parse_args(argv)
    original = io.load_mesh(next(Path(args.mesh_dir).glob(f"{args.mesh}.*")))
    bits = 64 if len(original.vertices) > 12_000 else 16
    key = as_key(args.key)
    scheme = schemes.get("bnbw")
    specs = [s.strip() for s in args.attacks.split(";") if s.strip()]
    controls = {spec: attacks.apply(spec, original.vertices, original.faces, seed=0) for spec in specs}
    print(f"`python benchmarks/level_retention.py --mesh {args.mesh} --settings {args.settings} "
          f"--attacks \"{args.attacks}\"`\n")
    print("| mesh | level x sections | slots | attack | keep | resid / mark | z | keep, weighted | "
          "resid, weighted | z, weighted |")
    print("|---|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for setting in args.settings.split(","):
        level, sections = (int(x) for x in setting.split("x"))
        try:
            marked = api.embed_within_mrms(original, key, 1e-4, bits=bits, level=level, sections=sections)
        except Exception as error:  # too few slots for the payload is a row, not a crash
            print(f"| {args.mesh} | {setting} | | {type(error).__name__}: {error} | | | | | | |", flush=True)
            continue
        params = marked.record["params"]
        layout = scheme.prepare_original(original.vertices, original.faces, params)
        embedded = params["scale"] * pattern(layout, key, payload.key_bits(key, bits).bits, "additive")
        signs = np.sign(embedded)
        for spec in specs:
            v, f = attacks.apply(spec, marked.vertices, original.faces, seed=0)
            cells = []
            for window in (0, 16):
                options = DetectorOptions(noise_window=window)
                dm = resample(v, f, layout, params["peak"], options).details
                dc = resample(*controls[spec], layout, params["peak"], options).details
                keep = float((dm - dc) @ embedded / (embedded @ embedded))
                resid = float(np.sqrt(np.mean(dc**2)) / np.sqrt(np.mean(embedded**2)))
                z = float(dm @ signs / np.sqrt(np.sum(dm**2)))
                cells += [f"{keep:.3f}", f"{resid:.2f}", f"{z:.2f}"]
            print(f"| {args.mesh} | {setting} | {layout.n_slots} | `{spec}` | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
