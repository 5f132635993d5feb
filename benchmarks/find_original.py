"""Finding a leak's original in a catalogue: retrieval, end-to-end identification, scale.

Run (the numbers of docs/catalogue.md, on a shared 2-core machine):

    nice python benchmarks/find_original.py retrieval --work /tmp/find-original --distractors 1200 --near 0 --seeds 3
    nice python benchmarks/find_original.py identify --work /tmp/find-original --distractors 200 --jobs 2 --candidates 5
    nice python benchmarks/find_original.py scale --work /tmp/find-original --sizes 30,100,300 --jobs 1
    nice python benchmarks/find_original.py scale --work /tmp/find-original --sizes 30,100,300 --query-only
    python benchmarks/find_original.py cut-directions

(the issue's build sizes are ``--sizes 100,1000,10000``, about 0.7 s of CPU per original here).

``retrieval``: the 17 shared originals (``../shared/meshes`` and ``../shared/catalogue``) plus
``--distractors`` shapes made from them (:func:`make_distractors`, described there), queried with
attacked copies of every original (every attack of :data:`ATTACKS`, ``--seeds`` seeds each,
each copy also rotated, scaled, moved and re-ordered at random): how often the true original is
first and in the top 5, for the chosen signature and the alternatives of :data:`SIGNATURES`.
``--near N`` adds N near variants (small deformations, local edits, an original with a small
object added) and reports them apart. Signatures are cached in ``--work``.

``identify``: the same originals indexed with ``meshmark index``; each watermarked with its own
message; every attacked copy of a marked original, renamed, found with ``meshmark detect
--catalogue``: how often the answer is right, wrong or none, its corrected p-value, and time.

``scale``: index build time at 10^2, 10^3 and 10^4 originals (small distinct meshes written as
files, built with ``Catalogue.build``), query time against 10^5 indexed originals (signatures
made by perturbing real ones), and the index size per original.
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from meshmark import attacks, io, signature as sg

SHARED = Path(os.environ.get("MESHMARK_SHARED_MESHES", Path(__file__).resolve().parents[2] / "shared" / "meshes")).parent

#: The issue's attacks (label -> attack spec); every copy is then also rotated, scaled, moved
#: and re-ordered ("+similarity+reorder"). Loop subdivision needs a 2-manifold mesh: on the
#: others (beetle, suzanne, dragon) sqrt(3) subdivision stands in, and the table says so.
ATTACKS = {
    "noise 0.3 %": "noise:0.003",
    "simplify 70 %": "simplify:0.7",
    "crop 30 %": "crop:0.3",
    "quantize 8 bits": "quantize:8",
    "Loop subdivision": "subdivide:method=loop",
    "smooth (Laplacian x30)": "smooth:iterations=30",
    "remesh (1 % edges)": "remesh",
}
#: Beyond the issue's list: harder crops, for the record.
EXTRA_ATTACKS = {
    "crop 50 %": "crop:0.5",
    "crop 30 % (a ball)": "crop:ratio=0.3,mode=region",
}
#: The part layout and shells of the first version (26 directions x 3 shares, 5 shells x 8
#: degrees, 3,160 bytes); the alternatives keep it, so that their signatures are those measured
#: before (and cached).
FIRST = dict(directions=26, fractions=(0.5, 0.65, 0.8), shells=(0.5, 0.8, 1.1, 1.5), degrees=8)
#: Signatures compared: the chosen one (sh with parts, refined) and the alternatives.
SIGNATURES = {
    "sh, parts, refined, cuts (chosen)": sg.SignatureSpec(),
    "sh, parts, refined": sg.SignatureSpec(),
    "sh, parts": sg.SignatureSpec(),
    # The same bytes spent on more cut directions, without cut pieces (a sweep of 9 layouts in
    # docs/catalogue.md; this one was its best).
    "sh, parts, refined (70 x 3 parts, 3 shells x 6)": sg.SignatureSpec(directions=70, shells=(0.8, 1.2), degrees=6),
    "sh, parts, refined (first: 26 x 3 parts, 5 shells x 8)": sg.SignatureSpec(**FIRST),
    "sh, global": sg.SignatureSpec(**dict(FIRST, directions=0)),
    "cdh, parts (26 x 3)": sg.SignatureSpec(descriptor="cdh", **FIRST),
    "cdh, global": sg.SignatureSpec(descriptor="cdh", **dict(FIRST, directions=0)),
    "d2, global": sg.SignatureSpec(descriptor="d2", **dict(FIRST, directions=0)),
}
CHOSEN = "sh, parts, refined, cuts (chosen)"
REFINED = {CHOSEN, "sh, parts, refined", "sh, parts, refined (70 x 3 parts, 3 shells x 6)",
           "sh, parts, refined (first: 26 x 3 parts, 5 shells x 8)"}
#: Rows whose queries also use the suspect's own cut pieces (``signature.describe_query``).
WITH_CUTS = {CHOSEN}
#: Originals that are one shape: a search that finds the other one of a pair has found it
#: (detection then needs the one that was marked; ``identify`` checks that).
SAME_SHAPE = [{"venus_head.ply", "venus_head.stl"}, {"beetle.obj", "beetle-alt.obj"}, {"bunny.obj", "bunny_lowres.off"}]
RERANK = 50  # candidates re-ranked by the refined distance


def originals():
    paths = sorted(glob.glob(str(SHARED / "meshes" / "*.*")) + glob.glob(str(SHARED / "catalogue" / "*.*")))
    paths = [Path(p) for p in paths if not p.endswith(".md")]
    if len(paths) < 17:
        sys.exit(f"expected the 17 shared originals under {SHARED}/meshes and {SHARED}/catalogue, found {len(paths)}")
    return paths


def same_shape(a, b):
    return a == b or any(a in group and b in group for group in SAME_SHAPE)


# --------------------------------------------------------------------------- distractors


def _unit_frame(vertices):
    """Centred, principal axes, bounding-box diagonal 1."""
    centred = vertices - vertices.mean(axis=0)
    _, axes = np.linalg.eigh(centred.T @ centred)
    return centred @ axes[:, ::-1] / np.linalg.norm(np.ptp(vertices, axis=0))


def _rotation(axis, angle):
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _vertex_normals(vertices, faces):
    normals = np.zeros_like(vertices)
    face_normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1), 1e-300)[:, None]


#: Strength ranges of the deformations: ``far`` makes visibly different shapes (the catalogue of
#: the targets), ``near`` variants that a cropped copy cannot tell from their original.
STRENGTHS = {
    "far": {"stretch": (1.3, 2.0), "bend": (60, 150), "twist": (90, 270), "taper": (0.6, 1.2), "field": (0.05, 0.10)},
    "near": {"stretch": (1.05, 1.2), "bend": (10, 30), "twist": (10, 40), "taper": (0.1, 0.3), "field": (0.01, 0.03)},
}


def _deform(kind, y, faces, rng, strength, bumps):
    if kind == "stretch":  # anisotropic scaling along random axes, the largest ratio in the range
        ratio = rng.uniform(*strength["stretch"])
        logs = rng.uniform(-1, 1, 3)
        logs = (logs - logs.min()) / (logs.max() - logs.min()) * np.log(ratio)
        turn = _rotation(rng.normal(size=3), rng.uniform(0, np.pi))
        return ((y @ turn) * np.exp(logs - logs.mean())) @ turn.T
    if kind == "field":  # smooth random displacement along the normals (Gaussian bumps)
        normals = _vertex_normals(y, faces)
        shift = np.zeros(len(y))
        for _ in range(rng.integers(*bumps)):
            centre, width = y[rng.integers(len(y))], rng.uniform(0.15, 0.3)
            shift += rng.choice([-1, 1]) * rng.uniform(*strength["field"]) * np.exp(-((y - centre) ** 2).sum(1) / (2 * width**2))
        return y + shift[:, None] * normals
    axis = rng.integers(2)  # along one of the two longest principal axes
    t = y[:, axis]
    u = (t - t.min()) / max(np.ptp(t), 1e-12) - 0.5
    a1, a2 = [k for k in range(3) if k != axis]
    y = y.copy()
    if kind == "twist":
        angle = np.radians(rng.uniform(*strength["twist"])) * u
        c, s = np.cos(angle), np.sin(angle)
        y[:, a1], y[:, a2] = c * y[:, a1] - s * y[:, a2], s * y[:, a1] + c * y[:, a2]
    elif kind == "taper":
        factor = 1 + rng.uniform(*strength["taper"]) * u
        y[:, a1] *= factor
        y[:, a2] *= factor
    else:  # bend the axis into a circular arc
        total = np.radians(rng.uniform(*strength["bend"]))
        radius = np.ptp(t) / total
        other = a1 if rng.random() < 0.5 else a2
        h = y[:, other]
        y[:, axis] = (radius - h) * np.sin(total * u) + t.mean()
        y[:, other] = radius - (radius - h) * np.cos(total * u)
    return y


def _piece(y, faces, share, rng):
    """The share of the vertices below a random plane, moved so the plane passes the origin."""
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    heights = y @ normal
    keep = heights <= np.quantile(heights, share)
    faces = faces[keep[faces].all(axis=1)]
    used = np.unique(faces)
    renumber = np.full(len(y), -1)
    renumber[used] = np.arange(len(used))
    piece = y[used]
    return piece - (piece @ normal).max() * normal, renumber[faces], normal


def make_distractors(bases, count, kind="far", seed=2024):
    """Distractor shapes made from the originals, as ``(label, vertices, faces)``.

    Each starts from an original decimated to at most 8,000 faces (originals in turn) and is
    then, with equal odds:

    - ``far`` (visibly different shapes): stretched along random axes (largest ratio 1.3-2),
      bent into an arc (60-150 degrees), twisted (90-270 degrees), tapered (0.6-1.2), or
      displaced along its normals by 8-12 smooth bumps (5-10 % of the diagonal), 40 % of them
      with a second of these deformations; or recombined: 30-50 % of it joined along the cut
      to 30-50 % of another original.
    - ``near`` (variants a crop cannot tell apart): the same deformations at a fifth of the
      strength (stretch 1.05-1.2, bend 10-30 degrees, 1-3 bumps of 1-3 %), or the whole original
      with a second, small original (20-40 % of its size) added beside it.

    Then 30 % are simplified by 30-70 % and 15 % subdivided (midpoint), so that resolution
    does not single out the originals.
    """
    rng = np.random.default_rng(seed)
    strength = STRENGTHS[kind]
    kinds = ["stretch", "bend", "twist", "taper", "field", "combine" if kind == "far" else "addon"]
    bumps = (8, 13) if kind == "far" else (1, 4)
    out = []
    for i in range(count):
        b = i % len(bases)
        name, vertices, faces = bases[b]
        other = rng.integers(len(bases) - 1)
        other += other >= b
        y = _unit_frame(vertices)
        chosen = kinds[rng.integers(len(kinds))]
        if chosen == "combine":
            y1, f1, n1 = _piece(y, faces, rng.uniform(0.3, 0.5), rng)
            y2, f2, n2 = _piece(_unit_frame(bases[other][1]), bases[other][2], rng.uniform(0.3, 0.5), rng)
            angle = np.arccos(np.clip(n2 @ -n1, -1, 1))
            y2 = y2 @ _rotation(np.cross(n2, -n1) + 1e-9 * rng.normal(size=3), angle).T  # the cuts face each other
            y, faces, label = np.concatenate([y1, y2]), np.concatenate([f1, f2 + len(y1)]), f"combined with {bases[other][0]}"
        elif chosen == "addon":
            small = _unit_frame(bases[other][1]) * rng.uniform(0.2, 0.4) + y[rng.integers(len(y))]
            y, faces, label = np.concatenate([y, small]), np.concatenate([faces, bases[other][2] + len(y)]), f"plus {bases[other][0]}"
        else:
            steps = [chosen] + ([kinds[rng.integers(5)]] if kind == "far" and rng.random() < 0.4 else [])
            for step in steps:
                y = _deform(step, y, faces, rng, strength, bumps)
            label = "+".join(steps)
        roll = rng.random()
        try:
            if roll < 0.3:
                y, faces = attacks.apply(f"simplify:ratio={rng.uniform(0.3, 0.7):.2f},preserve_topology=false", y, faces)
            elif roll < 0.45:
                y, faces = attacks.apply("subdivide:method=midpoint", y, faces)
        except Exception:  # noqa: BLE001 - a filter that refuses a shape leaves it as it is
            pass
        out.append((f"{name}: {label}", y, faces))
    return out


def load_bases():
    bases = []
    for path in originals():
        mesh = io.load_mesh(path)
        vertices, faces = mesh.vertices, mesh.faces
        if len(faces) > 8000:
            vertices, faces = attacks.apply(f"simplify:ratio={1 - 8000 / len(faces):.4f},preserve_topology=false",
                                            vertices, faces)
        bases.append((path.name, vertices, faces))
    return bases


def attacked_copies(seeds, extra=True, first=0):
    """Every original under every attack: ``(name, attack label, vertices, faces)``, seeds
    ``first`` .. ``first + seeds - 1``; the attack's failure on a mesh is replaced as
    :data:`ATTACKS` says."""
    table = dict(ATTACKS, **(EXTRA_ATTACKS if extra else {}))
    for i, path in enumerate(originals()):
        mesh = io.load_mesh(path)
        for label, spec in table.items():
            for seed in range(first, first + seeds):
                chain = spec + "+similarity+reorder"
                try:
                    vertices, faces = attacks.apply(chain, mesh.vertices, mesh.faces, seed=1000 * seed + i)
                except Exception:  # noqa: BLE001 - Loop needs a 2-manifold mesh
                    if "loop" not in spec:
                        raise
                    vertices, faces = attacks.apply(chain.replace("loop", "sqrt3"), mesh.vertices, mesh.faces,
                                                    seed=1000 * seed + i)
                yield path.name, label, vertices, faces


# --------------------------------------------------------------------------- retrieval


def _cached(work, name, make, near=0):
    """The arrays saved as ``name`` (``...-NEAR-SEEDS``), made and saved if missing; a cache
    made with more near variants serves fewer (they are made in order from one seed, so the
    first N of a larger set are the set of N)."""
    path = work / f"{name}.npz"
    if not path.is_file():
        stem, _, seeds = name.rpartition("-")
        stem = stem.rpartition("-")[0]
        larger = [p for p in work.glob(f"{stem}-*-{seeds}.npz") if int(p.stem.split("-")[-2]) >= near]
        if larger:
            with np.load(larger[0], allow_pickle=False) as data:
                return dict({k: data[k] for k in data.files}, near=data["near"][:near])
    return _cached_file(path, make)


def _signatures(items, spec, describe):
    out = []
    for _, vertices, faces in items:
        out.append(describe(vertices, faces, spec))
    return np.array(out)


def retrieval(args):
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    names = [p.name for p in originals()]
    made = {}

    def inputs():
        """The distractors, near variants, attacked copies and originals, made once and only when
        a signature is not cached."""
        if not made:
            print(f"building {args.distractors} distractors (far){' and ' + str(args.near) + ' near variants' if args.near else ''} ...", file=sys.stderr)
            bases = load_bases()
            made["far"] = make_distractors(bases, args.distractors, "far")
            made["near"] = make_distractors(bases, args.near, "near", seed=4048) if args.near else []
            print("attacking copies ...", file=sys.stderr)
            made["queries"] = list(attacked_copies(args.seeds))
            made["originals"] = [(p.name, m.vertices, m.faces) for p in originals() for m in [io.load_mesh(p)]]
        return made

    queries = query_labels(args.seeds)
    rows = {}
    chosen_rows = [label for label in SIGNATURES if not args.only or label in args.only.split(";")][:args.rows]
    for label, spec in ((label, SIGNATURES[label]) for label in chosen_rows):
        key = json.dumps(spec.to_dict(), sort_keys=True)
        tag = f"sig-{hashlib.sha256(key.encode()).hexdigest()[:12]}-{args.distractors}-{args.near}-{args.seeds}"
        t = time.perf_counter()
        data = _cached(work, tag, lambda: {
            "originals": sg.encode(_signatures(inputs()["originals"], spec, sg.describe)),
            "far": sg.encode(_signatures(inputs()["far"], spec, sg.describe)).reshape(args.distractors, spec.parts, spec.size),
            "near": sg.encode(_signatures(inputs()["near"], spec, sg.describe)).reshape(args.near, spec.parts, spec.size),
            "queries": np.array([sg.describe_suspect(v, f, spec) for _, _, v, f in inputs()["queries"]], dtype=np.float32),
        }, near=args.near)
        cuts = None
        if args.seed_offset:  # fresh copies (other seeds) against the same stored signatures
            fresh = _cached_file(work / f"queries-{tag}-from{args.seed_offset}-{_cut_parameters()}.npz",
                                 lambda: _fresh_queries(args.seeds, args.seed_offset, spec))
            data = dict(data, queries=fresh["whole"])
            made_cuts = fresh
        elif label in WITH_CUTS:
            # The query side only (the stored signatures are the same): cached apart.
            made_cuts = _cached_file(work / f"cuts-{tag}-{_cut_parameters()}.npz", lambda: _query_cuts(inputs()["queries"], spec))
        if label in WITH_CUTS:
            cuts = np.split(made_cuts["cuts"], np.cumsum(made_cuts["counts"])[:-1])
        print(f"{label}: signatures in {time.perf_counter() - t:.0f} s", file=sys.stderr)
        rows[label] = _rank(data, names, args.distractors, args.near, queries, spec, refine=label in REFINED, cuts=cuts)
    _print_retrieval(rows, queries, args)
    print(f"\n({time.perf_counter() - started:.0f} s; {platform.machine()}, {platform.python_version()})")


def _cut_parameters():
    """A short hash of the query-side cut parameters (``signature.CUT_*``), for the cache's name."""
    key = json.dumps([sg.CUT_ANGLES, sg.CUT_AZIMUTHS, sg.CUT_MIN_KEEP, sg.CUT_PLANES, "planes: trimmed fit, coplanar loops joined"])
    return hashlib.sha256(key.encode()).hexdigest()[:8]


def _cached_file(path, make):
    """The arrays saved at ``path``, made and saved if missing."""
    if path.is_file():
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    value = make()
    np.savez(path, **value)
    return value


def _fresh_queries(seeds, first, spec):
    """Whole descriptors and cut pieces of the copies made with seeds ``first`` ...: copies the
    parameters were not chosen on."""
    print(f"attacking copies (seeds {first} to {first + seeds - 1}) ...", file=sys.stderr)
    queries = [sg.describe_query(v, f, spec) for _, _, v, f in attacked_copies(seeds, first=first)]
    return {"whole": np.array([q.whole for q in queries], dtype=np.float32),
            "cuts": np.concatenate([q.cuts for q in queries]).astype(np.float32),
            "counts": np.array([len(q.cuts) for q in queries])}


def _query_cuts(queries, spec):
    """The cut pieces of every query (``signature.describe_query``), concatenated, and their counts."""
    pieces = [sg.describe_query(v, f, spec).cuts for _, _, v, f in queries]
    return {"cuts": np.concatenate(pieces).astype(np.float32), "counts": np.array([len(p) for p in pieces])}


def query_labels(seeds, extra=True):
    """``(name, attack label)`` of :func:`attacked_copies`, in its order, without attacking."""
    table = dict(ATTACKS, **(EXTRA_ATTACKS if extra else {}))
    return [(path.name, label) for path in originals() for label in table for _ in range(seeds)]


def _rank(data, names, far, near, queries, spec, refine, cuts=None):
    """For each query (``(name, attack)``), the rank of its original (or a same-shape twin)
    against originals plus ``far`` distractors, and against originals plus ``near`` variants
    (counts), ranked as ``Catalogue.query`` ranks (``signature.query_distances``)."""
    out = {}
    for set_name, distractors in (("far", far), ("near", near)):
        if set_name == "near" and not distractors:
            continue
        stored = np.concatenate([data["originals"], data[set_name]]) if distractors else data["originals"]
        norms = sg.squared_norms(stored)
        ranks, times = [], []
        for k, ((name, attack), whole) in enumerate(zip(queries, data["queries"])):
            query = sg.Query(whole, cuts[k]) if cuts is not None else whole
            t = time.perf_counter()
            d = sg.query_distances(query, stored, spec, norms, rerank=RERANK if refine else 0)
            times.append(time.perf_counter() - t)
            order = np.argsort(d, kind="stable")
            rank = next(r for r, j in enumerate(order) if j < len(names) and same_shape(names[j], name))
            exact = next(r for r, j in enumerate(order) if j < len(names) and names[j] == name)
            ranks.append((attack, rank, exact))
        out[set_name] = (ranks, float(np.median(times)))
    return out


def _print_retrieval(rows, queries, args):
    attacks_seen = list(dict.fromkeys(a for _, a in queries))
    issue = [a for a in attacks_seen if a in ATTACKS]
    for set_name, title in (("far", f"17 originals + {args.distractors} distractors"),
                            ("near", f"17 originals + {args.near} near variants")):
        if not any(set_name in r for r in rows.values()):
            continue
        seeds = f"seeds {args.seed_offset} to {args.seed_offset + args.seeds - 1}" if args.seed_offset else f"{args.seeds} seeds"
        print(f"\n### {title}: true original first / in the top 5 ({seeds} x 17 originals per attack)\n")
        print("| signature | " + " | ".join(attacks_seen) + " | issue's attacks | median query (ms) |")
        print("|---|" + "---:|" * (len(attacks_seen) + 2))
        for label, result in rows.items():
            if set_name not in result:
                continue
            ranks, median = result[set_name]
            cells = []
            for attack in attacks_seen + ["__issue"]:
                chosen = [r for a, r, _ in ranks if (a in issue if attack == "__issue" else a == attack)]
                cells.append(f"{100 * np.mean([r == 0 for r in chosen]):.0f} / {100 * np.mean([r < 5 for r in chosen]):.0f}")
            print(f"| {label} | " + " | ".join(cells) + f" | {1000 * median:.0f} |")
        # How many candidates the detector must try (meshmark detect --candidates): the share of
        # the issue's attacked copies whose original is within the first k, for the chosen one.
        ranks = rows[CHOSEN][set_name][0] if CHOSEN in rows and set_name in rows[CHOSEN] else []
        chosen = np.array([r for a, r, _ in ranks if a in issue])
        if len(chosen):
            print(f"\n{CHOSEN}, the issue's attacks ({len(chosen)} copies): true original within the first k: "
                  + ", ".join(f"k={k} {100 * np.mean(chosen < k):.1f} %" for k in (1, 2, 3, 5, 10, 20, 50))
                  + f"; largest rank {chosen.max() + 1}")


# --------------------------------------------------------------------------- identify

KEY = "find-original benchmark key"
FORMATS = (".ply", ".obj", ".off")


def meshmark_cli(*args, check=True):
    """The command line in a fresh process: (exit code, stdout, seconds)."""
    command = [sys.executable, "-c", "from meshmark.cli import main; main()", *map(str, args)]
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    # Exit 2 with a JSON report: some suspects failed, and the report lists them.
    if check and done.returncode not in (0, 1) and not (done.returncode == 2 and done.stdout.startswith("{")):
        sys.exit(f"meshmark {' '.join(map(str, args))} failed: {done.stderr.strip()}")
    return done.returncode, done.stdout, time.perf_counter() - started


def identification(args):
    """Index the originals (plus distractor files), watermark every original, leak attacked and
    renamed copies, and find each one's original with ``meshmark detect --catalogue``."""
    import meshmark

    work = Path(args.work) / "identify"
    # The originals, distractors and their index are kept from run to run (re-indexing them is
    # then incremental: nothing changed, nothing recomputed); the rest is made again.
    for folder in ("distractors", "marked", "found", "unmarked"):
        if (work / folder).exists():
            shutil.rmtree(work / folder)
    for folder in ("originals", "distractors", "marked", "found", "unmarked"):
        (work / folder).mkdir(parents=True, exist_ok=True)
    paths = originals()
    for path in paths:  # copies, so that the index names files of this run
        if not (work / "originals" / path.name).is_file():
            shutil.copyfile(path, work / "originals" / path.name)
    bases = load_bases()
    for i, (label, vertices, faces) in enumerate(make_distractors(bases, args.distractors, "far")):
        io.write_mesh(work / "distractors" / f"shape{i:05d}.ply", vertices, faces)
    code, out, seconds = meshmark_cli("index", work / "originals", work / "distractors", "-o", work / "catalogue.mmi",
                                      "--jobs", args.jobs, "--json")
    print(f"index of {len(paths)} originals + {args.distractors} distractors: {seconds:.1f} s "
          f"({json.loads(out)['computed']} signatures, {args.jobs} jobs)")
    truth, bits, unmarkable = {}, {}, {}
    for path in paths:
        try:
            for n_bits in (64, 32, 16):
                try:
                    marked = meshmark.embed(str(work / "originals" / path.name), KEY, bits=n_bits)
                    break
                except meshmark.ParameterError:
                    continue
            marked.save(work / "marked" / path.name)
            bits[path.name] = n_bits
        except meshmark.MeshmarkError as error:  # e.g. a flat mesh, where no ray reads a mark
            unmarkable[path.name] = str(error).split(": ", 1)[-1][:160]
    for name, why in unmarkable.items():
        print(f"not watermarked (so not leaked): {name}: {why}")
    n = 0
    for name, attack, vertices, faces in attacked_marked(work / "marked", args.seeds):
        leak = work / "found" / f"leak_{n:04d}{FORMATS[n % len(FORMATS)]}"
        io.write_mesh(leak, vertices, faces)
        truth[leak.name] = (name, attack)
        n += 1
    for i, path in enumerate(paths):  # unmarked copies: nobody's watermark is in them
        mesh = io.load_mesh(path)
        vertices, faces = attacks.apply(ATTACKS["noise 0.3 %"] + "+similarity+reorder", mesh.vertices, mesh.faces, seed=i)
        leak = work / "unmarked" / f"copy_{i:04d}.ply"
        io.write_mesh(leak, vertices, faces)
        truth[leak.name] = (None, "unmarked, noise 0.3 %")
    rows = {}
    for folder in ("found", "unmarked"):
        code, out, seconds = meshmark_cli("detect", work / folder, "--catalogue", work / "catalogue.mmi", "--key", KEY,
                                          "--record", work / "marked", "--jobs", args.jobs, "--json",
                                          "--candidates", args.candidates)
        report = json.loads(out)
        for failure in report["failures"]:
            print(f"failed: {failure['error']}")
        for result in report["results"]:
            name, attack = truth[Path(result["input"]).name]
            found = None if result["original"] is None else Path(result["original"]).name
            verdict = ("right" if found == name else "twin" if found and name and same_shape(found, name)
                       and found.split(".")[0] == name.split(".")[0] else "wrong" if found else "none")
            row = rows.setdefault(attack, {"right": 0, "twin": 0, "wrong": 0, "none": 0, "p": [], "ran": [], "s": []})
            row[verdict] += 1
            row["ran"].append(result["ran"])
            row["s"].append(result["timing"]["identify_signature"] + result["timing"]["identify_detection"])
            if found:
                row["p"].append(result["p_false_positive"])
        print(f"meshmark detect {folder}/ --catalogue: {seconds:.0f} s for {len(report['results'])} suspects")
    print(f"\n{len(bits)} originals watermarked ({', '.join(f'{k}: {v} bits' for k, v in bits.items() if v != 64) or 'all 64 bits'}), "
          f"{args.distractors} distractor files in the index, --candidates {args.candidates}, --false-alarm 1e-6\n")
    print("| copies | right original | its twin | wrong original | none | largest corrected p | detections run (mean) | seconds per suspect (median) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for attack, row in rows.items():
        total = row["right"] + row["twin"] + row["wrong"] + row["none"]
        worst = f"{max(row['p']):.1e}" if row["p"] else "-"
        print(f"| {attack} ({total}) | {row['right']} | {row['twin']} | {row['wrong']} | {row['none']} | {worst} | "
              f"{np.mean(row['ran']):.1f} | {np.median(row['s']):.2f} |")


def attacked_marked(folder, seeds):
    """The issue's attacks on every watermarked original, renamed later by the caller."""
    for i, path in enumerate(originals()):
        if not (Path(folder) / path.name).is_file():
            continue
        mesh = io.load_mesh(Path(folder) / path.name)
        for label, spec in ATTACKS.items():
            for seed in range(seeds):
                chain = spec + "+similarity+reorder"
                try:
                    vertices, faces = attacks.apply(chain, mesh.vertices, mesh.faces, seed=1000 * seed + i + 7)
                except Exception:  # noqa: BLE001 - Loop needs a 2-manifold mesh
                    if "loop" not in spec:
                        raise
                    vertices, faces = attacks.apply(chain.replace("loop", "sqrt3"), mesh.vertices, mesh.faces,
                                                    seed=1000 * seed + i + 7)
                yield path.name, label, vertices, faces


# --------------------------------------------------------------------------- scale


def cut_directions(args):
    """Why crops miss: a part's descriptor against the cut's direction and share.

    Each named original cut at random (30 % of its vertices removed by a plane, as ``crop:0.3``
    does, without moving it); the copy's whole descriptor against the original's part cut
    along the true direction at the copy's area share (the same surface), along the true
    direction at the stored shares, along the nearest stored direction at the copy's share,
    and the nearest stored part (what the index compares).
    """
    spec = sg.SignatureSpec()
    stored_directions = sg.sphere_directions(spec.directions)

    def part(points, weights, direction, share):
        order = np.argsort(-(points - weights @ points) @ direction, kind="stable")
        kept = order[:int(np.searchsorted(np.cumsum(weights[order]), share)) + 1]
        offsets, w = sg._normalised(points[kept], weights[kept], np.zeros(len(kept), dtype=np.int64), 1)
        return np.sqrt(sg.DESCRIPTORS.get(spec.descriptor).compute(offsets, w, np.zeros(len(kept), dtype=np.int64), 1, spec)[0])

    print("| original | area kept | degrees to the nearest stored direction | same cut | true direction, stored shares | "
          "nearest stored direction, same share | nearest stored part |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(args.seed)
    for name in args.names.split(","):
        path = next(p for p in originals() if p.name == name)
        mesh = io.load_mesh(path)
        vertices, faces = mesh.vertices, mesh.faces
        points, weights = sg.surface_points(vertices, faces, spec.points)
        roots = np.sqrt(sg.describe(vertices, faces, spec))
        areas = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                              vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
        for _ in range(args.cuts):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            keep = np.ones(len(vertices), dtype=bool)
            keep[np.argsort(vertices @ direction, kind="stable")[:round(0.3 * len(vertices))]] = False
            kept_faces = keep[faces].all(axis=1)
            share = areas[kept_faces].sum() / areas.sum()
            query = sg.describe_suspect(vertices, faces[kept_faces], spec)
            nearest = stored_directions[np.argmax(stored_directions @ direction)]
            angle = np.degrees(np.arccos(np.clip(nearest @ direction, -1, 1)))
            same = np.linalg.norm(part(points, weights, direction, share) - query)
            stored_shares = min(np.linalg.norm(part(points, weights, direction, f) - query) for f in spec.fractions)
            nearest_share = np.linalg.norm(part(points, weights, nearest, share) - query)
            best = np.sqrt(((roots - query) ** 2).sum(axis=1)).min()
            print(f"| {name} | {share:.3f} | {angle:.1f} | {same:.4f} | {stored_shares:.4f} | {nearest_share:.4f} | {best:.4f} |")


def _cpu_seconds():
    """CPU time of this process and of its finished children (worker processes): on a shared
    machine the wall time also counts the waits for a core."""
    usage = os.times()
    return usage.user + usage.system + usage.children_user + usage.children_system


def scale(args):
    """Build time at several catalogue sizes, query time and index size at 10^5 originals."""
    from meshmark import batch
    from meshmark.catalogue import Catalogue, Entry
    from meshmark.demo import demo_mesh

    work = Path(args.work) / "scale"
    meshes = work / "meshes"
    meshes.mkdir(parents=True, exist_ok=True)
    sizes = [int(s) for s in args.sizes.split(",")]
    for i in range(max(sizes)):  # small distinct blobs (162 vertices), written once
        path = meshes / f"asset{i:06d}.ply"
        if not path.is_file():
            io.write_mesh(path, *demo_mesh(subdivisions=2, seed=100_000 + i))
    files = sorted(meshes.iterdir())
    print("| originals | build (s) | per original (ms) | build CPU (s) | CPU per original (ms) | index size (bytes per original) |")
    print("|---:|---:|---:|---:|---:|---:|")
    largest = None
    if args.query_only:  # the query at 10^5 only, from the index of the largest size built before
        sizes, largest = [], Catalogue.load(work / f"c{max(int(s) for s in args.sizes.split(','))}.mmi")
    for size in sizes:
        started, cpu = time.perf_counter(), _cpu_seconds()
        with batch.make_executor("processes", workers=args.jobs) if args.jobs > 1 else batch.make_executor("serial") as executor:
            catalogue = Catalogue.build(files[:size], executor=executor)
        seconds, cpu = time.perf_counter() - started, _cpu_seconds() - cpu
        catalogue.save(work / f"c{size}.mmi")
        per = os.path.getsize(work / f"c{size}.mmi") / size
        # Pool workers are the forkserver's children, not this process's: their CPU time is not
        # visible here, so only a serial build states it.
        cpu_cells = f"{cpu:.1f} | {1000 * cpu / size:.1f}" if args.jobs == 1 else "- | -"
        print(f"| {size:,} | {seconds:.1f} | {1000 * seconds / size:.1f} | {cpu_cells} | {per:,.0f} |", flush=True)
        largest = catalogue
    # 10^5 originals: the real signatures, perturbed, under realistic paths.
    rng = np.random.default_rng(5)
    copies = -(-args.originals // len(largest))
    stored = np.concatenate([largest.signatures] + [
        np.clip(largest.signatures.astype(np.int16) + rng.integers(-6, 7, size=largest.signatures.shape), 0, 255).astype(np.uint8)
        for _ in range(copies - 1)])[:args.originals]
    big = Catalogue(largest.spec)
    big.entries = [Entry(f"/data/catalogue/family{i // 1000:03d}/asset{i:06d}.ply", f"{i:064x}", f"{i + 1:064x}", 10_000 + i,
                         1_700_000_000_000_000_000 + i, 162, 320) for i in range(args.originals)]
    big.signatures = stored
    big.save(work / "big.mmi")
    size = os.path.getsize(work / "big.mmi")
    started = time.perf_counter()
    big = Catalogue.load(work / "big.mmi")
    loaded = time.perf_counter() - started
    big.query_descriptor(np.sqrt(np.full(big.spec.size, 1 / big.spec.size)), top=5)  # the norms, once per load
    prepared = time.perf_counter() - started
    times, cpu = [], []
    for name, attack, vertices, faces in attacked_copies(1, extra=False):
        started, used = time.perf_counter(), time.process_time()
        big.query((vertices, faces), top=5)
        times.append(time.perf_counter() - started)
        cpu.append(time.process_time() - used)
    print(f"\n{args.originals:,} originals: index {size / 1e6:.0f} MB ({size / args.originals:,.0f} bytes per original), "
          f"load {loaded:.2f} s (+{prepared - loaded:.2f} s once for the norms); query of one suspect (its signature "
          f"and the ranking, top 5 after re-ranking 50): median {np.median(times):.3f} s, 90th percentile "
          f"{np.quantile(times, 0.9):.3f} s, largest {max(times):.3f} s; CPU time median {np.median(cpu):.3f} s, 90th "
          f"percentile {np.quantile(cpu, 0.9):.3f} s, largest {max(cpu):.3f} s; over {len(times)} attacked copies of the "
          f"shared meshes ({platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f})")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("retrieval")
    r.add_argument("--work", required=True)
    r.add_argument("--distractors", type=int, default=1200)
    r.add_argument("--near", type=int, default=0)
    r.add_argument("--seeds", type=int, default=3)
    r.add_argument("--seed-offset", type=int, default=0,
                   help="query copies made with seeds from this one on (the stored signatures stay those cached)")
    r.add_argument("--rows", type=int, default=len(SIGNATURES), help="only the first ROWS signatures of the table")
    r.add_argument("--only", default="", help="only these signatures of the table (labels separated by ';')")
    r.set_defaults(run=retrieval)
    i = sub.add_parser("identify")
    i.add_argument("--work", required=True)
    i.add_argument("--distractors", type=int, default=1200)
    i.add_argument("--seeds", type=int, default=1)
    i.add_argument("--jobs", type=int, default=2)
    i.add_argument("--candidates", type=int, default=5)
    i.set_defaults(run=identification)
    c = sub.add_parser("cut-directions")
    c.add_argument("--names", default="horse.ply,suzanne.obj,beetle.obj,cheburashka.obj")
    c.add_argument("--cuts", type=int, default=4)
    c.add_argument("--seed", type=int, default=5)
    c.set_defaults(run=cut_directions)
    s = sub.add_parser("scale")
    s.add_argument("--work", required=True)
    s.add_argument("--sizes", default="100,1000,10000")
    s.add_argument("--originals", type=int, default=100_000)
    s.add_argument("--jobs", type=int, default=2)
    s.add_argument("--query-only", action="store_true", help="only the query at --originals, from the largest index built before")
    s.set_defaults(run=scale)
    args = parser.parse_args()
    args.run(args)


if __name__ == "__main__":
    main()
