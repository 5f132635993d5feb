"""Catalogues: many inputs, one output folder, all cores or a Dask cluster, identical results.

One small catalogue (four 2562-vertex meshes in three formats and one broken file) is embedded
and detected by the CLI serially, on a process pool and on a local Dask cluster; the watermarked
files must be byte-identical and the detections equal, and the broken file must be reported
while the others succeed.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from meshmark import batch, io
from meshmark.cli import main
from meshmark.demo import demo_mesh

KEY = "catalogue tests key"
GOOD = ["p0.ply", "p1.obj", "p2.off", "p3.ply"]
BROKEN = "broken.obj"


def run(*args):
    """The CLI in this process; ``result.stdout`` is the report, ``result.stderr`` the errors."""
    return CliRunner().invoke(main, [str(a) for a in args])


def listing(folder):
    return sorted(p.name for p in Path(folder).iterdir())


def without(mapping, *names):
    return {k: v for k, v in mapping.items() if k not in names}


@pytest.fixture(autouse=True)
def _no_debug_tracebacks(monkeypatch):
    monkeypatch.delenv("MESHMARK_DEBUG", raising=False)


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """A folder of originals: four small meshes and a broken OBJ."""
    folder = tmp_path_factory.mktemp("catalogue") / "parts"
    folder.mkdir()
    for seed, name in enumerate(GOOD):
        io.write_mesh(folder / name, *demo_mesh(subdivisions=4, seed=seed))
    (folder / BROKEN).write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    return folder


@pytest.fixture(scope="module")
def serial_run(parts):
    """The reference: the catalogue embedded in this process (``--jobs 1``)."""
    before = {name: (parts / name).read_bytes() for name in listing(parts)}
    out = parts.parent / "marked-serial"
    result = run("embed", parts, "-o", out, "--key", KEY, "--jobs", 1, "--json")
    return out, result, before


@pytest.fixture(scope="module")
def serial_detection(parts, serial_run):
    """The reference detection: the serially watermarked copies checked serially."""
    result = run("detect", serial_run[0], "--original", parts, "--key", KEY, "--jobs", 1, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


@pytest.fixture(scope="module")
def dask_address():
    """A local Dask cluster of two single-threaded worker processes."""
    try:
        import distributed
    except ImportError:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("dask.distributed is part of the test extra; under CI it must be installed")
        pytest.skip("dask.distributed is not installed (pip install 'meshmark[cluster]')")
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster:
        yield cluster.scheduler_address


# --------------------------------------------------------------------------- inputs and outputs


def test_folders_and_globs_expand_to_their_mesh_files_in_a_stable_order(tmp_path):
    for name in ("b.ply", "a.OBJ", "notes.txt", ".hidden.ply", "a.OBJ.meshmark.json", "sub/c.ply", "sub/d.stl"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text("")
    names = lambda paths: [p.relative_to(tmp_path).as_posix() for p in paths]
    assert names(batch.expand_inputs([tmp_path])) == ["a.OBJ", "b.ply"]  # sub-folders need a pattern
    assert names(batch.expand_inputs([tmp_path / "**" / "*.ply"])) == ["b.ply", "sub/c.ply"]
    # A file named twice (directly and through a folder) is one job; a missing file is kept for its job to report.
    assert names(batch.expand_inputs([tmp_path / "b.ply", tmp_path, tmp_path / "gone.ply"])) == ["b.ply", "a.OBJ", "gone.ply"]


@pytest.mark.parametrize("item", ["empty", "empty/*.ply", "*.nothing"])
def test_a_folder_or_pattern_without_meshes_is_a_clear_error(tmp_path, item):
    (tmp_path / "empty").mkdir()
    with pytest.raises(batch.CatalogueError, match="no mesh files"):
        batch.expand_inputs([tmp_path / item])


def test_the_output_mirrors_the_input_tree_so_two_files_of_one_name_do_not_clash(tmp_path, parts):
    for folder in ("a", "b/c"):
        (tmp_path / "deep" / folder).mkdir(parents=True)
        shutil.copy(parts / "p0.ply", tmp_path / "deep" / folder / "part.ply")
    result = run("embed", tmp_path / "deep" / "**" / "*.ply", "-o", tmp_path / "out", "--key", KEY, "--jobs", "1")
    assert result.exit_code == 0, result.output
    for folder in ("a", "b/c"):
        assert (tmp_path / "out" / folder / "part.ply").is_file()
        assert (tmp_path / "out" / folder / "part.ply.meshmark.json").is_file()
    # Detection finds each original at the same place in the mirrored tree, and mirrors its maps too.
    result = run("detect", tmp_path / "out" / "**" / "*.ply", "--original", tmp_path / "deep", "--key", KEY,
                 "--tamper-map", tmp_path / "maps", "--jobs", "1")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "maps" / "b" / "c" / "part.ply.tamper.ply").is_file()


def test_two_inputs_that_would_share_an_output_are_refused_before_anything_is_written(tmp_path, parts):
    (tmp_path / "a").mkdir()
    shutil.copy(parts / "p0.ply", tmp_path / "a" / "part.ply")
    shutil.copy(parts / "p0.ply", tmp_path / "a" / "Part.ply")  # one file on macOS and Windows
    result = run("embed", tmp_path / "a" / "part.ply", tmp_path / "a" / "Part.ply", "-o", tmp_path / "out", "--key", KEY)
    assert result.exit_code == 2 and len(result.stderr.splitlines()) == 1
    assert "would both be written to" in result.stderr
    assert listing(tmp_path) == ["a"]


def test_a_catalogue_never_writes_over_its_inputs(parts):
    before = {name: (parts / name).read_bytes() for name in listing(parts)}
    result = run("embed", parts, "-o", parts, "--key", KEY, "--force")
    assert result.exit_code == 2 and "would replace an input" in result.stderr
    assert {name: (parts / name).read_bytes() for name in listing(parts)} == before


def test_a_catalogue_needs_an_output_folder_and_one_kind_of_parallelism(parts, tmp_path):
    result = run("embed", parts, "--key", KEY)
    assert result.exit_code == 2 and "-o/--out-dir FOLDER" in result.stderr and len(result.stderr.splitlines()) == 1
    result = run("embed", parts, "-o", tmp_path / "out", "--key", KEY, "--jobs", 2, "--scheduler", "tcp://127.0.0.1:1")
    assert result.exit_code == 2 and "not both" in result.stderr


def test_without_dask_the_scheduler_option_says_what_to_install(parts, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # makes `import distributed` fail
    result = run("embed", parts, "-o", tmp_path / "out", "--key", KEY, "--scheduler", "tcp://127.0.0.1:8786")
    assert result.exit_code == 2 and len(result.stderr.splitlines()) == 1
    assert "pip install 'meshmark[cluster]'" in result.stderr
    assert listing(tmp_path) == []


# --------------------------------------------------------------------------- embedding and detecting


def test_a_bad_file_is_reported_and_the_others_are_watermarked(parts, serial_run):
    out, result, _ = serial_run
    assert result.exit_code == 2, result.output
    report = json.loads(result.stdout)
    assert [Path(r["input"]).name for r in report["results"]] == sorted(GOOD)
    assert [Path(r["output"]).name for r in report["results"]] == sorted(GOOD)
    for entry in report["results"]:
        assert entry["record_path"] == entry["output"] + ".meshmark.json"
        assert entry["distortion"]["rms"] == pytest.approx(1e-4, rel=0.1) and "total" in entry["timing"]
    [failure] = report["failures"]
    assert failure["input"] == str(parts / BROKEN) and BROKEN in failure["error"] and "\n" not in failure["error"]
    assert report["summary"] | {"seconds": 0} == {"files": 5, "succeeded": 4, "failed": 1, "backend": "serial",
                                                  "workers": 1, "seconds": 0}
    # Every good mesh and its record, nothing for the broken one, no temporary file.
    assert listing(out) == sorted(GOOD + [name + ".meshmark.json" for name in GOOD])


def test_an_existing_output_is_refused_file_by_file_and_left_untouched(parts, serial_run):
    out, _, _ = serial_run
    before = {name: (out / name).read_bytes() for name in listing(out)}
    result = run("embed", parts, "-o", out, "--key", KEY, "--jobs", 1)
    assert result.exit_code == 2
    errors = result.stderr.splitlines()
    assert len(errors) == 5 and sum("exists; use --force" in line for line in errors) == 4
    assert "watermarked 0 of 5 files" in result.stdout
    assert {name: (out / name).read_bytes() for name in listing(out)} == before


@pytest.mark.parametrize("backend", ["processes", "dask"])
def test_every_backend_writes_byte_identical_copies_and_detects_identically(backend, parts, serial_run, request):
    reference, serial_result, originals = serial_run
    how = ["--jobs", 2] if backend == "processes" else ["--scheduler", request.getfixturevalue("dask_address")]
    out = parts.parent / f"marked-{backend}"
    result = run("embed", parts, "-o", out, "--key", KEY, *how, "--json")
    assert result.exit_code == 2, result.output
    report, expected = json.loads(result.stdout), json.loads(serial_result.stdout)
    assert report["summary"]["backend"] == backend and report["summary"]["workers"] == 2
    assert [f["input"] for f in report["failures"]] == [str(parts / BROKEN)]
    assert listing(out) == listing(reference)
    for name in GOOD:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
        ours, theirs = (json.loads((folder / f"{name}.meshmark.json").read_text()) for folder in (out, reference))
        assert without(ours, "created", "mac") == without(theirs, "created", "mac")  # the MAC covers the time
    for ours, theirs in zip(report["results"], expected["results"]):
        assert without(ours, "timing", "output", "record_path", "record") == without(theirs, "timing", "output", "record_path", "record")

    # Detection: the same suspects checked on this backend and serially give the same numbers.
    result = run("detect", reference, "--original", parts, "--key", KEY, *how, "--json")
    assert result.exit_code == 0, result.output
    serial, other = request.getfixturevalue("serial_detection"), json.loads(result.stdout)
    assert other["summary"]["backend"] == backend and other["summary"]["detected"] == len(GOOD)
    assert [without(r, "timing") for r in other["results"]] == [without(r, "timing") for r in serial["results"]]
    assert all(r["detected"] and r["ber"] == 0.0 for r in serial["results"])
    assert {name: (parts / name).read_bytes() for name in listing(parts)} == originals  # inputs untouched


def test_detect_exits_1_when_a_suspect_is_not_marked_and_prints_a_table(parts, serial_run):
    reference, _, _ = serial_run
    result = run("detect", reference / "p0.ply", parts / "p3.ply", "--original", parts, "--record", reference,
                 "--key", KEY, "--jobs", 1)
    assert result.exit_code == 1, result.output
    lines = result.stdout.splitlines()
    assert lines[0].split()[:3] == ["suspect", "original", "detected"]
    assert lines[2].split()[2] == "yes" and lines[3].split()[2] == "NO"
    assert "detected in 1 of 2 suspects" in result.stdout


def test_a_suspect_without_an_original_is_a_failure_and_the_others_still_run(parts, serial_run, tmp_path):
    reference, _, _ = serial_run
    stray = tmp_path / "stray.ply"
    shutil.copy(reference / "p0.ply", stray)
    converted = tmp_path / "p3.obj"  # another format: matched to p3.ply by stem, its record by the original's name
    io.save_mesh(io.load_mesh(reference / "p3.ply"), io.load_mesh(reference / "p3.ply").vertices, converted)
    maps = tmp_path / "maps"
    result = run("detect", stray, converted, "--original", parts, "--record", reference, "--key", KEY,
                 "--tamper-map", maps, "--jobs", 1, "--json")
    assert result.exit_code == 2, result.output
    report = json.loads(result.stdout)
    [found] = report["results"]
    assert found["original"] == str(parts / "p3.ply") and found["record_path"] == str(reference / "p3.ply.meshmark.json")
    assert found["detected"] and found["tamper_map"] == str(maps / "p3.obj.tamper.ply")
    assert listing(maps) == ["p3.obj.tamper.ply"]
    [failure] = report["failures"]
    assert failure["input"] == str(stray) and "no original named stray.ply" in failure["error"]
    assert report["summary"]["detected"] == 1 and report["summary"]["failed"] == 1


# --------------------------------------------------------------------------- the executor interface


def _square(job, offset):
    return {"input": str(job), "value": job * job + offset}


@batch.register_backend("reversed-for-tests")
class _Reversed(batch.Executor):
    """Finishes the jobs in the reverse order, as a busy pool might."""

    def run(self, function, jobs, *shared):
        for index in reversed(range(len(jobs))):
            yield index, function(jobs[index], *shared)


def test_results_come_back_in_input_order_whatever_order_jobs_finish():
    assert {"serial", "processes", "dask", "reversed-for-tests"} <= set(batch.backend_names())
    seen = []
    with batch.make_executor("reversed-for-tests") as executor:
        report = batch.run(lambda job, key: _square(job, 1), [1, 2, batch.Failure("3", "3: bad"), 4], KEY, executor,
                           progress=seen.append)
    assert [r["value"] for r in report.results] == [2, 5, 17]
    assert report.failures == [batch.Failure("3", "3: bad")] and len(seen) == 4
    assert report.to_dict()["summary"]["backend"] == "reversed-for-tests"


def test_an_unknown_backend_is_a_catalogue_error_that_lists_the_known_ones():
    with pytest.raises(batch.CatalogueError, match=r"unknown backend 'slurm'; known backends: .*dask.*processes.*serial"):
        batch.make_executor("slurm")


def test_pool_workers_get_a_share_of_the_cores_for_their_own_threads(monkeypatch):
    """BLAS, OpenMP and the KD-tree queries (MESHMARK_THREADS) of each worker are limited, so
    that workers on every core do not each start a thread per core; the caller's environment is
    given back afterwards."""
    for name in batch.THREAD_LIMIT_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    with batch.make_executor("processes", workers=2) as executor:
        report = batch.run(os.getenv, list(batch.THREAD_LIMIT_VARIABLES), KEY, executor)
    values = list(report.results)
    assert len(values) == len(batch.THREAD_LIMIT_VARIABLES) and not report.failures
    assert all(isinstance(v, str) and 1 <= int(v) <= batch.available_cores() for v in values), values
    assert all(name not in os.environ for name in batch.THREAD_LIMIT_VARIABLES)
