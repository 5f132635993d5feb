"""Threads this process's own thread pools may use (scipy's KD-tree queries).

A catalogue's process pool (:class:`meshmark.batch.ProcessExecutor`) runs one job per core, so
its workers must not each start a thread per core as well: it sets ``MESHMARK_THREADS`` (cores
divided by workers) for them, as it sets ``OMP_NUM_THREADS`` and the like for BLAS and OpenMP.
"""
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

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


def on_threads(tasks):
    """The results of ``tasks`` (callables), in order, each on a thread of its own when the
    process may use more than one core (:func:`second_core`): for work that releases the GIL
    (scipy's sparse products, numpy's arithmetic), each task computing what it would alone."""
    if len(tasks) < 2 or not second_core():
        return [task() for task in tasks]
    with ThreadPoolExecutor(len(tasks)) as pool:
        return [future.result() for future in [pool.submit(task) for task in tasks]]


def lower_priority(step=10):
    """Lower the calling thread's scheduling priority by ``step`` nice levels, so that work made
    ahead, which may turn out not to be needed, leaves the cores to the work that is. On Linux
    only, where each thread has a nice value of its own; elsewhere nothing is done."""
    if not sys.platform.startswith("linux"):
        return
    try:
        thread = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, thread, min(19, os.getpriority(os.PRIO_PROCESS, thread) + step))
    except (AttributeError, OSError):
        pass
