"""Thin, flat, strongly anisotropic and symmetric parts: is the mark readable, or refused?

Run: python benchmarks/thin_parts.py [--trials 3]

The layout moves vertices along rays from the surface centroid. On a plate or a rod most of
that ray lies in the surface, where a displacement is invisible to the distance-based
distortion measures and to the rays that read it back. For each generated part (plates of
thickness 10 % down to 10^-6 of their width, rods of aspect 10 to 1,000, a curved open sheet,
a plane) the part is watermarked at the default strength and saved (which reads the mark back
from the bytes written and refuses to write one that does not read back), then attacked
(``noise:0.001``, ``simplify:0.5``, ``smooth:3`` and a random ``similarity+reorder``, as the
attack registry defines them; seed = trial) and detected at 1e-6. Per row: vertices, the
outcome of the save (written, or the one-line refusal), the MRMS the mark costs, and per attack
the BER and verdict (with several trials: the number detected and the mean BER). A part is
either refused or detected unattacked; ``tests/test_api.py`` checks both ends (a plane is
refused, a plate is read) and symmetric parts (every pose a symmetry allows is read).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import trimesh

from meshmark import api, attacks
from meshmark.errors import MeshmarkError

ATTACKS = ["none", "noise:0.001", "simplify:0.5", "smooth:3", "similarity+reorder"]


def plate(thickness, size=0.02):
    box = trimesh.creation.box(extents=(1.0, 1.0, thickness)).subdivide_to_size(size)
    return np.asarray(box.vertices, float), np.asarray(box.faces)


def rod(aspect, sections=48):
    radius = 1.0 / aspect
    cylinder = trimesh.creation.cylinder(radius=radius, height=2.0, sections=sections)
    cylinder = cylinder.subdivide_to_size(max(2 * np.pi * radius / sections, 0.01))
    return np.asarray(cylinder.vertices, float), np.asarray(cylinder.faces)


def grid(n=120, relief=0.0, bend=0.0, seed=0):
    """An open n x n sheet in z = relief * noise + bend * curvature."""
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n))
    z = relief * np.random.default_rng(seed).standard_normal(x.shape) + bend * (x ** 2 + 0.5 * y ** 2)
    vertices = np.c_[x.ravel(), y.ravel(), z.ravel()]
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return vertices, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def box(extents=(1.0, 0.6, 0.3), size=0.02):
    solid = trimesh.creation.box(extents=extents).subdivide_to_size(size)
    return np.asarray(solid.vertices, float), np.asarray(solid.faces)


PARTS = {
    "box 1 x 0.6 x 0.3": box,
    "plate 10 %": lambda: plate(0.1),
    "plate 1 %": lambda: plate(0.01),
    "plate 0.1 %": lambda: plate(1e-3),
    "plate 10^-4": lambda: plate(1e-4),
    "plate 10^-6": lambda: plate(1e-6),
    "rod 1:10": lambda: rod(10),
    "rod 1:100": lambda: rod(100),
    "rod 1:1000": lambda: rod(1000),
    "curved sheet": lambda: grid(bend=0.5),
    "sheet, relief 10^-3": lambda: grid(relief=1e-3),
    "sheet, relief 10^-7": lambda: grid(relief=1e-7),
    "plane": lambda: grid(),
}


def measure(name, make, trial, folder):
    vertices, faces = make()
    key = f"thin part trial {trial}"
    row = {"part": name, "vertices": len(vertices)}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = api.embed((vertices, faces), key)
            out = Path(folder) / f"{name.replace(' ', '_').replace('%', 'pc')}_{trial}.ply"
            result.save(out, force=True)
    except MeshmarkError as error:
        row["saved"] = "refused: " + str(error).split(": ", 1)[-1]
        return row
    row["saved"] = "written" + (f" (warned: {caught[0].message})" if caught else "")
    row["mrms"] = result.distortion.get("mrms")
    for spec in ATTACKS:
        if spec == "none":
            suspect = result.vertices, result.faces
        else:
            suspect = attacks.apply(spec, result.vertices, result.faces, seed=trial)
        try:
            detection = api.detect(suspect, (vertices, faces), key, record=result.record)
            row[spec] = (detection.ber, detection.detected)
        except MeshmarkError as error:
            row[spec] = (None, f"error: {error}")
    return row


SYMMETRIC = ["box 1 x 0.6 x 0.3", "plate 10 %", "curved sheet"]


def null_trials(keys, trial):
    """Unmarked symmetric parts, moved and re-ordered, detected with ``keys`` keys (each with
    its own record from embedding): every detection at 1e-6 is a false alarm. Returns rows of
    (part, trials, false alarms, smallest p-value, poses read per trial)."""
    out = []
    for name in SYMMETRIC:
        vertices, faces = PARTS[name]()
        suspect = attacks.apply("similarity+reorder", vertices, faces, seed=1000 + trial)
        alarms, smallest, poses = 0, 1.0, []
        for k in range(keys):
            key = f"null key {trial} {k}"
            record = api.embed((vertices, faces), key, measure=False).record
            detection = api.detect(suspect, (vertices, faces), key, record=record)
            alarms += bool(detection.detected)
            smallest = min(smallest, detection.p_false_positive)
            poses.append(detection.registration.get("symmetric_poses", 1))
        out.append((name, keys, alarms, smallest, sorted(set(poses))))
    return out


def _short(saved):
    """'written', or 'refused: ' and the reason's first clause ('the mesh is nearly flat (...)')."""
    if not saved.startswith("refused"):
        return saved
    reason = saved.split("): ", 1)[-1]
    return "refused: " + reason.split(": ", 1)[0].split("; ", 1)[0]


def table(rows):
    """One line per part: over its trials, detected / trials and the mean BER per attack."""
    head = ["part", "vertices", "save", "MRMS"] + ATTACKS
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for part in PARTS:
        trials = [row for row in rows if row["part"] == part]
        if not trials:
            continue
        first = trials[0]
        saved = sorted({_short(row["saved"]) for row in trials})
        mrms = [row["mrms"] for row in trials if row.get("mrms") is not None]
        cells = [part, f"{first['vertices']:,}", " / ".join(saved), f"{np.mean(mrms):.1e}" if mrms else ""]
        for spec in ATTACKS:
            results = [row[spec] for row in trials if spec in row]
            if not results:
                cells.append("")
                continue
            detected = sum(verdict is True for _, verdict in results)
            bers = [ber for ber, _ in results if ber is not None]
            cells.append(f"{detected}/{len(results)}, BER {np.mean(bers):.3f}" if bers else str(results[0][1]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--null-keys", type=int, default=0,
                        help="also detect unmarked symmetric parts with this many keys each (false alarms)")
    args = parser.parse_args()
    started = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for trial in range(args.trials):
            for name, make in PARTS.items():
                rows.append(measure(name, make, trial, folder))
                print(rows[-1], flush=True)
    print(f"\n{args.trials} trial(s); machine load {os.getloadavg()[0]:.1f}")
    print(table(rows))
    if args.null_keys:
        print("\n| unmarked part, moved and re-ordered | detections | false alarms at 1e-6 | smallest p | poses read |")
        print("|---|---:|---:|---:|---|")
        for name, keys, alarms, smallest, poses in null_trials(args.null_keys, 0):
            print(f"| {name} | {keys} | {alarms} | {smallest:.2e} | {poses} |")
    print(f"\n({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
