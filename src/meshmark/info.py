"""``meshmark info FILE``: what a meshmark file is, without detecting anything.

For a record (``NAME.meshmark.json``), a mesh with its record beside it, a copies manifest
(``NAME.copies.json``), a key file or a catalogue index (``meshmark index``, ``.mmi``): what it is, the scheme and its parameters, the payload's
kind and size, the key fingerprint, whether the MAC verifies with a given key, and which
original it belongs to (for a mesh: whether the file is that original, its watermarked copy,
or neither; for an index: its format version, number of originals, signature and size,
after checking its checksum). The answer is a dict of plain values (``--json`` prints it as it
is) and :func:`lines` turns it into text for people. A JSON file of an unknown format says
which format it names.
"""
from __future__ import annotations

import json
from pathlib import Path

from . import io
from .errors import MeshFileError, RecordError
from .record import FORMAT as RECORD_FORMAT, SUFFIX as RECORD_SUFFIX, check_record, mesh_hash, verify_record

#: JSON files larger than this are not read whole (no record or manifest comes near it).
MAX_JSON_BYTES = 64 * 1024 * 1024


def describe(path, key=None):
    """What ``path`` is, as a dict: ``kind`` (``record``, ``mesh``, ``copies manifest``,
    ``key file``, ``catalogue index``) and what meshmark knows of it.

    Parameters
    ----------
    path : str or os.PathLike
    key : meshmark.keys.Key, optional
        With it, ``mac`` says whether the record or manifest verifies (``verified``, ``edited``,
        ``another key``); without it, ``not checked``.

    Raises
    ------
    MeshFileError
        The file is missing, or is neither a mesh nor a meshmark file.
    IndexFileError
        The file is named or starts like a catalogue index but is corrupt, foreign or of
        another format version.
    """
    path = Path(path)
    if not path.exists():
        raise MeshFileError(path, "no such file")
    if path.is_dir():
        raise MeshFileError(path, "is a folder; give a record, a mesh or a manifest")
    from .catalogue import SUFFIX as INDEX_SUFFIX, Catalogue

    if path.suffix.lower() == INDEX_SUFFIX or Catalogue.looks_like_index(path):
        return _describe_index(path)
    if path.suffix.lower() == ".json":
        return _describe_json(path, _read_json(path), key)
    if path.suffix.lower()[1:] in io.FORMATS:
        return _describe_mesh(path, key)
    key_file = _key_file(path)
    if key_file is not None:
        return key_file
    raise MeshFileError(path, "is not a mesh, a meshmark record, a copies manifest or a key file")


def lines(info):
    """The description as (label, text) rows for a table."""
    rows = [("file", info["path"]), ("what", info["what"])]
    record = info.get("record")
    if info["kind"] == "mesh":
        rows.append(("mesh", f"{info['vertices']} vertices, {info['faces']} faces ({info['format'].upper()})"))
        rows.append(("record", info.get("record_path") or "none beside it"))
        if "this file is" in info:
            rows.append(("this file is", info["this file is"]))
    if info["kind"] == "copies manifest":
        rows.append(("copies", f"{info['copies']} (first: {', '.join(info['first_messages'])})"))
    if record:
        rows += [
            ("scheme", f"{record['scheme']} ({'blind' if record['blind'] else 'non-blind: detection needs the original'})"),
            ("parameters", ", ".join(f"{k}={_short(v)}" for k, v in sorted(record["params"].items()))),
            ("payload", record["payload_text"]),
            ("original", record["original_text"]),
            ("made", f"{record['created']} by meshmark {record['meshmark']}"),
        ]
        if record.get("distortion_text"):
            rows.append(("distortion", record["distortion_text"]))
    if info["kind"] == "catalogue index":
        rows += [("format", f"version {info['format_version']}, checksum verified"),
                 ("originals", f"{info['originals']:,}" + (f" (first: {', '.join(info['first_originals'])})"
                                                           if info["first_originals"] else "")),
                 ("signature", info["signature_text"]),
                 ("size", f"{info['bytes']:,} bytes ({info['bytes_per_original']:,.0f} per original)"),
                 ("made", f"{info['created']} by meshmark {info['meshmark']}")]
    if "key_fingerprint" in info:
        rows.append(("key fingerprint", info["key_fingerprint"]))
    if "mac" in info:
        rows.append(("MAC", info["mac_text"]))
    return rows


# --------------------------------------------------------------------------- kinds


def _read_json(path):
    try:
        with open(path, "rb") as handle:
            data = handle.read(MAX_JSON_BYTES + 1)
    except OSError as error:
        raise MeshFileError(path, f"cannot read: {error.strerror or error}") from None
    if len(data) > MAX_JSON_BYTES:
        raise MeshFileError(path, "too large for a meshmark record or manifest")
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise MeshFileError(path, f"is not JSON ({error.__class__.__name__})") from None


def _describe_json(path, data, key):
    kind = data.get("format") if isinstance(data, dict) else None
    if kind == RECORD_FORMAT:
        return _describe_record(path, data, key)
    from . import copies

    if kind == copies.FORMAT:
        return _describe_manifest(path, data, key)
    named = f" (it names the format {kind!r})" if isinstance(kind, str) else ""
    raise MeshFileError(path, f"is JSON but not a meshmark record or copies manifest{named}")


def _describe_record(path, record, key, kind="record"):
    try:
        check_record(record, str(path))
    except RecordError as error:
        raise MeshFileError(path, str(error).removeprefix(f"{path}: ")) from None
    info = {"kind": kind, "path": str(path), "what": "a meshmark watermark record (what detection needs; no secret)",
            "record": _record_facts(record), "key_fingerprint": record["key_fingerprint"]}
    info.update(_mac_facts(key, lambda k: _record_mac(record, k, path), record["key_fingerprint"]))
    return info


def _describe_manifest(path, manifest, key):
    from . import copies

    items = manifest.get("copies") if isinstance(manifest.get("copies"), list) else []
    record = manifest.get("record") if isinstance(manifest.get("record"), dict) else None
    info = {"kind": "copies manifest", "path": str(path),
            "what": "a meshmark copies manifest (the fingerprinted copies of one original, for 'meshmark trace')",
            "copies": len(items),
            "first_messages": [str(c.get("message")) for c in items[:3] if isinstance(c, dict)],
            "key_fingerprint": str(manifest.get("key_fingerprint"))}
    if record is not None:
        try:
            info["record"] = _record_facts(check_record(record, str(path)))
        except RecordError:
            pass

    def check(k):
        try:
            copies.load_manifest(manifest, k)
            return "verified"
        except RecordError as error:
            return "another key" if "another key" in str(error) else "edited"

    info.update(_mac_facts(key, check, info["key_fingerprint"]))
    return info


def _describe_mesh(path, key):
    mesh = io.load_mesh(path)
    info = {"kind": "mesh", "path": str(path), "format": mesh.format, "vertices": int(len(mesh.vertices)),
            "faces": int(len(mesh.faces)), "what": f"a {mesh.format.upper()} mesh"}
    beside = Path(str(path) + RECORD_SUFFIX)
    if not beside.is_file():
        info["what"] += " with no meshmark record beside it"
        return info
    info["record_path"] = str(beside)
    record_info = _describe_record(beside, _read_json(beside), key)
    info.update({k: v for k, v in record_info.items() if k not in ("kind", "path", "what")})
    digest = mesh_hash(mesh.vertices, mesh.faces)
    record = record_info["record"]
    if digest == record["watermarked_sha256"]:
        info["this file is"] = "the watermarked copy the record describes (geometry unchanged since embedding)"
    elif digest == record["original_sha256"]:
        info["this file is"] = "the original the record was made from (not watermarked)"
    else:
        info["this file is"] = ("neither the original nor the watermarked copy the record describes (its geometry "
                                "has changed since embedding: detect it against the original)")
    info["what"] += " with its meshmark record beside it"
    return info


def _describe_index(path):
    from .catalogue import Catalogue

    catalogue = Catalogue.load(path)  # checks the magic, the version and the checksum
    spec = catalogue.spec
    size = path.stat().st_size
    if spec.directions:
        parts = (f"the whole surface and {spec.directions} directions x {len(spec.fractions)} area shares "
                 f"({', '.join(f'{f:g}' for f in spec.fractions)})")
    else:
        parts = "the whole surface only"
    if spec.descriptor == "sh":
        numbers = f"{len(spec.shells) + 1} shells x {spec.degrees} spherical-harmonic degrees"
    else:
        numbers = f"{spec.bins} bins"
    text = (f"{spec.descriptor} of {parts}: {spec.parts} descriptors of {spec.size} bytes ({numbers}), "
            f"{spec.parts * spec.size:,} bytes per original; about {spec.points} surface points")
    n = len(catalogue)
    return {"kind": "catalogue index", "path": str(path),
            "what": f"a meshmark catalogue index (shape signatures of {n:,} originals, for 'meshmark detect --catalogue')",
            "format_version": int(catalogue.header.get("version", 0)), "originals": n,
            "first_originals": [Path(e.path).name for e in catalogue.entries[:3]],
            "signature": spec.to_dict(), "signature_text": text,
            "bytes": size, "bytes_per_original": size / n if n else float(size),
            "created": catalogue.header.get("created", "?"), "meshmark": catalogue.header.get("meshmark", "?")}


def _key_file(path):
    from .keys import Key

    try:
        if path.stat().st_size > 1024:
            return None
        key = Key.from_file(path, insecure=True)  # described even when too open; used only when private
        mode = path.stat().st_mode & 0o777
    except Exception:  # noqa: BLE001 - not a key file: the caller says what the file is not
        return None
    what = "a meshmark key file (secret: keep it to yourself)"
    if mode & 0o077:
        what += f"; its mode {mode:04o} lets others read or change it, so meshmark refuses it (chmod 600 it)"
    return {"kind": "key file", "path": str(path), "what": what, "key_fingerprint": key.fingerprint()}


# --------------------------------------------------------------------------- facts


def _record_facts(record):
    payload = record["payload"]
    if payload["kind"] == "message":
        payload_text = (f"a message of up to {payload.get('message_bytes', '?')} bytes in {payload['bits']} bits "
                        f"(pilot {payload.get('pilot', '?')}, coded {payload.get('coded', '?')}, "
                        f"fingerprint {payload.get('fingerprint', 0)})")
    else:
        payload_text = f"{payload['bits']} key-derived bits (no message)"
    original = record["original"]
    distortion = record.get("distortion") or {}
    from . import schemes

    try:
        blind = schemes.get(record["scheme"]).blind
    except Exception:  # noqa: BLE001 - a scheme this installation lacks: say what the record says
        blind = False
    return {
        "scheme": record["scheme"],
        "blind": blind,
        "params": record["params"],
        "payload": payload,
        "payload_text": payload_text,
        "original_sha256": original.get("sha256"),
        "watermarked_sha256": (record.get("watermarked") or {}).get("sha256"),
        "original_text": (f"{original.get('vertices', '?')} vertices, {original.get('faces', '?')} faces, "
                          f"geometry SHA-256 {original.get('sha256', '?')}"),
        "created": record.get("created", "?"),
        "meshmark": record.get("meshmark", "?"),
        "distortion_text": ", ".join(f"{k} {v:.2e}" for k, v in sorted(distortion.items())
                                     if isinstance(v, (int, float)) and k != "psnr")
                           + (f", PSNR {distortion['psnr']:.1f} dB" if isinstance(distortion.get("psnr"), (int, float)) else ""),
    }


def _record_mac(record, key, where):
    try:
        notes = verify_record(record, key, None, None, str(where))
    except RecordError:
        return "edited"
    return "another key" if notes else "verified"


def _mac_facts(key, check, fingerprint):
    if key is None:
        return {"mac": "not checked", "mac_text": "not checked (give --key or --key-file)"}
    state = check(key)
    text = {"verified": "verifies with this key: unchanged since it was written",
            "edited": "DOES NOT verify with this key: edited since it was written",
            "another key": f"made with another key (fingerprint {fingerprint}, this key's {key.fingerprint()}); "
                           "cannot be checked"}[state]
    return {"mac": state, "mac_text": text}


def _short(value):
    text = json.dumps(value) if not isinstance(value, str) else value
    return text if len(text) <= 40 else text[:37] + "..."

