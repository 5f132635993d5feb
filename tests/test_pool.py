"""A catalogue's worker processes: the forkserver starts before the command imports the pipeline,
with the workers' thread limits, and imports everything a job needs."""
from __future__ import annotations

import importlib
import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from meshmark import io, pool
from meshmark.cli import main
from meshmark.demo import demo_mesh

KEY = "pool tests key"


@pytest.fixture
def started(monkeypatch):
    """The worker counts :func:`pool.start_forkserver` was called with (nothing is started)."""
    calls = []
    monkeypatch.setattr(pool, "start_forkserver", calls.append)
    return calls


@pytest.fixture
def parts(tmp_path):
    folder = tmp_path / "parts"
    folder.mkdir()
    for seed in (1, 2):
        io.write_mesh(folder / f"part{seed}.ply", *demo_mesh(subdivisions=4, seed=seed))
    return folder


def test_every_preloaded_module_exists():
    """The forkserver skips a module it cannot import without a word, so a stale name would only
    make every worker import it again, silently."""
    for name in pool.WORKER_PRELOAD:
        importlib.import_module(name)


@pytest.mark.parametrize("verb", ["embed", "detect"])
def test_a_catalogue_on_a_local_pool_starts_the_forkserver_before_importing_numpy(parts, tmp_path, verb):
    """In a fresh process, as a user runs it: the command's first start of the forkserver comes
    before it imports numpy (so the server's imports overlap its own), and the batch succeeds."""
    marked = tmp_path / "marked"
    if verb == "detect":
        assert CliRunner().invoke(main, ["embed", str(parts), "-o", str(marked), "--key", KEY]).exit_code == 0
    arguments = {"embed": [str(parts), "-o", str(tmp_path / "out")],
                 "detect": [str(marked), "--original", str(parts)]}[verb]
    script = """
import sys
from meshmark import pool
started = pool.start_forkserver
def recorded(workers):
    print("start", workers, "numpy" in sys.modules, file=sys.stderr)
    started(workers)
pool.start_forkserver = recorded
if __name__ == "__main__":
    from meshmark.cli import main
    main()
"""
    done = subprocess.run([sys.executable, "-c", script, verb, *arguments, "--key", KEY, "--jobs", "2"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    starts = [line.split() for line in done.stderr.splitlines() if line.startswith("start ")]
    assert starts and starts[0] == ["start", "2", "False"], done.stderr


@pytest.mark.parametrize("arguments", [
    ["{parts}/part1.ply", "-o", "{out}/one.ply"],  # one file
    ["{parts}", "-o", "{out}/serial", "--jobs", "1"],  # a catalogue, serially
    ["{parts}", "-o", "{out}/cluster", "--scheduler", "tcp://127.0.0.1:9"],  # a cluster (unreachable: exit 2)
])
def test_nothing_else_starts_a_forkserver(started, parts, tmp_path, arguments):
    arguments = [a.format(parts=parts, out=tmp_path) for a in arguments]
    CliRunner().invoke(main, ["embed", *arguments, "--key", KEY])
    assert started == []


def test_start_early_only_for_a_batch_on_more_than_one_worker(started):
    pool.start_early(["a.ply", "b.ply"], jobs=2)
    pool.start_early(["a.ply", "b.ply"], jobs=1)
    pool.start_early(["a.ply"], folders=["out.ply"], jobs=2)
    pool.start_early(["a.ply", "b.ply"], jobs=2, scheduler="tcp://host:8786")
    assert started == [2]


@pytest.mark.skipif(pool.START_METHOD != "forkserver", reason="this platform has no forkserver")
def test_the_early_forkserver_gives_workers_their_thread_limits_and_leaves_the_caller_alone():
    """In a fresh process (one forkserver per process): started early, the server keeps the
    workers' limits, which the pool's workers then see, while the caller's own environment is as
    it was between the start and the pool."""
    names = list(pool.THREAD_LIMIT_VARIABLES)
    script = f"""
import os, sys
from meshmark import batch, pool
if __name__ == "__main__":
    names = {names!r}
    pool.start_forkserver(2)
    assert all(name not in os.environ for name in names), "the caller's environment changed"
    with batch.make_executor("processes", workers=2) as executor:
        report = batch.run(os.getenv, names, "k", executor)
    print(" ".join(report.results))
"""
    environment = {k: v for k, v in os.environ.items() if k not in names}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=environment,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    expected = pool.thread_limits(2)
    assert done.stdout.split() == [expected[name] for name in names]
