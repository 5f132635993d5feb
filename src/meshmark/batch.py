"""Catalogues: watermark or check many mesh files at once, on all cores or on a Dask cluster.

A batch is a list of jobs. Each job is a pure function of its files, its settings and the key
(embed: one mesh -> its watermarked copy and record; detect: one suspect and its original -> a
result dict), so the results are bit-identical whichever backend ran them:

- ``serial``: one job after the other in this process;
- ``processes``: a local pool of worker processes (one per core by default);
- ``dask``: a ``dask.distributed`` cluster, given the scheduler's address (``pip install
  'meshmark[cluster]'``; the files must be at the same paths on every worker).

A bad file does not stop the batch: its job returns a :class:`Failure` (the file and a one-line
error) and the report lists it at the end.

Code that runs a ``processes`` batch from a script needs the usual ``if __name__ ==
"__main__":`` guard: workers do not fork the caller, they import its main module afresh.

Examples
--------
>>> import pathlib, tempfile
>>> from meshmark import batch, io
>>> from meshmark.demo import demo_mesh
>>> scratch = tempfile.TemporaryDirectory()
>>> folder = pathlib.Path(scratch.name)
>>> for seed in (1, 2):
...     _ = io.write_mesh(folder / f"part{seed}.ply", *demo_mesh(subdivisions=4, seed=seed))
>>> inputs = batch.expand_inputs([folder / "*.ply"])
>>> jobs = batch.plan_embedding(inputs, folder / "marked")
>>> with batch.make_executor("serial") as executor:
...     report = batch.run(batch.embed_file, jobs, "a long passphrase", executor)
>>> [pathlib.Path(result["output"]).name for result in report.results], report.failures
(['part1.ply', 'part2.ply'], [])
>>> scratch.cleanup()
"""
from __future__ import annotations

import abc
import collections.abc
import contextlib
import glob
import json
import os
import tempfile
import time
import traceback
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from . import io, pool
from .errors import MeshFileError, MeshmarkError, ParameterError
from .io.atomic import check_target
from .keys import as_key
from .pool import START_METHOD as DEFAULT_START_METHOD
from .pool import THREAD_LIMIT_VARIABLES, WORKER_PRELOAD, available_cores, is_catalogue, is_pattern
from .record import record_path_for
from .registry import Registry

__all__ = [
    "MESH_SUFFIXES",
    "BACKENDS",
    "BatchReport",
    "CatalogueError",
    "DetectJob",
    "EmbedJob",
    "Executor",
    "Failure",
    "available_cores",
    "backend_names",
    "detect_file",
    "embed_file",
    "expand_inputs",
    "is_catalogue",
    "make_executor",
    "plan_detection",
    "plan_embedding",
    "register_backend",
    "run",
]

#: File name endings searched for in folders and glob matches (the formats meshmark.io reads).
MESH_SUFFIXES = tuple("." + name for name in io.FORMATS)
TAMPER_MAP_SUFFIX = ".tamper.ply"
REPORT_SUFFIX = ".report.html"
REPORT_INDEX = "index.html"
CLUSTER_INSTALL_HINT = "pip install 'meshmark[cluster]'"


class CatalogueError(MeshmarkError):
    """A batch cannot start: no input files, clashing output names, an output that would replace
    an input, an unreachable cluster."""


@dataclass(frozen=True)
class Failure:
    """A job that did not succeed: its input file and a one-line error (plus a traceback when
    ``MESHMARK_DEBUG`` is set)."""

    input: str
    error: str
    traceback: str | None = field(default=None, compare=False)

    def to_dict(self):
        out = {"input": self.input, "error": self.error}
        if self.traceback:
            out["traceback"] = self.traceback
        return out


# --------------------------------------------------------------------------- inputs


def _is_mesh_file(path: Path) -> bool:
    # Hidden files are skipped: half-written temporaries of atomic writes start with a dot.
    return path.suffix.lower() in MESH_SUFFIXES and not path.name.startswith(".") and path.is_file()


def expand_inputs(items) -> list[Path]:
    """The mesh files named by files, folders and glob patterns, in a stable order.

    A folder gives the mesh files directly inside it (by extension: ``MESH_SUFFIXES``; use a
    pattern such as ``"parts/**/*.obj"`` for sub-folders); a pattern gives the mesh files it
    matches (``**`` spans folders). A file named explicitly is kept whatever its extension or
    existence, so that its job reports what is wrong with it. Duplicates are dropped.

    Raises
    ------
    CatalogueError
        No inputs, or a folder or pattern that yields no mesh file (a typo, most likely).
    """
    found, seen = [], set()
    for item in items:
        path = Path(item)
        if path.is_dir():
            matches = sorted(p for p in path.iterdir() if _is_mesh_file(p))
            if not matches:
                raise CatalogueError(f"{item}: the folder holds no mesh files ({', '.join(MESH_SUFFIXES)})")
        elif is_pattern(item):
            matches = sorted(Path(p) for p in glob.glob(str(item), recursive=True) if _is_mesh_file(Path(p)))
            if not matches:
                raise CatalogueError(f"{item}: the pattern matches no mesh files ({', '.join(MESH_SUFFIXES)})")
        else:
            matches = [path]
        for match in matches:
            identity = _identity(match)
            if identity not in seen:
                seen.add(identity)
                found.append(match)
    if not found:
        raise CatalogueError("no input files given")
    return found


def _identity(path: Path):
    """What makes two paths the same file: device and inode when it exists (hard links too)."""
    try:
        status = path.stat()
        return (status.st_dev, status.st_ino)
    except OSError:
        return os.path.realpath(path)  # also for a symbolic link loop (where Path.resolve raises)


def _prepare_folder(folder: Path, role: str) -> None:
    if folder.exists() and not folder.is_dir():
        raise CatalogueError(f"{folder}: the {role} is a file, not a folder")
    if not folder.parent.is_dir():
        raise CatalogueError(f"{folder}: the {role}'s parent folder does not exist")
    folder.mkdir(exist_ok=True)


def _tree_root(inputs) -> Path:
    """The deepest folder holding every input: outputs mirror the inputs' tree below it."""
    parents = [os.path.abspath(p.parent) for p in inputs]
    try:
        return Path(os.path.commonpath(parents)) if parents else Path(".")
    except ValueError:  # different drives (Windows): no common tree, so flat
        return Path(os.path.abspath(inputs[0].parent))


def _relative_in_tree(source: Path, root: Path) -> Path:
    try:
        return Path(os.path.abspath(source)).relative_to(root)
    except ValueError:
        return Path(source.name)


def _outputs_in(folder: Path, inputs, suffix="") -> list[Path]:
    """``folder / (input path below the inputs' common folder + suffix)`` for every input, so that
    ``deep/a/teapot.obj`` and ``deep/b/teapot.obj`` go to ``folder/a/`` and ``folder/b/``
    (inputs in one folder land directly in ``folder``); refuses two inputs of the same path."""
    outputs, taken = [], {}
    root = _tree_root(inputs)
    for source in inputs:
        relative = _relative_in_tree(source, root)
        output = folder / relative.parent / (relative.name + suffix)
        # Case-folded: on macOS and Windows "Part.obj" and "part.obj" are one file.
        other = taken.setdefault(str(relative.parent / (relative.name + suffix)).casefold(), source)
        if other is not source:
            raise CatalogueError(f"{other} and {source} would both be written to {output}; "
                                 "rename one or run them into different folders")
        outputs.append(output)
    return outputs


def _make_subfolders(folder: Path, outputs) -> None:
    """The sub-folders of ``folder`` that mirrored outputs need (``folder`` itself exists)."""
    for parent in sorted({o.parent for o in outputs}):
        if parent != folder:
            parent.mkdir(parents=True, exist_ok=True)


def _refuse_replacing(inputs, written) -> None:
    protected = {_identity(p) for p in inputs}
    for path in written:
        if _identity(path) in protected:
            raise CatalogueError(f"{path}: would replace an input file; choose another output folder")


# --------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class EmbedJob:
    """Watermark ``source`` into ``output`` (and its record ``output.meshmark.json``).

    ``settings`` are :func:`meshmark.embed` keyword arguments (message, bits, scheme and the
    scheme's parameters).
    """

    source: Path
    output: Path
    settings: dict = field(default_factory=dict)
    force: bool = False
    allow_float32: bool = False
    resume: bool = False


@dataclass(frozen=True)
class DetectJob:
    """Check ``suspect`` against ``original`` (None for blind schemes).

    ``record`` None means the record beside the suspect, as for one file. ``settings`` are
    :func:`meshmark.detect` keyword arguments (message, false_alarm, scheme).
    """

    suspect: Path
    original: Path | None
    record: Path | None = None
    tamper_map: Path | None = None
    settings: dict = field(default_factory=dict)
    force: bool = False
    report: Path | None = None


def plan_embedding(inputs, out_dir, *, force=False, allow_float32=False, resume=False, **settings) -> list[EmbedJob]:
    """One :class:`EmbedJob` per input, writing a file of the same name into ``out_dir``, in the
    sub-folders the inputs have below their common folder (``'deep/**/*.obj'`` keeps ``a/`` and
    ``b/`` apart).

    Creates ``out_dir`` (not its parents) when missing. ``settings`` go to :func:`meshmark.embed`.
    With ``resume``, an output that exists is kept when it is complete and verified (what an
    interrupted run had finished; :func:`embed_file`), else it fails as without resume.

    Raises
    ------
    CatalogueError
        Two inputs of the same file name, or an output or record that would replace an input.
        Existing outputs are refused file by file (without ``force``), like for one file.
    """
    inputs = [Path(p) for p in inputs]
    out_dir = Path(out_dir)
    outputs = _outputs_in(out_dir, inputs)
    _refuse_replacing(inputs, outputs + [record_path_for(o) for o in outputs])
    _prepare_folder(out_dir, "output folder")
    _make_subfolders(out_dir, outputs)
    return [EmbedJob(source, output, dict(settings), force, allow_float32, resume) for source, output in zip(inputs, outputs)]


def plan_detection(suspects, original=None, *, record=None, tamper_dir=None, force=False, report_dir=None,
                   **settings) -> list[DetectJob | Failure]:
    """One :class:`DetectJob` per suspect, or a :class:`Failure` when its original or record
    cannot be found.

    Parameters
    ----------
    suspects : list of path
    original : path, optional
        A mesh file (every suspect against it) or a folder, where a suspect's original is the
        file of the same name (as a catalogue embedding writes it), else the only mesh file of the
        same stem (a copy converted to another format). None for blind schemes.
    record : path, optional
        A record file (for every suspect) or a folder holding ``NAME.meshmark.json`` for the
        suspect's file name or, failing that, the original's (the watermarked copy's name when a
        catalogue embedding made it). None: the record beside each suspect, if any, as for one file.
    tamper_dir : path, optional
        Folder for tamper maps, ``SUSPECT_NAME.tamper.ply`` (created when missing).
    report_dir : path, optional
        Folder for HTML reports, ``SUSPECT_NAME.report.html`` (created when missing); the
        caller writes its ``index.html`` (:func:`meshmark.report.write_index`).
    **settings
        :func:`meshmark.detect` keyword arguments.
    """
    suspects = [Path(p) for p in suspects]
    original = None if original is None else Path(original)
    record = None if record is None else Path(record)
    if original is not None and not original.exists():
        raise CatalogueError(f"{original}: no such original file or folder")
    if record is not None and not record.exists():
        raise CatalogueError(f"{record}: no such record file or folder")
    originals = _MeshFolder(original) if original is not None and original.is_dir() else None
    maps = [None] * len(suspects)
    if tamper_dir is not None:
        maps = _outputs_in(Path(tamper_dir), suspects, TAMPER_MAP_SUFFIX)
        _refuse_replacing(suspects + ([original] if original and not originals else []), maps)
        _prepare_folder(Path(tamper_dir), "tamper map folder")
        _make_subfolders(Path(tamper_dir), maps)
    reports = [None] * len(suspects)
    if report_dir is not None:
        reports = _outputs_in(Path(report_dir), suspects, REPORT_SUFFIX)
        _refuse_replacing(suspects + ([original] if original and not originals else []), reports)
        _prepare_folder(Path(report_dir), "report folder")
        _make_subfolders(Path(report_dir), reports)
    plan = []
    root = _tree_root(suspects)
    for suspect, tamper_map, report in zip(suspects, maps, reports):
        try:
            its_original = originals.match(suspect, _relative_in_tree(suspect, root)) if originals else original
            its_record = _record_in(record, suspect, its_original) if record is not None and record.is_dir() else record
        except MeshmarkError as error:
            plan.append(Failure(str(suspect), _one_line_naming(error, suspect)))
            continue
        plan.append(DetectJob(suspect, its_original, its_record, tamper_map, dict(settings), force, report))
    return plan


class _MeshFolder:
    """The mesh files of a folder, looked up by file name, then by stem."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.files = sorted(p for p in folder.iterdir() if _is_mesh_file(p))
        self.by_name = {p.name: p for p in self.files}

    def match(self, suspect: Path, relative: Path | None = None) -> Path:
        if relative is not None and relative.parent != Path(".") and _is_mesh_file(self.folder / relative):
            return self.folder / relative  # the same place in a mirrored tree
        if suspect.name in self.by_name:
            return self.by_name[suspect.name]
        same_stem = [p for p in self.files if p.stem == suspect.stem]
        if len(same_stem) == 1:
            return same_stem[0]
        if same_stem:
            names = ", ".join(p.name for p in same_stem)
            raise CatalogueError(f"{suspect}: several possible originals in {self.folder} ({names}); "
                                 "check this one against its original file")
        raise CatalogueError(f"{suspect}: no original named {suspect.name} or {suspect.stem}.* in {self.folder}")


def _record_in(folder: Path, suspect: Path, original: Path | None) -> Path:
    names = [suspect.name] + ([original.name] if original is not None and original.name != suspect.name else [])
    for name in names:
        candidate = record_path_for(folder / name)
        if candidate.is_file():
            return candidate
    tried = " or ".join(record_path_for(name).name for name in names)
    raise CatalogueError(f"{suspect}: no record {tried} in {folder}")


def embed_file(job: EmbedJob, key) -> dict | Failure:
    """Run one :class:`EmbedJob`: the result as :func:`meshmark.embed`'s ``to_dict`` plus the
    input, output and record paths and any warnings; or a :class:`Failure`."""

    def work():
        # Refuse a finished output before the work, not after it (re-running a catalogue); what a
        # killed run half published is taken back first (check_target).
        for path in (job.output, record_path_for(job.output)):
            try:
                check_target(path, force=job.force)
            except MeshFileError:
                if not job.resume:
                    raise
                return _completed(job, key)
        from . import api

        mesh = io.load_mesh(job.source)
        result = api.embed(mesh, key, **job.settings)
        written = result.save(job.output, force=job.force, allow_float32=job.allow_float32)
        return {"input": str(job.source), "output": str(job.output), "record_path": str(written), **result.to_dict()}

    return _guarded(job.source, work)


def _completed(job: EmbedJob, key) -> dict:
    """The result of an output a previous run completed (``--resume``), after checking that it
    is what this job would make: its record verifies with the key (MAC), names the input's hash
    and the output's, and has the job's scheme, payload and parameters. Else the MeshFileError
    that says what differs (the file then fails, as an existing output does without resume)."""
    from .payload import commitment
    from .record import load_record, mesh_hash, verify_record

    record_path = record_path_for(job.output)

    def differs(why):
        return MeshFileError(job.output, f"exists but is not a complete output of {job.source} with these settings "
                                         f"({why}); use --force to replace it")

    if not (job.output.is_file() and record_path.is_file()):
        raise differs("its mesh or its record is missing")
    try:
        record = load_record(record_path)
        source = io.load_mesh(job.source)
        if verify_record(record, as_key(key), source.vertices, source.faces, str(record_path)):
            raise differs("its record was made with another key")
        written = io.load_mesh(job.output)
    except MeshmarkError as error:
        raise differs(" ".join(str(error).split())) from None
    if (record.get("watermarked") or {}).get("sha256") != mesh_hash(written.vertices, written.faces):
        raise differs("the mesh is not the one its record names")
    settings = dict(job.settings)
    message = settings.pop("message", None)
    payload = record["payload"]
    if settings.pop("scheme", record["scheme"]) != record["scheme"]:
        raise differs(f"made with the {record['scheme']} scheme")
    bits = settings.pop("bits", None)
    if message is not None:
        if payload["kind"] != "message" or payload.get("commitment") != commitment(as_key(key), message):
            raise differs("it carries another payload than this message")
    elif payload["kind"] != "key" or (bits is not None and payload["bits"] != bits):
        raise differs("it carries another payload")
    for name, value in settings.items():
        if name != "mrms" and record["params"].get(name) != value:
            raise differs(f"made with {name} {record['params'].get(name)!r}")
    return {"input": str(job.source), "output": str(job.output), "record_path": str(record_path), "resumed": True,
            "record": record, "distortion": record.get("distortion", {}), "info": {}, "timing": {"total": 0.0}}


def detect_file(job: DetectJob, key) -> dict | Failure:
    """Run one :class:`DetectJob`: the result as :meth:`meshmark.Detection.to_dict` plus the
    suspect, original, record and tamper map paths; or a :class:`Failure`."""

    def work():
        from . import api

        for path in (job.tamper_map, job.report):
            if path is not None:
                check_target(path, force=job.force)
        report = api.detect(str(job.suspect), None if job.original is None else str(job.original), key,
                            record=None if job.record is None else str(job.record), **job.settings)
        if job.tamper_map is not None and not report.blind:  # a blind scheme localises nothing
            report.write_tamper_map(job.tamper_map, force=job.force)
        if job.report is not None:
            report.write_report(job.report, force=job.force)
        paths = {"input": str(job.suspect), "original": _text(job.original), "record_path": _text(job.record),
                 "tamper_map": _text(job.tamper_map) if not report.blind else None, "report": _text(job.report)}
        return {**paths, **report.to_dict()}

    return _guarded(job.suspect, work)


def _text(path):
    return None if path is None else str(path)


def _guarded(source, work) -> dict | Failure:
    """Run ``work``; any error becomes a Failure, so one bad file cannot stop a batch."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = work()
    except Exception as error:  # noqa: BLE001 - every error of one file is that file's failure
        message = _one_line_naming(error, source)
        if not isinstance(error, MeshmarkError):
            message = f"internal error: {error.__class__.__name__}: {message}"
        return Failure(str(source), message, traceback.format_exc() if os.environ.get("MESHMARK_DEBUG") else None)
    notes = [str(w.message) for w in caught]
    if notes:
        result["warnings"] = result.get("warnings", []) + notes
    return _plain(result)


def _one_line_naming(error, source) -> str:
    text = " ".join(str(error).split()) or error.__class__.__name__
    # A MeshFileError names its file already (the input, or the output it refused).
    return text if isinstance(error, MeshFileError) or str(source) in text else f"{source}: {text}"


def _plain(value):
    """Built-in types only (numpy scalars and arrays become numbers and lists), so that results
    pickle anywhere and compare exactly."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalar or array
        return _plain(value.tolist())
    if isinstance(value, os.PathLike):
        return str(value)
    return value


# --------------------------------------------------------------------------- running


class _Blob(bytes):
    """A result packed by `_pack`."""


def _pack(result):
    """A result as compressed JSON, or itself when it is not JSON (a plug-in's own objects)."""
    try:
        return _Blob(zlib.compress(json.dumps(result, separators=(",", ":")).encode("utf-8"), 1))
    except (TypeError, ValueError):
        return result


def _unpack(item):
    return json.loads(zlib.decompress(item)) if isinstance(item, _Blob) else item


class PackedResults(collections.abc.Sequence):
    """The results of a batch, each kept as compressed JSON and unpacked when read: about 1 kB
    per file instead of about 11 kB of Python objects (a detection's sections, bits and
    evidence), so memory stays flat over a catalogue of thousands of files. Results are plain
    JSON values (``_plain``), so unpacking gives them back exactly."""

    def __init__(self, packed=()):
        self._packed = list(packed)

    def __len__(self):
        return len(self._packed)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [_unpack(item) for item in self._packed[index]]
        return _unpack(self._packed[index])

    def __eq__(self, other):
        return isinstance(other, collections.abc.Sequence) and list(self) == list(other)

    def __repr__(self):
        return f"PackedResults({list(self)!r})"


@dataclass
class BatchReport:
    """The outcome of :func:`run`: results and failures, each in input order."""

    results: list
    failures: list
    backend: str
    workers: int
    seconds: float

    @property
    def total(self) -> int:
        return len(self.results) + len(self.failures)

    def to_dict(self):
        return {
            "results": list(self.results),
            "failures": [f.to_dict() for f in self.failures],
            "summary": {"files": self.total, "succeeded": len(self.results), "failed": len(self.failures),
                        "backend": self.backend, "workers": self.workers, "seconds": self.seconds},
        }


def run(function, items, key, executor, *, progress=None) -> BatchReport:
    """Run ``function(job, key)`` for every job of ``items`` on ``executor``.

    Parameters
    ----------
    function : :func:`embed_file` or :func:`detect_file`
    items : list of jobs, possibly with :class:`Failure` entries (from :func:`plan_detection`),
        which are reported as they are.
    key : str, bytes or Key
        Stretched once here, not in every worker.
    executor : Executor
        From :func:`make_executor`.
    progress : callable, optional
        Called with each job's result or Failure as it finishes (in completion order).
    """
    started = time.perf_counter()
    key = as_key(key)
    items = list(items)
    outcomes = [item if isinstance(item, Failure) else None for item in items]
    jobs = [(i, item) for i, item in enumerate(items) if not isinstance(item, Failure)]
    report = progress or (lambda outcome: None)
    for failure in (o for o in outcomes if o is not None):
        report(failure)
    for index, outcome in executor.run(function, [job for _, job in jobs], key):
        # Kept packed: thousands of results as Python objects would grow the memory (issue 17).
        outcomes[jobs[index][0]] = outcome if isinstance(outcome, Failure) else _pack(outcome)
        report(outcome)
    return BatchReport(
        results=PackedResults([o for o in outcomes if not isinstance(o, Failure)]),
        failures=[o for o in outcomes if isinstance(o, Failure)],
        backend=executor.name,
        workers=executor.workers,
        seconds=time.perf_counter() - started,
    )


class Executor(abc.ABC):
    """Runs ``function(job, *shared)`` for many jobs; use as a context manager (or ``close()``).

    Subclasses registered with :func:`register_backend` (or the ``meshmark.backends`` entry
    point group) implement :meth:`run`.
    """

    name = "?"
    workers = 1

    @abc.abstractmethod
    def run(self, function, jobs, *shared):
        """Yield ``(index of the job, outcome)`` as each job finishes, in any order. A job whose
        worker could not run it yields a :class:`Failure`."""

    def close(self):
        """Release workers and connections."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _backend(name, cls):
    """The registry's ``make``: check that ``cls`` is an Executor subclass and name it."""
    if not (isinstance(cls, type) and issubclass(cls, Executor)):
        raise TypeError(f"backend {name!r} must be a subclass of meshmark.batch.Executor, got {cls!r}")
    cls.name = name  # reports say which backend ran a batch
    return cls


#: Executor classes by backend name: the built-ins below and those of the ``meshmark.backends``
#: entry point group (``[project.entry-points."meshmark.backends"]`` in a package's
#: ``pyproject.toml``, e.g. ``slurm = "mypackage.slurm:SlurmExecutor"``).
BACKENDS = Registry("backend", entry_points="meshmark.backends", make=_backend)


def register_backend(name):
    """Class decorator: make an :class:`Executor` available to :func:`make_executor` as ``name``."""
    return BACKENDS.register(name)


def backend_names():
    """Names of the registered backends, sorted."""
    return BACKENDS.names()


def make_executor(name="processes", **options) -> Executor:
    """An executor by backend name: ``serial``, ``processes`` (``workers=``), ``dask``
    (``address=``) or one from the ``meshmark.backends`` entry points.

    Raises
    ------
    CatalogueError
        For an unknown backend (the message lists the known ones); the built-in backends raise
        it too for a bad option value (``workers=0``, an unreachable Dask scheduler).
    """
    try:
        executor_class = BACKENDS.get(name)
    except ParameterError as error:
        # A catalogue error like every other problem with a batch's set-up.
        raise CatalogueError(str(error)) from None
    return executor_class(**options)


def _retried(job):
    """A job to run again after its worker was killed mid-way (the pool kills every worker when
    one dies): an embedding keeps an output it had finished, once it verifies (resume). (A
    detection killed just after writing its tamper map would find it there; that is left as an
    "exists" failure rather than risk replacing a file that was there before.)"""
    import dataclasses

    return dataclasses.replace(job, resume=True) if isinstance(job, EmbedJob) else job


def _marker(folder, index):
    return os.path.join(folder, str(index))


def _tracked(function, job, index, markers, *shared):
    """``function(job, *shared)`` in a worker, leaving a marker file while it runs, so that the
    parent can tell, when a worker dies, which jobs had started (:class:`ProcessExecutor`)."""
    marker = _marker(markers, index)
    with open(marker, "wb"):
        pass
    try:
        return function(job, *shared)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(marker)


def _failure_of_worker(job, error) -> Failure:
    source = getattr(job, "source", None) or getattr(job, "suspect", "?")
    text = " ".join(str(error).split()) or error.__class__.__name__
    return Failure(str(source), f"{source}: the worker could not run this job ({error.__class__.__name__}: {text})")


@register_backend("serial")
class SerialExecutor(Executor):
    """Every job in this process, one after the other."""

    def run(self, function, jobs, *shared):
        for index, job in enumerate(jobs):
            yield index, function(job, *shared)


@register_backend("processes")
class ProcessExecutor(Executor):
    """A local pool of worker processes, ``workers`` of them (default: every available core).

    Workers start once and stay for the whole batch, each job a function call in one of them.
    Each worker gets ``cores // workers`` threads for BLAS, OpenMP and meshmark's own KD-tree
    queries: the variables in ``THREAD_LIMIT_VARIABLES`` are set from the executor's creation to
    its ``close()`` (unless already set), because those libraries read them once, when they load
    (``MESHMARK_THREADS``, :mod:`meshmark._threads`, is read at each query). Workers are forked
    from a ``forkserver`` that imported meshmark and everything a job needs (``WORKER_PRELOAD``)
    once, and that starts when the executor is made, or earlier (the command line starts it
    before importing the pipeline, :func:`meshmark.pool.start_early`), so that its imports
    overlap the caller's (``spawn`` where there is no forkserver, e.g. Windows); never from the
    caller itself, whose live threads (tqdm's monitor, BLAS pools, embree) can leave a forked
    child hanging on a lock. A forkserver already started by other code keeps the environment it
    started with.
    """

    def __init__(self, workers=None, start_method=None):
        self.workers = int(workers or available_cores())
        if self.workers < 1:
            raise CatalogueError(f"workers must be at least 1, got {workers}")
        self.start_method = start_method or DEFAULT_START_METHOD
        self._pool = None
        self._environment = None
        self._limit_threads()
        if self.start_method == "forkserver":
            pool.start_forkserver(self.workers)  # its imports overlap the caller's planning

    def _limit_threads(self):
        if self._environment is None:  # a pool restarted after a worker died keeps the first's
            self._environment = contextlib.ExitStack()
            self._environment.enter_context(pool.limited_threads(self.workers))

    def _start(self, jobs):
        if self._pool is not None:
            return
        from concurrent.futures import ProcessPoolExecutor

        self._limit_threads()
        self.workers = min(self.workers, max(jobs, 1))  # no idle processes for a small batch
        self._pool = ProcessPoolExecutor(self.workers, mp_context=self._context())

    def _context(self):
        return pool.context(self.start_method)

    def run(self, function, jobs, *shared):
        """As :meth:`Executor.run`. A worker that dies (killed, out of memory) breaks the pool
        and with it every job in flight: the jobs it had not started are run again in a new
        pool, and those that were running are each run again alone, so that only the job that
        kills its worker fails (a :class:`Failure` saying so) and no other file is lost."""
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        jobs = list(jobs)
        if not jobs:
            return
        with tempfile.TemporaryDirectory(prefix="meshmark-jobs-") as markers:
            waiting, again = list(range(len(jobs))), False
            while waiting:
                self._start(len(waiting))
                # After a break, the jobs without a marker are run again as retries too: one that
                # finished just before the break (its marker gone, its result lost with the pool)
                # has published its output, which a plain re-run would refuse as existing.
                futures = {self._pool.submit(_tracked, function, _retried(jobs[i]) if again else jobs[i], i, markers,
                                             *shared): i for i in waiting}
                waiting, running = [], []
                try:
                    for future in as_completed(futures):
                        index = futures[future]
                        try:
                            yield index, future.result()
                        except BrokenProcessPool:  # some worker died: which jobs had started?
                            (running if os.path.exists(_marker(markers, index)) else waiting).append(index)
                        except Exception as error:  # noqa: BLE001 - could not unpickle, or the like
                            yield index, _failure_of_worker(jobs[index], error)
                finally:
                    for future in futures:
                        future.cancel()
                if running or waiting:
                    self._pool.shutdown(wait=True, cancel_futures=True)
                    self._pool, again = None, True
                for index in sorted(running):
                    yield index, self._alone(function, _retried(jobs[index]), index, markers, shared)

    def _alone(self, function, job, index, markers, shared):
        """Run one job in a pool of its own: its result, or a Failure if it kills that worker too."""
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        with ProcessPoolExecutor(1, mp_context=self._context()) as pool:
            try:
                return pool.submit(_tracked, function, job, index, markers, *shared).result()
            except BrokenProcessPool:
                source = getattr(job, "source", None) or getattr(job, "suspect", "?")
                return Failure(str(source), f"{source}: the worker process died on this file (killed, or out of "
                                            "memory); the other files were not affected")
            except Exception as error:  # noqa: BLE001
                return _failure_of_worker(job, error)

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._environment is not None:
            self._environment.close()  # the caller's thread settings given back
            self._environment = None


@register_backend("dask")
class DaskExecutor(Executor):
    """Jobs on a ``dask.distributed`` cluster: ``address`` of its scheduler (``tcp://host:8786``).

    Every worker needs meshmark installed and the files at the same paths (a shared file
    system). The key is sent to the workers once, so use a cluster you trust (with TLS across
    machines). Dask's nannies already limit BLAS and OpenMP to one thread per worker thread;
    start workers with ``--nthreads 1`` and one process per core (``--nworkers N``).
    """

    def __init__(self, address, timeout=10):
        try:
            from distributed import Client
        except ImportError:
            raise CatalogueError(f"running on a Dask cluster needs dask.distributed: {CLUSTER_INSTALL_HINT}") from None
        try:
            self._client = Client(address, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as error:
            raise CatalogueError(f"cannot reach the Dask scheduler at {address}: {' '.join(str(error).split())}") from None
        self.address = address
        self.workers = max(1, sum(self._client.nthreads().values()))

    def run(self, function, jobs, *shared):
        from distributed import as_completed

        jobs = list(jobs)
        if not jobs:
            return
        # Send the shared arguments (the key) once, not with every job.
        scattered = [self._client.scatter(value, broadcast=True, hash=False) for value in shared]
        futures = [self._client.submit(function, job, *scattered, pure=False) for job in jobs]
        index_of = {future.key: index for index, future in enumerate(futures)}
        try:
            for future in as_completed(futures, loop=self._client.loop):
                index = index_of[future.key]
                try:
                    yield index, future.result()
                except Exception as error:  # noqa: BLE001 - the worker died or could not import meshmark
                    yield index, _failure_of_worker(jobs[index], error)
                future.release()
        finally:
            self._client.cancel(futures)

    def close(self):
        self._client.close()
