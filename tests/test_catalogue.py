"""The catalogue index: build, query, save and load; incremental updates keyed by content; a
corrupt, truncated, foreign or future index refused with one line naming it."""
import os
import shutil
import struct

import numpy as np
import pytest

import meshmark
from meshmark import attacks, io
from meshmark.catalogue import MAGIC, Catalogue
from meshmark.demo import demo_mesh
from meshmark.errors import IndexFileError, ParameterError


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    folder = tmp_path_factory.mktemp("parts")
    for seed in range(4):
        io.write_mesh(folder / f"part{seed}.ply", *demo_mesh(subdivisions=3, seed=seed))
    return folder


@pytest.fixture(scope="module")
def built(parts):
    return Catalogue.build([parts])


def names(catalogue):
    return sorted(os.path.basename(e.path) for e in catalogue.entries)


def test_build_indexes_every_file_with_its_hashes_and_finds_a_moved_renamed_copy(built, parts, tmp_path):
    assert names(built) == [f"part{s}.ply" for s in range(4)] and built.last_update.computed == 4
    assert built.signatures.shape == (4, 127, 28) and built.signatures.dtype == np.uint8
    leak = tmp_path / "leak_0042.obj"
    mesh = io.load_mesh(parts / "part2.ply")
    io.write_mesh(leak, *attacks.apply("noise:0.002+similarity+reorder", mesh.vertices, mesh.faces, seed=1))
    matches = built.query(leak, top=4)
    assert os.path.basename(matches[0].path) == "part2.ply" and [m.rank for m in matches] == [0, 1, 2, 3]
    assert matches[0].distance < matches[1].distance
    with pytest.raises(ParameterError, match="top"):
        built.query(leak, top=0)


def test_the_geometry_hash_is_the_one_a_watermark_record_names(built, parts):
    marked = meshmark.embed(str(parts / "part1.ply"), "k", bits=16)
    entry = next(e for e in built.entries if e.path.endswith("part1.ply"))
    assert marked.record["original"]["sha256"] == entry.mesh_sha256
    assert built.by_mesh_hash(entry.mesh_sha256) == [entry]


def test_save_and_load_give_the_same_catalogue(built, tmp_path):
    built.save(tmp_path / "parts.mmi")
    loaded = Catalogue.load(tmp_path / "parts.mmi")
    assert loaded.entries == built.entries and np.array_equal(loaded.signatures, built.signatures)
    assert loaded.spec == built.spec
    per_original = os.path.getsize(tmp_path / "parts.mmi") / len(built)
    assert per_original < 4096


def test_an_update_adds_new_recomputes_changed_drops_removed_and_reuses_moved_files(parts, tmp_path):
    folder = tmp_path / "originals"
    shutil.copytree(parts, folder)
    catalogue = Catalogue.build([folder])
    again = catalogue.update([folder])
    assert (again.computed, len(again.unchanged)) == (0, 4)  # nothing read: sizes and times as indexed
    io.write_mesh(folder / "new.obj", *demo_mesh(subdivisions=3, seed=9))
    io.write_mesh(folder / "part0.ply", *demo_mesh(subdivisions=3, seed=10), force=True)
    os.remove(folder / "part3.ply")
    os.rename(folder / "part1.ply", folder / "renamed.ply")
    report = catalogue.update([folder])
    base = lambda paths: sorted(os.path.basename(p) for p in paths)
    assert base(report.added) == ["new.obj", "renamed.ply"] and base(report.changed) == ["part0.ply"]
    assert base(report.dropped) == ["part1.ply", "part3.ply"] and base(report.unchanged) == ["part2.ply"]
    assert report.computed == 2  # new.obj and the changed part0; the renamed file's bytes were indexed
    assert names(catalogue) == ["new.obj", "part0.ply", "part2.ply", "renamed.ply"]
    fresh = Catalogue.build([folder])
    order = np.argsort([e.path for e in fresh.entries])
    mine = np.argsort([e.path for e in catalogue.entries])
    assert np.array_equal(fresh.signatures[order], catalogue.signatures[mine])  # as if built afresh


def test_a_file_that_fails_is_listed_not_indexed(parts, tmp_path):
    folder = tmp_path / "mixed"
    shutil.copytree(parts, folder)
    (folder / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    catalogue = Catalogue.build([folder])
    assert len(catalogue) == 4 and [os.path.basename(f.input) for f in catalogue.last_update.failures] == ["broken.obj"]
    assert "broken.obj" in catalogue.last_update.failures[0].error


@pytest.mark.parametrize("damage, message", [
    (lambda data: data[:-100], "checksum does not match"),
    (lambda data: data[:60] + bytes([data[60] ^ 1]) + data[61:], "checksum does not match"),
    (lambda data: data[:8] + struct.pack("<I", 2) + data[12:], "format version 2 is not supported"),
    (lambda data: b"ply\nformat ascii 1.0\n" + data[20:], "is not a meshmark catalogue index"),
    (lambda data: data[:5], "is not a meshmark catalogue index"),
])
def test_a_damaged_or_foreign_index_is_refused_with_one_line_naming_it(built, tmp_path, damage, message):
    good = tmp_path / "good.mmi"
    built.save(good)
    bad = tmp_path / "bad.mmi"
    bad.write_bytes(damage(good.read_bytes()))
    with pytest.raises(IndexFileError, match=message) as caught:
        Catalogue.load(bad)
    assert str(caught.value).startswith(str(bad)) and "\n" not in str(caught.value)
    assert Catalogue.looks_like_index(good) and not Catalogue.looks_like_index(tmp_path / "missing.mmi")


def test_a_missing_index_says_how_to_make_one(tmp_path):
    with pytest.raises(IndexFileError, match="meshmark index"):
        Catalogue.load(tmp_path / "none.mmi")


def test_the_index_starts_with_its_magic_and_ends_with_its_checksum(built, tmp_path):
    import hashlib

    built.save(tmp_path / "c.mmi")
    data = (tmp_path / "c.mmi").read_bytes()
    assert data.startswith(MAGIC) and hashlib.sha256(data[:-32]).digest() == data[-32:]
