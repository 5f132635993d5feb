"""The paper's scheme: BNBW wavelets over the sorted vertex norms of angular sections.

The steps live in modules named for them; this scheme joins them and resolves its parameters:

- embedding: ``layout.py`` (centroid, sections, sort, knots) -> ``modulation.py`` (bits to
  slots, eq. 12) -> ``synthesis.py`` (details back to norms, vertices moved along their rays);
- detection, non-blind: ``resample.py`` (rays from the original's centroid through each original
  vertex meet the suspect, already registered into the original's frame; the original's
  sections, sort order and knots are used on the resampled norms) -> ``decoding.py`` (the
  matched filter on ``D``, the difference of the level-``L`` details) -> ``tamper.py``.

Every mode is scaled to an exact distortion budget (``strength``, the RMS vertex displacement
/ bbox diagonal) unless the paper's ``alpha`` is asked for (``modulation.py`` has the modes).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..decoding import matched_filter
from ..errors import ParameterError
from ..layout import Layout, check_int
from ..modulation import MODES, PAPER_ALPHA, filter_weights, pattern, slot_assignment
from ..resample import DetectorOptions, readable_vertices, resample, smoothing_fields
from ..suspect import prepare_suspect, suspect_poses
from ..synthesis import displaced, norm_change
from ..tamper import section_evidence, vertex_deviation
from . import Capabilities, Embedding, Extraction, Scheme, register


#: No embedding displaces vertices by more than this share of the bbox diagonal (RMS; strengths
#: stop at 1e-2): a record whose scale means more was edited.
MAX_WATERMARK_RMS = 0.1


@register
class BNBWScheme(Scheme):
    """Non-blind BNBW watermarking (the paper's scheme, with DESIGN.md's corrections)."""

    name = "bnbw"
    capabilities = Capabilities(blind=False, strength=True, modes=MODES, alpha=True)
    defaults = {
        "sections": 50,
        "level": 3,
        "order": 4,
        "mode": "additive",
        "strength": 1e-4,
        "alpha": None,
        "layout": "angle",
        "mask": False,
    }

    def check_record_params(self, params):
        embedded = {k: v for k, v in params.items() if k in self.defaults}
        self.check_params(embedded)
        resolved = self._resolve({k: v for k, v in embedded.items() if v is not None})
        check_int("sections", resolved["sections"], 1, 100_000)
        check_int("level", resolved["level"], 1, 12)
        check_int("order", resolved["order"], 2, 12)
        for name in ("scale", "peak"):
            value = params.get(name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ParameterError(f"{name} must be a non-negative number, got {value!r}")

    def _resolve(self, params):
        self.check_params(params)
        resolved = {**self.defaults, **params}
        # Plain Python numbers: parameters go into JSON records.
        for name in ("sections", "level", "order"):
            if isinstance(resolved[name], np.integer):
                resolved[name] = int(resolved[name])
        for name in ("strength", "alpha"):
            if isinstance(resolved[name], np.floating):
                resolved[name] = float(resolved[name])
            if resolved[name] is not None and (isinstance(resolved[name], bool) or not isinstance(resolved[name], (int, float))):
                raise ParameterError(f"{name} must be a number, got {resolved[name]!r}")
        if not isinstance(resolved["mask"], bool):
            raise ParameterError(f"mask must be true or false, got {resolved['mask']!r}")
        if resolved["mode"] not in MODES:
            raise ParameterError(f"mode must be one of {', '.join(MODES)}, got {resolved['mode']!r}")
        if resolved["mode"] == "paper" and "strength" not in params and resolved["alpha"] is None:
            resolved["alpha"] = PAPER_ALPHA  # the paper's own setting, for reproducing its tables
        if resolved["alpha"] is not None:
            if resolved["mode"] != "paper":
                raise ParameterError("alpha applies to --mode paper only; give --strength instead")
            if not 0 < resolved["alpha"] <= 10:
                raise ParameterError(f"alpha must be in (0, 10], got {resolved['alpha']}")
            resolved["strength"] = None
        elif not (isinstance(resolved["strength"], (int, float)) and 1e-7 <= resolved["strength"] <= 1e-2):
            raise ParameterError(
                f"strength (RMS displacement / bbox diagonal) must be in [1e-7, 1e-2], got {resolved['strength']!r}"
            )
        return resolved

    def read_back_options(self):
        """No smoothing fits: the bytes about to be written were not smoothed, and the fits' gate
        (one walk step over 100,000 vertices) is 0.45 s of a 10^6-vertex read-back."""
        return DetectorOptions(cancel_on_vertices=False, cancel_along_rays=False)

    def prepare_suspect(self, suspect_vertices, suspect_faces, original_vertices, original_faces, welded, *,
                        registration=True):
        """Register the suspect onto the original and weld it as the original was
        (:func:`meshmark.suspect.prepare_suspect`)."""
        return prepare_suspect(suspect_vertices, suspect_faces, original_vertices, original_faces, welded,
                               registration=registration)

    def suspect_poses(self, suspect_vertices, suspect_faces, original_vertices, original_faces, welded, *,
                      registration=True):
        """The registered suspect and its poses under the original's symmetries
        (:func:`meshmark.suspect.suspect_poses`)."""
        return suspect_poses(suspect_vertices, suspect_faces, original_vertices, original_faces, welded,
                             registration=registration)

    def layout(self, vertices, faces, params):
        """The original's :class:`~meshmark.layout.Layout` for these parameters."""
        return Layout(vertices, faces, params["sections"], params["level"], params["order"], params["layout"])

    def prepare_original(self, vertices, faces, params):
        """The original's layout with all that detection needs of the original alone made: its
        readable vertices and its first smoothing step (both kept in the layout)."""
        layout = self.layout(vertices, faces, params)
        readable_vertices(layout)
        layout.first_step  # noqa: B018 (made and kept)
        return layout

    def prepare_ahead(self, prepared, options, stop):
        """For a suspect of another connectivity: the smoothing fields along the original's rays
        (:func:`meshmark.resample.smoothing_fields`, at a low priority), needed if the suspect
        looks smoothed after resampling, several seconds at 10^6 vertices. Resampling sets
        ``stop`` once it needs them or knows it does not."""
        if prepared is None or not (options or DetectorOptions()).cancel_along_rays:
            return
        prepared._fields_stop = stop
        smoothing_fields(prepared, stop)

    def embed(self, vertices, faces, key, bits, **params):
        params = self._resolve(params)
        started = time.perf_counter()
        layout = self.layout(vertices, faces, params)
        prepared = time.perf_counter()
        unit = self._unit_change(layout, key, bits, params)
        unit_rms = float(np.sqrt(np.mean(unit**2))) / layout.diagonal
        if not unit_rms > 0:
            raise ParameterError("the mesh gives the watermark nothing to modulate (all coefficients are zero)")
        scale = params["alpha"] if params["alpha"] is not None else params["strength"] / unit_rms
        change = scale * unit
        watermarked = displaced(layout, change)
        done = time.perf_counter()
        # The largest displacement bounds the deviations a genuine copy may show at detection.
        peak = float(np.abs(change).max()) / layout.diagonal
        resolved = {**params, "scale": float(scale), "peak": peak}
        info = {
            "slots": layout.n_slots,
            "slots_per_bit": layout.n_slots / len(bits),
            "sections_used": len(layout.sections),
            "sections_skipped": layout.skipped,
            "centroid": layout.centre.tolist(),
            "timing": {"prepare": prepared - started, "modulate": done - prepared},
            "layout": layout,  # for the read-back's detection (meshmark.api), never saved
        }
        return Embedding(watermarked, resolved, info)

    def _unit_change(self, layout, key, bits, params):
        """Per-vertex norm change of the modulation at unit scale. With ``mask`` the vertices no
        copy lets us read stay still, so the whole budget goes where detection can see it."""
        change = norm_change(layout, pattern(layout, key, bits, params["mode"]))
        if params.get("mask", False):
            change[~readable_vertices(layout)] = 0.0
        return change

    def expected_change(self, layout, key, bits, params):
        """The per-vertex norm change that embedding ``bits`` with ``params`` made."""
        return params["scale"] * self._unit_change(layout, key, bits, params)

    def extract(self, suspect_vertices, suspect_faces, original_vertices, original_faces, key,
                n_bits, params, expected_bits=None, options=None, layout=None):
        started = time.perf_counter()
        layout = layout or self.layout(original_vertices, original_faces, params)
        prepared = time.perf_counter() - started
        sample = self.resample(suspect_vertices, suspect_faces, layout, params, options=options)
        extraction = self.decode(layout, sample, key, n_bits, params, expected_bits)
        extraction.timing = {"prepare": prepared, **sample.timing, **extraction.timing}
        if sample.cancelled:
            extraction.findings["smoothing_cancelled"] = sample.cancelled
        return extraction

    def resample(self, suspect_vertices, suspect_faces, layout, params, readable=None, options=None):
        """The key-independent half of detection (:func:`meshmark.resample.resample`); decode it
        with as many keys as wanted."""
        return resample(suspect_vertices, suspect_faces, layout, params.get("peak", 0.0),
                        options or DetectorOptions(), readable)

    def decode(self, layout, sample, key, n_bits, params, expected_bits=None):
        """Bits, evidence terms and tamper evidence of a resampled suspect for one key."""
        started = time.perf_counter()
        bit_of_slot, chips = slot_assignment(key, layout.n_slots, n_bits)
        weights = filter_weights(layout, chips, params["mode"])
        scores, terms = matched_filter(sample.details, weights, bit_of_slot, n_bits, expected_bits)
        decoded = time.perf_counter()

        # Tamper evidence: how far the suspect lies from the surface we expect, given the bits.
        bits = expected_bits if expected_bits is not None else (scores > 0).astype(np.uint8)
        with np.errstate(over="ignore", invalid="ignore"):
            expected = self.expected_change(layout, key, bits, params)
            watermark_rms = float(np.sqrt(np.mean(expected**2))) / layout.diagonal
        if not watermark_rms <= MAX_WATERMARK_RMS:  # also NaN
            raise ParameterError(
                f"the record's scale {params['scale']:g} means a watermark of {watermark_rms:.1e} of the bbox diagonal, "
                f"far beyond any embedding (at most {MAX_WATERMARK_RMS:g}): the record was edited, or is another mesh's")
        deviation, tolerance = vertex_deviation(sample.deviation, expected, readable=sample.readable,
                                                gone=sample.gone, diagonal=layout.diagonal,
                                                watermark_rms=watermark_rms)
        signs = np.asarray(bits, dtype=float)[bit_of_slot] * 2.0 - 1.0
        agreement = sample.details * weights * signs  # > 0 where a slot agrees with the bit
        sections = section_evidence(layout.sections, layout.slot_bounds, agreement, deviation, tolerance)
        timing = {"decode": decoded - started, "tamper": time.perf_counter() - decoded}
        return Extraction(scores, sample.readable & sample.valid, deviation, tolerance, sections, terms, timing,
                          unit_evidence=sample.details * weights, bit_of_unit=bit_of_slot)
