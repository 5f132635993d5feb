"""Stanford PLY, ASCII and binary (either byte order).

Any elements and properties are read; the vertex element must have scalar x,
y, z properties and the face element (if any) a ``vertex_indices`` (or
``vertex_index``) list; a ``tristrips`` element (triangle strips, ``-1`` between strips, as
older scanners wrote them) is read as the triangles of its strips, beside any faces. On save every element, property, comment and the
encoding are kept; only x, y, z change, and they are declared ``double`` so
that no reader loses precision: a ``float`` (or integer) x, y, z is promoted
in the header and, in binary files, in the data. Not supported: vertex
elements with list properties.
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MeshFileError
from .common import MeshData, fan, strips
from .text import Text, TextSource, floats, ints, ranges

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}  # list lengths


@dataclass
class _PlyProperty:
    name: str
    type: str  # numpy code without byte order; item type for lists
    count_type: str | None  # numpy code of a list's length, None for scalars
    line: int  # index into the header lines


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list


@dataclass
class _PlyHeader:
    encoding: str
    elements: list
    lines: list  # raw header lines with their line breaks
    line_starts: list  # byte offset of each header line
    body: int  # byte offset of the data


def _ply_header(path, data):
    lines, starts, elements, encoding = [], [], [], None
    pos = 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise MeshFileError(path, "PLY header has no 'end_header' line (truncated or not a PLY file)")
        raw = data[pos : nl + 1]
        lines.append(raw)
        starts.append(pos)
        pos = nl + 1
        words = raw.decode("latin-1").split()
        where = f"header line {len(lines)}"
        if len(lines) == 1:
            if words != ["ply"]:
                raise MeshFileError(path, "does not start with 'ply'; not a PLY file")
            continue
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "end_header":
            break
        if key == "format":
            if len(words) != 3 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise MeshFileError(path, f"{where}: unknown PLY format {' '.join(words[1:])[:40]!r}")
            encoding = words[1]
        elif key == "element":
            if len(words) != 3 or not re.fullmatch(r"\d+", words[2]):
                raise MeshFileError(path, f"{where}: malformed element line")
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif key == "property":
            if not elements:
                raise MeshFileError(path, f"{where}: property before any element")
            if len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
                count_type = _PLY_TYPES[words[2]]
                if count_type[0] == "f":
                    raise MeshFileError(path, f"{where}: a list length must have an integer type")
                elements[-1].props.append(_PlyProperty(words[4], _PLY_TYPES[words[3]], count_type, len(lines) - 1))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1].props.append(_PlyProperty(words[2], _PLY_TYPES[words[1]], None, len(lines) - 1))
            else:
                raise MeshFileError(path, f"{where}: malformed property line {' '.join(words)[:60]!r}")
        else:
            raise MeshFileError(path, f"{where}: unexpected keyword {key[:30]!r}")
    if encoding is None:
        raise MeshFileError(path, "PLY header has no 'format' line")
    return _PlyHeader(encoding, elements, lines, starts, pos)


def _ply_roles(path, header):
    """The vertex element, the x/y/z property positions, the face element and its index property."""
    vertex = next((e for e in header.elements if e.name == "vertex"), None)
    if vertex is None:
        raise MeshFileError(path, "PLY header has no 'vertex' element")
    names = [p.name for p in vertex.props]
    if not all(c in names for c in "xyz"):
        raise MeshFileError(path, "PLY vertex element lacks an x, y or z property")
    if any(p.count_type for p in vertex.props):
        raise MeshFileError(path, "PLY vertex elements with list properties are not supported")
    xyz = [names.index(c) for c in "xyz"]
    face = next((e for e in header.elements if e.name == "face"), None)
    face_prop = None
    if face is not None:
        face_prop = next(
            (i for i, p in enumerate(face.props) if p.count_type and p.name in ("vertex_indices", "vertex_index")),
            None,
        )
        if face_prop is None:
            raise MeshFileError(path, "PLY face element has no 'vertex_indices' list")
        if face.props[face_prop].type[0] == "f":
            raise MeshFileError(path, "PLY face indices must have an integer type")
    return vertex, xyz, face, face_prop


def _ply_strips(path, header):
    """The ``tristrips`` element (triangle strips, common in older scan archives) and the
    position of its index list, or (None, None)."""
    element = next((e for e in header.elements if e.name == "tristrips"), None)
    if element is None:
        return None, None
    prop = next((i for i, p in enumerate(element.props) if p.count_type and p.name in ("vertex_indices", "vertex_index")),
                None)
    if prop is None:
        raise MeshFileError(path, "PLY tristrips element has no 'vertex_indices' list")
    if element.props[prop].type[0] == "f":
        raise MeshFileError(path, "PLY tristrips indices must have an integer type")
    return element, prop


def _with_strips(faces, triangulated, strip_faces):
    """Faces of the face element and of the triangle strips together."""
    if strip_faces is None:
        return faces, triangulated
    return np.concatenate([faces.reshape(-1, 3), strip_faces]), True


def _plural(element):
    """How a header count of `element` reads in a message: "vertices", "faces", "'edge' elements"."""
    return {"vertex": "vertices", "face": "faces"}.get(element.name, f"'{element.name}' elements")


def _promote_patches(header, vertex, xyz):
    """Header replacements that declare x, y, z as double; returns [(line index, new bytes)]."""
    out = []
    for i in xyz:
        prop = vertex.props[i]
        if prop.type != "f8":
            raw = header.lines[prop.line]
            ending = raw[len(raw.rstrip(b"\r\n")) :]
            out.append((prop.line, b"property double " + prop.name.encode("latin-1") + ending))
    return out


def load(path, data):
    """Parse PLY bytes (ASCII, binary little or big endian).

    Parameters
    ----------
    path : str or os.PathLike
        Named in error messages and kept in the result.
    data : bytes
        The file content.

    Returns
    -------
    MeshData
        ASCII: with a `~meshmark.io.text.TextSource` that rewrites the x, y, z
        tokens and the x, y, z property lines; binary: with a `_PlyBinarySource`.

    Examples
    --------
    >>> data = (b"ply\\nformat ascii 1.0\\nelement vertex 3\\nproperty float x\\nproperty float y\\n"
    ...         b"property float z\\nelement face 1\\nproperty list uchar int vertex_indices\\nend_header\\n"
    ...         b"0 0 0\\n1 0 0\\n0 1 0\\n3 0 1 2\\n")
    >>> mesh = load("a.ply", data)
    >>> mesh.encoding, mesh.faces.tolist()
    ('ascii', [[0, 1, 2]])
    """
    header = _ply_header(path, data)
    vertex, xyz, face, face_prop = _ply_roles(path, header)
    strips_element, strip_prop = _ply_strips(path, header)
    if header.encoding == "ascii":
        mesh = _load_ply_ascii(path, data, header, vertex, xyz, face, face_prop, strips_element, strip_prop)
    else:
        mesh = _load_ply_binary(path, data, header, vertex, xyz, face, face_prop, strips_element, strip_prop)
    return mesh


def _load_ply_ascii(path, data, header, vertex, xyz, face, face_prop, strips_element=None, strip_prop=None):
    t = Text(data, begin=header.body, comments=False)
    records = np.flatnonzero(t.count > 0)  # one record per non-blank line
    cursor = 0
    xyz_values, starts, ends, faces, triangulated, strip_faces = None, None, None, None, False, None
    for element in header.elements:
        available = records.size - cursor
        if element.count > available:
            raise MeshFileError(
                path,
                f"header claims {element.count} {_plural(element)} "
                f"but the file holds only {available} more lines",
            )
        lines = records[cursor : cursor + element.count]
        cursor += element.count
        if element is vertex:
            wrong = t.count[lines] != len(vertex.props)
            if wrong.any():
                raise MeshFileError(
                    path, f"{t.where(lines[np.argmax(wrong)])}: expected {len(vertex.props)} vertex values"
                )
            if xyz == [xyz[0], xyz[0] + 1, xyz[0] + 2]:
                xyz_values, s, e = floats(path, t, lines, xyz[0], 3, "vertex coordinates")
                starts, ends = s[:, None], e[:, None]
            else:
                cols = [floats(path, t, lines, c, 1, "vertex coordinates") for c in xyz]
                xyz_values = np.column_stack([c[0] for c in cols])
                starts = np.column_stack([c[1] for c in cols])
                ends = np.column_stack([c[2] for c in cols])
        elif element is face:
            faces, triangulated = fan(*_ply_ascii_lists(path, t, lines, face, face_prop))
        elif element is strips_element:
            strip_faces = strips(*_ply_ascii_lists(path, t, lines, element, strip_prop, minimum=0))[0]
    if faces is None:
        faces = np.empty((0, 3), dtype=np.int64)
    faces, triangulated = _with_strips(faces, triangulated, strip_faces)
    patches = [
        (header.line_starts[i], header.line_starts[i] + len(header.lines[i]), new)
        for i, new in _promote_patches(header, vertex, xyz)
    ]
    source = TextSource(data, xyz_values, starts, ends, patches)
    return MeshData(Path(path), "ply", xyz_values, faces, triangulated, "ascii", source)


def _ply_ascii_lists(path, t, lines, face, face_prop, minimum=3):
    """The items of list property `face_prop` of every line, concatenated, and their counts
    (faces need at least `minimum` indices)."""
    what = "face" if minimum else face.name
    before = face.props[:face_prop]
    if not any(p.count_type for p in before):
        # The index list sits at a fixed token position on every line.
        q = len(before)
        short = t.count[lines] < q + 1
        if short.any():
            raise MeshFileError(path, f"{t.where(lines[np.argmax(short)])}: face line is too short")
        corners = ints(path, t, t.first[lines] + q, f"the {what} vertex count")
        bad = (corners < minimum) | (t.count[lines] < q + 1 + corners)
        if bad.any():
            needs = f" (needs >= {minimum} indices)" if minimum else ""
            raise MeshFileError(path, f"{t.where(lines[np.argmax(bad)])}: malformed {what}{needs}")
        flat = ints(path, t, ranges(t.first[lines] + q + 1, corners), f"a {what} vertex index")
        return flat, corners
    # Lists before the index list: walk each line (rare, slow but simple).
    flat, corners = [], []
    for line in lines.tolist():
        words = t.data[t.line_start[line] : t.line_end[line]].split()
        i = 0
        try:
            for j, prop in enumerate(face.props[: face_prop + 1]):
                if prop.count_type is None:
                    i += 1
                    continue
                n = int(words[i])
                if j == face_prop:
                    if n < minimum:
                        raise ValueError
                    flat.extend(int(w) for w in words[i + 1 : i + 1 + n])
                    corners.append(n)
                    if len(words) < i + 1 + n:
                        raise ValueError
                i += 1 + n
        except (ValueError, IndexError):
            raise MeshFileError(path, f"{t.where(line)}: malformed {what}") from None
    return np.array(flat, dtype=np.int64), np.array(corners, dtype=np.int64)


def _ply_scalar_dtype(element, order, promote=()):
    return np.dtype([(f"p{i}", order + ("f8" if i in promote else p.type)) for i, p in enumerate(element.props)])


def _load_ply_binary(path, data, header, vertex, xyz, face, face_prop, strips_element=None, strip_prop=None):
    order = "<" if header.encoding == "binary_little_endian" else ">"
    size = len(data)
    # Refuse absurd counts before allocating anything: every record needs at
    # least its scalar bytes and its list-length bytes.
    need = header.body
    for element in header.elements:
        least = sum(np.dtype(p.count_type or p.type).itemsize for p in element.props)
        if element.count * least > size - need:
            raise MeshFileError(
                path,
                f"header claims {element.count} {_plural(element)} but the file holds "
                f"at most {max(size - need, 0)} bytes of {element.name} data",
            )
        need += element.count * least

    offset = header.body
    vstart = vstop = None
    records = faces = strip_faces = None
    triangulated = False
    for element in header.elements:
        if not any(p.count_type for p in element.props):
            dtype = _ply_scalar_dtype(element, order)
            if element is vertex:
                records = np.frombuffer(data, dtype, element.count, offset)
                vstart, vstop = offset, offset + element.count * dtype.itemsize
            offset += element.count * dtype.itemsize
        else:
            want = face_prop if element is face else strip_prop if element is strips_element else None
            offset, flat, corners = _ply_binary_lists(path, data, offset, element, order, want)
            if element is strips_element:
                strip_faces = strips(flat, corners)[0]
            elif want is not None:
                few = corners < 3
                if few.any():
                    raise MeshFileError(path, f"face {int(np.argmax(few))} has fewer than 3 vertices")
                faces, triangulated = fan(flat, corners)
    if faces is None:
        faces = np.empty((0, 3), dtype=np.int64)
    faces, triangulated = _with_strips(faces, triangulated, strip_faces)
    types = {records.dtype[f"p{i}"] for i in xyz}
    if tuple(xyz) == (0, 1, 2) and len(records.dtype.names) == 3 and len(types) == 1:
        # Records of x, y, z alone (as meshmark writes them): one (n, 3) copy, not three columns.
        xyz_values = records.view((types.pop(), 3)).astype(np.float64)
    else:
        xyz_values = np.column_stack([records[f"p{i}"].astype(np.float64) for i in xyz])
    source = _PlyBinarySource(data, header, vertex, xyz, order, vstart, vstop)
    return MeshData(Path(path), "ply", xyz_values, faces, triangulated, header.encoding, source)


def _ply_binary_lists(path, data, offset, element, order, want):
    """Skip (and, for property `want`, collect) a binary element with list properties.

    Returns the offset after the element, the concatenated items of list
    `want` and their lengths. Fast path: every record has the list lengths of
    the first record (e.g. all triangles), checked with one vectorised read.
    """
    n = element.count
    empty = (offset, np.empty(0, np.int64), np.empty(0, np.int64))
    if n == 0:
        return empty
    size = len(data)
    truncated = MeshFileError(path, f"file ends inside the '{element.name}' data (truncated)")
    fields, lengths, pos = [], [], offset
    for i, p in enumerate(element.props):
        if p.count_type is None:
            fields.append((f"p{i}", order + p.type))
            pos += np.dtype(p.type).itemsize
            continue
        ct = np.dtype(order + p.count_type)
        if pos + ct.itemsize > size:
            raise truncated
        k = int(np.frombuffer(data, ct, 1, pos)[0])
        lengths.append(k)
        fields += [(f"c{i}", ct), (f"p{i}", order + p.type, (max(k, 0),))]
        pos += ct.itemsize + max(k, 0) * np.dtype(p.type).itemsize
    # pos is now the end of the first record; only if all n records of that
    # size fit is the fixed-length read possible.
    if min(lengths) >= 0 and offset + n * (pos - offset) <= size:
        dtype = np.dtype(fields)
        rec = np.frombuffer(data, dtype, n, offset)
        listed = [i for i, p in enumerate(element.props) if p.count_type]
        if all((rec[f"c{i}"] == k).all() for i, k in zip(listed, lengths)):
            end = offset + n * dtype.itemsize
            if want is None:
                return end, empty[1], empty[2]
            k = lengths[listed.index(want)]
            return end, rec[f"p{want}"].astype(np.int64).ravel(), np.full(n, k, dtype=np.int64)
    # Mixed list lengths: walk record by record.
    steps = []
    for i, p in enumerate(element.props):
        if p.count_type is None:
            steps.append((None, np.dtype(p.type).itemsize, None, i))
        else:
            steps.append((order + _STRUCT_CODES[p.count_type], np.dtype(p.count_type).itemsize,
                          np.dtype(order + p.type), i))
    pos, flat, corners = offset, [], []
    for _ in range(n):
        for code, width, item, i in steps:
            if code is None:
                pos += width
                continue
            if pos + width > size:
                raise truncated
            (k,) = struct.unpack_from(code, data, pos)
            pos += width
            if k < 0 or pos + k * item.itemsize > size:
                raise truncated
            if i == want:
                flat.append(np.frombuffer(data, item, k, pos))
                corners.append(k)
            pos += k * item.itemsize
    if pos > size:
        raise truncated
    flat = np.concatenate(flat).astype(np.int64) if flat else np.empty(0, np.int64)
    return pos, flat, np.array(corners, dtype=np.int64)


class _PlyBinarySource:
    """Write-back state of a binary PLY: original bytes and the vertex element's place."""

    def __init__(self, data, header, vertex, xyz, order, vstart, vstop):
        self.data, self.header, self.vertex, self.xyz = data, header, vertex, xyz
        self.order, self.vstart, self.vstop = order, vstart, vstop

    def encode(self, v):
        lines = list(self.header.lines)
        for i, new in _promote_patches(self.header, self.vertex, self.xyz):
            lines[i] = new
        old = np.frombuffer(self.data, _ply_scalar_dtype(self.vertex, self.order), self.vertex.count, self.vstart)
        new = np.empty(self.vertex.count, _ply_scalar_dtype(self.vertex, self.order, promote=self.xyz))
        for name in old.dtype.names:
            new[name] = old[name]
        for axis, i in enumerate(self.xyz):
            new[f"p{i}"] = v[:, axis]
        view = memoryview(self.data)
        # The new records as a buffer, not a copy of them as bytes (written or joined as they are).
        return [b"".join(lines), view[self.header.body : self.vstart], memoryview(new).cast("B"), view[self.vstop :]]


def encode_new(out_path, v, f, colors):
    """Pieces of a new binary little-endian PLY: ``double`` x, y, z, optional uchar RGBA, int triangles."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    props = ["property double x", "property double y", "property double z"]
    if colors is not None:
        names = ["red", "green", "blue", "alpha"]
        fields += [(c, "u1") for c in names]
        props += [f"property uchar {c}" for c in names]
    header = [
        "ply", "format binary_little_endian 1.0", "comment written by meshmark",
        f"element vertex {len(v)}", *props,
        f"element face {len(f)}", "property list uchar int vertex_indices", "end_header",
    ]
    if len(v) >= 2**31:
        raise MeshFileError(out_path, "too many vertices for 32-bit PLY face indices")
    vert = np.empty(len(v), dtype=fields)
    for i, c in enumerate("xyz"):
        vert[c] = v[:, i]
    if colors is not None:
        for i, c in enumerate(names):
            vert[c] = colors[:, i]
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    return ["\n".join(header).encode("ascii") + b"\n", vert.tobytes(), face.tobytes()]
