"""Per-copy fingerprints: issuing copies with a manifest, and tracing single and mixed leaks."""
import json

import numpy as np
import pytest

import meshmark
from meshmark import attacks, io
from meshmark.copies import issue_copies, load_manifest, read_messages, trace
from meshmark.demo import demo_mesh
from meshmark.errors import MeshFileError, ParameterError, RecordError

KEY = "copies tests"
RECIPIENTS = ["alice", "bob", "carol", "dave", "eve", "f/../x"]  # at most 6 bytes fit a 10k-vertex mesh


@pytest.fixture(scope="module")
def issued(tmp_path_factory):
    folder = tmp_path_factory.mktemp("copies")
    vertices, faces = demo_mesh(subdivisions=5)
    io.write_mesh(folder / "part.ply", vertices, faces)
    manifest, path = issue_copies(folder / "part.ply", RECIPIENTS, folder, KEY, measure=False)
    copies = [io.load_mesh(folder / copy["file"]).vertices for copy in manifest["copies"]]
    return folder, (vertices, faces), manifest, path, copies


def accused(result):
    return [a["message"] for a in result.accused]


def test_each_copy_is_written_with_its_record_and_listed_in_the_manifest(issued):
    folder, _, manifest, path, _ = issued
    assert path == folder / "part.copies.json"
    files = [c["file"] for c in manifest["copies"]]
    assert files[:2] == ["part.alice.ply", "part.bob.ply"] and files[5] == "part.f_.._x.ply"
    assert all((folder / c["file"]).is_file() and (folder / c["record"]).is_file() for c in manifest["copies"])
    assert load_manifest(path, KEY)["copies"] == manifest["copies"]


def test_one_copy_reads_back_its_own_message(issued):
    folder, original, manifest, _, _ = issued
    report = meshmark.detect(folder / "part.carol.ply", original, KEY, record=folder / "part.carol.ply.meshmark.json")
    assert report.detected and report.message == "carol"


def test_a_single_noised_leak_names_its_recipient_and_nobody_else(issued):
    _, original, _, path, copies = issued
    leak = attacks.apply("noise:0.003", copies[1], original[1], seed=1)
    result = trace(leak, original, KEY, path)
    assert result.detected and accused(result) == ["bob"] and result.checked == len(RECIPIENTS)
    assert result.accused[0]["p_false_positive"] <= 1e-6


def test_a_leak_carrying_the_mark_reversed_is_traced_to_its_recipient_and_nobody_else(issued):
    _, original, _, path, copies = issued
    reversed_leak = 2 * original[0] - copies[2]  # carol's copy with its mark subtracted twice
    result = trace((reversed_leak, original[1]), original, KEY, path)
    assert result.detected and result.detection.polarity == "inverted"
    assert accused(result) == ["carol"] and result.accused[0]["p_false_positive"] <= 1e-6
    assert result.message == "carol"


def test_the_average_of_two_copies_names_both_colluders(issued):
    _, original, _, path, copies = issued
    mixed = attacks.apply("noise:0.001", (copies[0] + copies[3]) / 2, original[1], seed=2)
    result = trace(mixed, original, KEY, path)
    assert result.detected and sorted(accused(result)) == ["alice", "dave"]


def test_an_unmarked_mesh_accuses_nobody(issued):
    _, original, _, path, _ = issued
    result = trace(original, original, KEY, path)
    assert not result.detected and result.accused == []
    assert max(s["z"] for s in result.scores) < 6


def test_an_edited_manifest_or_another_key_is_refused(issued, tmp_path):
    _, original, manifest, path, _ = issued
    edited = json.loads(path.read_text())
    edited["copies"][0]["message"] = "mallory"
    with pytest.raises(RecordError, match="edited"):
        load_manifest(edited, KEY)
    with pytest.raises(RecordError, match="another key"):
        load_manifest(path, "some other key")


def test_repeated_identifiers_and_an_existing_output_are_refused_before_any_write(issued, tmp_path):
    folder = issued[0]
    with pytest.raises(ParameterError, match="repeat"):
        issue_copies(folder / "part.ply", ["a", "b", "a"], tmp_path, KEY, measure=False)
    with pytest.raises(MeshFileError, match="exists"):
        issue_copies(folder / "part.ply", ["alice"], folder, KEY, measure=False)
    assert list(tmp_path.iterdir()) == []


def test_an_ids_file_gives_one_message_per_nonblank_line(tmp_path):
    ids = tmp_path / "ids.txt"
    ids.write_text(" alice \n\nbob\n", encoding="utf-8")
    assert read_messages(ids) == ["alice", "bob"]
    (tmp_path / "empty.txt").write_text("\n", encoding="utf-8")
    with pytest.raises(MeshFileError, match="no copy identifiers"):
        read_messages(tmp_path / "empty.txt")


def test_copies_and_their_manifest_are_written_all_or_none(tmp_path, monkeypatch):
    """A failure while the last copy's file is written (a full disk, say) leaves no copy, no record
    and no manifest: they are published together, the manifest last (meshmark.io.atomic)."""
    from meshmark.io import atomic

    source = tmp_path / "part.ply"
    io.write_mesh(source, *demo_mesh(subdivisions=5))
    out = tmp_path / "issued"
    out.mkdir()
    real_fsync, calls = atomic.os.fsync, {"n": 0}

    def full_at_the_sixth(fd):
        calls["n"] += 1
        if calls["n"] == 6:  # copy 3's record is the 5th file staged, its mesh the 6th
            raise OSError(28, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", full_at_the_sixth)
    with pytest.raises(MeshFileError, match="No space left on device"):
        issue_copies(source, ["alice", "bob", "carol"], out, "copies key", measure=False)
    assert list(out.iterdir()) == []
