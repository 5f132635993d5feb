"""Tests of the BNBW transform: exactness, the structure of P and Q, and argument checking."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

from meshmark import _threads, bnbw

ORDERS = [2, 3, 4, 5]


def sequences(order, levels, max_length=400):
    """Ascending sequences from the minimum length up: random, clustered, or with ties."""
    minimum = bnbw.min_length(order, levels)

    @st.composite
    def build(draw):
        n = draw(st.integers(minimum, max_length))
        seed = draw(st.integers(0, 2**32 - 1))
        kind = draw(st.sampled_from(["random", "clustered", "tied", "constant"]))
        rng = np.random.default_rng(seed)
        if kind == "random":
            values = rng.random(n) * 10.0 ** rng.uniform(-6, 6)
        elif kind == "clustered":
            centres = rng.random(3)
            values = centres[rng.integers(0, 3, n)] + 1e-9 * rng.standard_normal(n)
        elif kind == "tied":
            values = rng.integers(0, max(2, n // 5), n).astype(float)
        else:
            values = np.full(n, rng.random())
        return np.sort(values)

    return build()


def relative_error(a, b):
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-300)


@pytest.mark.parametrize("order", ORDERS)
def test_reconstruction_is_exact_over_three_levels(order):
    @settings(max_examples=40, deadline=None)
    @given(sequences(order, 3))
    def check(values):
        knots = bnbw.hartley_judd(values, order)
        coeffs = bnbw.analyze(values, knots, order, levels=3)
        assert relative_error(bnbw.synthesize(coeffs, knots, order), values) <= 1e-12

    check()


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("n", [10**3, 10**4, 10**5])
def test_reconstruction_is_exact_on_long_sequences(order, n):
    values = np.sort(np.random.default_rng(n + order).lognormal(size=n))
    knots = bnbw.hartley_judd(values, order)
    coeffs = bnbw.analyze(values, knots, order, levels=3)
    assert relative_error(bnbw.synthesize(coeffs, knots, order), values) <= 1e-12


@pytest.mark.parametrize("order", ORDERS)
def test_knot_insertion_reproduces_the_coarse_spline(order):
    @settings(max_examples=30, deadline=None)
    @given(sequences(order, 1, max_length=200), st.integers(0, 2**32 - 1))
    def check(values, seed):
        fine = bnbw.hartley_judd(values, order)
        coarse = bnbw.coarsen(fine, order)
        P, _ = bnbw.reconstruction_matrices(coarse, fine, order)
        c = np.random.default_rng(seed).standard_normal(P.shape[1])
        x = np.linspace(0.0, 1.0, 257)
        expected = BSpline(coarse, c, order - 1)(x)
        got = BSpline(fine, P @ c, order - 1)(x)
        assert np.abs(got - expected).max() <= 1e-12 * max(1.0, np.abs(expected).max())

    check()


@pytest.mark.parametrize("order", ORDERS)
def test_q_is_banded_orthogonal_to_p_and_completes_it(order):
    @settings(max_examples=30, deadline=None)
    @given(sequences(order, 1, max_length=150))
    def check(values):
        fine = bnbw.hartley_judd(values, order)
        P, Q = bnbw.reconstruction_matrices(bnbw.coarsen(fine, order), fine, order)
        n = len(values)
        assert P.shape[0] == Q.shape[0] == n
        assert P.shape[1] + Q.shape[1] == n
        assert np.diff(P.tocsr().indptr).max() <= order
        assert np.diff(Q.tocsc().indptr).max() <= order + 1
        scale = np.abs(P).max() * np.abs(Q).max()
        assert np.abs((P.T @ Q).toarray()).max() <= 1e-12 * scale
        full = np.hstack([P.toarray(), Q.toarray()])
        assert np.linalg.matrix_rank(full) == n
        assert np.linalg.matrix_rank(Q.toarray()) == Q.shape[1]

    check()


def test_coefficient_list_is_ordered_like_wavedec():
    values = np.sort(np.random.default_rng(3).random(1000))
    b = bnbw.basis(bnbw.hartley_judd(values), order=4, levels=3)
    coeffs = b.analyze(values)
    assert [len(c) for c in coeffs] == b.shapes
    # coarsest approximation first, then details from coarse to fine: detail lengths grow
    assert len(coeffs[1]) < len(coeffs[2]) < len(coeffs[3])
    assert len(coeffs[0]) + sum(len(c) for c in coeffs[1:]) == len(values)


def test_prebuilt_basis_gives_the_same_coefficients():
    values = np.sort(np.random.default_rng(4).random(500))
    knots = bnbw.hartley_judd(values)
    b = bnbw.basis(knots)
    for got, want in zip(bnbw.analyze(values, b), bnbw.analyze(values, knots)):
        np.testing.assert_array_equal(got, want)


def every_result(knots, values, order, runs=False):
    """Every operator of three levels for packed sequences, the coefficients, the synthesis and
    a detail synthesis (and, with ``runs``, how many runs of Oslo pairs the first level has)."""
    b = bnbw.Bases(knots, order, 3)
    coeffs = b.analyze(values)
    steps = [(s.p_entries, s.p_first, s.q_entries, s.p_cholesky, s.q_cholesky) for s in b._levels]
    out = (steps, coeffs, b.synthesize(coeffs), b.synthesize_detail(coeffs[1]))
    return out + (len(b._levels[0].p_runs),) if runs else out


@pytest.mark.parametrize("order", [2, 3, 4, 5, 6])
def test_results_do_not_depend_on_the_block_size_or_on_the_batching(order, monkeypatch):
    """The operators are built in blocks of rows, windows and columns, and sequences are packed
    end to end; neither may change a single bit."""
    rng = np.random.default_rng(order)
    parts = [np.sort(rng.lognormal(size=n)) for n in (bnbw.min_length(order, 3), 61, 400, 1500)]
    parts.append(np.sort(rng.integers(0, 40, 300).astype(float)))  # ties
    knots = [bnbw.hartley_judd(p, order) for p in parts]
    values = np.concatenate(parts)
    reference = every_result(knots, values, order)
    monkeypatch.setattr(bnbw, "BLOCK", 7)  # many blocks, some of them straddling sequences
    for got, want in zip(arrays_of(every_result(knots, values, order)), arrays_of(reference)):
        np.testing.assert_array_equal(got, want)
    alone = [bnbw.analyze(p, k, order, 3) for p, k in zip(parts, knots)]
    for level in range(4):
        packed = np.concatenate([coeffs[level] for coeffs in alone])
        np.testing.assert_array_equal(packed, reference[1][level])


@pytest.mark.parametrize("order", ORDERS)
def test_oslo_rows_in_pairs_equal_the_gathered_rows(order, monkeypatch):
    """Long sequences' rows of P are computed in pairs from slices, others gathered row by row:
    the two paths give the same bits (the packed sequences here take the pairs with BLOCK 64
    and the gathers with a BLOCK larger than all of them)."""
    rng = np.random.default_rng(10 + order)
    parts = [np.sort(rng.lognormal(size=n)) for n in (3000, 257, 1001)]
    parts.append(np.sort(rng.integers(0, 50, 800).astype(float)))  # ties
    knots = [bnbw.hartley_judd(p, order) for p in parts]

    def rows_of_p():
        b = bnbw.Bases(knots, order, 2)
        return [(s.p_entries, s.p_first) for s in b._levels]

    monkeypatch.setattr(bnbw, "BLOCK", 64)
    paired = rows_of_p()
    monkeypatch.setattr(bnbw, "BLOCK", 1 << 20)
    gathered = rows_of_p()
    for got, want in zip(arrays_of(paired), arrays_of(gathered)):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("order", ORDERS)
def test_shortcuts_of_the_oslo_runs_change_no_bit(order, monkeypatch):
    """Inside the runs of Oslo pairs, P.T P, P.T x and P x leave out the entries known to be
    zero, and Q reads its windows' zero pattern off the run: everything equals the scanning
    path and the path without runs, bit for bit."""
    rng = np.random.default_rng(20 + order)
    parts = [np.sort(rng.lognormal(size=3000)), np.sort(rng.integers(0, 60, 900).astype(float)),
             np.sort(rng.random(3)[rng.integers(0, 3, 1200)] + 1e-9 * rng.standard_normal(1200))]
    knots = [bnbw.hartley_judd(p, order) for p in parts]
    values = np.concatenate(parts)

    def everything():
        return every_result(knots, values, order, runs=True)

    monkeypatch.setattr(bnbw, "BLOCK", 64)  # every sequence has runs of pairs
    with_runs = everything()
    assert with_runs[-1] == len(parts)
    monkeypatch.setattr(bnbw, "_known_windows", lambda *args: None)
    scanned = everything()
    monkeypatch.setattr(bnbw, "BLOCK", 1 << 20)  # no runs: every row gathered, nothing skipped
    without = everything()
    assert without[-1] == 0
    for other in (scanned, without):
        for got, want in zip(arrays_of(other[:-1]), arrays_of(with_runs[:-1])):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("order", ORDERS)
def test_q_windows_meeting_a_zero_pivot_are_eliminated_again_with_pivoting(order, monkeypatch):
    """Q's null vectors come from elimination without pivoting (the windows of P.T are totally
    positive); a window whose natural pivot is zero is done again with partial pivoting. Here
    the equations of every window are put in reverse order, so that the first pivot is zero:
    the null vectors must still be Q's columns."""
    k = order
    values = np.sort(np.random.default_rng(30 + order).lognormal(size=300))
    step = bnbw.basis(bnbw.hartley_judd(values, order), order, 1)._levels[0]
    dense = step.p_matrix().toarray()
    inner = np.arange(k, step.n_detail - k)  # windows away from the clamped ends
    starts = [int(np.flatnonzero(dense[2 * j])[0]) for j in inner]  # a window starts where its first row does
    windows = np.array([dense[2 * j:2 * j + k + 1, s:s + k].T for j, s in zip(inner, starts)])
    system = [[windows[:, k - 1 - c, a].copy() for a in range(k + 1)] for c in range(k)]
    zero = [[not row.any() for row in equation] for equation in system]
    assert zero[0][0]  # the reversed first equation does not touch the first row
    redone = []
    pivoting = bnbw._eliminate_pivoting
    monkeypatch.setattr(bnbw, "_eliminate_pivoting", lambda *args: redone.append(args[3]) or pivoting(*args))
    out = np.empty((k + 1, len(inner)))
    bnbw._eliminate(system, zero, k, len(inner), out)
    assert redone == [len(inner)]
    np.testing.assert_allclose(out, step.q_entries[:, inner], rtol=0, atol=1e-13)


def arrays_of(nested):
    """Arrays of a nested tuple/list, in order."""
    if isinstance(nested, np.ndarray):
        return [nested]
    return [array for item in nested for array in arrays_of(item)]


def _root(array):
    while array.base is not None:
        array = array.base
    return array


@pytest.mark.parametrize("order", ORDERS)
def test_operators_in_one_block_equal_those_allocated_apart(order, monkeypatch):
    """A basis takes its knots and operators from one block (``_Arena``): they are views of it,
    and allocating every array on its own (as with no room left) changes no bit."""
    rng = np.random.default_rng(30 + order)
    parts = [np.sort(rng.lognormal(size=n)) for n in (bnbw.min_length(order, 3), 700, 2500)]
    parts.append(np.sort(rng.integers(0, 40, 400).astype(float)))  # ties
    for knots in ([bnbw.hartley_judd(p, order) for p in parts], [bnbw.hartley_judd(parts[2], order)]):
        values = np.concatenate(parts) if len(knots) > 1 else parts[2]
        b = bnbw.Bases(knots, order, 3)
        b.analyze(values)
        block = _root(b._knots[0])
        arrays = [k for k in b._knots] + [a for s in b._levels
                                          for a in (s.p_entries, s.p_first, s.q_entries, s.p_cholesky, s.q_cholesky)]
        assert all(_root(a) is block for a in arrays)
        in_block = every_result(knots, values, order)
        with monkeypatch.context() as patch:
            patch.setattr(bnbw._Arena, "empty", lambda self, shape, dtype=float, order="C":
                          np.empty(shape, dtype=dtype, order=order))
            apart = every_result(knots, values, order)
        for got, want in zip(arrays_of(in_block), arrays_of(apart)):
            np.testing.assert_array_equal(got, want)


def test_arena_hands_out_aligned_views_and_falls_back_when_full():
    arena = bnbw._Arena(1000)
    a = arena.empty(3)
    b = arena.empty((2, 5)).T  # Fortran order, as the factors take it
    c = arena.empty(4, dtype=np.int64)
    assert all(_root(x) is arena._buffer for x in (a, b, c))
    assert all(x.ctypes.data % bnbw._Arena.ALIGN == 0 for x in (a, b, c))
    assert not np.shares_memory(a, b) and not np.shares_memory(b, c)
    assert b.flags.f_contiguous and b.shape == (5, 2)
    big = arena.empty(1000)  # no room left: an array of its own
    assert big.shape == (1000,) and _root(big) is not arena._buffer


def test_arena_requests_from_threads_get_rooms_of_their_own():
    from concurrent.futures import ThreadPoolExecutor

    arena = bnbw._Arena(8 * 100 * 400 + 64 * 400)
    with ThreadPoolExecutor(4) as pool:
        views = list(pool.map(lambda _: arena.empty(100), range(400)))
    assert all(_root(v) is arena._buffer for v in views)
    starts = sorted(v.ctypes.data for v in views)
    assert all(b - a >= 800 for a, b in zip(starts, starts[1:]))  # no two overlap


@pytest.mark.parametrize("order", ORDERS)
def test_factors_built_with_the_right_hand_sides_equal_those_built_apart(order, monkeypatch):
    """The first analysis builds P.T P with P.T x and Q.T Q with Q.T x in one pass each; a
    basis whose factors were built beforehand computes the right-hand sides on their own. Both
    give the same factors and coefficients, bit for bit, for one and for packed sequences."""
    rng = np.random.default_rng(40 + order)
    parts = [np.sort(rng.lognormal(size=n)) for n in (bnbw.min_length(order, 3), 900, 3000)]
    for block in (16384, 64):
        monkeypatch.setattr(bnbw, "BLOCK", block)
        for knots, values in (([bnbw.hartley_judd(parts[2], order)], parts[2]),
                              ([bnbw.hartley_judd(p, order) for p in parts], np.concatenate(parts))):
            fused = bnbw.Bases(knots, order, 3)
            got = fused.analyze(values)
            apart = bnbw.Bases(knots, order, 3)
            for s in apart._levels:
                s.p_cholesky, s.q_cholesky
            want = apart.analyze(values)
            for x, y in zip(got + [f for s in fused._levels for f in (s.p_cholesky, s.q_cholesky)],
                            want + [f for s in apart._levels for f in (s.p_cholesky, s.q_cholesky)]):
                np.testing.assert_array_equal(x, y)
            for x, y in zip(fused.analyze(values), want):  # and again, with the factors built
                np.testing.assert_array_equal(x, y)


def analysis_results(knots, values, order, eager):
    """Coefficients, synthesis and every operator of a three-level analysis (``Bases``)."""
    b = bnbw.Bases(knots, order, 3, eager=eager)
    coeffs = b.analyze(values)
    steps = [(s.p_entries, s.p_first, s.q_entries, s.p_cholesky, s.q_cholesky) for s in b._levels]
    return coeffs, b.synthesize(coeffs), steps


@pytest.mark.parametrize("order", ORDERS)
def test_analysis_on_two_cores_equals_the_analysis_on_one(order, monkeypatch):
    """A long sequence's analysis builds its operators on two threads (each by the first to ask
    for it); on one core (``MESHMARK_THREADS=1``) one thread builds them in turn. The knots'
    chords are computed a half on each core. Same bits, for one and for packed sequences,
    with P built up front or left to the analysis."""
    rng = np.random.default_rng(60 + order)
    parts = [np.sort(rng.lognormal(size=n)) for n in (bnbw.min_length(order, 3), 900, 3000)]
    monkeypatch.setattr(bnbw, "BLOCK", 64)  # many blocks, as a long sequence has
    monkeypatch.setattr(bnbw, "SECOND_CORE_FROM", 100)
    # Even on a machine of one core (but for MESHMARK_THREADS=1, as _threads.second_core).
    monkeypatch.setattr(bnbw, "second_core", lambda: _threads.pool_threads() != 1)
    monkeypatch.setattr(_threads, "second_core", lambda: _threads.pool_threads() != 1)
    ran = []
    two_cores = bnbw.Bases._analyze_on_two_cores
    monkeypatch.setattr(bnbw.Bases, "_analyze_on_two_cores", lambda self, v: ran.append(1) or two_cores(self, v))
    results = {}
    for threads in ("1", ""):
        monkeypatch.setenv("MESHMARK_THREADS", threads)
        knots = [bnbw.hartley_judd(p, order) for p in parts]
        results[threads] = [knots] + [analysis_results(k, v, order, eager)
                                      for k, v in (([knots[2]], parts[2]), (knots, np.concatenate(parts)))
                                      for eager in (True, False)]
    assert len(ran) == 4  # the four analyses with MESHMARK_THREADS unset, none with it 1
    for got, want in zip(arrays_of(results[""]), arrays_of(results["1"])):
        np.testing.assert_array_equal(got, want)
    monkeypatch.setenv("MESHMARK_THREADS", "")
    for bad, message in ((np.inf, "finite"), (np.nan, "finite"), (-1.0, "ascending")):
        values = parts[2].copy()
        values[-10] = bad  # in the second half
        with pytest.raises(ValueError, match=message):
            bnbw.hartley_judd(values, order)


def test_an_error_on_the_second_thread_is_raised_by_the_analysis(monkeypatch):
    values = np.sort(np.random.default_rng(9).lognormal(size=3000))
    knots = bnbw.hartley_judd(values)
    monkeypatch.setattr(bnbw, "SECOND_CORE_FROM", 100)
    monkeypatch.setattr(bnbw, "second_core", lambda: True)

    def failing(*args, **kwargs):
        raise np.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(bnbw, "_banded_gram_q", failing)  # Q.T Q: built on the second thread
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        bnbw.Bases([knots], 4, 3, eager=False).analyze(values)
    assert not any(t.name.startswith("meshmark-bnbw") for t in __import__("threading").enumerate())


@pytest.mark.skipif(bnbw._PBTRF is None, reason="LAPACK through ctypes not available")
def test_banded_lapack_through_ctypes_equals_scipys_wrappers():
    """The factorisations and solves call LAPACK through ctypes (which releases the GIL): the
    same bits as scipy's wrappers, and the same error for a matrix that is not positive
    definite."""
    import scipy.linalg

    rng = np.random.default_rng(10)
    for bands, n in ((2, 1), (3, 7), (4, 5000)):
        gram = np.asfortranarray(rng.random((bands, n)))
        gram[0] += bands
        want = scipy.linalg.lapack.dpbtrf(gram, lower=1)[0]
        got = bnbw._cholesky(gram.copy(order="F"))
        np.testing.assert_array_equal(got, want)
        right = rng.random(n)
        solved = scipy.linalg.cho_solve_banded((want, True), right, check_finite=False)
        np.testing.assert_array_equal(bnbw._solve(got, right.copy()), solved)
    singular = np.asfortranarray(np.array([[1.0, -1.0, 1.0], [1.0, 1.0, 0.0]]))
    with pytest.raises(np.linalg.LinAlgError, match="2-th leading minor"):
        bnbw._cholesky(singular)


@pytest.mark.parametrize("order", ORDERS)
def test_packed_coarsening_equals_coarsen(order):
    rng = np.random.default_rng(50 + order)
    knots = [bnbw.hartley_judd(np.sort(rng.random(n)), order) for n in (order + 1, order + 2, 57, 400)]
    for group in ([knots[2]], knots):
        lengths = np.array([len(k) - order for k in group])
        coarse, n_coarse = bnbw._coarsen_packed(np.concatenate(group), lengths, order)
        want = [bnbw.coarsen(k, order) for k in group]
        np.testing.assert_array_equal(coarse, np.concatenate(want))
        np.testing.assert_array_equal(n_coarse, [len(w) - order for w in want])


def test_hartley_judd_equals_the_plain_formula():
    """The knots' running sums are kept in the knots' own array; the plain formula (with its
    copies) gives the same bits."""
    rng = np.random.default_rng(8)
    for order in (2, 4, 7):
        for values in (np.sort(rng.lognormal(size=5000)), np.full(40, 3.0), np.sort(rng.integers(0, 5, 300)) * 1.0,
                       np.sort(rng.random(order))):
            n = len(values)
            span = values[-1] - values[0]
            rise = np.diff(values) / span if span > 0 else np.zeros(n - 1)
            cumulative = np.concatenate([[0.0], np.cumsum(np.hypot(1.0 / max(n - 1, 1), rise))])
            positions = np.cumsum(cumulative[order - 1:] - cumulative[:n - order + 1])
            want = np.concatenate([np.zeros(order), positions[:-1] / positions[-1], np.ones(order)])
            np.testing.assert_array_equal(bnbw.hartley_judd(values, order), want)


def test_analyze_then_synthesize_build_the_operators_once_and_notice_changed_knots():
    values = np.sort(np.random.default_rng(6).random(300))
    knots = bnbw.hartley_judd(values)
    coeffs = bnbw.analyze(values, knots)
    built = bnbw._as_basis(knots, 4, 3)
    assert bnbw._as_basis(knots, 4, 3) is built  # synthesize reuses analyze's operators
    np.testing.assert_allclose(bnbw.synthesize(coeffs, knots), values, rtol=0, atol=1e-12)
    other = bnbw.hartley_judd(np.sort(np.random.default_rng(7).random(300)))
    knots[:] = other  # changed in place: the operators of the new knots, not the old ones
    assert bnbw._as_basis(knots, 4, 3) is not built
    np.testing.assert_array_equal(bnbw.synthesize(coeffs, knots), bnbw.synthesize(coeffs, other.copy()))
    assert bnbw._as_basis(knots, 4, 2) is not bnbw._as_basis(knots, 4, 3)  # other levels, other operators


def test_transform_is_linear():
    rng = np.random.default_rng(5)
    values = np.sort(rng.random(300))
    b = bnbw.basis(bnbw.hartley_judd(values))
    other = rng.standard_normal(300)
    combined = b.analyze(2.0 * values - 3.0 * other)
    for c, x, y in zip(combined, b.analyze(values), b.analyze(other)):
        np.testing.assert_allclose(c, 2.0 * x - 3.0 * y, atol=1e-12)


def test_hartley_judd_knots_are_clamped_and_strictly_increasing_with_ties():
    values = np.array([1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 5.0])
    knots = bnbw.hartley_judd(values, order=4)
    assert len(knots) == len(values) + 4
    np.testing.assert_array_equal(knots[:4], 0.0)
    np.testing.assert_array_equal(knots[-4:], 1.0)
    interior = knots[4:-4]
    assert np.all(np.diff(interior) > 0) and interior[0] > 0 and interior[-1] < 1


def test_hartley_judd_is_invariant_to_scaling_and_shifting():
    values = np.sort(np.random.default_rng(6).random(50))
    np.testing.assert_allclose(
        bnbw.hartley_judd(values), bnbw.hartley_judd(1e3 * values + 7.0), atol=1e-13
    )


def test_hartley_judd_spans_follow_the_chords():
    # A big jump in the values gets a wide knot span around it.
    values = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 1.0, 1.01, 1.02, 1.03, 1.04])
    interior = bnbw.hartley_judd(values, order=2)[2:-2]
    spans = np.diff(np.concatenate([[0.0], interior, [1.0]]))
    assert spans.argmax() == 4


def test_coarsen_drops_every_other_interior_knot():
    knots = np.array([0, 0, 0, 0, 0.1, 0.2, 0.3, 0.4, 0.5, 1, 1, 1, 1])
    np.testing.assert_array_equal(bnbw.coarsen(knots, 4), [0, 0, 0, 0, 0.2, 0.4, 1, 1, 1, 1])


@pytest.mark.parametrize("order,levels", [(2, 1), (4, 3), (5, 4)])
def test_minimum_length_works_and_one_less_names_the_minimum(order, levels):
    n = bnbw.min_length(order, levels)
    values = np.sort(np.random.default_rng(7).random(n))
    knots = bnbw.hartley_judd(values, order)
    coeffs = bnbw.analyze(values, knots, order, levels)
    np.testing.assert_allclose(bnbw.synthesize(coeffs, knots, order), values, atol=1e-14)
    short = values[:-1]
    with pytest.raises(ValueError, match=f"at least {n} values"):
        bnbw.analyze(short, bnbw.hartley_judd(short, order), order, levels)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: bnbw.hartley_judd([1.0, 2.0], order=4), "at least 4 values"),
        (lambda: bnbw.hartley_judd([3.0, 2.0, 1.0, 0.0]), "ascending"),
        (lambda: bnbw.hartley_judd([0.0, np.nan, 1.0, 2.0]), "finite"),
        (lambda: bnbw.hartley_judd(np.zeros((3, 3)), order=2), "one-dimensional"),
        (lambda: bnbw.hartley_judd(np.arange(10.0), order=1), "between 2 and 12"),
        (lambda: bnbw.hartley_judd(np.arange(10.0), order=2.5), "integer"),
        (lambda: bnbw.analyze(np.arange(20.0), bnbw.hartley_judd(np.arange(20.0)), levels=0), "at least 1"),
        (lambda: bnbw.analyze(np.arange(19.0), bnbw.hartley_judd(np.arange(20.0))), r"shape \(20,\)"),
        (lambda: bnbw.coarsen([0, 0.5, 1, 1], order=2), "clamped"),
        (lambda: bnbw.coarsen([0, 0, 0.5, 0.5, 1, 1], order=2), "strictly increasing"),
        (lambda: bnbw.coarsen([0, 0, 1, 1], order=2), "at least one interior knot"),
        (lambda: bnbw.synthesize([np.zeros(3)], bnbw.hartley_judd(np.arange(20.0))), "at least 2 arrays"),
    ],
)
def test_invalid_arguments_raise_value_error_saying_what_is_valid(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_synthesize_rejects_wrong_coefficient_shapes():
    values = np.arange(40.0)
    knots = bnbw.hartley_judd(values)
    coeffs = bnbw.analyze(values, knots)
    coeffs[1] = coeffs[1][:-1]
    with pytest.raises(ValueError, match="coefficient shapes must be"):
        bnbw.synthesize(coeffs, knots)


def test_reconstruction_matrices_require_nested_knots():
    fine = bnbw.hartley_judd(np.arange(12.0))
    with pytest.raises(ValueError, match="coarsen"):
        bnbw.reconstruction_matrices(fine, fine)
