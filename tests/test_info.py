"""meshmark info: what a record, a mesh with its record, a manifest or a key file is, and whether
its MAC verifies with a key."""
import json

import pytest
from click.testing import CliRunner

from meshmark import io
from meshmark.cli import main
from meshmark.demo import demo_mesh
from meshmark.info import describe
from meshmark.keys import Key, write_key_file


@pytest.fixture(scope="module")
def marked(tmp_path_factory):
    folder = tmp_path_factory.mktemp("info")
    original = io.write_mesh(folder / "part.ply", *demo_mesh(subdivisions=4))
    write_key_file(folder / "owner.key", Key.generate())
    result = CliRunner().invoke(main, ["embed", str(original), "-o", str(folder / "marked.ply"),
                                       "--key-file", str(folder / "owner.key"), "--message", "ACME"])
    assert result.exit_code == 0, result.output
    return folder


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_info_on_a_record_says_scheme_payload_fingerprint_original_and_that_the_mac_verifies(marked):
    result = run("info", marked / "marked.ply.meshmark.json", "--key-file", marked / "owner.key", "--json")
    assert result.exit_code == 0, result.output
    facts = json.loads(result.output)
    record = json.loads((marked / "marked.ply.meshmark.json").read_text())
    assert facts["kind"] == "record" and facts["record"]["scheme"] == "bnbw"
    assert facts["record"]["payload"]["kind"] == "message" and "message of up to" in facts["record"]["payload_text"]
    assert facts["key_fingerprint"] == Key.from_file(marked / "owner.key").fingerprint()
    assert facts["record"]["original_sha256"] == record["original"]["sha256"]
    assert facts["mac"] == "verified"
    text = run("info", marked / "marked.ply.meshmark.json").output
    assert "bnbw" in text and "not checked (give --key or --key-file)" in text


def test_info_tells_an_edited_record_and_another_key(marked, tmp_path):
    record = json.loads((marked / "marked.ply.meshmark.json").read_text())
    record["params"]["strength"] = 0.5
    (tmp_path / "edited.meshmark.json").write_text(json.dumps(record))
    edited = describe(tmp_path / "edited.meshmark.json", Key.from_file(marked / "owner.key"))
    assert edited["mac"] == "edited"
    other = describe(marked / "marked.ply.meshmark.json", Key.from_passphrase("someone else"))
    assert other["mac"] == "another key"


def test_info_on_a_mesh_says_whether_it_is_the_watermarked_copy_the_original_or_neither(marked, tmp_path):
    facts = describe(marked / "marked.ply")
    assert facts["kind"] == "mesh" and facts["record_path"].endswith("marked.ply.meshmark.json")
    assert facts["this file is"].startswith("the watermarked copy")
    mesh = io.load_mesh(marked / "marked.ply")
    io.save_mesh(mesh, mesh.vertices * 1.001, tmp_path / "moved.ply")
    (tmp_path / "moved.ply.meshmark.json").write_bytes((marked / "marked.ply.meshmark.json").read_bytes())
    assert describe(tmp_path / "moved.ply")["this file is"].startswith("neither")
    bare = describe(marked / "part.ply")
    assert "no meshmark record beside it" in bare["what"] and "record" not in bare


def test_info_on_a_key_file_shows_only_its_fingerprint(marked):
    result = run("info", marked / "owner.key")
    assert result.exit_code == 0
    secret = (marked / "owner.key").read_text().strip()
    assert secret not in result.output and Key.from_file(marked / "owner.key").fingerprint() in result.output


@pytest.mark.parametrize("content, problem", [(b'{"format": "something-else"}', "names the format 'something-else'"),
                                              (b"not json", "is not JSON"), (b"hello", "is not a mesh")])
def test_info_on_something_else_is_one_line_and_exit_2(tmp_path, content, problem):
    path = tmp_path / ("x.json" if content.startswith((b"{", b"not")) else "x.txt")
    path.write_bytes(content)
    result = run("info", path)
    assert result.exit_code == 2 and problem in result.output and len(result.output.splitlines()) == 1
    assert run("info", tmp_path / "missing.json").exit_code == 2


def test_info_on_a_catalogue_index_says_version_originals_signature_and_size(tmp_path):
    from meshmark.catalogue import VERSION, Catalogue

    for seed in (1, 2):
        io.write_mesh(tmp_path / f"part{seed}.ply", *demo_mesh(subdivisions=2, seed=seed))
    Catalogue.build([tmp_path]).save(tmp_path / "parts.mmi")
    result = run("info", tmp_path / "parts.mmi", "--json")
    assert result.exit_code == 0, result.output
    facts = json.loads(result.output)
    size = (tmp_path / "parts.mmi").stat().st_size
    assert facts["kind"] == "catalogue index" and facts["format_version"] == VERSION and facts["originals"] == 2
    assert facts["first_originals"] == ["part1.ply", "part2.ply"] and facts["bytes"] == size
    assert facts["signature"]["descriptor"] == "sh" and facts["bytes_per_original"] == size / 2
    text = run("info", tmp_path / "parts.mmi").output
    assert f"version {VERSION}, checksum verified" in text and "2 (first: part1.ply, part2.ply)" in text
    # A corrupt index (one byte changed) and a foreign file named .mmi: one line naming the file, exit 2.
    data = bytearray((tmp_path / "parts.mmi").read_bytes())
    data[len(data) // 2] ^= 1
    (tmp_path / "bad.mmi").write_bytes(bytes(data))
    (tmp_path / "foreign.mmi").write_bytes(b"hello")
    for name, problem in (("bad.mmi", "checksum does not match"), ("foreign.mmi", "is not a meshmark catalogue index")):
        result = run("info", tmp_path / name)
        assert result.exit_code == 2 and problem in result.output and name in result.output
        assert len(result.output.splitlines()) == 1
