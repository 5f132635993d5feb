"""Pieces every format shares: the loaded-mesh record and the checks of inputs and outputs.

`MeshData` is what `~meshmark.io.load_mesh` returns; the ``check_*`` functions
validate what callers pass in (vertices, faces, colours) and what parsers
produce, so that every format reports problems with the same messages.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MeshFileError, ParameterError
from .reading import InputError, read_regular

#: Formats by file extension (lower case, without the dot).
FORMATS = ("obj", "ply", "off", "stl", "glb", "gltf")
#: Formats that can hold only float32 coordinates.
FLOAT32_ONLY = ("stl", "glb", "gltf")


@dataclass(eq=False)
class MeshData:
    """A mesh as stored in a file, plus what is needed to write it back.

    Attributes
    ----------
    path : pathlib.Path
        The file it was read from.
    format : str
        One of ``"obj"``, ``"ply"``, ``"off"``, ``"stl"``, ``"glb"``, ``"gltf"``.
    vertices : numpy.ndarray
        ``(n, 3)`` float64, C-contiguous, in the file's own order (OBJ: one row
        per ``v`` line, unreferenced vertices included; STL: a triangle soup,
        three rows per facet).
    faces : numpy.ndarray
        ``(m, 3)`` int64 indices into `vertices`; ``(0, 3)`` for a point cloud.
    triangulated : bool
        True when the file held polygons with more than three corners, which
        were fan-triangulated (``save_mesh`` still writes the original polygons).
    encoding : str
        ``"ascii"``, ``"binary_little_endian"``, ``"binary_big_endian"`` (PLY),
        ``"binary"`` (binary STL, GLB).
    """

    path: Path
    format: str
    vertices: np.ndarray
    faces: np.ndarray
    triangulated: bool = False
    encoding: str = "ascii"
    _source: Any = field(default=None, repr=False)


def float32_rounding_error(vertices) -> float:
    """Largest absolute change of any coordinate when rounded to float32.

    Parameters
    ----------
    vertices : array_like
        ``(n, 3)`` coordinates.

    Returns
    -------
    float
        In model units; ``inf`` when a coordinate is outside the float32 range,
        0.0 for no vertices.

    Examples
    --------
    >>> float32_rounding_error([[0.5, 1.0, -2.0]])
    0.0
    >>> float32_rounding_error([[1e300, 0.0, 0.0]])
    inf
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.size == 0:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        error = np.abs(v.astype(np.float32).astype(np.float64) - v)
    return float(np.max(error))


def one_line(exc):
    """``"TypeName: message"`` of an exception on one line, for embedding in a MeshFileError.

    Examples
    --------
    >>> one_line(ValueError("two\\nlines"))
    'ValueError: two lines'
    """
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text[:200]}"


def format_of(path):
    """The format named by the file extension of `path`.

    Raises
    ------
    MeshFileError
        The extension is missing or not one of `FORMATS`.

    Examples
    --------
    >>> format_of("Bunny.OBJ")
    'obj'
    """
    suffix = Path(path).suffix.lower()
    if suffix[1:] in FORMATS:
        return suffix[1:]
    expected = ", ".join("." + f for f in FORMATS)
    what = f"unknown mesh file extension '{suffix}'" if suffix else "no file extension"
    raise MeshFileError(path, f"{what} (expected one of {expected})")


def read_bytes(path):
    """The whole content of a mesh file; MeshFileError if it is missing, a folder, not a regular
    file (a FIFO or a device is refused at once, `meshmark.io.reading`), unreadable or empty."""
    if Path(path).is_dir():
        raise MeshFileError(path, "is a directory, not a mesh file")
    try:
        data = read_regular(path)
    except InputError as error:
        raise MeshFileError(path, error.problem) from None
    if not data:
        raise MeshFileError(path, "file is empty")
    return data


def sniff(data):
    """The format the content announces (magic bytes or first keyword), or None if unsure.

    Examples
    --------
    >>> sniff(b"ply\\nformat ascii 1.0\\n"), sniff(b"# comment\\nv 0 0 0\\n"), sniff(b"hello")
    ('ply', 'obj', None)
    """
    if data.startswith((b"ply\n", b"ply\r\n")):
        return "ply"
    if data.startswith(b"glTF"):
        return "glb"
    if len(data) >= 84 and len(data) == 84 + 50 * int.from_bytes(data[80:84], "little"):
        return "stl"
    head = data[:4096]
    if b"\0" in head:
        return None
    words = (line.split() for line in head.splitlines())
    first = next((w[0] for w in words if w and not w[0].startswith(b"#")), b"")
    if re.fullmatch(rb"(ST)?C?N?4?n?OFF", first):
        return "off"
    if first.lower() == b"solid" and b"facet" in head:
        return "stl"
    if first in (b"v", b"vt", b"vn", b"f", b"o", b"g", b"mtllib", b"usemtl"):
        return "obj"
    return None


def check_loaded(path, mesh):
    """Refuse a parsed mesh without vertices, with non-finite ones or with out-of-range faces.

    Also makes `mesh.vertices` float64 and `mesh.faces` int64 ``(m, 3)``, both C-contiguous.
    """
    v = mesh.vertices
    if len(v) == 0:
        raise MeshFileError(path, "holds no vertices")
    # Whole-array minimum and maximum first (NaN and infinities reach them): the row by row
    # search only when something is wrong, to name the first bad row.
    if not (np.isfinite(v.min()) and np.isfinite(v.max())):
        finite = np.isfinite(v).all(axis=1)
        i = int(np.argmin(finite))
        raise MeshFileError(path, f"vertex {i} has a non-finite coordinate {v[i].tolist()}")
    f = mesh.faces
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        bad = (f < 0) | (f >= len(v))
        j = int(np.argmax(bad.any(axis=1)))
        k = int(f[j][bad[j]][0])
        raise MeshFileError(path, f"face {j} refers to vertex {k} but the file has only {len(v)} vertices")
    mesh.vertices = np.ascontiguousarray(v, dtype=np.float64)
    mesh.faces = np.ascontiguousarray(f, dtype=np.int64).reshape(-1, 3)


def check_vertices(vertices, n=None):
    """`vertices` as a C-contiguous float64 ``(n, 3)`` copy; ParameterError if not finite or misshapen."""
    try:
        v = np.array(vertices, dtype=np.float64, order="C")
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"vertices must be an (n, 3) array of numbers: {one_line(exc)}") from None
    if v.ndim != 2 or v.shape[1] != 3 or (n is not None and v.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(n, 3)"
        raise ParameterError(f"vertices must have shape {want}, got {v.shape}")
    if not np.isfinite(v).all():
        raise ParameterError("vertices contain NaN or infinite coordinates")
    return v


def check_faces(faces, n):
    """`faces` as int64 ``(m, 3)`` with indices in ``[0, n)``; ParameterError otherwise."""
    f = np.asarray(faces)
    if f.size == 0:
        return np.empty((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ParameterError(f"faces must be an (m, 3) integer array, got shape {f.shape} of {f.dtype}")
    if f.min() < 0 or f.max() >= n:
        raise ParameterError(f"face indices must lie in [0, {n}), got {f.min()}..{f.max()}")
    return np.ascontiguousarray(f, dtype=np.int64)


def check_colors(colors, n):
    """Vertex colours as ``(n, 4)`` uint8 RGBA (alpha 255 when absent), or None; ParameterError if invalid."""
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise ParameterError(f"vertex_colors must have shape ({n}, 3) or ({n}, 4), got {c.shape}")
    if np.issubdtype(c.dtype, np.integer):
        if c.size and (c.min() < 0 or c.max() > 255):
            raise ParameterError("integer vertex_colors must lie in 0..255")
    elif np.issubdtype(c.dtype, np.floating):
        if not np.isfinite(c).all() or (c.size and (c.min() < 0 or c.max() > 1)):
            raise ParameterError("float vertex_colors must lie in [0, 1]")
        c = np.rint(c * 255)
    else:
        raise ParameterError(f"vertex_colors must be integers 0..255 or floats in [0, 1], got {c.dtype}")
    c = c.astype(np.uint8)
    if c.shape[1] == 3:
        c = np.column_stack([c, np.full(n, 255, dtype=np.uint8)])
    return c


def check_float32(out_path, fmt, v, allow):
    """Refuse writing `v` to a float32-only format unless `allow` (and always beyond the float32 range)."""
    error = float32_rounding_error(v)
    if not np.isfinite(error):
        raise MeshFileError(out_path, f"coordinates exceed the float32 range that {fmt.upper()} can hold")
    if not allow:
        raise MeshFileError(
            out_path,
            f"{fmt.upper()} stores only float32 coordinates (rounding moves vertices by up to {error:.3g} "
            "model units and can damage a watermark); write a .ply or .obj file instead, "
            "or allow float32 explicitly (--allow-float32, or allow_float32=True in Python)",
        )


def require_faces(out_path, fmt, f):
    """Refuse a point cloud for formats that store only triangles (STL, GLB)."""
    if len(f) == 0:
        raise MeshFileError(out_path, f"{fmt.upper()} cannot store a mesh without faces; use .ply, .obj or .off")


def fan(flat, counts):
    """Fan-triangulate polygons given as concatenated corner indices; returns (faces, triangulated).

    Examples
    --------
    >>> faces, triangulated = fan(np.array([0, 1, 2, 3]), np.array([4]))
    >>> faces.tolist(), triangulated
    ([[0, 1, 2], [0, 2, 3]], True)
    """
    if counts.size == 0:
        return np.empty((0, 3), dtype=np.int64), False
    if (counts == 3).all():
        return flat.reshape(-1, 3), False
    offset = np.cumsum(counts) - counts
    ntri = counts - 2
    poly = np.repeat(np.arange(counts.size), ntri)
    j = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    base = offset[poly]
    faces = np.stack([flat[base], flat[base + j], flat[base + j + 1]], axis=1)
    return faces, bool((counts > 3).any())


def strips(flat, counts):
    """Triangles of triangle strips given as concatenated vertex indices (one strip per list,
    ``-1`` starting a new one, as PLY ``tristrips`` elements hold them); returns (faces, True).

    Every three consecutive indices of a strip make a triangle, every second one turned over so
    that all keep the strip's orientation; the degenerate ones strips use to turn corners are
    dropped. Linear in the number of indices.

    Examples
    --------
    >>> faces, _ = strips(np.array([0, 1, 2, 3, -1, 4, 5, 6]), np.array([8]))
    >>> faces.tolist()
    [[0, 1, 2], [2, 1, 3], [4, 5, 6]]
    >>> strips(np.array([0, 1, 1, 2]), np.array([4]))[0].tolist()
    []
    """
    flat = np.asarray(flat, dtype=np.int64)
    n = flat.size
    if n < 3:
        return np.empty((0, 3), dtype=np.int64), True
    first = np.zeros(n, dtype=bool)
    first[0] = True
    record_starts = (np.cumsum(counts) - counts)[counts > 0]
    first[record_starts[record_starts < n]] = True
    first[1:] |= flat[:-1] < 0
    segment = np.cumsum(first) - 1
    position = np.arange(n) - np.flatnonzero(first)[segment]
    j = np.arange(n - 2)
    ok = (segment[j] == segment[j + 2]) & (flat[j] >= 0) & (flat[j + 1] >= 0) & (flat[j + 2] >= 0)
    j = j[ok]
    odd = position[j] % 2 == 1
    a, b, c = flat[j], flat[j + 1], flat[j + 2]
    faces = np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=1)
    keep = (a != b) & (b != c) & (a != c)
    return np.ascontiguousarray(faces[keep]), True
