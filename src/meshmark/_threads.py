"""Threads this process's own thread pools may use (scipy's KD-tree queries).

A catalogue's process pool (:class:`meshmark.batch.ProcessExecutor`) runs one job per core, so
its workers must not each start a thread per core as well: it sets ``MESHMARK_THREADS`` (cores
divided by workers) for them, as it sets ``OMP_NUM_THREADS`` and the like for BLAS and OpenMP.
"""
import os

VARIABLE = "MESHMARK_THREADS"


def second_core() -> bool:
    """Whether this process may run work on a second core beside its own: there is one, and it
    is not one of a pool's workers limited to one thread (``MESHMARK_THREADS=1``)."""
    return pool_threads() != 1 and (os.cpu_count() or 1) > 1


def pool_threads() -> int:
    """``MESHMARK_THREADS`` when it is a positive integer, else -1 (every core, scipy's convention).

    >>> os.environ[VARIABLE] = "1"; pool_threads()
    1
    >>> del os.environ[VARIABLE]; pool_threads()
    -1
    """
    try:
        threads = int(os.environ.get(VARIABLE, ""))
    except ValueError:
        return -1
    return threads if threads >= 1 else -1
