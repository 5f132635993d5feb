"""Watermarking schemes, registered by name.

A scheme turns (mesh, key, payload bits) into a watermarked mesh, and reads soft bit decisions
back from a suspect that has already been brought into the original's frame. The API, the CLI and
the benchmark look schemes up here instead of branching on their names, as trimesh keeps its
interchangeable ray backends.

A scheme works on plain arrays and knows nothing of files, records or the command line.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import numpy as np

from .errors import ParameterError

# Modules that register the built-in schemes when first needed.
_BUILTIN = ("meshmark.bnbw_scheme", "meshmark.cho2007")


@dataclass
class Embedding:
    """What a scheme's ``embed`` returns.

    Attributes
    ----------
    vertices : ndarray (n, 3)
        Watermarked vertex positions (same count and order as the input).
    params : dict
        Every parameter detection needs, resolved (JSON-serialisable, nothing secret).
    info : dict
        What a user may want to know: slots, skipped sections, slots per bit, ...
    """

    vertices: np.ndarray
    params: dict
    info: dict = field(default_factory=dict)


@dataclass
class Extraction:
    """What a scheme's ``extract`` returns.

    Attributes
    ----------
    scores : ndarray (bits,)
        Matched-filter output per bit; the decoded bit is ``scores > 0``.
    readable : ndarray (n,) bool
        Original vertices that carried evidence.
    vertex_deviation : ndarray (n,)
        Distance between the suspect and the expected watermarked surface along each vertex's
        ray, as a fraction of the bbox diagonal (inf where the suspect has no surface, NaN
        where the vertex cannot be read).
    tolerance : float
        Deviation (fraction of the diagonal) beyond which a vertex counts as tampered.
    sections : list of dict
        Per-section evidence.
    terms : ndarray or None
        Evidence terms for the expected bits, each an independent key-drawn fair sign times a
        magnitude under the null hypothesis (see ``statistics.sign_flip_bound``); None when no
        expected bits were given.
    timing : dict
        Seconds spent per stage.
    findings : dict
        What the scheme learned about the suspect on the way, for the report (for ``bnbw``:
        ``smoothing_cancelled``, the share of the suspect's change that fitted smoothings of the
        original explained, by stage, when it was taken out before decoding).
    """

    scores: np.ndarray
    readable: np.ndarray
    vertex_deviation: np.ndarray
    tolerance: float
    sections: list
    terms: np.ndarray | None = None
    timing: dict = field(default_factory=dict)
    findings: dict = field(default_factory=dict)

    @property
    def bits(self):
        return (self.scores > 0).astype(np.uint8)


class Scheme:
    """Interface of a watermarking scheme. Subclasses set ``name`` and ``blind``."""

    name = ""
    blind = False
    #: Parameters and their defaults, as ``embed`` accepts them.
    defaults: dict = {}

    def embed(self, vertices, faces, key, bits, **params) -> Embedding:
        raise NotImplementedError

    def extract(self, suspect_vertices, suspect_faces, original_vertices, original_faces, key,
                n_bits, params, expected_bits=None) -> Extraction:
        raise NotImplementedError

    def check_record_params(self, params):
        """Raise ParameterError unless ``params`` (from a record) are what ``extract`` needs."""
        self.check_params({k: v for k, v in params.items() if k in self.defaults})

    def check_params(self, params):
        unknown = sorted(set(params) - set(self.defaults))
        if unknown:
            raise ParameterError(
                f"scheme {self.name}: unknown parameter {', '.join(unknown)}; "
                f"valid parameters: {', '.join(self.defaults)}"
            )


SCHEMES: dict[str, Scheme] = {}


def register(scheme_class):
    """Class decorator: register one instance of a Scheme subclass under its ``name``."""
    SCHEMES[scheme_class.name] = scheme_class()
    return scheme_class


def get(name) -> Scheme:
    """The scheme registered as ``name``; ParameterError listing the known names otherwise."""
    for module in _BUILTIN:
        importlib.import_module(module)
    try:
        return SCHEMES[name]
    except KeyError:
        raise ParameterError(f"unknown scheme {name!r}; known schemes: {', '.join(sorted(SCHEMES))}") from None


def names():
    for module in _BUILTIN:
        importlib.import_module(module)
    return sorted(SCHEMES)
