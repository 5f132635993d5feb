"""How strong a smoothing each smoother may be before the detector stops reading the mark.

Run: python benchmarks/smoothing_reach.py [--meshes bunny,horse,venus_head] [--operators all]
     [--csv bench-out/reach.csv] [--table-only]

A watermark that survives only the smoothers its detector models is not robust to smoothing;
one that survives every smoother up to some strength is, up to that strength. For each smoother
(a ladder of specs from light to strong, :data:`LADDERS`) and mesh, the mesh is watermarked at
MRMS 1e-4 (additive, 64 bits above 12,000 vertices, else 16; key "reach"), each rung's attack
runs on the watermarked copy (seed 0) and on the unmarked original (the control), and both are
detected at the false-alarm rate 1e-6. A ladder stops at its first missed rung. The attack's
strength is its own MRMS (attacked copy against the watermarked copy, as a fraction of the
diagonal, ``meshmark.metrics.mrms``), so rungs of different smoothers compare.

The table gives, per smoother and mesh, the strongest rung read and the first rung missed with
their MRMS, BER and log10 p; the summary gives, per mesh, the smallest of the "first missed"
MRMS over the smoothers the detector does not model (:data:`MODELLED` says which it does): the
strength up to which no smoother of the list defeated it.
"""
from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import meshmark
from meshmark import api, attacks, io, metrics

# Light to strong; twostep-N is MeshLab's two-step smoothing at a normal threshold of N degrees
# (60: its defaults, 20 normal and 20 fit steps; 30: 10 + 10; 90: 5 + 40). MeshLab's filters run through pymeshlab; `bilateral` is this package's own
# numpy version of Fleishman et al. (2003); `wang` is Wang et al.'s Laplacian (lambda 0.1).
LADDERS = {
    "wang": ["smooth:iterations=10,lam=0.1", "smooth:iterations=30,lam=0.1", "smooth:iterations=50,lam=0.1",
               "smooth:iterations=100,lam=0.1", "smooth:iterations=200,lam=0.1"],
    "meshlab-taubin": ["meshlab_taubin:10", "meshlab_taubin:30", "meshlab_taubin:100"],
    "meshlab-cotangent": ["meshlab_laplacian:3", "meshlab_laplacian:10", "meshlab_laplacian:20",
                                      "meshlab_laplacian:40"],
    "meshlab-uniform": ["meshlab_laplacian:3,cotangent=false", "meshlab_laplacian:10,cotangent=false",
                                    "meshlab_laplacian:20,cotangent=false", "meshlab_laplacian:40,cotangent=false"],
    "twostep-60": ["meshlab_twostep:1", "meshlab_twostep:3", "meshlab_twostep:6",
                                              "meshlab_twostep:10"],
    "twostep-30": [
        f"meshlab_twostep:iterations={k},normal_threshold=30,normal_steps=10,fit_steps=10" for k in (1, 3, 6)],
    "twostep-90": [
        f"meshlab_twostep:iterations={k},normal_threshold=90,normal_steps=5,fit_steps=40" for k in (1, 2, 3)],
    "reorder-twostep": ["reorder+meshlab_twostep:1", "reorder+meshlab_twostep:3",
                                  "reorder+meshlab_twostep:6"],
    "meshlab-hc": ["meshlab_hc_laplacian", "meshlab_hc_laplacian:3", "meshlab_hc_laplacian:10",
                   "meshlab_hc_laplacian:30"],
    "meshlab-scale": [f"meshlab_scale_laplacian:iterations={k},delta={d}"
                      for k, d in ((1, 0.0001), (3, 0.0001), (1, 0.0003), (3, 0.0003))],
    "meshlab-surface-preserving": ["meshlab_surface_preserving:iterations=5,angle=5",
                                   "meshlab_surface_preserving:iterations=10,angle=10",
                                   "meshlab_surface_preserving:iterations=10,angle=30"],
    "meshlab-depth": ["meshlab_depth:1", "meshlab_depth", "meshlab_depth:10"],
    "bilateral": ["bilateral:iterations=1", "bilateral:iterations=2", "bilateral:iterations=3",
                  "bilateral:iterations=5", "bilateral:iterations=10"],
}
# The ladders whose operator the detector fits (docs/scheme.md, "Which operators the detector
# models"): the uniform and cotangent walks' polynomials, the remade cotangent Laplacian and
# the two-step smoother at MeshLab's defaults in the original's face order.
MODELLED = {"wang", "meshlab-taubin", "meshlab-cotangent", "meshlab-uniform", "twostep-60"}
FIELDS = ["operator", "mesh", "bits", "rung", "attack", "attack_mrms", "ber", "log10_p", "detected",
          "control_log10_p", "control_detected", "seconds"]
KEY = "reach"


def log10(p):
    return -300.0 if p <= 0 else max(-300.0, math.log10(p))


def run(meshes, operators, csv_path, mesh_dir):
    done = {}
    if csv_path.exists():
        with csv_path.open() as handle:
            for r in csv.DictReader(handle):
                done[(r["operator"], r["mesh"], r["attack"])] = r
    new = not csv_path.exists()
    with csv_path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, FIELDS)
        if new:
            writer.writeheader()
        for name in meshes:
            original = io.load_mesh(next(Path(mesh_dir).glob(f"{name}.*")))
            bits = 64 if len(original.vertices) > 12_000 else 16
            marked = None
            for operator in operators:
                for rung, spec in enumerate(LADDERS[operator]):
                    row = done.get((operator, name, spec))
                    if row is None:
                        if marked is None:
                            marked = api.embed_within_mrms(original, KEY, 1e-4, bits=bits)
                        started = time.perf_counter()
                        v, f = attacks.apply(spec, marked.vertices, original.faces, seed=0)
                        report = meshmark.detect((v, f), original, KEY, record=marked.record)
                        cv, cf = attacks.apply(spec, original.vertices, original.faces, seed=0)
                        control = meshmark.detect((cv, cf), original, KEY, record=marked.record)
                        row = {"operator": operator, "mesh": name, "bits": bits, "rung": rung, "attack": spec,
                               "attack_mrms": metrics.mrms(marked.vertices, original.faces, v, f), "ber": report.ber,
                               "log10_p": log10(report.p_false_positive), "detected": report.detected,
                               "control_log10_p": log10(control.p_false_positive),
                               "control_detected": control.detected, "seconds": time.perf_counter() - started}
                        writer.writerow(row)
                        handle.flush()
                        print(f"{name:11s} {spec:72s} mrms {row['attack_mrms']:.2e} ber {row['ber']:.3f} "
                              f"log10p {row['log10_p']:7.1f} control {row['control_detected']} "
                              f"{row['seconds']:.0f} s", flush=True)
                    if str(row["detected"]) != "True":
                        break  # the ladder's first miss: stronger rungs are not run


def table(csv_path, meshes, operators):
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    print("\n| smoother | modelled | mesh | strongest read: attack | MRMS | BER | log10 p | first missed: attack | "
          "MRMS | BER | controls detected |")
    print("|---|---|---|---|---:|---:|---:|---|---:|---:|---:|")
    reach = {}
    for operator in operators:
        for name in meshes:
            ladder = sorted((r for r in rows if r["operator"] == operator and r["mesh"] == name),
                            key=lambda r: int(r["rung"]))
            if not ladder:
                continue
            read = [r for r in ladder if r["detected"] == "True"]
            missed = next((r for r in ladder if r["detected"] != "True"), None)
            controls = sum(r["control_detected"] == "True" for r in ladder)
            best = read[-1] if read else None
            cells = ([f"`{best['attack']}`", f"{float(best['attack_mrms']):.1e}", f"{float(best['ber']):.3f}",
                      f"{float(best['log10_p']):.0f}"] if best else ["none", "", "", ""])
            cells += ([f"`{missed['attack']}`", f"{float(missed['attack_mrms']):.1e}", f"{float(missed['ber']):.3f}"]
                      if missed else ["none (all read)", "", ""])
            print(f"| {operator} | {'yes' if operator in MODELLED else 'no'} | {name} ({ladder[0]['bits']} b) | "
                  + " | ".join(cells) + f" | {controls}/{len(ladder)} |")
            if operator not in MODELLED and missed:
                reach.setdefault(name, []).append((float(missed["attack_mrms"]), operator))
    print("\n| mesh | weakest missed rung of a smoother the detector does not model: MRMS | smoother |")
    print("|---|---:|---|")
    for name in meshes:
        if name in reach:
            mrms, operator = min(reach[name])
            print(f"| {name} | {mrms:.1e} | {operator} |")
        else:
            print(f"| {name} | none missed | |")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default="bunny,horse,venus_head")
    parser.add_argument("--operators", default="all", help="comma-separated keys of LADDERS, or all")
    parser.add_argument("--csv", default="bench-out/reach.csv")
    parser.add_argument("--mesh-dir", default=str(Path(__file__).resolve().parents[2] / "shared" / "meshes"))
    parser.add_argument("--table-only", action="store_true")
    args = parser.parse_args(argv)
    operators = list(LADDERS) if args.operators == "all" else args.operators.split(",")
    unknown = [o for o in operators if o not in LADDERS]
    if unknown:
        raise SystemExit(f"unknown operator(s) {', '.join(unknown)}; known: {', '.join(LADDERS)}")
    meshes = args.meshes.split(",")
    csv_path = Path(args.csv)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    print(f"`python benchmarks/smoothing_reach.py --meshes {args.meshes} --operators {args.operators}`\n")
    if not args.table_only:
        run(meshes, operators, csv_path, args.mesh_dir)
    table(csv_path, meshes, operators)


if __name__ == "__main__":
    main()
