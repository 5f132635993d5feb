"""Why the two smallest shared meshes miss three robustness targets: a measured capacity argument.

Run: python benchmarks/small_mesh_capacity.py [--trials 10] [--mesh-dir ../shared/meshes]

spot (2,930 vertices) and teapot (3,644) carry 16 key bits at MRMS 1e-4 in the targets grid
(``meshmark bench --grid targets``, 3 trials), and miss simplification 70 % (correlation >= 0.9),
crop 70 % + noise 0.3 % (correlation >= 0.8) and noise 0.5 % (BER <= 0.02) there. A correlation
of +-1 bits with a share ``q`` of them flipped is about ``1 - 2 q``, so the targets need a bit error
rate ``q`` of at most 0.05, 0.10 and 0.02; this measures ``q`` over more trials.

Each trial embeds the mesh as the grid does (16 key bits, MRMS 1e-4, key "capacity T"), attacks
it as the grid does (seed T) and detects it. Per bit, the margin is its soft score times the sign
of the expected bit, divided by the RMS score of that detection. The measured bit error rate
``q`` (errors over 16 x trials bits) gives the bit's signal-to-noise ratio ``SNR = -Phi^-1(q)``
(a Gaussian score; the mean / standard deviation of the pooled margins is printed beside it as a
check, and is lower, since it also counts the spread of the signal between bits). The mark adds
up coherently over a bit's slots and attack noise does not, so SNR grows as the square root of
the slots per bit: the slots per bit needed for the target's ``q`` are ``L * (-Phi^-1(q_target) / SNR) ** 2``
(``L`` the slots per bit now), and the mesh's slots carry at most ``slots / needed`` bits at that
robustness. The MRMS budget is spent already, so more strength is not available.
"""
from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
from scipy.special import ndtri

from meshmark import api, attacks, io

#: label -> (attack spec, the target's metric, its threshold, the bit error rate that meets it:
#: a correlation c of +-1 bits with q of them flipped is about 1 - 2 q)
ATTACKS = {
    "simplify 70 %": ("simplify:ratio=0.7", "correlation", 0.9, 0.05),
    "crop 70 % + noise 0.3 %": ("crop:ratio=0.7+noise:amplitude=0.003,relative_to=max", "correlation", 0.8, 0.10),
    "noise 0.5 %": ("noise:amplitude=0.005,relative_to=mean", "ber", 0.02, 0.02),
}
MESHES = ["spot.obj", "teapot.obj"]
BITS = 16


def measure(path, trials):
    original = io.load_mesh(path)
    rows = {name: {"margins": [], "errors": [], "correlation": [], "ber": []} for name in ATTACKS}
    slots = None
    for trial in range(trials):
        key = f"capacity {trial}"
        marked = api.embed(original, key, bits=BITS, mrms=1e-4)
        slots = marked.info.get("slots") if slots is None else slots
        for name, (spec, *_) in ATTACKS.items():
            vertices, faces = attacks.apply(spec, marked.vertices, marked.faces, seed=trial)
            detection = api.detect((vertices, faces), original, key, record=marked.record)
            signs = 2.0 * np.asarray(detection.expected_bits, float) - 1.0
            scores = np.asarray(detection.bit_scores, float)
            scale = float(np.sqrt(np.mean(scores ** 2))) or 1.0
            rows[name]["margins"].extend(scores * signs / scale)
            errors = int(np.sum(np.asarray(detection.bits) != np.asarray(detection.expected_bits)))
            rows[name]["errors"].append(errors)
            rows[name]["correlation"].append(detection.correlation)
            rows[name]["ber"].append(detection.ber)
    return original, slots, rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--mesh-dir", default=os.environ.get(
        "MESHMARK_SHARED_MESHES", Path(__file__).resolve().parents[2] / "shared" / "meshes"))
    args = parser.parse_args()
    started = time.perf_counter()
    print("| mesh | attack | slots (per bit) | target | measured (mean of trials) | met | bit error rate q | "
          "SNR from q | SNR of the margins | q the target needs | slots per bit needed | bits carried at the target |")
    print("|---|---|---:|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for name in MESHES:
        original, slots, rows = measure(Path(args.mesh_dir) / name, args.trials)
        per_bit = slots / BITS
        for attack, row in rows.items():
            _, metric, threshold, q_needed = ATTACKS[attack]
            value = float(np.mean(row[metric]))
            met = value >= threshold if metric == "correlation" else value <= threshold
            margins = np.asarray(row["margins"])
            spread = float(margins.mean() / margins.std()) if margins.std() > 0 else math.inf
            q = float(np.sum(row["errors"])) / (BITS * args.trials)
            snr_needed = float(-ndtri(q_needed))
            if q == 0:  # no error seen: a bound only
                snr_text, needed_text, carried_text = f"> {-ndtri(1.0 / (BITS * args.trials)):.2f}", "< now", "> 16"
            else:
                snr = float(-ndtri(q))
                needed = per_bit * (snr_needed / snr) ** 2 if snr > 0 else math.inf
                snr_text, needed_text = f"{snr:.2f}", f"{needed:.1f}"
                carried_text = str(int(slots // needed)) if math.isfinite(needed) else "0"
            sign = ">=" if metric == "correlation" else "<="
            print(f"| {name} | {attack} | {slots} ({per_bit:.1f}) | {metric} {sign} {threshold:g} | {value:.3f} | "
                  f"{'yes' if met else '**no**'} | {q:.4f} | {snr_text} | {spread:.2f} | {q_needed:g} | {needed_text} | "
                  f"{carried_text} |", flush=True)
    print(f"\n({time.perf_counter() - started:.0f} s; load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
