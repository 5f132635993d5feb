"""Attacks on triangle meshes, registered by name.

These are the attacks of the 3D mesh watermarking benchmark (Wang, Lavoue, Denis and Baskurt
2010) and of the paper. The CLI and the benchmark look them up by name in :data:`ATTACKS` (a
:class:`meshmark.registry.Registry`). They never branch on the name, so a new attack only needs
:func:`register`, or, from another package, an entry in the ``meshmark.attacks`` entry point
group naming an attack function or an :class:`Attack`::

    [project.entry-points."meshmark.attacks"]
    twist = "mypackage.attacks:twist"

Every attack is a plain function on arrays::

    f(vertices (n, 3) float64, faces (m, 3) int64, *, rng: numpy.random.Generator, **params)
        -> (vertices, faces)

It returns new float64 / int64 arrays and never changes its inputs. Attacks are chained with
a spec string, e.g. ``"simplify:ratio=0.5+noise:amplitude=0.003"`` (see :func:`parse`), and
run with :func:`apply`. The same seed always gives the same result.

Which attacks use pymeshlab: ``subdivide`` with ``method="loop"``, ``simplify`` (quadric edge
collapse), ``remesh`` (isotropic explicit remeshing), ``poisson`` and the ``meshlab_*`` smoothers
(Laplacian, Taubin, two-step, HC Laplacian, scale-dependent and surface-preserving Laplacian,
depth smoothing). All the others are implemented here with numpy / scipy, including midpoint and
sqrt(3) subdivision.
"""
from __future__ import annotations

import inspect
import math
import re
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pymeshlab
import scipy.spatial

from .errors import MeshmarkError, ParameterError
from .geometry import corners, cross, vertex_normals
from .registry import Registry
from .smoothing import umbrella

__all__ = ["ATTACKS", "Attack", "register", "get", "apply", "parse"]


@dataclass(frozen=True)
class Attack:
    """A registered attack.

    Attributes
    ----------
    name : str
        Registry name, used in spec strings.
    function : callable
        ``function(vertices, faces, *, rng, **params) -> (vertices, faces)``.
    params : dict
        Parameter defaults. The first key is the *main* parameter, the one a bare value
        sets in a spec (``"noise:0.003"`` sets ``amplitude``).
    summary : str
        One-line description (the first line of the function's docstring).
    """

    name: str
    function: Callable
    params: dict = field(default_factory=dict)
    summary: str = ""

    @property
    def main(self):
        """Name of the main parameter, or None when the attack takes no parameters."""
        return next(iter(self.params), None)

    def check_params(self, params):
        """Raise ParameterError if ``params`` has a key this attack does not take."""
        unknown = sorted(set(params) - set(self.params))
        if unknown:
            valid = ", ".join(self.params) or "none"
            raise ParameterError(
                f"{self.name}: unknown parameter {', '.join(unknown)}; valid parameters: {valid}"
            )

    def __call__(self, vertices, faces, *, rng=0, **params):
        """Run the attack; ``rng`` is a Generator or a seed. Missing params take the defaults."""
        self.check_params(params)
        try:
            return self.function(
                vertices, faces, rng=np.random.default_rng(rng), **{**self.params, **params}
            )
        except ParameterError as error:
            # Name the attack, so a failing step in a long chain is easy to find.
            message = str(error)
            if not message.startswith(f"{self.name}:"):
                message = f"{self.name}: {message}"
            raise ParameterError(message) from None


def _attack(name, function, defaults):
    summary = (function.__doc__ or "").strip().partition("\n")[0]
    return Attack(name, function, dict(defaults), summary)


# Functions that went through register(), so that an entry point naming one keeps the declared
# defaults (and their order: the first is the main parameter) rather than re-reading them.
_REGISTERED: dict[Callable, Attack] = {}


def _as_attack(name, entry):
    """The :class:`Attack` stored for ``entry`` registered as ``name`` (the registry's ``make``).

    Parameters
    ----------
    name : str
        Registry name.
    entry : Attack or callable
        An :class:`Attack` (renamed to ``name`` if need be), or an attack function, as an entry
        point may give. A function decorated with :func:`register` keeps the declared defaults;
        for any other, its keyword-only parameters with a default (other than ``rng``) are the
        attack's parameters, the first being the main one.

    Raises
    ------
    TypeError
        When ``entry`` is neither, or a function that takes no ``rng`` keyword.
    """
    if callable(entry) and not isinstance(entry, Attack):  # an Attack is unhashable (its params dict)
        entry = _REGISTERED.get(entry, entry)
    if isinstance(entry, Attack):
        return entry if entry.name == name else Attack(name, entry.function, dict(entry.params), entry.summary)
    if not callable(entry):
        raise TypeError(f"attack {name!r} must be an Attack or an attack function, got {entry!r}")
    parameters = inspect.signature(entry).parameters.values()
    if not any(p.name == "rng" or p.kind is p.VAR_KEYWORD for p in parameters):
        raise TypeError(f"attack {name!r}: {entry!r} takes no rng keyword (see meshmark.attacks)")
    defaults = {p.name: p.default for p in parameters
                if p.kind is p.KEYWORD_ONLY and p.default is not p.empty and p.name != "rng"}
    return _attack(name, entry, defaults)


#: Every attack, by name: the built-ins below and those of the ``meshmark.attacks`` entry points.
ATTACKS = Registry("attack", entry_points="meshmark.attacks", make=_as_attack)


def register(name, **defaults):
    """Decorator that registers an attack function under ``name`` with parameter defaults.

    The first default is the main parameter (see :class:`Attack`). The defaults also
    become the function's keyword defaults, so a direct call such as
    ``noise(v, f, rng=rng)`` behaves like the registered one.
    """

    def decorator(function):
        missing = set(defaults) - set(inspect.signature(function).parameters)
        if missing:  # a typo in a default would otherwise only show when the attack is called
            raise TypeError(f"{function.__name__} has no parameter {', '.join(sorted(missing))}")
        function.__kwdefaults__ = {**(function.__kwdefaults__ or {}), **defaults}
        attack = _attack(name, function, defaults)
        _REGISTERED[function] = attack
        ATTACKS.add(name, attack)
        return function

    return decorator


def get(name):
    """Return the registered :class:`Attack` called ``name``.

    Raises
    ------
    ParameterError
        When no attack has that name; the message lists the known names.
    """
    return ATTACKS.get(name)


# Split a chain at '+' only when a name follows, so '1e+3' stays one number.
_STEP_SPLIT = re.compile(r"\+(?=\s*[A-Za-z_])")


def _parse_value(text):
    """Convert one spec token to int, float, bool, None or (otherwise) str."""
    text = text.strip()
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def parse(spec):
    """Parse an attack chain into ``[(name, params), ...]``.

    Grammar: steps are joined by ``+``; a step is ``name`` or ``name:args``; ``args`` are
    comma-separated ``key=value`` pairs. A bare first value sets the attack's main parameter
    (``"smooth:10"`` is ``smooth:iterations=10``). Further bare values extend the previous
    value into a list, for vectors: ``"similarity:axis=0,0,1,angle=30"``. Values become
    int, float, bool (``true``/``false``), None (``none``) or str.

    Only the given parameters are returned, not the defaults.

    Examples
    --------
    >>> parse("simplify:ratio=0.5+noise:0.003")
    [('simplify', {'ratio': 0.5}), ('noise', {'amplitude': 0.003})]

    Raises
    ------
    ParameterError
        For an empty step, an unknown attack or parameter, or a repeated parameter.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ParameterError(f"attack spec must be a non-empty string like 'noise:0.001', got {spec!r}")
    steps = []
    for step in _STEP_SPLIT.split(spec.strip()):
        name, _, args = step.strip().partition(":")
        attack = get(name.strip())
        params, key = {}, None
        for token in (args.split(",") if args.strip() else []):
            if "=" in token:
                key, _, value = token.partition("=")
                key = key.strip()
                if key in params:
                    raise ParameterError(f"{attack.name}: parameter {key} is given twice in {step!r}")
                attack.check_params({key: None})
                params[key] = _parse_value(value)
            elif key is None:
                if attack.main is None:
                    raise ParameterError(f"{attack.name} takes no parameters, got {token.strip()!r}")
                key = attack.main
                params[key] = _parse_value(token)
            else:
                # A bare value after key=value: one more element of that key's vector.
                previous = params[key]
                params[key] = (previous if isinstance(previous, list) else [previous]) + [_parse_value(token)]
        steps.append((attack.name, params))
    return steps


def apply(spec, vertices, faces, *, seed=0):
    """Apply an attack chain and return the attacked ``(vertices, faces)``.

    Parameters
    ----------
    spec : str or sequence of (str, dict)
        A spec string for :func:`parse`, or already parsed steps.
    vertices : (n, 3) array_like
        Vertex positions; not modified.
    faces : (m, 3) array_like of int
        Triangles as vertex indices; not modified.
    seed : int, optional
        Seed of the random choices. Each step gets its own independent stream, so the
        randomness of one step does not depend on the steps before it.

    Returns
    -------
    vertices : (n', 3) ndarray of float64
    faces : (m', 3) ndarray of int64
    """
    steps = parse(spec) if isinstance(spec, str) else [(name, dict(params)) for name, params in spec]
    vertices, faces = _mesh(vertices, faces)
    streams = np.random.SeedSequence(seed).spawn(len(steps))
    for (name, params), stream in zip(steps, streams):
        vertices, faces = get(name)(vertices, faces, rng=np.random.default_rng(stream), **params)
    return vertices, faces


# ---------------------------------------------------------------------------------------------
# Helpers


def _mesh(vertices, faces):
    """Validate a mesh and return float64 / int64 copies, so callers may write to them."""
    vertices = np.array(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ParameterError(f"vertices must have shape (n, 3), got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise ParameterError("vertices must be finite (no NaN or inf)")
    if faces.size == 0:
        faces = faces.reshape(0, 3)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ParameterError(f"faces must be integers of shape (m, 3), got {faces.dtype} {faces.shape}")
    faces = faces.astype(np.int64)  # a copy
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ParameterError(f"face indices must be in [0, {len(vertices) - 1}]")
    return vertices, faces


def _check_range(name, value, low, high, *, integer=False, low_open=False):
    """Return ``value`` as a number after checking ``low <= value <= high`` (``<`` if low_open)."""
    kind = "an integer" if integer else "a number"
    interval = f"{'(' if low_open else '['}{low}, {high}]"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ParameterError(f"{name} must be {kind} in {interval}, got {value!r}")
    if integer and value != int(value):
        raise ParameterError(f"{name} must be an integer in {interval}, got {value!r}")
    if not (low < value if low_open else low <= value) or not value <= high:
        raise ParameterError(f"{name} must be in {interval}, got {value!r}")
    return int(value) if integer else float(value)


def _check_choice(name, value, choices):
    if value not in choices:
        raise ParameterError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def _check_bool(name, value):
    if not isinstance(value, (bool, np.bool_)):
        raise ParameterError(f"{name} must be true or false, got {value!r}")
    return bool(value)


def _check_vector(name, value):
    """Return ``value`` as a finite 3-vector, or None when it is None."""
    if value is None:
        return None
    try:
        vector = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be 3 numbers, got {value!r}") from None
    if not np.all(np.isfinite(vector)):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return vector


def _unit(name, value):
    vector = _check_vector(name, value)
    length = np.linalg.norm(vector)
    if length == 0:
        raise ParameterError(f"{name} must be a non-zero vector")
    return vector / length


def _random_unit(rng):
    # Normalised Gaussian vectors are uniform on the sphere.
    vector = rng.normal(size=3)
    return vector / np.linalg.norm(vector)


def _diagonal(vertices):
    return float(np.linalg.norm(np.ptp(vertices, axis=0))) if len(vertices) else 0.0


def _edges(faces, n):
    """Undirected edges of a mesh with ``n`` vertices.

    Returns
    -------
    edges : (e, 2) ndarray
        Each edge once, smaller index first.
    edge_of : (3m,) ndarray
        Edge of each half-edge; half-edge ``3 * face + k`` goes from corner k to corner k+1.
    counts : (e,) ndarray
        Number of half-edges (faces) on each edge.
    """
    half_edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    # One int64 key per edge: 1-D unique is far faster than unique(axis=0).
    base = max(n, 1)
    keys, edge_of, counts = np.unique(
        half_edges[:, 0] * base + half_edges[:, 1], return_inverse=True, return_counts=True
    )
    return np.stack(np.divmod(keys, base), axis=1), edge_of, counts


def _meshlab(vertices, faces, filter_name, **arguments):
    """Run one pymeshlab filter (or each of a list of them in turn) on the mesh and read the
    result back as float64 / int64."""
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
    # A list of filter names runs each in turn with the same arguments (a filter without a
    # step count, run several times).
    for name in [filter_name] if isinstance(filter_name, str) else filter_name:
        try:
            getattr(meshset, name)(**arguments)
        except pymeshlab.PyMeshLabException as error:
            detail = " ".join(str(error).split())  # MeshLab's messages span lines; ours are one line
            raise MeshmarkError(f"pymeshlab {name} failed: {detail}") from None
    result = meshset.current_mesh()
    return (
        np.ascontiguousarray(result.vertex_matrix(), dtype=np.float64),
        np.ascontiguousarray(result.face_matrix(), dtype=np.int64),
    )


def _keep_vertices(vertices, faces, keep):
    """Drop faces touching a vertex not in ``keep``, then drop unreferenced vertices and re-index."""
    faces = faces[keep[faces].all(axis=1)]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces] = True
    new_index = np.cumsum(used) - 1  # order-preserving re-indexing
    return vertices[used], new_index[faces]


# ---------------------------------------------------------------------------------------------
# Attacks


@register("noise", amplitude=0.001, distribution="uniform", relative_to="mean")
def noise(vertices, faces, *, rng, amplitude, distribution, relative_to):
    """Add random noise to every vertex coordinate.

    Parameters
    ----------
    amplitude : float, default 0.001
        Noise amplitude, in [0, 1], as a fraction of a reference distance ``r``. Uniform
        noise is drawn from ``[-amplitude * r, amplitude * r]`` independently per coordinate;
        Gaussian noise has standard deviation ``amplitude * r``.
    distribution : {"uniform", "gaussian"}, default "uniform"
    relative_to : {"mean", "max"}, default "mean"
        ``r`` is the mean distance of the vertices to their centroid (the benchmark's
        convention), or the largest distance (the paper's convention).
    """
    vertices, faces = _mesh(vertices, faces)
    amplitude = _check_range("amplitude", amplitude, 0, 1)
    distribution = _check_choice("distribution", distribution, ("uniform", "gaussian"))
    relative_to = _check_choice("relative_to", relative_to, ("mean", "max"))
    if len(vertices) == 0:
        return vertices, faces
    distances = np.linalg.norm(vertices - vertices.mean(axis=0), axis=1)
    scale = amplitude * (distances.mean() if relative_to == "mean" else distances.max())
    if distribution == "uniform":
        offsets = rng.uniform(-scale, scale, size=vertices.shape)
    else:
        offsets = rng.normal(0.0, scale, size=vertices.shape)
    return vertices + offsets, faces


@register("smooth", iterations=10, lam=0.03)
def smooth(vertices, faces, *, rng, iterations, lam):
    """Laplacian smoothing with the umbrella operator (uniform weights).

    Each iteration moves every vertex towards the mean of its neighbours:
    ``v <- v + lam * (mean(neighbours) - v)``.

    Parameters
    ----------
    iterations : int, default 10
        Number of iterations, in [0, 10000]. The benchmark uses 10, 30 and 50.
    lam : float, default 0.03
        Step factor lambda, in (0, 1].
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 0, 10000, integer=True)
    lam = _check_range("lam", lam, 0, 1, low_open=True)
    walk = umbrella(len(vertices), faces)
    for _ in range(iterations):
        vertices = vertices + lam * (walk @ vertices - vertices)
    return vertices, faces


@register("taubin", iterations=10, lam=0.5, mu=-0.53)
def taubin(vertices, faces, *, rng, iterations, lam, mu):
    """Taubin lambda|mu smoothing: a shrinking step ``lam`` then an inflating step ``mu``.

    Parameters
    ----------
    iterations : int, default 10
        Number of lambda|mu pairs, in [0, 10000].
    lam : float, default 0.5
        Positive step, in (0, 1].
    mu : float, default -0.53
        Negative step, in [-1, 0); ``|mu| > lam`` keeps the volume from shrinking.
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 0, 10000, integer=True)
    lam = _check_range("lam", lam, 0, 1, low_open=True)
    mu = _check_range("mu", mu, -1, 0)
    if mu == 0:
        raise ParameterError("mu must be in [-1, 0), got 0")
    walk = umbrella(len(vertices), faces)
    for _ in range(iterations):
        vertices = vertices + lam * (walk @ vertices - vertices)
        vertices = vertices + mu * (walk @ vertices - vertices)
    return vertices, faces


@register("bilateral", iterations=3, radius=1.0, sigma_s=None)
def bilateral(vertices, faces, *, rng, iterations, radius, sigma_s):
    """Bilateral mesh denoising (Fleishman, Drori and Cohen-Or 2003): feature-preserving.

    Each iteration moves every vertex ``v`` along its area-weighted normal ``n`` by the
    weighted mean of its neighbours' heights ``h = n . (q - v)`` over the points ``q`` within
    ``2 sigma_c`` of it, with weights ``exp(-t^2 / 2 sigma_c^2) exp(-h^2 / 2 sigma_s^2)``
    (``t = |q - v|``): near neighbours count most, and so do those on the vertex's side of a
    sharp edge, whose heights are small.

    Parameters
    ----------
    iterations : int, default 3
        Number of iterations, in [0, 100].
    radius : float, default 1.0
        ``sigma_c`` as a multiple of the mesh's mean edge length, in (0, 10].
    sigma_s : float or None, default None
        The height scale as a fraction of the bounding-box diagonal, in (0, 1]; None takes the
        median over the vertices of the heights' standard deviation in their neighbourhood (the
        paper takes it from a neighbourhood the user picks on a smooth part; most are smooth).
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 0, 100, integer=True)
    radius = _check_range("radius", radius, 0, 10, low_open=True)
    if sigma_s is not None:
        sigma_s = _check_range("sigma_s", sigma_s, 0, 1, low_open=True) * _diagonal(vertices)
    if len(faces) == 0 or iterations == 0:
        return vertices, faces
    edges, _, _ = _edges(faces, len(vertices))
    sigma_c = radius * float(np.mean(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)))
    if not sigma_c > 0:
        return vertices, faces
    for _ in range(iterations):
        a, b, c = corners(vertices, faces)
        normals = vertex_normals(cross(b - a, c - a), faces, len(vertices)).T
        # Every ordered pair within 2 sigma_c, the vertex itself left out (its height is 0).
        tree = scipy.spatial.cKDTree(vertices)
        pairs = tree.sparse_distance_matrix(tree, 2.0 * sigma_c, output_type="ndarray")
        i, j, t = pairs["i"], pairs["j"], pairs["v"]
        keep = i != j
        i, j, t = i[keep], j[keep], t[keep]
        heights = np.einsum("ij,ij->i", normals[i], vertices[j] - vertices[i])
        count = np.bincount(i, minlength=len(vertices))
        scale = sigma_s
        if scale is None:  # the heights' typical spread over a neighbourhood
            mean = np.bincount(i, weights=heights, minlength=len(vertices)) / np.maximum(count, 1)
            square = np.bincount(i, weights=heights**2, minlength=len(vertices)) / np.maximum(count, 1)
            scale = float(np.median(np.sqrt(np.maximum(square - mean**2, 0.0))[count > 0]))
        # Heights with no spread at all (a flat part) are weighed by closeness alone.
        range_term = np.exp(-0.5 * (heights / scale) ** 2) if scale > 0 else 1.0
        weights = np.exp(-0.5 * (t / sigma_c) ** 2) * range_term
        total = np.bincount(i, weights=weights, minlength=len(vertices))
        offset = np.bincount(i, weights=weights * heights, minlength=len(vertices))
        moves = total > 0
        vertices = vertices + normals * np.where(moves, offset / np.where(moves, total, 1.0), 0.0)[:, None]
    return vertices, faces


@register("quantize", bits=8)
def quantize(vertices, faces, *, rng, bits):
    """Quantise each coordinate to ``2**bits`` evenly spaced levels over the bounding box.

    Parameters
    ----------
    bits : int, default 8
        Bits per coordinate, in [7, 16]. The levels of an axis run from the bounding-box
        minimum to its maximum, both included; a flat axis is left as it is.
    """
    vertices, faces = _mesh(vertices, faces)
    bits = _check_range("bits", bits, 7, 16, integer=True)
    if len(vertices) == 0:
        return vertices, faces
    low = vertices.min(axis=0)
    extent = np.ptp(vertices, axis=0)
    with np.errstate(over="ignore"):
        steps = (2**bits - 1) / np.where(extent > 0, extent, 1.0)  # avoid 0/0 on a flat axis
    too_thin = ~np.isfinite(steps)  # a subnormal extent: no finite step, left as it is
    steps[too_thin] = 1.0
    levels = np.round((vertices - low) * steps)
    levels[:, too_thin] = (vertices - low)[:, too_thin]
    return low + levels / steps, faces


@register("similarity", angle=None, axis=None, scale=None, translation=None)
def similarity(vertices, faces, *, rng, angle, axis, scale, translation):
    """Similarity transform ``v -> scale * R v + translation`` (rotation about the origin).

    Each parameter left as None is drawn at random.

    Parameters
    ----------
    angle : float, optional
        Rotation angle in degrees; random in [0, 360) by default.
    axis : 3 floats, optional
        Rotation axis (normalised here); uniformly random on the sphere by default.
    scale : float, optional
        Uniform scale factor, in (0, 1000]; log-uniform in [0.5, 2] by default.
    translation : 3 floats, optional
        Translation; uniform in [-d, d] per coordinate by default, with d the bounding-box
        diagonal.
    """
    vertices, faces = _mesh(vertices, faces)
    # Draw every random value in a fixed order, whether used or not, so that fixing one
    # parameter does not change the random choice of the others.
    random_axis = _random_unit(rng)
    random_angle = rng.uniform(0.0, 360.0)
    random_scale = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    random_translation = rng.uniform(-1.0, 1.0, size=3) * _diagonal(vertices)

    axis = random_axis if axis is None else _unit("axis", axis)
    angle = random_angle if angle is None else _check_range("angle", angle, -1e6, 1e6)
    scale = random_scale if scale is None else _check_range("scale", scale, 0, 1000, low_open=True)
    translation = random_translation if translation is None else _check_vector("translation", translation)

    # Rodrigues' formula.
    theta = math.radians(angle)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + math.sin(theta) * cross + (1 - math.cos(theta)) * cross @ cross
    return scale * vertices @ rotation.T + translation, faces


@register("reorder")
def reorder(vertices, faces, *, rng):
    """Randomly permute the vertices and the faces; faces are re-indexed to match.

    The geometry and the set of triangles (with their corner order) are unchanged.
    """
    vertices, faces = _mesh(vertices, faces)
    order = rng.permutation(len(vertices))  # new vertex i is old vertex order[i]
    new_index = np.empty_like(order)
    new_index[order] = np.arange(len(order))
    return vertices[order], new_index[faces][rng.permutation(len(faces))]


def _midpoint(vertices, faces):
    """One 1-to-4 midpoint split; works on non-manifold meshes too."""
    edges, edge_of, _ = _edges(faces, len(vertices))
    mid = len(vertices) + edge_of.reshape(-1, 3)  # midpoint of edges (0,1), (1,2), (2,0) per face
    a, b, c = faces.T
    ab, bc, ca = mid.T
    new_faces = np.concatenate(
        [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
    )
    return np.concatenate([vertices, vertices[edges].mean(axis=1)]), new_faces


def _sqrt3(vertices, faces):
    """One step of Kobbelt's sqrt(3) subdivision (SIGGRAPH 2000), vectorised.

    1. insert the centroid of every face; 2. relax each old vertex of valence n towards
    its neighbours with ``alpha_n = (4 - 2 cos(2 pi / n)) / 9``; 3. flip every old edge
    shared by two consistently oriented faces, so that it joins the two centroids.
    Boundary, non-manifold and inconsistently oriented edges are not flipped, and their
    vertices are not relaxed (a simplification of Kobbelt's boundary rule). Every face
    gives exactly 3 faces.
    """
    n = len(vertices)
    centroids = vertices[faces].mean(axis=1)  # new vertex n + i for face i (old positions)

    half_edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # half-edge h lies in face h // 3
    keys, edge_of, counts = _edges(faces, n)
    # The two half-edges of each edge with count 2, found by sorting half-edges by edge.
    by_edge = np.argsort(edge_of, kind="stable")
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pairs = np.flatnonzero(counts == 2)
    h1, h2 = by_edge[first[pairs]], by_edge[first[pairs] + 1]
    opposite = half_edges[h1, 0] == half_edges[h2, 1]
    opposite &= half_edges[h1, 0] != half_edges[h1, 1]  # not a degenerate edge (a, a)
    h1, h2 = h1[opposite], h2[opposite]
    flipped_edges = pairs[opposite]

    # Relax old vertices that lie only on flippable (interior, manifold) edges.
    fixed = np.zeros(n, dtype=bool)
    fixed[keys[np.setdiff1d(np.arange(len(keys)), flipped_edges)].ravel()] = True
    walk = umbrella(n, faces)
    valence = np.diff(walk.indptr)
    alpha = np.where(valence > 0, (4 - 2 * np.cos(2 * np.pi / np.maximum(valence, 1))) / 9, 0.0)
    alpha[fixed] = 0.0
    relaxed = (1 - alpha)[:, None] * vertices + alpha[:, None] * (walk @ vertices)

    # A flipped edge a->b (face with centroid c1 on its left, c2 on its right) becomes the
    # triangles (a, c2, c1) and (c2, b, c1), which keep the orientation of the faces.
    a, b = half_edges[h1, 0], half_edges[h1, 1]
    c1, c2 = n + h1 // 3, n + h2 // 3
    kept = np.ones(len(half_edges), dtype=bool)
    kept[h1] = kept[h2] = False
    kept = np.flatnonzero(kept)
    new_faces = np.concatenate(
        [
            np.stack([a, c2, c1], axis=1),
            np.stack([c2, b, c1], axis=1),
            np.column_stack([half_edges[kept], n + kept // 3]),  # unflipped edges: (a, b, c)
        ]
    )
    return np.concatenate([relaxed, centroids]), new_faces


@register("subdivide", method="midpoint", iterations=1)
def subdivide(vertices, faces, *, rng, method, iterations):
    """Subdivide the mesh: midpoint or Loop (4x faces) or sqrt(3) (3x faces) per iteration.

    Parameters
    ----------
    method : {"midpoint", "loop", "sqrt3"}, default "midpoint"
        ``midpoint`` splits every edge at its midpoint (implemented here; unlike MeshLab's
        filter it accepts non-manifold meshes). ``loop`` is pymeshlab's Loop subdivision
        and needs a 2-manifold mesh. ``sqrt3`` is Kobbelt's sqrt(3) scheme, implemented here
        (MeshLab's ``ls3_loop`` is a different scheme).
    iterations : int, default 1
        Number of subdivision steps, in [1, 5].
    """
    vertices, faces = _mesh(vertices, faces)
    method = _check_choice("method", method, ("midpoint", "loop", "sqrt3"))
    iterations = _check_range("iterations", iterations, 1, 5, integer=True)
    if method == "loop":
        # threshold 0: split every edge, not only those longer than 1% of the diagonal.
        return _meshlab(
            vertices, faces, "meshing_surface_subdivision_loop",
            iterations=iterations, threshold=pymeshlab.PureValue(0.0),
        )
    step = _midpoint if method == "midpoint" else _sqrt3
    for _ in range(iterations):
        vertices, faces = step(vertices, faces)
    return vertices, faces


@register("simplify", ratio=0.5, preserve_boundary=True, preserve_topology=True)
def simplify(vertices, faces, *, rng, ratio, preserve_boundary, preserve_topology):
    """Quadric edge-collapse simplification (pymeshlab / MeshLab).

    Parameters
    ----------
    ratio : float, default 0.5
        Share of the faces to remove, in [0, 0.95].
    preserve_boundary : bool, default True
        Keep open boundaries in place.
    preserve_topology : bool, default True
        Forbid collapses that change the genus or create non-manifold edges.
    """
    vertices, faces = _mesh(vertices, faces)
    ratio = _check_range("ratio", ratio, 0, 0.95)
    preserve_boundary = _check_bool("preserve_boundary", preserve_boundary)
    preserve_topology = _check_bool("preserve_topology", preserve_topology)
    target = round(len(faces) * (1 - ratio))
    if target >= len(faces):
        return vertices, faces
    return _meshlab(
        vertices, faces, "meshing_decimation_quadric_edge_collapse",
        targetfacenum=max(target, 1),
        qualitythr=0.3,
        preserveboundary=preserve_boundary,
        preservetopology=preserve_topology,
        optimalplacement=True,
        planarquadric=True,  # keeps flat regions from folding
        autoclean=True,
    )


@register("remesh", edge_length=0.01, iterations=10, feature_angle=30.0)
def remesh(vertices, faces, *, rng, edge_length, iterations, feature_angle):
    """Isotropic explicit remeshing (pymeshlab / MeshLab).

    Parameters
    ----------
    edge_length : float, default 0.01
        Target edge length as a fraction of the bounding-box diagonal, in [0.001, 0.5].
        Also used as the largest allowed distance from the original surface.
    iterations : int, default 10
        Number of split / collapse / flip / smooth rounds, in [1, 100].
    feature_angle : float, default 30
        Dihedral angle in degrees, in [0, 180], above which an edge is kept as a feature.
    """
    vertices, faces = _mesh(vertices, faces)
    edge_length = _check_range("edge_length", edge_length, 0.001, 0.5)
    iterations = _check_range("iterations", iterations, 1, 100, integer=True)
    feature_angle = _check_range("feature_angle", feature_angle, 0, 180)
    return _meshlab(
        vertices, faces, "meshing_isotropic_explicit_remeshing",
        iterations=iterations,
        targetlen=pymeshlab.PercentageValue(100 * edge_length),
        maxsurfdist=pymeshlab.PercentageValue(100 * edge_length),
        featuredeg=feature_angle,
    )


@register("crop", ratio=0.1, mode="plane", normal=None)
def crop(vertices, faces, *, rng, ratio, mode, normal):
    """Cut away a share of the vertices, with a plane or as a ball around a random vertex.

    The removed share counts the vertices used by faces. Faces touching a removed vertex
    are dropped; then vertices no longer used by any face are dropped too, and the rest
    re-indexed in their original order.

    Parameters
    ----------
    ratio : float, default 0.1
        Share of the used vertices to remove, in [0, 0.95].
    mode : {"plane", "region"}, default "plane"
        ``plane`` removes the vertices on the negative side of a plane with normal
        ``normal``, placed where exactly that share lies behind it. ``region`` removes the
        vertices nearest to a random vertex.
    normal : 3 floats, optional
        Plane normal for ``mode="plane"``; uniformly random on the sphere by default.
    """
    vertices, faces = _mesh(vertices, faces)
    ratio = _check_range("ratio", ratio, 0, 0.95)
    mode = _check_choice("mode", mode, ("plane", "region"))
    if normal is not None and mode != "plane":
        raise ParameterError("normal applies only to mode=plane")
    used = np.unique(faces)
    count = round(ratio * len(used))
    if mode == "plane":
        direction = _random_unit(rng) if normal is None else _unit("normal", normal)
        score = vertices[used] @ direction
    else:
        centre = vertices[rng.choice(used)] if len(used) else np.zeros(3)
        score = np.linalg.norm(vertices[used] - centre, axis=1)
    # Removing the `count` lowest scores is the quantile cut, exact even with ties.
    keep = np.ones(len(vertices), dtype=bool)
    keep[used[np.argsort(score, kind="stable")[:count]]] = False
    return _keep_vertices(vertices, faces, keep)


# ---------------------------------------------------------------------------------------------
# Attacks the detector does not model: affine maps, MeshLab's own smoothing filters, and
# function-space re-extraction (distance field + marching tetrahedra, screened Poisson).


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


@register("affine", singular_values=None, reflect=False, translation=None)
def affine(vertices, faces, *, rng, singular_values, reflect, translation):
    """Invertible affine map ``v -> U diag(s) V^T v + t`` (anisotropic scale and shear in random axes).

    ``U`` and ``V`` are random rotations, so the map scales by ``s`` along random axes and shears.

    Parameters
    ----------
    singular_values : 3 floats, optional
        The map's singular values ``s``, each in (0, 100]; log-uniform in [0.7, 1.4] by default.
    reflect : bool, default False
        Mirror the result (determinant negative).
    translation : 3 floats, optional
        Translation; uniform in [-d, d] per coordinate by default (d the bounding-box diagonal).
    """
    vertices, faces = _mesh(vertices, faces)
    u, v = _random_rotation(rng), _random_rotation(rng)
    random_values = np.exp(rng.uniform(np.log(0.7), np.log(1.4), size=3))
    random_translation = rng.uniform(-1.0, 1.0, size=3) * _diagonal(vertices)
    values = random_values if singular_values is None else _check_vector("singular_values", singular_values)
    if not np.all((values > 0) & (values <= 100)):
        raise ParameterError(f"singular_values must lie in (0, 100], got {values.tolist()}")
    reflect = _check_bool("reflect", reflect)
    translation = random_translation if translation is None else _check_vector("translation", translation)
    matrix = (u * values) @ v.T
    if reflect:
        matrix = matrix @ np.diag([-1.0, 1.0, 1.0])
    moved = vertices @ matrix.T + translation
    # A reflection turns the faces inside out: keep them facing outwards.
    return moved, (faces[:, ::-1].copy() if reflect else faces)


def _meshlab_moving(vertices, faces, filter_name, **arguments):
    """Run a pymeshlab filter that only moves vertices on the used vertices (MeshLab refuses
    meshes with unreferenced ones) and write the result back: the connectivity and the
    unreferenced vertices stay exactly as they were."""
    used = np.unique(faces)
    index = np.full(len(vertices), -1)
    index[used] = np.arange(len(used))
    moved, moved_faces = _meshlab(vertices[used], index[faces], filter_name, **arguments)
    if len(moved) != len(used) or not np.array_equal(moved_faces, index[faces]):
        raise MeshmarkError(f"pymeshlab {filter_name if isinstance(filter_name, str) else filter_name[0]} "
                            f"changed the connectivity")
    out = vertices.copy()
    out[used] = moved
    return out, faces


@register("meshlab_laplacian", iterations=3, cotangent=True)
def meshlab_laplacian(vertices, faces, *, rng, iterations, cotangent):
    """MeshLab's Laplacian smoothing (``apply_coord_laplacian_smoothing``, boundary smoothed too).

    Parameters
    ----------
    iterations : int, default 3
        Smoothing steps, in [1, 1000] (MeshLab's default is 3).
    cotangent : bool, default True
        Cotangent weights (MeshLab's default) instead of uniform ones.
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 1, 1000, integer=True)
    cotangent = _check_bool("cotangent", cotangent)
    return _meshlab_moving(vertices, faces, "apply_coord_laplacian_smoothing",
                    stepsmoothnum=iterations, boundary=True, cotangentweight=cotangent)


@register("meshlab_twostep", iterations=3, normal_threshold=60.0, normal_steps=20, fit_steps=20)
def meshlab_twostep(vertices, faces, *, rng, iterations, normal_threshold, normal_steps, fit_steps):
    """MeshLab's two-step smoothing (``apply_coord_two_steps_smoothing``): feature-preserving,
    it smooths the face normals, then moves the vertices to fit them (non-linear).

    Parameters
    ----------
    iterations : int, default 3
        Outer steps, in [1, 100] (MeshLab's default is 3).
    normal_threshold : float, default 60
        Degrees: normals farther apart than this are not averaged (features are kept).
    normal_steps, fit_steps : int, default 20
        Normal smoothing and vertex fitting iterations per step, in [1, 1000].
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 1, 100, integer=True)
    normal_threshold = _check_range("normal_threshold", normal_threshold, 0, 180)
    normal_steps = _check_range("normal_steps", normal_steps, 1, 1000, integer=True)
    fit_steps = _check_range("fit_steps", fit_steps, 1, 1000, integer=True)
    return _meshlab_moving(vertices, faces, "apply_coord_two_steps_smoothing", stepsmoothnum=iterations,
                    normalthr=normal_threshold, stepnormalnum=normal_steps, stepfitnum=fit_steps)


@register("meshlab_taubin", iterations=10, lam=0.5, mu=-0.53)
def meshlab_taubin(vertices, faces, *, rng, iterations, lam, mu):
    """MeshLab's Taubin smoothing (``apply_coord_taubin_smoothing``; MeshLab's defaults).

    Parameters
    ----------
    iterations : int, default 10
        lambda|mu pairs, in [1, 1000].
    lam : float, default 0.5
        Positive step, in (0, 1].
    mu : float, default -0.53
        Negative step, in [-1, 0).
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 1, 1000, integer=True)
    lam = _check_range("lam", lam, 0, 1, low_open=True)
    mu = _check_range("mu", mu, -1, 0)
    if mu == 0:
        raise ParameterError("mu must be in [-1, 0), got 0")
    return _meshlab_moving(vertices, faces, "apply_coord_taubin_smoothing", lambda_=lam, mu=mu, stepsmoothnum=iterations)


@register("meshlab_hc_laplacian", iterations=1)
def meshlab_hc_laplacian(vertices, faces, *, rng, iterations):
    """MeshLab's HC Laplacian smoothing (``apply_coord_hc_laplacian_smoothing``; Vollmer, Mencl
    and Mueller 1999): a uniform Laplacian step, then a correction that pushes each vertex back
    by a blend of its own and its neighbours' moves away from the previous positions.

    Parameters
    ----------
    iterations : int, default 1
        How many times the filter runs, in [1, 1000] (MeshLab's filter has no parameter and makes
        one step; its default is one run).
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 1, 1000, integer=True)
    return _meshlab_moving(vertices, faces, ["apply_coord_hc_laplacian_smoothing"] * iterations)


@register("meshlab_scale_laplacian", iterations=3, delta=0.01)
def meshlab_scale_laplacian(vertices, faces, *, rng, iterations, delta):
    """MeshLab's scale-dependent Laplacian smoothing
    (``apply_coord_laplacian_smoothing_scale_dependent``; Fujiwara's weights, the inverse edge
    lengths): each step moves a vertex towards that weighted mean, scaled by ``delta``; it also
    moves vertices along the surface, which evens their spacing.

    Parameters
    ----------
    iterations : int, default 3
        Smoothing steps, in [1, 1000] (MeshLab's default is 3).
    delta : float, default 0.01
        The step, as a fraction of the bounding-box diagonal, in (0, 1] (MeshLab's default is 1 %).
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 1, 1000, integer=True)
    delta = _check_range("delta", delta, 0, 1, low_open=True)
    return _meshlab_moving(vertices, faces, "apply_coord_laplacian_smoothing_scale_dependent",
                           stepsmoothnum=iterations, delta=pymeshlab.PercentageValue(100 * delta))


@register("meshlab_surface_preserving", iterations=1, angle=0.5)
def meshlab_surface_preserving(vertices, faces, *, rng, iterations, angle):
    """MeshLab's surface-preserving Laplacian smoothing
    (``apply_coord_laplacian_smoothing_surface_preserving``): a vertex is moved towards its
    neighbours' mean only where that turns the normals of its faces by less than ``angle``
    degrees, so nearly flat parts are smoothed and curved ones kept (feature-preserving,
    non-linear).

    Parameters
    ----------
    iterations : int, default 1
        Smoothing steps, in [1, 1000] (MeshLab's default is 1).
    angle : float, default 0.5
        Degrees, in (0, 180] (MeshLab's default is 0.5).
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 1, 1000, integer=True)
    angle = _check_range("angle", angle, 0, 180, low_open=True)
    return _meshlab_moving(vertices, faces, "apply_coord_laplacian_smoothing_surface_preserving",
                           iterations=iterations, angledeg=angle)


@register("meshlab_depth", iterations=3, viewpoint=None, delta=1.0)
def meshlab_depth(vertices, faces, *, rng, iterations, viewpoint, delta):
    """MeshLab's depth smoothing (``apply_coord_depth_smoothing``): a Laplacian whose moves are
    kept only along the lines of sight from ``viewpoint`` (as a range scan's noise lies along
    them), each at most ``delta``.

    Parameters
    ----------
    iterations : int, default 3
        Smoothing steps, in [1, 1000] (MeshLab's default is 3).
    viewpoint : 3 floats, optional
        The point the mesh is seen from, in its own coordinates (MeshLab's default, and the
        default here, is the origin).
    delta : float, default 1
        The largest move of a step, as a fraction of the bounding-box diagonal, in (0, 1]
        (MeshLab's default is 100 %).
    """
    vertices, faces = _mesh(vertices, faces)
    iterations = _check_range("iterations", iterations, 1, 1000, integer=True)
    viewpoint = np.zeros(3) if viewpoint is None else _check_vector("viewpoint", viewpoint)
    delta = _check_range("delta", delta, 0, 1, low_open=True)
    return _meshlab_moving(vertices, faces, "apply_coord_depth_smoothing", stepsmoothnum=iterations,
                           viewpoint=viewpoint, delta=pymeshlab.PercentageValue(100 * delta))


@register("isosurface", resolution=128)
def isosurface(vertices, faces, *, rng, resolution):
    """Re-extract the surface from its signed distance field on a grid (FuncEvade, Zhu et al. 2023).

    The distance is sampled at the nodes of a grid with ``resolution`` cells along the longest
    side of the bounding box, near the surface, and the zero level set is extracted by marching
    tetrahedra (``meshmark.isosurface``). The connectivity is new; the vertex count grows with
    the square of the resolution.

    Parameters
    ----------
    resolution : int, default 128
        Cells along the longest side, in [8, 512].
    """
    from . import isosurface as _isosurface  # numpy / scipy only; imported when used

    vertices, faces = _mesh(vertices, faces)
    resolution = _check_range("resolution", resolution, 8, 512, integer=True)
    return _isosurface.reextract(vertices, faces, resolution, rng=rng)


@register("poisson", depth=8, samples=None)
def poisson(vertices, faces, *, rng, depth, samples):
    """Screened Poisson reconstruction (MeshLab) from a random sampling of the surface.

    The surface is sampled (uniformly by area, each point with its face's normal), the mesh is
    forgotten, and MeshLab's screened Poisson reconstruction builds a new surface from the
    oriented points; its connectivity and vertices are new.

    Parameters
    ----------
    depth : int, default 8
        Octree depth of the reconstruction, in [5, 12] (a grid of 2^depth cells at most).
    samples : int, optional
        Surface samples, in [1000, 10^7]; the vertex count (at least 1000) by default.
    """
    from .isosurface import surface_samples

    vertices, faces = _mesh(vertices, faces)
    depth = _check_range("depth", depth, 5, 12, integer=True)
    samples = max(len(vertices), 1000) if samples is None else _check_range("samples", samples, 1000, 10**7,
                                                                           integer=True)
    points, normals = surface_samples(vertices, faces, samples, rng)
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=points, v_normals_matrix=normals))
    try:
        meshset.generate_surface_reconstruction_screened_poisson(depth=depth, threads=1)
    except pymeshlab.PyMeshLabException as error:
        raise MeshmarkError(f"pymeshlab screened Poisson failed: {' '.join(str(error).split())}") from None
    result = meshset.current_mesh()
    return (np.ascontiguousarray(result.vertex_matrix(), dtype=np.float64),
            np.ascontiguousarray(result.face_matrix(), dtype=np.int64))
