"""The Python API: ``meshmark.embed`` and ``meshmark.detect``, with result objects.

This layer orchestrates and computes nothing of its own: it loads files (``io``), makes keys
and payloads, looks the scheme up (``schemes``), has the scheme bring the suspect into the
frame it reads (:meth:`~meshmark.schemes.Scheme.prepare_suspect`) and extract, decides
(``statistics.decide``), scores tampering (``tamper``) and reads and writes records
(``record``). ``docs/architecture.md`` maps every step to its module. The CLI is a thin shell
over it.

Examples
--------
>>> import meshmark
>>> from meshmark.demo import demo_mesh
>>> vertices, faces = demo_mesh()
>>> marked = meshmark.embed((vertices, faces), key="correct horse battery staple")
>>> report = meshmark.detect((marked.vertices, faces), (vertices, faces),
...                          key="correct horse battery staple", record=marked.record)
>>> report.detected, report.ber
(True, 0.0)
"""
from __future__ import annotations

import os
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import budget, decoding, io, metrics, payload as payloads, schemes, statistics, tamper
from .errors import MeshFileError, ParameterError, RecordError
from .geometry import Welded, bbox_diagonal, bbox_extents, range_problem
from .io.atomic import JSON_MODE, Transaction, check_target, json_bytes, remove_stale
from ._threads import second_core
from .keys import as_key
from .record import check_record, load_record, make_record, mesh_hash, record_path_for, verify_record

DEFAULT_FALSE_ALARM = 1e-6
FLOAT32_SUFFIXES = (".stl", ".glb", ".gltf")
# Float32 rounding larger than this share of the watermark's RMS displacement earns a warning.
FLOAT32_WARNING_SHARE = 0.1


@dataclass
class _Mesh:
    vertices: np.ndarray
    faces: np.ndarray
    source: io.MeshData | None = None
    name: str = "mesh"


def _as_mesh(mesh, role="mesh") -> _Mesh:
    """A mesh argument as a :class:`_Mesh`, refused (naming it) when double precision cannot
    compute with its coordinates (:func:`meshmark.geometry.range_problem`), before any
    computation could overflow."""
    if isinstance(mesh, _Mesh):
        return mesh
    loaded = _mesh_of(mesh, role)
    problem = range_problem(loaded.vertices)
    if problem:
        raise MeshFileError(loaded.name, problem)
    return loaded


def _mesh_of(mesh, role):
    if isinstance(mesh, io.MeshData):
        return _Mesh(mesh.vertices, mesh.faces, mesh, str(mesh.path))
    if isinstance(mesh, (str, os.PathLike)):
        data = io.load_mesh(mesh)
        return _Mesh(data.vertices, data.faces, data, str(mesh))
    if isinstance(mesh, tuple) and len(mesh) == 2:
        try:
            vertices = np.ascontiguousarray(mesh[0], dtype=float)
            faces = np.asarray(mesh[1], dtype=np.int64)
        except (TypeError, ValueError):
            raise ParameterError(f"{role}: vertices must be an (n, 3) array of numbers and faces an (m, 3) array of integers") from None
        if faces.size == 0:
            faces = faces.reshape(0, 3)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ParameterError(f"{role}: faces must be an (m, 3) array of vertex indices, got shape {faces.shape}")
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
            raise ParameterError(f"{role}: vertices must be a non-empty (n, 3) array")
        if not np.all(np.isfinite(vertices)):
            raise ParameterError(f"{role}: vertices hold NaN or Inf")
        if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ParameterError(f"{role}: face indices out of range")
        return _Mesh(vertices, faces, None, role)
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):  # a trimesh.Trimesh
        return _as_mesh((np.asarray(mesh.vertices), np.asarray(mesh.faces)), role)
    raise ParameterError(f"{role} must be a file path, a (vertices, faces) pair or a trimesh, got {type(mesh).__name__}")


@dataclass
class EmbedResult:
    """The outcome of :func:`embed`.

    Attributes
    ----------
    vertices : ndarray (n, 3)
        Watermarked positions, same order and count as the input.
    faces : ndarray (m, 3)
    record : dict
        The record detection needs (no secret); :meth:`save` writes it beside the mesh.
    distortion : dict
        ``rms`` (vertex RMS displacement), ``mrms`` and ``hausdorff`` (surface distances), all as
        fractions of the bbox diagonal, and ``psnr`` in dB.
    info : dict
        Scheme details: slots, slots per bit, skipped sections.
    timing : dict
        Seconds per stage.
    """

    vertices: np.ndarray
    faces: np.ndarray
    record: dict
    distortion: dict
    info: dict
    timing: dict
    source: io.MeshData | None = field(default=None, repr=False)
    # For reading the mark back from the file as written (save(verify=True)); never saved.
    _key: object = field(default=None, repr=False)
    _original: tuple | None = field(default=None, repr=False)
    # What embedding computed of the original (the welded mesh, the scheme's layout), which the
    # read-back's detection would compute again to the bit.
    _prepared: tuple | None = field(default=None, repr=False)

    def save(self, path, *, force=False, allow_float32=False, record_path=None, verify=True, last=False):
        """Write the watermarked mesh (only positions change) and its record.

        Returns the record's path. Refuses to overwrite the input, and an existing output unless
        ``force``. STL and GLB hold float32 only: they are written when float32 rounding stays
        far below the watermark (under a tenth of its RMS displacement), else refused unless
        ``allow_float32`` (then with a warning). With ``verify`` the watermark is read back from
        the bytes about to be written, and nothing is written when it does not read back
        (:func:`read_back`); a weak read-back is a warning. With ``last`` (no other save of this
        result follows, as in the command line) the input file's bytes are released once the
        output is encoded, before the read-back: this result cannot keep the input's other
        content in a later save.
        """
        path = Path(path)
        record_path = Path(record_path) if record_path else record_path_for(path)
        for folder in {path.parent, record_path.parent}:
            remove_stale(folder)  # what a killed run half published does not count as existing
        protected = [path] + ([self.source.path] if self.source is not None else [])
        if any(_same_path(record_path, other) for other in protected):
            raise MeshFileError(record_path, "the record cannot replace the input or the watermarked mesh; choose another --record path")
        if record_path.exists() and not force:
            raise MeshFileError(record_path, "exists; use --force to overwrite")
        if not record_path.parent.is_dir():
            raise MeshFileError(record_path, "its folder does not exist")
        if record_path.exists() and not _looks_like_record(record_path):
            raise MeshFileError(record_path, "exists and is not a meshmark record; refusing to overwrite it even with --force")
        started = time.perf_counter()
        pieces = self.encode(path, force=force, allow_float32=allow_float32, verify=verify, last=last)
        # One unit, the record first (io.atomic): never a mesh without its record, or beside another's.
        with Transaction([record_path, path], replace=force) as transaction:
            self.stage(transaction, path, record_path, pieces)
            _publish(transaction, path)
        self.timing["save"] = time.perf_counter() - started  # the read-back included
        self.timing["total"] = sum(self.timing.get(k, 0.0) for k in ("prepare", "embed", "measure", "save"))
        return record_path

    def encode(self, path, *, force=False, allow_float32=False, verify=True, last=False):
        """The bytes of the watermarked mesh as `save` writes them to `path`, after its checks
        of the output (an existing file, the input, float32, the read-back), as a list of pieces."""
        path = Path(path)
        accepted = False  # float32 output the caller accepted although its rounding rivals the mark
        if path.suffix.lower() in FLOAT32_SUFFIXES:
            accepted = _check_float32(self.vertices, self.distortion["rms"], path, allow_float32)
            allow_float32 = True  # the rounding is far below the mark, or accepted
        check = None
        if verify and self._key is not None and self._original is not None:
            def check(written):
                if last and self.source is not None:
                    self.source._source = None  # the output is encoded: the input's bytes are not needed
                started = time.perf_counter()
                try:
                    read_back(self, written, path, warn_only=accepted)
                finally:
                    self._prepared = None  # what embedding computed is not held past its one use
                self.timing["read_back"] = time.perf_counter() - started
        check_target(path, force=force, source=self.source.path if self.source is not None else None)
        if self.source is not None:
            return io.encode_mesh(self.source, self.vertices, path, allow_float32=allow_float32, check=check)
        return io.encode_new(path, self.vertices, self.faces, allow_float32=allow_float32, check=check)

    def stage(self, transaction, path, record_path, pieces):
        """Stage the record and the mesh's `pieces` in `transaction` (`meshmark.io.atomic`),
        for callers that publish several copies at once (:func:`meshmark.copies.issue_copies`)."""
        for target, content, mode in ((record_path, [json_bytes(self.record)], JSON_MODE), (path, pieces, None)):
            try:
                transaction.stage(target, content, mode=mode)
            except OSError as error:
                what = "the record" if target == record_path else "the mesh"
                raise MeshFileError(target, f"cannot write {what} ({error.strerror or error})") from None

    def to_dict(self):
        return {
            "record": self.record,
            "distortion": self.distortion,
            "info": self.info,
            "timing": self.timing,
        }


def embed(mesh, key, *, message=None, bits=payloads.DEFAULT_KEY_BITS, scheme=schemes.DEFAULT,
          max_message_bytes=payloads.DEFAULT_MAX_MESSAGE_BYTES, fingerprint=False, message_width=None,
          measure=True, mrms=None, **params) -> EmbedResult:
    """Watermark a mesh.

    Parameters
    ----------
    mesh : path, (vertices, faces) or trimesh.Trimesh
    key : str, bytes or Key
        A passphrase, 32 raw bytes, or a :class:`meshmark.keys.Key`.
    message : str, optional
        UTF-8 text (up to ``max_message_bytes``), coded for the channel with a 32-bit keyed tag,
        beside a key-derived pilot that detection rests on (``meshmark.payload``). Without
        it, ``bits`` key-derived bits are embedded.
    fingerprint : bool
        Also embed the message's fingerprint channel, which lets :func:`trace` tell issued
        copies apart even when recipients mixed them (used by per-copy embedding).
    message_width : int, optional
        Pad the message to this many bytes, so that messages of different lengths (the copies
        of one original) share one payload layout.
    scheme : str
        A registered scheme (``meshmark.schemes.names()``).
    measure : bool
        Measure the surface distortion (MRMS, Hausdorff) as well as the vertex RMS.
    **params
        Scheme parameters; for ``bnbw``: ``sections`` (50), ``level`` (3), ``order`` (4),
        ``mode`` ("additive" or "paper"), ``strength`` (RMS displacement / bbox diagonal,
        1e-4), ``alpha`` (paper mode only; 0.03 when no strength is given), ``layout``
        ("angle" or "area").
    mrms : float, optional
        A distortion budget as the field measures it, the MRMS surface distance / bbox
        diagonal (e.g. 1e-4): the scheme's ``strength`` is searched, starting from the one
        given, until the measured MRMS lies in [0.97, 1] x ``mrms`` (:func:`embed_within_mrms`).
    """
    if mrms is not None:
        return embed_within_mrms(mesh, key, mrms, message=message, bits=bits, scheme=scheme,
                                 max_message_bytes=max_message_bytes, fingerprint=fingerprint,
                                 message_width=message_width, **params)
    started = time.perf_counter()
    source = _as_mesh(mesh, "mesh")
    key = as_key(key)
    chosen = schemes.get(scheme)
    payload = payloads.make_payload(key, message, bits, max_message_bytes, fingerprint, message_width)
    welded = Welded.of(source.vertices, source.faces)
    loaded = time.perf_counter()
    try:
        embedding = chosen.embed(welded.vertices, welded.faces, key, payload.bits, **params)
    except ParameterError as error:
        raise ParameterError(f"{source.name}: {error}") from None
    # Every file vertex its welded vertex's position (no copy when nothing was welded).
    vertices = embedding.vertices if len(welded.vertices) == len(source.vertices) else embedding.vertices[welded.inverse]
    embedded = time.perf_counter()
    # The record's two hashes (hashlib releases the GIL on large buffers) while the distortion
    # is measured: the same digests, on the other core.
    hashing = _Hashes(source.vertices, vertices, source.faces)
    figures = metrics.vertex_figures(source.vertices, vertices)
    distortion = {"rms": figures["rms"], "psnr": figures["psnr"]}
    _check_precision(source, distortion["rms"], embedding.params.get("strength"))
    notes = []
    if measure and len(source.faces):
        try:  # from what embedding knows: the same faces, vertices moved a little (welded: whole fans)
            surface = metrics.moved_distortion(welded.vertices, embedding.vertices, welded.faces)
            distortion["mrms"], distortion["hausdorff"] = surface["mrms"], surface["hausdorff"]
        except metrics.Unmeasurable as error:  # within a stated memory bound, or not at all
            notes.append(f"{source.name}: {error}")
            warnings.warn(notes[-1], UserWarning, stacklevel=2)
    distortion["max"] = figures["max"]
    original_hash, watermarked_hash = hashing.result()
    measured = time.perf_counter()
    record = make_record(
        scheme=chosen.name,
        params=embedding.params,
        payload=_payload_record(key, payload),
        centroid=embedding.info.get("centroid", source.vertices.mean(axis=0)),
        diagonal=bbox_diagonal(source.vertices),
        original={"vertices": len(source.vertices), "faces": len(source.faces), "sha256": original_hash},
        watermarked={"sha256": watermarked_hash},
        key=key,
        distortion=dict(distortion),  # a copy: the record's MAC must not follow later edits
    )
    timing = {
        "prepare": loaded - started,
        "embed": embedded - loaded,
        "measure": measured - embedded,
        "total": measured - started,
        **{f"scheme_{k}": v for k, v in embedding.info.get("timing", {}).items()},
    }
    info = {k: v for k, v in embedding.info.items() if k not in ("timing", "centroid", "layout")}
    info["welded_vertices"] = len(welded.vertices)
    if notes:
        info["notes"] = notes
    if payload.kind == "message":
        info["capacity"] = payloads.capacity(info.get("slots", payload.length), fingerprint)
        if info.get("slots", payload.length) < payloads.MIN_SLOTS_PER_BIT * payload.length:
            raise ParameterError(
                f"{source.name}: the message's {payload.length} payload bits get fewer than "
                f"{payloads.MIN_SLOTS_PER_BIT} of the mesh's {info['slots']} slots each; this mesh carries "
                f"messages of at most {info['capacity']['max_message_bytes']} bytes")
    return EmbedResult(vertices, source.faces, record, distortion, info, timing, source.source, key,
                       (source.vertices, source.faces), (welded, embedding.info.get("layout")))


class _Hashes:
    """``mesh_hash`` of the original and of the watermarked mesh, computed on a thread of their
    own (hashlib works without the GIL on large buffers) while the caller measures; ``result()``
    waits for both and raises what the thread raised."""

    def __init__(self, original, watermarked, faces):
        self._digests, self._error = None, None
        self._thread = threading.Thread(target=self._run, args=(original, watermarked, faces), daemon=True)
        self._thread.start()

    def _run(self, original, watermarked, faces):
        try:
            self._digests = (mesh_hash(original, faces), mesh_hash(watermarked, faces))
        except BaseException as error:  # handed to the caller
            self._error = error

    def result(self):
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._digests


@dataclass
class Detection:
    """The outcome of :func:`detect`: the verdict, the evidence, and where the copy was changed.

    Attributes
    ----------
    detected : bool
        The watermark is present at the chosen false-alarm rate.
    correlation : float or None
        Pearson correlation of the decoded and the known bits: the whole payload for a key
        payload, the pilot for a message.
    ber : float or None
        Bit error rate of the same bits.
    p_false_positive : float
        Probability that an unmarked mesh or a wrong key would score at least as well, with
        either sign: twice the smaller of ``evidence["p_bits"]`` (exact two-sided binomial tail
        of the matching bits) and ``evidence["p_slots"]`` (two-sided Hoeffding bound of the
        soft, slot-level correlation ``evidence["z"]``), a valid p-value for the two tests
        together (Bonferroni).
    polarity : str or None
        For a detected copy, ``"normal"``, or ``"inverted"`` when it carries the key's pattern
        with its sign reversed (both tests are two-sided, so that is as much evidence): its
        ``bits``, ``ber``, ``correlation``, message and fingerprint scores are then read with
        the sign undone. None when nothing is detected.
    threshold : dict
        ``false_alarm`` rate, ``min_matching_bits`` and the equivalent ``correlation``.
    message, message_ok
        The decoded message (None when unread) and whether it reads back with its keyed tag
        (never True when it differs from the message the user expects). None for key payloads.
    message_verified : bool or None
        With ``detect(message=M)``: whether the copy carries ``M`` (None when that cannot be told).
    bits, expected_bits : ndarray
    tampered_fraction : float
        Share of readable vertices whose surface moved beyond the tolerance or vanished.
    vertex_tamper : ndarray (n,)
        Per original vertex: 0 (as expected) to 1 (tampered); NaN where unreadable.
    sections : list of dict
        Per-section evidence.
    registration : dict
        ``rotation_degrees``, ``scale``, ``translation``, ``rms``, ``overlap``.
    """

    detected: bool
    correlation: float | None
    ber: float | None
    p_false_positive: float
    threshold: dict
    evidence: dict
    polarity: str | None
    message: str | None
    message_ok: bool | None
    bits: np.ndarray
    expected_bits: np.ndarray | None
    tampered_fraction: float
    vertex_tamper: np.ndarray
    sections: list
    registration: dict
    readable_fraction: float
    warnings: list
    timing: dict
    original: _Mesh = field(repr=False, default=None)
    suspect: _Mesh = field(repr=False, default=None)
    # What the HTML report (meshmark.report) shows beside the verdict; none of it is secret.
    scheme: str | None = None
    blind: bool = False
    bit_scores: np.ndarray | None = field(repr=False, default=None)
    vertex_deviation: np.ndarray | None = field(repr=False, default=None)
    tolerance: float | None = None
    registered_suspect: tuple | None = field(repr=False, default=None)
    record: dict | None = field(repr=False, default=None)
    record_source: str | None = None
    key_fingerprint: str | None = None
    message_verified: bool | None = None

    def to_dict(self):
        return {
            "detected": self.detected,
            "correlation": self.correlation,
            "ber": self.ber,
            "p_false_positive": self.p_false_positive,
            "polarity": self.polarity,
            "threshold": self.threshold,
            "evidence": self.evidence,
            "message": self.message,
            "message_ok": self.message_ok,
            "message_verified": self.message_verified,
            "bits": "".join(map(str, self.bits.tolist())),
            "tampered_fraction": self.tampered_fraction,
            "readable_fraction": self.readable_fraction,
            "registration": self.registration,
            "sections": self.sections,
            "warnings": self.warnings,
            "timing": self.timing,
        }

    def write_report(self, path, *, force=False, title=None):
        """Write a self-contained HTML report (verdict, evidence plots, a 3D view of the tamper
        map) that opens offline in any browser (:func:`meshmark.report.write_report`)."""
        from .report import write_report

        return write_report(self, path, force=force, title=title)

    def write_tamper_map(self, path, *, force=False):
        """Write the original mesh coloured by tamper score (green as expected, red tampered,
        grey unreadable) as a PLY that MeshLab and Blender open."""
        if self.blind:
            raise ParameterError(f"{path}: a tamper map is not available for a blind scheme ({self.scheme} "
                                 "does not localise tampering)")
        colors = tamper.colours(self.vertex_tamper)
        for source in (self.original, self.suspect):
            if source is not None and source.source is not None and _same_path(path, source.source.path):
                raise MeshFileError(path, "the tamper map cannot replace the original or the suspect; choose another path")
        io.write_mesh(path, self.original.vertices, self.original.faces, vertex_colors=colors, force=force)


def _publish(transaction, path):
    """Commit `transaction`, a failure as a one-line MeshFileError naming `path`."""
    try:
        transaction.commit()
    except OSError as error:
        raise MeshFileError(path, f"cannot write ({error.strerror or error})") from None


def _payload_record(key, payload):
    """What the record says of the payload: kind, length, channels and, for a message, a keyed
    commitment (never the message itself: records travel with copies)."""
    entry = {"kind": payload.kind, "bits": payload.length}
    if payload.kind == "message":
        entry.update(payload.channels.to_dict(), commitment=payloads.commitment(key, payload.message))
    return entry


def embed_within_mrms(mesh, key, mrms, *, tolerance=0.03, attempts=8, stats=None, **settings):
    """Embed with the strongest ``strength`` whose measured MRMS lies in
    ``[mrms (1 - tolerance), mrms]`` (the search: :func:`meshmark.budget.search_strength`).

    Parameters
    ----------
    mesh, key, **settings
        As for :func:`embed`; ``settings["strength"]`` is where the search starts (default
        ``mrms``, since the MRMS of a displacement is at most its RMS).
    mrms : float
        The budget, MRMS / bbox diagonal, in (0, 1e-2].
    stats : dict, optional
        Receives ``calls``, the number of embeddings made.

    Returns
    -------
    EmbedResult
        ``info["mrms_search"]`` holds the target and the number of embeddings.
    """
    budget.check_budget(mrms)
    scheme = settings.get("scheme", schemes.DEFAULT)
    if not schemes.get(scheme).capabilities.strength:
        raise ParameterError(f"scheme {scheme} takes no strength, so an MRMS budget cannot be searched")
    if settings.get("alpha") is not None:
        raise ParameterError("give an MRMS budget or alpha, not both")
    if isinstance(mesh, (str, os.PathLike)):
        mesh = _as_mesh(mesh, "mesh")  # load the file once for all the attempts
    key = as_key(key)
    settings = {**settings, "measure": True}
    start = settings.pop("strength", None)
    return budget.search_strength(lambda strength: embed(mesh, key, strength=strength, **settings), mrms,
                                  start=start, tolerance=tolerance, attempts=attempts, stats=stats,
                                  what=f"{scheme} cannot carry {settings.get('bits')} bits")


def detect(suspect, original, key, *, record=None, message=None, false_alarm=DEFAULT_FALSE_ALARM,
           registration=True, scheme=None, detector=None, progress=None, _prepared=None) -> Detection:
    """Decide whether ``suspect`` carries the watermark that ``key`` put in ``original``.

    Parameters
    ----------
    suspect, original : path, (vertices, faces) or trimesh.Trimesh
        ``original`` may be None for a blind scheme.
    key : str, bytes or Key
    record : dict or path, optional
        The record written at embedding. Without it, a record beside the suspect
        (``SUSPECT.meshmark.json``) is used if present, else the scheme's defaults with a
        64-bit key payload are assumed (and the report says so).
    message : str, optional
        The message expected: the report says whether the copy carries it
        (``message_verified``); the verdict never depends on it.
    false_alarm : float
        The false-positive probability accepted for a positive verdict (default 1e-6).
    scheme : str, optional
        The scheme to look for when there is no record (default ``bnbw``).
    registration : bool
        Register the suspect onto the original first (similarity transform). Turn off only
        when the suspect is known to be in the original's frame.
    detector : optional
        The scheme's detector options (for ``bnbw``: :class:`meshmark.resample.DetectorOptions`);
        None for the defaults.
    progress : callable, optional
        Called with the name of each stage as it starts.
    """
    if isinstance(false_alarm, bool) or not isinstance(false_alarm, (int, float, np.floating)) or not 0 < false_alarm < 1:
        raise ParameterError(f"false_alarm must be a number between 0 and 1, got {false_alarm!r}")
    step = progress or (lambda stage: None)
    timing = {}
    started = time.perf_counter()
    step("load")
    key = as_key(key)
    suspect_mesh = _as_mesh(suspect, "suspect")
    original_mesh = _as_mesh(original, "original") if original is not None else None
    for given, mesh in ((suspect, suspect_mesh), (original, original_mesh)):
        if isinstance(given, (str, os.PathLike)) and mesh.source is not None:
            mesh.source._source = None  # the file's bytes, kept for writing it back, which detection never does
    if (original_mesh is not None and suspect_mesh.faces is not original_mesh.faces
            and suspect_mesh.faces.shape == original_mesh.faces.shape
            and np.array_equal(suspect_mesh.faces, original_mesh.faces)):
        # The same faces (an unattacked, noised, smoothed copy): one array, not two.
        suspect_mesh.faces = original_mesh.faces
        if suspect_mesh.source is not None and isinstance(suspect, (str, os.PathLike)):
            suspect_mesh.source.faces = original_mesh.faces
    record, where = _find_record(record, suspect_mesh)
    chosen = schemes.get(record["scheme"] if record else (scheme or schemes.DEFAULT))
    _check_inputs(chosen, suspect_mesh, original_mesh)
    _check_params(record, where, chosen)
    # _prepared: the welded original and its layout, as embedding made them (the read-back).
    welded, layout = _prepared if _prepared is not None else (None, None)
    if welded is None and original_mesh:
        welded = Welded.of(original_mesh.vertices, original_mesh.faces)
    params, kind, channels = _payload_settings(record, chosen, key, welded)
    n_bits = channels.total
    # A key payload is known whole; of a message payload only the pilot is (see payload.py).
    expected = payloads.key_bits(key, n_bits).bits if kind == "key" else None
    if message is not None:
        payloads.message_bytes(message, payloads.DEFAULT_MAX_MESSAGE_BYTES)  # a bad --message fails early
    timing["load"] = time.perf_counter() - started
    # What the scheme needs of the original alone (bnbw: the layout, readable vertices, first
    # smoothing step) is made on a second core while the suspect is registered.
    ahead, stop = None, threading.Event()
    if layout is None and welded is not None and second_core():
        pool = ThreadPoolExecutor(1)
        ahead = pool.submit(chosen.prepare_original, welded.vertices, welded.faces, params)
        pool.shutdown(wait=False)  # the task runs to its end, then its thread exits
        if suspect_mesh.faces is not original_mesh.faces:  # another connectivity (equal faces are one array)
            # Then what such a suspect may need (bnbw: the smoothing fields along the rays), at
            # a low priority; resampling stops it once it knows, and so does the end of detect.
            # A daemon: a process that has its answer does not wait for work made in case.
            threading.Thread(target=_prepare_ahead, args=(chosen, ahead, detector, stop), daemon=True,
                             name="meshmark-ahead").start()
    try:
        # The record checked against the original and the key (hashing both meshes) while the
        # original is prepared: an error still stops detection before anything is read.
        # The read-back's record was made from this very original a moment ago: its hash needs no check.
        started = time.perf_counter()
        notes = _verify(record, where, key, chosen, original_mesh if _prepared is None else None)
        if record is not None and where is not None and _record_is_beside(where, suspect_mesh):
            notes += _pair_mismatch(record, where, suspect_mesh)
        timing["load"] += time.perf_counter() - started
        started = time.perf_counter()
        step("register")
        if not bbox_extents(suspect_mesh.vertices).any():
            raise MeshFileError(suspect_mesh.name, "has no extent: all its vertices coincide")
        poses = chosen.suspect_poses(
            suspect_mesh.vertices, suspect_mesh.faces, original_mesh.vertices if original_mesh else None,
            original_mesh.faces if original_mesh else None, welded, registration=registration)
        timing["register"] = time.perf_counter() - started
        if ahead is not None:
            started = time.perf_counter()
            try:
                layout = ahead.result()
            except ParameterError as error:  # as extract's below: the parameters are the record's
                raise ParameterError(f"{where or suspect_mesh.name}: {error}") from None
            timing["prepare_wait"] = time.perf_counter() - started

        started = time.perf_counter()
        step("resample and decode")

        def read(pose):
            """Extract and decide one pose of the suspect."""
            pose_vertices, pose_faces, _, seams_cancelled = pose
            try:
                extraction = chosen.extract(pose_vertices, pose_faces,
                                            welded.vertices if welded else None, welded.faces if welded else None,
                                            key, n_bits, params, expected_bits=expected, options=detector,
                                            **({"layout": layout} if layout is not None else {}))
            except ParameterError as error:  # the parameters are the record's: name it (or the suspect)
                raise ParameterError(f"{where or suspect_mesh.name}: {error}") from None
            if seams_cancelled is not None:
                extraction.findings.setdefault("smoothing_cancelled", {})["file vertices"] = seams_cancelled
            bits = extraction.bits
            pose_notes = []
            decoded_message = message_ok = message_verified = None
            if kind == "key":
                decision = statistics.decide(bits, expected, extraction.terms, false_alarm / len(poses),
                                             erased=extraction.scores == 0)
                if message is not None:
                    pose_notes.append("the copy carries a key payload, not a message; --message was not checked")
            else:
                # Whether the mark is there is decided on the pilot alone: the exact bound holds
                # whatever the message, and whether or not it can be read.
                pilot = payloads.key_bits(key, channels.pilot).bits
                terms = decoding.evidence_terms(extraction.unit_evidence, extraction.bit_of_unit, pilot,
                                                channels.pilot_slice)
                decision = statistics.decide(bits[channels.pilot_slice], pilot, terms, false_alarm / len(poses),
                                             erased=extraction.scores[channels.pilot_slice] == 0)
                # The pilot's evidence gives the sign the message is read with, significant or
                # not: under the null hypothesis the keyed tag checks by chance 2^-32 whichever
                # sign the suspect chose, so the tag stays a test of its own.
                scores = decoding.undo_polarity(extraction.scores, decision.direction)
                decoded_message, message_ok = payloads.read_message(key, scores, channels)
                if message_ok:
                    # A message whose keyed tag checks is evidence of its own: by chance 2^-32.
                    decision = statistics.either(decision, 2.0 ** -payloads.TAG_BITS, false_alarm / len(poses))
                if message is not None:
                    message_verified, message_ok, note = _verify_message(key, message, decoded_message, message_ok,
                                                                         scores, channels, false_alarm)
                    pose_notes += [note] if note else []
            return extraction, decision, decoded_message, message_ok, message_verified, pose_notes

        # A symmetric original fits the suspect in several poses and only one carries the mark: each
        # is read at false_alarm / poses and the best one's p-value is multiplied by their number
        # (Bonferroni), so the bound holds whichever pose the registration put first.
        readings = []
        for pose in poses:
            readings.append(read(pose))
            if len(poses) > 1 and readings[-1][1].detected:
                break  # every pose counts in the correction, read or not: the bound holds either way
        best = min(range(len(readings)), key=lambda k: readings[k][1].p_value)
        extraction, decision, decoded_message, message_ok, message_verified, pose_notes = readings[best]
        suspect_vertices, suspect_faces, reg_report, _ = poses[best]
        notes += pose_notes
        if len(poses) > 1:
            p_value = min(1.0, len(poses) * decision.p_value)
            decision = decision.with_p_value(p_value, false_alarm)
            reg_report = {**reg_report, "symmetric_poses": len(poses), "symmetric_poses_read": len(readings)}
        # An inverted copy (the key's pattern with its sign reversed) is read with the sign undone:
        # its bits, their scores (which trace reads the fingerprints from) and the message.
        bit_scores = decoding.undo_polarity(extraction.scores, -1 if decision.inverted else 1)
        # The complement of the decoded bits, as the decision's BER counts them.
        bits = (1 - extraction.bits).astype(np.uint8) if decision.inverted else extraction.bits
        sections = extraction.sections
        if decision.inverted:
            # Agreement with the bits as read, sign undone (not with the reversed pattern).
            sections = [{**section, "agreement": -section["agreement"]} if "agreement" in section else section
                        for section in sections]
            notes.append("the copy carries the key's pattern with its sign reversed (polarity inverted: an operator "
                         "with a negative response, or the mark subtracted twice); its bits are read with the sign undone")
        timing.update({f"extract_{k}": v for k, v in extraction.timing.items()})
        scores = tamper.scores(extraction.vertex_deviation, extraction.tolerance)
        readable = extraction.readable
        # A non-blind scheme reads the welded original's vertices: give every file vertex its score.
        on_original = welded is not None and not chosen.blind
        timing["total"] = sum(v for k, v in timing.items() if k != "total")
        return Detection(
            detected=decision.detected,
            correlation=decision.correlation,
            ber=decision.ber,
            p_false_positive=decision.p_value,
            polarity=decision.polarity,
            evidence={"p_bits": decision.p_bits, "p_slots": decision.p_slots, "z": decision.z, **extraction.findings},
            threshold=statistics.threshold(n_bits, false_alarm),
            message=decoded_message,
            message_ok=message_ok,
            message_verified=message_verified,
            bits=bits,
            expected_bits=expected,
            tampered_fraction=tamper.tampered_fraction(extraction.vertex_deviation, extraction.tolerance),
            vertex_tamper=scores[welded.inverse] if on_original else scores,
            sections=sections,
            registration=reg_report,
            readable_fraction=float(readable.sum() / max(len(readable), 1)),
            warnings=notes,
            timing=timing,
            original=original_mesh if on_original else suspect_mesh,
            suspect=suspect_mesh,
            scheme=chosen.name,
            blind=chosen.blind,
            bit_scores=bit_scores,
            vertex_deviation=extraction.vertex_deviation[welded.inverse] if on_original else extraction.vertex_deviation,
            tolerance=extraction.tolerance,
            registered_suspect=(suspect_vertices, suspect_faces),
            record=record,
            record_source=where,
            key_fingerprint=key.fingerprint(),
        )
    finally:
        stop.set()  # anything made ahead is needed no more


def _prepare_ahead(scheme, ahead, detector, stop):
    """Work made in case (:meth:`Scheme.prepare_ahead`): an error in it, or in the original's
    preparation, is left to the thread that needs the work, which meets it again itself."""
    try:
        scheme.prepare_ahead(ahead.result(), detector, stop)
    except Exception:  # noqa: BLE001, S110
        pass


def _record_is_beside(where, mesh):
    return mesh.source is not None and _same_path(where, record_path_for(mesh.source.path))


def _pair_mismatch(record, where, mesh):
    """A note when the record beside a mesh names another watermarked mesh (its hash): the two
    were not written together, or the mesh was changed since."""
    named = (record.get("watermarked") or {}).get("sha256") if isinstance(record.get("watermarked"), dict) else None
    if not isinstance(named, str) or named == mesh_hash(mesh.vertices, mesh.faces):
        return []
    return [f"{where} was not written with {mesh.name} as it is now (the record names another watermarked mesh): "
            "the mesh was changed or replaced without its record, so this record may not be the one it needs"]


def _check_precision(source, achieved, strength):
    """Refuse a mesh so far from the origin that float64 cannot hold the displacement asked for
    (the coordinates' spacing there rivals it): what was achieved is under half of it."""
    if not strength or achieved >= 0.5 * strength:
        return
    vertices = source.vertices
    distance = float(np.abs(vertices).max())
    raise MeshFileError(
        source.name, f"lies {distance:.1e} from the origin, {distance / bbox_diagonal(vertices):.1e} x its size, where "
        f"float64 steps by {np.spacing(distance):.1e}: the watermark's displacement of {strength:.1e} of the "
        f"diagonal does not fit (only {achieved:.1e} was achieved); move the mesh near the origin first")


def _check_inputs(scheme, suspect_mesh, original_mesh):
    """What the scheme needs of the meshes: an original unless it is blind, and surfaces for
    the rays of a non-blind one."""
    if original_mesh is None and not scheme.blind:
        raise ParameterError(
            f"the {scheme.name} scheme is not blind: detection needs the original (--original); "
            f"blind schemes: {', '.join(schemes.blind_names()) or 'none'}"
        )
    if not scheme.blind:
        for mesh, role in ((suspect_mesh, "suspect"), (original_mesh, "original")):
            if not len(mesh.faces):
                raise MeshFileError(mesh.name, f"the {role} has no faces (a point cloud): rays need a surface to resample; mesh it first")


def _check_params(record, where, scheme):
    """The record's parameters, checked before anything is made with them."""
    if record is None:
        return
    try:
        scheme.check_record_params(record["params"])
    except ParameterError as error:
        raise RecordError(f"{where}: malformed parameters ({error})") from None


def _verify(record, where, key, scheme, original_mesh):
    """Warnings from checking the record against the original and the key (errors raise)."""
    if record is None:
        return ["no record given: default parameters and a 64-bit key payload assumed"]
    original = (original_mesh.vertices, original_mesh.faces) if original_mesh else (None, None)
    return verify_record(record, key, *original, where)


def _payload_settings(record, scheme, key, welded):
    """The scheme parameters, the payload kind and its :class:`~meshmark.payload.Channels`: the
    record's, else what the scheme assumes for a default key payload."""
    if record is not None:
        return record["params"], record["payload"]["kind"], payloads.channels_of(record["payload"])
    default = payloads.key_bits(key)
    params = scheme.assumed_params(welded.vertices if welded else None, welded.faces if welded else None,
                                   key, default.bits)
    return params, "key", default.channels


def _verify_message(key, message, decoded, readable, scores, channels, false_alarm):
    """Does the copy carry ``message``? ``(verified, message_ok, warning)``: verified is True or
    False when the copy's own message was read (a mismatch is never ``message_ok``), True when
    an unreadable copy's fingerprint channel carries this message at the false-alarm rate, and
    None when that cannot be told."""
    if readable:
        if decoded == message:
            return True, True, None
        return False, False, f"the copy carries another message than {message!r} (its own message reads back and checks)"
    if channels.fingerprint:
        expected = payloads.fingerprint_bits(key, payloads.message_bytes(message), channels.fingerprint)
        p_value = statistics.sign_flip_bound(scores[channels.fingerprint_slice] * (expected * 2.0 - 1.0))[1]
        if p_value <= false_alarm:
            return True, False, None
    return None, False, f"the copy's message cannot be read, so whether it is {message!r} cannot be told"


def _same_path(a, b):
    try:
        return Path(a).resolve() == Path(b).resolve() or (Path(a).exists() and Path(b).exists() and os.path.samefile(a, b))
    except (OSError, RuntimeError):  # RuntimeError: a symbolic link loop
        return os.path.abspath(a) == os.path.abspath(b)


def _looks_like_record(path):
    try:
        with open(path, "rb") as handle:
            return b'"meshmark-record"' in handle.read(4096)
    except OSError:
        return False


def _check_float32(vertices, watermark_rms, path, allow):
    """Refuse (unless ``allow``: then warn) a float32 output whose rounding rivals the mark."""
    rounding = io.float32_rounding_error(vertices) / bbox_diagonal(vertices)
    if rounding <= FLOAT32_WARNING_SHARE * watermark_rms:
        return False
    what = (f"float32 rounding ({Path(path).suffix[1:].upper()} stores nothing finer) moves vertices by up to "
            f"{rounding:.1e} of the bbox diagonal, {rounding / watermark_rms:.1f} x the watermark's RMS displacement")
    if not allow:
        raise MeshFileError(path, f"{what}: the mark may not survive; write .ply or .obj (double precision), or "
                                  "accept float32 with --allow-float32 (allow_float32=True in Python)")
    warnings.warn(f"{path}: {what}; the mark may not survive: write .ply or .obj for double precision",
                  UserWarning, stacklevel=3)
    return True


#: A read-back with a higher bit error rate than this earns a warning...
READ_BACK_WARNING_BER = 0.05
#: ... and one with a higher rate than this is a mark the file does not hold (chance is 0.5).
READ_BACK_LOST_BER = 0.25


def read_back(result, written, path, *, warn_only=False):
    """Read the watermark of ``result`` back from ``written`` (the mesh parsed from the bytes
    about to be written to ``path``), against the original, with no registration.

    Raises
    ------
    MeshFileError
        The mark is not detected: nothing is written, and the message says why when it can
        (an input already collapsed by float32 rounding, float32 output, a mesh too small).
        With ``warn_only`` (float32 output the caller accepted) it is a warning instead.
    """
    vertices, faces = result._original
    if not len(faces) and not schemes.get(result.record["scheme"]).blind:
        return  # a point cloud: no surface for the rays; detect says so when it is asked
    # Parsed arrays equal to ones held already (double precision output, the same faces) need not
    # be held twice through the detection.
    if written.faces is not faces and np.array_equal(written.faces, faces):
        written.faces = faces
    if written.vertices is not result.vertices and np.array_equal(written.vertices, result.vertices):
        written.vertices = result.vertices
    detection = detect((written.vertices, written.faces), (vertices, faces), result._key, record=result.record,
                       registration=False, detector=schemes.get(result.record["scheme"]).read_back_options(),
                       _prepared=result._prepared if _reusable(result, vertices, faces) else None)
    lost = detection.ber > READ_BACK_LOST_BER if detection.ber is not None else not detection.detected
    p_text = (f"p = {statistics.format_p_value(detection.p_false_positive)}"
              + (f", bit error rate {detection.ber:.2f}" if detection.ber is not None else ""))
    if lost:
        if warn_only:
            warnings.warn(f"{path}: the watermark does not read back from the file as written ({p_text}; "
                          f"{_why_unreadable(result, path)})", UserWarning, stacklevel=4)
            return
        raise MeshFileError(path, f"the watermark does not read back from the file as written ({p_text}): "
                                  f"{_why_unreadable(result, path)}; nothing was written")
    if not detection.detected:
        warnings.warn(f"{path}: the watermark reads back ({p_text}) but not at the false-alarm rate "
                      f"{detection.threshold['false_alarm']:g}, which needs more bits or more strength",
                      UserWarning, stacklevel=4)
    elif detection.ber is not None and detection.ber > READ_BACK_WARNING_BER:
        warnings.warn(f"{path}: the watermark reads back from the file as written, but weakly ({p_text}); "
                      "a stronger --strength or fewer bits would survive attacks better", UserWarning, stacklevel=4)


def _reusable(result, vertices, faces):
    """Whether what embedding computed of the original still describes it (the same arrays, the
    record's parameters), so the read-back need not compute it again."""
    welded, layout = result._prepared or (None, None)
    if welded is None or layout is None:
        return False
    params = result.record["params"]
    return (result._original[0] is vertices and result._original[1] is faces
            and all(getattr(layout, name, None) == params.get(name) for name in ("level", "order"))
            and len(layout.sections) + len(layout.skipped) == params.get("sections"))


_NEARLY_FLAT = 1e-2  # thinnest / widest principal spread


def _why_unreadable(result, path):
    vertices = result._original[0]
    distinct = len(np.unique(vertices, axis=0))
    if distinct < 0.9 * len(vertices):
        return (f"the input has only {distinct} distinct vertex positions of {len(vertices)} (rounded to float32 far "
                "from the origin?), too few to carry the mark; re-export it in double precision")
    if Path(path).suffix.lower() in FLOAT32_SUFFIXES:
        return "float32 rounding of the output erased it; write .ply or .obj (double precision)"
    centred = vertices - vertices.mean(axis=0)
    spreads = np.linalg.svd(centred[:: max(1, len(centred) // 100_000)], compute_uv=False)
    if spreads[-1] <= 1e-9 * bbox_diagonal(vertices) * np.sqrt(len(centred)):
        return ("the mesh is flat (all its vertices lie in one plane): the mark moves vertices along rays from the "
                "centroid, within that plane, where no ray can read it")
    if spreads[-1] < _NEARLY_FLAT * spreads[0]:
        shape = "a thin rod" if spreads[1] < _NEARLY_FLAT * spreads[0] else "nearly flat"
        return (f"the mesh is {shape} (its thinnest spread is {spreads[-1] / spreads[0]:.1e} of its widest): the "
                "mark moves vertices along rays from the centroid, almost within the surface, where the rays read "
                "it poorly")
    return "the mesh is too small or too degenerate for this payload; try fewer bits or a larger mesh"


def _find_record(record, suspect_mesh):
    if isinstance(record, dict):
        return check_record(record), "record"
    if record is not None and not isinstance(record, (str, os.PathLike)):
        raise RecordError(f"record must be a dict or a path, got {type(record).__name__}")
    if record is not None:
        return load_record(record), str(record)
    if suspect_mesh.source is not None:
        beside = record_path_for(suspect_mesh.source.path)
        if beside.is_file():
            return load_record(beside), str(beside)
    return None, None
