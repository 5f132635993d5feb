"""End to end through the Python API, on the shared real meshes and on generated ones."""
import json
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import meshmark
from meshmark import attacks, io
from meshmark.demo import demo_mesh

KEY = "api tests key"
SHARED = ["bunny.obj", "horse.ply", "venus_head.ply", "dragon_10k.obj", "fandisk.obj", "spot.obj", "teapot.obj"]
SMALL = {"dragon_10k.obj", "fandisk.obj", "spot.obj", "teapot.obj"}  # 2.9k-10k vertices: 16-bit payload


def payload_bits(name):
    return 16 if name in SMALL else 64


@pytest.fixture(scope="module")
def marked_shared(request):
    """Cache of (original MeshData, EmbedResult) per shared mesh, made on first use."""
    from tests.meshes import shared_mesh_path

    cache = {}

    def get(name):
        if name not in cache:
            original = io.load_mesh(shared_mesh_path(name))
            cache[name] = original, meshmark.embed(original, KEY, bits=payload_bits(name))
        return cache[name]

    return get


@pytest.mark.parametrize("name", SHARED)
def test_unattacked_copy_is_detected_with_no_bit_error(marked_shared, name):
    original, marked = marked_shared(name)
    report = meshmark.detect((marked.vertices, original.faces), original, KEY, record=marked.record)
    assert report.detected and report.ber == 0.0
    assert report.p_false_positive < 1e-4
    assert report.tampered_fraction < 0.01


@pytest.mark.parametrize("name", SHARED)
def test_distortion_is_the_budget_and_reported(marked_shared, name):
    original, marked = marked_shared(name)
    d = marked.distortion
    assert d["rms"] == pytest.approx(1e-4, rel=0.1)
    assert 0 < d["mrms"] <= d["rms"] and d["hausdorff"] < 2e-3


@pytest.mark.parametrize("name", SHARED)
def test_wrong_key_and_unwatermarked_original_are_not_detected(marked_shared, name):
    original, marked = marked_shared(name)
    wrong = meshmark.detect((marked.vertices, original.faces), original, "not the key", record=marked.record)
    assert not wrong.detected and wrong.warnings
    clean = meshmark.detect(original, original, KEY, record=marked.record)
    assert not clean.detected


@pytest.mark.parametrize("name,scale", [("bunny.obj", 0.1), ("horse.ply", 10.0), ("venus_head.ply", 0.1), ("fandisk.obj", 10.0)])
def test_random_similarity_transform_decodes_every_bit(marked_shared, name, scale):
    original, marked = marked_shared(name)
    rng = np.random.default_rng(11)
    rotation = Rotation.random(random_state=rng).as_matrix()
    moved = scale * marked.vertices @ rotation.T + rng.normal(size=3) * 5.0
    report = meshmark.detect((moved, original.faces), original, KEY, record=marked.record)
    assert report.detected and report.ber == 0.0
    assert report.registration["scale"] == pytest.approx(1.0 / scale, rel=1e-4)


@pytest.mark.parametrize("name", ["bunny.obj", "spot.obj"])
def test_shuffled_vertex_order_saved_as_ply_decodes_every_bit(marked_shared, name, tmp_path):
    original, marked = marked_shared(name)
    rng = np.random.default_rng(5)
    order = rng.permutation(len(marked.vertices))
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    path = tmp_path / "shuffled.ply"
    io.write_mesh(path, marked.vertices[order], inverse[original.faces][rng.permutation(len(original.faces))])
    report = meshmark.detect(path, original, KEY, record=marked.record)
    assert report.detected and report.ber == 0.0


def test_spot_uv_lines_are_unchanged_after_embedding(marked_shared, tmp_path):
    original, marked = marked_shared("spot.obj")
    out = tmp_path / "spot_marked.obj"
    marked.save(out)
    before = original.path.read_text().splitlines()
    after = out.read_text().splitlines()
    assert len(before) == len(after)
    assert [l for l in before if not l.startswith("v ")] == [l for l in after if not l.startswith("v ")]
    assert sum(a != b for a, b in zip(before, after)) > 0
    reloaded = io.load_mesh(out)
    np.testing.assert_array_equal(reloaded.vertices, marked.vertices)  # full double precision


def test_seam_duplicates_move_together_on_the_teapot(marked_shared):
    original, marked = marked_shared("teapot.obj")
    _, first, inverse = np.unique(original.vertices, axis=0, return_index=True, return_inverse=True)
    np.testing.assert_array_equal(marked.vertices, marked.vertices[first][inverse.ravel()])


def test_float32_file_far_from_the_origin_is_refused_unless_allowed(tmp_path):
    v, f = demo_mesh(subdivisions=4)
    far = v + 1e4  # float32 spacing there (1e-3) is larger than the watermark
    marked = meshmark.embed((far, f), KEY, bits=16, measure=False)
    with pytest.raises(meshmark.MeshFileError, match="float32"):
        marked.save(tmp_path / "far.stl")
    assert not (tmp_path / "far.stl").exists()
    with pytest.warns(UserWarning, match="float32 rounding"):
        marked.save(tmp_path / "far.stl", allow_float32=True)
    assert (tmp_path / "far.stl").exists()


def test_detection_against_another_original_says_so(marked_shared):
    original, marked = marked_shared("spot.obj")
    other = io.load_mesh(original.path.with_name("fandisk.obj"))
    with pytest.raises(meshmark.RecordError, match="another original"):
        meshmark.detect((marked.vertices, original.faces), other, KEY, record=marked.record)


def test_an_edited_record_is_rejected(marked_shared):
    original, marked = marked_shared("spot.obj")
    edited = {**marked.record, "params": {**marked.record["params"], "sections": 20}}
    with pytest.raises(meshmark.RecordError, match="edited"):
        meshmark.detect((marked.vertices, original.faces), original, KEY, record=edited)


def test_message_round_trips_and_checks_its_keyed_tag():
    v, f = demo_mesh(subdivisions=5)
    marked = meshmark.embed((v, f), KEY, message="(c) ACME", measure=False)
    report = meshmark.detect((marked.vertices, f), (v, f), KEY, record=marked.record)
    assert report.detected and report.message == "(c) ACME" and report.message_ok
    wrong = meshmark.detect((marked.vertices, f), (v, f), "wrong key", record=marked.record)
    assert not wrong.detected and not wrong.message_ok


@pytest.fixture(scope="module")
def inverted_copies():
    """A small generated mesh marked with a key payload and with a message, and each mark
    reversed: ``2 x original - marked`` (the mark subtracted twice)."""
    v, f = demo_mesh(subdivisions=4)
    key_marked = meshmark.embed((v, f), KEY, measure=False)
    message_marked = meshmark.embed((v, f), KEY, message="ACME", measure=False)
    return (v, f), key_marked, message_marked


def test_a_copy_carrying_the_mark_reversed_is_detected_inverted_with_no_bit_error_after_undoing_it(inverted_copies):
    (v, f), marked, _ = inverted_copies
    normal = meshmark.detect((marked.vertices, f), (v, f), KEY, record=marked.record)
    inverted = meshmark.detect((2 * v - marked.vertices, f), (v, f), KEY, record=marked.record)
    assert normal.detected and normal.polarity == "normal" and normal.ber == 0.0
    assert inverted.detected and inverted.polarity == "inverted" and inverted.p_false_positive <= 1e-6
    # Read with the sign undone: the key's own bits, and evidence as strong as the normal copy's.
    assert inverted.ber == 0.0 and inverted.correlation == 1.0
    np.testing.assert_array_equal(inverted.bits, inverted.expected_bits)
    assert inverted.evidence["z"] == pytest.approx(-normal.evidence["z"], rel=1e-3)
    assert inverted.p_false_positive == pytest.approx(normal.p_false_positive, rel=0.1)
    assert inverted.to_dict()["polarity"] == "inverted" and any("sign reversed" in w for w in inverted.warnings)
    assert all(section["agreement"] >= 0 for section in inverted.sections if section["read"])


def test_a_message_copy_carrying_the_mark_reversed_reads_its_message(inverted_copies):
    (v, f), _, marked = inverted_copies
    report = meshmark.detect((2 * v - marked.vertices, f), (v, f), KEY, record=marked.record, message="ACME")
    assert report.detected and report.polarity == "inverted"
    assert report.message == "ACME" and report.message_ok and report.message_verified is True and report.ber == 0.0


def test_an_exact_copy_of_an_unmarked_mesh_is_not_detected_and_has_no_polarity(inverted_copies):
    (v, f), marked, _ = inverted_copies
    report = meshmark.detect((v.copy(), f), (v, f), KEY, record=marked.record)
    # Every score is exactly zero (no slot evidence, z = 0): every bit is an erasure, not a 0
    # matched against the key's bits, so there is no evidence at all.
    assert not report.detected and report.polarity is None and report.evidence["z"] == 0.0
    assert report.evidence["p_slots"] == 1.0 and report.evidence["p_bits"] == 1.0 and report.p_false_positive == 1.0
    assert report.to_dict()["polarity"] is None


def test_save_writes_the_record_beside_the_mesh_and_detect_finds_it(tmp_path):
    v, f = demo_mesh(subdivisions=5)
    marked = meshmark.embed((v, f), KEY, measure=False)
    out = tmp_path / "blob.ply"
    record_path = marked.save(out)
    assert record_path.name == "blob.ply.meshmark.json"
    assert "api tests key" not in record_path.read_text()
    report = meshmark.detect(out, (v, f), KEY)  # record found beside the suspect
    assert report.detected and not report.warnings
    with pytest.raises(meshmark.MeshFileError, match="exists"):
        marked.save(out)


def test_tamper_map_marks_the_cropped_region(tmp_path):
    from meshmark import attacks

    v, f = demo_mesh(subdivisions=5)
    marked = meshmark.embed((v, f), KEY, measure=False)
    cut_v, cut_f = attacks.apply("crop:ratio=0.3", marked.vertices, f, seed=3)
    report = meshmark.detect((cut_v, cut_f), (v, f), KEY, record=marked.record)
    assert report.detected
    assert 0.2 < report.tampered_fraction < 0.45
    path = tmp_path / "tamper.ply"
    report.write_tamper_map(path)
    import trimesh

    loaded = trimesh.load(path, process=False)
    colors = np.asarray(loaded.visual.vertex_colors)
    assert len(colors) == len(v)
    red = (colors[:, 0] == 255) & (colors[:, 1] == 0)
    assert 0.2 < red.mean() < 0.45


def test_an_mrms_budget_is_spent_and_not_exceeded():
    blob = demo_mesh(subdivisions=4)
    marked = meshmark.embed(blob, KEY, bits=32, mrms=1e-4)
    assert 0.97e-4 <= marked.distortion["mrms"] <= 1e-4
    assert marked.info["mrms_search"]["embeddings"] >= 1
    report = meshmark.detect((marked.vertices, blob[1]), blob, KEY, record=marked.record)
    assert report.detected and report.ber == 0.0


@pytest.mark.parametrize("bad, words", [(0.0, "must be in (0, 1e-2]"), (0.5, "must be in (0, 1e-2]"), ("1e-4", "must be in")])
def test_a_bad_mrms_budget_says_the_valid_range(bad, words):
    with pytest.raises(meshmark.ParameterError, match=words.replace("(", r"\(").replace("]", r"\]")):
        meshmark.embed(demo_mesh(subdivisions=3), KEY, mrms=bad)


@pytest.fixture(scope="module")
def message_copy():
    v, f = demo_mesh(subdivisions=5)
    return (v, f), meshmark.embed((v, f), KEY, message="ACME 2026", measure=False)


def test_a_noised_message_copy_is_detected_on_the_pilot_and_its_message_read(message_copy):
    from meshmark import attacks

    (v, f), marked = message_copy
    suspect = attacks.apply("noise:0.002", marked.vertices, f, seed=1)
    report = meshmark.detect(suspect, (v, f), KEY, record=marked.record)
    assert report.detected and report.p_false_positive < 1e-12
    assert report.message == "ACME 2026" and report.message_ok and report.message_verified is None


def test_a_wrong_expected_message_is_a_warning_and_never_message_ok(message_copy):
    (v, f), marked = message_copy
    report = meshmark.detect((marked.vertices, f), (v, f), KEY, record=marked.record, message="ACME 2027")
    assert report.detected and report.message == "ACME 2026"
    assert report.message_ok is False and report.message_verified is False
    assert any("another message" in w for w in report.warnings)
    right = meshmark.detect((marked.vertices, f), (v, f), KEY, record=marked.record, message="ACME 2026")
    assert right.message_ok and right.message_verified is True


def test_a_mark_whose_message_cannot_be_read_is_still_detected(message_copy, monkeypatch):
    from meshmark import payload

    (v, f), marked = message_copy
    monkeypatch.setattr(payload, "read_message", lambda *args: (None, False))
    report = meshmark.detect((marked.vertices, f), (v, f), KEY, record=marked.record, message="ACME 2026")
    assert report.detected and report.message is None and report.message_ok is False
    assert report.message_verified is None and any("cannot be read" in w for w in report.warnings)


def test_the_record_holds_a_commitment_not_the_message(message_copy):
    _, marked = message_copy
    text = json.dumps(marked.record)
    assert "ACME" not in text and marked.record["payload"]["commitment"]
    assert marked.info["capacity"]["max_message_bytes"] >= len("ACME 2026")


def test_a_message_record_of_an_older_meshmark_is_refused_clearly(message_copy):
    from meshmark.record import check_record

    _, marked = message_copy
    old = json.loads(json.dumps(marked.record))
    for name in ("pilot", "coded", "fingerprint", "message_bytes", "commitment"):
        old["payload"].pop(name)
    with pytest.raises(meshmark.RecordError, match="older meshmark"):
        check_record(old)


def test_a_message_too_long_for_a_small_mesh_says_how_long_it_may_be():
    v, f = demo_mesh(subdivisions=4)
    with pytest.raises(meshmark.ParameterError, match="fewer than|at most"):
        meshmark.embed((v, f), KEY, message="sixteen bytes!!!", measure=False)


def test_a_message_whose_tag_checks_is_evidence_when_the_pilot_falls_short(message_copy, monkeypatch):
    from meshmark import statistics

    (v, f), marked = message_copy
    weak = statistics.Decision(False, 1e-3, 0.2, 0.4, 1e-3, 0.5, 1.0)
    monkeypatch.setattr(statistics, "decide", lambda *args, **kwargs: weak)
    report = meshmark.detect((marked.vertices, f), (v, f), KEY, record=marked.record)
    assert report.message == "ACME 2026" and report.message_ok
    assert report.detected and report.p_false_positive == 2.0 ** -31


def _box(extents=(1.0, 0.6, 0.3), size=0.02):
    import trimesh

    box = trimesh.creation.box(extents=extents).subdivide_to_size(size)
    return np.asarray(box.vertices, float), np.asarray(box.faces)


def _half_turn_reordered(vertices, faces, seed):
    """The copy turned half round its own centre about z (a symmetry of a box), re-ordered."""
    centre = vertices.mean(axis=0)
    turned = (vertices - centre) * [-1.0, -1.0, 1.0] + centre
    order = np.random.default_rng(seed).permutation(len(vertices))
    return turned[order], np.argsort(order)[faces]


def test_a_symmetric_part_turned_by_its_symmetry_is_detected_with_the_p_value_corrected():
    """A box's half turn maps its surface onto itself, so registration alone would read the
    copy in the unturned pose, where no mark is; every pose the symmetry allows is read and the
    best p-value is multiplied by their number."""
    vertices, faces = _box()
    marked = meshmark.embed((vertices, faces), KEY, measure=False)
    report = meshmark.detect(_half_turn_reordered(marked.vertices, marked.faces, 1), (vertices, faces), KEY,
                             record=marked.record)
    assert report.detected and report.ber == 0.0
    assert report.registration["symmetric_poses"] == 4
    assert report.registration["symmetric_pose"] >= 1
    uncorrected = 2 * min(report.evidence["p_bits"], report.evidence["p_slots"])
    assert report.p_false_positive == pytest.approx(min(1.0, 4 * uncorrected), rel=1e-12)


def test_an_unmarked_symmetric_part_is_not_detected_in_any_pose():
    vertices, faces = _box()
    marked = meshmark.embed((vertices, faces), KEY, measure=False)
    from meshmark import attacks

    unmarked = attacks.apply("similarity+reorder", vertices, faces, seed=2)
    report = meshmark.detect(unmarked, (vertices, faces), KEY, record=marked.record)
    assert not report.detected
    assert report.registration["symmetric_poses"] == 4


def test_a_thin_plate_is_marked_and_read_after_noise_while_a_nearly_flat_sheet_is_refused_saying_why(tmp_path):
    """A plate 1 % thick carries the mark (the rim and the two faces read it); an open sheet
    with a relief of 1e-3 cannot, and saving it refuses, says why, and writes nothing."""
    from meshmark import attacks
    from meshmark.errors import MeshFileError

    vertices, faces = _box(extents=(1.0, 1.0, 0.01))
    marked = meshmark.embed((vertices, faces), KEY)
    marked.save(tmp_path / "plate.ply")
    noisy = attacks.apply("noise:0.001", marked.vertices, marked.faces, seed=1)
    assert meshmark.detect(noisy, (vertices, faces), KEY, record=marked.record).detected

    n = 80
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    sheet = np.c_[x.ravel(), y.ravel(), 1e-3 * np.random.default_rng(0).standard_normal(n * n)]
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    sheet_faces = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    with pytest.raises(MeshFileError, match="nearly flat"):
        meshmark.embed((sheet, sheet_faces), KEY).save(tmp_path / "sheet.ply")
    assert not list(tmp_path.glob("sheet*"))  # neither the mesh nor its record


def test_the_read_back_reuses_what_embedding_computed_and_reads_the_same():
    """The read-back's detection takes the welded original and the layout from embedding; its
    verdict, bits and p-value are those of a detection that builds them again."""
    vertices, faces = demo_mesh()
    marked = meshmark.embed((vertices, faces), "reuse")
    assert marked._prepared is not None and marked._prepared[1] is not None
    again = meshmark.detect((marked.vertices, faces), marked._original, "reuse", record=marked.record,
                            registration=False)
    reused = meshmark.detect((marked.vertices, faces), marked._original, "reuse", record=marked.record,
                             registration=False, _prepared=marked._prepared)
    assert reused.detected and again.detected
    np.testing.assert_array_equal(reused.bits, again.bits)
    assert reused.p_false_positive == again.p_false_positive
    np.testing.assert_array_equal(reused.vertex_deviation, again.vertex_deviation)
    # A copy that lost the mark still fails the read-back (nothing written).
    from meshmark.api import read_back
    from meshmark.errors import MeshFileError

    lost = io.MeshData(None, "ply", np.asarray(marked._original[0]).copy(), faces)
    with pytest.raises(MeshFileError, match="does not read back"):
        read_back(marked, lost, "out.ply")


def test_the_read_back_reads_the_bytes_as_written_without_the_smoothing_fits(tmp_path, monkeypatch):
    """The bytes about to be written were not smoothed: the read-back leaves out the fits that
    undo smoothing (and their gate, 0.45 s at 10^6 vertices), and still reads the mark."""
    from meshmark import resample

    def no_fit(*args, **kwargs):
        raise AssertionError("the read-back ran a smoothing fit")

    vertices, faces = demo_mesh(subdivisions=4)
    marked = meshmark.embed((vertices, faces), KEY)
    monkeypatch.setattr(resample, "cancel_smoothing", no_fit)
    monkeypatch.setattr(resample, "cancel_along_rays", no_fit, raising=False)
    marked.save(tmp_path / "marked.ply")
    monkeypatch.undo()
    assert meshmark.detect(tmp_path / "marked.ply", (vertices, faces), KEY).detected


@pytest.mark.parametrize("threads", ["1", "2"])
def test_the_original_prepared_on_a_second_core_reads_as_on_one(threads, monkeypatch):
    vertices, faces = demo_mesh()
    marked = meshmark.embed((vertices, faces), "ahead", bits=16, measure=False)
    noisy = attacks.apply("noise:0.001", marked.vertices, faces, seed=1)[0]
    monkeypatch.setenv("MESHMARK_THREADS", "1")
    alone = meshmark.detect((noisy, faces), (vertices, faces), "ahead", record=marked.record)
    monkeypatch.setenv("MESHMARK_THREADS", threads)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    report = meshmark.detect((noisy, faces), (vertices, faces), "ahead", record=marked.record)
    assert ("prepare_wait" in report.timing) == (threads == "2") and "prepare_wait" not in alone.timing
    assert report.detected and report.p_false_positive == alone.p_false_positive
    assert np.array_equal(report.bits, alone.bits) and np.array_equal(report.bit_scores, alone.bit_scores)
    assert np.array_equal(report.vertex_deviation, alone.vertex_deviation, equal_nan=True)
    # An error of the original's layout is the same error, from either thread.
    from meshmark.schemes.bnbw import BNBWScheme

    def refuse(*args):
        raise meshmark.ParameterError("no layout")

    monkeypatch.setattr(BNBWScheme, "layout", refuse)
    with pytest.raises(meshmark.ParameterError, match=r": no layout$"):
        meshmark.detect((noisy, faces), (vertices, faces), "ahead", record=marked.record)


def test_a_copy_of_another_connectivity_reads_the_same_with_the_fields_made_ahead(monkeypatch):
    vertices, faces = demo_mesh()
    marked = meshmark.embed((vertices, faces), "ahead", bits=16, measure=False)
    copy = marked.vertices, faces
    for spec in ("simplify:ratio=0.5", "smooth:iterations=20"):
        copy = attacks.apply(spec, *copy, seed=1)
    monkeypatch.setenv("MESHMARK_THREADS", "1")
    alone = meshmark.detect(copy, (vertices, faces), "ahead", record=marked.record)
    monkeypatch.setenv("MESHMARK_THREADS", "2")
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    report = meshmark.detect(copy, (vertices, faces), "ahead", record=marked.record)
    assert "rays" in report.evidence["smoothing_cancelled"]  # the fit along the rays was made
    assert report.evidence["smoothing_cancelled"] == alone.evidence["smoothing_cancelled"]
    assert report.detected and report.p_false_positive == alone.p_false_positive
    assert np.array_equal(report.bit_scores, alone.bit_scores)
    assert np.array_equal(report.vertex_deviation, alone.vertex_deviation, equal_nan=True)
