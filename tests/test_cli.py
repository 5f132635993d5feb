"""The command line: exit codes, JSON reports, refusing to overwrite, one-line errors, a fast start."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from meshmark import io
from meshmark.cli import main
from meshmark.demo import demo_mesh


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    v, f = demo_mesh(subdivisions=5)
    original = folder / "blob.ply"
    io.write_mesh(original, v, f)
    runner = CliRunner()
    marked = folder / "blob_marked.ply"
    result = runner.invoke(main, ["embed", str(original), "-o", str(marked), "--key", "cli key", "--json"])
    assert result.exit_code == 0, result.output
    return folder, original, marked, json.loads(result.output)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_detect_says_when_the_copy_carries_the_mark_reversed(files, tmp_path):
    folder, original, marked, _ = files
    v = io.load_mesh(original).vertices
    mesh = io.load_mesh(marked)
    reversed_copy = tmp_path / "reversed.ply"
    io.write_mesh(reversed_copy, 2 * v - mesh.vertices, mesh.faces)
    record = folder / "blob_marked.ply.meshmark.json"
    table = run("detect", reversed_copy, "--original", original, "--key", "cli key", "--record", record)
    assert table.exit_code == 0, table.output
    assert "WATERMARK DETECTED" in table.output and "INVERTED" in table.output
    report = json.loads(run("detect", reversed_copy, "--original", original, "--key", "cli key", "--record", record,
                            "--json").output)
    assert report["detected"] is True and report["polarity"] == "inverted" and report["ber"] == 0.0
    normal = json.loads(run("detect", marked, "--original", original, "--key", "cli key", "--json").output)
    assert normal["polarity"] == "normal"


def test_version_and_help():
    assert run("--version").output.startswith("meshmark, version")
    out = run("--help").output
    for command in ("embed", "detect", "attack", "demo", "keygen"):
        assert command in out


def test_embed_json_reports_distortion_timing_and_writes_the_record(files):
    folder, original, marked, report = files
    assert marked.exists() and (folder / "blob_marked.ply.meshmark.json").exists()
    assert report["distortion"]["rms"] == pytest.approx(1e-4, rel=0.1)
    assert report["distortion"]["hausdorff"] > 0 and "total" in report["timing"]
    record = json.loads((folder / "blob_marked.ply.meshmark.json").read_text())
    assert "cli key" not in json.dumps(record) and record["scheme"] == "bnbw"


def test_detect_exits_0_with_the_json_fields_users_rely_on(files):
    folder, original, marked, _ = files
    result = run("detect", marked, "--original", original, "--key", "cli key", "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    for field in ("detected", "correlation", "ber", "p_false_positive", "threshold", "message", "message_ok",
                  "tampered_fraction", "registration", "timing"):
        assert field in report
    assert report["detected"] is True and report["ber"] == 0.0
    assert set(report["registration"]) >= {"rotation_degrees", "scale", "translation"}


def test_detect_exits_1_for_the_wrong_key_and_for_the_unmarked_original(files):
    folder, original, marked, _ = files
    assert run("detect", marked, "--original", original, "--key", "wrong").exit_code == 1
    record = folder / "blob_marked.ply.meshmark.json"
    assert run("detect", original, "--original", original, "--key", "cli key", "--record", record).exit_code == 1


def test_detect_writes_a_tamper_map_after_an_attack(files):
    folder, original, marked, _ = files
    cropped = folder / "cropped.ply"
    assert run("attack", marked, "-o", cropped, "crop:0.3", "--seed", 1).exit_code == 0
    tamper = folder / "tamper.ply"
    result = run("detect", cropped, "--original", original, "--key", "cli key",
                 "--record", folder / "blob_marked.ply.meshmark.json", "--tamper-map", tamper)
    assert result.exit_code == 0, result.output
    colours = np.asarray(trimesh.load(tamper, process=False).visual.vertex_colors)
    assert (colours[:, 0] == 255).mean() > 0.2


def test_embed_refuses_an_existing_output_without_force(files):
    folder, original, marked, _ = files
    before = marked.read_bytes()
    result = run("embed", original, "-o", marked, "--key", "cli key")
    assert result.exit_code == 2 and "exists" in result.output and "--force" in result.output
    assert marked.read_bytes() == before
    assert run("embed", original, "-o", marked, "--key", "cli key", "--force").exit_code == 0


def test_embed_refuses_to_overwrite_its_input(files):
    folder, original, _, _ = files
    before = original.read_bytes()
    result = run("embed", original, "-o", original, "--key", "k", "--force")
    assert result.exit_code == 2
    assert original.read_bytes() == before


def test_bad_input_is_one_line_exit_2_and_leaves_nothing(tmp_path):
    broken = tmp_path / "broken.obj"
    broken.write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    out = tmp_path / "out.obj"
    result = run("embed", broken, "-o", out, "--key", "k")
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "broken.obj" in lines[0] and "Traceback" not in result.output
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["broken.obj"]


def test_key_options_are_exclusive_and_key_files_work(files, tmp_path):
    folder, original, marked, _ = files
    assert run("detect", marked, "--original", original).exit_code == 2
    key_file = tmp_path / "owner.key"
    assert run("keygen", key_file).exit_code == 0
    out = tmp_path / "m.ply"
    assert run("embed", original, "-o", out, "--key-file", key_file).exit_code == 0
    assert run("detect", out, "--original", original, "--key-file", key_file).exit_code == 0
    assert run("detect", out, "--original", original, "--key", "cli key").exit_code == 1


def test_message_is_embedded_and_decoded(files, tmp_path):
    folder, original, _, _ = files
    out = tmp_path / "msg.ply"
    assert run("embed", original, "-o", out, "--key", "k", "--message", "ACME 2026").exit_code == 0
    report = json.loads(run("detect", out, "--original", original, "--key", "k", "--json").output)
    assert report["message"] == "ACME 2026" and report["message_ok"] and report["detected"]


def test_attack_chain_writes_the_attacked_mesh(files, tmp_path):
    folder, original, marked, _ = files
    out = tmp_path / "attacked.obj"
    result = run("attack", marked, "-o", out, "noise:0.001+smooth:5", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["vertices"] == len(io.load_mesh(marked).vertices)
    assert run("attack", marked, "-o", tmp_path / "x.obj", "melt:3").exit_code == 2


def test_demo_runs_and_detects_without_attack(tmp_path):
    result = run("demo", "--json", "--report", tmp_path / "demo.html")
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["results"][0]["detected"] and report["results"][0]["ber"] == 0.0
    assert not report["wrong_key_detected"]
    page = (tmp_path / "demo.html").read_text(encoding="utf-8")  # the cropped copy's report
    assert "meshmark demo: crop 30%" in page and "Watermark detected" in page


def test_embed_spends_an_mrms_budget(tmp_path):
    vertices, faces = demo_mesh(subdivisions=4)
    source = tmp_path / "blob.obj"
    source.write_text("".join(f"v {float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in vertices)
                      + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
    result = CliRunner().invoke(main, ["embed", str(source), "-o", str(tmp_path / "out.obj"), "--key", "k",
                                       "--mrms", "1e-4", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert 0.97e-4 <= report["distortion"]["mrms"] <= 1e-4
    assert io.load_mesh(tmp_path / "out.obj").vertices.shape == vertices.shape


# Heavy imports the command line must not load before a command needs them.
HEAVY_MODULES = {"numpy", "scipy", "trimesh", "pymeshlab", "embreex", "matplotlib", "plotly"}
MODULES_AFTER = """
import sys
from meshmark.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(" ".join(sys.modules), file=sys.stderr)
"""


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["embed", "--help"], ["info", "--help"]])
def test_the_command_line_answers_without_loading_the_heavy_modules(args):
    # A fresh interpreter, since this one has loaded them all.
    done = subprocess.run([sys.executable, "-c", MODULES_AFTER, *args], capture_output=True, text=True, check=True)
    loaded = {name.partition(".")[0] for name in done.stderr.splitlines()[-1].split()}
    assert done.stdout.strip() and not loaded & HEAVY_MODULES, sorted(loaded & HEAVY_MODULES)


THREAD_TIMEOUT = """
import os, sys
from meshmark.cli import main
import numpy
print(os.environ.get("OPENBLAS_THREAD_TIMEOUT"))
"""


@pytest.mark.parametrize("given, expected", [(None, "4"), ("12", "12")])
def test_the_command_line_lets_idle_openblas_threads_sleep_unless_told_otherwise(given, expected):
    # Set before numpy loads OpenBLAS (which reads it then); a value the user set is kept.
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    if given is not None:
        env["OPENBLAS_THREAD_TIMEOUT"] = given
    done = subprocess.run([sys.executable, "-c", THREAD_TIMEOUT], capture_output=True, text=True, check=True, env=env)
    assert done.stdout.strip() == expected


def test_copies_are_issued_and_a_mixed_leak_is_traced_from_the_command_line(tmp_path):
    v, f = demo_mesh(subdivisions=5)
    io.write_mesh(tmp_path / "part.ply", v, f)
    (tmp_path / "ids.txt").write_text("ann\nben\ncat\n", encoding="utf-8")
    (tmp_path / "out").mkdir()
    issued = run("embed", tmp_path / "part.ply", "--copies", tmp_path / "ids.txt", "-o", tmp_path / "out",
                 "--key", "k", "--json")
    assert issued.exit_code == 0, issued.output
    manifest = json.loads(issued.output)["manifest"]
    ann = io.load_mesh(tmp_path / "out" / "part.ann.ply")
    cat = io.load_mesh(tmp_path / "out" / "part.cat.ply")
    io.write_mesh(tmp_path / "mix.ply", (ann.vertices + cat.vertices) / 2, f)
    traced = run("trace", tmp_path / "mix.ply", "--original", tmp_path / "part.ply", "--key", "k",
                 "--copies", manifest, "--json")
    assert traced.exit_code == 0, traced.output
    report = json.loads(traced.output)
    assert sorted(a["message"] for a in report["accused"]) == ["ann", "cat"] and report["checked"] == 3
    clean = run("trace", tmp_path / "part.ply", "--original", tmp_path / "part.ply", "--key", "k",
                "--copies", manifest, "--json")
    assert clean.exit_code == 1 and json.loads(clean.output)["accused"] == []


# --------------------------------------------------------------------------- rough edges a new user hits

MESHMARK = [sys.executable, "-c", "from meshmark.cli import main; main()"]  # the command, in a fresh process


def test_keygen_json_and_a_missing_folder(tmp_path):
    made = run("keygen", tmp_path / "k.key", "--json")
    assert made.exit_code == 0, made.output
    assert json.loads(made.output)["key_fingerprint"] in run("info", tmp_path / "k.key").output
    missing = run("keygen", tmp_path / "nowhere" / "k.key")
    assert missing.exit_code == 2 and "internal error" not in missing.output
    assert f"{tmp_path / 'nowhere' / 'k.key'}: its folder" in missing.output and "does not exist" in missing.output


def test_a_closed_pipe_ends_quietly_with_the_sigpipe_status(tmp_path):
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before meshmark writes ("meshmark demo | head -1")
    done = subprocess.run([*MESHMARK, "keygen", "--json", str(tmp_path / "k.key")],
                          stdout=write_end, stderr=subprocess.PIPE, text=True)
    os.close(write_end)
    assert done.returncode == 141 and done.stderr == ""


def test_float32_outputs_are_written_when_rounding_is_far_below_the_mark_and_refused_when_it_rivals_it(tmp_path):
    v, f = demo_mesh(subdivisions=5)
    io.write_mesh(tmp_path / "near.ply", v, f)
    near = run("embed", tmp_path / "near.ply", "-o", tmp_path / "near.stl", "--key", "k")
    assert near.exit_code == 0, near.output  # rounding 1e-8 of the diagonal against a mark of 1e-4
    io.write_mesh(tmp_path / "far.ply", v + 1e4, f)  # float32 spacing there (1e-3) beats the mark
    far = run("embed", tmp_path / "far.ply", "-o", tmp_path / "far.stl", "--key", "k")
    assert far.exit_code == 2 and "--allow-float32" in far.output and "allow_float32=True" in far.output
    assert not (tmp_path / "far.stl").exists()
    accepted = subprocess.run([*MESHMARK, "embed", str(tmp_path / "far.ply"), "-o",
                               str(tmp_path / "far.stl"), "--key", "k", "--allow-float32"],
                              capture_output=True, text=True)
    warnings = accepted.stderr.strip().splitlines()
    assert warnings and all(line.startswith("meshmark: warning: ") for line in warnings), accepted.stderr
    assert "UserWarning" not in accepted.stderr and "float32 rounding" in accepted.stderr


def test_an_input_already_collapsed_by_float32_is_refused_because_its_mark_does_not_read_back(tmp_path):
    v, f = demo_mesh(subdivisions=5)
    collapsed = (v * 0.1 + 1e5).astype(np.float32).astype(float)  # 1,846 distinct positions of 10,242
    io.write_mesh(tmp_path / "collapsed.ply", collapsed, f)
    result = run("embed", tmp_path / "collapsed.ply", "-o", tmp_path / "out.ply", "--key", "k")
    assert result.exit_code == 2, result.output
    assert "does not read back from the file as written" in result.output
    assert "distinct vertex positions" in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out.ply").exists() and not (tmp_path / "out.ply.meshmark.json").exists()


def test_mrms_and_strength_together_are_refused(files):
    folder, original, _, _ = files
    result = run("embed", original, "-o", folder / "both.ply", "--key", "k", "--mrms", "1e-4", "--strength", "1e-4")
    assert result.exit_code == 2 and "give --strength or --mrms, not both" in result.output


def test_a_blind_scheme_says_tampering_and_registration_are_not_available(tmp_path):
    v, f = demo_mesh(subdivisions=6)
    io.write_mesh(tmp_path / "part.ply", v, f)
    marked = run("embed", tmp_path / "part.ply", "-o", tmp_path / "marked.ply", "--key", "k", "--scheme", "cho2007",
                 "--bits", "16", "--strength", "3e-4")
    assert marked.exit_code == 0, marked.output
    result = run("detect", tmp_path / "marked.ply", "--key", "k", "--tamper-map", tmp_path / "map.ply")
    assert "not available for a blind scheme" in result.output, result.output
    assert "rotation" not in result.output and "0.0 %" not in result.output
    assert not (tmp_path / "map.ply").exists()


def test_attack_help_names_out_and_explains_every_option():
    text = run("attack", "--help").output
    assert "-o, --output OUT" in text and "Machine-readable output" in text and "Seed" in text


def test_the_catalogue_summary_counts_one_worker_in_the_singular():
    from types import SimpleNamespace

    from meshmark.cli import _catalogue_tail

    report = SimpleNamespace(workers=1, backend="processes", seconds=1.0, failures=[])
    assert _catalogue_tail(report).endswith("(processes, 1 worker)")
    assert _catalogue_tail(SimpleNamespace(workers=2, backend="dask", seconds=1.0, failures=[])).endswith("2 workers)")
