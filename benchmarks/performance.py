"""Every speed target of issue 16, measured in one run and printed beside its target.

Run: python benchmarks/performance.py [--quick] [--json FILE] [--keep DIR]

Full mode (31 minutes at load average 6-8 on this 2-core machine, most of it the 10^7 step):

1. the transform: ``hartley_judd`` + ``analyze`` + ``synthesize`` of 10^6 sorted lognormal values
   (order 4, 3 levels) against numpy's in-place sort of the same 10^6 values unsorted; target <= 20x;
2. catalogues: 8 meshes of 40,962 vertices (the demo blob, one seed each, binary PLY),
   ``meshmark embed FOLDER -o OUT`` and ``meshmark detect OUT --original FOLDER`` with ``--jobs 2``
   against ``--jobs 1``, start-up included; target >= 1.8x; the outputs must be byte-identical
   and the verdicts equal;
3. end to end at 10^6 vertices (a generated binary PLY): ``meshmark embed big.ply -o out.ply
   --key K --json`` (with its distortion report) and ``meshmark detect out.ply --original big.ply
   --key K --json``, each a fresh process, against a fresh process that loads the file with
   trimesh (``process=False, maintain_order=True``) and exports it as binary PLY; targets embed
   <= 3x, detect of the unattacked copy <= 3x, detect of a simplified copy (new connectivity) <= 6x;
4. 10^7 vertices: embed and detect at 10^5, 10^6 and 10^7 vertices; time per vertex at 10^7
   within 1.3x of that at 10^5, peak RSS <= 600 bytes per vertex.

Steps 3 and 4 are ``benchmarks/end_to_end.py``'s ``measure()`` when that script is there (its
meshes: the shared bunny subdivided and decimated to size, about 9.2 million vertices for
10^7; it adds a cropped copy to the simplified one, and takes time per vertex from the
commands' own ``--json`` timing); else this script measures them itself on generated bumpy
spheres (``bumpy_sphere``), with ``benchmarks/scale.py --measure`` for step 4.

``--quick`` (meant to take under a minute; 71 s at load 7) runs 1 to 3 with smaller sizes and fewer repeats, and says which:
the transform at 10^6 (3 repeats), the catalogue once, end to end at 10^5 vertices; no 10^7.
Ratios are taken within this run (each the best of its repeats, the runs alternating), so
that other work on a shared machine slows both sides alike as far as possible; the load
average (``uptime``) is printed before and after. ``--json FILE`` also writes every figure.
"""
import argparse
import filecmp
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
KEY = "performance benchmark key"
LOAD_SAVE = ("import sys, trimesh; m = trimesh.load(sys.argv[1], process=False, maintain_order=True); "
             "m.export(sys.argv[2])")


def uptime():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "load average %.2f, %.2f, %.2f" % os.getloadavg()


def process(*command):
    """Run a command; returns (wall seconds, peak RSS in bytes, stdout)."""
    started = time.perf_counter()
    child = subprocess.Popen([str(c) for c in command], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = child.communicate()  # wait4 below still finds the child: communicate does not reap it
    wall = time.perf_counter() - started
    rss = 0
    try:
        _, status, usage = os.wait4(child.pid, 0)
        rss = usage.ru_maxrss * 1024
    except ChildProcessError:  # already reaped (the status is then in returncode)
        status = 0
    if child.returncode not in (0, None) or os.waitstatus_to_exitcode(status) not in (0, 1):
        raise RuntimeError(f"{' '.join(map(str, command))} failed:\n{err.decode(errors='replace')[-2000:]}")
    return wall, rss, out.decode()


def meshmark(*args):
    return process(sys.executable, "-c", "from meshmark.cli import main; main()", *args)


def row(name, value, target, unit="x", met=None, note=""):
    # Each figure as soon as it is measured (stderr), in case a later step does not finish.
    print(f"  {name}: {value:.2f} {unit} (target {target}; {note})", file=sys.stderr, flush=True)
    return {"figure": name, "value": value, "target": target, "unit": unit, "met": met, "note": note}


# --------------------------------------------------------------------------- 1. the transform


def transform(repeat):
    import numpy as np

    from meshmark import bnbw

    raw = np.random.default_rng(0).lognormal(size=10**6)
    values = np.sort(raw)
    sort_times, transform_times = [], []
    error = 0.0
    for _ in range(repeat):  # alternating, so that both see the same machine
        # In place, on a copy made outside the timer: the sort alone, not whether the allocator
        # still holds freed pages for its result (the transform's freed operators go back to
        # the system, which made a sort that allocates up to 30 % slower after it).
        unsorted = raw.copy()
        start = time.perf_counter()
        unsorted.sort()
        sort_times.append(time.perf_counter() - start)
        del unsorted
        start = time.perf_counter()
        knots = bnbw.hartley_judd(values, 4)
        coeffs = bnbw.analyze(values, knots, 4, 3)
        back = bnbw.synthesize(coeffs, knots, 4)
        transform_times.append(time.perf_counter() - start)
        error = float(np.abs(back - values).max() / np.abs(values).max())
        del knots, coeffs, back
    sort, total = min(sort_times), min(transform_times)
    ratio = total / sort
    return [row("transform of 10^6 values / numpy sort of 10^6", ratio, 20, "x", ratio <= 20,
                f"{total:.3f} s against {sort:.4f} s, best of {repeat}; reconstruction error {error:.1e}")]


# --------------------------------------------------------------------------- 2. catalogues


def catalogue(folder, repeat, copies=8, subdivisions=6):
    from meshmark import io
    from meshmark.demo import demo_mesh

    parts = folder / "parts"
    parts.mkdir()
    for seed in range(copies):
        vertices, faces = demo_mesh(subdivisions=subdivisions, seed=seed)
        io.write_mesh(parts / f"part{seed:02d}.ply", vertices, faces)
    best = {jobs: [float("inf"), float("inf")] for jobs in (1, 2)}
    one = [float("inf"), float("inf")]  # one file alone: start-up, imports and one job
    identical, verdicts = True, {}
    reference = folder / "reference"
    for _ in range(repeat):
        single = folder / "single.ply"
        wall, _, _ = meshmark("embed", parts / "part00.ply", "-o", single, "--key", KEY, "--force")
        one[0] = min(one[0], wall)
        wall, _, _ = meshmark("detect", single, "--original", parts / "part00.ply", "--key", KEY)
        one[1] = min(one[1], wall)
        for jobs in (1, 2):
            out = folder / f"marked{jobs}"
            embed_s, _, _ = meshmark("embed", parts, "-o", out, "--key", KEY, "--jobs", jobs)
            detect_s, _, text = meshmark("detect", out, "--original", parts, "--key", KEY, "--jobs", jobs, "--json")
            best[jobs][0], best[jobs][1] = min(best[jobs][0], embed_s), min(best[jobs][1], detect_s)
            found = {Path(r["input"]).name: (r["detected"], r["p_false_positive"], r["ber"], r["bits"]) for r in json.loads(text)["results"]}
            verdicts.setdefault(jobs, found)
            identical &= verdicts[jobs] == found
            if not reference.exists():
                out.rename(reference)
                continue
            identical &= all(filecmp.cmp(reference / p.name, out / p.name, shallow=False) for p in parts.iterdir())
            shutil.rmtree(out)
    identical &= verdicts[1] == verdicts[2]
    note = (f"{copies} meshes of {len(vertices):,} vertices, best of {repeat}; outputs byte-identical and verdicts "
            f"equal: {identical}")
    rows = []
    for index, verb in enumerate(("embed", "detect")):
        speedup = best[1][index] / best[2][index]
        # Serial = T + copies x J and one file alone = T + J: the fixed cost T (start-up and
        # imports, paid by every process that runs a job) and the time of a job J; with two free
        # cores --jobs 2 cannot beat (T + copies J) / (T + copies J / 2).
        job = max((best[1][index] - one[index]) / (copies - 1), 1e-9)
        fixed = max(one[index] - job, 0.0)
        bound = best[1][index] / (fixed + copies * job / 2)
        rows.append(row(f"catalogue {verb} --jobs 1 / --jobs 2", speedup, 1.8, "x (speed-up)", speedup >= 1.8,
                        f"{best[1][index]:.2f} s against {best[2][index]:.2f} s; fixed cost per process "
                        f"{fixed:.2f} s, {job:.2f} s per file, so at best {bound:.2f} x on two free cores; {note}"))
    return rows, identical


# --------------------------------------------------------------------------- 3. end to end


def bumpy_sphere(count, path):
    """A closed star-shaped mesh of about ``count`` vertices (latitude-longitude rings, poles
    closed by fans) with relief at several scales, written as binary PLY."""
    import numpy as np

    from meshmark import io

    rings = max(4, int(round(np.sqrt(count / 2))))
    around = max(8, int(round((count - 2) / rings)))
    theta = np.linspace(0, np.pi, rings + 2)[1:-1]
    phi = np.linspace(0, 2 * np.pi, around, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    rng = np.random.default_rng(count)
    radius = 1 + 0.08 * np.sin(3 * t) * np.cos(4 * p) + 0.03 * np.sin(11 * t + 1) * np.sin(7 * p)
    radius = radius + 2e-4 * rng.standard_normal(radius.shape)
    ring = np.stack([radius * np.sin(t) * np.cos(p), radius * np.sin(t) * np.sin(p), radius * np.cos(t)], axis=-1)
    vertices = np.concatenate([[[0, 0, 1.0]], ring.reshape(-1, 3), [[0, 0, -1.0]]])
    index = 1 + np.arange(rings * around).reshape(rings, around)
    nxt = np.roll(index, -1, axis=1)
    a, b, c, d = index[:-1], nxt[:-1], index[1:], nxt[1:]
    quads = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    south = len(vertices) - 1
    north_cap = np.stack([np.zeros(around, np.int64), index[0], nxt[0]], -1)
    south_cap = np.stack([np.full(around, south), nxt[-1], index[-1]], -1)
    faces = np.concatenate([north_cap, quads, south_cap]).astype(np.int64)
    io.write_mesh(path, vertices, faces, force=True)
    return len(vertices)


def simplified(source, path):
    from meshmark import attacks, io

    mesh = io.load_mesh(source)
    vertices, faces = attacks.apply("simplify:ratio=0.5", mesh.vertices, mesh.faces)
    io.write_mesh(path, vertices, faces, force=True)


def end_to_end(folder, size, repeat, with_simplified=True):
    big = folder / f"big_{size:.0e}.ply".replace("+", "")
    count = bumpy_sphere(size, big)
    marked = folder / "marked.ply"
    copy = folder / "copy.ply"
    best = {"load_save": float("inf"), "embed": float("inf"), "detect": float("inf"), "simplified": float("inf")}
    rss = {"embed": 0, "detect": 0}
    detected = {}
    if with_simplified:
        smaller = folder / "simplified.ply"
    for attempt in range(repeat):
        wall, _, _ = process(sys.executable, "-c", LOAD_SAVE, big, copy)
        best["load_save"] = min(best["load_save"], wall)
        wall, memory, _ = meshmark("embed", big, "-o", marked, "--key", KEY, "--json", "--force")
        best["embed"], rss["embed"] = min(best["embed"], wall), max(rss["embed"], memory)
        wall, memory, text = meshmark("detect", marked, "--original", big, "--key", KEY, "--json")
        best["detect"], rss["detect"] = min(best["detect"], wall), max(rss["detect"], memory)
        detected["unattacked"] = json.loads(text)["detected"]
        if with_simplified:
            if attempt == 0:
                simplified(marked, smaller)
            wall, _, text = meshmark("detect", smaller, "--original", big, "--key", KEY, "--json",
                                     "--record", str(marked) + ".meshmark.json")
            best["simplified"] = min(best["simplified"], wall)
            detected["simplified"] = json.loads(text)["detected"]
    base = best["load_save"]
    label = f"{count:,} vertices"
    rows = [
        row(f"meshmark embed / load+save, {label}", best["embed"] / base, 3, "x", best["embed"] / base <= 3,
            f"{best['embed']:.2f} s against {base:.2f} s (processes, start-up included), best of {repeat}"),
        row(f"meshmark detect (unattacked) / load+save, {label}", best["detect"] / base, 3, "x",
            best["detect"] / base <= 3, f"{best['detect']:.2f} s; detected: {detected['unattacked']}"),
    ]
    if with_simplified:
        ratio = best["simplified"] / base
        rows.append(row(f"meshmark detect (simplified to half, new connectivity) / load+save, {label}", ratio, 6, "x",
                        ratio <= 6, f"{best['simplified']:.2f} s; detected: {detected['simplified']}"))
    return rows, {"vertices": count, **best, "rss": rss, "path": big}


# --------------------------------------------------------------------------- 4. 10^7 vertices


def scale(folder, measured, repeat):
    """Time per vertex and peak RSS from 10^5 to 10^7 vertices."""
    sizes = [10**5, 10**6, 10**7]
    figures = {}
    theirs = HERE / "scale.py"
    for size in sizes:
        path = measured["path"] if size == measured["vertices"] or (size == 10**6 and "path" in measured) else None
        if path is None:
            path = folder / f"scale_{size}.ply"
            bumpy_sphere(size, path)
        if theirs.exists():
            _, _, out = process(sys.executable, theirs, "--measure", path, "--repeat", repeat)
            r = json.loads(out.strip().splitlines()[-1])
            figures[size] = {"vertices": r["vertices"], "embed": r["embed"], "detect": r["detect"],
                             "rss": r["peak_rss_mb"] * 2**20, "how": "library calls (scale.py --measure)"}
        else:
            marked = folder / "scale_marked.ply"
            embed, embed_rss, _ = meshmark("embed", path, "-o", marked, "--key", KEY, "--json", "--force")
            detect, detect_rss, _ = meshmark("detect", marked, "--original", path, "--key", KEY, "--json")
            figures[size] = {"vertices": size, "embed": embed, "detect": detect, "rss": max(embed_rss, detect_rss),
                             "how": "command-line processes"}
        if path != measured.get("path") and path.name.startswith("scale_"):
            path.unlink()
    small, large = figures[sizes[0]], figures[sizes[-1]]
    rows = []
    for step in ("embed", "detect"):
        per_small = small[step] / small["vertices"]
        per_large = large[step] / large["vertices"]
        ratio = per_large / per_small
        rows.append(row(f"{step} time per vertex, 10^7 / 10^5", ratio, 1.3, "x", ratio <= 1.3,
                        f"{1e6 * per_large:.2f} µs against {1e6 * per_small:.2f} µs; {large['how']}"))
    bytes_per_vertex = large["rss"] / large["vertices"]
    rows.append(row("peak RSS per vertex at 10^7", bytes_per_vertex, 600, "bytes", bytes_per_vertex <= 600,
                    f"{large['rss'] / 2**30:.2f} GiB for {large['vertices']:,} vertices"))
    return rows, figures


# --------------------------------------------------------------------------- 3 and 4 by end_to_end.py


def theirs(folder, size, repeat, large):
    """Steps 3 and 4 by ``benchmarks/end_to_end.py``'s ``measure()`` (the shared bunny subdivided
    and decimated to size; simplified and cropped copies); None when that script is missing or
    its figures are not as expected (then this script's own steps 3 and 4 run instead)."""
    if not (HERE / "end_to_end.py").exists():
        return None
    sys.path.insert(0, str(HERE))
    try:
        import end_to_end

        report = end_to_end.measure(size=size, repeat=repeat, folder=folder, large=large)
        main, targets = report["main"], report["targets"]
        rows = []
        label = f"{main['vertices']:,} vertices ({main['mesh']})"
        for name, title in (("embed", "meshmark embed"), ("detect", "meshmark detect (unattacked)"),
                            ("detect_simplified", "meshmark detect (simplified, new connectivity)"),
                            ("detect_cropped", "meshmark detect (cropped, new connectivity)")):
            if name in main["ratios"]:
                ratio, target = main["ratios"][name], targets[name]
                detected = main["detected"].get(name, "")
                rows.append(row(f"{title} / load+save, {label}", ratio, target, "x", ratio <= target,
                                f"{main['seconds'][name]:.2f} s against {main['seconds']['load_save']:.2f} s "
                                f"(processes, start-up included), best of {repeat}"
                                + (f"; detected: {detected}" if name.startswith("detect") else "")
                                + "; end_to_end.py"))
        if "scale" in report:
            scale = report["scale"]
            sizes = sorted(scale["sizes"], key=int)
            lo, hi = scale["sizes"][sizes[0]], scale["sizes"][sizes[-1]]
            for step in ("embed", "detect"):
                ratio = scale["per_vertex_ratio"][step]
                rows.append(row(f"{step} time per vertex, {hi['vertices']:,} / {lo['vertices']:,} vertices", ratio,
                                targets["per_vertex"], "x", ratio <= targets["per_vertex"],
                                f"{hi[f'{step}_us_per_vertex']:.2f} µs against {lo[f'{step}_us_per_vertex']:.2f} µs "
                                "(library stages from --json timing); end_to_end.py"))
                per = scale["bytes_per_vertex"][step]
                rows.append(row(f"{step} peak RSS per vertex at {hi['vertices']:,}", per, targets["bytes_per_vertex"],
                                "bytes", per <= targets["bytes_per_vertex"],
                                f"{per * hi['vertices'] / 2**30:.2f} GiB (the process); end_to_end.py"))
        return rows, report
    except Exception as error:  # noqa: BLE001 - a script in progress: fall back, and say so
        print(f"end_to_end.py failed ({error.__class__.__name__}: {error}); measuring here instead",
              file=sys.stderr, flush=True)
        return None


# --------------------------------------------------------------------------- main


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats, no 10^7 (under a minute)")
    parser.add_argument("--json", help="also write every figure to this file")
    parser.add_argument("--keep", help="folder for the generated meshes (kept); default a temporary folder")
    parser.add_argument("--skip", default="", help="comma-separated parts to leave out: transform,catalogue,end,scale")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    quick = args.quick
    before = uptime()
    print(f"# issue 16 benchmark ({'quick' if quick else 'full'} mode)\n")
    print(f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; before: {before}")
    if quick:
        print("quick mode: transform at 10^6 (3 repeats), catalogue once, end to end at 10^5 vertices "
              "(targets are set at 10^6), no 10^7 step")
    print(flush=True)
    rows, details = [], {}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="meshmark-performance-") as scratch:
        folder = Path(args.keep or scratch)
        folder.mkdir(parents=True, exist_ok=True)
        if "transform" not in skip:
            rows += transform(3 if quick else 7)
            print(f"transform done ({time.perf_counter() - started:.0f} s)", file=sys.stderr, flush=True)
        if "catalogue" not in skip:
            work = folder / "catalogue"
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir()
            found, _ = catalogue(work, 1 if quick else 3)
            rows += found
            shutil.rmtree(work, ignore_errors=True)
            print(f"catalogue done ({time.perf_counter() - started:.0f} s)", file=sys.stderr, flush=True)
        measured = {}
        size, repeat = (10**5, 1) if quick else (10**6, 2)
        large = None if quick or "scale" in skip else 10**7
        done = None if "end" in skip else theirs(folder / "end_to_end", size, repeat, large)
        if done is not None:
            rows += done[0]
            details["end_to_end"] = done[1]
        elif "end" not in skip:
            found, measured = end_to_end(folder, size, repeat)
            rows += found
            if large:
                found, details["scale"] = scale(folder, measured, 1)
                rows += found
        print(f"end to end done ({time.perf_counter() - started:.0f} s)", file=sys.stderr, flush=True)
    after = uptime()
    print("| figure | measured | target | met | how |")
    print("|---|---:|---:|---|---|")
    for r in rows:
        comparison = "<=" if r["figure"].startswith(("transform", "meshmark", "embed", "detect", "peak")) else ">="
        met = "yes" if r["met"] else "**no**"
        print(f"| {r['figure']} | {r['value']:.2f} {r['unit']} | {comparison} {r['target']} | {met} | {r['note']} |")
    print(f"\nafter: {after}; {time.perf_counter() - started:.0f} s in all")
    if args.json:
        Path(args.json).write_text(json.dumps({"mode": "quick" if quick else "full", "before": before, "after": after,
                                               "figures": rows, "details": details}, indent=1, default=str))


if __name__ == "__main__":
    main()
