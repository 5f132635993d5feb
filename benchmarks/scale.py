"""How embedding and detection scale with mesh size: 10^4 to 2*10^6 vertices.

Run: python benchmarks/scale.py [--mesh ../shared/meshes/bunny.obj] [--sizes 1e4,1e5,1e6,2e6]
                                [--repeat 3] [--meshes DIR]

Each size is a midpoint subdivision of a shared mesh (or of the built-in demo blob with
``--mesh demo``), decimated to size, with 1e-4 relief noise, written as a binary PLY by one
process. A fresh process then loads it, embeds and detects ``--repeat`` times, so that its peak
resident memory is that of meshmark's own work and not of building the test mesh. Times are the
fastest of the repeats (the machine may be shared), in seconds, file I/O excluded but measured
separately (binary PLY write and read); CPU seconds of the same runs are given beside them.
``--meshes DIR`` keeps the generated meshes there and reuses them on the next run.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make(mesh, size, path):
    """Write a mesh of about ``size`` vertices to ``path``."""
    import numpy as np

    from meshmark import attacks, io
    from meshmark.demo import demo_mesh

    if mesh == "demo":
        vertices, faces = demo_mesh(subdivisions=4)
    else:
        loaded = io.load_mesh(mesh)
        vertices, faces = loaded.vertices, loaded.faces
    while len(vertices) < size:
        vertices, faces = attacks.apply("subdivide:method=midpoint", vertices, faces)
    if len(vertices) > 1.05 * size:
        ratio = 1.0 - size / len(vertices)
        vertices, faces = attacks.apply(f"simplify:ratio={ratio:.6f}", vertices, faces)
    # A little relief so that subdivided faces are not flat (flat patches give tied norms).
    rng = np.random.default_rng(0)
    diagonal = np.linalg.norm(np.ptp(vertices, axis=0))
    vertices = vertices + rng.normal(scale=1e-4 * diagonal, size=vertices.shape)
    io.write_mesh(path, vertices, faces, force=True)


def measure(path, repeat):
    """Load the mesh at ``path``, embed and detect it ``repeat`` times; print JSON."""
    import resource

    import meshmark
    from meshmark import io

    start = time.perf_counter()
    loaded = io.load_mesh(path)
    load = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        io.write_mesh(Path(folder) / "copy.ply", loaded.vertices, loaded.faces)
        save = time.perf_counter() - start
    key = "scale benchmark"
    embeds, detects = [], []
    for _ in range(repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        marked = meshmark.embed(loaded, key, measure=False)
        embeds.append((time.perf_counter() - wall, time.process_time() - cpu))
        wall, cpu = time.perf_counter(), time.process_time()
        report = meshmark.detect((marked.vertices, loaded.faces), loaded, key, record=marked.record)
        detects.append((time.perf_counter() - wall, time.process_time() - cpu, report))
    embed = min(embeds)
    detect = min(detects, key=lambda run: run[0])
    t = detect[2].timing
    print(json.dumps({
        "vertices": len(loaded.vertices), "faces": len(loaded.faces), "load": load, "save": save,
        "embed": embed[0], "embed_cpu": embed[1], "detect": detect[0], "detect_cpu": detect[1],
        "register": t["register"], "smoothing": t.get("extract_smoothing", 0.0),
        "resample": t.get("extract_resample", 0.0),
        # The original's layout: extract_prepare, or the wait for it when made on a second thread.
        "analysis": (t.get("extract_prepare", 0.0) + t.get("prepare_wait", 0.0) + t.get("extract_decode", 0.0)
                     + t.get("extract_tamper", 0.0)),
        "ber": detect[2].ber, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }))


def run(*args):
    """Run this script in a fresh process; return the JSON line it prints last."""
    out = subprocess.run([sys.executable, __file__, *map(str, args)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(os.environ.get("MESHMARK_SHARED_MESHES", Path(__file__).resolve().parents[2] / "shared" / "meshes")) / "bunny.obj"
    parser.add_argument("--mesh", default=str(default))
    parser.add_argument("--sizes", default="1e4,1e5,1e6,2e6")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--meshes", help="folder to keep the generated meshes in and reuse them from")
    parser.add_argument("--make", nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--measure", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.make:
        make(args.mesh, int(float(args.make[0])), args.make[1])
        return
    if args.measure:
        measure(args.measure, args.repeat)
        return
    print(f"mesh: {Path(args.mesh).name} subdivided; fastest of {args.repeat} runs; times in seconds, "
          "file I/O excluded\n")
    print("| vertices | load+save PLY | embed | embed CPU | detect | detect CPU | registration | smoothing "
          "| resampling | analysis | embed µs/vertex | detect µs/vertex | peak RSS (MB) | BER |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(args.meshes or scratch)
        folder.mkdir(parents=True, exist_ok=True)
        for size in args.sizes.split(","):
            path = folder / f"{Path(args.mesh).stem}_{size}.ply"
            if not path.exists():
                subprocess.run([sys.executable, __file__, "--mesh", args.mesh, "--make", size, path], check=True)
            r = run("--measure", path, "--repeat", args.repeat)
            n = r["vertices"]
            print(f"| {n:,} | {r['load'] + r['save']:.2f} | {r['embed']:.2f} | {r['embed_cpu']:.2f} | {r['detect']:.2f} | "
                  f"{r['detect_cpu']:.2f} | {r['register']:.2f} | {r['smoothing']:.2f} | {r['resample']:.2f} | "
                  f"{r['analysis']:.2f} | {1e6 * r['embed'] / n:.2f} | {1e6 * r['detect'] / n:.2f} | "
                  f"{r['peak_rss_mb']:.0f} | {r['ber']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
