"""Nothing lost, nothing half-made: `meshmark embed` killed at any write step (SIGKILL, by step,
through the MESHMARK_TEST_FAULT hook of meshmark.io.atomic), on a full disk, or racing another
writer. The invariants: the input is intact, no partial file is visible, a mesh is never visible
without its record (or beside another mesh's), and after the next run nothing is left over.

A longer sweep (every step of a single and a catalogue run) is ``python benchmarks/crash_sweep.py``.
"""
import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from meshmark import io
from meshmark.cli import main
from meshmark.demo import demo_mesh
from meshmark.io import atomic
from meshmark.keys import Key, write_key_file
from meshmark.record import mesh_hash

RECORD = "out.obj.meshmark.json"


@pytest.fixture(autouse=True)
def _no_debug_tracebacks(monkeypatch):
    monkeypatch.delenv("MESHMARK_DEBUG", raising=False)
    monkeypatch.delenv(atomic.FAULT_VARIABLE, raising=False)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A 10,242-vertex OBJ (about 1 MB: several write steps) and two private key files."""
    folder = tmp_path_factory.mktemp("crash")
    io.write_mesh(folder / "in.obj", *demo_mesh(subdivisions=5))
    for name in ("a.key", "b.key"):
        write_key_file(folder / name, Key.generate())
    return folder


def run(*args, env=None):
    """The CLI in this process (the 'next run')."""
    return CliRunner().invoke(main, [str(a) for a in args], env=env)


def meshmark(*args, fault=None, cwd=None):
    """The CLI as a process of its own, killing itself at write step `fault`."""
    env = {**os.environ, atomic.FAULT_VARIABLE: str(fault)} if fault else dict(os.environ)
    command = [sys.executable, "-c", "import sys; from meshmark.cli import main; sys.argv[0] = 'meshmark'; main()"]
    return subprocess.run(command + [str(a) for a in args], env=env, cwd=cwd, capture_output=True, text=True)


def steps(*args):
    """The write steps of a run, in order: (label, file name)."""
    log = Path(os.environ.get("TMPDIR", "/tmp")) / f"meshmark-steps-{os.getpid()}-{len(args)}.log"
    log.unlink(missing_ok=True)
    result = run(*args, env={atomic.STEPS_VARIABLE: str(log)})
    assert result.exit_code == 0, result.output
    lines = [line.split("\t") for line in log.read_text().splitlines()]
    log.unlink()
    return [(label, name) for _, label, name in lines]


def hidden(folder):
    return sorted(p.name for p in Path(folder).iterdir() if p.name.startswith("."))


def assert_consistent(folder, names=("out.obj",)):
    """No partial file and no mesh without its own record; returns the names of complete pairs."""
    complete = []
    for name in names:
        mesh, record = Path(folder) / name, Path(folder) / (name + ".meshmark.json")
        if record.exists():
            json.loads(record.read_text())  # a visible record is whole
        if mesh.exists():
            assert record.exists(), f"{name} is visible without its record"
            loaded = io.load_mesh(mesh)  # a visible mesh is whole
            named = json.loads(record.read_text())["watermarked"]["sha256"]
            assert named == mesh_hash(loaded.vertices, loaded.faces), f"{name} is beside another mesh's record"
            complete.append(name)
    return complete


def fingerprint(folder, name="out.obj"):
    return json.loads((Path(folder) / (name + ".meshmark.json")).read_text())["key_fingerprint"]


def kill_points(all_steps, wanted):
    """1-based step numbers of the `wanted` (label, name, occurrence) steps."""
    points = []
    for label, name, occurrence in wanted:
        matches = [i for i, step in enumerate(all_steps, 1) if step == (label, name)]
        points.append(matches[occurrence])
    return points


def test_embed_killed_at_any_step_leaves_the_input_whole_and_no_half_made_output(work, tmp_path):
    source = (work / "in.obj").read_bytes()
    listing = tmp_path / "listing"
    listing.mkdir()
    arguments = ["embed", work / "in.obj", "--key-file", work / "a.key", "--bits", "16"]
    all_steps = steps(*arguments, "-o", listing / "out.obj")
    assert ("publish", RECORD) in all_steps and all_steps.index(("publish", RECORD)) < all_steps.index(("publish", "out.obj"))
    # Mid-way through the mesh's bytes; with the record published but not the mesh; after the commit.
    points = kill_points(all_steps, [("write", "out.obj", 1), ("publish", "out.obj", 0), ("cleanup", RECORD, 0)])
    for point in points:
        folder = tmp_path / f"kill{point}"
        folder.mkdir()
        killed = meshmark(*arguments, "-o", folder / "out.obj", fault=point)
        assert killed.returncode == -9, (point, killed.stderr)
        assert (work / "in.obj").read_bytes() == source
        finished = assert_consistent(folder)
        again = run(*arguments, "-o", folder / "out.obj")  # the next run
        if finished:  # the killed run had passed its commit point: the output is there, and complete
            assert again.exit_code == 2 and "exists" in again.stderr
        else:
            assert again.exit_code == 0, (point, again.output)
        assert assert_consistent(folder) == ["out.obj"] and hidden(folder) == [], point
    assert (work / "in.obj").read_bytes() == source


def test_embed_force_killed_while_replacing_never_shows_a_mesh_beside_the_old_record(work, tmp_path):
    """Regression: with --force, a failure between the mesh and the record left the new mesh
    beside the old record, and detection then said 'not detected' with no warning."""
    arguments = ["embed", work / "in.obj", "--bits", "16", "--force"]
    listing = tmp_path / "listing"
    listing.mkdir()
    assert run(*arguments, "-o", listing / "out.obj", "--key-file", work / "a.key").exit_code == 0
    old_pair = {name: (listing / name).read_bytes() for name in ("out.obj", RECORD)}
    old = fingerprint(listing)
    all_steps = steps(*arguments, "-o", listing / "out.obj", "--key-file", work / "b.key")
    # The old mesh gone but not its record; the new record published but not the new mesh.
    points = kill_points(all_steps, [("remove old", RECORD, 0), ("publish", "out.obj", 0)])
    new = fingerprint(listing)
    for point in points:
        folder = tmp_path / f"kill{point}"
        folder.mkdir()
        for name, content in old_pair.items():  # the pair key A made
            (folder / name).write_bytes(content)
        killed = meshmark(*arguments, "-o", folder / "out.obj", "--key-file", work / "b.key", fault=point)
        assert killed.returncode == -9, killed.stderr
        assert_consistent(folder)  # the old pair, a record alone or nothing: never a mixed pair
        assert run(*arguments, "-o", folder / "out.obj", "--key-file", work / "b.key").exit_code == 0
        assert assert_consistent(folder) == ["out.obj"] and hidden(folder) == []
        assert fingerprint(folder) == new != old


def test_a_catalogue_killed_midway_resumes_with_every_file_complete(work, tmp_path):
    inputs = tmp_path / "parts"
    inputs.mkdir()
    for seed, name in enumerate(("a.obj", "b.obj"), 1):
        io.write_mesh(inputs / name, *demo_mesh(subdivisions=4, seed=seed))
    arguments = ["embed", inputs, "--key-file", work / "a.key", "--bits", "16", "--jobs", "1"]
    all_steps = steps(*arguments, "-o", tmp_path / "listing")
    [point] = kill_points(all_steps, [("publish", "b.obj", 0)])  # b's record is out, b's mesh is not
    killed = meshmark(*arguments, "-o", tmp_path / "out", fault=point)
    assert killed.returncode == -9
    names = ("a.obj", "b.obj")
    assert assert_consistent(tmp_path / "out", names) == ["a.obj"]
    resumed = run(*arguments, "-o", tmp_path / "out", "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert "2 of 2 files (1 already complete, kept)" in resumed.stdout
    assert assert_consistent(tmp_path / "out", names) == list(names) and hidden(tmp_path / "out") == []


def test_a_dying_worker_loses_only_its_own_file(work, tmp_path):
    inputs = tmp_path / "parts"
    inputs.mkdir()
    for seed, name in enumerate(("a.obj", "b.obj", "c.obj"), 1):
        io.write_mesh(inputs / name, *demo_mesh(subdivisions=4, seed=seed))
    env = {**os.environ, atomic.FAULT_VARIABLE: "1:b.obj*"}  # every process that starts writing b.obj dies
    command = [sys.executable, "-c", "import sys; from meshmark.cli import main; sys.argv[0] = 'meshmark'; main()"]
    result = subprocess.run(command + ["embed", str(inputs), "-o", str(tmp_path / "out"), "--key-file",
                                       str(work / "a.key"), "--bits", "16", "--jobs", "2"],
                            env=env, capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        f"meshmark: error: {inputs / 'b.obj'}: the worker process died on this file (killed, or out of memory); "
        "the other files were not affected"]
    assert assert_consistent(tmp_path / "out", ("a.obj", "b.obj", "c.obj")) == ["a.obj", "c.obj"]


class _DiesWhenSent:
    """A result whose worker dies while sending it back: after the job's marker is gone."""

    def __reduce__(self):
        os._exit(1)


def _embed_then_die_once(job, key):
    """Embeds for real; the first time, the worker then dies before its result reaches the pool."""
    from meshmark import batch

    result = batch.embed_file(job, key)
    flag = job.output.with_suffix(".died")
    if flag.exists():
        return result
    flag.touch()
    return _DiesWhenSent()


def test_a_job_that_finished_just_before_the_pool_broke_keeps_its_output(tmp_path):
    """Regression (the flaky dying-worker test): a job whose result was lost with a broken pool,
    after it had published its output, was run again plainly and failed as "exists"."""
    from meshmark import batch

    io.write_mesh(tmp_path / "a.obj", *demo_mesh(subdivisions=3, seed=1))
    [job] = batch.plan_embedding([tmp_path / "a.obj"], tmp_path / "out", bits=16)
    with batch.make_executor("processes", workers=1) as executor:
        [(index, result)] = list(executor.run(_embed_then_die_once, [job], "a key"))
    assert index == 0 and not isinstance(result, batch.Failure), result
    assert result["resumed"] is True and assert_consistent(tmp_path / "out", ("a.obj",)) == ["a.obj"]


def test_two_writers_racing_for_one_output_without_force_one_wins(work, tmp_path):
    """Regression: both exited 0 in 8 of 10 races; the loser's copy replaced the winner's."""
    command = [sys.executable, "-c", "import sys; from meshmark.cli import main; sys.argv[0] = 'meshmark'; main()"]
    racers = [subprocess.Popen(command + ["embed", str(work / "in.obj"), "-o", str(tmp_path / "out.obj"),
                                          "--key-file", str(work / key), "--bits", "16"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for key in ("a.key", "b.key")]
    outcomes = [(racer.wait(), racer.stderr.read()) for racer in racers]
    for racer in racers:
        racer.stdout.close()
        racer.stderr.close()
    codes = sorted(code for code, _ in outcomes)
    assert codes == [0, 2], outcomes
    assert "exists; use --force to overwrite" in [text for code, text in outcomes if code == 2][0]
    winner = "a.key" if outcomes[0][0] == 0 else "b.key"
    assert assert_consistent(tmp_path) == ["out.obj"] and hidden(tmp_path) == []
    assert fingerprint(tmp_path) == Key.from_file(work / winner).fingerprint()


@contextlib.contextmanager
def small_disk(folder, size):
    """A tmpfs of `size` bytes mounted on `folder` (needs root); None when it cannot be mounted."""
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                             capture_output=True).returncode == 0 if os.geteuid() == 0 else False
    try:
        yield mounted
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def test_a_full_disk_keeps_the_old_pair_and_leaves_no_temporary(work, tmp_path):
    """Regression: with --force a full disk at the record left the new mesh beside the old record.
    On a real small file system (a tmpfs) when the test may mount one, else by injecting ENOSPC."""
    small = demo_mesh(subdivisions=3)
    with small_disk(tmp_path / "disk", 600_000) as mounted:
        folder = tmp_path / "disk"
        io.write_mesh(folder / "small.obj", *small)
        arguments = ["--key-file", work / "a.key", "--bits", "16"]
        assert run("embed", folder / "small.obj", "-o", folder / "out.obj", *arguments).exit_code == 0
        before = {name: (folder / name).read_bytes() for name in ("out.obj", RECORD)}
        calls, real_write = {"n": 0}, os.write

        def filling(fd, data):  # without a tmpfs: the disk fills up at the 3rd write call
            calls["n"] += 1
            if calls["n"] >= 3:
                raise OSError(28, "No space left on device")
            return real_write(fd, data)

        with pytest.MonkeyPatch.context() as patch:
            if not mounted:
                patch.setattr(atomic.os, "write", filling)
            full = run("embed", work / "in.obj", "-o", folder / "out.obj", *arguments, "--force")  # 1 MB: too big
        assert full.exit_code == 2 and len(full.stderr.splitlines()) == 1, full.output
        assert "No space left on device" in full.stderr and "out.obj" in full.stderr
        assert {name: (folder / name).read_bytes() for name in ("out.obj", RECORD)} == before
        assert hidden(folder) == []
        assert run("embed", work / "in.obj", "-o", folder / "new.obj", *arguments).exit_code == 2
        assert sorted(p.name for p in folder.iterdir()) == ["out.obj", RECORD, "small.obj"]


def test_detection_says_when_the_record_beside_a_mesh_names_another_mesh(work, tmp_path):
    """The record names the mesh it was written with: a mesh replaced (or edited) without its
    record is said so plainly, instead of a silent 'not detected'."""
    small = tmp_path / "small.obj"
    io.write_mesh(small, *demo_mesh(subdivisions=4))
    assert run("embed", small, "-o", tmp_path / "out.obj", "--key-file", work / "a.key", "--bits", "16").exit_code == 0
    fine = run("detect", tmp_path / "out.obj", "--original", small, "--key-file", work / "a.key")
    assert fine.exit_code == 0 and "was not written with" not in fine.stdout
    (tmp_path / "out.obj").write_bytes(small.read_bytes())  # the mesh replaced, the record kept
    mixed = run("detect", tmp_path / "out.obj", "--original", small, "--key-file", work / "a.key")
    assert f"note: {tmp_path / RECORD} was not written with {tmp_path / 'out.obj'} as it is now" in mixed.stdout


def test_resume_keeps_only_outputs_made_with_the_same_settings(work, tmp_path):
    inputs = tmp_path / "parts"
    inputs.mkdir()
    for seed, name in enumerate(("a.obj", "b.obj"), 1):
        io.write_mesh(inputs / name, *demo_mesh(subdivisions=4, seed=seed))
    arguments = ["embed", inputs, "-o", tmp_path / "out", "--key-file", work / "a.key", "--jobs", "1"]
    assert run(*arguments, "--bits", "16").exit_code == 0
    again = run(*arguments, "--bits", "16", "--resume")
    assert again.exit_code == 0 and "2 of 2 files (2 already complete, kept)" in again.stdout
    other = run(*arguments, "--bits", "24", "--resume")
    assert other.exit_code == 2 and other.stderr.count("exists but is not a complete output") == 2
    stranger = run(*arguments[:-4], "--key-file", work / "b.key", "--jobs", "1", "--bits", "16", "--resume")
    assert stranger.exit_code == 2 and "made with another key" in stranger.stderr
