"""The catalogue index: a shape signature of every original, to find which one a suspect comes from.

Non-blind detection needs the suspect's original, and a leaked copy is never named like it. A
:class:`Catalogue` holds, for every original file, its content hash, the hash of its geometry
(the one watermark records name) and its :mod:`meshmark.signature`; :meth:`Catalogue.query`
ranks the originals by how well their shape (or a part of it) matches a suspect, and
:func:`meshmark.identify.identify` runs the detector on the best few.

Building is incremental and keyed by content: :meth:`Catalogue.update` with the same inputs
again computes signatures only for files that are new or whose bytes changed (a file whose
path, size and modification time are those indexed is taken as unchanged without reading it;
a moved or copied file whose bytes are indexed is not recomputed) and drops the files that are
no longer among the inputs. Signatures are computed by :mod:`meshmark.batch` executors (this
process, local processes or a Dask cluster).

The index file (``.mmi``) is binary, versioned and checksummed::

    8 bytes   magic  b"\\x89MMI\\r\\n\\x1a\\n"
    4 bytes   format version (little-endian uint32)
    4 bytes   header length H
    H bytes   header, UTF-8 JSON: signature parameters, entry count, array names/types/shapes
    ...       the arrays, back to back (signatures, hashes, sizes, times, counts, paths)
    32 bytes  SHA-256 of everything before it

Reading one refuses a foreign file, another format version, a truncated or altered file, each
with a one-line :class:`~meshmark.errors.IndexFileError`. Writing goes through
:func:`meshmark.io.atomic.write_atomic` (all or nothing).

Examples
--------
>>> import pathlib, tempfile
>>> from meshmark import io
>>> from meshmark.demo import demo_mesh
>>> scratch = tempfile.TemporaryDirectory()
>>> folder = pathlib.Path(scratch.name)
>>> for seed in (1, 2, 3):
...     _ = io.write_mesh(folder / f"part{seed}.ply", *demo_mesh(subdivisions=3, seed=seed))
>>> catalogue = Catalogue.build([folder])
>>> len(catalogue), len(catalogue.last_update.added)
(3, 3)
>>> catalogue.save(folder / "parts.mmi")
>>> again = Catalogue.load(folder / "parts.mmi")
>>> best = again.query(io.load_mesh(folder / "part2.ply"), top=1)[0]
>>> pathlib.Path(best.path).name, best.distance < 0.01
('part2.ply', True)
>>> scratch.cleanup()
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import io, signature as signatures
from ._version import __version__
from .errors import IndexFileError, MeshFileError, MeshmarkError, ParameterError
from .io.atomic import write_atomic
from .record import mesh_hash

__all__ = ["Catalogue", "Entry", "Match", "UpdateReport", "MAGIC", "VERSION", "SUFFIX", "signature_file"]

MAGIC = b"\x89MMI\r\n\x1a\n"
VERSION = 1
SUFFIX = ".mmi"
FORMAT = "meshmark-index"
_PREFIX = struct.Struct("<8sII")  # magic, version, header length
_DIGEST = 32
#: Candidates re-ranked by the refined (interpolated) distance before the best are returned.
DEFAULT_RERANK = 50
_HASH_BLOCK = 1 << 20


@dataclass(frozen=True)
class Entry:
    """One indexed original: its path (absolute, as given), the SHA-256 of the file's bytes, the
    SHA-256 of its geometry as records name it (:func:`meshmark.record.mesh_hash`), its size
    and modification time when indexed, and its vertex and face counts."""

    path: str
    sha256: str
    mesh_sha256: str
    size: int
    mtime_ns: int
    vertices: int
    faces: int


@dataclass(frozen=True)
class Match:
    """An original ranked for a suspect: ``rank`` (0 = best), ``distance`` between the
    signatures (0 = the same shape; copies attacked as the detector tolerates score 0.01-0.1,
    other shapes mostly above 0.1), and its :class:`Entry`."""

    rank: int
    distance: float
    entry: Entry

    @property
    def path(self) -> str:
        return self.entry.path

    def to_dict(self):
        return {"path": self.path, "rank": self.rank, "signature_distance": self.distance}


@dataclass
class UpdateReport:
    """What :meth:`Catalogue.update` did: paths added, changed (new bytes), dropped (no longer
    among the inputs) and unchanged; signatures computed; files that failed
    (:class:`meshmark.batch.Failure`) and are not in the index."""

    added: list = field(default_factory=list)
    changed: list = field(default_factory=list)
    dropped: list = field(default_factory=list)
    unchanged: list = field(default_factory=list)
    computed: int = 0
    failures: list = field(default_factory=list)
    seconds: float = 0.0
    backend: str = "serial"
    workers: int = 1

    def to_dict(self):
        return {"added": len(self.added), "changed": len(self.changed), "dropped": len(self.dropped),
                "unchanged": len(self.unchanged), "computed": self.computed,
                "failures": [f.to_dict() for f in self.failures], "seconds": self.seconds,
                "backend": self.backend, "workers": self.workers}


@dataclass(frozen=True)
class SignatureJob:
    """Compute the signature of one original file (a job for a :mod:`meshmark.batch` executor)."""

    path: str
    spec: dict


def signature_file(job: SignatureJob, *shared):
    """Run one :class:`SignatureJob`: a dict with the entry's fields and the encoded signature
    as bytes, or a :class:`meshmark.batch.Failure` naming the file."""
    from .batch import Failure

    try:
        spec = signatures.SignatureSpec.from_dict(job.spec)
        content = _file_hash(job.path)
        mesh = io.load_mesh(job.path)
        if not len(mesh.faces):
            raise MeshFileError(job.path, "has no faces (a point cloud): a signature needs a surface")
        encoded = signatures.encode(signatures.describe(mesh.vertices, mesh.faces, spec))
        status = os.stat(job.path)
        return {"path": job.path, "sha256": content, "mesh_sha256": mesh_hash(mesh.vertices, mesh.faces),
                "size": status.st_size, "mtime_ns": status.st_mtime_ns, "vertices": len(mesh.vertices),
                "faces": len(mesh.faces), "signature": encoded.tobytes()}
    except Exception as error:  # noqa: BLE001 - one bad file is that file's failure, never the batch's
        text = " ".join(str(error).split()) or error.__class__.__name__
        if not isinstance(error, MeshmarkError):
            text = f"internal error: {error.__class__.__name__}: {text}"
        return Failure(job.path, text if job.path in text else f"{job.path}: {text}")


def _file_hash(path):
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(_HASH_BLOCK), b""):
            digest.update(block)
    return digest.hexdigest()


class Catalogue:
    """Shape signatures of many originals (see the module docstring).

    Parameters
    ----------
    spec : meshmark.signature.SignatureSpec, optional
        The signature; every entry of one catalogue has the same.
    """

    def __init__(self, spec=None):
        self.spec = spec or signatures.SignatureSpec()
        self.entries: list[Entry] = []
        self.signatures = np.zeros((0, self.spec.parts, self.spec.size), dtype=np.uint8)
        self.last_update: UpdateReport | None = None
        #: The header of the file this catalogue was loaded from (format, version, created, ...).
        self.header: dict = {}
        self._norms = None

    def __len__(self):
        return len(self.entries)

    def __repr__(self):
        return f"Catalogue({len(self)} originals, signature {self.spec.descriptor})"

    # ---------------------------------------------------------------- building

    @classmethod
    def build(cls, inputs, *, spec=None, executor=None, progress=None) -> "Catalogue":
        """A new catalogue of the mesh files named by ``inputs`` (files, folders, glob
        patterns, as :func:`meshmark.batch.expand_inputs` takes them); the report of the build
        is ``last_update``. Files that fail are listed there, not indexed."""
        catalogue = cls(spec)
        catalogue.update(inputs, executor=executor, progress=progress)
        return catalogue

    def update(self, inputs, *, executor=None, progress=None, rehash=False) -> UpdateReport:
        """Make the catalogue hold exactly the mesh files named by ``inputs``.

        Parameters
        ----------
        inputs : list of path
            Files, folders (their mesh files) and glob patterns.
        executor : meshmark.batch.Executor, optional
            Where signatures are computed (default: in this process).
        progress : callable, optional
            Called with each computed file's result or Failure.
        rehash : bool
            Read and hash every file, even those whose path, size and modification time are
            as indexed.

        Returns
        -------
        UpdateReport
            Also kept as ``last_update``.
        """
        from . import batch

        started = time.perf_counter()
        paths = [os.path.abspath(p) for p in batch.expand_inputs(inputs)]
        report = UpdateReport()
        old_by_path = {e.path: i for i, e in enumerate(self.entries)}
        old_by_hash = {}
        for i, e in enumerate(self.entries):
            old_by_hash.setdefault(e.sha256, i)
        kept, jobs = {}, []  # path -> (Entry, signature row) reused; paths to compute
        for path in paths:
            previous = old_by_path.get(path)
            try:
                status = os.stat(path)
            except OSError as error:
                report.failures.append(batch.Failure(path, f"{path}: {error.strerror or error}"))
                continue
            entry = self.entries[previous] if previous is not None else None
            if entry is not None and not rehash and (entry.size, entry.mtime_ns) == (status.st_size, status.st_mtime_ns):
                kept[path] = (entry, self.signatures[previous])
                report.unchanged.append(path)
                continue
            try:
                content = _file_hash(path)
            except OSError as error:
                report.failures.append(batch.Failure(path, f"{path}: {error.strerror or error}"))
                continue
            same = old_by_hash.get(content)
            if same is not None:  # the bytes are indexed already (moved, copied or touched)
                source = self.entries[same]
                kept[path] = (Entry(path, content, source.mesh_sha256, status.st_size, status.st_mtime_ns,
                                    source.vertices, source.faces), self.signatures[same])
                if entry is None:
                    report.added.append(path)
                else:
                    (report.unchanged if entry.sha256 == content else report.changed).append(path)
                continue
            (report.added if entry is None else report.changed).append(path)
            jobs.append(SignatureJob(path, self.spec.to_dict()))
        if jobs:
            owned = executor is None
            executor = executor or batch.make_executor("serial")
            try:
                for index, outcome in executor.run(signature_file, jobs):
                    if progress is not None:
                        progress(outcome)
                    path = jobs[index].path
                    if isinstance(outcome, batch.Failure):
                        report.failures.append(outcome)
                        for group in (report.added, report.changed):
                            if path in group:
                                group.remove(path)
                        continue
                    row = np.frombuffer(outcome["signature"], dtype=np.uint8).reshape(self.spec.parts, self.spec.size)
                    kept[path] = (Entry(path, outcome["sha256"], outcome["mesh_sha256"], outcome["size"],
                                        outcome["mtime_ns"], outcome["vertices"], outcome["faces"]), row)
                    report.computed += 1
            finally:
                report.backend, report.workers = executor.name, executor.workers
                if owned:
                    executor.close()
        report.dropped = [e.path for e in self.entries if e.path not in kept]
        order = [p for p in paths if p in kept]
        self.entries = [kept[p][0] for p in order]
        rows = [kept[p][1] for p in order]
        self.signatures = (np.stack(rows) if rows else np.zeros((0, self.spec.parts, self.spec.size))).astype(np.uint8)
        self._norms = None
        report.seconds = time.perf_counter() - started
        self.last_update = report
        return report

    # ---------------------------------------------------------------- queries

    def describe(self, suspect) -> signatures.Query:
        """The suspect's descriptors (``suspect``: a path, ``(vertices, faces)``, a trimesh or a
        loaded :class:`meshmark.io.MeshData`), for :meth:`query_descriptor`."""
        vertices, faces = _arrays(suspect)
        return signatures.describe_query(vertices, faces, self.spec)

    def query(self, suspect, *, top=5, rerank=DEFAULT_RERANK) -> list[Match]:
        """The ``top`` originals whose shape (or a part of it) is nearest to ``suspect``'s."""
        return self.query_descriptor(self.describe(suspect), top=top, rerank=rerank)

    def query_descriptor(self, descriptor, *, top=5, rerank=DEFAULT_RERANK) -> list[Match]:
        """As :meth:`query`, from :meth:`describe`'s result (or a whole-surface descriptor
        alone): every original by its nearest part; the best ``max(top, rerank)`` re-ranked by
        the refined distance; the best :data:`~meshmark.signature.CUT_SHORTLIST` also by the
        suspect's cut pieces, when it has a planar cut (each original keeps the smallest of its
        distances)."""
        if isinstance(top, bool) or not isinstance(top, (int, np.integer)) or top < 1:
            raise ParameterError(f"top must be a positive whole number, got {top!r}")
        if not len(self):
            return []
        if self._norms is None:
            self._norms = signatures.squared_norms(self.signatures)
        distances = signatures.query_distances(descriptor, self.signatures, self.spec, self._norms, rerank)
        best = np.argpartition(distances, top - 1)[:top] if top < len(self) else np.arange(len(self))
        # Ties (identical originals) keep the index's order.
        best = best[np.lexsort((best, distances[best]))]
        return [Match(rank, float(distances[i]), self.entries[i]) for rank, i in enumerate(best)]

    def identify(self, suspect, key, **options):
        """Find ``suspect``'s original here and prove it with the detector: :func:`meshmark.identify.identify`
        (``record``, ``candidates``, ``false_alarm``, ``message``, ``scheme``, ``executor``)."""
        from .identify import identify

        return identify(suspect, self, key, **options)

    def by_mesh_hash(self, mesh_sha256) -> list[Entry]:
        """The entries whose geometry has this hash (what a watermark record names)."""
        return [e for e in self.entries if e.mesh_sha256 == mesh_sha256]

    # ---------------------------------------------------------------- files

    def save(self, path):
        """Write the index to ``path`` atomically (a reader sees the old file or the new one)."""
        path = Path(path)
        paths = [e.path.encode("utf-8", "surrogateescape") for e in self.entries]
        offsets = np.zeros(len(paths) + 1, dtype="<i8")
        offsets[1:] = np.cumsum([len(p) for p in paths])
        arrays = [
            ("signatures", np.ascontiguousarray(self.signatures, dtype=np.uint8)),
            ("sha256", _hex_rows([e.sha256 for e in self.entries])),
            ("mesh_sha256", _hex_rows([e.mesh_sha256 for e in self.entries])),
            ("size", np.array([e.size for e in self.entries], dtype="<i8")),
            ("mtime_ns", np.array([e.mtime_ns for e in self.entries], dtype="<i8")),
            ("vertices", np.array([e.vertices for e in self.entries], dtype="<i8")),
            ("faces", np.array([e.faces for e in self.entries], dtype="<i8")),
            ("path_offsets", offsets),
            ("paths", np.frombuffer(b"".join(paths), dtype=np.uint8)),
        ]
        header = json.dumps({
            "format": FORMAT, "version": VERSION, "meshmark": __version__,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "count": len(self.entries), "signature": self.spec.to_dict(),
            "arrays": [[name, array.dtype.str, list(array.shape)] for name, array in arrays],
        }, sort_keys=True).encode("utf-8")
        pieces = [_PREFIX.pack(MAGIC, VERSION, len(header)), header] + [a.tobytes() for _, a in arrays]
        digest = hashlib.sha256()
        for piece in pieces:
            digest.update(piece)
        try:
            write_atomic(path, pieces + [digest.digest()])
        except OSError as error:
            raise IndexFileError(path, f"cannot write the index ({error.strerror or error})") from None

    @classmethod
    def load(cls, path) -> "Catalogue":
        """Read an index written by :meth:`save`.

        Raises
        ------
        IndexFileError
            The file is missing, not a meshmark index, of another format version, or corrupt
            (truncated, or changed since it was written: its checksum does not match).
        """
        path = Path(path)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise IndexFileError(path, "no such catalogue index; make one with 'meshmark index ORIGINALS... "
                                       f"-o {path}'") from None
        except IsADirectoryError:
            raise IndexFileError(path, "is a directory, not a catalogue index") from None
        except OSError as error:
            raise IndexFileError(path, f"cannot read the catalogue index ({error.strerror or error})") from None
        return cls._parse(path, data)

    @classmethod
    def _parse(cls, path, data):
        rebuild = "; rebuild it with 'meshmark index'"
        if len(data) < _PREFIX.size or data[:len(MAGIC)] != MAGIC:
            raise IndexFileError(path, "is not a meshmark catalogue index (they are made by 'meshmark index')")
        _, version, header_length = _PREFIX.unpack_from(data)
        if version != VERSION:
            raise IndexFileError(path, f"catalogue index format version {version} is not supported "
                                       f"(this meshmark reads version {VERSION}){rebuild}")
        if len(data) < _PREFIX.size + header_length + _DIGEST:
            raise IndexFileError(path, f"the catalogue index is truncated ({len(data)} bytes){rebuild}")
        if hashlib.sha256(data[:-_DIGEST]).digest() != data[-_DIGEST:]:
            raise IndexFileError(path, "the catalogue index is corrupt: its checksum does not match (truncated "
                                       f"or changed since it was written){rebuild}")
        try:
            header = json.loads(data[_PREFIX.size:_PREFIX.size + header_length].decode("utf-8"))
            if header.get("format") != FORMAT:
                raise ValueError("format")
            spec = signatures.SignatureSpec.from_dict(header["signature"])
            count = int(header["count"])
            offset = _PREFIX.size + header_length
            arrays = {}
            for name, dtype, shape in header["arrays"]:
                dtype = np.dtype(dtype)
                if dtype.hasobject:
                    raise ValueError("object arrays")
                size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                if offset + size > len(data) - _DIGEST:
                    raise ValueError("arrays beyond the end")
                arrays[name] = np.frombuffer(data, dtype=dtype, count=int(np.prod(shape)), offset=offset).reshape(shape)
                offset += size
            if offset != len(data) - _DIGEST:
                raise ValueError("trailing bytes")
            stored = arrays["signatures"]
            if stored.shape != (count, spec.parts, spec.size) or stored.dtype != np.uint8:
                raise ValueError("signature shape")
            ends = arrays["path_offsets"]
            blob = arrays["paths"].tobytes()
            if len(ends) != count + 1 or ends[0] != 0 or np.any(np.diff(ends) < 0) or ends[-1] != len(blob):
                raise ValueError("paths")
            entries = []
            for i in range(count):
                entries.append(Entry(
                    blob[ends[i]:ends[i + 1]].decode("utf-8", "surrogateescape"),
                    arrays["sha256"][i].tobytes().hex(), arrays["mesh_sha256"][i].tobytes().hex(),
                    int(arrays["size"][i]), int(arrays["mtime_ns"][i]), int(arrays["vertices"][i]),
                    int(arrays["faces"][i])))
        except IndexFileError:
            raise
        except (ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError, ParameterError) as error:
            raise IndexFileError(path, f"the catalogue index is malformed ({' '.join(str(error).split())}){rebuild}") from None
        catalogue = cls(spec)
        catalogue.entries = entries
        catalogue.signatures = stored
        catalogue.header = {k: v for k, v in header.items() if k != "arrays"}
        return catalogue

    @staticmethod
    def looks_like_index(path) -> bool:
        """Whether ``path`` starts like a meshmark index (whatever its version or state)."""
        try:
            with open(path, "rb") as handle:
                return handle.read(len(MAGIC)) == MAGIC
        except OSError:
            return False


def _hex_rows(values):
    if not values:
        return np.zeros((0, 32), dtype=np.uint8)
    return np.frombuffer(b"".join(bytes.fromhex(v) for v in values), dtype=np.uint8).reshape(len(values), 32)


def _arrays(mesh):
    """(vertices, faces) of a path, a MeshData, a (vertices, faces) pair or a trimesh."""
    if isinstance(mesh, (str, os.PathLike)):
        mesh = io.load_mesh(mesh)
    if isinstance(mesh, tuple) and len(mesh) == 2:
        vertices, faces = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    else:
        raise ParameterError(f"a suspect must be a file path, a (vertices, faces) pair or a mesh, got {type(mesh).__name__}")
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not len(faces):
        raise ParameterError("a suspect needs an (n, 3) array of vertices and at least one face")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ParameterError("the suspect's face indices are out of range")
    return vertices, faces
