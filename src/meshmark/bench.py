"""Benchmark grids: meshes x schemes x modes x strengths x attacks x trials, resumable.

Every grid point embeds a keyed watermark, attacks the watermarked copy, detects, and appends
one row to ``results.csv`` in the output folder. A restart skips every row already there (keyed
by all grid coordinates), so a long run can be stopped and continued. At the end the rows of the
grid are summarised as Markdown tables (``summary.md``), the paper's threshold calibration beside
the exact analytic false-positive probability (``calibration.md``), the issue's targets marked
met or missed (``targets.md``), PNG plots (``plots/``) and pictures of the first mesh
(``renders/``). A grid of two or more schemes also gets them side by side (``side_by_side.md``
and ``plots/side_by_side_*.png``): the first scheme's settings beside every other scheme's at
the same strength token, per mesh and attack, with the ratio of their BERs and the timings of
the same run; ``--doc FILE`` writes that into a Markdown file too (the ``compare`` grid does it
for docs/results.md).

Besides the watermarked copies, each embedding gets control trials that must not be detected:
the unwatermarked original (as it is and lightly noised) and the watermarked copy read with a
wrong key.

Strength tokens (``--strengths``): a number is the target RMS vertex displacement over the bbox
diagonal (the schemes' ``strength``); ``alpha=A`` is the paper's multiplicative factor (paper
mode only); ``mrms=M`` scales the strength per mesh until the measured MRMS is ``M`` (the
field's distortion measure, Wang et al. 2010).

Run ``meshmark bench --grid ci`` (or, before cli.py registers it,
``python -c "from meshmark.bench import bench_command; bench_command()" --grid ci``).
"""
from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import re
import shlex
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import click
import numpy as np

from . import api, attacks, meshio, render, schemes, statistics
from .errors import MeshmarkError, ParameterError

# Meshes with fewer vertices than this carry 16 bits by default, larger ones 64: robustness
# follows slots per bit (DESIGN.md, "Lessons"), and the small meshes have few slots.
SMALL_MESH_VERTICES = 12_000
SMALL_MESH_BITS, LARGE_MESH_BITS = 16, 64
MESH_SUFFIXES = (".ply", ".obj", ".off", ".glb", ".stl")  # indexed formats before STL soups
FALSE_ALARM = api.DEFAULT_FALSE_ALARM
PAPER_THRESHOLD = 0.5  # the paper's correlation threshold ThrD
MRMS_BUDGET = 1e-4  # the distortion budget: MRMS <= 0.01 % of the bbox diagonal
ALPHA_MODES = ("paper",)  # the paper's multiplicative factor applies to its own rule only

# Grid coordinates: together they identify a row, and a restart skips rows already written.
KEY_COLUMNS = ("mesh", "bits", "scheme", "mode", "strength", "kind", "attack", "spec", "trial")
COLUMNS = KEY_COLUMNS + (
    "family", "x", "vertices", "slots_per_bit", "scale", "rms", "mrms", "hausdorff",
    "detected", "correlation", "ber", "p_false_positive", "tampered_fraction", "readable_fraction",
    "embed_seconds", "attack_seconds", "detect_seconds", "code", "error",
    # Added later (older results files lack them and read as empty): how many embeddings the
    # MRMS search made, the scheme's own time for the one kept, and the registration's share of
    # detect_seconds.
    "embed_calls", "embed_once_seconds", "register_seconds",
)
FLOAT_COLUMNS = ("x", "slots_per_bit", "scale", "rms", "mrms", "hausdorff", "correlation", "ber",
                 "p_false_positive", "tampered_fraction", "readable_fraction", "embed_seconds",
                 "attack_seconds", "detect_seconds", "embed_calls", "embed_once_seconds", "register_seconds")


# ---------------------------------------------------------------------------------------------
# Grid description


@dataclass(frozen=True)
class Case:
    """One attack of a grid.

    Attributes
    ----------
    label : str
        Short name, unique in a grid (a table row).
    spec : str
        Attack chain for :func:`meshmark.attacks.apply`; empty for the unattacked copy.
    family : str
        The curve this attack belongs to (``"simplification (% faces removed)"``).
    x : float or None
        Its position on that curve; None for attacks without a scale.
    """

    label: str
    spec: str
    family: str = ""
    x: float | None = None


# The attacks of the built-in grids. Tables, plots and targets find them by these labels; the
# x-values are percentages, iterations or bits, as the family's name says.


def _pct(value):
    return f"{100 * value:g}%"


def none_case():
    return Case("none", "", "none")


def noise_case(amplitude, relative_to="mean"):
    reference = "largest" if relative_to == "max" else "mean"
    suffix = " of largest distance" if relative_to == "max" else ""
    return Case(f"noise {_pct(amplitude)}{suffix}", f"noise:amplitude={amplitude:g},relative_to={relative_to}",
                f"noise (% of {reference} distance)", 100 * amplitude)


def smooth_case(iterations):
    return Case(f"smooth {iterations}", f"smooth:iterations={iterations},lam=0.03",
                "smoothing (iterations, lambda 0.03)", iterations)


def quantize_case(bits):
    return Case(f"quantize {bits} bits", f"quantize:bits={bits}", "quantization (bits)", bits)


def subdivide_case(method):
    return Case(f"subdivide {method}", f"subdivide:method={method}", "subdivision")


def simplify_case(ratio):
    return Case(f"simplify {_pct(ratio)}", f"simplify:ratio={ratio:g}", "simplification (% faces removed)", 100 * ratio)


def crop_case(ratio, noise=None):
    if noise is None:
        return Case(f"crop {_pct(ratio)}", f"crop:ratio={ratio:g}", "cropping (% vertices removed)", 100 * ratio)
    return Case(f"crop {_pct(ratio)} + noise {_pct(noise)}",
                f"crop:ratio={ratio:g}+noise:amplitude={noise:g},relative_to=max",
                f"cropping + noise {_pct(noise)} of largest distance (% vertices removed)", 100 * ratio)


def similarity_case():
    return Case("similarity", "similarity", "geometry")


def reorder_case():
    return Case("reorder", "reorder", "connectivity")


def case_from_spec(spec):
    """A :class:`Case` for a user's spec: labelled by the spec, on the curve of its first
    step's attack, at the value of that step's main parameter."""
    steps = attacks.parse(spec)
    name, params = steps[0]
    main = attacks.get(name).main
    value = params.get(main) if main else None
    x = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None
    return Case(spec.strip(), spec.strip(), "+".join(n for n, _ in steps), x)


# Controls: (kind, attack) pairs every embedding gets; none of them may be detected.
CONTROLS = (("unwatermarked", none_case()), ("unwatermarked", noise_case(0.001)), ("wrong_key", none_case()))


@dataclass(frozen=True)
class Grid:
    """A named benchmark grid.

    ``settings`` are (mode, strength token) pairs; ``bits`` None picks 16 or 64 bits by mesh size.
    """

    name: str
    meshes: tuple
    attacks: tuple
    settings: tuple = (("paper", "alpha=0.03"), ("additive", "1e-4"))
    schemes: tuple = ("bnbw",)
    bits: tuple | None = None
    trials: int = 1
    controls: tuple = CONTROLS
    description: str = ""


PAPER_MESHES = ("bunny", "horse", "venus_head", "dragon_10k")
# Every shared mesh that loads: the 64-bit ones first, then those under 12,000 vertices (16 bits).
# The meshes the robustness targets name: 64 bits on the first three, 16 on the small ones.
TARGET_MESHES = ("bunny", "horse", "venus_head", "dragon_10k", "fandisk", "spot", "teapot")
COMPARE_MESHES = ("bunny", "horse", "venus_head", "dragon", "dragon_10k", "fandisk", "teapot", "bunny_lowres", "spot")
# The protocol of Wang, Lavoue, Denis and Baskurt (2010).
BENCHMARK_ATTACKS = (
    none_case(), *(noise_case(a) for a in (0.0005, 0.001, 0.003, 0.005)), *map(smooth_case, (5, 10, 30, 50)),
    *map(quantize_case, (11, 10, 9, 8, 7)), *map(subdivide_case, ("midpoint", "sqrt3", "loop")),
    *map(simplify_case, (0.1, 0.3, 0.5, 0.7)), *map(crop_case, (0.1, 0.3, 0.5, 0.7)),
    similarity_case(), reorder_case(),
)
# The paper's alpha, the additive 1e-4 RMS, and both modes at the MRMS budget.
PAPER_SETTINGS = (("paper", "alpha=0.03"), ("paper", "mrms=1e-4"), ("additive", "1e-4"), ("additive", "mrms=1e-4"))

GRIDS = {
    "paper": Grid(
        "paper",
        PAPER_MESHES,
        (none_case(), *map(simplify_case, (0.3, 0.5, 0.7)), *(crop_case(r, 0.003) for r in (0.3, 0.5, 0.7)),
         *(noise_case(a, "max") for a in (0.003, 0.006, 0.012)), similarity_case()),
        PAPER_SETTINGS,
        schemes=("bnbw", "cho2007"),
        description="The paper's Table 1 (simplification), Table 2 (cropping + 0.3 % noise) and Figure 4 "
                    "(noise relative to the largest distance).",
    ),
    "benchmark": Grid(
        "benchmark",
        PAPER_MESHES,
        BENCHMARK_ATTACKS,
        PAPER_SETTINGS,
        schemes=("bnbw", "cho2007"),
        description="The protocol of the 3D mesh watermarking benchmark (Wang, Lavoue, Denis and Baskurt 2010).",
    ),
    "compare": Grid(
        "compare",
        COMPARE_MESHES,
        BENCHMARK_ATTACKS,
        (("additive", "mrms=1e-4"),),
        schemes=("bnbw", "cho2007"),
        description="bnbw (additive) beside cho2007 at the same measured distortion (MRMS 1e-4 of the bbox "
                    "diagonal), every shared mesh, the benchmark's attacks, timings from the same run.",
    ),
    "targets": Grid(
        "targets",
        TARGET_MESHES,
        (none_case(), simplify_case(0.7), crop_case(0.7, 0.003), noise_case(0.005), smooth_case(50),
         quantize_case(8), subdivide_case("loop"), similarity_case(), reorder_case()),
        (("additive", "mrms=1e-4"),),
        trials=3,
        description="The robustness issue's targets: the meshes it names, its attacks, the additive mode at the MRMS "
                    "budget, three trials.",
    ),
    "ci": Grid(
        "ci",
        ("venus_head", "dragon_10k"),
        (none_case(), similarity_case(), noise_case(0.003, "max"), simplify_case(0.5),
         crop_case(0.5, 0.003), smooth_case(10)),
        description="A few minutes: two meshes, six attacks, one trial.",
    ),
}


def parse_strength(token):
    """Normalise a strength token: ``"1e-4"`` -> ``"0.0001"``, ``"alpha=.03"`` -> ``"alpha=0.03"``,
    ``"mrms=1e-4"`` -> ``"mrms=0.0001"``; raise ParameterError otherwise."""
    text = str(token).strip().lower()
    kind, _, value = text.rpartition("=")
    if kind not in ("", "alpha", "mrms"):
        raise ParameterError(f"strength must be a number, alpha=A or mrms=M, got {token!r}")
    try:
        number = float(value)
    except ValueError:
        raise ParameterError(f"strength must be a number, alpha=A or mrms=M, got {token!r}") from None
    if not number > 0:
        raise ParameterError(f"strength must be positive, got {token!r}")
    return f"{kind}={number!r}" if kind else repr(number)


def strength_label(token):
    """How a strength token reads in tables: ``RMS 1e-4``, ``alpha 0.03``, ``MRMS 1e-4``."""
    kind, _, value = token.rpartition("=")
    return f"{ {'': 'RMS', 'alpha': 'alpha', 'mrms': 'MRMS'}[kind]} {float(value):g}"


def _split(text, separator=","):
    return tuple(item.strip() for item in text.split(separator) if item.strip()) if text else None


def build_grid(name="ci", *, meshes=None, attacks_=None, modes=None, strengths=None, bits=None, trials=None,
               schemes_=None):
    """A built-in grid with overrides.

    Parameters
    ----------
    name : str
        ``paper``, ``benchmark``, ``compare`` or ``ci``.
    meshes, modes, strengths, schemes_ : sequence of str, optional
        Replace the grid's. Giving ``modes`` or ``strengths`` crosses them with the grid's other
        list; combinations a mode cannot take (``alpha`` outside paper mode) are left out.
    attacks_ : sequence of str, optional
        Attack specs (labelled by themselves); ``none`` is the unattacked copy.
    bits : sequence of int, optional
        Payload lengths, crossed with the meshes (default: 16 or 64 by mesh size).
    trials : int, optional
    """
    if name not in GRIDS:
        raise ParameterError(f"unknown grid {name!r}; known grids: {', '.join(GRIDS)}")
    grid = GRIDS[name]
    changes = {}
    if meshes:
        changes["meshes"] = tuple(meshes)
    if attacks_:
        changes["attacks"] = tuple(none_case() if s.strip() in ("", "none") else case_from_spec(s) for s in attacks_)
    if modes or strengths:
        modes = tuple(modes or dict.fromkeys(m for m, _ in grid.settings))
        strengths = tuple(map(parse_strength, strengths or dict.fromkeys(s for _, s in grid.settings)))
        settings = [(m, s) for m in modes for s in strengths if m in ALPHA_MODES or not s.startswith("alpha=")]
        if not settings:
            raise ParameterError("no valid mode and strength combination (alpha=A needs mode paper)")
        changes["settings"] = tuple(settings)
    if bits:
        try:
            changes["bits"] = tuple(int(b) for b in bits)
        except ValueError:
            raise ParameterError(f"bits must be whole numbers, got {', '.join(bits)}") from None
    if trials is not None:
        if trials < 1:
            raise ParameterError(f"trials must be at least 1, got {trials}")
        changes["trials"] = trials
    if schemes_:
        changes["schemes"] = tuple(schemes_)
    grid = replace(grid, **changes)
    settings = tuple((m, parse_strength(s)) for m, s in grid.settings)
    labels = [c.label for c in grid.attacks]
    if len(set(labels)) != len(labels):
        raise ParameterError(f"attack labels repeat in grid {name}: {labels}")
    for case in grid.attacks:
        if case.spec:
            attacks.parse(case.spec)  # fail before hours of work, not in the middle
    for scheme in grid.schemes:
        schemes.get(scheme)
    return replace(grid, settings=settings)


# ---------------------------------------------------------------------------------------------
# Meshes


def default_mesh_dir():
    """``$MESHMARK_SHARED_MESHES``, else ``../shared/meshes`` beside the repository."""
    if os.environ.get("MESHMARK_SHARED_MESHES"):
        return Path(os.environ["MESHMARK_SHARED_MESHES"])
    beside_repo = Path(__file__).resolve().parents[2].parent / "shared" / "meshes"
    return beside_repo if beside_repo.is_dir() else Path.cwd().parent / "shared" / "meshes"


@dataclass
class Mesh:
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    data: object  # what embed and detect are given (a MeshData keeps the file's identity)


def load_named_mesh(name, mesh_dir=None):
    """A mesh by name: ``demo`` (or ``demo:N`` for N subdivisions), a file in ``mesh_dir``
    with or without its suffix, or a path."""
    from .demo import demo_mesh

    if name == "demo" or name.startswith("demo:"):
        subdivisions = int(name.partition(":")[2] or 6)
        v, f = demo_mesh(subdivisions=subdivisions)
        return Mesh(name, v, f, (v, f))
    folder = Path(mesh_dir) if mesh_dir else default_mesh_dir()
    candidates = [Path(name), folder / name] + [folder / (name + suffix) for suffix in MESH_SUFFIXES]
    for path in candidates:
        if path.is_file():
            data = meshio.load_mesh(path)
            return Mesh(name, data.vertices, data.faces, data)
    raise ParameterError(f"mesh {name!r} not found in {folder} (tried {', '.join(p.name for p in candidates[1:])}); "
                         "set --mesh-dir or MESHMARK_SHARED_MESHES")


def default_bits(n_vertices):
    return SMALL_MESH_BITS if n_vertices < SMALL_MESH_VERTICES else LARGE_MESH_BITS


# ---------------------------------------------------------------------------------------------
# Running


def code_version():
    """Short hash of the package's source (tests and pictures left out). Rows carry it, and the
    summary warns when a resumed run mixed rows of different code, which it would otherwise do
    silently (resuming skips rows by grid coordinates only)."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        if not path.name.startswith(("test_", "conftest")) and path.name != "render.py":
            digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def trial_key(trial):
    return f"meshmark bench key {trial}"


def wrong_key(trial):
    return f"meshmark bench wrong key {trial}"


def scheme_params(scheme, mode, strength):
    """Embedding parameters for a setting, limited to those the scheme takes (schemes are looked
    up by name and asked what they accept, never branched on)."""
    accepted = schemes.get(scheme).defaults
    params = {"mode": mode} if "mode" in accepted else {}
    kind, _, value = strength.rpartition("=")
    if kind == "alpha":
        params["alpha"] = float(value)
    elif "strength" in accepted:
        params["strength"] = float(value)
    return params


def embed_setting(mesh, key, scheme, mode, strength, bits, *, tolerance=0.03, attempts=8, stats=None):
    """Embed at a setting; for ``mrms=M`` through :func:`meshmark.api.embed_within_mrms`, which
    searches the strength until the measured MRMS lies in ``[M (1 - tolerance), M]``.

    ``stats``, a dict, receives ``calls``: how many embeddings were made.
    """
    stats = {} if stats is None else stats
    params = scheme_params(scheme, mode, strength)
    kind, _, value = strength.rpartition("=")
    if kind != "mrms":
        stats["calls"] = 1
        return api.embed(mesh.data, key, bits=bits, scheme=scheme, **params)
    if "strength" not in params:
        raise ParameterError(f"scheme {scheme} takes no strength, so mrms=M cannot be searched")
    return api.embed_within_mrms(mesh.data, key, float(value), tolerance=tolerance, attempts=attempts, stats=stats,
                                 bits=bits, scheme=scheme, **params)


def _attack(case, vertices, faces, trial):
    if not case.spec:
        return vertices, faces
    return attacks.apply(case.spec, vertices, faces, seed=trial)


@dataclass
class Job:
    """Rows that share one embedding (mesh, bits, scheme, mode, strength, trial)."""

    mesh: str
    bits: int
    scheme: str
    mode: str
    strength: str
    trial: int
    rows: list = field(default_factory=list)  # (kind, Case) still to compute


def row_key(row):
    return tuple(str(row[c]) for c in KEY_COLUMNS)


def grid_keys(grid, bits_of_mesh):
    """Every row key of a grid, with the job it belongs to, in running order."""
    jobs = []
    for mesh in grid.meshes:
        for bits in grid.bits or (bits_of_mesh(mesh),):
            for scheme in grid.schemes:
                # A scheme without modes runs each strength once, and the paper's alpha is
                # not one of its strengths.
                has_modes = "mode" in schemes.get(scheme).defaults
                settings = dict.fromkeys((m if has_modes else "-", s) for m, s in grid.settings
                                         if has_modes or not s.startswith("alpha="))
                for mode, strength in settings:
                    for trial in range(grid.trials):
                        job = Job(mesh, bits, scheme, mode, strength, trial)
                        job.rows = [("marked", c) for c in grid.attacks] + list(grid.controls)
                        jobs.append(job)
    return jobs


def _job_row_key(job, kind, case):
    return row_key({"mesh": job.mesh, "bits": job.bits, "scheme": job.scheme, "mode": job.mode,
                    "strength": job.strength, "kind": kind, "attack": case.label, "spec": case.spec,
                    "trial": job.trial})


def read_rows(path):
    """Rows of a results CSV with numbers as floats (NaN when empty) and ``detected`` as bool."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        _check_columns(path, reader.fieldnames)
        rows = list(reader)
    for row in rows:
        for column in COLUMNS:
            row.setdefault(column, "")  # a column this version added
        for column in FLOAT_COLUMNS:
            row[column] = float(row[column]) if row[column] not in ("", None) else math.nan
        row["detected"] = {"True": True, "False": False}.get(row["detected"])
        row["bits"] = int(row["bits"])
        row["trial"] = int(row["trial"])
    return rows


def _check_columns(path, fieldnames):
    """Accept this version's columns, or an older file's (every grid coordinate, and no column
    this version does not know); raise ParameterError otherwise."""
    if not fieldnames or tuple(fieldnames) == COLUMNS:
        return
    if set(KEY_COLUMNS) <= set(fieldnames) <= set(COLUMNS):
        return
    raise ParameterError(f"{path} has other columns than this version writes; use another --out")


def _csv_header(path):
    with Path(path).open(newline="", encoding="utf-8") as handle:
        return next(csv.reader(handle), None)


class ResultsFile:
    """The CSV every finished row is appended to at once, so a crash loses one row at most.

    A file written by an older version (fewer columns) is rewritten once with this version's
    header, its rows kept and the new columns left empty, before anything is appended."""

    def __init__(self, path):
        self.path = Path(path)
        rows = read_rows(self.path)
        if rows and tuple(_csv_header(self.path)) != COLUMNS:
            self._upgrade()
        self.done = {row_key(row) for row in rows}

    def _upgrade(self):
        with self.path.open(newline="", encoding="utf-8") as handle:
            rows = list(csv.DictReader(handle))
        partial = self.path.with_name(self.path.name + ".upgrading")
        with partial.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, COLUMNS)
            writer.writeheader()
            writer.writerows({c: row.get(c, "") for c in COLUMNS} for row in rows)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(partial, self.path)

    def append(self, row):
        new = not self.path.exists() or self.path.stat().st_size == 0
        with self.path.open("a", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, COLUMNS)
            if new:
                writer.writeheader()
            writer.writerow({c: _csv_value(row.get(c)) for c in COLUMNS})
            handle.flush()
            os.fsync(handle.fileno())
        self.done.add(row_key({c: row.get(c) for c in KEY_COLUMNS}))


def _csv_value(value):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return value


def run_grid(grid, out, *, mesh_dir=None, progress=True):
    """Run every row of ``grid`` not yet in ``out/results.csv``; return how many were added."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = ResultsFile(out / "results.csv")
    meshes = {}

    def mesh(name):
        if name not in meshes:
            meshes[name] = load_named_mesh(name, mesh_dir)
        return meshes[name]

    code = code_version()
    jobs = grid_keys(grid, lambda name: default_bits(len(mesh(name).vertices)))
    total = sum(len(job.rows) for job in jobs)
    for job in jobs:
        job.rows = [(k, c) for k, c in job.rows if _job_row_key(job, k, c) not in results.done]
    pending = sum(len(job.rows) for job in jobs)
    from tqdm import tqdm

    added = 0
    with tqdm(total=total, initial=total - pending, disable=not progress, file=sys.stderr,
              desc=f"bench {grid.name}", unit="row", dynamic_ncols=True) as bar:
        for job in jobs:
            if not job.rows:
                continue
            for row in run_job(job, mesh(job.mesh), bar):
                results.append({**row, "code": code})
                added += 1
                bar.update(1)
    return added


def run_job(job, mesh, bar=None):
    """Embed once for a job, then attack and detect each of its rows (a generator of rows)."""
    base = {"mesh": job.mesh, "bits": job.bits, "scheme": job.scheme, "mode": job.mode,
            "strength": job.strength, "trial": job.trial, "vertices": len(mesh.vertices)}
    started = time.perf_counter()
    stats = {}
    try:
        marked = embed_setting(mesh, trial_key(job.trial), job.scheme, job.mode, job.strength, job.bits, stats=stats)
    except MeshmarkError as error:  # e.g. a mesh too small for the payload: every row says why
        for kind, case in job.rows:
            yield {**base, **_case_columns(kind, case), "error": f"embed: {error}",
                   "embed_seconds": time.perf_counter() - started, "embed_calls": stats.get("calls")}
        return
    embed_seconds = time.perf_counter() - started
    base.update({
        "slots_per_bit": marked.info.get("slots_per_bit"), "scale": marked.record["params"].get("scale"),
        "rms": marked.distortion.get("rms"), "mrms": marked.distortion.get("mrms"),
        "hausdorff": marked.distortion.get("hausdorff"), "embed_seconds": embed_seconds,
        "embed_calls": stats["calls"], "embed_once_seconds": marked.timing.get("embed"),
    })
    for kind, case in job.rows:
        if bar is not None:
            setting = setting_name((job.scheme, job.mode, job.strength))
            bar.set_postfix_str(f"{job.mesh} {setting} {kind} {case.label}", refresh=False)
        yield {**base, **_case_columns(kind, case), **detect_row(kind, case, mesh, marked, job.trial)}


def _case_columns(kind, case):
    return {"kind": kind, "attack": case.label, "spec": case.spec, "family": case.family, "x": case.x}


def detect_row(kind, case, mesh, marked, trial):
    """Attack the copy a control or trial starts from, detect, and return the measured columns."""
    source = mesh.vertices if kind == "unwatermarked" else marked.vertices
    key = wrong_key(trial) if kind == "wrong_key" else trial_key(trial)
    started = time.perf_counter()
    # A failing attack or detection (Loop subdivision of a non-manifold mesh, say) becomes a row
    # that says why, instead of ending a run of hours.
    try:
        vertices, faces = _attack(case, source, mesh.faces, trial)
    except Exception as error:  # noqa: BLE001
        return {"error": f"attack: {type(error).__name__}: {error}"}
    attacked = time.perf_counter()
    try:
        report = api.detect((vertices, faces), mesh.data, key, record=marked.record)
    except Exception as error:  # noqa: BLE001
        return {"error": f"detect: {type(error).__name__}: {error}", "attack_seconds": attacked - started}
    return {
        "detected": report.detected, "correlation": report.correlation, "ber": report.ber,
        "p_false_positive": report.p_false_positive, "tampered_fraction": report.tampered_fraction,
        "readable_fraction": report.readable_fraction, "attack_seconds": attacked - started,
        "detect_seconds": report.timing["total"], "register_seconds": report.timing.get("register"),
    }


# ---------------------------------------------------------------------------------------------
# Summaries


def grid_rows(grid, rows):
    """The rows of ``rows`` that belong to ``grid`` (a results file may hold other grids too), in
    the grid's order."""
    vertices = {row["mesh"]: int(row["vertices"]) for row in rows}
    order = {}  # row key -> its place in the grid, so tables follow the grid, not the file
    for job in grid_keys(grid, lambda name: default_bits(vertices.get(name, 0))):
        for kind, case in job.rows:
            order.setdefault(_job_row_key(job, kind, case), len(order))
    return sorted((row for row in rows if row_key(row) in order), key=lambda row: order[row_key(row)])


def finite_mean(values):
    """Mean of the values that are not None or NaN; NaN when there are none."""
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(values)) if values else math.nan


def fmt(value, spec=".3f"):
    """``value`` formatted with ``spec``; a dash for None or NaN."""
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def setting_of(row):
    return row["scheme"], row["mode"], row["strength"]


def setting_name(setting):
    scheme, mode, strength = setting
    return f"{scheme} {mode} {strength_label(strength)}" if mode != "-" else f"{scheme} {strength_label(strength)}"


def column_name(mesh, bits):
    return f"{mesh} ({bits} b)"


def markdown_table(headers, body):
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return "\n".join(lines)


def group(rows, *columns):
    groups = defaultdict(list)
    for row in rows:
        groups[tuple(row[c] for c in columns)].append(row)
    return groups


def ordered(values):
    """Distinct values in order of first appearance."""
    return list(dict.fromkeys(values))


def metric_tables(rows, metric, value_fmt=".3f"):
    """Mean ``metric`` of the watermarked trials per attack (rows) and mesh (columns), one
    table per setting, as Markdown."""
    marked = [r for r in rows if r["kind"] == "marked"]
    parts = []
    for setting, chunk in group(marked, "scheme", "mode", "strength").items():
        columns = ordered((r["mesh"], r["bits"]) for r in chunk)
        cells = group(chunk, "attack", "mesh", "bits")
        body = []
        for attack in ordered(r["attack"] for r in chunk):
            body.append([attack] + [_cell(cells.get((attack, *c), []), metric, value_fmt) for c in columns])
        table = markdown_table(["attack"] + [column_name(*c) for c in columns], body)
        parts.append(f"**{setting_name(setting)}**\n\n{table}")
    return "\n\n".join(parts)


def _cell(rows, metric, value_fmt):
    if not rows:
        return ""
    errors = [r for r in rows if r["error"]]
    if len(errors) == len(rows):
        return "error"
    values = [float(r[metric]) if metric == "detected" else r[metric] for r in rows if not r["error"]]
    return fmt(finite_mean(values), value_fmt)


def distortion_table(rows):
    """Achieved distortion and timing per setting and mesh (means over trials); "readable" is the
    share of vertices that gave evidence on the unattacked copy."""
    body = []
    marked = [r for r in rows if r["kind"] == "marked"]
    for key, chunk in group(marked, "scheme", "mode", "strength", "mesh", "bits").items():
        def mean(column, spec, chunk=chunk):
            return fmt(finite_mean(r[column] for r in chunk), spec)

        readable = fmt(finite_mean(r["readable_fraction"] for r in chunk if not r["spec"]), ".3f")
        body.append([setting_name(key[:3]), key[3], int(chunk[0]["vertices"]), key[4], mean("slots_per_bit", ".1f"),
                     mean("scale", ".3g"), mean("rms", ".2e"), mean("mrms", ".2e"), mean("hausdorff", ".2e"),
                     readable, mean("embed_seconds", ".1f"), mean("detect_seconds", ".1f")])
    return markdown_table(["setting", "mesh", "vertices", "bits", "slots/bit", "scale", "RMS", "MRMS", "Hausdorff",
                           "readable", "embed s", "detect s (mean)"], body)


def controls_table(rows):
    """Per setting, mesh and control: trials, detections, largest correlation, smallest p."""
    body = []
    controls = [r for r in rows if r["kind"] != "marked"]
    for key, chunk in group(controls, "scheme", "mode", "strength", "mesh", "bits", "kind", "attack").items():
        ok = [r for r in chunk if not r["error"]]
        body.append([setting_name(key[:3]), column_name(key[3], key[4]), key[5], key[6], len(chunk),
                     sum(bool(r["detected"]) for r in ok),
                     fmt(max((r["correlation"] for r in ok), default=math.nan)),
                     fmt(min((r["p_false_positive"] for r in ok), default=math.nan), ".2g")])
    return markdown_table(["setting", "mesh", "control", "attack", "trials", "detected", "max correlation", "min p"],
                          body)


def error_lines(rows):
    """One line per distinct failure, with the number of rows it cost."""
    failures = group([r for r in rows if r["error"]], "mesh", "scheme", "mode", "strength", "error")
    return [f"- {key[0]} {setting_name(key[1:4])}: {len(chunk)} rows: {key[4]}" for key, chunk in failures.items()]


def summary_markdown(grid, rows):
    """``summary.md``: distortion, mean BER, correlation and detection rate, controls, errors."""
    parts = [f"# Benchmark grid `{grid.name}`", grid.description,
             (f"{len(rows)} rows; {grid.trials} trial(s); detection at false-alarm rate {FALSE_ALARM:g}. "
             "Means over trials of the watermarked copies; columns are mesh (payload bits)."),
             "## Distortion of the embedding (fractions of the bbox diagonal)", distortion_table(rows),
             "## Mean bit error rate", metric_tables(rows, "ber"),
             "## Mean correlation", metric_tables(rows, "correlation"),
             "## Detection rate", metric_tables(rows, "detected", ".2f"),
             "## Controls (must not be detected)", controls_table(rows)]
    versions = ordered(r["code"] for r in rows)
    if len(versions) > 1:
        parts.insert(3, f"**Warning**: these rows come from {len(versions)} versions of the code "
                        f"({', '.join(versions)}); delete the stale rows of results.csv to recompute them.")
    errors = error_lines(rows)
    if errors:
        parts += ["## Errors", "\n".join(errors)]
    return "\n\n".join(p for p in parts if p) + "\n"


# ---------------------------------------------------------------------------------------------
# Targets (the issue's, for the best setting within MRMS <= 1e-4)


@dataclass(frozen=True)
class Target:
    description: str
    attack: str  # the attack label of the built-in grids
    metric: str  # "correlation" or "ber"
    bound: float

    def met(self, value):
        return value >= self.bound if self.metric == "correlation" else value <= self.bound


TARGETS = (
    Target("simplification 70 %: correlation >= 0.9", simplify_case(0.7).label, "correlation", 0.9),
    Target("cropping 70 % + 0.3 % noise: correlation >= 0.8", crop_case(0.7, 0.003).label, "correlation", 0.8),
    Target("noise 0.5 % (mean distance): BER <= 0.02", noise_case(0.005).label, "ber", 0.02),
    Target("smoothing 50 iterations: BER <= 0.05", smooth_case(50).label, "ber", 0.05),
    Target("quantization 8 bits: BER <= 0.05", quantize_case(8).label, "ber", 0.05),
    Target("Loop subdivision: BER <= 0.01", subdivide_case("loop").label, "ber", 0.01),
    Target("similarity transform: BER 0", similarity_case().label, "ber", 0.0),
    Target("vertex/face reordering: BER 0", reorder_case().label, "ber", 0.0),
)


def evaluate_targets(rows, budget=MRMS_BUDGET):
    """The issue's targets for every setting whose mean MRMS on a mesh is within ``budget``.

    Returns
    -------
    dict
        ``settings``: setting names; ``best``: the setting meeting most targets (None without
        rows); ``targets``: one dict per target and mesh with ``values`` (setting -> mean value,
        None when over budget) and ``value`` / ``met`` for the best setting (``met`` None when
        unmeasured); ``controls``: trials and detections of the controls.
    """
    marked = [r for r in rows if r["kind"] == "marked" and not r["error"]]
    by_setting = group(marked, "scheme", "mode", "strength", "mesh", "bits")
    mrms = {key: finite_mean(r["mrms"] for r in chunk) for key, chunk in by_setting.items()}
    settings = ordered(setting_of(r) for r in marked)
    lines = []
    for target in TARGETS:
        chunk = [r for r in marked if r["attack"] == target.attack]
        for (mesh, bits), per_mesh in group(chunk, "mesh", "bits").items():
            values = {setting: (finite_mean(r[target.metric] for r in trials) if mrms[(*setting, mesh, bits)] <= budget else None)
                      for setting, trials in group(per_mesh, "scheme", "mode", "strength").items()}
            lines.append({"target": target, "mesh": column_name(mesh, bits), "values": values})
    score = {s: sum(line["target"].met(line["values"][s]) for line in lines if line["values"].get(s) is not None)
             for s in settings}
    best = max(settings, key=lambda s: score[s]) if settings else None
    for line in lines:
        value = line["values"].get(best)
        line["value"] = math.nan if value is None else value
        line["met"] = None if best not in line["values"] else value is not None and line["target"].met(value)
    controls = [r for r in rows if r["kind"] != "marked" and not r["error"]]
    return {"settings": settings, "best": best, "targets": lines,
            "controls": {"trials": len(controls), "detected": sum(bool(r["detected"]) for r in controls)}}


def targets_markdown(rows):
    """``targets.md``: every within-budget setting's value per target and mesh, and the verdicts
    for the setting that meets most targets."""
    verdict = evaluate_targets(rows)
    controls = verdict["controls"]
    text = [(f"# Targets\n\nMean over trials, for settings whose mean MRMS is at most {MRMS_BUDGET:g} of the bbox "
            "diagonal (\"over\": that setting exceeds the budget on that mesh).")]
    if verdict["targets"]:
        best = verdict["best"]
        text.append(f"Verdicts for the setting that meets most targets: **{setting_name(best)}**.")
        body = [[line["target"].description, line["mesh"]]
                + ["" if s not in line["values"] else "over" if line["values"][s] is None else fmt(line["values"][s])
                   for s in verdict["settings"]]
                + [{True: "met", False: "**missed**", None: "–"}[line["met"]]] for line in verdict["targets"]]
        text.append(markdown_table(["target", "mesh"] + [setting_name(s) for s in verdict["settings"]] + ["verdict"], body))
    else:
        text.append("No attack of this grid has a target.")
    if controls["trials"]:
        state = "met" if controls["detected"] == 0 else "**missed**"
        text.append(f"No unwatermarked or wrong-key trial detected: {controls['detected']} of {controls['trials']} "
                    f"detected ({state}).")
    return "\n\n".join(text) + "\n"


def calibration_markdown(rows=(), *, seeds=5):
    """``calibration.md``: the paper's empirical threshold (1000 random sequences, 500 embedded)
    beside the exact binomial false-positive probability, and the null correlations measured on
    this grid's controls."""
    lines = ["# Threshold calibration", "",
             ("The paper draws 1000 random +-1 sequences of length 100, embeds 500 of them, and correlates "
             "each embedded sequence with every other one; all correlations stayed below 0.45, so it set "
             "the threshold to 0.5 (`meshmark.statistics.calibrate_threshold`). The exact probability that "
             "an unmarked mesh or a wrong key reaches a threshold is a binomial tail: each decoded bit "
             "matches by a fair coin (`meshmark.statistics.false_positive_probability`)."), ""]
    body = []
    for length in (16, 40, 64, 100):
        seen = [statistics.calibrate_threshold(length=length, seed=s) for s in range(seeds)]
        matching = math.ceil(length * (1 + PAPER_THRESHOLD) / 2)
        p = statistics.false_positive_probability(matching, length)
        pairs = 500 * 999
        needed = statistics.bits_needed(length, FALSE_ALARM)
        any_pair = -math.expm1(pairs * math.log1p(-p))  # 1 - (1 - p)^pairs without rounding to 1
        body.append([length, f"{min(seen):.3f} – {max(seen):.3f}", f"{p:.2e}", f"{any_pair:.3g}",
                     needed if needed <= length else "impossible",
                     f"{2 * needed / length - 1:.3f}" if needed <= length else "–"])
    lines.append(markdown_table(
        ["bits", f"largest random correlation ({seeds} seeds)", "P(correlation >= 0.5), exact",
         "P(any of 500 x 999 pairs >= 0.5), if independent", f"bits to match at false alarm {FALSE_ALARM:g}",
         "equivalent correlation"], body))
    lines += ["", ("Correlation of balanced +-1 sequences is 1 - 2 BER, so correlation >= 0.5 means at least 75 % "
              "of the bits match. The fourth column treats the 500 x 999 comparisons of the calibration as "
              "independent: it is the chance that the paper's procedure sees a correlation of 0.5 at all. The "
              "0.5 threshold is only as strict as the payload is long, which is why detection decides on the "
              "exact p-value at a chosen false-alarm rate instead (last two columns: the matching bits that "
              "rate asks for, and the correlation that equals).")]
    controls = [r for r in rows if r["kind"] != "marked" and not r["error"] and not math.isnan(r["correlation"])]
    if controls:
        body = []
        for (kind, bits), chunk in group(controls, "kind", "bits").items():
            values = np.array([r["correlation"] for r in chunk])
            body.append([kind, bits, len(values), f"{values.mean():.3f}", f"{values.std():.3f}", f"{values.max():.3f}",
                         f"{min(r['p_false_positive'] for r in chunk):.2g}", sum(bool(r["detected"]) for r in chunk)])
        lines += ["", "## Null trials measured in this grid", "",
                  markdown_table(["control", "bits", "trials", "mean correlation", "std", "max", "min p", "detected"], body)]
    return "\n".join(lines) + "\n"


def write_report(grid, out, *, plots=True, renders=True, mesh_dir=None):
    """Write summary.md, calibration.md, targets.md (and plots, renders) for ``grid`` from
    ``out/results.csv``. Returns the paths written."""
    out = Path(out)
    rows = grid_rows(grid, read_rows(out / "results.csv"))
    written = []
    reports = [("summary.md", summary_markdown(grid, rows)), ("calibration.md", calibration_markdown(rows)),
               ("targets.md", targets_markdown(rows))]
    pairs = scheme_pairs(rows)
    if pairs:
        reports.append(("side_by_side.md", side_by_side_markdown(grid, rows, pairs=pairs)))
    for name, text in reports:
        (out / name).write_text(text, encoding="utf-8")
        written.append(out / name)
    if plots or renders:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            click.echo("bench: matplotlib is not installed, so no plots or renders "
                       "(pip install 'meshmark[plots]')", err=True)
            return written
    if plots:
        written += write_plots(rows, out / "plots")
        if pairs:
            written += write_side_by_side_plots(rows, out / "plots", pairs)
    if renders and grid.meshes:
        written += write_renders(grid, out / "renders", mesh_dir=mesh_dir)
    return written


# ---------------------------------------------------------------------------------------------
# Plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(rows, folder):
    """Robustness curves per attack family (correlation and BER against attack strength, a line
    per setting, a panel per mesh) and distortion against robustness. Returns the paths."""
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    marked = [r for r in rows if r["kind"] == "marked" and not r["error"]]
    written = []
    for family, chunk in group(marked, "family").items():
        xs = {r["x"] for r in chunk if not math.isnan(r["x"])}
        if len(xs) < 2:
            continue  # not a curve
        written.append(_family_plot(plt, family[0], chunk, folder))
    if marked:
        written.append(_distortion_plot(plt, marked, folder))
    return written


def _slug(text):
    """A file name from a label: "noise (% of mean distance)" -> "noise_of_mean_distance"."""
    words = "".join(c if c.isalnum() else " " for c in text.lower()).split()
    return "_".join(words)[:60]


def _family_plot(plt, family, rows, folder):
    """Correlation (top) and BER (bottom) against the attack's strength: a panel per mesh, a line
    per setting, each setting in the same colour on every panel."""
    meshes = ordered((r["mesh"], r["bits"]) for r in rows)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = dict(zip(ordered(setting_of(r) for r in rows), palette * 9))
    fig, axes = plt.subplots(2, len(meshes), figsize=(3.6 * len(meshes) + 2.4, 6.2), squeeze=False, sharex=True)
    for column, (mesh, bits) in enumerate(meshes):
        per_mesh = [r for r in rows if (r["mesh"], r["bits"]) == (mesh, bits)]
        for setting, chunk in group(per_mesh, "scheme", "mode", "strength").items():
            points = sorted((x[0], finite_mean(r["correlation"] for r in c), finite_mean(r["ber"] for r in c))
                            for x, c in group(chunk, "x").items() if not math.isnan(x[0]))
            x, correlation, ber = (np.array(v) for v in zip(*points))
            style = {"marker": "o", "color": colours[setting], "label": setting_name(setting)}
            axes[0, column].plot(x, correlation, **style)
            axes[1, column].plot(x, ber, **style)
        axes[0, column].axhline(PAPER_THRESHOLD, color="grey", linestyle="--", linewidth=1)
        axes[0, column].set_title(column_name(mesh, bits))
        axes[0, column].set_ylim(-0.35, 1.05)
        axes[1, column].set_ylim(-0.02, 0.65)
        axes[1, column].set_xlabel(family)
    axes[0, 0].set_ylabel("correlation (dashed: paper's threshold 0.5)")
    axes[1, 0].set_ylabel("bit error rate")
    # One legend for the figure: a panel may lack a setting (a scheme that refused a mesh).
    handles = {}
    for ax in axes.ravel():
        handles.update(zip(*reversed(ax.get_legend_handles_labels())))
    fig.legend(list(handles.values()), list(handles), fontsize=7, loc="center right")
    fig.suptitle(f"Robustness: {family}")
    fig.tight_layout(rect=(0, 0, 1 - 2.0 / fig.get_figwidth(), 1))
    path = folder / f"curve_{_slug(family)}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _distortion_plot(plt, rows, folder):
    """Mean BER over the attacks against the achieved MRMS: a point per mesh and setting, joined
    per mesh and mode across strengths."""
    fig, ax = plt.subplots(figsize=(7.5, 5))
    attacked = [r for r in rows if r["spec"]]
    # A colour per mesh, a line style and marker per scheme and mode.
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = dict(zip(ordered((r["mesh"], r["bits"]) for r in rows), palette * 9))
    styles = dict(zip(ordered((r["scheme"], r["mode"]) for r in rows), [("o", "-"), ("s", "--"), ("d", ":"), ("^", "-.")] * 9))
    for (mesh, bits, scheme, mode), chunk in group(attacked, "mesh", "bits", "scheme", "mode").items():
        points = sorted((finite_mean(r["mrms"] for r in c), finite_mean(r["ber"] for r in c))
                        for c in group(chunk, "strength").values())
        x, y = zip(*points)
        marker, line = styles[(scheme, mode)]
        ax.plot(x, y, marker=marker, linestyle=line, color=colours[(mesh, bits)],
                label=f"{column_name(mesh, bits)} {scheme}" + (f" {mode}" if mode != "-" else ""))
    ax.axvline(MRMS_BUDGET, color="grey", linestyle="--", linewidth=1)
    ax.set_xscale("log")
    ax.set_xlabel("MRMS of the embedding / bbox diagonal (dashed: the 1e-4 budget)")
    ax.set_ylabel("mean bit error rate over the attacks")
    ax.set_title("Distortion against robustness")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = folder / "distortion_vs_robustness.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# Side by side: the grid's first scheme beside each other one at the same strength token


def scheme_pairs(rows):
    """The (reference, other) settings compared side by side: every setting of the first scheme
    in ``rows`` against every setting of another scheme with the same strength token (the same
    distortion target, e.g. ``mrms=0.0001``). Empty when the rows hold one scheme only."""
    settings = ordered(setting_of(r) for r in rows)
    reference = settings[0][0] if settings else None
    return [(a, b) for a in settings if a[0] == reference for b in settings if b[0] != reference and b[2] == a[2]]


def ber_ratio(other, reference, bits):
    """``(other + 1/bits) / (reference + 1/bits)``: one bit error's worth added to both BERs, so
    that a zero divides nothing. "both 0" when both are 0, a dash when either is unmeasured."""
    if any(v is None or math.isnan(v) for v in (other, reference)):
        return "–"
    if other == 0 and reference == 0:
        return "both 0"
    return f"{(other + 1 / bits) / (reference + 1 / bits):.2f}"


def _measured(rows):
    """Means over trials of a grid point: ``ber``, ``correlation``, ``detected`` (k/n) and the
    first ``error`` when every row failed (None otherwise)."""
    ok = [r for r in rows if not r["error"]]
    if not ok:
        return {"ber": math.nan, "correlation": math.nan, "detected": "–",
                "error": _short_error(rows[0]["error"]) if rows else "not run"}
    detected = sum(bool(r["detected"]) for r in ok)
    return {"ber": finite_mean(r["ber"] for r in ok), "correlation": finite_mean(r["correlation"] for r in ok),
            "detected": ("yes" if detected else "no") if len(ok) == 1 else f"{detected}/{len(ok)}", "error": None}


def _failure(rows):
    """The error shared by every row of a (mesh, setting), or None when some row ran."""
    return None if not rows or any(not r["error"] for r in rows) else _short_error(rows[0]["error"])


def _short_error(text):
    """An error message with mesh paths cut to their file names (tables are read elsewhere)."""
    return re.sub(r"(?<![\w.])/(?:[^\s/():]+/)+([^\s/():]+\.(?:ply|obj|off|stl|glb))", r"\1", text)


def _short(setting, settings):
    """A setting's name in a side-by-side table: the scheme alone when it has one setting there."""
    return setting[0] if sum(s[0] == setting[0] for s in settings) == 1 else setting_name(setting)


def _compare(reference, other):
    """-1 when ``other`` has the lower BER, 1 when ``reference`` has, 0 when equal, None when
    either is unmeasured."""
    if any(math.isnan(v) for v in (reference, other)):
        return None
    return (other > reference) - (other < reference)


def side_by_side_data(rows, pair):
    """Per mesh of a pair of settings: every attack's measurements and the headline figures."""
    reference, other = pair
    marked = [r for r in rows if r["kind"] == "marked" and setting_of(r) in pair]
    meshes = []
    for (mesh, bits), per_mesh in group(marked, "mesh", "bits").items():
        by_setting = group(per_mesh, "scheme", "mode", "strength")
        attacks_ = []
        for (attack,), chunk in group(per_mesh, "attack").items():
            cells = {s: _measured([r for r in chunk if setting_of(r) == s]) for s in pair}
            attacks_.append({"attack": attack, "spec": chunk[0]["spec"], "family": chunk[0]["family"],
                             "x": chunk[0]["x"], "cells": cells,
                             "order": _compare(cells[reference]["ber"], cells[other]["ber"])})
        attacked = [a for a in attacks_ if a["spec"] and a["order"] is not None]
        ratios = [(a["cells"][other]["ber"] + 1 / bits) / (a["cells"][reference]["ber"] + 1 / bits) for a in attacked]
        meshes.append({
            "mesh": mesh, "bits": bits, "vertices": int(per_mesh[0]["vertices"]), "attacks": attacks_,
            "failure": {s: _failure(by_setting.get(s, [])) for s in pair},
            "mrms": {s: finite_mean(r["mrms"] for r in by_setting.get(s, []) if not r["error"]) for s in pair},
            "mean_ber": {s: finite_mean(a["cells"][s]["ber"] for a in attacked) for s in pair},
            "other_lower": sum(a["order"] == -1 for a in attacked),
            "reference_lower": sum(a["order"] == 1 for a in attacked),
            "equal": sum(a["order"] == 0 for a in attacked),
            "ratio": math.exp(np.mean(np.log(ratios))) if ratios else math.nan,
        })
    return meshes


def _headline_table(data, pair):
    names = [_short(s, pair) for s in pair]
    body = []
    for m in data:
        failed = [s for s in pair if m["failure"][s]]
        cells = [fmt(m["mrms"][s], ".2e") if not m["failure"][s] else "failed" for s in pair]
        if failed:
            cells += [fmt(m["mean_ber"][s]) if not m["failure"][s] else "failed" for s in pair] + ["–"] * 4
        else:
            cells += [fmt(m["mean_ber"][s]) for s in pair] + [m["other_lower"], m["reference_lower"], m["equal"],
                                                              fmt(m["ratio"], ".2f")]
        body.append([m["mesh"], m["vertices"], m["bits"], *cells])
    return markdown_table(
        ["mesh", "vertices", "bits", *(f"MRMS {n}" for n in names), *(f"mean BER {n}" for n in names),
         f"attacks {names[1]} lower", f"attacks {names[0]} lower", "equal",
         f"BER ratio {names[1]}/{names[0]} (geometric mean)"], body)


def _attack_table(mesh_data, pair):
    names = [_short(s, pair) for s in pair]
    bits = mesh_data["bits"]
    body = []
    for a in mesh_data["attacks"]:
        cells = [a["cells"][s] for s in pair]
        ber = [fmt(c["ber"]) if not c["error"] else "failed" for c in cells]
        corr = [fmt(c["correlation"]) if not c["error"] else "failed" for c in cells]
        body.append([a["attack"], *ber, ber_ratio(cells[1]["ber"], cells[0]["ber"], bits), *corr,
                     " / ".join(c["detected"] for c in cells)])
    return markdown_table(["attack", *(f"BER {n}" for n in names), f"ratio {names[1]}/{names[0]}",
                           *(f"correlation {n}" for n in names), f"detected ({' / '.join(names)})"], body)


def _single_table(data, setting):
    """BER of ``setting`` per attack (rows) and mesh (columns), for meshes where only it ran."""
    columns = [(m["mesh"], m["bits"]) for m in data]
    lookup = {(m["mesh"], m["bits"], a["attack"]): a["cells"][setting] for m in data for a in m["attacks"]}
    attacks_ = ordered(a["attack"] for m in data for a in m["attacks"])
    body = [[attack] + [fmt(lookup[(*c, attack)]["ber"]) if (*c, attack) in lookup and not lookup[(*c, attack)]["error"]
                        else "failed" for c in columns] for attack in attacks_]
    return markdown_table(["attack"] + [column_name(*c) for c in columns], body)


def timing_table(rows, settings=None):
    """Per setting and mesh: the achieved MRMS, the embeddings the MRMS search made, and medians
    of the embedding time (the whole search with its distortion measurements, and the scheme's
    own time for the kept embedding), the detection time and its registration share."""
    body = []
    chosen = [r for r in rows if settings is None or setting_of(r) in settings]
    for key, chunk in group(chosen, "scheme", "mode", "strength", "mesh", "bits").items():
        failure = _failure(chunk)
        jobs = [c[0] for c in group(chunk, "trial").values()]  # the embedding columns repeat per row

        def median(values, spec=".2f"):
            values = [v for v in values if not math.isnan(v)]
            return fmt(float(np.median(values)), spec) if values else "–"

        ok = [r for r in chunk if not r["error"]]
        if failure:
            body.append([setting_name(key[:3]), key[3], int(chunk[0]["vertices"]), key[4], "failed",
                         median((r["embed_calls"] for r in jobs), ".0f"), "–", "–", "–", "–"])
            continue
        body.append([setting_name(key[:3]), key[3], int(chunk[0]["vertices"]), key[4],
                     fmt(finite_mean(r["mrms"] for r in ok), ".2e"), median((r["embed_calls"] for r in jobs), ".0f"),
                     median(r["embed_seconds"] for r in jobs), median((r["embed_once_seconds"] for r in jobs), ".3f"),
                     median(r["detect_seconds"] for r in ok), median((r["register_seconds"] for r in ok), ".2f")])
    return markdown_table(["setting", "mesh", "vertices", "bits", "MRMS", "embeddings searched",
                           "embed s (search + measuring)", "one embedding s", "detect s", "of which registration s"],
                          body)


def _wins(data, pair, *, limit=12):
    """Markdown bullets: where the other scheme's BER is lower, and where the reference's is."""
    names = [_short(s, pair) for s in pair]
    lines = []
    for winner, order in ((1, -1), (0, 1)):
        found = [(m, a) for m in data for a in m["attacks"] if a["spec"] and a["order"] == order]
        cells = [f"{m['mesh']} {a['attack']} ({fmt(a['cells'][pair[winner]]['ber'])} against "
                 f"{fmt(a['cells'][pair[1 - winner]]['ber'])})" for m, a in found]
        shown = "; ".join(cells[:limit]) + (f"; and {len(cells) - limit} more" if len(cells) > limit else "")
        lines.append(f"- **{names[winner]} has the lower BER** in {len(found)} (mesh, attack) pairs"
                     + (f": {shown}." if found else "."))
    return "\n".join(lines)


def side_by_side_markdown(grid, rows, *, pairs=None, heading="#", image_prefix="plots/", images=None):
    """The side-by-side report: per pair of settings, the headline per mesh, a table attack x
    (BER of each, their ratio, correlation, detection) per mesh where both ran, the meshes where
    only one ran, where each has the lower BER, the timings, and links to the plots.

    ``images`` (file names of the side-by-side plots) are linked with ``image_prefix``; by
    default the names :func:`write_side_by_side_plots` gives them."""
    pairs = scheme_pairs(rows) if pairs is None else pairs
    h2, h3 = heading + "#", heading + "##"
    versions = ordered(r["code"] for r in rows)
    parts = [f"{heading} Side by side: grid `{grid.name}`" if heading == "#" else "",
             (f"{len(rows)} rows of one run (code version {', '.join(versions)}); {grid.trials} trial(s) per grid "
             f"point, so each BER below is {'one draw' if grid.trials == 1 else f'a mean of {grid.trials} draws'}; "
             f"detection at false-alarm rate {FALSE_ALARM:g}."),
             ("The **ratio** is `(BER_other + 1/b) / (BER_ref + 1/b)`, with `b` the payload bits: one bit "
             "error's worth is added to both BERs so that a zero divides nothing. Above 1 the second scheme "
             "makes more errors, below 1 fewer; \"both 0\" when neither makes any. The headline's ratio is "
             "the geometric mean of the per-attack ratios over the attacked copies. \"failed\": the scheme "
             "could not run there, for the reason listed.")]
    for pair in pairs:
        names = [_short(s, pair) for s in pair]
        data = side_by_side_data(rows, pair)
        both = [m for m in data if not any(m["failure"].values())]
        parts += [f"{h2} {setting_name(pair[0])} beside {setting_name(pair[1])}",
                  f"{h3} Headline per mesh", _headline_table(data, pair)]
        failures = [f"- {m['mesh']}, {setting_name(s)}: {m['failure'][s]}" for m in data for s in pair if m["failure"][s]]
        if failures:
            parts += ["Could not run:", "\n".join(failures)]
        if both:
            parts += [f"{h3} Where each has the lower BER", _wins(both, pair)]
        for m in both:
            parts += [f"{h3} {column_name(m['mesh'], m['bits'])}, {m['vertices']} vertices", _attack_table(m, pair)]
            partial = ordered(f"- {a['attack']}, {setting_name(s)}: {a['cells'][s]['error']}"
                              for a in m["attacks"] for s in pair if a["cells"][s]["error"])
            if partial:
                parts.append("\n".join(partial))
        for index, setting in enumerate(pair):
            alone = [m for m in data if not m["failure"][setting] and m["failure"][pair[1 - index]]]
            if alone:
                parts += [f"{h3} BER of {names[index]} where {names[1 - index]} could not run", _single_table(alone, setting)]
    if pairs:
        settings = ordered(s for pair in pairs for s in pair)
        parts += [f"{h2} Distortion and timing, same run",
                  ("Medians per mesh. The embedding time includes the MRMS search (each of its embeddings is "
                  "measured, and the surface sampling of MRMS and Hausdorff costs more than most embeddings); "
                  "\"one embedding\" is the scheme's own time for the embedding kept. Detection includes "
                  "registration onto the original for a non-blind scheme; a blind one reads the suspect as "
                  "it is. Both schemes ran in the same process on the same machine, one row after the other."),
                  timing_table(rows, settings)]
        names = images if images is not None else side_by_side_plot_names(rows)
        if names:
            parts += [f"{h2} Plots", ("BER against the attack's strength, both schemes on the same axes, a panel "
                      "per mesh (a panel names the scheme that could not run there).")]
            parts += [f"![{name}]({image_prefix}{name})" for name in names]
    return "\n\n".join(p for p in parts if p) + "\n"


# ---------------------------------------------------------------------------------------------
# Plots of the side by side


def _save_small_png(fig, path, dpi):
    """Save a figure as a PNG of 64 colours (a quarter of the size; line plots need no more), or
    as it is without Pillow."""
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=dpi, format="png")
    try:
        from PIL import Image
    except ImportError:
        Path(path).write_bytes(buffer.getvalue())
        return
    buffer.seek(0)
    with Image.open(buffer) as image:
        image.convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def _curve_families(rows):
    """Attack families with at least two numbered attacks, in grid order."""
    marked = [r for r in rows if r["kind"] == "marked"]
    return [f for f in ordered(r["family"] for r in marked)
            if len({r["x"] for r in marked if r["family"] == f and not math.isnan(r["x"])}) >= 2]


def _categorical_attacks(rows):
    return ordered(r["attack"] for r in rows if r["kind"] == "marked" and r["spec"] and math.isnan(r["x"]))


def side_by_side_plot_names(rows):
    names = [f"side_by_side_{_slug(family)}.png" for family in _curve_families(rows)]
    return names + (["side_by_side_other_attacks.png"] if _categorical_attacks(rows) else [])


def write_side_by_side_plots(rows, folder, pairs=None, *, columns=3, dpi=80):
    """A figure per attack family: BER against the attack's strength, a panel per mesh, a line
    per setting of the pairs; and one figure of grouped bars for the attacks without a strength
    (subdivision, similarity, reordering). Returns the paths."""
    pairs = scheme_pairs(rows) if pairs is None else pairs
    settings = ordered(s for pair in pairs for s in pair)
    if not settings:
        return []
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    marked = [r for r in rows if r["kind"] == "marked" and setting_of(r) in settings]
    meshes = ordered((r["mesh"], r["bits"]) for r in marked)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = dict(zip(settings, palette * 9))
    markers = dict(zip(settings, "osd^v<>" * 9))
    labels = {s: setting_name(s) for s in settings}
    failures = {(mesh, bits, s): _failure([r for r in marked if (r["mesh"], r["bits"]) == (mesh, bits)
                                           and setting_of(r) == s]) for mesh, bits in meshes for s in settings}
    nrows = math.ceil(len(meshes) / columns)
    ncols = min(columns, len(meshes))

    def figure(title):
        legend_rows = math.ceil(len(settings) / min(len(settings), max(ncols, 2)))
        fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.5 * nrows + 0.5 + 0.2 * legend_rows),
                                 squeeze=False)
        for ax in axes.ravel()[len(meshes):]:
            ax.set_visible(False)
        fig.suptitle(title, fontsize=10)
        return fig, axes.ravel()

    def finish(fig, axes, name):
        for ax, (mesh, bits) in zip(axes, meshes):
            ax.set_title(column_name(mesh, bits), fontsize=8)
            ax.set_ylim(-0.02, 0.7)
            ax.tick_params(labelsize=7)
            missing = [labels[s] for s in settings if failures[(mesh, bits, s)]]
            if missing:
                ax.text(0.03, 0.95, "could not run:\n" + "\n".join(missing), transform=ax.transAxes, ha="left",
                        va="top", fontsize=6, color="dimgrey")
        handles = [plt.Line2D([], [], color=colours[s], marker=markers[s], label=labels[s]) for s in settings]
        legend_columns = min(len(settings), max(ncols, 2))
        fig.legend(handles=handles, loc="lower center", ncol=legend_columns, fontsize=7)
        legend_rows = math.ceil(len(settings) / legend_columns)
        fig.tight_layout(rect=(0, (0.15 + 0.2 * legend_rows) / fig.get_figheight(), 1, 1))
        path = folder / name
        _save_small_png(fig, path, dpi)
        plt.close(fig)
        return path

    written = []
    for family in _curve_families(marked):
        fig, axes = figure(f"BER after {family}")
        for ax, (mesh, bits) in zip(axes, meshes):
            for s in settings:
                chunk = [r for r in marked if r["family"] == family and (r["mesh"], r["bits"]) == (mesh, bits)
                         and setting_of(r) == s and not r["error"] and not math.isnan(r["x"])]
                points = sorted((x[0], finite_mean(r["ber"] for r in c)) for x, c in group(chunk, "x").items())
                if points:
                    x, y = zip(*points)
                    ax.plot(x, y, marker=markers[s], color=colours[s], markersize=4, linewidth=1.2)
            ax.set_xlabel(family, fontsize=7)
        for ax in axes[::ncols]:
            ax.set_ylabel("bit error rate", fontsize=7)
        written.append(finish(fig, axes, f"side_by_side_{_slug(family)}.png"))
    others = _categorical_attacks(marked)
    if others:
        fig, axes = figure("BER after the attacks without a strength")
        width = 0.8 / len(settings)
        for ax, (mesh, bits) in zip(axes, meshes):
            for i, s in enumerate(settings):
                values = [finite_mean(r["ber"] for r in marked if r["attack"] == a and setting_of(r) == s
                                      and (r["mesh"], r["bits"]) == (mesh, bits) and not r["error"]) for a in others]
                at = np.arange(len(others)) + (i - (len(settings) - 1) / 2) * width
                ax.bar(at, np.nan_to_num(values), width, color=colours[s])
                ax.plot(at, values, linestyle="", marker=markers[s], color=colours[s], markersize=3)  # shows a 0
            ax.set_xticks(np.arange(len(others)))
            ax.set_xticklabels(others, rotation=30, ha="right", fontsize=6)
        for ax in axes[::ncols]:
            ax.set_ylabel("bit error rate", fontsize=7)
        written.append(finish(fig, axes, "side_by_side_other_attacks.png"))
    return written


# ---------------------------------------------------------------------------------------------
# The side by side in the documentation

DOC_BEGIN = "<!-- BEGIN generated by meshmark bench --doc: edit bench.side_by_side_doc, not this block -->"
DOC_END = "<!-- END generated by meshmark bench --doc -->"


def side_by_side_doc(grid, rows, out, doc, command):
    """Write the side-by-side section into the Markdown file ``doc``: the block between
    :data:`DOC_BEGIN` and :data:`DOC_END` is replaced (appended under a heading of its own when
    the file has none), and the plots of ``out/plots`` are copied to ``img/GRID/`` beside the
    file. Text outside the block (an explanation written by hand) is kept. Returns the paths
    written."""
    import shutil

    doc, out = Path(doc), Path(out)
    pairs = scheme_pairs(rows)
    if not pairs:
        raise ParameterError(f"grid {grid.name} has one scheme: nothing to put side by side in {doc}")
    images = doc.parent / "img" / grid.name
    names = [n for n in side_by_side_plot_names(rows) if (out / "plots" / n).is_file()]
    if names:
        images.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names:
        shutil.copyfile(out / "plots" / name, images / name)
        written.append(images / name)
    dates = sorted({time.strftime("%Y-%m-%d", time.localtime((out / "results.csv").stat().st_mtime))})
    intro = (f"Generated from one run of\n\n    {command}\n\n"
             f"(finished {dates[0]}; rerunning the command resumes it and rewrites this block; after a change "
             f"of the code, delete `{out}/results.csv` first, or the rows of the old code stay). The grid: "
             f"{grid.description} The same tables are in `{out}/side_by_side.md`, the plots in `{out}/plots/`.")
    body = side_by_side_markdown(grid, rows, pairs=pairs, heading="##", image_prefix=f"img/{grid.name}/", images=names)
    block = f"{DOC_BEGIN}\n\n{intro}\n\n{body.strip()}\n\n{DOC_END}"
    text = doc.read_text(encoding="utf-8") if doc.is_file() else ""
    if DOC_BEGIN in text and DOC_END in text:
        before, _, rest = text.partition(DOC_BEGIN)
        _, _, after = rest.partition(DOC_END)
        text = before + block + after
    else:
        title = f"## {' beside '.join(ordered(s[0] for pair in pairs for s in pair))}, same run"
        text = text.rstrip("\n") + ("\n\n" if text else "") + f"{title}\n\n{block}\n"
    doc.write_text(text, encoding="utf-8")
    return [doc, *written]


def tamper_attack(view):
    """The attack of the tamper-map picture: the top fifth of the model cut away (the crop keeps
    the side the plane's normal points to), which a side view shows."""
    down = 0.0 - np.eye(3)[render.AXES[view.up]]  # 0.0 - x: no "-0" in the spec
    return f"crop:ratio=0.2,mode=plane,normal={down[0]:g},{down[1]:g},{down[2]:g}"


def write_renders(grid, folder, *, mesh_dir=None):
    """Pictures of the grid's first mesh: original beside watermarked (first setting), the
    displacement of every setting, and the tamper map of a region-cropped copy."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    mesh = load_named_mesh(grid.meshes[0], mesh_dir)
    scheme = grid.schemes[0]
    bits = (grid.bits or (default_bits(len(mesh.vertices)),))[0]
    marked = {(mode, strength): embed_setting(mesh, trial_key(0), scheme, mode, strength, bits)
              for mode, strength in grid.settings}
    first = next(iter(marked.values()))
    name = _slug(mesh.name)
    view = render.VIEWS.get(mesh.name, render.View())
    paths = [folder / f"{name}_{picture}.png" for picture in ("original_vs_watermarked", "displacement", "tamper")]
    render.side_by_side(mesh.vertices, first.vertices, mesh.faces, paths[0],
                        titles=("original", f"watermarked ({setting_name((scheme, *grid.settings[0]))})"), view=view)
    copies = {setting_name((scheme, *setting)): result.vertices for setting, result in marked.items()}
    render.displacement_maps(mesh.vertices, mesh.faces, copies, paths[1], view=view)
    spec = tamper_attack(view)
    vertices, faces = attacks.apply(spec, first.vertices, mesh.faces, seed=0)
    report = api.detect((vertices, faces), mesh.data, trial_key(0), record=first.record)
    render.tamper_map(mesh.vertices, mesh.faces, report.vertex_tamper, paths[2],
                      title=f"tamper map after {spec}\n"
                            f"({100 * report.tampered_fraction:.0f} % of readable vertices tampered)",
                      view=view)
    return paths


# ---------------------------------------------------------------------------------------------
# Command line


@click.command("bench", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--grid", "grid_name", type=click.Choice(list(GRIDS)), default="ci", show_default=True, help="Built-in grid.")
@click.option("--meshes", help="Comma-separated mesh names (files in --mesh-dir, or demo).")
@click.option("--attacks", "attack_specs", help="Semicolon-separated attack specs, e.g. 'none;noise:0.003;simplify:0.5'.")
@click.option("--modes", help="Comma-separated modes (crossed with the strengths).")
@click.option("--strengths", help="Comma-separated strengths: RMS numbers, alpha=A (paper mode), mrms=M.")
@click.option("--bits", help="Comma-separated payload lengths [default: 16 below 12,000 vertices, else 64].")
@click.option("--trials", type=int, help="Trials (seeds) per grid point.")
@click.option("--scheme", "--schemes", "scheme_names", help="Comma-separated scheme names, run through the same grid.")
@click.option("--mesh-dir", type=click.Path(file_okay=False), help="Folder of the named meshes [default ../shared/meshes].")
@click.option("--out", default="bench-out", show_default=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary instead of text.")
@click.option("--plots/--no-plots", default=True, show_default=True, help="Write PNG plots.")
@click.option("--renders/--no-renders", default=True, show_default=True, help="Write pictures of the first mesh.")
@click.option("--doc", type=click.Path(dir_okay=False), help="Also write the side-by-side section into this Markdown "
              "file (between its generated-block markers; appended if absent), with its plots in img/GRID/ beside it.")
def bench_command(grid_name, meshes, attack_specs, modes, strengths, bits, trials, scheme_names, mesh_dir, out,
                  as_json, plots, renders, doc):
    """Run a benchmark grid (resumable: rows already in OUT/results.csv are skipped) and write
    Markdown tables, plots and renders to OUT."""
    try:
        grid = build_grid(grid_name, meshes=_split(meshes), attacks_=_split(attack_specs, ";"), modes=_split(modes),
                          strengths=_split(strengths), bits=_split(bits), trials=trials, schemes_=_split(scheme_names))
        started = time.perf_counter()
        added = run_grid(grid, out, mesh_dir=mesh_dir, progress=not as_json)
        written = write_report(grid, out, plots=plots, renders=renders, mesh_dir=mesh_dir)
        if doc:
            options = {"--meshes": meshes, "--attacks": attack_specs, "--modes": modes, "--strengths": strengths,
                       "--bits": bits, "--trials": trials, "--scheme": scheme_names, "--mesh-dir": mesh_dir}
            command = " ".join(["meshmark bench --grid", grid_name, *(f"{k} {shlex.quote(str(v))}" for k, v in
                                                                      options.items() if v is not None),
                                "--out", shlex.quote(str(out)), *([] if plots else ["--no-plots"]),
                                *([] if renders else ["--no-renders"]), "--doc", shlex.quote(str(doc))])
            rows = grid_rows(grid, read_rows(Path(out) / "results.csv"))
            written += side_by_side_doc(grid, rows, out, doc, command)
    except MeshmarkError as error:
        raise click.ClickException(str(error)) from None
    rows = grid_rows(grid, read_rows(Path(out) / "results.csv"))
    verdict = evaluate_targets(rows)
    if as_json:
        def number(value):  # JSON has no NaN
            return None if value is None or math.isnan(value) else value

        targets = [{"target": line["target"].description, "mesh": line["mesh"], "value": number(line["value"]),
                    "met": line["met"], "values": {setting_name(s): number(v) for s, v in line["values"].items()}}
                   for line in verdict["targets"]]
        click.echo(json.dumps({"grid": grid.name, "out": str(out), "rows": len(rows), "added": added,
                               "seconds": time.perf_counter() - started, "files": [str(p) for p in written],
                               "best_setting": verdict["best"] and setting_name(verdict["best"]), "targets": targets,
                               "controls": verdict["controls"]}, indent=2))
        return
    click.echo(f"grid {grid.name}: {added} new rows, {len(rows)} in total, {time.perf_counter() - started:.0f} s")
    versions = ordered(r["code"] for r in rows)
    if len(versions) > 1:
        click.echo(f"warning: the rows come from {len(versions)} versions of the code ({', '.join(versions)})")
    if verdict["targets"]:
        click.echo(f"targets, for {setting_name(verdict['best'])} (the setting meeting most of them):")
    for line in verdict["targets"]:
        state = {True: "met", False: "MISSED", None: "-"}[line["met"]]
        click.echo(f"  {state:6} {line['target'].description} [{line['mesh']}]: {fmt(line['value'])}")
    controls = verdict["controls"]
    if controls["trials"]:
        click.echo(f"  controls: {controls['detected']} of {controls['trials']} detected")
    click.echo("wrote " + ", ".join(str(p) for p in written))
