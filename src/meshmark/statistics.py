"""Detection statistics: correlation, bit error rate, and the exact false-positive probability."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import special


def pearson(decoded, expected):
    """Pearson correlation of two +-1 (or 0/1) sequences (paper eq. 16 with the sqrt(A*B)
    denominator; the paper's sqrt(A+B) is a typo). 0 when either sequence is constant."""
    a = np.asarray(decoded, dtype=float)
    b = np.asarray(expected, dtype=float)
    a = a - a.mean()
    b = b - b.mean()
    denominator = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denominator) if denominator > 0 else 0.0


#: p-values below this are printed as "< 1e-300" (below it lie the subnormal doubles and 0.0,
#: where the computed tail has lost its digits).
SMALLEST_PRINTED_P = 1e-300


def format_p_value(p):
    """A p-value for people: ``3.16e-19``; ``< 1e-300`` below the smallest normal doubles
    (where a tail probability underflows to 0.0).

    >>> format_p_value(3.1622e-19), format_p_value(0.0), format_p_value(1.0)
    ('3.16e-19', '< 1e-300', '1.00e+00')
    """
    if p is None:
        return "n/a"
    return f"< {SMALLEST_PRINTED_P:.0e}" if p < SMALLEST_PRINTED_P else f"{p:.2e}"


def bit_error_rate(decoded, expected):
    return float(np.mean(np.asarray(decoded) != np.asarray(expected)))


def false_positive_probability(matching, total):
    """Probability that an unmarked mesh or a wrong key matches at least ``matching`` of
    ``total`` bits: under that hypothesis each decoded bit is a fair coin."""
    if matching <= 0:
        return 1.0
    # bdtrc(k, n, p) = P(X > k) for X ~ Binomial(n, p); scipy.special imports much faster than stats.
    return float(special.bdtrc(matching - 1, total, 0.5))


def bits_needed(total, false_alarm):
    """Smallest number of matching bits whose false-positive probability is <= false_alarm."""
    matching = np.arange(total + 1)
    p = np.where(matching > 0, special.bdtrc(np.maximum(matching - 1, 0), total, 0.5), 1.0)
    ok = np.flatnonzero(p <= false_alarm)
    return int(ok[0]) if len(ok) else total + 1


def calibrate_threshold(length=100, sequences=1000, embedded=500, seed=0):
    """The paper's empirical threshold calibration (section 4): correlations between ``embedded``
    randomly chosen sequences out of ``sequences`` random +-1 sequences of ``length`` and every
    other sequence. Returns the largest correlation seen between different sequences."""
    rng = np.random.default_rng(seed)
    pool = rng.choice([-1.0, 1.0], size=(sequences, length))
    chosen = rng.choice(sequences, size=embedded, replace=False)
    centred = pool - pool.mean(axis=1, keepdims=True)
    centred /= np.linalg.norm(centred, axis=1, keepdims=True)
    correlation = centred[chosen] @ centred.T
    correlation[np.arange(embedded), chosen] = -np.inf
    return float(correlation.max())


def sign_flip_bound(terms, two_sided=False):
    """Upper bound on the false-positive probability of a sum of evidence terms.

    Under the null hypothesis (unmarked mesh, or a key other than the embedder's) each term is
    ``eps * |term|`` with ``eps`` an independent fair sign drawn by the key, whatever the
    magnitudes. Hoeffding's inequality then bounds the self-normalised sum
    ``z = sum(terms) / sqrt(sum(terms**2))``: ``P(z >= t) <= exp(-t**2 / 2)``. The null
    distribution of ``z`` is symmetric (flipping every sign is as likely), so
    ``P(|z| >= t) <= 2 exp(-t**2 / 2)`` holds as exactly: with ``two_sided`` that is the bound,
    and a strongly negative ``z`` (the key's pattern with its sign reversed) is evidence too.
    Returns ``(z, bound)``.

    >>> bool(sign_flip_bound([1.0, 1.0, 1.0, 1.0])[1] == np.exp(-2.0))
    True
    >>> bool(sign_flip_bound([-1.0, -1.0, -1.0, -1.0], two_sided=True)[1] == 2 * np.exp(-2.0))
    True
    """
    terms = np.asarray(terms, dtype=float)
    energy = float(np.sqrt(np.sum(terms**2)))
    if energy == 0:
        return 0.0, 1.0
    z = float(terms.sum() / energy)
    if two_sided:
        return z, float(min(1.0, 2.0 * np.exp(-0.5 * z * z)))
    return z, float(np.exp(-0.5 * z * z)) if z > 0 else 1.0


def two_sided_bit_probability(matching, total):
    """Probability that ``total`` fair coins match the expected bits at least as unevenly as
    ``matching`` do, in either direction (as many or more matches, or as many or more
    mismatches): the exact two-sided binomial tail, ``min(1, 2 P(X >= max(m, n - m)))``.

    >>> two_sided_bit_probability(16, 16) == two_sided_bit_probability(0, 16) == 2.0 ** -15
    True
    >>> two_sided_bit_probability(8, 16)
    1.0
    """
    if total <= 0:
        return 1.0
    return float(min(1.0, 2.0 * false_positive_probability(max(matching, total - matching), total)))


def combined_p_value(*p_values):
    """A valid p-value from several tests of one hypothesis (Bonferroni: k times the smallest)."""
    return float(min(1.0, len(p_values) * min(p_values)))


def threshold(n_bits, false_alarm):
    """The decision threshold at a false-alarm rate: the fewest matching bits (or, for an
    inverted copy, mismatching ones), the equivalent correlation, and the slot-level ``|z|``
    that the two-sided Hoeffding bound needs. Each test alone decides when twice its two-sided
    p-value (Bonferroni over the two) is at most ``false_alarm``."""
    needed = bits_needed(n_bits, false_alarm / 4.0)  # 2 (Bonferroni) x 2 (two-sided) x the tail
    return {
        "false_alarm": false_alarm,
        "min_matching_bits": needed,
        "correlation": 2.0 * needed / n_bits - 1.0,
        "z": float(np.sqrt(2.0 * np.log(4.0 / false_alarm))),
    }


#: The two polarities a detected copy can carry the key's pattern with.
NORMAL, INVERTED = "normal", "inverted"


@dataclass
class Decision:
    """The verdict on one suspect for one key, and the evidence it rests on.

    ``direction`` is the sign of the evidence of the test that decides (the smaller two-sided
    p-value): +1 where the copy agrees with the key's pattern, -1 where it carries the pattern
    with its sign reversed. A detected copy's ``polarity`` says which; ``ber`` and
    ``correlation`` are those of the bits read with that sign undone (the complement of the
    decoded bits for an inverted copy), and of the bits as decoded (``decoded_ber``,
    ``decoded_correlation``) when nothing is detected.
    """

    detected: bool
    p_value: float
    decoded_correlation: float | None
    decoded_ber: float | None
    p_bits: float | None = None
    p_slots: float | None = None
    z: float | None = None
    direction: int = 1

    @property
    def polarity(self):
        """``"normal"`` or ``"inverted"`` for a detected copy, None otherwise (no mark, no sign)."""
        if not self.detected:
            return None
        return INVERTED if self.direction < 0 else NORMAL

    @property
    def inverted(self):
        return self.polarity == INVERTED

    @property
    def ber(self):
        if self.decoded_ber is None or not self.inverted:
            return self.decoded_ber
        return 1.0 - self.decoded_ber

    @property
    def correlation(self):
        if self.decoded_correlation is None or not self.inverted:
            return self.decoded_correlation
        return -self.decoded_correlation

    def with_p_value(self, p_value, false_alarm):
        """The same evidence under another p-value (a Bonferroni correction, a second test),
        detected again against ``false_alarm``."""
        return replace(self, detected=bool(p_value <= false_alarm), p_value=p_value)


def decide(bits, expected_bits, terms, false_alarm, erased=None):
    """The decision rule: detected when the p-value is at most ``false_alarm``.

    The p-value combines (Bonferroni) the exact two-sided binomial tail of the decoded ``bits``
    that match the known ``expected_bits`` and the two-sided Hoeffding bound of the unit-level
    evidence ``terms`` of those bits. Both null distributions are symmetric, so a copy carrying
    the key's pattern with its sign reversed (an attacker's operator with a negative response,
    or ``2 x original - marked``) is detected as surely as one carrying it as embedded, and said
    to be inverted (``Decision.polarity``). Without known bits there is no evidence: not
    detected, p-value 1.

    ``erased`` (a mask of the bits) marks bits whose score is exactly zero (none of their slots
    read anything): the bit test counts only the others. An erased bit decodes as 0 whatever the
    key's bit, so counting it would make an exact unmarked copy's p depend on how many of the
    key's bits are 0; the bits left are fair coins under the null hypothesis, so the tail stays
    exact. ``ber`` and ``correlation`` still count every bit.

    Examples
    --------
    >>> import numpy as np
    >>> bits = np.ones(64, dtype=np.uint8)
    >>> d = decide(bits, bits, np.ones(640), 1e-6)
    >>> d.detected, d.polarity, d.ber, round(-np.log2(d.p_bits)), d.p_value == 2 * min(d.p_bits, d.p_slots)
    (True, 'normal', 0.0, 63, True)
    >>> d = decide(1 - bits, bits, -np.ones(640), 1e-6)
    >>> d.detected, d.polarity, d.ber
    (True, 'inverted', 0.0)
    >>> decide(bits, None, None, 1e-6).detected
    False
    >>> zero = np.zeros(64, dtype=np.uint8)  # an exact unmarked copy: every score 0, every bit 0
    >>> decide(zero, bits, np.zeros(640), 1e-6, erased=np.ones(64, bool)).p_value
    1.0
    """
    if expected_bits is None or terms is None:
        return Decision(False, 1.0, None, None)
    counted = np.ones(len(expected_bits), dtype=bool) if erased is None else ~np.asarray(erased, dtype=bool)
    total = int(counted.sum())
    matching = int(((np.asarray(bits) == np.asarray(expected_bits)) & counted).sum())
    p_bits = two_sided_bit_probability(matching, total)
    z, p_slots = sign_flip_bound(terms, two_sided=True)
    p_value = combined_p_value(p_bits, p_slots)
    # The sign of the evidence that decides; a tie goes to the slots, the finer test.
    if p_slots <= p_bits:
        direction = -1 if z < 0 else 1
    else:
        direction = -1 if 2 * matching < total else 1
    read = Decision(False, 1.0, pearson(bits, expected_bits), bit_error_rate(bits, expected_bits),
                    p_bits, p_slots, z, direction)
    return read.with_p_value(p_value, false_alarm)


def accuse(scores, fingerprints, false_alarm):
    """Which issued copies a suspect derives from: each copy's fingerprint is scored against the
    suspect's per-bit scores with the sign-flip bound, and the p-value is multiplied by the
    number of copies (Bonferroni), so that the chance of accusing any innocent copy stays below
    ``false_alarm``.

    Under "copy c is not in the suspect" its fingerprint bits are fair coins independent of the
    suspect (drawn from the key and c's message), whoever else colluded, so each bound is exact.
    The scores are the detection's with its polarity undone (an inverted copy's negated): that
    sign comes from the pilot, which c's fingerprint does not depend on, so the one-sided bound
    stays exact for every innocent copy.

    Parameters
    ----------
    scores : ndarray (F,)
        The suspect's scores of the fingerprint channel's bits.
    fingerprints : ndarray (copies, F) of 0/1
    false_alarm : float

    Returns
    -------
    list of dict
        Per copy, in input order: ``z``, ``p_false_positive`` (corrected), ``accused``.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> fingerprints = rng.integers(0, 2, (100, 300))
    >>> scores = (fingerprints[7] * 2.0 - 1.0) + rng.normal(0, 1, 300)   # copy 7 leaked
    >>> [i for i, copy in enumerate(accuse(scores, fingerprints, 1e-6)) if copy["accused"]]
    [7]
    """
    scores = np.asarray(scores, dtype=float)
    signs = np.asarray(fingerprints, dtype=float) * 2.0 - 1.0
    energy = float(np.sqrt(np.sum(scores**2)))
    z = signs @ scores / energy if energy > 0 else np.zeros(len(signs))
    bound = np.where(z > 0, np.exp(-0.5 * z * z), 1.0)
    corrected = np.minimum(1.0, len(signs) * bound)
    return [{"z": float(zi), "p_false_positive": float(p), "accused": bool(p <= false_alarm)}
            for zi, p in zip(z, corrected)]


def either(decision, p_other, false_alarm):
    """``decision`` widened by a second, independent test of the same null hypothesis whose
    p-value is ``p_other`` (for a message payload: its keyed tag checks, 2^-32 by chance): the
    Bonferroni p-value of the two, so that either test may decide. The polarity stays the one
    ``decision``'s evidence points to (the message was read with it).

    Examples
    --------
    >>> weak = Decision(False, 1e-3, 0.1, 0.45, 1e-3, 0.4, 1.0)
    >>> either(weak, 2.0 ** -32, 1e-6).detected, either(weak, 2.0 ** -32, 1e-6).p_value == 2 ** -31
    (True, True)
    """
    return decision.with_p_value(combined_p_value(decision.p_value, p_other), false_alarm)
