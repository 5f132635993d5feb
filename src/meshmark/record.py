"""The watermark record: the small JSON file written beside a watermarked mesh.

It holds what detection needs and nothing secret: the scheme and its resolved parameters, the
payload's kind and length, the original's centroid, size and hash, the watermarked mesh's hash,
a key fingerprint (to tell "wrong key" from "not watermarked") and a MAC made with the key, so
that the key holder can tell when a record was edited.
"""
from __future__ import annotations

import datetime
import hashlib
import hmac
import json
from pathlib import Path

import numpy as np

from ._version import __version__
from .errors import RecordError
from .io.reading import InputError, read_regular

FORMAT = "meshmark-record"
VERSION = 1
SUFFIX = ".meshmark.json"
#: The largest record file read: records are a few kilobytes (no per-vertex data).
MAX_RECORD_BYTES = 1 << 20


def mesh_hash(vertices, faces):
    """SHA-256 of the geometry: float64 vertices and int64 faces, little endian, C order."""
    digest = hashlib.sha256()
    # The arrays' own buffers (C order, as tobytes() would copy them): no copy of the mesh.
    digest.update(np.ascontiguousarray(vertices, dtype="<f8"))
    digest.update(np.ascontiguousarray(faces, dtype="<i8"))
    return digest.hexdigest()


def _canonical(record):
    body = {k: v for k, v in record.items() if k != "mac"}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode("utf-8")


def _mac(record, key):
    return hmac.new(key._secret, b"record" + _canonical(record), hashlib.sha256).hexdigest()


def make_record(*, scheme, params, payload, centroid, diagonal, original, watermarked, key, distortion):
    record = {
        "format": FORMAT,
        "version": VERSION,
        "meshmark": __version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "scheme": scheme,
        "params": params,
        "payload": payload,
        "centroid": [float(c) for c in centroid],
        "diagonal": float(diagonal),
        "original": original,
        "watermarked": watermarked,
        "key_fingerprint": key.fingerprint(),
        "distortion": distortion,
    }
    record["mac"] = _mac(record, key)
    return record


def record_path_for(mesh_path):
    return Path(str(mesh_path) + SUFFIX)


def load_record(path):
    """The record in the file `path`, checked (:func:`check_record`).

    Only a regular file of at most `MAX_RECORD_BYTES` is read (a FIFO or a device is refused at
    once, a larger file before it is parsed); JSON nested too deeply for the parser is "not a
    meshmark record" like any other bad JSON.
    """
    path = Path(path)
    try:
        record = parse_json(read_regular(path, limit=MAX_RECORD_BYTES))
    except InputError as error:
        raise RecordError(f"{path}: record not found" if error.missing else str(error)) from None
    except ValueError as error:
        raise RecordError(f"{path}: not a meshmark record ({error})") from None
    return check_record(record, str(path))


def parse_json(data):
    """JSON bytes as Python values; ValueError (one line, the cause named) for anything that is not
    UTF-8 JSON, also for nesting deeper than the parser's recursion allows."""
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError("UnicodeDecodeError: not UTF-8 text") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"JSONDecodeError: {error}") from None
    except RecursionError:
        raise ValueError("RecursionError: JSON nested too deeply") from None


def check_record(record, where="record"):
    """The record's structure and types, checked before anything reads it."""
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise RecordError(f"{where}: not a meshmark record")
    if record.get("version") != VERSION:
        raise RecordError(f"{where}: record format version {record.get('version')!r} is not supported (this meshmark reads {VERSION})")
    required = ("scheme", "params", "payload", "centroid", "original", "key_fingerprint", "mac")
    missing = [name for name in required if name not in record]
    if missing:
        raise RecordError(f"{where}: record lacks {', '.join(missing)}")
    payload = record["payload"]
    if not (isinstance(record["params"], dict) and isinstance(record["original"], dict) and isinstance(payload, dict)
            and payload.get("kind") in ("key", "message") and isinstance(payload.get("bits"), int)
            and not isinstance(payload.get("bits"), bool) and 8 <= payload["bits"] <= 4096
            and isinstance(record["scheme"], str) and isinstance(record["key_fingerprint"], str)
            and isinstance(record["mac"], str)):
        raise RecordError(f"{where}: malformed record (params, payload or original have the wrong type)")
    if payload["kind"] == "message":
        channels = [payload.get(name) for name in ("pilot", "coded", "fingerprint", "message_bytes")]
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in channels):
            raise RecordError(f"{where}: its message payload has no channel sizes; it was written by an older "
                              "meshmark, whose messages this version does not read")
        if sum(channels[:3]) != payload["bits"] or not isinstance(payload.get("commitment"), str):
            raise RecordError(f"{where}: malformed record (the message payload's channels do not add up)")
    return record


def verify_record(record, key, original_vertices, original_faces, where="record"):
    """Check the record against the original and the key.

    Raises RecordError when the record belongs to another original (checked when the original is
    given; blind detection has none) or, made with this key, has
    been edited. A record made with another key cannot be verified; that is returned as a
    warning (detection then goes on and, with the wrong key, finds nothing).
    """
    if original_vertices is not None and record["original"].get("sha256") != mesh_hash(original_vertices, original_faces):
        raise RecordError(
            f"{where}: belongs to another original (hash mismatch); detect against the mesh that was watermarked"
        )
    if not hmac.compare_digest(str(record["key_fingerprint"]), key.fingerprint()):
        return [f"{where} was made with another key; it cannot be verified, and this key's mark is looked for"]
    if not hmac.compare_digest(str(record["mac"]), _mac(record, key)):
        raise RecordError(f"{where}: has been edited since it was written (its MAC does not verify)")
    return []
