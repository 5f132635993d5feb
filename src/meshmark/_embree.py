"""Embree scenes for ``rays.py``: which triangle each ray meets first.

Two backends, one interface: :func:`scene` gives an object whose ``intersect(origins, directions,
order=None)`` returns the first triangle each float32 ray meets (int64, -1 for none).

* :class:`SharedScene` calls the Embree 4 library that embreex ships, through ctypes. The scene
  reads numpy arrays in place (``rtcSetSharedGeometryBuffer``) where embreex's ``TriangleMesh``
  copies every vertex and face one Python-object index at a time (about 0.75 s for 10^6
  vertices and 1.5 s for 2 * 10^6 faces), and the rays go in packets of 16
  (``rtcIntersect16``), taken in a locality order when one is given so that a packet's rays are
  neighbours and share their way through the tree.
* :class:`EmbreexScene`, embreex's own scene and its one-ray-at-a-time ``run``: the fallback
  when the library is not found or refuses the scene.

Both build the scene alike (the default device, the robust flag, the default build quality, the
same float32 vertices and faces) and set each ray alike (``tnear`` 0, ``tfar`` 1e37, every mask
bit), and give the same triangle for every ray (``tests/test_embree.py``; the 4 * 839,182 rays of
the 10^6 benchmark's simplified and cropped copies all agreed). Only the layouts and values of
Embree 4's public headers are used: the structure-of-arrays packet ``RTCRayHit16`` (the ray's
twelve fields, then the hit's, each 16 four-byte lanes) and the enum values below.
"""
from __future__ import annotations

import ctypes
import glob
import os
import threading

import numpy as np

LANES = 16
# RTCRayHit16 in 4-byte fields of LANES lanes each: the ray's org_x, org_y, org_z, tnear, dir_x,
# dir_y, dir_z, time, tfar, mask, id, flags, then the hit's Ng_x, Ng_y, Ng_z, u, v, primID,
# geomID, instID[levels] and, in builds with instance arrays, instPrimID[levels]. Nothing after
# geomID is read; each packet has room for two instance levels (embreex builds with one).
_ORG, _DIR, _TFAR, _MASK = 0, 4, 8, 9
_PRIM_ID, _GEOM_ID, _INST_ID = 17, 18, 19
_FIELDS = 24
_ALIGN = 64  # packets and their valid masks start on 64-byte boundaries
_BLOCK = 16 * 1024  # rays filled in and cast at a time (a buffer of 1.5 MB)

_SCENE_FLAG_ROBUST = 1 << 2
_GEOMETRY_TYPE_TRIANGLE = 0
_BUFFER_TYPE_INDEX, _BUFFER_TYPE_VERTEX = 0, 1
_FORMAT_UINT3, _FORMAT_FLOAT3 = 0x5003, 0x9003
_INVALID_ID = 0xFFFFFFFF
_FAR = 1e37  # embreex's tfar for rays without a given length

_LOCK = threading.Lock()
_LOADED = {}  # process id: (library, device) or (None, None), made once per process


def library_path():
    """Path of the Embree 4 library embreex ships (the one its modules have loaded), or None."""
    try:
        import embreex
    except ImportError:
        return None
    package = os.path.dirname(os.path.abspath(embreex.__file__))
    site = os.path.dirname(package)
    # Linux wheels (auditwheel) keep it in embreex.libs beside the package, macOS ones
    # (delocate) in .dylibs inside it; a build against a system Embree has none of them.
    for pattern in (os.path.join(site, "embreex.libs", "libembree4*"), os.path.join(package, ".dylibs", "libembree4*"),
                    os.path.join(site, "embreex.libs", "embree4*.dll"), os.path.join(package, "embree4*.dll")):
        found = sorted(glob.glob(pattern))
        if found:
            return found[0]
    return None


def _bind(path):
    library = ctypes.CDLL(path)
    pointer, count = ctypes.c_void_p, ctypes.c_size_t
    for name, result, arguments in (
        ("rtcNewDevice", pointer, [ctypes.c_char_p]),
        ("rtcGetDeviceError", ctypes.c_int, [pointer]),
        ("rtcNewScene", pointer, [pointer]),
        ("rtcSetSceneFlags", None, [pointer, ctypes.c_int]),
        ("rtcNewGeometry", pointer, [pointer, ctypes.c_int]),
        ("rtcSetSharedGeometryBuffer", None,
         [pointer, ctypes.c_int, ctypes.c_uint, ctypes.c_int, pointer, count, count, count]),
        ("rtcCommitGeometry", None, [pointer]),
        ("rtcAttachGeometry", ctypes.c_uint, [pointer, pointer]),
        ("rtcReleaseGeometry", None, [pointer]),
        ("rtcCommitScene", None, [pointer]),
        ("rtcReleaseScene", None, [pointer]),
        ("rtcIntersect16", None, [pointer, pointer, pointer, pointer]),
    ):
        function = getattr(library, name)
        function.restype, function.argtypes = result, arguments
    return library


def _library():
    """(library, device), made once per process; (None, None) when there is no usable library.
    A forked child makes its own device: its parent's thread pool did not come with it."""
    with _LOCK:
        if os.getpid() not in _LOADED:
            library = device = None
            path = library_path()
            if path is not None:
                try:
                    library = _bind(path)
                    device = library.rtcNewDevice(None)  # embreex's: the default configuration
                except (OSError, AttributeError):
                    library = None
            _LOADED[os.getpid()] = (library, device) if library is not None and device else (None, None)
        return _LOADED[os.getpid()]


def _aligned(shape, dtype):
    """A zeroed C-contiguous array whose data starts on an :data:`_ALIGN`-byte boundary."""
    dtype = np.dtype(dtype)
    size = int(np.prod(shape)) * dtype.itemsize
    raw = np.zeros(size + _ALIGN, dtype=np.uint8)
    start = -raw.ctypes.data % _ALIGN
    return raw[start : start + size].view(dtype).reshape(shape)


class SharedScene:
    """A committed robust triangle scene over the caller's float32 vertices (n, 3) and faces (m, 3),
    read in place by Embree 4 through ctypes."""

    def __init__(self, library, device, vertices, faces):
        self._library = library
        self._scene = None
        # Embree reads each vertex with one 16-byte load: four floats a vertex, the last unused.
        self._vertices = np.zeros((len(vertices), 4), dtype=np.float32)
        self._vertices[:, :3] = vertices
        self._faces = np.array(faces, dtype=np.uint32, order="C")  # a copy of its own: the scene reads it
        scene = library.rtcNewScene(device)
        if not scene:
            raise RuntimeError("embree made no scene")
        self._scene = scene
        library.rtcSetSceneFlags(scene, _SCENE_FLAG_ROBUST)
        geometry = library.rtcNewGeometry(device, _GEOMETRY_TYPE_TRIANGLE)
        if not geometry:
            raise RuntimeError("embree made no geometry")
        try:
            library.rtcSetSharedGeometryBuffer(geometry, _BUFFER_TYPE_VERTEX, 0, _FORMAT_FLOAT3,
                                               self._vertices.ctypes.data, 0, 16, len(self._vertices))
            library.rtcSetSharedGeometryBuffer(geometry, _BUFFER_TYPE_INDEX, 0, _FORMAT_UINT3,
                                               self._faces.ctypes.data, 0, 12, len(self._faces))
            library.rtcCommitGeometry(geometry)
            library.rtcAttachGeometry(scene, geometry)
        finally:
            library.rtcReleaseGeometry(geometry)  # the scene keeps its own reference
        library.rtcCommitScene(scene)
        if library.rtcGetDeviceError(device) != 0:
            raise RuntimeError("embree refused the scene")

    def __del__(self):
        if getattr(self, "_scene", None):
            self._library.rtcReleaseScene(self._scene)
            self._scene = None

    def intersect(self, origins, directions, order=None, threads=1):
        """First triangle each ray meets (int64, -1: none), for float32 ``origins`` and
        ``directions`` (k, 3). ``order``, a permutation of the rays, is the order they are
        packed in (neighbours together: faster); ``threads`` share the blocks of packets (each
        call releases the GIL)."""
        k = len(origins)
        if order is not None:
            origins, directions = origins[order], directions[order]
        found = np.empty(k, dtype=np.int64)
        blocks = [(start, min(k, start + _BLOCK)) for start in range(0, k, _BLOCK)]

        def cast(share):
            # One block's packets at a time, in a buffer of this thread's own that stays in cache.
            fields = _aligned((_BLOCK // LANES, _FIELDS, LANES), np.float32)
            valid = _aligned((_BLOCK // LANES, LANES), np.int32)
            words = fields.view(np.uint32)
            lane = np.empty(_BLOCK, dtype=np.float32)
            intersect, scene = self._library.rtcIntersect16, self._scene
            base, valid_base = fields.ctypes.data, valid.ctypes.data
            step, valid_step = _FIELDS * LANES * 4, LANES * 4
            for start, stop in share:
                size = stop - start
                packets = -(-size // LANES)
                for first, values in ((_ORG, origins), (_DIR, directions)):
                    for axis in range(3):
                        lane[:size] = values[start:stop, axis]
                        lane[size:] = 0.0
                        fields[:, first + axis] = lane.reshape(-1, LANES)
                fields[:, _TFAR] = _FAR  # tnear and time stay 0, like embreex's
                words[:, [_MASK, _PRIM_ID, _GEOM_ID, _INST_ID]] = _INVALID_ID  # the mask: every bit
                valid.fill(0)
                valid.reshape(-1)[:size] = -1  # a last packet's spare lanes stay off
                for p in range(packets):
                    intersect(valid_base + p * valid_step, scene, base + p * step, None)
                found[start:stop] = words[:, _PRIM_ID].reshape(-1)[:size]
        shares = [blocks[i::max(1, threads)] for i in range(max(1, min(threads, len(blocks))))]
        workers = [threading.Thread(target=cast, args=(share,)) for share in shares[1:]]
        for worker in workers:
            worker.start()
        cast(shares[0] if shares else [])
        for worker in workers:
            worker.join()
        found[found == _INVALID_ID] = -1
        if order is None:
            return found
        result = np.empty(k, dtype=np.int64)
        result[order] = found
        return result


class EmbreexScene:
    """embreex's robust scene of the float32 vertices and faces (it copies them), cast one ray
    at a time."""

    def __init__(self, vertices, faces):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcore_scene.EmbreeScene(robust=True)
        TriangleMesh(self._scene, vertices, np.asarray(faces, dtype=np.int32))

    def intersect(self, origins, directions, order=None, threads=1):
        """As :meth:`SharedScene.intersect` (``order`` and ``threads`` unused)."""
        result = self._scene.run(origins, directions, query="INTERSECT", output=1)
        return result["primID"].astype(np.int64)


def scene(vertices, faces, shared=True):
    """A scene of float32 ``vertices`` (n, 3) and ``faces`` (m, 3): a :class:`SharedScene`
    when the Embree library can be used (and ``shared``), else an :class:`EmbreexScene`."""
    vertices = np.asarray(vertices, dtype=np.float32)
    if shared and len(faces) < 2**32 and len(vertices) < 2**32:
        library, device = _library()
        if library is not None:
            try:
                return SharedScene(library, device, vertices, faces)
            except RuntimeError:
                pass
    return EmbreexScene(vertices, faces)
