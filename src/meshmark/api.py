"""The Python API: ``meshmark.embed`` and ``meshmark.detect``, with result objects.

This layer joins the pieces: files (``meshio``), keys and payloads, the registered schemes,
registration, statistics and records. The CLI is a thin shell over it.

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

import json
import math
import os
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import meshio, metrics, payload as payloads, schemes, statistics
from .errors import MeshFileError, ParameterError, RecordError
from .keys import as_key
from .record import check_record, load_record, make_record, mesh_hash, record_path_for, verify_record
from .registration import register
from .smoothing import cancel_smoothing

DEFAULT_FALSE_ALARM = 1e-6
FLOAT32_SUFFIXES = (".stl", ".glb")
# Float32 rounding larger than this share of the watermark's RMS displacement earns a warning.
FLOAT32_WARNING_SHARE = 0.1


@dataclass
class _Mesh:
    vertices: np.ndarray
    faces: np.ndarray
    source: meshio.MeshData | None = None
    name: str = "mesh"


def _as_mesh(mesh, role="mesh") -> _Mesh:
    if isinstance(mesh, _Mesh):
        return mesh
    if isinstance(mesh, meshio.MeshData):
        return _Mesh(mesh.vertices, mesh.faces, mesh, str(mesh.path))
    if isinstance(mesh, (str, os.PathLike)):
        data = meshio.load_mesh(mesh)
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
class _Welded:
    """A mesh with exactly coincident vertices merged, so that seam and triangle-soup copies of a
    point move together (separately watermarked copies would crack the surface)."""

    vertices: np.ndarray
    faces: np.ndarray
    inverse: np.ndarray  # welded index of every original vertex

    def merge(self, vertices):
        """Per welded vertex, the mean of the rows of ``vertices`` that it merged (``vertices``
        has the unwelded mesh's rows, e.g. a copy whose seams have come apart)."""
        counts = np.bincount(self.inverse, minlength=len(self.vertices))[:, None]
        merged = np.stack([np.bincount(self.inverse, weights=vertices[:, axis], minlength=len(self.vertices))
                           for axis in range(3)], axis=1)
        return merged / counts

    @classmethod
    def of(cls, vertices, faces):
        # Exact duplicates share their bit pattern: group rows by a hash of their bytes, then
        # confirm equality, which is much faster than np.unique(axis=0) on millions of rows.
        bits = np.ascontiguousarray(vertices).view(np.uint64)
        keys = (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) ^ bits[:, 2]
        # Most meshes have no duplicates, which a plain sort shows several times faster than the
        # stable argsort that grouping needs.
        ordered = np.sort(keys)
        if not np.any(ordered[1:] == ordered[:-1]):
            return cls(vertices, faces, np.arange(len(vertices)))
        order = np.argsort(keys, kind="stable")
        same_key = keys[order][1:] == keys[order][:-1]
        # Confirm equality only where the keys agree.
        pair = np.flatnonzero(same_key)
        same_row = np.zeros_like(same_key)
        same_row[pair] = np.all(vertices[order[pair + 1]] == vertices[order[pair]], axis=1)
        if np.any(same_key & ~same_row):  # a hash collision: fall back to the exact method
            return cls._by_sorting(vertices, faces)
        # Each group's representative is its first row in file order (the stable sort keeps it).
        group = np.concatenate([[0], np.cumsum(~same_row)])
        first_of_group = order[np.concatenate([[True], ~same_row])]
        return cls._from_groups(vertices, faces, order, group, first_of_group)

    @classmethod
    def _by_sorting(cls, vertices, faces):
        _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(inverse.ravel(), kind="stable")
        return cls._from_groups(vertices, faces, order, inverse.ravel()[order], first)

    @classmethod
    def _from_groups(cls, vertices, faces, order, group, first_of_group):
        # Number groups by first appearance, so the welded mesh keeps the file's order.
        rank = np.empty(len(first_of_group), dtype=np.int64)
        rank[np.argsort(first_of_group, kind="stable")] = np.arange(len(first_of_group))
        inverse = np.empty(len(vertices), dtype=np.int64)
        inverse[order] = rank[group]
        welded = vertices[np.sort(first_of_group)]
        return cls(welded, inverse[faces] if len(faces) else faces, inverse)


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
    source: meshio.MeshData | None = field(default=None, repr=False)

    def save(self, path, *, force=False, allow_float32=False, record_path=None):
        """Write the watermarked mesh (only positions change) and its record.

        Returns the record's path. Refuses to overwrite the input, and an existing output unless
        ``force``; STL and GLB hold float32 only and are refused unless ``allow_float32``.
        """
        path = Path(path)
        record_path = Path(record_path) if record_path else record_path_for(path)
        protected = [path] + ([self.source.path] if self.source is not None else [])
        if any(_same_path(record_path, other) for other in protected):
            raise MeshFileError(record_path, "the record cannot replace the input or the watermarked mesh; choose another --record path")
        if record_path.exists() and not force:
            raise MeshFileError(record_path, "exists; use --force to overwrite")
        if not record_path.parent.is_dir():
            raise MeshFileError(record_path, "its folder does not exist")
        if record_path.exists() and not _looks_like_record(record_path):
            raise MeshFileError(record_path, "exists and is not a meshmark record; refusing to overwrite it even with --force")
        if allow_float32 and path.suffix.lower() in FLOAT32_SUFFIXES:
            _warn_float32(self.vertices, self.distortion["rms"], path)
        existed = path.exists()
        if self.source is not None:
            meshio.save_mesh(self.source, self.vertices, path, force=force, allow_float32=allow_float32)
        else:
            meshio.write_mesh(path, self.vertices, self.faces, force=force, allow_float32=allow_float32)
        try:
            _write_json_atomic(record_path, self.record)
        except OSError as error:
            if not existed:  # a mesh without its record cannot be detected: take it back
                path.unlink(missing_ok=True)
            raise MeshFileError(record_path, f"cannot write the record ({error.strerror or error})") from None
        return record_path

    def to_dict(self):
        return {
            "record": self.record,
            "distortion": self.distortion,
            "info": self.info,
            "timing": self.timing,
        }


def embed(mesh, key, *, message=None, bits=payloads.DEFAULT_KEY_BITS, scheme="bnbw",
          max_message_bytes=payloads.DEFAULT_MAX_MESSAGE_BYTES, measure=True, mrms=None, **params) -> EmbedResult:
    """Watermark a mesh.

    Parameters
    ----------
    mesh : path, (vertices, faces) or trimesh.Trimesh
    key : str, bytes or Key
        A passphrase, 32 raw bytes, or a :class:`meshmark.keys.Key`.
    message : str, optional
        UTF-8 text (up to ``max_message_bytes``) carried with a CRC-32. Without it, ``bits``
        key-derived bits are embedded.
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
                                 max_message_bytes=max_message_bytes, **params)
    started = time.perf_counter()
    source = _as_mesh(mesh, "mesh")
    key = as_key(key)
    chosen = schemes.get(scheme)
    payload = payloads.make_payload(key, message, bits, max_message_bytes)
    welded = _Welded.of(source.vertices, source.faces)
    loaded = time.perf_counter()
    try:
        embedding = chosen.embed(welded.vertices, welded.faces, key, payload.bits, **params)
    except ParameterError as error:
        raise ParameterError(f"{source.name}: {error}") from None
    vertices = embedding.vertices[welded.inverse]
    embedded = time.perf_counter()
    distortion = {"rms": metrics.vertex_rmse(source.vertices, vertices), "psnr": metrics.psnr(source.vertices, vertices)}
    if measure and len(source.faces):
        # One surface sampling serves both distances.
        surface = metrics.distortion(source.vertices, source.faces, vertices, source.faces)
        distortion["mrms"], distortion["hausdorff"] = surface["mrms"], surface["hausdorff"]
    distortion["max"] = float(np.linalg.norm(vertices - source.vertices, axis=1).max()) / _diagonal(source.vertices)
    measured = time.perf_counter()
    record = make_record(
        scheme=chosen.name,
        params=embedding.params,
        payload={"kind": payload.kind, "bits": payload.length},
        centroid=embedding.info.get("centroid", source.vertices.mean(axis=0)),
        diagonal=_diagonal(source.vertices),
        original={"vertices": len(source.vertices), "faces": len(source.faces), "sha256": mesh_hash(source.vertices, source.faces)},
        watermarked={"sha256": mesh_hash(vertices, source.faces)},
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
    info = {k: v for k, v in embedding.info.items() if k not in ("timing", "centroid")}
    info["welded_vertices"] = len(welded.vertices)
    return EmbedResult(vertices, source.faces, record, distortion, info, timing, source.source)


def _diagonal(vertices):
    return float(np.linalg.norm(np.ptp(vertices, axis=0)))


@dataclass
class Detection:
    """The outcome of :func:`detect`: the verdict, the evidence, and where the copy was changed.

    Attributes
    ----------
    detected : bool
        The watermark is present at the chosen false-alarm rate.
    correlation : float or None
        Pearson correlation of decoded and expected bits (None when the expected bits are
        unknown: a message payload whose CRC fails and no expected message given).
    ber : float or None
        Bit error rate.
    p_false_positive : float
        Probability that an unmarked mesh or a wrong key would score at least as well: twice
        the smaller of ``evidence["p_bits"]`` (exact binomial tail of the matching bits) and
        ``evidence["p_slots"]`` (Hoeffding bound of the soft, slot-level correlation), a valid
        p-value for the two tests together (Bonferroni).
    threshold : dict
        ``false_alarm`` rate, ``min_matching_bits`` and the equivalent ``correlation``.
    message, message_ok
        The decoded message and whether its CRC checks (message payloads).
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

    def to_dict(self):
        return {
            "detected": self.detected,
            "correlation": self.correlation,
            "ber": self.ber,
            "p_false_positive": self.p_false_positive,
            "threshold": self.threshold,
            "evidence": self.evidence,
            "message": self.message,
            "message_ok": self.message_ok,
            "bits": "".join(map(str, self.bits.tolist())),
            "tampered_fraction": self.tampered_fraction,
            "readable_fraction": self.readable_fraction,
            "registration": self.registration,
            "sections": self.sections,
            "warnings": self.warnings,
            "timing": self.timing,
        }

    def write_tamper_map(self, path, *, force=False):
        """Write the original mesh coloured by tamper score (green as expected, red tampered,
        grey unreadable) as a PLY that MeshLab and Blender open."""
        score = self.vertex_tamper
        colors = np.empty((len(score), 4), dtype=np.uint8)
        colors[:, 3] = 255
        known = np.isfinite(score)
        s = np.clip(np.nan_to_num(score), 0.0, 1.0)
        colors[:, 0] = np.round(255 * np.minimum(1.0, 2.0 * s))
        colors[:, 1] = np.round(255 * np.minimum(1.0, 2.0 * (1.0 - s)))
        colors[:, 2] = 0
        colors[~known, :3] = 160
        for source in (self.original, self.suspect):
            if source is not None and source.source is not None and _same_path(path, source.source.path):
                raise MeshFileError(path, "the tamper map cannot replace the original or the suspect; choose another path")
        meshio.write_mesh(path, self.original.vertices, self.original.faces, vertex_colors=colors, force=force)


def embed_within_mrms(mesh, key, mrms, *, tolerance=0.03, attempts=8, stats=None, **settings):
    """Embed with the strongest ``strength`` whose measured MRMS lies in
    ``[mrms (1 - tolerance), mrms]``.

    MRMS grows about linearly with the displacement, so a proportional correction usually lands
    in the window at once; the paper's rule, whose spikes fold the surface, is not that regular,
    so once the budget is bracketed the search bisects. A strength the scheme refuses (cho2007
    refuses one below the displacement its payload needs at least) counts as too weak: the
    search doubles it, then bisects between the refused and the accepted strengths. When even
    the weakest accepted embedding exceeds the budget after a refusal, the budget is out of the
    scheme's reach and a ParameterError says so with the measured MRMS.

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
    if isinstance(mrms, bool) or not isinstance(mrms, (int, float, np.floating)) or not 0 < mrms <= 1e-2:
        raise ParameterError(f"mrms (MRMS surface distance / bbox diagonal) must be in (0, 1e-2], got {mrms!r}")
    scheme = settings.get("scheme", "bnbw")
    if "strength" not in schemes.get(scheme).defaults:
        raise ParameterError(f"scheme {scheme} takes no strength, so an MRMS budget cannot be searched")
    if settings.get("alpha") is not None:
        raise ParameterError("give an MRMS budget or alpha, not both")
    if isinstance(mesh, (str, os.PathLike)):
        mesh = _as_mesh(mesh, "mesh")  # load the file once for all the attempts
    key = as_key(key)
    stats = {} if stats is None else stats
    stats["calls"] = 0
    settings = {**settings, "measure": True}
    settings["strength"] = float(settings.get("strength") or mrms)
    target = float(mrms)
    aim = target * (1 - tolerance / 2)  # the middle of the window
    below = above = None  # (strength, result) closest to the budget from either side
    refused = first_refusal = result = None  # refused: (largest refused strength, its error)
    for attempt in range(attempts + 1):
        stats["calls"] += 1
        try:
            result = embed(mesh, key, **settings)
        except ParameterError as error:
            if refused is None or settings["strength"] > refused[0]:
                refused = (settings["strength"], error)
            first_refusal = first_refusal or error
            result = None
        if result is not None:
            achieved = result.distortion["mrms"]
            if achieved <= target and (below is None or achieved > below[1].distortion["mrms"]):
                below = (settings["strength"], result)
            if achieved > target and (above is None or settings["strength"] < above[0]):
                above = (settings["strength"], result)
            if target * (1 - tolerance) <= achieved <= target:
                break
        if attempt == attempts:
            break
        if below and above:
            settings["strength"] = math.sqrt(below[0] * above[0])
        elif above and refused and refused[0] < above[0]:
            settings["strength"] = math.sqrt(refused[0] * above[0])
        elif result is None:
            if settings["strength"] >= 1e-2:
                break
            settings["strength"] = float(min(settings["strength"] * 2, 1e-2))
        else:
            settings["strength"] = float(np.clip(settings["strength"] * aim / achieved, 1e-7, 1e-2))
    if below:
        chosen = below[1]
    elif above is None:
        raise first_refusal
    elif refused is not None:
        raise ParameterError(
            f"{scheme} cannot carry {settings.get('bits')} bits within MRMS {target:g}: the weakest embedding "
            f"it accepted (strength {above[0]:.3g}) has MRMS {above[1].distortion['mrms']:.3g}, and it "
            f"refused strength {refused[0]:.3g} ({refused[1]})")
    else:
        chosen = result if result is not None else above[1]
    if isinstance(getattr(chosen, "info", None), dict):
        chosen.info["mrms_search"] = {"target": target, "embeddings": stats["calls"]}
    return chosen


_NO_REGISTRATION = {"rotation_degrees": 0.0, "scale": 1.0, "translation": [0.0, 0.0, 0.0], "rms": None, "overlap": None}


def prepare_suspect(suspect_vertices, suspect_faces, original_vertices, original_faces, welded=None, *,
                    registration=True):
    """The key-independent first step of non-blind detection: the suspect in the welded original's
    frame and indexing.

    The suspect is registered onto the original (unless ``registration`` is False). A copy with
    the file's own connectivity while the original has duplicate vertices (UV seams, STL soups)
    is registered on the file's mesh, its smoothing fitted there (a smoothing opens seams the
    welded mesh does not have), and it is then welded as the original was.

    Returns
    -------
    (vertices, faces, registration report, share of the change the seamed fit took out or None)
    """
    welded = welded or _Welded.of(original_vertices, original_faces)
    reference = (welded.vertices, welded.faces)
    seamed = (len(welded.vertices) < len(original_vertices) and len(suspect_vertices) == len(original_vertices)
              and np.array_equal(suspect_faces, original_faces))
    if seamed:
        reference = (original_vertices, original_faces)
    report = dict(_NO_REGISTRATION)
    if registration:
        reg = register(suspect_vertices, suspect_faces, *reference)
        suspect_vertices = reg.transform.apply(suspect_vertices)
        report = {
            "rotation_degrees": float(reg.transform.angle_degrees),
            "scale": float(reg.transform.scale),
            "translation": [float(t) for t in reg.transform.translation],
            "rms": float(reg.rms),
            "overlap": float(reg.overlap),
        }
    if not seamed:
        return suspect_vertices, suspect_faces, report, None
    fit = cancel_smoothing(suspect_vertices, original_vertices, original_faces)
    return welded.merge(fit.vertices), welded.faces, report, (fit.explained if fit.applied else None)


def detect(suspect, original, key, *, record=None, message=None, false_alarm=DEFAULT_FALSE_ALARM,
           registration=True, scheme=None, progress=None) -> Detection:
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
        The message expected (for a message payload): gives correlation and BER even when
        the decoded CRC fails.
    false_alarm : float
        The false-positive probability accepted for a positive verdict (default 1e-6).
    scheme : str, optional
        The scheme to look for when there is no record (default ``bnbw``).
    registration : bool
        Register the suspect onto the original first (similarity transform). Turn off only
        when the suspect is known to be in the original's frame.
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
    notes = []
    record, where = _find_record(record, suspect_mesh)
    chosen = schemes.get(record["scheme"] if record else (scheme or "bnbw"))
    if original_mesh is None and not chosen.blind:
        raise ParameterError(
            f"the {chosen.name} scheme is not blind: detection needs the original (--original); "
            f"blind schemes: {', '.join(n for n in schemes.names() if schemes.get(n).blind) or 'none'}"
        )
    if record is not None:
        notes += verify_record(record, key, *(
            (original_mesh.vertices, original_mesh.faces) if original_mesh else (None, None)), where)
    else:
        notes.append("no record given: default parameters and a 64-bit key payload assumed")
    if not chosen.blind:
        for mesh, role in ((suspect_mesh, "suspect"), (original_mesh, "original")):
            if not len(mesh.faces):
                raise MeshFileError(mesh.name, f"the {role} has no faces (a point cloud): rays need a surface to resample; mesh it first")
    if record is not None:
        try:
            chosen.check_record_params(record["params"])
        except ParameterError as error:
            raise RecordError(f"{where}: malformed parameters ({error})") from None
    welded = _Welded.of(original_mesh.vertices, original_mesh.faces) if original_mesh else None
    if record is not None:
        params, kind, n_bits = record["params"], record["payload"]["kind"], int(record["payload"]["bits"])
    elif welded is not None:
        default = payloads.key_bits(key)
        params = chosen.embed(welded.vertices, welded.faces, key, default.bits).params
        kind, n_bits = "key", default.length
    else:
        params, kind, n_bits = dict(chosen.defaults), "key", payloads.DEFAULT_KEY_BITS
    expected = None
    if kind == "key":
        expected = payloads.key_bits(key, n_bits).bits
    elif message is not None:
        expected = payloads.message_bits(key, message, max_bytes=max(n_bits // 8 - 4, 1)).bits
        if len(expected) != n_bits:
            raise ParameterError(f"the expected message has {len(expected)} bits; the record says {n_bits}")
    timing["load"] = time.perf_counter() - started

    started = time.perf_counter()
    step("register")
    if not np.ptp(suspect_mesh.vertices, axis=0).any():
        raise MeshFileError(suspect_mesh.name, "has no extent: all its vertices coincide")
    if welded is not None and not chosen.blind:
        suspect_vertices, suspect_faces, reg_report, seams_cancelled = prepare_suspect(
            suspect_mesh.vertices, suspect_mesh.faces, original_mesh.vertices, original_mesh.faces, welded,
            registration=registration)
    else:  # a blind scheme reads the suspect as it is (its features are invariant to similarity)
        suspect_vertices, suspect_faces, reg_report, seams_cancelled = suspect_mesh.vertices, suspect_mesh.faces, dict(_NO_REGISTRATION), None
    timing["register"] = time.perf_counter() - started

    started = time.perf_counter()
    step("resample and decode")
    extraction = chosen.extract(suspect_vertices, suspect_faces,
                                welded.vertices if welded else None, welded.faces if welded else None,
                                key, n_bits, params, expected_bits=expected)
    timing.update({f"extract_{k}": v for k, v in extraction.timing.items()})
    if seams_cancelled is not None:
        extraction.findings.setdefault("smoothing_cancelled", {})["file vertices"] = seams_cancelled
    bits = extraction.bits
    decoded_message, message_ok = payloads.decode_message(key, bits) if kind == "message" else (None, None)
    needed = statistics.bits_needed(n_bits, false_alarm)
    threshold = {
        "false_alarm": false_alarm,
        "min_matching_bits": needed,
        "correlation": 2.0 * needed / n_bits - 1.0,
        "z": float(np.sqrt(2.0 * np.log(2.0 / false_alarm))),
    }
    p_bits = p_slots = z = None
    if extraction.terms is not None:
        matching = int((bits == expected).sum())
        p_bits = statistics.false_positive_probability(matching, n_bits)
        z, p_slots = statistics.sign_flip_bound(extraction.terms)
        p_value = statistics.combined_p_value(p_bits, p_slots)
        correlation, ber = statistics.pearson(bits, expected), statistics.bit_error_rate(bits, expected)
    elif message_ok:
        # The message was unknown: evidence is a CRC-32 that checks by chance once in 2^32.
        p_value = 2.0 ** -payloads.CRC_BITS
        correlation, ber = 1.0, 0.0
    else:
        p_value, correlation, ber = 1.0, None, None
    detected = bool(p_value <= false_alarm)
    tamper = _tamper_scores(extraction)
    readable = extraction.readable
    read_or_gone = ~np.isnan(extraction.vertex_deviation)
    tampered = read_or_gone & ~(extraction.vertex_deviation <= extraction.tolerance)
    timing["total"] = sum(v for k, v in timing.items() if k != "total")
    return Detection(
        detected=detected,
        correlation=correlation,
        ber=ber,
        p_false_positive=p_value,
        evidence={"p_bits": p_bits, "p_slots": p_slots, "z": z, **extraction.findings},
        threshold=threshold,
        message=decoded_message,
        message_ok=message_ok,
        bits=bits,
        expected_bits=expected,
        tampered_fraction=float(tampered.sum() / max(read_or_gone.sum(), 1)),
        vertex_tamper=tamper[welded.inverse] if welded and not chosen.blind else tamper,
        sections=extraction.sections,
        registration=reg_report,
        readable_fraction=float(readable.sum() / max(len(readable), 1)),
        warnings=notes,
        timing=timing,
        original=suspect_mesh if chosen.blind or original_mesh is None else original_mesh,
        suspect=suspect_mesh,
    )


def _tamper_scores(extraction):
    """0 where the suspect lies on the expected surface, 1 at twice the tolerance or where the
    surface is gone, NaN where the vertex cannot be read."""
    with np.errstate(invalid="ignore"):
        return np.clip(extraction.vertex_deviation / (2.0 * extraction.tolerance), 0.0, 1.0)


def _same_path(a, b):
    try:
        return Path(a).resolve() == Path(b).resolve() or (Path(a).exists() and Path(b).exists() and os.path.samefile(a, b))
    except OSError:
        return False


def _looks_like_record(path):
    try:
        with open(path, "rb") as handle:
            return b'"meshmark-record"' in handle.read(4096)
    except OSError:
        return False


def _warn_float32(vertices, watermark_rms, path):
    rounding = meshio.float32_rounding_error(vertices) / _diagonal(vertices)
    if rounding > FLOAT32_WARNING_SHARE * watermark_rms:
        warnings.warn(
            f"{path}: float32 rounding moves vertices by up to {rounding:.1e} of the bbox diagonal, "
            f"{rounding / watermark_rms:.1f} x the watermark's RMS displacement; the mark may not "
            "survive: write .ply or .obj for double precision",
            UserWarning,
            stacklevel=3,
        )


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


def _write_json_atomic(path, data):
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
            json.dump(data, handle, indent=2, sort_keys=True)
            handle.write("\n")
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        try:
            os.unlink(temporary)
        except FileNotFoundError:
            pass
        raise
