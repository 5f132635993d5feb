"""Biorthogonal nonuniform B-spline wavelets (BNBW) on one-dimensional sequences.

The transform of Pan and Yao as used by the meshmark paper (section 2.2 and appendix), with the
gaps filled as ``DESIGN.md`` describes. It knows nothing about meshes: arrays in, arrays out, in the
manner of PyWavelets' ``wavedec``/``waverec``.

A sequence of ``n`` values is read as the control coefficients of a spline of order ``k`` (degree
``k - 1``) on a clamped knot vector of length ``n + k``. One analysis step drops every other interior
knot: the coarse spline space is nested in the fine one, ``P`` (knot insertion) maps coarse
coefficients to fine ones, and ``Q`` spans a complement with ``P.T @ Q = 0`` (orthogonality in the
discrete l2 norm of coefficient vectors). Then ``fine = P @ coarse + Q @ detail`` and analysis is the
pair of banded least-squares problems ``(P.T P) coarse = P.T fine`` and ``(Q.T Q) detail = Q.T fine``.

Everything is O(n): ``P`` is built row by row with the Oslo algorithm (vectorised over all rows),
column ``j`` of ``Q`` is the null vector of the ``(k + 1)``-row window of ``P.T`` starting at fine row
``2j`` (exactly ``k`` coarse columns touch that window, so the null vector is unique up to sign and
scale; it is normalised to unit length with a positive last entry), and both Gram matrices are
factorised by banded Cholesky.

Many sequences of different lengths (one per section of a mesh) are transformed at once by
:class:`Bases`: packed end to end, their operators are block diagonal, so one batch of whole-array
operations builds and applies them all, with the same results as one sequence at a time. Only
what is used is built: reading or writing only the coarsest details (:meth:`Bases.analyze_detail`,
:meth:`Bases.synthesize_detail`) needs ``Q`` at the coarsest level alone, and synthesis needs no
Cholesky factor, so the cost hardly grows with the number of levels.

A long sequence (``SECOND_CORE_FROM`` values or more) is analysed on two threads where the
process may use two cores (:func:`meshmark._threads.second_core`): LAPACK, called through ctypes,
and numpy's arithmetic release the GIL. The results are the same bits on one thread or two.

Examples
--------
>>> import numpy as np
>>> from meshmark import bnbw
>>> values = np.sort(np.random.default_rng(0).random(100))
>>> knots = bnbw.hartley_judd(values)
>>> coeffs = bnbw.analyze(values, knots, levels=3)
>>> [len(c) for c in coeffs]
[16, 12, 24, 48]
>>> bool(np.allclose(bnbw.synthesize(coeffs, knots), values))
True
"""
from __future__ import annotations

import bisect
import threading
import weakref

import numpy as np
import scipy.linalg
import scipy.sparse

from ._threads import on_threads, second_core

__all__ = [
    "hartley_judd",
    "coarsen",
    "reconstruction_matrices",
    "analyze",
    "synthesize",
    "min_length",
    "basis",
    "Basis",
    "Bases",
]

MIN_ORDER = 2
MAX_ORDER = 12
# Rows (or windows, or columns) per block of the operator builds: the temporaries of a block
# stay in cache, and every result is computed the same way whatever the block size.
BLOCK = 16384
# Values from which an analysis builds its operators on two cores, and the knots' chords are
# computed a half on each. Measured by hand (hartley_judd + analyze + synthesize, best of 15,
# one thread against two): 10^5 values now gained, now lost (31-34 ms against 25-38 ms),
# 2x10^5 gained (58-65 against 44-61 ms), 5x10^5 and 10^6 gain a quarter to a third.
SECOND_CORE_FROM = 200_000


def min_length(order=4, levels=3):
    """Shortest sequence that ``levels`` analysis steps of this ``order`` accept.

    Every level must keep at least one interior knot to drop, so a sequence needs
    ``order + 2 ** (levels - 1)`` values.

    Examples
    --------
    >>> min_length(4, 3)
    8
    """
    _check_order(order)
    _check_levels(levels)
    return order + 2 ** (levels - 1)


def hartley_judd(values, order=4):
    """Clamped knot vector on [0, 1] for an ascending sequence, by Hartley-Judd placement.

    The control polygon is ``(i * h, values[i])`` with ``h = (max - min) / (n - 1)``, so the knots
    do not change when the values are scaled or shifted. Each knot span is proportional to the sum
    of ``order - 1`` consecutive chord lengths of that polygon. The horizontal step ``h`` floors
    every chord, so repeated values (zero vertical chords) still give strictly increasing interior
    knots; a constant sequence gets uniform knots.

    Parameters
    ----------
    values : array_like, shape (n,)
        Ascending (non-decreasing), finite values, ``n >= order``.
    order : int, optional
        Spline order ``k`` (degree ``k - 1``), 2 to 12. Default 4 (cubic).

    Returns
    -------
    knots : ndarray, shape (n + order,)
        ``order`` zeros, ``n - order`` strictly increasing interior knots in (0, 1), ``order`` ones.

    Examples
    --------
    >>> hartley_judd([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], order=4).round(3).tolist()
    [0.0, 0.0, 0.0, 0.0, 0.333, 0.667, 1.0, 1.0, 1.0, 1.0]
    """
    _check_order(order)
    values = np.asarray(values, dtype=float)
    if values.ndim != 1:
        raise ValueError(f"values must be one-dimensional, got shape {values.shape}")
    n = len(values)
    if n < order:
        raise ValueError(f"a spline of order {order} needs at least {order} values, got {n}")
    if not (np.isfinite(values[0]) and np.isfinite(values[-1])):
        raise ValueError("values must be finite (no NaN or Inf)")
    span = values[-1] - values[0]
    chords = np.empty(n - 1)

    def chords_of(part):
        # The chords of some steps, in place of the steps; False if one is negative or NaN.
        step = np.subtract(values[part.start + 1:part.stop + 1], values[part], out=chords[part])
        if not np.all(step >= 0):
            return False
        if span > 0:
            np.divide(step, span, out=step)
        else:
            step.fill(0.0)
        np.hypot(1.0 / max(n - 1, 1), step, out=step)
        return True

    # A long sequence's chords half on each core (on_threads: where the process may use two),
    # np.hypot being most of the time (some 10 ns a value).
    half = (n - 1) // 2 if n >= SECOND_CORE_FROM else 0
    parts = [slice(0, half), slice(half, n - 1)] if half else [slice(0, n - 1)]
    # Ascending steps (none NaN) between finite ends: every value finite, in one pass fewer.
    if not all(on_threads([lambda part=part: chords_of(part) for part in parts])):
        if not np.all(np.isfinite(values)):
            raise ValueError("values must be finite (no NaN or Inf)")
        raise ValueError("values must be ascending (sort them first)")
    # Sums written in place of the arrays they are built from (no concatenated copies, and
    # the chords' running sums in the knots' own array: one fresh array fewer).
    knots = np.empty(n + order)
    cumulative = knots[:n]
    cumulative[0] = 0.0
    np.cumsum(chords, out=cumulative[1:])
    spans = np.subtract(cumulative[order - 1 :], cumulative[: n - order + 1], out=chords[: n - order + 1])
    positions = np.cumsum(spans, out=spans)
    knots[:order] = 0.0
    np.divide(positions[:-1], positions[-1], out=knots[order:n])
    knots[n:] = 1.0
    return knots


def coarsen(knots, order=4):
    """Nested coarser knot vector: every other interior knot dropped, starting with the first.

    With ``M`` interior knots, the coarse vector keeps the ``M // 2`` knots at odd positions, so a
    step of analysis yields ``M - M // 2`` detail coefficients. Dropping the first interior knot is
    what makes every ``(order + 1)``-row window of ``P.T`` starting at an even fine row touch
    exactly ``order`` coarse coefficients, which the construction of ``Q`` relies on.

    Parameters
    ----------
    knots : array_like
        Clamped knot vector with at least one strictly increasing interior knot.
    order : int, optional
        Spline order, 2 to 12. Default 4.

    Returns
    -------
    coarse : ndarray

    Examples
    --------
    >>> coarsen([0, 0, 0.2, 0.4, 0.6, 0.8, 1, 1], order=2)
    array([0. , 0. , 0.4, 0.8, 1. , 1. ])
    """
    knots = _check_knots(knots, order)
    if len(knots) - 2 * order < 1:
        raise ValueError("coarsen needs a knot vector with at least one interior knot")
    interior = knots[order:-order]
    return np.concatenate([knots[:order], interior[1::2], knots[-order:]])


def _starts(lengths):
    """First index of each of several sequences packed end to end."""
    return np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)


def _coarsen_packed(fine, n_fine, order, empty=np.empty):
    """:func:`coarsen` of several knot vectors packed end to end (vector ``s`` holds
    ``n_fine[s] + order`` knots). Returns the packed coarse knots (in an array from ``empty``)
    and the coarse lengths."""
    n_coarse = order + (n_fine - order) // 2
    out = empty(int(n_coarse.sum()) + order * len(n_fine))
    if len(n_fine) == 1:  # one sequence: three copies into place, no pieces to join
        m = int(n_coarse[0]) - order
        out[:order] = fine[:order]
        out[order:order + m] = fine[order + 1:len(fine) - order:2]
        out[order + m:] = fine[len(fine) - order:]
        return out, n_coarse
    pieces = np.split(fine, np.cumsum(n_fine + order)[:-1])
    coarse = [np.concatenate([k[:order], k[order:-order][1::2], k[-order:]]) for k in pieces]
    return np.concatenate(coarse, out=out), n_coarse


class _Arena:
    """One allocation for the operators of a basis, handed out as arrays on request.

    The operators of a long sequence are some 170 bytes per value (order 4, three levels), first
    written when built, and memory fresh from the system costs more to touch the first time
    than to compute in (the kernel maps and zeroes every page). One large block holds them all: the kernel backs it
    with 2 MB pages where it can (transparent huge pages; numpy asks for them on large arrays),
    some 4 x cheaper per byte than the 4 kB pages of smaller blocks (10^6 values, by hand:
    0.23 ns per byte for a fresh 32 MB array against 0.6-0.7 for fresh 4 MB ones). Room
    reserved for an operator never built is never touched, so it costs no memory. Requests
    beyond the room left get arrays of their own.

    Parameters
    ----------
    nbytes : int
        Room to reserve.
    """

    ALIGN = 64  # every array on a cache line

    def __init__(self, nbytes):
        self._buffer = np.empty(max(int(nbytes), 0), dtype=np.uint8)
        self._address = self._buffer.ctypes.data
        self._used = 0
        # Two threads may build operators of one basis at once (a layout made on a second
        # core): each request gets its own room.
        self._lock = threading.Lock()

    def empty(self, shape, dtype=float, order="C"):
        """An uninitialised array from the arena (``np.empty``'s arguments)."""
        dtype = np.dtype(dtype)
        shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        with self._lock:
            address = self._address + self._used
            start = self._used + (-address) % self.ALIGN  # aligned in memory, not only in the block
            if start + nbytes > self._buffer.size:
                return np.empty(shape, dtype=dtype, order=order)
            self._used = start + nbytes
        return self._buffer[start:start + nbytes].view(dtype).reshape(shape, order=order)

    @staticmethod
    def size(order, n_fine, n_coarse, sequences=1):
        """Bytes a level takes: its coarse knots, ``P`` (entries and first columns), ``Q`` and
        the two factors (and for alignment a little more)."""
        n_detail = n_fine - n_coarse
        floats = order * n_fine + (order + 1) * n_detail + order * n_coarse + (order // 2 + 1) * n_detail
        floats += n_coarse + order * sequences
        return 8 * (floats + n_fine) + 8 * _Arena.ALIGN


class _Level:
    """One analysis step of one or more sequences packed end to end, in banded form.

    The operators of packed sequences are block diagonal, so one set of whole-array numpy
    operations serves all sequences at once. Entries are stored one contiguous vector per band
    position. Only ``P`` is built up front: ``Q`` and the two Cholesky factors are built on first
    use, because reading or writing only the coarsest details needs ``Q`` at that level alone and
    no factor at all for synthesis.

    Every operator, ``P`` included, is built on first use and kept (:func:`_kept`).

    Parameters
    ----------
    coarse, fine : ndarray
        Packed knot vectors, ``coarse`` the packed :func:`coarsen` of ``fine``.
    n_fine, n_coarse : ndarray of int
        Number of values of each sequence on the fine and on the coarse knots.
    order : int
    arena : _Arena, optional
        Where the operators' arrays are allocated (by default each on its own).
    """

    def __init__(self, coarse, fine, n_fine, n_coarse, order, arena=None):
        self.order = order
        self.n_fine = int(n_fine.sum())
        self.n_coarse = int(n_coarse.sum())
        self._empty = np.empty if arena is None else arena.empty
        self._knots = (coarse, fine, n_fine, n_coarse)
        self._made = {}  # the operators built so far, by name (_kept)
        n_detail = n_fine - n_coarse
        self._sizes = (n_fine, n_detail)
        self.single = len(n_fine) == 1  # windows 0, 2, 4, ...: strided slices, no index arrays
        # A window in the middle of the longest sequence shows the typical index pattern.
        longest = int(np.argmax(n_detail))
        self.typical = int(_starts(n_detail)[longest] + n_detail[longest] // 2)

    # P[i, p_first[i] + c] = p_entries[c, i]; column j of Q covers fine rows
    # window[j] .. window[j] + order: Q[window[j] + a, j] = q_entries[a, j].
    @property
    def p_entries(self):
        return self._p[0]

    @property
    def p_first(self):
        return self._p[1]

    @property
    def p_runs(self):
        return self._p[2]

    @property
    def _p(self):
        return _kept(self._made, "p", lambda: _knot_insertion_rows(*self._knots, self.order, self._empty))

    # Built when first used, and in closed form for one sequence (the packed form costs some
    # 15 ms at 10^6).
    @property
    def window(self):
        return _kept(self._made, "window", self._window)

    def _window(self):
        if self.single:
            return 2 * np.arange(self.n_detail)
        n_fine, _ = self._sizes
        sequence, local = self._local
        return _starts(n_fine)[sequence] + 2 * local

    @property
    def remaining(self):
        """Later windows of the same sequence, ``remaining[j]`` for window ``j``."""
        return _kept(self._made, "remaining", self._remaining)

    def _remaining(self):
        if self.single:
            return np.arange(self.n_detail - 1, -1, -1)
        _, n_detail = self._sizes
        sequence, local = self._local
        return n_detail[sequence] - 1 - local

    @property
    def _local(self):
        return _kept(self._made, "local", self._local_numbers)

    def _local_numbers(self):
        n_fine, n_detail = self._sizes
        sequence = np.repeat(np.arange(len(n_fine)), n_detail)
        return sequence, np.arange(len(sequence)) - _starts(n_detail)[sequence]

    @property
    def n_detail(self):
        return self.n_fine - self.n_coarse

    @property
    def q_entries(self):
        return _kept(self._made, "q_entries", self._q_entries)

    def _q_entries(self):
        # One sequence's windows as a range (len, slices and items are all that is read).
        window = range(0, 2 * self.n_detail, 2) if self.single else self.window
        return _detail_columns(self.p_entries, self.p_first, window, self.typical, self.order, self.p_runs,
                               self._empty)

    @property
    def p_cholesky(self):
        return _kept(self._made, "p_cholesky", lambda: _cholesky(_banded_gram_p(
            self.p_entries, self.p_first, self.column_terms, self.n_coarse, self.order, self._empty)))

    @property
    def q_cholesky(self):
        return _kept(self._made, "q_cholesky", lambda: _cholesky(_banded_gram_q(
            self.q_entries, None if self.single else self.remaining, self.order, self._empty)))

    def p_matrix(self):
        k = self.order
        columns = self.p_first[:, None] + np.arange(k)
        indptr = np.arange(0, self.n_fine * k + 1, k)
        p = scipy.sparse.csr_matrix(
            (self.p_entries.T.ravel(), columns.ravel(), indptr), shape=(self.n_fine, self.n_coarse)
        )
        p.eliminate_zeros()
        return p

    def q_matrix(self):
        k = self.order
        m = self.n_detail
        rows = self.window[:, None] + np.arange(k + 1)
        indptr = np.arange(0, m * (k + 1) + 1, k + 1)
        q = scipy.sparse.csc_matrix(
            (self.q_entries.T.ravel(), rows.ravel(), indptr), shape=(self.n_fine, m)
        )
        q.eliminate_zeros()
        return q

    def p_times(self, coarse):
        out = np.empty(self.n_fine)
        done = 0
        for row0, row1, nonzero, _, _ in self.p_runs:
            self._p_times_gathered(coarse, done, row0, out)
            self._p_times_paired(coarse, row0, row1, nonzero, out)
            done = row1
        self._p_times_gathered(coarse, done, self.n_fine, out)
        return out

    def _p_times_gathered(self, coarse, row0, row1, out):
        for b0 in range(row0, row1, BLOCK):
            b1 = min(b0 + BLOCK, row1)
            first = self.p_first[b0:b1]
            block = np.zeros(b1 - b0)
            for c in range(self.order):
                term = np.take(coarse[c:], first)  # coarse[first + c] without the index sum
                term *= self.p_entries[c, b0:b1]
                block += term
            out[b0:b1] = block

    def _p_times_paired(self, coarse, row0, row1, nonzero, out):
        # Rows in pairs (a run of the Oslo pairs): each parity's coarse terms are slices, and
        # the terms known to be exactly zero are left out. Otherwise as gathered: the same
        # products added in the same order, and a sum that starts at +0 never holds -0, so
        # adding +-0 would change no bit.
        f0 = int(self.p_first[row0])
        count = (row1 - row0) // 2
        half = max(BLOCK // 2, 1)
        for t0 in range(0, count, half):
            t1 = min(t0 + half, count)
            for e in range(2):
                rows = slice(row0 + 2 * t0 + e, row0 + 2 * t1, 2)
                block = np.zeros(t1 - t0)
                for c in range(self.order):
                    if nonzero[e, c]:
                        term = coarse[f0 + t0 + c:f0 + t1 + c] * self.p_entries[c, rows]
                        block += term
                out[rows] = block

    @property
    def column_terms(self):
        return _kept(self._made, "column_terms",
                     lambda: _column_terms(self.p_entries, self.p_first, self.n_coarse, self.order, self.p_runs))

    def p_transpose_times(self, fine):
        # Coarse column p_first + c collects entry c of each row: a weighted histogram.
        out = _zeros(self.n_coarse)
        for term in self.column_terms:
            _transpose_term(self.p_entries, self.p_first, term, fine, out)
        return out

    def _rows(self, a):
        """Fine rows ``window + a``: a strided slice for one sequence, else an index array."""
        if self.single:
            return slice(a, a + 2 * self.n_detail - 1, 2)
        return self.window + a

    def q_times(self, detail):
        if self.single:
            return self._q_times_single(detail)
        out = _zeros(self.n_fine)
        for a in range(self.order + 1):
            out[self._rows(a)] += self.q_entries[a] * detail
        return out

    def _q_times_single(self, detail, out=None):
        # Fine row 2 t + e collects q[a, j] * detail[j] for j = t - (a - e) / 2, the a of its
        # parity ascending, as the unblocked sum does; a block of rows at a time stays in cache.
        # With ``out`` (P x), each row's sum is added to it: P x + Q x without two more arrays.
        k, m, q = self.order, self.n_detail, self.q_entries
        add = out is not None
        out = np.empty(self.n_fine) if out is None else out
        half = max(BLOCK // 2, 1)
        for e in range(2):
            count = (self.n_fine - e + 1) // 2
            for t0 in range(0, count, half):
                t1 = min(t0 + half, count)
                block = np.zeros(t1 - t0)
                for a in range(e, k + 1, 2):
                    s = (a - e) // 2
                    lo, hi = max(t0, s), min(t1, m + s)
                    if lo < hi:
                        block[lo - t0:hi - t0] += q[a, lo - s:hi - s] * detail[lo - s:hi - s]
                if add:
                    out[e + 2 * t0:e + 2 * t1:2] += block
                else:
                    out[e + 2 * t0:e + 2 * t1:2] = block
        return out

    def q_transpose_times(self, fine):
        out = _zeros(self.n_detail)
        for j0 in range(0, self.n_detail, BLOCK):  # in cache; column by column, no bit changes
            self._q_transpose_block(fine, j0, min(j0 + BLOCK, self.n_detail), out)
        return out

    def _q_transpose_block(self, fine, j0, j1, out):
        block = out[j0:j1]
        for a in range(self.order + 1):
            rows = slice(2 * j0 + a, 2 * j1 + a - 1, 2) if self.single else self.window[j0:j1] + a
            block += self.q_entries[a, j0:j1] * fine[rows]

    def coarse(self, fine):
        """Coarse coefficients of the fine sequence: ``(P.T P) coarse = P.T fine``."""
        factor = self._made.get("p_cholesky")
        if factor is None:
            # P.T P built now, and P.T fine in the same pass over P (each block of its entries
            # read once, while in cache); the same sums in the same order as apart.
            gram, right = _banded_gram_p(self.p_entries, self.p_first, self.column_terms, self.n_coarse,
                                         self.order, self._empty, fine)
            factor = self._made["p_cholesky"] = _cholesky(gram)  # what p_cholesky would keep
        else:
            right = self.p_transpose_times(fine)
        return _solve(factor, right)

    def detail(self, fine):
        """Detail coefficients of the fine sequence: ``(Q.T Q) detail = Q.T fine``."""
        factor = self._made.get("q_cholesky")
        if factor is None:
            # Q.T Q built now, and Q.T fine block by block in the same pass over Q (as coarse).
            right = _zeros(self.n_detail)
            gram = _banded_gram_q(self.q_entries, None if self.single else self.remaining, self.order,
                                  self._empty, lambda j0, j1: self._q_transpose_block(fine, j0, j1, right))
            factor = self._made["q_cholesky"] = _cholesky(gram)
        else:
            right = self.q_transpose_times(fine)
        return _solve(factor, right)

    def synthesize(self, coarse, detail):
        if self.single:
            # P x + Q x in P x's array (p + q is q + p, bit for bit): two fewer arrays of the
            # fine length, whose fresh pages cost more than the sums (some 2 us per 4 kB page).
            return self._q_times_single(detail, out=self.p_times(coarse))
        return self.p_times(coarse) + self.q_times(detail)


def _kept(made, name, make):
    """``made[name]``, made by ``make()`` on first use and kept: a cached property without the
    lock Python 3.11 takes for all instances while one computes (two threads building two
    levels' operators would wait for each other). A thread that finds it not made makes it:
    :meth:`Bases.analyze` gives each to one thread (:class:`_Once`)."""
    value = made.get(name)
    if value is None:
        value = made[name] = make()
    return value


class _Once:
    """A computation made by the first thread to ask for it (:meth:`get`); a thread asking while
    another makes it waits for that one, and sees its error if it failed."""

    def __init__(self, make):
        self._make = make
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._taken = False
        self._error = None

    def get(self):
        with self._lock:
            mine, self._taken = not self._taken, True
        if mine:
            try:
                self._make()
            except BaseException as error:
                self._error = error
            finally:
                self._done.set()
        else:
            self._done.wait()
        if self._error is not None:
            raise self._error


def _zeros(shape):
    """``np.zeros`` for arrays written in full: filled, not calloc'd. Large callocs get memory
    fresh from the system, whose first touch costs more than the fill (the transform of 10^6
    values took some 900 fewer page faults this way); the values are the same."""
    out = np.empty(shape)
    out.fill(0.0)
    return out


def _cholesky(gram):
    """Lower banded Cholesky factor of a Gram matrix in lower banded form, in its place: LAPACK's
    ``pbtrf`` as ``scipy.linalg.cholesky_banded`` calls it, without that function's copy (and
    without a transposed copy: the bands are built in Fortran order)."""
    if _PBTRF is not None and gram.flags.f_contiguous and gram.dtype == np.float64:
        factor, info = gram, _PBTRF(gram)
    else:
        factor, info = scipy.linalg.lapack.dpbtrf(gram, lower=1, overwrite_ab=1)
    if info > 0:
        raise np.linalg.LinAlgError(f"{info}-th leading minor not positive definite")
    if info < 0:
        raise ValueError(f"illegal value in {-info}-th argument of internal pbtrf")
    return factor


def _solve(factor, right):
    """``right`` overwritten by the solution of ``L L.T x = right`` (``factor`` from
    :func:`_cholesky`): LAPACK's ``pbtrs``, as ``scipy.linalg.cho_solve_banded`` calls it."""
    if _PBTRS is not None and factor.flags.f_contiguous and right.flags.c_contiguous and right.dtype == np.float64:
        info = _PBTRS(factor, right)
        if info < 0:
            raise ValueError(f"illegal value in {-info}-th argument of internal pbtrs")
        return right
    return scipy.linalg.cho_solve_banded((factor, True), right, check_finite=False, overwrite_b=True)


def _banded_lapack():
    """LAPACK's ``dpbtrf`` and ``dpbtrs`` (lower, one right-hand side) called through ctypes,
    or ``(None, None)`` where that is not available.

    scipy's own wrappers (``scipy.linalg.lapack``) hold the GIL while LAPACK runs, so a second
    thread can do nothing meanwhile; a ctypes call releases it (two factorisations on two
    threads, or numpy's arithmetic beside one, run side by side). The functions are the ones
    scipy's wrappers call: ``scipy.linalg.cython_lapack`` exports their addresses for
    compiled code (numba takes them the same way), so the factors and solutions are the same
    bits (``tests/test_bnbw.py`` compares them)."""
    try:
        import ctypes

        import scipy.linalg.cython_lapack as cython_lapack

        capsules = cython_lapack.__pyx_capi__
        name = ctypes.pythonapi.PyCapsule_GetName
        name.restype, name.argtypes = ctypes.c_char_p, [ctypes.py_object]
        pointer = ctypes.pythonapi.PyCapsule_GetPointer
        pointer.restype, pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
        integer, address = ctypes.POINTER(ctypes.c_int), ctypes.c_void_p
        # void dpbtrf(char *uplo, int *n, int *kd, double *ab, int *ldab, int *info) and
        # void dpbtrs(char *uplo, int *n, int *kd, int *nrhs, double *ab, int *ldab, double *b,
        # int *ldb, int *info): LAPACK's Fortran arguments, all by reference.
        signatures = {"dpbtrf": (ctypes.c_char_p, integer, integer, address, integer, integer),
                      "dpbtrs": (ctypes.c_char_p, integer, integer, integer, address, integer, address, integer,
                                 integer)}
        found = {}
        for function, arguments in signatures.items():
            capsule = capsules[function]
            if b"int *" not in name(capsule):  # LAPACK's integers as C ints, not 64-bit ones
                return None, None
            found[function] = ctypes.CFUNCTYPE(None, *arguments)(pointer(capsule, name(capsule)))
    except Exception:  # another scipy, or no ctypes: scipy's wrappers, the same results
        return None, None

    def number(value):
        return ctypes.byref(ctypes.c_int(value))

    def pbtrf(bands):
        rows, n = bands.shape
        info = ctypes.c_int(0)
        found["dpbtrf"](b"L", number(n), number(rows - 1), bands.ctypes.data, number(rows), ctypes.byref(info))
        return info.value

    def pbtrs(factor, right):
        rows, n = factor.shape
        if right.shape != (n,):
            raise ValueError(f"right-hand side of shape {right.shape} for a factor of {n} columns")
        info = ctypes.c_int(0)
        found["dpbtrs"](b"L", number(n), number(rows - 1), number(1), factor.ctypes.data, number(rows),
                        right.ctypes.data, number(max(n, 1)), ctypes.byref(info))
        return info.value

    return pbtrf, pbtrs


_PBTRF, _PBTRS = _banded_lapack()


def _knot_insertion_rows(coarse, fine, n_fine, n_coarse, order, empty=np.empty):
    """Non-zeros of each row of the knot-insertion matrix P, by the Oslo algorithm.

    Row ``i`` holds the discrete B-splines of the coarse knots at the fine knots
    ``fine[i + 1 .. i + order - 1]`` (a product of ``order - 1`` small recurrence matrices),
    computed for all rows of all packed sequences at once, ``BLOCK`` rows at a time so that the
    temporaries stay in cache (every row is computed on its own, so the blocks change no bit).
    Returns ``(entries (order, n_fine), first column (n_fine,), runs)`` in packed numbering;
    ``runs`` lists the rows computed in pairs as ``(row0, row1, nonzero, body_end, body)``: rows
    ``row0 + 2 t`` and ``row0 + 2 t + 1`` start at column ``first[row0] + t``, and
    ``nonzero[e, c]`` is False when entry ``c`` is exactly zero in every row ``row0 + e + 2 t``.
    Away from the clamped end, rows ``row0 .. body_end`` have one exact zero pattern per parity:
    entry ``c`` of the rows of parity ``e`` is zero in all of them (``body[e, c]`` False) or in
    none (``body_end`` is ``row0`` if not).
    """
    degree = order - 1
    n = int(n_fine.sum())
    fine_starts, coarse_starts = _starts(n_fine), _starts(n_coarse)
    # Sequence s's knots follow the order + n knots of each sequence before it.
    coarse_base = coarse_starts + order * np.arange(len(n_coarse))
    entries = empty((order, n))
    first = empty(n, dtype=np.int64)
    # Away from its ends, a sequence's rows come in pairs (local rows order - 1 + 2s and
    # order + 2s) on the same coarse interval mu = degree + s: the pairs' coarse knots are
    # contiguous slices (no gathers) and their spans serve both rows. Sequences of at least
    # half a block of pairs take that path; the rest of the rows are gathered. Both paths do
    # the same operations on the same numbers, so P does not depend on the path.
    half = max(BLOCK // 2, 1)
    pairs = np.minimum(n_coarse - order, (n_fine - 1 - order) // 2) + 1
    paired = pairs >= half
    # Pairs per pass: the recurrence keeps few temporaries per row, so more rows than a block
    # still stay in cache, and fewer passes cost fewer calls (level 1 of 10^6: 21 -> 17 ms).
    chunk = max(2 * BLOCK, 1)
    rest = np.ones(n, dtype=bool)
    runs = []
    for s in np.flatnonzero(paired):
        row0 = int(fine_starts[s]) + degree
        count = int(pairs[s])
        rest[row0:row0 + 2 * count] = False
        nonzero = np.zeros((2, order), dtype=bool)
        body, mixed = np.zeros((2, order), dtype=bool), np.zeros((2, order), dtype=bool)
        body_pairs = max(count - order, 0)  # the last pairs feel the clamped end knots
        for p0 in range(0, count, chunk):
            p1 = min(p0 + chunk, count)
            # nearby[j] = coarse[mu + j - degree + 1] for the pairs p0 .. p1: slices (views),
            # and their differences, computed once for both rows of a pair.
            c0 = int(coarse_base[s]) + 1 + p0
            nearby = [coarse[c0 + j:c0 + j + p1 - p0] for j in range(2 * degree)]
            spans = _spans(nearby, degree)
            columns = np.arange(p0, p1) + coarse_starts[s]
            inside = max(min(p1, body_pairs) - p0, 0)
            for e in range(2):  # the first, then the second row of each pair
                f0 = row0 + order * int(s) + 2 * p0 + e
                x = [fine[f0 + r:f0 + r + 2 * (p1 - p0):2] for r in range(order)]
                r0, r1 = row0 + 2 * p0 + e, row0 + 2 * p1
                # Body pairs: the weights that are exactly 0 or 1 (a fine knot that is a coarse
                # knot) are known from the knots' numbering; the rest computed in full.
                pieces = [(0, inside, _known_weights(x, nearby, f0 - fine_starts[s] - order * int(s),
                                                     p0, order, 0, inside))] if inside else []
                if inside < p1 - p0:
                    pieces.append((inside, p1 - p0, None))
                for t0, t1, known in pieces:
                    part = slice(t0, t1)
                    alpha = _oslo([v[part] for v in nearby], [None] + [[v[part] for v in row] for row in spans[1:]],
                                  [v[part] for v in x], degree, known)
                    rows = slice(r0 + 2 * t0, r0 + 2 * t1, 2)
                    for c in range(order):
                        entries[c, rows] = alpha[c]
                        # Non-zeros counted once for the body and once for the rest (no any()).
                        if isinstance(alpha[c], float):
                            count_c = (t1 - t0) if alpha[c] else 0
                        else:
                            count_c = np.count_nonzero(alpha[c])
                        nonzero[e, c] |= count_c > 0
                        if t0 == 0 and inside:  # the body's pairs
                            body[e, c] |= count_c > 0
                            mixed[e, c] |= 0 < count_c < inside
                first[r0:r1:2] = columns
        body_end = row0 + 2 * body_pairs if not mixed.any() else row0
        runs.append((row0, row0 + 2 * count, nonzero, body_end, body))
    ends = np.cumsum(n_fine)
    rest = np.flatnonzero(rest)
    for b0 in range(0, len(rest), BLOCK):
        rows = rest[b0:b0 + BLOCK]
        sequence = np.searchsorted(ends, rows, side="right") if len(ends) > 1 else np.zeros(len(rows), np.int64)
        local = rows - fine_starts[sequence]
        # mu[i]: the coarse knot interval holding fine[i]. Coarsening keeps the odd-numbered
        # interior knots, so it is known in closed form (no search).
        mu = np.clip(degree + np.maximum(local - order + 1, 0) // 2, degree, n_coarse[sequence] - 1)
        coarse_knot = mu + coarse_base[sequence]
        fine_knot = rows + order * sequence
        # Coarse knots around each row's interval, gathered once: nearby[j] = coarse[mu + j - degree + 1].
        nearby = [coarse[coarse_knot + j] for j in range(1 - degree, degree + 1)]
        x = [None] + [fine[fine_knot + r] for r in range(1, order)]
        alpha = _oslo(nearby, _spans(nearby, degree), x, degree)
        for c in range(order):
            entries[c, rows] = alpha[c]
        first[rows] = mu - degree + coarse_starts[sequence]
    return entries, first, runs


def _spans(nearby, degree):
    """Coarse knot spans of the Oslo recurrence: ``spans[r][position]`` divides its weights."""
    return [None] + [[nearby[rho + r + degree - 1] - nearby[rho + degree - 1] for rho in range(1 - r, 1)]
                     for r in range(1, degree + 1)]


def _oslo(nearby, spans, x, degree, known=None):
    """The Oslo recurrence of :func:`_knot_insertion_rows`: the ``degree + 1`` discrete
    B-splines of rows whose coarse knots are ``nearby`` and whose fine knots are ``x[1:]``.

    ``known[r][position]`` (if given) is 0.0 or 1.0 where that weight is known to be exactly
    that in every row (the fine knot is the coarse knot it is measured from or to), else None.
    Exact values are carried as Python floats and their operations left out: every quantity
    here is >= +0 and none is -0, so 0 + y, y - 0, 1 * y and y - y (y = y) give the very bits
    the array operations would (the pairs' entries are the same with or without ``known``)."""
    alpha = [1.0]  # a scalar: 1 * weight is weight and 1 - weight the same, without the products
    for r in range(1, degree + 1):
        grown = [None] * (r + 1)
        for position, rho in enumerate(range(1 - r, 1)):
            a = alpha[position]
            w = None if known is None else known[r][position]
            if isinstance(a, float) and a == 0.0 or w == 0.0:
                share = 0.0
            elif w == 1.0:
                share = a
            else:
                weight = x[r] - nearby[rho + degree - 1]  # a new array: the rest in its place
                np.divide(weight, spans[r][position], out=weight)
                share = weight if isinstance(a, float) and a == 1.0 else np.multiply(weight, a, out=weight)
            grown[position] = _less(a if position == 0 else _plus(grown[position], a), share)
            grown[position + 1] = share
        alpha = grown
    return alpha


def _plus(g, a):
    """``g + a`` of :func:`_oslo`'s quantities, a float 0 left out."""
    if isinstance(g, float) and g == 0.0:
        return a
    if isinstance(a, float) and a == 0.0:
        return g
    return g + a


def _less(a, share):
    """``a - share`` of :func:`_oslo`'s quantities: ``a`` itself less 0, exactly 0 less itself."""
    if isinstance(share, float) and share == 0.0:
        return a
    if share is a:
        return 0.0
    return a - share


def _known_weights(x, nearby, fine_knot, p0, order, t0, t1):
    """Which Oslo weights of the body pairs ``t0 .. t1`` of a block are exactly 0 or 1, for
    :func:`_oslo`: ``x[r]`` (local fine knot ``fine_knot + r`` at pair ``p0``) is the coarse knot
    ``nearby[j]`` (local coarse knot ``1 + p0 + j``) when it is an odd interior knot, the one
    coarsening kept, and the numbering puts it there. Checked on the first and last pair (a
    miss leaves that weight to be computed)."""
    degree = order - 1
    known = [None]
    for r in range(1, degree + 1):
        row = []
        interior = fine_knot + r - order
        kept = interior % 2 == 1 and interior >= 0
        j = order + (interior - 1) // 2 - 1 - p0 if kept else None
        for rho in range(1 - r, 1):
            value = None
            if j == rho + degree - 1:
                value = 0.0
            elif j == rho + r + degree - 1:
                value = 1.0
            if value is not None and not (x[r][t0] == nearby[j][t0] and x[r][t1 - 1] == nearby[j][t1 - 1]):
                value = None
            row.append(value)
        known.append(row)
    return known


def _detail_columns(p_entries, p_first, window, typical_window, order, runs=(), empty=np.empty):
    """Columns of Q: for each window of ``order + 1`` fine rows starting at ``window[j]``, the
    unit null vector of that window of ``P.T`` (``order`` coarse columns by ``order + 1`` rows),
    oriented with a positive last entry. Returns ``(order + 1, n_detail)``, computed ``BLOCK``
    windows at a time (each window on its own, so the blocks change no bit)."""
    k = order
    m = len(window)
    # Row window + a holds window column c in its entry c - offset[a, j]. The offsets follow
    # the index pattern of the knots, the same for every window away from the ends, so the
    # typical windows are read straight from the rows and only the few others are gathered.
    t = window[typical_window]
    t_start = p_first[t] + int(np.argmax(p_entries[:, t] != 0))
    typical = np.array([p_first[t + a] for a in range(k + 1)]) - t_start
    out = empty((k + 1, m))
    for j0 in range(0, m, BLOCK):
        j1 = min(j0 + BLOCK, m)
        _null_vectors(p_entries, p_first, window[j0:j1], typical, k, out[:, j0:j1], runs)
    return out


def _null_vectors(p_entries, p_first, window, typical, order, out, runs=()):
    """:func:`_detail_columns` of some windows, written to ``out`` (order + 1, len(window))."""
    k = order
    m = len(window)
    # Windows of one sequence start every other row: their rows are strided slices (views).
    w0 = int(window[0])
    strided = int(window[-1]) - w0 == 2 * (m - 1)

    def rows(a):
        return slice(w0 + a, w0 + a + 2 * m - 1, 2) if strided else window + a

    known = _known_windows(w0, m, typical, k, runs) if strided else None
    if known is None:
        system, zero = _window_systems(p_entries, p_first, window, typical, k, rows, strided)
    else:  # read off the run's pattern, which is what the scans below would find
        nothing = np.zeros(m)  # shared: the elimination replaces entries, never writes into them
        system = [[p_entries[c - typical[a], rows(a)] if 0 <= c - typical[a] < k else nothing
                   for a in range(k + 1)] for c in range(k)]
        zero = [[not known[a][c] for a in range(k + 1)] for c in range(k)]
    _eliminate(system, zero, k, m, out)


def _known_windows(w0, m, typical, order, runs):
    """Which entries of the strided windows ``w0, w0 + 2, ...`` (``m`` of them) are non-zero,
    ``known[a][c]`` for row ``a`` and window column ``c``, when all their rows lie in the body of
    one run of the Oslo pairs (its exact zero pattern) and their index pattern is ``typical``:
    then every window has the same zeros, those of the run. None otherwise."""
    k = order
    last = w0 + 2 * (m - 1) + k
    for row0, _, _, body_end, nonzero in runs:
        if not row0 <= w0 <= last < body_end:
            continue
        parity = [(w0 + a - row0) % 2 for a in range(k + 1)]
        lead = 0  # leading zeros of the first row, as _window_systems counts them
        while lead < k - 1 and not nonzero[parity[0], lead]:
            lead += 1
        # Row row0 + 2 t + e starts at column first[row0] + t.
        offset = [(w0 + a - row0) // 2 - (w0 - row0) // 2 - lead for a in range(k + 1)]
        if offset != [int(t) for t in typical]:
            return None
        return [[0 <= c - typical[a] < k and bool(nonzero[parity[a], c - typical[a]])
                 for c in range(k)] for a in range(k + 1)]
    return None


def _window_systems(p_entries, p_first, window, typical, order, rows, strided):
    """The systems of some windows of P.T, ``system[c][a][j] = P[window_j + a, start_j + c]``,
    and which of their entries are exactly zero in every window, ``zero[c][a]``."""
    k = order
    m = len(window)
    # Oslo rows may start with exact zeros, so a window begins at its first row's first non-zero.
    # (Its leading zeros counted entry by entry: argmax over the short axis is slow.)
    leading = p_entries[0, rows(0)] == 0
    start = p_first[rows(0)] + leading
    for c in range(1, k - 1):
        leading = leading & (p_entries[c, rows(0)] == 0)
        start += leading
    offset = [p_first[rows(a)] - start for a in range(k + 1)]
    differs = offset[0] != typical[0]
    for a in range(1, k + 1):
        differs |= offset[a] != typical[a]
    odd = np.flatnonzero(differs)
    # system[c][a][j] = P[window_j + a, start_j + c]: per window, k equations in k + 1 unknowns.
    system = [[None] * (k + 1) for _ in range(k)]
    for a in range(k + 1):
        entries = p_entries[:, rows(a)]
        if strided and odd.size:
            entries = entries.copy()  # the odd windows' entries are written into its rows
        shift = np.arange(k)[:, None] - offset[a][odd]
        picked = np.take_along_axis(entries[:, odd], np.clip(shift, 0, k - 1), axis=0)
        picked[(shift < 0) | (shift >= k)] = 0.0
        for c in range(k):
            entry = c - typical[a]
            system[c][a] = entries[entry] if 0 <= entry < k else np.zeros(m)
        for c in range(k):
            system[c][a][odd] = picked[c]
    zero = [[not (row[0] or row.any()) for row in equation] for equation in system]
    return system, zero


def _eliminate(system, zero, order, m, out):
    """Unit null vectors of the window systems (:func:`_window_systems`), written to ``out``.

    Gaussian elimination without pivoting, all windows at once: a window of P.T is totally
    positive (P is), and for totally positive matrices elimination in the natural order is
    backward stable (de Boor and Pinkus 1977), so the pivot tests and swaps of partial
    pivoting (more than half the work) buy no accuracy. A window whose elimination meets a
    zero pivot (at a clamped end) comes out non-finite and is done again with partial
    pivoting. Entries that are exactly zero in every window of the block (a window's rows
    touch only some of its columns) are tracked and their terms skipped: x - f * 0 and
    x + 0 * y are x, bit for bit. Every window's result depends on that window alone, not on
    the block or batch it is computed in."""
    k = order
    original = [row[:] for row in system], [row[:] for row in zero]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # a zero pivot is redone
        for c in range(k):
            pivot = system[c][c]
            for r in range(c + 1, k):
                if zero[r][c]:
                    continue  # a zero factor changes nothing
                factor = system[r][c] / pivot
                for a in range(c + 1, k + 1):
                    if not zero[c][a]:
                        system[r][a] = system[r][a] - factor * system[c][a]
                        zero[r][a] = False
        root = _normalise(_back_substitute(system, zero, k, m), out)
    finite = np.isfinite(root)  # a zero pivot leaves an infinite or NaN norm
    if not finite.all():
        bad = np.flatnonzero(~finite)
        system, zero = original
        redo = np.empty((k + 1, bad.size))
        _eliminate_pivoting([[entry[bad] for entry in row] for row in system], [row[:] for row in zero],
                            k, bad.size, redo)
        out[:, bad] = redo


def _back_substitute(system, zero, order, m):
    """The null vector of the eliminated (upper triangular) systems, last entry 1, as
    ``(values, signs)``: entry ``a`` is ``signs[a] * values[a]``.

    Entry ``c`` is ``-total / pivot`` with ``total`` the sum of its row's terms in column
    order. The signs leave out the negations, bit for bit: a sum whose first term is negative
    is summed negated (``-(x + y)`` is ``-x + -y`` and ``x + -y`` is ``x - y``), and ``-t / p``
    is kept as ``t / p`` with sign -1."""
    k = order
    value, sign = [None] * (k + 1), [1] * (k + 1)
    value[k] = 1.0  # a scalar: x * 1 is x, the products left out
    for c in range(k - 1, -1, -1):
        total, negated = None, False  # the sum of the terms, or of their negatives
        for a in range(c + 1, k + 1):
            if not zero[c][a]:
                product = system[c][a] if a == k else system[c][a] * value[a]  # the term is sign[a] * product
                if total is None:
                    total, negated = product, sign[a] < 0
                elif (sign[a] > 0) != negated:
                    total = total + product
                else:
                    total = total - product
        if total is None:
            value[c] = np.zeros(m)
        else:
            value[c] = total / system[c][c]
            sign[c] = 1 if negated else -1
    return value, sign


def _normalise(null, out):
    """``null`` (``(values, signs)`` of :func:`_back_substitute`) scaled to unit length into
    ``out``; returns the norms. Row by row, so that a window's norm does not depend on how many
    windows are batched (einsum sums a single column in another order). ``-v / r`` is written
    ``v / -r`` (bit for bit)."""
    values, signs = null
    squares = values[0] * values[0]
    for a in range(1, len(values)):
        squares += values[a] * values[a]
    root = np.sqrt(squares, out=squares)
    negative = None
    for a in range(len(values)):
        if signs[a] > 0:
            np.divide(values[a], root, out=out[a])
        else:
            negative = -root if negative is None else negative
            np.divide(values[a], negative, out=out[a])
    return root


def _eliminate_pivoting(system, zero, order, m, out):
    """:func:`_eliminate` with partial pivoting, for the windows whose elimination without it
    meets a zero pivot."""
    k = order
    for c in range(k):
        for r in range(c + 1, k):
            if zero[r][c]:
                continue  # |0| > |pivot| never holds
            swap = np.abs(system[r][c]) > np.abs(system[c][c])
            swapped = np.flatnonzero(swap)
            if swapped.size:
                for a in range(c, k + 1):
                    if zero[c][a] and zero[r][a]:
                        continue
                    upper, lower = system[c][a], system[r][a]
                    system[c][a] = np.where(swap, lower, upper)
                    system[r][a] = np.where(swap, upper, lower)
                    zero[c][a] = zero[r][a] = False
        for r in range(c + 1, k):
            if zero[r][c]:
                continue  # a zero factor changes nothing
            factor = system[r][c] / system[c][c]
            for a in range(c + 1, k + 1):
                if not zero[c][a]:
                    system[r][a] = system[r][a] - factor * system[c][a]
                    zero[r][a] = False
    _normalise(_back_substitute(system, zero, k, m), out)


def _transpose_term(entries, first, term, fine, out):
    """Add one column term (:func:`_column_terms`) of ``P.T fine`` to ``out``."""
    j0, j1, c, r0, r1, nonzero = term
    if nonzero is not None:
        terms = _two_rows(r0, r1, nonzero, [c], lambda rows: entries[c, rows] * fine[rows])
        if terms is not None:
            out[j0:j1] += terms
    else:
        out[j0:j1] += np.bincount(first[r0:r1] + (c - j0), weights=entries[c, r0:r1] * fine[r0:r1],
                                  minlength=j1 - j0)


def _banded_gram_p(p_entries, p_first, column_terms, n_coarse, order, empty=np.empty, fine=None):
    """Lower banded form of P.T P (bandwidth order - 1), ``BLOCK`` coarse columns at a time.
    With ``fine``, returns ``(bands, P.T fine)``, the products computed in the same pass."""
    k = order
    right = None if fine is None else _zeros(n_coarse)
    # Fortran order, as LAPACK takes it (no copy); each block of columns is summed in a
    # contiguous block (in cache) and then copied in.
    bands = empty((n_coarse, k)).T
    block, start = None, None
    for j0, j1, c, r0, r1, nonzero in column_terms:
        if j0 != start:
            if block is not None:
                bands[:, start:start + block.shape[1]] = block
            block, start = _zeros((k, j1 - j0)), j0
        for d in range(k - c):
            if nonzero is not None:
                terms = _two_rows(r0, r1, nonzero, [c, c + d],
                                  lambda rows: p_entries[c, rows] * p_entries[c + d, rows])
                if terms is not None:
                    block[d] += terms
            else:
                block[d] += np.bincount(
                    p_first[r0:r1] + (c - j0), weights=p_entries[c, r0:r1] * p_entries[c + d, r0:r1],
                    minlength=j1 - j0,
                )
        if right is not None:
            _transpose_term(p_entries, p_first, (j0, j1, c, r0, r1, nonzero), fine, right)
    if block is not None:
        bands[:, start:start + block.shape[1]] = block
    return bands if right is None else (bands, right)


def _column_terms(p_entries, p_first, n_coarse, order, runs):
    """What the coarse columns of P collect, ``BLOCK`` columns at a time: ``(j0, j1, c, r0, r1,
    nonzero)`` for the entries ``c`` of rows ``r0 .. r1`` landing in columns ``j0 .. j1``.
    ``nonzero`` is None unless these are two rows per column (:func:`_in_pairs`); then
    ``nonzero[e][c']`` is False where entry ``c'`` of rows ``r0 + e, r0 + e + 2, ...`` is known
    to be exactly zero (rows inside one of the Oslo ``runs``). Worked out once per level."""
    starts = [run[0] for run in runs]
    unknown = [[True] * order, [True] * order]
    known_lists = [run[2].tolist() for run in runs]  # lists: read per term, numpy indexing is slow
    terms = []
    for j0, j1, rows in _column_blocks(p_first, n_coarse, order):
        for c, (r0, r1) in enumerate(rows):
            nonzero = None
            i = bisect.bisect_right(starts, r0) - 1
            if i >= 0 and r1 <= runs[i][1]:
                # Inside a run the rows are in pairs by construction: no need to scan them.
                row0, known = runs[i][0], known_lists[i]
                if (r0 - row0) % 2 == 0 and r1 - r0 == 2 * (j1 - j0) > 0 and p_first[r0] == j0 - c:
                    nonzero = known
            elif _in_pairs(p_first, r0, r1, j0 - c, j1 - j0):
                nonzero = unknown
            terms.append((j0, j1, c, r0, r1, nonzero))
    return terms


def _two_rows(r0, r1, nonzero, entries, product):
    """Column terms of rows ``r0 .. r1`` in pairs: ``product(rows)`` of the first, then of the
    second row of each column, summed in row order as a histogram would. A parity whose
    ``entries`` are known to be exactly zero is left out (its product is +-0, and the sums
    these terms go to start at +0, so they never hold -0 and adding +-0 changes no bit);
    None when both are."""
    terms = [product(slice(r0 + e, r1, 2)) for e in range(2) if all(nonzero[e][c] for c in entries)]
    if not terms:
        return None
    if len(terms) == 2:
        terms[0] += terms[1]  # a product of its own: summed in its place
    return terms[0]


def _in_pairs(p_first, r0, r1, first_column, columns):
    """Whether rows ``r0 .. r1`` start at columns ``first_column``, ``first_column + 1``, ... two
    rows each (the rows of P away from a sequence's ends): then a column's terms are the sum of
    two strided slices."""
    if r1 - r0 != 2 * columns or columns == 0:
        return False
    even, odd = p_first[r0:r1:2], p_first[r0 + 1:r1:2]
    return bool(even[0] == first_column and even[-1] == first_column + columns - 1
                and np.array_equal(even, odd) and np.all(np.diff(even) == 1))


def _column_blocks(p_first, n_coarse, order):
    """Blocks ``j0, j1`` of coarse columns, each with the rows ``(r0, r1)`` whose entry ``c``
    falls in the block, for ``c = 0 .. order - 1``. ``p_first`` never decreases, so those rows
    are contiguous, and each column collects its rows' terms in the same order as over the
    whole matrix at once."""
    edges = np.arange(0, n_coarse + BLOCK, BLOCK).clip(max=n_coarse)
    # bounds[c, b]: first row whose entry c lands at or after column edges[b].
    bounds = np.searchsorted(p_first, edges[None, :] - np.arange(order)[:, None]).tolist()
    for b in range(len(edges) - 1):
        yield int(edges[b]), int(edges[b + 1]), [(bounds[c][b], bounds[c][b + 1]) for c in range(order)]


def _banded_gram_q(q_entries, remaining, order, empty=np.empty, each_block=None):
    """Lower banded form of Q.T Q: columns j and j + d overlap on order + 1 - 2d fine rows when
    they belong to the same packed sequence (``remaining[j] >= d``), and not at all otherwise.
    ``remaining`` None: one sequence, where they always do (a factor of 1 left out). The
    diagonal is 1: the columns are normalised to unit length (the sum of their squares would
    differ from 1 by rounding alone). ``each_block(j0, j1)``, if given, is called after each block
    of columns (while they are in cache)."""
    k = order
    m = q_entries.shape[1]
    bands = empty((m, k // 2 + 1)).T  # Fortran order, as LAPACK takes it (no copy)
    for j0 in range(0, m, BLOCK):  # in cache; element by element, so no bit changes
        j1 = min(j0 + BLOCK, m)
        block = _zeros((k // 2 + 1, j1 - j0))
        block[0] = 1.0
        for d in range(1, min(k // 2 + 1, m)):
            stop = min(j1, m - d)  # column j + d exists
            if stop <= j0:
                continue
            same = None if remaining is None else remaining[j0:stop] >= d
            for a in range(2 * d, k + 1):
                term = q_entries[a, j0:stop] * q_entries[a - 2 * d, j0 + d:stop + d]
                if same is not None:
                    term *= same
                block[d, :stop - j0] += term
        bands[:, j0:j1] = block
        if each_block is not None:
            each_block(j0, j1)
    return bands


class Bases:
    """The operators of ``levels`` analysis steps on several knot vectors at once.

    Sequences of different lengths are packed end to end; their operators are block diagonal,
    so the whole batch is built and applied with whole-array operations, as fast per value as
    one long sequence however many sequences there are. Values and coefficients are packed the
    same way: sequence after sequence.

    Parameters
    ----------
    knots : sequence of array_like
        Fine clamped knot vectors, one per sequence (e.g. from :func:`hartley_judd`).
    order, levels : int, optional
    eager : bool, optional
        Build every level's ``P`` now (the default); False leaves each to its first use, which
        lets :meth:`analyze` build them on two cores.

    Attributes
    ----------
    lengths : ndarray of int
        Number of values of each sequence.
    detail_lengths : ndarray of int
        Number of level-``levels`` (coarsest) detail coefficients of each sequence.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> a, b = np.sort(rng.random(40)), np.sort(rng.random(25))
    >>> both = Bases([hartley_judd(a), hartley_judd(b)], levels=2)
    >>> both.detail_lengths.tolist()
    [9, 5]
    >>> detail = both.analyze_detail(np.concatenate([a, b]))
    >>> bool(np.allclose(detail[:9], analyze(a, hartley_judd(a), levels=2)[1]))
    True
    """

    def __init__(self, knots, order=4, levels=3, eager=True):
        knots = [_check_knots(k, order) for k in knots]
        _check_levels(levels)
        if not knots:
            raise ValueError("Bases needs at least one knot vector")
        lengths = np.array([len(k) - order for k in knots], dtype=np.int64)
        needed = min_length(order, levels)
        if lengths.min() < needed:
            raise ValueError(
                f"{levels} levels of order {order} need at least {needed} values, got {lengths.min()}"
            )
        self.order = order
        self.levels = levels
        self.lengths = lengths
        # Room for the knots and every operator of every level in one block (_Arena).
        room, n = 8 * (int(lengths.sum()) + order * len(lengths)) + 8 * _Arena.ALIGN, lengths
        for _ in range(levels):
            coarser = order + (n - order) // 2
            room += _Arena.size(order, int(n.sum()), int(coarser.sum()), len(n))
            n = coarser
        arena = _Arena(room)
        fine, n_fine = np.concatenate(knots, out=arena.empty(int(lengths.sum()) + order * len(lengths))), lengths
        self._knots = [fine]
        self._levels = []
        for _ in range(levels):
            coarse, n_coarse = _coarsen_packed(fine, n_fine, order, arena.empty)
            self._levels.append(_Level(coarse, fine, n_fine, n_coarse, order, arena))
            self._knots.append(coarse)
            self.detail_lengths = n_fine - n_coarse
            fine, n_fine = coarse, n_coarse
        if eager:
            for step in self._levels:
                step.p_entries

    @property
    def length(self):
        """Number of values this basis analyses (all sequences together)."""
        return self._levels[0].n_fine

    def _check_values(self, values):
        values = np.asarray(values, dtype=float)
        if values.shape != (self.length,):
            raise ValueError(
                f"values must have shape ({self.length},) to match the knots, got {values.shape}"
            )
        return values

    def analyze(self, values):
        """``[approximation_L, detail_L, ..., detail_1]``, each packed over the sequences.

        A long sequence's operators are built on two cores where the process may use them
        (:func:`meshmark._threads.second_core`; :meth:`_analyze_on_two_cores`). The same
        operations on the same numbers, so the same bits either way."""
        current = self._check_values(values)
        if self.length >= SECOND_CORE_FROM and second_core() and _PBTRF is not None:
            return self._analyze_on_two_cores(current)
        details = []
        for step in self._levels:
            coarse = step.coarse(current)
            details.append(step.detail(current))
            current = coarse
        return [current] + details[::-1]

    def _analyze_on_two_cores(self, values):
        """:meth:`analyze`, with a second thread building what does not depend on the values
        (``P`` of the coarser levels, ``Q``, the Gram matrices and their factors but for the
        first level's ``P.T P``, built here with ``P.T x``) in the order this thread will need
        them, while this one works down the levels. LAPACK (called through ctypes) and numpy's
        arithmetic release the GIL, so the two overlap. Each operator is built by the first
        thread to ask for it (:class:`_Once`): this one builds what the other has not started
        when it gets there, and waits for what the other is building."""
        levels = self._levels
        p = [_Once(lambda s=s: s.p_entries) for s in levels]

        def both(first, then):
            first.get()
            then()

        factor_p = [None] + [_Once(lambda i=i: both(p[i], lambda: levels[i].p_cholesky)) for i in range(1, len(levels))]
        factor_q = [_Once(lambda i=i: both(p[i], lambda: levels[i].q_cholesky)) for i in range(len(levels))]
        # Level 1's P is built here meanwhile; the coarser levels' factors of P.T P are needed
        # first (the coarse coefficients go down the levels before any detail is solved for).
        ahead = p[1:] + factor_p[1:2] + factor_q[:1] + factor_p[2:] + factor_q[1:]
        stop = threading.Event()

        def build_ahead():
            for task in ahead:
                if stop.is_set():
                    return
                try:
                    task.get()
                except BaseException:  # raised again in the thread that needs the operator
                    return

        thread = threading.Thread(target=build_ahead, name="meshmark-bnbw", daemon=True)
        thread.start()
        try:
            fine = [values]
            for i, step in enumerate(levels):
                (factor_p[i] if i else p[0]).get()
                fine.append(step.coarse(fine[i]))
            details = []
            for i, step in enumerate(levels):
                factor_q[i].get()
                details.append(step.detail(fine[i]))
        finally:
            stop.set()  # after an error, what is left is not needed
            thread.join()
        return [fine[-1]] + details[::-1]

    def analyze_detail(self, values):
        """Only the coarsest details, ``analyze(values)[1]``, without computing the others."""
        current = self._check_values(values)
        for step in self._levels[:-1]:
            current = step.coarse(current)
        return self._levels[-1].detail(current)

    def synthesize(self, coeffs):
        """Inverse of :meth:`analyze`."""
        if len(coeffs) != self.levels + 1:
            raise ValueError(
                f"coeffs must hold {self.levels + 1} arrays (approximation and {self.levels} "
                f"details), got {len(coeffs)}"
            )
        arrays = [np.asarray(c, dtype=float) for c in coeffs]
        shapes = [self._levels[-1].n_coarse] + [step.n_detail for step in reversed(self._levels)]
        for got, want in zip(arrays, shapes):
            if got.shape != (want,):
                raise ValueError(f"coefficient shapes must be {self.shapes}, got {[a.shape for a in arrays]}")
        current = arrays[0]
        for step, detail in zip(reversed(self._levels), arrays[1:]):
            current = step.synthesize(current, detail)
        return current

    def synthesize_detail(self, detail):
        """The values whose coarsest details are ``detail`` and all other coefficients zero:
        ``synthesize([0, detail, 0, ..., 0])``, applying only ``Q`` of the last step and ``P``
        of the others (adding the zero terms would not change a bit)."""
        detail = np.asarray(detail, dtype=float)
        last = self._levels[-1]
        if detail.shape != (last.n_detail,):
            raise ValueError(f"detail must have shape ({last.n_detail},), got {detail.shape}")
        current = last.q_times(detail)
        for step in reversed(self._levels[:-1]):
            current = step.p_times(current)
        return current

    @property
    def shapes(self):
        """Lengths of the packed coefficient list, coarsest approximation first."""
        return [self._levels[-1].n_coarse] + [step.n_detail for step in reversed(self._levels)]


class Basis(Bases):
    """The analysis and synthesis operators of ``levels`` steps on one fine knot vector.

    Build it once with :func:`basis` and pass it as ``knots`` to :func:`analyze` and
    :func:`synthesize` to transform many sequences on the same knots without rebuilding.

    Attributes
    ----------
    knots : list of ndarray
        Knot vectors, finest first.
    order, levels : int
    """

    def __init__(self, knots, order=4, levels=3, eager=True):
        super().__init__([knots], order, levels, eager)
        self.knots = self._knots

    def matrices(self, level=1):
        """``(P, Q)`` of analysis step ``level`` (1 is the finest) as scipy.sparse matrices."""
        if not 1 <= level <= self.levels:
            raise ValueError(f"level must be between 1 and {self.levels}, got {level}")
        step = self._levels[level - 1]
        return step.p_matrix(), step.q_matrix()


def basis(knots, order=4, levels=3):
    """Build the reusable operators of a ``levels``-step transform on ``knots``.

    Examples
    --------
    >>> import numpy as np
    >>> values = np.linspace(0.0, 1.0, 50) ** 2
    >>> b = basis(hartley_judd(values), order=4, levels=2)
    >>> b.shapes
    [15, 12, 23]
    """
    return Basis(knots, order, levels)


def reconstruction_matrices(coarse, fine, order=4):
    """Reconstruction matrices ``(P, Q)`` of one step from ``coarse`` to ``fine`` knots.

    Parameters
    ----------
    coarse, fine : array_like
        Clamped knot vectors with ``coarse == coarsen(fine, order)``.
    order : int, optional
        Spline order, 2 to 12. Default 4.

    Returns
    -------
    P : scipy.sparse.csr_matrix, shape (n_fine, n_coarse)
        Knot insertion; at most ``order`` non-zeros per row.
    Q : scipy.sparse.csc_matrix, shape (n_fine, n_fine - n_coarse)
        Banded, full column rank, ``P.T @ Q == 0``; at most ``order + 1`` non-zeros per column.

    Examples
    --------
    >>> import numpy as np
    >>> fine = hartley_judd(np.arange(10.0))
    >>> P, Q = reconstruction_matrices(coarsen(fine), fine)
    >>> P.shape, Q.shape
    ((10, 7), (10, 3))
    >>> bool(abs(P.T @ Q).max() < 1e-12)
    True
    """
    fine = _check_knots(fine, order)
    coarse = _check_knots(coarse, order)
    if len(fine) - 2 * order < 1:
        raise ValueError("the fine knot vector needs at least one interior knot")
    if not np.array_equal(coarse, coarsen(fine, order)):
        raise ValueError("coarse must be coarsen(fine, order): every other interior knot dropped")
    step = Basis(fine, order, levels=1)._levels[0]
    return step.p_matrix(), step.q_matrix()


def analyze(values, knots, order=4, levels=3):
    """Multilevel BNBW analysis of a sequence.

    Parameters
    ----------
    values : array_like, shape (n,)
        The sequence, read as fine spline coefficients.
    knots : array_like or Basis
        The fine clamped knot vector (length ``n + order``), e.g. from :func:`hartley_judd`, or a
        prebuilt :class:`Basis` (then ``order`` and ``levels`` are taken from it).
    order : int, optional
        Spline order, 2 to 12. Default 4.
    levels : int, optional
        Number of analysis steps, at least 1. Default 3. The sequence needs at least
        ``min_length(order, levels)`` values.

    Returns
    -------
    coeffs : list of ndarray
        ``[approximation_L, detail_L, ..., detail_1]``, coarsest first, as ``pywt.wavedec``
        orders them.

    Examples
    --------
    >>> import numpy as np
    >>> values = np.sort(np.random.default_rng(1).random(40))
    >>> coeffs = analyze(values, hartley_judd(values), levels=2)
    >>> [len(c) for c in coeffs]
    [13, 9, 18]
    """
    # P left to the analysis, which builds it on two cores where it may.
    return _as_basis(knots, order, levels, eager=False).analyze(values)


def synthesize(coeffs, knots, order=4):
    """Inverse of :func:`analyze`: rebuild the sequence from its coefficient list.

    Parameters
    ----------
    coeffs : list of array_like
        ``[approximation_L, detail_L, ..., detail_1]`` as :func:`analyze` returns; the number of
        levels is ``len(coeffs) - 1``.
    knots : array_like or Basis
        The same fine knot vector (or basis) the coefficients were analysed with.
    order : int, optional
        Spline order, 2 to 12. Default 4.

    Returns
    -------
    values : ndarray

    Examples
    --------
    >>> import numpy as np
    >>> values = np.sort(np.random.default_rng(2).random(30))
    >>> knots = hartley_judd(values)
    >>> bool(np.allclose(synthesize(analyze(values, knots), knots), values))
    True
    """
    if isinstance(knots, Basis):
        return knots.synthesize(coeffs)
    if len(coeffs) < 2:
        raise ValueError(f"coeffs must hold at least 2 arrays (one level), got {len(coeffs)}")
    return _as_basis(knots, order, len(coeffs) - 1).synthesize(coeffs)


# The operators last built from a knot array by analyze or synthesize, kept while that array
# lives: analysing and then synthesising on the same knots builds them once.
_recent = None


def _as_basis(knots, order, levels, eager=True):
    global _recent
    if isinstance(knots, Basis):
        return knots
    recent = _recent
    if recent is not None:
        owner, copy, built_order, built = recent
        if (owner() is knots and built_order == order and built.levels == levels
                and np.array_equal(copy, knots)):  # not changed in place since
            return built
    built = Basis(knots, order, levels, eager)
    if isinstance(knots, np.ndarray):
        def forget(_, entry=None):
            global _recent
            if _recent is not None and _recent[0] is reference:
                _recent = None

        reference = weakref.ref(knots, forget)
        _recent = (reference, built.knots[0], order, built)  # the basis's own copy of the knots
    return built


def _check_order(order):
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        raise ValueError(f"order must be an integer between {MIN_ORDER} and {MAX_ORDER}, got {order!r}")
    if not MIN_ORDER <= order <= MAX_ORDER:
        raise ValueError(f"order must be between {MIN_ORDER} and {MAX_ORDER}, got {order}")


def _check_levels(levels):
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise ValueError(f"levels must be an integer of at least 1, got {levels!r}")


def _check_knots(knots, order):
    _check_order(order)
    knots = np.asarray(knots, dtype=float)
    if knots.ndim != 1:
        raise ValueError(f"knots must be one-dimensional, got shape {knots.shape}")
    if len(knots) < 2 * order:
        raise ValueError(
            f"a knot vector of order {order} needs at least {2 * order} knots, got {len(knots)}"
        )
    if not np.all(np.isfinite(knots)):
        raise ValueError("knots must be finite")
    start, end = knots[0], knots[-1]
    if not (np.all(knots[:order] == start) and np.all(knots[-order:] == end) and start < end):
        raise ValueError(f"knots must be clamped: the first and the last {order} knots equal, first < last")
    interior = knots[order:-order]
    if interior.size and not (
        interior[0] > start and interior[-1] < end and np.all(np.diff(interior) > 0)
    ):
        raise ValueError("interior knots must be strictly increasing and strictly inside the end knots")
    return knots
