"""``meshmark index`` and ``meshmark detect --catalogue``: a renamed leak traced from the command
line, incremental re-runs, a corrupt or foreign index refused (and never overwritten), many
suspects at once, and a fast ``--help``."""
import json
import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

import meshmark
from meshmark import attacks, io
from meshmark.cli import main
from meshmark.demo import demo_mesh

KEY = "catalogue cli key"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def owner(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_catalogue")
    for folder in ("originals", "marked", "found"):
        (root / folder).mkdir()
    for seed in range(3):
        original = root / "originals" / f"part{seed}.ply"
        io.write_mesh(original, *demo_mesh(subdivisions=4, seed=seed + 40))
        meshmark.embed(str(original), KEY).save(root / "marked" / f"part{seed}.ply")
    for seed, name, attack in ((0, "leak_0042.obj", "crop:0.3"), (2, "leak_0043.off", "noise:0.002")):
        marked = io.load_mesh(root / "marked" / f"part{seed}.ply")
        io.write_mesh(root / "found" / name, *attacks.apply(attack + "+similarity+reorder", marked.vertices,
                                                             marked.faces, seed=seed))
    return root


def test_index_then_detect_a_renamed_leak_reports_its_original_and_the_candidates(owner):
    index = owner / "catalogue.mmi"
    made = run("index", owner / "originals", "-o", index, "--jobs", "1", "--json")
    assert made.exit_code == 0, made.output
    assert json.loads(made.output)["originals"] == 3 and json.loads(made.output)["added"] == 3
    found = run("detect", owner / "found" / "leak_0042.obj", "--catalogue", index, "--key", KEY,
                "--record", owner / "marked", "--candidates", "3", "--json")
    assert found.exit_code == 0, found.output
    report = json.loads(found.output)
    assert os.path.basename(report["original"]) == "part0.ply" and report["detected"] is True
    assert report["tried"] == 3 and len(report["candidates"]) == 3
    assert {"path", "rank", "signature_distance"} <= set(report["candidates"][0])
    # The three originals are blobs of one generator, nearly one shape after a crop, so the
    # signature may rank another first; detection decides, and reports the one it proved.
    proved = next(c for c in report["candidates"] if c["path"] == report["original"])
    assert proved["p_false_positive"] == report["p_false_positive"] < 1e-6
    assert all(not c.get("detected") for c in report["candidates"] if c["rank"] < proved["rank"])
    for field in ("correlation", "ber", "threshold", "message", "registration", "p_false_positive_uncorrected"):
        assert field in report
    table = run("detect", owner / "found" / "leak_0042.obj", "--catalogue", index, "--key", KEY,
                "--record", owner / "marked")
    assert table.exit_code == 0 and "WATERMARK DETECTED" in table.output and "part0.ply" in table.output


def test_an_unmarked_suspect_exits_1_with_no_original(owner):
    index = owner / "plain.mmi"
    assert run("index", owner / "originals", "-o", index, "--jobs", "1").exit_code == 0
    result = run("detect", owner / "originals" / "part1.ply", "--catalogue", index, "--key", KEY,
                 "--record", owner / "marked", "--json")
    assert result.exit_code == 1, result.output
    assert json.loads(result.output)["original"] is None


def test_many_suspects_find_their_originals_in_one_run(owner):
    index = owner / "many.mmi"
    assert run("index", owner / "originals", "-o", index, "--jobs", "1").exit_code == 0
    result = run("detect", owner / "found", "--catalogue", index, "--key", KEY, "--record", owner / "marked",
                 "--jobs", "1", "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert sorted(os.path.basename(r["original"]) for r in out["results"]) == ["part0.ply", "part2.ply"]
    assert out["summary"]["detected"] == 2 and out["failures"] == []


def test_rerunning_index_recomputes_nothing_and_drops_a_removed_original(owner, tmp_path):
    folder = tmp_path / "originals"
    folder.mkdir()
    for name in ("part0.ply", "part1.ply"):
        (folder / name).write_bytes((owner / "originals" / name).read_bytes())
    index = tmp_path / "c.mmi"
    assert run("index", folder, "-o", index, "--jobs", "1").exit_code == 0
    again = run("index", folder, "-o", index, "--json")
    assert json.loads(again.output)["computed"] == 0 and json.loads(again.output)["unchanged"] == 2
    os.remove(folder / "part1.ply")
    dropped = run("index", folder, "-o", index, "--json")
    assert json.loads(dropped.output)["dropped"] == 1 and json.loads(dropped.output)["originals"] == 1


def test_a_corrupt_index_is_refused_in_one_line_and_only_force_rebuilds_it(owner, tmp_path):
    index = tmp_path / "c.mmi"
    assert run("index", owner / "originals" / "part0.ply", "-o", index).exit_code == 0
    data = index.read_bytes()
    index.write_bytes(data[:-40])
    for args in (["detect", owner / "found" / "leak_0042.obj", "--catalogue", index, "--key", KEY],
                 ["index", owner / "originals", "-o", index]):
        result = run(*args)
        assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
        assert str(index) in result.output and "corrupt" in result.output
    assert index.read_bytes() == data[:-40]  # refused, not rewritten
    assert run("index", owner / "originals", "-o", index, "--force").exit_code == 0


def test_a_file_that_is_not_an_index_is_never_overwritten(owner, tmp_path):
    precious = tmp_path / "notes.mmi"
    precious.write_text("my notes\n")
    result = run("index", owner / "originals", "-o", precious, "--force")
    assert result.exit_code == 2 and "is not a meshmark catalogue index" in result.output
    assert precious.read_text() == "my notes\n"


def test_usage_errors_are_one_line(owner):
    leak = owner / "found" / "leak_0042.obj"
    for args in (["detect", leak, "--candidates", "2", "--key", KEY],
                 ["detect", leak, "--catalogue", owner / "none.mmi", "--original", leak, "--key", KEY],
                 ["detect", leak, "--catalogue", owner / "none.mmi", "--key", KEY]):
        result = run(*args)
        assert result.exit_code == 2 and result.output.count("\n") == 1, result.output


def test_index_help_does_not_load_numpy():
    code = ("import sys\nfrom meshmark.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "print(' '.join(sys.modules), file=sys.stderr)")
    for args in (["--help"], ["index", "--help"]):
        done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True)
        loaded = {name.partition(".")[0] for name in done.stderr.splitlines()[-1].split()}
        assert "index" in done.stdout and not loaded & {"numpy", "scipy", "trimesh", "pymeshlab"}


def test_the_listed_help_of_index_is_the_commands_own():
    from meshmark.cli_catalogue import index_command

    listed = main.get_command(None, "index")
    assert listed.help == index_command.help.split("\n")[0]
