"""The commands as users run them, end to end, against loading and saving the same file (issue 16).

Run: python benchmarks/end_to_end.py [--size 1e6] [--repeat 2] [--meshes DIR] [--large 1e7]
                                     [--json FILE] [--mesh ../shared/meshes/bunny.obj]

Every figure is a fresh process, start-up, imports and file I/O included, timed from outside
(wall seconds; peak RSS from ``wait4``):

* baseline, "load + save": ``python -c`` that imports trimesh, loads the binary PLY with
  ``trimesh.load(path, process=False, maintain_order=True)`` and exports it as binary PLY
  (``mesh.export(out, file_type="ply", encoding="binary")``);
* ``meshmark embed big.ply -o out.ply --key K --json`` (with its distortion report: RMS, MRMS,
  Hausdorff, PSNR, max, and the read-back of the mark from the bytes written); target <= 3x;
* ``meshmark detect out.ply --original big.ply --key K --json`` of the unattacked copy; <= 3x;
* the same of a simplified copy (pymeshlab's quadric decimation to half the faces) and of a
  cropped copy (10 % cut off by a plane), both with ``--record``; <= 6x.

The meshes are ``benchmarks/scale.py``'s: the shared bunny midpoint-subdivided and decimated to
size, with 1e-4 relief noise. With ``--large N`` the bunny is only subdivided (until it has at
least N / 2 vertices: 8.9 million for 10^7), and ``meshmark embed`` and ``detect`` of it and of
the ``--size`` mesh and a 10^5 mesh give time per vertex (the library's own stages, from
``--json``'s timing, so start-up does not flatter the large mesh) and peak RSS per vertex.
Runs alternate and the best of ``--repeat`` is kept (the attacked copies are detected once);
the load average is printed before and after. ``measure()`` returns everything as a dict (what ``benchmarks/performance.py`` calls);
``--json FILE`` writes it.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
KEY = "end to end benchmark key"
LOAD_SAVE = ("import sys, trimesh; m = trimesh.load(sys.argv[1], process=False, maintain_order=True); "
             "m.export(sys.argv[2], file_type='ply', encoding='binary')")
TARGETS = {"embed": 3.0, "detect": 3.0, "detect_simplified": 6.0, "detect_cropped": 6.0,
           "per_vertex": 1.3, "bytes_per_vertex": 600.0}


def load_average():
    return "load average %.2f, %.2f, %.2f" % os.getloadavg()


def process(*command):
    """Run a command; (wall seconds, peak RSS in bytes, stdout)."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        started = time.perf_counter()
        child = subprocess.Popen([str(c) for c in command], stdout=out, stderr=err)
        _, status, usage = os.wait4(child.pid, 0)  # this process's own peak memory
        wall = time.perf_counter() - started
        child.returncode = code = os.waitstatus_to_exitcode(status)
        out.seek(0), err.seek(0)
        text, errors = out.read().decode(), err.read().decode(errors="replace")
    if code not in (0, 1):  # 1: detect's "not detected"
        raise RuntimeError(f"{' '.join(map(str, command))} failed ({code}):\n{errors[-2000:]}")
    return wall, usage.ru_maxrss * 1024, text


def meshmark(*args):
    return process(sys.executable, "-c", "from meshmark.cli import main; main()", *args)


def default_mesh():
    shared = Path(os.environ.get("MESHMARK_SHARED_MESHES", HERE.parents[1] / "shared" / "meshes"))
    return shared / "bunny.obj"


def make(mesh, size, path):
    """``scale.py``'s mesh of about ``size`` vertices (subdivided, decimated, relief), in a process."""
    if not path.exists():
        subprocess.run([sys.executable, HERE / "scale.py", "--mesh", mesh, "--make", str(size), path], check=True)
    return path


def make_large(mesh, size, path):
    """The mesh subdivided (never decimated: that would take longer than everything else) until it
    has at least half of ``size`` vertices, with the same relief noise; in a process of its own."""
    if not path.exists():
        code = (
            "import sys, numpy as np\n"
            "from meshmark import attacks, io\n"
            "m = io.load_mesh(sys.argv[1]); v, f = m.vertices, m.faces\n"
            "while len(v) < 0.5 * float(sys.argv[2]):\n"
            "    v, f = attacks.apply('subdivide:method=midpoint', v, f)\n"
            "rng = np.random.default_rng(0)\n"
            "v = v + rng.normal(scale=1e-4 * np.linalg.norm(np.ptp(v, axis=0)), size=v.shape)\n"
            "io.write_mesh(sys.argv[3], v, f, force=True)\n")
        subprocess.run([sys.executable, "-c", code, str(mesh), str(size), str(path)], check=True)
    return path


def attacked(marked, kind, path):
    """A simplified (quadric, half the faces) or cropped (10 % by a plane) copy, in a process."""
    if not path.exists():
        spec = {"simplified": "simplify:ratio=0.5", "cropped": "crop:ratio=0.1"}[kind]
        code = ("import sys\nfrom meshmark import attacks, io\nm = io.load_mesh(sys.argv[1])\n"
                "v, f = attacks.apply(sys.argv[2], m.vertices, m.faces)\nio.write_mesh(sys.argv[3], v, f, force=True)\n")
        subprocess.run([sys.executable, "-c", code, str(marked), spec, str(path)], check=True)
    return path


def _library_seconds(timing):
    return sum(v for k, v in timing.items() if k == "total")


def commands(folder, big, repeat, attacks=("simplified", "cropped")):
    """Best of ``repeat`` of each command on ``big`` and of load + save; dict of figures."""
    marked, copy = folder / f"{big.stem}_marked.ply", folder / f"{big.stem}_copy.ply"
    record = str(marked) + ".meshmark.json"
    best, rss, library, results = {}, {}, {}, {}

    def keep(name, wall, memory, text=None):
        if wall < best.get(name, float("inf")):
            best[name] = wall
            if text:
                parsed = json.loads(text)
                library[name] = _library_seconds(parsed.get("timing", {}))
                results[name] = parsed
        rss[name] = max(rss.get(name, 0), memory)

    for attempt in range(repeat):
        keep("load_save", *process(sys.executable, "-c", LOAD_SAVE, big, copy)[:2])
        keep("embed", *meshmark("embed", big, "-o", marked, "--key", KEY, "--json", "--force"))
        keep("detect", *meshmark("detect", marked, "--original", big, "--key", KEY, "--json"))
        for kind in attacks if attempt == 0 else ():  # once: each takes far longer than the rest
            suspect = attacked(marked, kind, folder / f"{big.stem}_{kind}.ply")
            keep(f"detect_{kind}", *meshmark("detect", suspect, "--original", big, "--key", KEY, "--json",
                                              "--record", record))
    embed = results["embed"]
    figures = {
        "mesh": big.name,
        "vertices": embed["record"]["original"]["vertices"],
        "seconds": best,
        "library_seconds": library,
        "peak_rss_bytes": rss,
        "ratios": {name: best[name] / best["load_save"] for name in best if name != "load_save"},
        "distortion": embed["distortion"],
        "embed_timing": embed["timing"],
        "detect_timing": {name: results[name]["timing"] for name in results if name.startswith("detect")},
        "detected": {name: results[name]["detected"] for name in results if name.startswith("detect")},
        "ber": {name: results[name]["ber"] for name in results if name.startswith("detect")},
    }
    return figures


def measure(size=10**6, repeat=2, folder=None, mesh=None, large=None, small=10**5):
    """Everything this benchmark measures, as a JSON-ready dict (see the module docstring)."""
    mesh = Path(mesh or default_mesh())
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(folder or scratch)
        folder.mkdir(parents=True, exist_ok=True)
        report = {"load_before": load_average(), "targets": TARGETS}
        big = make(mesh, size, folder / f"{mesh.stem}_{size:.0e}.ply".replace("+", ""))
        report["main"] = commands(folder, big, repeat)
        if large:
            sizes = {}
            for count, path in ((small, make(mesh, small, folder / f"{mesh.stem}_{small:.0e}.ply".replace("+", ""))),
                                (large, make_large(mesh, large, folder / f"{mesh.stem}_large_{large:.0e}.ply".replace("+", "")))):
                sizes[count] = commands(folder, path, 1 if count == large else repeat, attacks=())
            sizes[size] = report["main"]
            report["scale"] = _scale(sizes, small, large)
        report["load_after"] = load_average()
        return report


def _scale(sizes, small, large):
    out = {"sizes": {}}
    for count, figures in sizes.items():
        n = figures["vertices"]
        out["sizes"][count] = {
            "vertices": n,
            "embed_us_per_vertex": 1e6 * figures["library_seconds"]["embed"] / n,
            "detect_us_per_vertex": 1e6 * figures["library_seconds"]["detect"] / n,
            "embed_process_seconds": figures["seconds"]["embed"],
            "detect_process_seconds": figures["seconds"]["detect"],
            "embed_bytes_per_vertex": figures["peak_rss_bytes"]["embed"] / n,
            "detect_bytes_per_vertex": figures["peak_rss_bytes"]["detect"] / n,
        }
    lo, hi = out["sizes"][small], out["sizes"][large]
    out["per_vertex_ratio"] = {step: hi[f"{step}_us_per_vertex"] / lo[f"{step}_us_per_vertex"] for step in ("embed", "detect")}
    out["bytes_per_vertex"] = {step: hi[f"{step}_bytes_per_vertex"] for step in ("embed", "detect")}
    return out


def table(report):
    """The figures as markdown rows, each ratio beside its target."""
    main, t = report["main"], report["targets"]
    s = main["seconds"]
    lines = [f"{main['mesh']}: {main['vertices']:,} vertices; {report['load_before']} before, {report['load_after']} after",
             "", "| command | seconds | x load+save | target | met | peak RSS (MB) |", "|---|---:|---:|---:|---|---:|",
             f"| trimesh load + save | {s['load_save']:.2f} | 1.00 | | | {main['peak_rss_bytes']['load_save'] / 2**20:.0f} |"]
    for name in ("embed", "detect", "detect_simplified", "detect_cropped"):
        if name in s:
            ratio = main["ratios"][name]
            lines.append(f"| {name.replace('_', ' ')} | {s[name]:.2f} | {ratio:.2f} | {t[name]:.0f} | "
                         f"{'yes' if ratio <= t[name] else 'NO'} | {main['peak_rss_bytes'][name] / 2**20:.0f} |")
    if "scale" in report:
        sc = report["scale"]
        lines += ["", "| vertices | embed µs/vertex | detect µs/vertex | embed s (process) | detect s (process) | "
                      "embed bytes/vertex | detect bytes/vertex |", "|---:|---:|---:|---:|---:|---:|---:|"]
        for count in sorted(sc["sizes"]):
            r = sc["sizes"][count]
            lines.append(f"| {r['vertices']:,} | {r['embed_us_per_vertex']:.2f} | {r['detect_us_per_vertex']:.2f} | "
                         f"{r['embed_process_seconds']:.1f} | {r['detect_process_seconds']:.1f} | "
                         f"{r['embed_bytes_per_vertex']:.0f} | {r['detect_bytes_per_vertex']:.0f} |")
        for step in ("embed", "detect"):
            ratio = sc["per_vertex_ratio"][step]
            lines.append(f"\n{step}: time per vertex, largest / smallest {ratio:.2f} (target <= {t['per_vertex']}: "
                         f"{'met' if ratio <= t['per_vertex'] else 'MISSED'}); peak RSS "
                         f"{sc['bytes_per_vertex'][step]:.0f} bytes per vertex (target <= {t['bytes_per_vertex']:.0f}: "
                         f"{'met' if sc['bytes_per_vertex'][step] <= t['bytes_per_vertex'] else 'MISSED'})")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=float, default=1e6)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--meshes", help="folder to keep the generated meshes in and reuse them from")
    parser.add_argument("--mesh", default=str(default_mesh()))
    parser.add_argument("--large", type=float, help="also 10^5 and this size (e.g. 1e7): time and memory per vertex")
    parser.add_argument("--json", help="write every figure to this file")
    args = parser.parse_args()
    report = measure(int(args.size), args.repeat, args.meshes, args.mesh, int(args.large) if args.large else None)
    print(table(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=str))


if __name__ == "__main__":
    main()
