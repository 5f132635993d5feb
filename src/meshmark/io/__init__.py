"""Mesh file input and output that changes nothing but vertex positions.

`load_mesh` reads OBJ, PLY (ASCII and binary, either byte order), OFF, STL
(ASCII and binary) and GLB files, keeping the file's own vertex order and
count. `save_mesh` writes a copy of a loaded file in which only the vertex
positions differ, and `write_mesh` writes a new mesh (attack outputs,
vertex-coloured tamper maps).

Layout
------
One module per format (`obj`, `ply`, `off`, `stl`, `glb`), each with
``load(path, data)`` and ``encode_new(out_path, v, f, colors)``; `text` holds
the tokeniser and byte splicing shared by the text formats, `via_trimesh` the
trimesh reader/writer behind ASCII STL and GLB, `common` the `MeshData`
record and the checks, and `atomic` the single writer every output file of
meshmark goes through.

Precision
---------
Watermarks move vertices by about 1e-4 of the bounding-box diagonal, and
detection compares coordinates exactly, so coordinates are always written with
full float64 precision: text formats use the shortest round-trip ``repr`` of
each float (reading it back gives the same bits), PLY declares ``double``
x, y, z. STL and GLB can only hold float32; writing them is refused unless the
caller passes ``allow_float32=True`` (see `float32_rounding_error`).

Parsing
-------
OBJ, PLY and OFF are parsed here (not by trimesh) so that the byte range of
every coordinate is known and can be replaced on save. Text is tokenised with
numpy over the whole file and numbers are converted with ``np.fromstring``
(a correctly rounded ``strtod``), so multi-million-vertex files load in
seconds. ASCII STL and GLB go through trimesh.

Every problem with a file raises `~meshmark.errors.MeshFileError` with a
one-line message naming the file; counts in headers are checked against the
file size before anything is allocated. Bytes that are not UTF-8 are fine in
comments and names (they are kept verbatim) but not in numbers.

Not supported (a clear MeshFileError): OBJ line continuations (a backslash
at the end of a line), binary, 4D and nD OFF, PLY vertex elements with list
properties.

Examples
--------
>>> import pathlib, tempfile
>>> import numpy as np
>>> scratch = tempfile.TemporaryDirectory()
>>> path = write_mesh(pathlib.Path(scratch.name) / "t.obj", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
>>> mesh = load_mesh(path)
>>> moved = save_mesh(mesh, mesh.vertices + 0.1, path.with_name("moved.obj"))
>>> bool((load_mesh(moved).vertices == mesh.vertices + 0.1).all())
True
>>> scratch.cleanup()
"""
from __future__ import annotations

from pathlib import Path

from ..errors import MeshFileError
from . import atomic, glb, gltf, obj, off, ply, stl
from .common import (
    FLOAT32_ONLY,
    FORMATS,
    MeshData,
    check_colors,
    check_faces,
    check_float32,
    check_loaded,
    check_vertices,
    float32_rounding_error,
    format_of,
    one_line,
    read_bytes,
    sniff,
)

__all__ = ["MeshData", "load_mesh", "save_mesh", "write_mesh", "encode_mesh", "encode_new", "float32_rounding_error",
           "FORMATS"]

#: The module reading and writing each format.
_FORMAT_MODULES = {"obj": obj, "ply": ply, "off": off, "stl": stl, "glb": glb, "gltf": gltf}


def load_mesh(path) -> MeshData:
    """Read a mesh file, keeping its vertex order and count.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.obj``, ``.ply``, ``.off``, ``.stl`` or ``.glb`` file (the
        extension decides the parser).

    Returns
    -------
    MeshData

    Raises
    ------
    MeshFileError
        The file is missing, unreadable, empty, truncated, of another format
        than its extension says, holds non-finite coordinates or face indices
        out of range, or cannot be parsed for any other reason. Zero-area
        faces, duplicate vertices and non-manifold meshes are accepted.
    """
    fmt = format_of(path)
    data = read_bytes(path)
    guess = sniff(data)
    if guess is not None and guess != fmt:
        raise MeshFileError(path, f"content looks like {guess.upper()}, not {fmt.upper()} (wrong file extension?)")
    try:
        mesh = _FORMAT_MODULES[fmt].load(path, data)
    except MeshFileError:
        raise
    except MemoryError:
        raise MeshFileError(path, "not enough memory to load this mesh") from None
    except Exception as exc:  # a parser bug must still not escape as a traceback
        raise MeshFileError(path, f"unexpected error while reading {fmt.upper()}: {one_line(exc)}") from exc
    check_loaded(path, mesh)
    return mesh


def save_mesh(mesh: MeshData, vertices, out_path, *, force=False, allow_float32=False, check=None):
    """Write a copy of a loaded mesh file in which only the vertex positions change.

    When `out_path` has the same format as the input, everything else is kept:

    * OBJ: every line other than ``v`` lines byte for byte (faces, ``vt``,
      ``vn``, groups, ``mtllib``/``usemtl``, comments, line endings, order);
      on ``v`` lines only the three coordinates are replaced, so vertex colours
      or ``w`` after them survive.
    * PLY: the same elements, properties, comments and encoding (ASCII,
      binary little or big endian). The x, y, z properties are declared
      ``double``: a ``float`` (or integer) x, y, z is promoted in the header
      and, for binary files, in the data, so each vertex record grows by 12
      bytes. Every other property keeps its type and bytes.
    * OFF: only the three coordinates of each vertex line change (colours,
      normals, comments, faces are kept).
    * STL (binary): the 80-byte header and per-facet attribute bytes are kept,
      facet normals are recomputed. ASCII STL and GLB are re-exported by
      trimesh from what it loaded (a GLB scene becomes one mesh; UVs and
      materials that trimesh read are kept).

    Coordinates are written with full float64 precision (shortest round-trip
    text), so loading the result gives bit-identical `vertices`. In text
    files a coordinate whose value is bit-identical to the one read keeps its
    original text, so saving unchanged vertices reproduces the file.

    When the output extension names another format, a new file is written with
    `write_mesh` from the vertices and (triangulated) faces only; all other
    attributes (normals, colours, UVs, groups) are dropped.

    Parameters
    ----------
    mesh : MeshData
        As returned by `load_mesh`.
    vertices : array_like
        ``(n, 3)`` new positions, same ``n`` as ``mesh.vertices``, finite.
    out_path : str or os.PathLike
        Output file; its extension decides the format.
    force : bool
        Overwrite an existing output file (never the input file).
    allow_float32 : bool
        Accept rounding coordinates to float32 for STL and GLB output.
    check : callable, optional
        Called with the `MeshData` parsed back from the bytes about to be written, before
        anything is written; an exception it raises leaves no file (`meshmark.embed` reads its
        own watermark back this way).

    Returns
    -------
    pathlib.Path
        The written file.

    Raises
    ------
    MeshFileError
        The output is the input file, exists without `force`, needs float32
        without `allow_float32`, or cannot be written. Nothing is left behind
        on failure: the file is written to a temporary file in the same folder
        and renamed into place (`meshmark.io.atomic`).
    ParameterError
        `vertices` has the wrong shape or non-finite values.
    """
    v = check_vertices(vertices, len(mesh.vertices))
    format_of(out_path)
    atomic.check_target(out_path, force=force, source=mesh.path)
    _write(out_path, encode_mesh(mesh, v, out_path, allow_float32=allow_float32, check=check), replace=force)
    return Path(out_path)


def encode_mesh(mesh: MeshData, vertices, out_path, *, allow_float32=False, check=None):
    """The pieces of bytes `save_mesh` would write, without writing them: for callers that
    publish the mesh together with other files (`meshmark.io.atomic.Transaction`).

    Raises
    ------
    MeshFileError, ParameterError
        As `save_mesh` (but existing outputs are not looked at).
    """
    v = check_vertices(vertices, len(mesh.vertices))
    fmt = format_of(out_path)
    if fmt in FLOAT32_ONLY:
        check_float32(out_path, fmt, v, allow_float32)
    if fmt == mesh.format and mesh._source is not None:
        try:
            pieces = mesh._source.encode(v)
        except Exception as exc:
            raise MeshFileError(out_path, f"cannot encode {fmt.upper()}: {one_line(exc)}") from exc
    else:
        pieces = _FORMAT_MODULES[fmt].encode_new(out_path, v, mesh.faces, None)
    del v  # the checked copy of the vertices is encoded: not held through the check
    return _checked(out_path, fmt, pieces, check)


def write_mesh(out_path, vertices, faces, *, vertex_colors=None, force=False, allow_float32=False, check=None):
    """Write a new mesh file with full-precision coordinates.

    Formats by extension:

    * ``.ply``: binary little endian, ``double`` x, y, z, optional ``uchar``
      red, green, blue, alpha, and ``list uchar int vertex_indices`` faces
      (opens in MeshLab and Blender).
    * ``.obj``: ``v x y z [r g b]`` (colours as 0..1 floats) and 1-based ``f``.
    * ``.off``: ``OFF`` or, with colours, ``COFF`` with 0..255 colours.
    * ``.stl`` / ``.glb``: float32 only, refused unless `allow_float32`; they
      need faces. STL stores a triangle soup (shared vertices and colours are
      lost); GLB keeps vertex colours.

    Parameters
    ----------
    out_path : str or os.PathLike
    vertices : array_like
        ``(n, 3)`` finite floats.
    faces : array_like
        ``(m, 3)`` integer indices in ``[0, n)``; may be empty (a point cloud).
    vertex_colors : array_like, optional
        ``(n, 3)`` or ``(n, 4)``: integers 0..255 or floats in [0, 1]. Alpha
        defaults to 255.
    force : bool
        Overwrite an existing file.
    allow_float32 : bool
        Accept float32 rounding for STL and GLB.
    check : callable, optional
        As for `save_mesh`: sees the mesh as it will read back, before anything is written.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    pieces = encode_new(out_path, vertices, faces, vertex_colors=vertex_colors, allow_float32=allow_float32,
                        check=check, before=lambda: atomic.check_target(out_path, force=force))
    _write(out_path, pieces, replace=force)
    return Path(out_path)


def encode_new(out_path, vertices, faces, *, vertex_colors=None, allow_float32=False, check=None, before=None):
    """The pieces of bytes `write_mesh` would write, without writing them (see `encode_mesh`);
    `before` is called once the arguments are valid, before the encoding."""
    v = check_vertices(vertices)
    f = check_faces(faces, len(v))
    colors = check_colors(vertex_colors, len(v))
    fmt = format_of(out_path)
    if before is not None:
        before()
    if fmt in FLOAT32_ONLY:
        check_float32(out_path, fmt, v, allow_float32)
    pieces = _FORMAT_MODULES[fmt].encode_new(out_path, v, f, colors)
    del v, f, colors  # encoded: the checked copies are not held through the check
    return _checked(out_path, fmt, pieces, check)


def _checked(out_path, fmt, pieces, check):
    """The pieces of a file, after ``check`` has seen the mesh they parse back into."""
    if check is None:
        return pieces
    data = b"".join(pieces)  # from the pieces' buffers: no copy of each first
    # Emptied, not only unnamed here: the caller's name for the list would keep its buffers (the
    # new vertex records, views of the input file's bytes) alive through the check.
    if isinstance(pieces, list):
        pieces.clear()
    mesh = _FORMAT_MODULES[fmt].load(out_path, data)
    check_loaded(out_path, mesh)
    check(mesh)
    return [data]


def _write(out_path, pieces, replace=True):
    """`atomic.write_atomic` (exclusive unless `replace`: of two writers without ``--force``
    one fails), with the failure as a one-line MeshFileError naming the file."""
    try:
        atomic.write_atomic(out_path, pieces, replace=replace)
    except OSError as exc:
        raise MeshFileError(out_path, f"cannot write: {exc.strerror or exc}") from None
