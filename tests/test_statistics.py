"""The arithmetic of meshmark.statistics, checked against answers computed independently here.

Binomial tails are summed exactly with ``math.comb`` and ``fractions.Fraction`` (no scipy), the
Hoeffding bound and Bonferroni's correction are evaluated by hand at inputs whose statistic is
known exactly, and correlations are worked out on vectors small enough to do on paper.
"""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from meshmark import statistics


def exact_tail(matching, total):
    """P(X >= matching) for X ~ Binomial(total, 1/2), as an exact fraction."""
    if matching <= 0:
        return Fraction(1)
    return Fraction(sum(math.comb(total, k) for k in range(matching, total + 1)), 2**total)


def integer_pearson(a, b):
    """Pearson correlation from integer sums: (n Sab - Sa Sb) / sqrt((n Saa - Sa^2)(n Sbb - Sb^2))."""
    n = len(a)
    sa, sb = sum(a), sum(b)
    sab = sum(x * y for x, y in zip(a, b))
    saa, sbb = sum(x * x for x in a), sum(y * y for y in b)
    return (n * sab - sa * sb) / math.sqrt((n * saa - sa * sa) * (n * sbb - sb * sb))


# --------------------------------------------------------------------------- exact binomial tail

TOTALS = (1, 2, 7, 16, 32, 64, 100)


@pytest.mark.parametrize("total", TOTALS)
def test_false_positive_probability_is_the_exact_binomial_tail_of_fair_coins(total):
    for matching in range(1, total + 1):
        exact = float(exact_tail(matching, total))
        assert statistics.false_positive_probability(matching, total) == pytest.approx(exact, rel=1e-12)


def test_false_positive_probability_of_all_bits_matching_is_two_to_the_minus_total():
    assert statistics.false_positive_probability(16, 16) == pytest.approx(2.0**-16, rel=1e-12)
    assert statistics.false_positive_probability(64, 64) == pytest.approx(2.0**-64, rel=1e-12)


def test_false_positive_probability_is_one_when_no_match_is_required():
    assert statistics.false_positive_probability(0, 16) == 1.0
    assert statistics.false_positive_probability(-3, 16) == 1.0


def test_false_positive_probability_is_zero_for_more_matches_than_bits():
    assert statistics.false_positive_probability(17, 16) == 0.0


# --------------------------------------------------------------------------- bits needed

FALSE_ALARMS = (0.5, 0.05, 1e-3, 1e-6, 1e-9)


@pytest.mark.parametrize("total", (8, 16, 32, 64, 100))
@pytest.mark.parametrize("false_alarm", FALSE_ALARMS)
def test_bits_needed_is_the_smallest_count_whose_tail_is_within_the_false_alarm_rate(total, false_alarm):
    needed = statistics.bits_needed(total, false_alarm)
    rate = Fraction(false_alarm)  # the float's exact value
    if needed <= total:
        assert exact_tail(needed, total) <= rate
    # One bit fewer is not enough (or, when unreachable, even every bit matching is not enough).
    assert exact_tail(min(needed, total + 1) - 1, total) > rate


def test_bits_needed_is_total_plus_one_when_even_a_perfect_match_is_too_likely():
    # 10 fair coins all agree with probability 2^-10 ~ 1e-3 > 1e-6.
    assert statistics.bits_needed(10, 1e-6) == 11


def test_bits_needed_is_zero_when_any_outcome_is_acceptable():
    assert statistics.bits_needed(16, 1.0) == 0


@pytest.mark.parametrize("total, matching", [(16, 12), (32, 25), (64, 45), (100, 70)])
def test_bits_needed_switches_at_the_tail_value(total, matching):
    # Just above a count's exact tail, that count is enough; just below it, one more bit is needed
    # (exactly at the tail the float tails can be off by an ulp either way).
    tail = float(exact_tail(matching, total))
    assert statistics.bits_needed(total, tail * (1 + 1e-9)) == matching
    assert statistics.bits_needed(total, tail * (1 - 1e-9)) == matching + 1


# --------------------------------------------------------------------------- Hoeffding bound


def test_sign_flip_bound_is_exp_of_minus_half_z_squared_at_z_two():
    # Four equal terms: z = 4 / sqrt(4) = 2, bound exp(-2).
    z, bound = statistics.sign_flip_bound([1.0, 1.0, 1.0, 1.0])
    assert z == pytest.approx(2.0, rel=1e-15)
    assert bound == pytest.approx(math.exp(-2.0), rel=1e-12)


def test_sign_flip_bound_self_normalises_terms_of_unequal_magnitude():
    # 3 + 4 = 7 over sqrt(9 + 16) = 5: z = 1.4, bound exp(-0.98).
    z, bound = statistics.sign_flip_bound(np.array([3.0, 4.0]))
    assert z == pytest.approx(1.4, rel=1e-15)
    assert bound == pytest.approx(math.exp(-0.98), rel=1e-12)


def test_sign_flip_bound_does_not_depend_on_the_scale_of_the_terms():
    terms = np.array([0.5, -0.2, 1.3, 0.7, -0.1])
    z, bound = statistics.sign_flip_bound(terms)
    for scale in (1e-6, 3.0, 1e6):
        scaled_z, scaled_bound = statistics.sign_flip_bound(scale * terms)
        assert scaled_z == pytest.approx(z, rel=1e-12) and scaled_bound == pytest.approx(bound, rel=1e-12)


def test_sign_flip_bound_is_one_when_the_evidence_is_not_positive():
    assert statistics.sign_flip_bound([1.0, -1.0]) == (0.0, 1.0)
    z, bound = statistics.sign_flip_bound([-2.0, -1.0])
    assert z == pytest.approx(-3 / math.sqrt(5), rel=1e-15) and bound == 1.0


def test_the_two_sided_sign_flip_bound_is_twice_the_one_sided_and_the_same_for_reversed_terms():
    terms = np.array([3.0, 4.0])  # z = 1.4
    z, bound = statistics.sign_flip_bound(terms, two_sided=True)
    assert z == pytest.approx(1.4, rel=1e-15) and bound == pytest.approx(2 * math.exp(-0.98), rel=1e-12)
    z, reversed_bound = statistics.sign_flip_bound(-terms, two_sided=True)
    assert z == pytest.approx(-1.4, rel=1e-15) and reversed_bound == bound


def test_the_two_sided_sign_flip_bound_is_capped_at_one():
    assert statistics.sign_flip_bound([1.0, -1.0, 1.0], two_sided=True)[1] == 1.0  # 2 exp(-1/6) > 1
    assert statistics.sign_flip_bound([0.0], two_sided=True) == (0.0, 1.0)


def test_the_two_sided_sign_flip_bound_is_at_least_the_exact_two_sided_null_tail():
    # n equal magnitudes, fair signs: P(|z| >= |2k - n| / sqrt(n)) is P(K >= k) + P(K <= n - k).
    n = 25
    for k in range(0, n + 1):
        terms = [1.0] * k + [-1.0] * (n - k)
        exact = min(Fraction(1), 2 * exact_tail(max(k, n - k), n))
        assert statistics.sign_flip_bound(terms, two_sided=True)[1] >= float(exact), f"{k} of {n} positive terms"


def test_sign_flip_bound_of_no_evidence_is_z_zero_and_bound_one():
    assert statistics.sign_flip_bound([0.0, 0.0, 0.0]) == (0.0, 1.0)
    assert statistics.sign_flip_bound([]) == (0.0, 1.0)


def test_sign_flip_bound_is_at_least_the_exact_null_tail_of_equal_magnitude_terms():
    # With n equal magnitudes and fair signs, k positive terms give z = (2k - n) / sqrt(n), and
    # P(z >= that) is the exact binomial tail P(K >= k): a valid bound must never be below it.
    n = 25
    for k in range(n // 2 + 1, n + 1):
        terms = [1.0] * k + [-1.0] * (n - k)
        z, bound = statistics.sign_flip_bound(terms)
        assert z == pytest.approx((2 * k - n) / math.sqrt(n), rel=1e-12)
        assert bound >= float(exact_tail(k, n)), f"{k} of {n} positive terms"


# --------------------------------------------------------------------------- two-sided bit test


@pytest.mark.parametrize("total", TOTALS)
def test_the_two_sided_bit_probability_is_the_exact_tail_of_as_many_matches_or_mismatches(total):
    for matching in range(total + 1):
        exact = min(Fraction(1), 2 * exact_tail(max(matching, total - matching), total))
        assert statistics.two_sided_bit_probability(matching, total) == pytest.approx(float(exact), rel=1e-12)


def test_all_bits_wrong_is_as_unlikely_as_all_bits_right():
    assert statistics.two_sided_bit_probability(0, 64) == statistics.two_sided_bit_probability(64, 64)
    assert statistics.two_sided_bit_probability(64, 64) == pytest.approx(2.0**-63, rel=1e-12)


# --------------------------------------------------------------------------- Bonferroni


def test_combined_p_value_is_the_number_of_tests_times_the_smallest():
    assert statistics.combined_p_value(0.01, 0.3) == pytest.approx(0.02, rel=1e-15)
    assert statistics.combined_p_value(0.3, 0.01) == pytest.approx(0.02, rel=1e-15)
    assert statistics.combined_p_value(0.2, 0.05, 0.5) == pytest.approx(0.15, rel=1e-15)


def test_combined_p_value_is_capped_at_one():
    assert statistics.combined_p_value(0.7, 0.9) == 1.0
    assert statistics.combined_p_value(1.0, 1.0, 1.0) == 1.0


def test_combined_p_value_of_a_single_test_is_that_test():
    assert statistics.combined_p_value(0.004) == pytest.approx(0.004, rel=1e-15)


# --------------------------------------------------------------------------- Pearson and BER


def test_pearson_of_small_bit_vectors_matches_the_hand_computation():
    # n = 4, Sa = 3, Sb = 2, Sab = 2, Saa = 3, Sbb = 2: (8 - 6) / sqrt(3 * 4) = 1 / sqrt(3).
    decoded, expected = [1, 0, 1, 1], [1, 0, 0, 1]
    assert statistics.pearson(decoded, expected) == pytest.approx(1 / math.sqrt(3), rel=1e-12)
    assert statistics.pearson(decoded, expected) == pytest.approx(integer_pearson(decoded, expected), rel=1e-12)


def test_pearson_is_the_same_for_zero_one_and_plus_minus_one_bits():
    bits_a, bits_b = [1, 0, 0, 1, 1, 0, 1], [1, 1, 0, 1, 0, 0, 0]
    signs_a, signs_b = [2 * x - 1 for x in bits_a], [2 * x - 1 for x in bits_b]
    expected = integer_pearson(bits_a, bits_b)
    assert statistics.pearson(bits_a, bits_b) == pytest.approx(expected, rel=1e-12)
    assert statistics.pearson(signs_a, signs_b) == pytest.approx(expected, rel=1e-12)


def test_pearson_is_one_for_equal_and_minus_one_for_opposite_sequences():
    sequence = np.array([1, -1, -1, 1, 1])
    assert statistics.pearson(sequence, sequence) == pytest.approx(1.0, rel=1e-12)
    assert statistics.pearson(sequence, -sequence) == pytest.approx(-1.0, rel=1e-12)


def test_pearson_is_zero_when_a_sequence_is_constant():
    assert statistics.pearson([1, 1, 1, 1], [1, 0, 1, 0]) == 0.0
    assert statistics.pearson([1, 0, 1, 0], [0, 0, 0, 0]) == 0.0


def test_bit_error_rate_is_the_share_of_differing_bits():
    assert statistics.bit_error_rate([1, 0, 1, 1], [1, 1, 1, 0]) == 0.5
    assert statistics.bit_error_rate([1, 0, 1], [1, 0, 1]) == 0.0
    assert statistics.bit_error_rate(np.array([0, 0, 0, 1, 1]), np.array([1, 0, 0, 1, 1])) == pytest.approx(0.2)


# --------------------------------------------------------------------------- threshold calibration


def test_calibrate_threshold_is_reproducible_for_a_seed():
    assert statistics.calibrate_threshold(seed=7) == statistics.calibrate_threshold(seed=7)
    assert statistics.calibrate_threshold(seed=7) != statistics.calibrate_threshold(seed=8)


def test_calibrate_threshold_default_is_unchanged():
    # The paper's setting (100-long sequences, 500 of 1000 embedded, seed 0); a refactor must not
    # move it.
    assert statistics.calibrate_threshold() == pytest.approx(0.47715039281919486, rel=1e-9)


def test_calibrate_threshold_is_the_largest_correlation_between_different_sequences():
    # Redraw the same pool and choice (the pool first, then the embedded ones) and take the
    # maximum of integer-sum Pearson correlations over every pair of different sequences.
    length, sequences, embedded, seed = 16, 20, 5, 3
    rng = np.random.default_rng(seed)
    pool = rng.choice([-1, 1], size=(sequences, length)).astype(int).tolist()
    chosen = rng.choice(sequences, size=embedded, replace=False).tolist()
    expected = max(integer_pearson(pool[i], pool[j]) for i in chosen for j in range(sequences) if j != i)
    got = statistics.calibrate_threshold(length=length, sequences=sequences, embedded=embedded, seed=seed)
    assert got == pytest.approx(expected, rel=1e-12)


def test_calibrate_threshold_falls_as_the_sequences_get_longer():
    # Chance correlations of random +-1 sequences shrink like 1 / sqrt(length).
    short, long = (statistics.calibrate_threshold(length=n, sequences=200, embedded=100) for n in (50, 800))
    assert 0 < long < short < 1
    assert short == pytest.approx(long * 4, rel=0.5)


# --------------------------------------------------------------------------- the decision rule


def test_threshold_gives_the_fewest_matching_bits_and_the_z_the_combined_two_sided_bound_needs():
    n_bits, false_alarm = 64, 1e-6
    # Bits alone decide when 2 (Bonferroni) x 2 (two-sided) x P(X >= m) <= false_alarm.
    needed = next(m for m in range(n_bits + 2) if m > n_bits or 4 * exact_tail(m, n_bits) <= Fraction(false_alarm))
    threshold = statistics.threshold(n_bits, false_alarm)
    assert threshold["false_alarm"] == false_alarm and threshold["min_matching_bits"] == needed
    # m matches of n +-1 bits: sum(a * b) / n = (m - (n - m)) / n.
    assert threshold["correlation"] == pytest.approx((2 * needed - n_bits) / n_bits, rel=1e-12)
    # Bonferroni over two two-sided tests: 2 x 2 exp(-z^2 / 2) = false_alarm.
    assert 4 * math.exp(-threshold["z"] ** 2 / 2) == pytest.approx(false_alarm, rel=1e-9)
    # And the decision agrees: that many matching bits detect, one fewer do not (no slot evidence).
    expected = np.ones(n_bits, dtype=np.uint8)
    for matching, detected in ((needed, True), (needed - 1, False)):
        bits = expected.copy()
        bits[matching:] = 0
        assert statistics.decide(bits, expected, [0.0], false_alarm).detected is detected


def test_decide_combines_the_two_sided_bit_tail_and_hoeffding_bound_by_bonferroni():
    expected = np.array([1, 0] * 8, dtype=np.uint8)
    bits = expected.copy()
    bits[:4] ^= 1  # 12 of 16 bits match
    terms = np.ones(9)  # z = 9 / 3 = 3
    p_bits, p_slots = 2 * float(exact_tail(12, 16)), 2 * math.exp(-4.5)
    p_value = 2 * min(p_bits, p_slots)
    decision = statistics.decide(bits, expected, terms, false_alarm=0.05)
    assert decision.p_bits == pytest.approx(p_bits, rel=1e-12)
    assert decision.z == pytest.approx(3.0, rel=1e-15) and decision.p_slots == pytest.approx(p_slots, rel=1e-12)
    assert decision.p_value == pytest.approx(p_value, rel=1e-12)
    assert decision.ber == 0.25 and decision.polarity == "normal"
    assert decision.correlation == pytest.approx(integer_pearson(bits.tolist(), expected.tolist()), rel=1e-12)
    assert decision.detected is True
    assert statistics.decide(bits, expected, terms, false_alarm=p_value * (1 - 1e-9)).detected is False


def test_a_reversed_copy_is_detected_with_the_same_p_value_and_read_inverted_with_the_sign_undone():
    expected = np.array([1, 0] * 8, dtype=np.uint8)
    bits = expected.copy()
    bits[:4] ^= 1  # 12 of 16 match; reversed, 12 of 16 mismatch
    terms = np.ones(9)
    normal = statistics.decide(bits, expected, terms, false_alarm=0.05)
    reversed_ = statistics.decide(1 - bits, expected, -terms, false_alarm=0.05)
    assert reversed_.p_value == normal.p_value and reversed_.detected
    assert reversed_.polarity == "inverted" and reversed_.z == -normal.z
    # Read with the sign undone: the BER and correlation of the complement, as for the normal copy.
    assert reversed_.ber == normal.ber == 0.25 and reversed_.correlation == pytest.approx(normal.correlation)


def test_an_undetected_copy_has_no_polarity_and_keeps_its_bits_as_decoded():
    expected = np.array([1, 0] * 8, dtype=np.uint8)
    bits = 1 - expected
    bits[:6] = expected[:6]  # 6 of 16 match
    decision = statistics.decide(bits, expected, [-1.0, 1.0, -1.0], false_alarm=1e-6)
    assert not decision.detected and decision.polarity is None and decision.direction == -1
    assert decision.ber == pytest.approx(10 / 16)


def test_the_polarity_is_the_sign_of_the_test_that_decides():
    expected = np.ones(64, dtype=np.uint8)
    # Every bit right (p_bits 2^-63), slot evidence weakly against (|z| = 1): the bits decide.
    decision = statistics.decide(expected, expected, [1.0, -1.0, -1.0, -1.0], false_alarm=1e-6)
    assert decision.detected and decision.polarity == "normal"
    # Bits even (p_bits 1), slot evidence strongly against: the slots decide.
    bits = expected.copy()
    bits[::2] = 0
    decision = statistics.decide(bits, expected, -np.ones(100), false_alarm=1e-6)
    assert decision.detected and decision.polarity == "inverted" and decision.ber == 0.5


def test_a_bonferroni_correction_that_ends_a_detection_restores_the_bits_as_decoded():
    expected = np.array([1, 0] * 8, dtype=np.uint8)
    decision = statistics.decide(1 - expected, expected, -np.ones(100), false_alarm=1e-6)
    assert decision.inverted and decision.ber == 0.0 and decision.correlation == 1.0
    weaker = decision.with_p_value(1e-3, 1e-6)
    assert not weaker.detected and weaker.polarity is None and weaker.ber == 1.0 and weaker.correlation == -1.0
    assert weaker.with_p_value(1e-9, 1e-6).ber == 0.0


def test_decide_without_known_bits_has_no_evidence():
    bits = np.ones(64, dtype=np.uint8)
    failed = statistics.decide(bits, None, None, 1e-6)
    assert failed.detected is False and failed.p_value == 1.0


def test_erased_bits_are_left_out_of_the_bit_test_and_the_rest_keep_their_tail():
    expected = np.array([0, 1] * 32, dtype=np.uint8)
    decoded = expected.copy()
    erased = np.zeros(64, dtype=bool)
    erased[:32] = True
    decoded[:32] = 0  # an erased bit reads 0 whatever the key's bit
    decision = statistics.decide(decoded, expected, [0.0], 1e-6, erased=erased)
    # 32 counted bits, all matching: the two-sided tail of 32 fair coins, not of 64.
    assert decision.p_bits == statistics.two_sided_bit_probability(32, 32)
    # BER still counts every bit the user asked about.
    assert decision.ber == statistics.bit_error_rate(decoded, expected)
