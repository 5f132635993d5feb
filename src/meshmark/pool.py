"""How a catalogue's local worker processes start, light enough to run first thing in a command.

The workers of :class:`meshmark.batch.ProcessExecutor` are forked from a ``forkserver`` that
imports the pipeline once (``WORKER_PRELOAD``: 0.5-0.6 s of imports on a quiet core). This module imports
nothing but the standard library, so that the command line can start that server before it
imports numpy and the rest itself (:func:`start_early`): the server's imports then run on a
second core while the command imports and plans its batch, instead of after it.

>>> is_catalogue(["part.obj"]), is_catalogue(["a.obj", "b.obj"]), is_catalogue(["*.obj"])
(False, True, True)
"""
from __future__ import annotations

import contextlib
import glob
import multiprocessing
import os
from pathlib import Path

from ._threads import VARIABLE as POOL_THREADS_VARIABLE

# forkserver where the platform has one; spawn elsewhere (Windows), never fork (see ProcessExecutor).
START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
# Thread pools that read their size from the environment when their library loads.
THREAD_LIMIT_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                          "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS",
                          POOL_THREADS_VARIABLE)
# What every job imports, imported once by the forkserver, so that no worker imports it again (a
# missing optional one is skipped). Not trimesh: only the formats meshmark.io does not read itself
# need it, and a worker that meets one imports it once.
WORKER_PRELOAD = ("meshmark.batch", "meshmark.api", "meshmark.schemes.bnbw", "meshmark.schemes.cho2007",
                  "meshmark.layout", "meshmark.modulation", "meshmark.synthesis", "meshmark.resample",
                  "meshmark.rays", "meshmark.bnbw", "embreex",
                  "scipy.spatial")  # registration imports it on first use


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the platform tells, else all)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def is_pattern(item) -> bool:
    """Whether ``item`` is a glob pattern rather than the name of a file that exists."""
    return glob.has_magic(str(item)) and not Path(item).exists()


def is_catalogue(items, *, folders=()) -> bool:
    """Whether a command line names a batch rather than one file.

    A batch is several inputs, a folder, or a glob pattern (that is not itself a file name), or
    a single input with one of ``folders`` (e.g. the output) an existing folder or ending in a
    path separator.

    >>> is_catalogue(["part.obj"], folders=["marked/"])
    True
    """
    items = list(items)
    if len(items) != 1:
        return True
    if Path(items[0]).is_dir() or is_pattern(items[0]):
        return True
    return any(f is not None and (Path(f).is_dir() or str(f).endswith(("/", os.sep))) for f in folders)


def thread_limits(workers: int) -> dict:
    """The environment that gives each of ``workers`` workers its share of the cores' threads."""
    threads = str(max(1, available_cores() // max(1, workers)))
    return {name: threads for name in THREAD_LIMIT_VARIABLES}


def context(start_method: str = START_METHOD):
    """The multiprocessing context a pool starts its workers with (the forkserver's preload set)."""
    chosen = multiprocessing.get_context(start_method)
    if start_method == "forkserver":
        chosen.set_forkserver_preload(list(WORKER_PRELOAD))
    return chosen


@contextlib.contextmanager
def limited_threads(workers: int):
    """Within the block, :func:`thread_limits` for the variables not already set; given back after."""
    saved = {name: os.environ.get(name) for name in THREAD_LIMIT_VARIABLES}
    for name, value in thread_limits(workers).items():
        os.environ.setdefault(name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def start_forkserver(workers: int) -> None:
    """Start the forkserver now, unless it runs already or the platform has none; returns at once,
    the server importing ``WORKER_PRELOAD`` in the background. It keeps the environment it starts
    with, so it starts with ``workers``' thread limits (the caller's own are given back)."""
    if START_METHOD != "forkserver":
        return
    from multiprocessing import forkserver

    context("forkserver")
    with limited_threads(workers):
        forkserver.ensure_running()


def start_early(items, *, folders=(), jobs=None, scheduler=None) -> None:
    """For a command about to run a catalogue on a local pool (``items`` a batch, more than one
    worker, no Dask ``scheduler``), start the pool's forkserver now: see the module's docstring.
    Anything else (one file, ``--jobs 1``, a cluster) starts nothing."""
    workers = jobs or available_cores()
    if scheduler is None and workers > 1 and is_catalogue(items, folders=folders):
        start_forkserver(workers)
