"""Attacks the detector does not model: affine maps, MeshLab's smoothing filters, function-space
re-extraction (FuncEvade), each with its own measured distortion.

Run: python benchmarks/unmodelled_attacks.py [--meshes bunny,horse,venus_head] [--groups affine,smoothing,function]
     [--trials 1] [--csv out.csv] [--level 3] [--sections 50] [--fit-regions 8]

Every mesh is watermarked once per trial at MRMS 1e-4 (additive, 64 bits above 12,000 vertices,
else 16; key "unmodelled trial T"), then each attack runs on the watermarked copy (seed T) and
on the unmarked original (the control, which must never be detected). Per row: the attack's own
MRMS (attacked copy against the watermarked copy, as a fraction of the diagonal, Metro-style
sampling, ``meshmark.metrics.mrms``; for affine maps, of the copy as the detector registered it
back, so what the map adds to noise or simplification), BER (of the bits read with the sign undone when the
copy is detected inverted), log10 of the false-positive probability, the verdict at 1e-6, the polarity of a
detected copy, the registration model the detector chose, and whether the control was detected.
Rows go to ``--csv`` as they finish (a rerun skips rows already there) and the Markdown table
is printed at the end. ``--level`` and ``--sections`` set the scheme's analysis level and section
count (default: the scheme's own); each row records the ones used, and the group ``kept`` holds
the benchmark attacks a change of them must keep reading (the targets' attacks and others).
``--fit-regions`` turns on the vertex fit's local coefficients (``DetectorOptions.fit_regions``).
"""
from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import numpy as np

import meshmark
from meshmark import api, attacks, io, metrics, resample

GROUPS = {
    # Wang et al.'s Laplacian (lambda 0.1, the detector's own uniform operator, so modelled) beside
    # the operators the detector does not model.
    "affine": [
        "affine:singular_values=1,1.05,0.95,translation=0,0,0",
        "affine",
        "affine:singular_values=0.7,1.4,1",
        "affine:singular_values=1.4,0.7,0.7,reflect=true",
        "affine+noise:0.003",
        "affine:singular_values=0.7,1.4,1+noise:0.003",
        "affine+simplify:0.5",
        "affine:singular_values=0.7,1.4,1+simplify:0.5",
    ],
    "smoothing": [
        "smooth:iterations=5,lam=0.1", "smooth:iterations=10,lam=0.1", "smooth:iterations=30,lam=0.1",
        "smooth:iterations=50,lam=0.1",
        "meshlab_laplacian:3", "meshlab_laplacian:10", "meshlab_laplacian:10,cotangent=false",
        "meshlab_taubin:10", "meshlab_twostep:1", "meshlab_twostep:3",
    ],
    "function": [
        "isosurface:64", "isosurface:128", "isosurface:256",
        "poisson:depth=8", "poisson:depth=9", "poisson:depth=10",
    ],
    # Two-step smoothing beside MeshLab's defaults, which the two-step columns model: other settings,
    # and the faces (and vertices) shuffled before the filter.
    "twostep-variants": ["meshlab_twostep:iterations=1,normal_threshold=30,normal_steps=10,fit_steps=10",
                         "meshlab_twostep:iterations=3,normal_threshold=90,normal_steps=5,fit_steps=40",
                         "reorder+meshlab_twostep:1", "reorder+meshlab_twostep:3"],
    # Bilateral mesh denoising (Fleishman et al. 2003, this package's own implementation: nothing the
    # detector fits), from light to strong.
    "bilateral": ["bilateral:iterations=1", "bilateral", "bilateral:iterations=10", "bilateral:iterations=3,radius=2"],
    # More of MeshLab's smoothers (none of them modelled by the fit's columns), each at MeshLab's
    # defaults and at a stronger setting (the scale-dependent Laplacian also at a tenth of its
    # default step: its defaults move bunny's vertices by 5 % of the diagonal), and the two
    # two-step settings beside MeshLab's defaults.
    "smoothing-wide": ["meshlab_hc_laplacian", "meshlab_hc_laplacian:10",
                       "meshlab_scale_laplacian", "meshlab_scale_laplacian:10",
                       "meshlab_scale_laplacian:iterations=3,delta=0.001",
                       "meshlab_surface_preserving", "meshlab_surface_preserving:iterations=5,angle=5",
                       "meshlab_depth", "meshlab_depth:10",
                       "meshlab_twostep:iterations=1,normal_threshold=30,normal_steps=10,fit_steps=10",
                       "meshlab_twostep:iterations=3,normal_threshold=90,normal_steps=5,fit_steps=40"],
    # Issue 15's smoothing target: the MeshLab rows the detector does not model.
    "issue15": ["meshlab_laplacian:10", "meshlab_twostep:1", "meshlab_twostep:3"],
    # The kept group's rows whose copies keep the connectivity and are fitted on the vertices (the only
    # ones a change of the vertex fit's family can move; the other rows never reach it).
    "kept-fitted": ["smooth:iterations=50,lam=0.03", "taubin:iterations=10"],
    # MeshLab's isotropic remeshing at 0.5 % of the diagonal: about 5 minutes per row on bunny.
    "remesh": ["remesh:0.005"],
    # What a coarser level or other sections must keep reading: the targets (docs/results.md,
    # "The targets"), the benchmark's noise, simplification and crop, and the modelled smoothings.
    "kept": [
        "noise:amplitude=0.003,relative_to=mean", "noise:amplitude=0.005,relative_to=mean",
        "simplify:ratio=0.5", "simplify:ratio=0.7", "crop:ratio=0.3", "crop:ratio=0.7",
        "crop:ratio=0.7+noise:amplitude=0.003,relative_to=max", "quantize:bits=8",
        "subdivide:method=loop", "smooth:iterations=50,lam=0.03", "taubin:iterations=10",
        "similarity+reorder",
    ],
}
FIELDS = ["mesh", "bits", "level", "sections", "trial", "attack", "attack_mrms", "ber", "correlation", "log10_p",
          "detected", "polarity", "model", "control_log10_p", "control_detected", "slots", "seconds"]


def log10(p):
    return -300.0 if p <= 0 else max(-300.0, math.log10(p))


def run(meshes, groups, trials, csv_path, mesh_dir, settings, detector=None):
    done = set()
    if csv_path.exists():
        with csv_path.open() as handle:
            done = {(r["mesh"], r["trial"], r["attack"]) for r in csv.DictReader(handle)}
            # One setting per CSV: rows of another level or section count would be mixed into the table;
            # and a CSV of an older version of this script has other columns.
            handle.seek(0)
            reader = csv.DictReader(handle)
            if reader.fieldnames and reader.fieldnames != FIELDS:
                raise SystemExit(f"{csv_path} has the columns of another version of this script; give another --csv")
            for r in reader:
                if any(str(settings.get(k, r.get(k))) != str(r.get(k)) for k in ("level", "sections")):
                    raise SystemExit(f"{csv_path} holds rows of level {r.get('level')}, sections {r.get('sections')}; "
                                     f"give another --csv")
    new = not csv_path.exists()
    with csv_path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, FIELDS)
        if new:
            writer.writeheader()
        for name in meshes:
            path = next(Path(mesh_dir).glob(f"{name}.*"))
            original = io.load_mesh(path)
            bits = 64 if len(original.vertices) > 12_000 else 16
            for trial in range(trials):
                specs = [s for g in groups for s in GROUPS[g] if (name, str(trial), s) not in done]
                if not specs:
                    continue
                key = f"unmodelled trial {trial}"
                marked = api.embed_within_mrms(original, key, 1e-4, bits=bits, **settings)
                params = marked.record["params"] if "params" in marked.record else {}
                for spec in specs:
                    started = time.perf_counter()
                    try:
                        v, f = attacks.apply(spec, marked.vertices, original.faces, seed=trial)
                        report = meshmark.detect((v, f), original, key, record=marked.record, detector=detector)
                        cv, cf = attacks.apply(spec, original.vertices, original.faces, seed=trial)
                        control = meshmark.detect((cv, cf), original, key, record=marked.record, detector=detector)
                    except Exception as error:  # a failing attack is a row, not a crash
                        print(f"{name} {spec}: {type(error).__name__}: {error}", flush=True)
                        continue
                    try:
                        # A map moves the copy away as a whole; its distortion is what is
                        # left after the detector's registration undid it.
                        attack_mrms = metrics.mrms(marked.vertices, original.faces,
                                                   *(report.registered_suspect if spec.startswith(("affine", "similarity"))
                                                     else (v, f)))
                    except metrics.Unmeasurable:  # a filter that wrecked the mesh: the row still counts
                        attack_mrms = float("nan")
                    row = {"mesh": name, "bits": bits, "level": params.get("level", ""),
                           "sections": params.get("sections", ""), "trial": trial, "attack": spec,
                           "attack_mrms": attack_mrms,
                           "ber": report.ber, "correlation": report.correlation,
                           "log10_p": log10(report.p_false_positive),
                           "detected": report.detected, "polarity": report.polarity or "",
                           "model": report.registration.get("model", "similarity"),
                           "control_log10_p": log10(control.p_false_positive), "control_detected": control.detected,
                           "slots": marked.info.get("slots", ""), "seconds": time.perf_counter() - started}
                    writer.writerow(row)
                    handle.flush()
                    print(f"{name:11s} {spec:50s} mrms {row['attack_mrms']:.2e} ber {row['ber']:.3f} "
                          f"log10p {row['log10_p']:7.1f} {row['polarity'] or '-':8s} {row['model']:10s} control {row['control_detected']} "
                          f"{row['seconds']:.0f} s", flush=True)


def table(csv_path, meshes, groups):
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    specs = [s for g in groups for s in GROUPS[g]]
    print("\n| attack | mesh | attack MRMS | BER | log10 p | detected at 1e-6 | read inverted | registration | "
          "controls detected |")
    print("|---|---|---:|---:|---:|---:|---:|---|---:|")
    for spec in specs:
        for name in meshes:
            chunk = [r for r in rows if r["attack"] == spec and r["mesh"] == name]
            if not chunk:
                continue
            mean = lambda key: float(np.mean([float(r[key]) for r in chunk]))  # noqa: E731
            detected = sum(r["detected"] == "True" for r in chunk)
            controls = sum(r["control_detected"] == "True" for r in chunk)
            inverted = sum(r.get("polarity") == "inverted" for r in chunk)
            models = "/".join(sorted({r["model"] for r in chunk}))
            print(f"| `{spec}` | {name} ({chunk[0]['bits']} b) | {mean('attack_mrms'):.1e} | {mean('ber'):.3f} | "
                  f"{mean('log10_p'):.0f} | {detected}/{len(chunk)} | {inverted}/{len(chunk)} | {models} | "
                  f"{controls}/{len(chunk)} |")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default="bunny,horse,venus_head")
    parser.add_argument("--groups", default="affine,smoothing,function")  # and remesh
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--csv", default="bench-out/unmodelled.csv")
    parser.add_argument("--mesh-dir", default=str(Path(__file__).resolve().parents[2] / "shared" / "meshes"))
    parser.add_argument("--table-only", action="store_true")
    parser.add_argument("--level", type=int, help="the scheme's analysis level (default: its own)")
    parser.add_argument("--sections", type=int, help="the scheme's section count (default: its own)")
    parser.add_argument("--fit-regions", type=int, default=0,
                        help="the vertex fit's local coefficients (DetectorOptions.fit_regions; default 0, off)")
    args = parser.parse_args(argv)
    settings = {k: v for k, v in (("level", args.level), ("sections", args.sections)) if v is not None}
    meshes, groups = args.meshes.split(","), args.groups.split(",")
    csv_path = Path(args.csv)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    print(f"`python benchmarks/unmodelled_attacks.py --meshes {args.meshes} --groups {args.groups} "
          f"--trials {args.trials}" + "".join(f" --{k} {v}" for k, v in settings.items())
          + (f" --fit-regions {args.fit_regions}" if args.fit_regions else "") + "`\n")
    detector = resample.DetectorOptions(fit_regions=args.fit_regions) if args.fit_regions else None
    if not args.table_only:
        run(meshes, groups, args.trials, csv_path, args.mesh_dir, settings, detector)
    table(csv_path, meshes, groups)


if __name__ == "__main__":
    main()
