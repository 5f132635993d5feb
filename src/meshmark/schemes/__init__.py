"""Watermarking schemes, registered by name.

A scheme turns (mesh, key, payload bits) into a watermarked mesh, and reads soft bit decisions
back from a suspect that has already been brought into the original's frame. The API, the CLI and
the benchmark look schemes up here instead of branching on their names, as trimesh keeps its
interchangeable ray backends.

A scheme works on plain arrays and knows nothing of files, records or the command line.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from ..decoding import bits_of
from ..errors import ParameterError
from ..registry import Registry
from ..suspect import no_registration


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
    unit_evidence, bit_of_unit : ndarray
        The evidence units (for ``bnbw`` the slots, for ``cho2007`` the bins) and the bit each
        carries: ``scores`` is their sum per bit, and the evidence terms of any subset of bits
        with known values are ``decoding.evidence_terms`` of them. Under the null hypothesis
        each unit is a key-drawn fair sign times a magnitude.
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
    unit_evidence: np.ndarray | None = None
    bit_of_unit: np.ndarray | None = None

    @property
    def bits(self):
        return bits_of(self.scores)


@dataclass(frozen=True)
class Capabilities:
    """What a scheme offers, declared once, so that callers never probe its parameters or branch
    on its name.

    Attributes
    ----------
    blind : bool
        Detection needs no original (the suspect alone is read).
    strength : bool
        ``embed`` takes ``strength``, the RMS vertex displacement as a fraction of the bbox
        diagonal, so a distortion budget (MRMS) can be searched for.
    modes : tuple of str
        Modulation modes ``embed`` takes as ``mode``; empty for a scheme with one rule.
    alpha : bool
        ``embed`` takes ``alpha``, a scheme-specific strength factor (the paper's rule).
    """

    blind: bool = False
    strength: bool = False
    modes: tuple = ()
    alpha: bool = False


class Scheme(abc.ABC):
    """Interface of a watermarking scheme.

    A subclass sets ``name``, ``capabilities`` and ``defaults`` (every parameter ``embed``
    takes, with its default) and implements :meth:`embed` and :meth:`extract`. Register it with
    :func:`register` (built-in schemes) or the ``meshmark.schemes`` entry point group.
    """

    name = ""
    capabilities = Capabilities()
    #: Parameters and their defaults, as ``embed`` accepts them.
    defaults: dict = {}

    @property
    def blind(self):
        return self.capabilities.blind

    @abc.abstractmethod
    def embed(self, vertices, faces, key, bits, **params) -> Embedding:
        """Watermark ``bits`` into the (welded) mesh; returns the new vertices and the resolved
        parameters detection needs."""

    @abc.abstractmethod
    def extract(self, suspect_vertices, suspect_faces, original_vertices, original_faces, key,
                n_bits, params, expected_bits=None, options=None) -> Extraction:
        """Soft bit decisions from a suspect already in the original's frame (``original_*`` are
        None for a blind scheme). ``options`` switches the scheme's detector stages (its own
        options object; None for the defaults)."""

    def prepare_original(self, original_vertices, original_faces, params):
        """What ``extract`` computes of the original alone, made ahead (detection makes it on a
        second thread while it registers the suspect) and handed to ``extract`` as ``layout``;
        None (the default) when the scheme makes nothing ahead."""
        return None

    def prepare_ahead(self, prepared, options, stop):
        """What ``extract`` may need of the original for a suspect that does not keep its
        connectivity, made in case on a thread of its own (a daemon) once
        :meth:`prepare_original` is done (``prepared`` is what it returned), while the suspect
        is registered and resampled; ``options`` are the detector options, and the work ends
        early once ``stop`` (a ``threading.Event``) is set. Nothing (the default) when the
        scheme makes nothing ahead."""

    def read_back_options(self):
        """Detector options for reading the scheme's own output back exactly as it was written
        (nothing was done to it, so stages that undo attacks can be left out): None for the
        defaults."""
        return None

    def prepare_suspect(self, suspect_vertices, suspect_faces, original_vertices, original_faces, welded, *,
                        registration=True):
        """Bring the suspect into the frame this scheme reads. A blind scheme reads the suspect
        as it is (its features are invariant to similarity); non-blind schemes override this.

        Returns
        -------
        (vertices, faces, registration report, share of the change a seamed fit took out or None)
        """
        return suspect_vertices, suspect_faces, no_registration(), None

    def suspect_poses(self, suspect_vertices, suspect_faces, original_vertices, original_faces, welded, *,
                      registration=True):
        """Every pose of the suspect the detector should read: :meth:`prepare_suspect`'s, then
        those a symmetry of the original allows as well (a non-blind scheme whose registration
        finds them overrides this). The verdict is the best pose's, its p-value multiplied by
        the number of poses read."""
        return [self.prepare_suspect(suspect_vertices, suspect_faces, original_vertices, original_faces, welded,
                                     registration=registration)]

    def assumed_params(self, original_vertices, original_faces, key, bits):
        """The parameters detection assumes when there is no record: the defaults, resolved
        for this original and payload ``bits`` as ``embed`` resolves them (a blind scheme, with
        no original, takes its defaults as they are)."""
        if original_vertices is None:
            return dict(self.defaults)
        return self.embed(original_vertices, original_faces, key, bits).params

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


def _instance(name, scheme_class):
    if not (isinstance(scheme_class, type) and issubclass(scheme_class, Scheme)):
        raise TypeError(f"scheme {name!r} must be a subclass of meshmark.schemes.Scheme, got {scheme_class!r}")
    scheme = scheme_class()
    scheme.name = name
    return scheme


#: The scheme used when none is named (and looked for when a suspect has no record).
DEFAULT = "bnbw"

SCHEMES = Registry("scheme", builtin=("meshmark.schemes.bnbw", "meshmark.schemes.cho2007"),
                   entry_points="meshmark.schemes", make=_instance)


def register(scheme_class):
    """Class decorator: register one instance of a Scheme subclass under its ``name``."""
    SCHEMES.add(scheme_class.name, scheme_class)
    return scheme_class


def get(name) -> Scheme:
    """The scheme registered as ``name``; ParameterError listing the known names otherwise."""
    return SCHEMES.get(name)


def names():
    return SCHEMES.names()


def blind_names():
    """Names of the schemes whose detection needs no original."""
    return [name for name, scheme in SCHEMES.items() if scheme.blind]
