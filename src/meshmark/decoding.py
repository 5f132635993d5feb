"""Decoding (DESIGN.md detection steps 3-4): bit decisions from a resampled suspect, for one key.

``D``, the level-``L`` details of the suspect's deviation from the original (``resample.py``),
goes through the matched filter of the modulation: each bit's score is the sum, over the slots
that carry it, of ``D`` times the slot's filter weight (``modulation.filter_weights``). The bit
is 1 where the score is positive. With the expected bits known, every slot also gives one
evidence term, a key-drawn fair sign times a magnitude under the null hypothesis, which
``statistics.sign_flip_bound`` turns into a p-value. A copy that carries the pattern with its
sign reversed is read with the sign undone (:func:`undo_polarity`) once the decision says so.

Examples
--------
>>> import numpy as np
>>> scores, terms = matched_filter(np.array([1.0, -2.0, 3.0]), np.array([1.0, 1.0, -1.0]),
...                                np.array([0, 1, 1]), 2, expected_bits=np.array([1, 1]))
>>> scores.tolist(), terms.tolist()
([1.0, -5.0], [1.0, -2.0, -3.0])
"""
from __future__ import annotations

import numpy as np


def matched_filter(details, weights, bit_of_slot, n_bits, expected_bits=None):
    """Per-bit scores, and per-slot evidence terms for ``expected_bits`` (None without them).

    Parameters
    ----------
    details : ndarray (slots,)
        ``D``, the suspect's level-L detail change.
    weights : ndarray (slots,)
        The matched filter's weight of each slot.
    bit_of_slot : ndarray (slots,) int
        Which bit each slot carries.
    n_bits : int
    expected_bits : ndarray (n_bits,) of 0/1, optional
    """
    scores = np.bincount(bit_of_slot, weights=details * weights, minlength=n_bits)
    terms = None
    if expected_bits is not None:
        signs = np.asarray(expected_bits, dtype=float) * 2.0 - 1.0
        # Chips are independent fair signs per slot: every slot is a term.
        terms = details * weights * signs[bit_of_slot]
    return scores, terms


def undo_polarity(scores, direction):
    """The bit scores of a copy whose evidence points ``direction`` (+1 as embedded, -1 for the
    key's pattern with its sign reversed) read with that sign undone; a copy, never the input.

    >>> import numpy as np
    >>> undo_polarity(np.array([2.0, -1.0]), -1).tolist(), undo_polarity(np.array([2.0, -1.0]), 1).tolist()
    ([-2.0, 1.0], [2.0, -1.0])
    """
    scores = np.asarray(scores, dtype=float)
    return -scores if direction < 0 else scores.copy()


def bits_of(scores):
    """The decoded bits: 1 where the score is positive."""
    return (np.asarray(scores) > 0).astype(np.uint8)


def evidence_terms(unit_evidence, bit_of_unit, expected_bits, bits=slice(None)):
    """Evidence terms of the units that carry the bits in ``bits`` (a slice of the payload),
    whose values ``expected_bits`` are known: each unit's evidence times its bit's expected sign.

    Examples
    --------
    >>> import numpy as np
    >>> evidence_terms(np.array([1.0, -2.0, 3.0, 4.0]), np.array([0, 1, 2, 1]), np.array([1, 0]),
    ...                slice(0, 2)).tolist()
    [1.0, 2.0, -4.0]
    """
    start, stop, _ = bits.indices(int(np.max(bit_of_unit)) + 1 if len(bit_of_unit) else 0)
    chosen = (bit_of_unit >= start) & (bit_of_unit < stop)
    signs = np.asarray(expected_bits, dtype=float) * 2.0 - 1.0
    return unit_evidence[chosen] * signs[bit_of_unit[chosen] - start]
