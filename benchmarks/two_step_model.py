"""Which two-step smoother MeshLab's filter is (issue 15): black-box experiments against the
registered attack ``meshlab_twostep`` (pymeshlab's ``apply_coord_two_steps_smoothing``).

Run: python benchmarks/two_step_model.py [--meshes bunny,horse,venus_head] [--mesh-dir /work/shared/meshes]

1. Two triangles of a flat square, one corner raised by 1e-3, one normal step and one fit step
   at 180 degrees: the filter's vertical response per vertex (in units of the raise) with the
   faces stored in one order and in the other. A vertex of the first-stored face alone does not
   move, one of the second face alone moves by 1/3: the first face kept its own normal, the
   second took the mean of both, so each face averages only the faces stored at or before it.
2. For each mesh and setting, the RMS difference between the filter's output and candidate
   models, as a share of the filter's change: the normal smoothing over every face sharing a
   vertex (``symmetric``) or only over those stored at or before the face (``one-sided``,
   ``smoothing.two_step_smoothing``), weights ``max(cos - s, 0)^2`` (``s = max(cos(threshold),
   0)``); and the filter run on the same mesh with its faces in a random order.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse

from meshmark import attacks, smoothing
from meshmark.bench.runner import load_named_mesh

SETTINGS = [  # (outer steps, threshold, normal steps, fit steps)
    (1, 180.0, 1, 1), (1, 60.0, 1, 1), (1, 30.0, 3, 2), (1, 60.0, 20, 20), (3, 60.0, 20, 20),
]


def _rms(x):
    return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))


def symmetric(vertices, faces, steps, threshold, normal_steps, fit_steps):
    """The same method with the normals averaged over every face sharing a vertex."""
    n, m = len(vertices), len(faces)
    by_face = scipy.sparse.csr_matrix((np.ones(3 * m), faces.ravel(), np.arange(0, 3 * m + 1, 3)), shape=(m, n))
    incidence = by_face.T.tocsr()
    shared = (by_face @ incidence).tocoo()
    count = np.asarray(incidence.sum(axis=1)).ravel()
    sigma = max(0.0, float(np.cos(np.radians(threshold))))
    v = np.array(vertices, dtype=float)
    for _ in range(steps):
        p = v[faces]
        normals = smoothing._unit_rows(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
        for _ in range(normal_steps):
            cosine = np.einsum("ij,ij->i", normals[shared.row], normals[shared.col])
            weights = np.maximum(cosine - sigma, 0.0) ** 2
            normals = smoothing._unit_rows(scipy.sparse.csr_matrix((weights, (shared.row, shared.col)), shape=(m, m))
                                           @ normals)
        for _ in range(fit_steps):
            centroid = v[faces].mean(axis=1)
            move = np.zeros_like(v)
            for corner in range(3):
                d = np.einsum("ij,ij->i", normals, centroid - v[faces[:, corner]])
                for axis in range(3):
                    move[:, axis] += np.bincount(faces[:, corner], weights=normals[:, axis] * d, minlength=n)
            v = v + move / np.maximum(count, 1)[:, None]
    return v


def square():
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    vertices[0, 2] = 1e-3
    print("Two faces of a flat square, corner 0 raised by 1e-3; response (units of the raise), 1 step, 180 degrees:\n")
    print("| faces in storage order | vertex 0 | vertex 1 | vertex 2 | vertex 3 |")
    print("|---|---:|---:|---:|---:|")
    for faces in (np.array([[0, 1, 2], [0, 2, 3]]), np.array([[0, 2, 3], [0, 1, 2]])):
        out, _ = attacks.meshlab_twostep(vertices, faces, rng=None, iterations=1, normal_threshold=180.0,
                                         normal_steps=1, fit_steps=1)
        dz = (out - vertices)[:, 2] / 1e-3
        print(f"| {faces.tolist()} | " + " | ".join(f"{x:+.4f}" for x in dz) + " |")
    print()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default="bunny,horse,venus_head")
    parser.add_argument("--mesh-dir", default="/work/shared/meshes")
    args = parser.parse_args(argv)
    square()
    print("Difference from the filter's output / the filter's change:\n")
    print("| mesh | steps, threshold, normal steps, fit steps | filter's change / diagonal | symmetric | one-sided "
          "| the filter, faces reordered | one-sided: seconds |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name in args.meshes.split(","):
        mesh = load_named_mesh(name, args.mesh_dir)
        vertices, faces = np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces)
        used = np.unique(faces)  # MeshLab refuses unreferenced vertices; the attack leaves them
        diagonal = float(np.linalg.norm(np.ptp(vertices[used], axis=0)))
        order = np.random.default_rng(0).permutation(len(faces))
        for setting in SETTINGS:
            steps, threshold, normal_steps, fit_steps = setting
            run = lambda f: attacks.meshlab_twostep(vertices, f, rng=None, iterations=steps,  # noqa: E731
                                                    normal_threshold=threshold, normal_steps=normal_steps,
                                                    fit_steps=fit_steps)[0]
            filtered = run(faces)
            change = _rms((filtered - vertices)[used])
            started = time.perf_counter()
            ours = smoothing.two_step_smoothing(vertices, faces, *setting)
            seconds = time.perf_counter() - started
            sym = symmetric(vertices, faces, *setting)
            reordered = run(faces[order])
            shares = [_rms((x - filtered)[used]) / change for x in (sym, ours, reordered)]
            print(f"| {name} | {steps}, {threshold:g}, {normal_steps}, {fit_steps} | {change / diagonal:.2e} | "
                  + " | ".join(f"{s:.2e}" for s in shares) + f" | {seconds:.2f} |", flush=True)


if __name__ == "__main__":
    main()
