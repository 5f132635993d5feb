"""Resampling a suspect on the original's rays: deviations, readable and vanished vertices, weights."""
import numpy as np
import pytest

from meshmark.demo import demo_mesh
from meshmark.geometry import boundary_vertices
from meshmark.layout import Layout
from meshmark import attacks, statistics
from meshmark.keys import Key
from meshmark.modulation import slot_assignment
from meshmark.resample import DetectorOptions, noise_weights, readable_vertices, resample
from meshmark.smoothing import two_step_smoothing

PEAK = 1e-3  # the watermark's largest displacement / diagonal, as a record would say
RAW = DetectorOptions(cancel_on_vertices=False, cancel_along_rays=False)


@pytest.fixture(scope="module")
def blob():
    vertices, faces = demo_mesh(subdivisions=4)  # 2562 vertices
    return vertices, faces, Layout(vertices, faces)


def test_the_unattacked_original_gives_zero_deviation_and_exactly_zero_details(blob):
    vertices, faces, layout = blob
    result = resample(vertices, faces, layout, PEAK)
    assert result.readable.sum() > 0.9 * layout.n
    assert np.all(result.valid == result.readable) and not result.gone.any()
    assert np.max(np.abs(result.deviation[result.readable])) <= 1e-12 * layout.diagonal
    # Rounding-level deviations are no evidence: the scores of an exact copy must be exactly 0.
    np.testing.assert_array_equal(result.details, 0.0)
    assert result.details.shape == (layout.n_slots,)


def test_readable_vertices_exclude_the_boundary_of_an_open_mesh():
    vertices, faces = demo_mesh(subdivisions=4)
    open_faces = faces[~(vertices[faces][:, :, 2] > 0.4).any(axis=1)]  # a cap cut off
    layout = Layout(vertices, open_faces)
    readable = readable_vertices(layout)
    boundary = boundary_vertices(open_faces, len(vertices))
    assert len(boundary) > 0
    assert not readable[boundary].any()
    assert not readable[np.setdiff1d(np.arange(len(vertices)), layout.used)].any()  # not on the surface
    assert readable.sum() > 0.8 * len(layout.used)


@pytest.mark.parametrize("connectivity", ["same faces", "faces reordered"])
def test_a_suspect_moved_radially_by_a_constant_deviates_by_that_constant(blob, connectivity):
    vertices, faces, layout = blob
    shift = 1e-4 * layout.diagonal
    suspect = vertices + shift * layout.rays
    # The original's triangles stored in another order are its connectivity too (fanned, like
    # the same faces).
    suspect_faces = faces if connectivity == "same faces" else faces[::-1]
    # The smoothing fits are off: a uniform inflation is what they are built to explain away.
    result = resample(suspect, suspect_faces, layout, PEAK, options=RAW)
    assert result.valid[result.readable].all()
    np.testing.assert_allclose(result.deviation[result.readable], shift, rtol=1e-9)


def test_detector_options_default_to_every_stage_on_with_cos_squared_weights():
    options = DetectorOptions()
    assert (options.cancel_on_vertices, options.cancel_along_rays, options.cosine_weight_power) == (True, True, 2)
    assert options.noise_window == 16


def test_noise_weights_leave_the_slot_itself_out_and_stay_inside_its_section():
    details = np.array([1.0, 2.0, 3.0, 100.0, 100.0])
    bounds = np.array([0, 3, 5])
    weights = noise_weights(details, bounds, 1, floor=0.0)
    # Slot 0 sees only slot 1, slot 1 slots 0 and 2, slot 3 only slot 4: never itself, never
    # across the section boundary.
    expected = 1.0 / np.array([4.0, 5.0, 4.0, 1e4, 1e4])
    np.testing.assert_allclose(weights, expected / expected.mean())
    changed = details.copy()
    changed[1] = -50.0  # a slot's own value does not move its weight
    moved = noise_weights(changed, bounds, 1, floor=0.0)
    assert moved[1] / moved[3] == pytest.approx(weights[1] / weights[3])
    np.testing.assert_array_equal(noise_weights(np.zeros(4), np.array([0, 4]), 2), 1.0)


def test_noise_weights_raise_the_evidence_of_a_mark_under_heteroscedastic_noise():
    rng = np.random.default_rng(1)
    n = 4000
    signs = rng.choice([-1.0, 1.0], n)
    level = np.where((np.arange(n) // 200) % 5 == 0, 10.0, 0.5)  # loud runs of slots amid quiet ones
    details = 0.3 * signs + rng.normal(0, 1, n) * level
    plain = statistics.sign_flip_bound(details * signs)[0]
    weighted = statistics.sign_flip_bound(details * noise_weights(details, np.array([0, n]), 16) * signs)[0]
    assert weighted > 3 * plain and weighted > 10


def test_noise_weights_keep_the_sign_flip_bound_on_an_unmarked_smoothed_copy(blob):
    """MeshLab's cotangent Laplacian (10 steps, which the fit does not model) on the unmarked
    blob, read with 600 keys: the weights are active (a fit on the vertices was taken out) and the
    share of keys with p <= alpha stays within sampling error of alpha or below."""
    vertices, faces, layout = blob
    smoothed, _ = attacks.apply("meshlab_laplacian:10", vertices, faces, seed=0)
    sample = resample(smoothed, faces, layout, PEAK)
    assert "vertices" in sample.cancelled  # a fit on the vertices: the weights are on
    p_values = []
    for i in range(600):
        bit_of_slot, chips = slot_assignment(Key.from_passphrase(f"null key {i}"), layout.n_slots, 16)
        expected = np.random.default_rng(i).integers(0, 2, 16) * 2.0 - 1.0
        p_values.append(statistics.sign_flip_bound(sample.details * chips * expected[bit_of_slot])[1])
    p_values = np.array(p_values)
    for alpha in (0.01, 0.05, 0.2):
        assert (p_values <= alpha).mean() <= alpha + 3 * np.sqrt(alpha * (1 - alpha) / len(p_values))


@pytest.mark.parametrize("attack", ["meshlab_laplacian:10", "noise:0.003"])
def test_the_two_sided_bound_holds_on_an_unmarked_copy_over_many_keys(blob, attack):
    """The decision's two-sided slot bound ``P(|z| >= t) <= 2 exp(-t^2 / 2)`` on an unmarked copy
    (MeshLab's cotangent Laplacian x10, slot weights on; noise, no fit), read with 600 keys: the
    share of keys with p <= alpha stays within sampling error of alpha or below, and so does the
    share on each side (a one-sided alpha / 2 each), so the sign of ``z`` under the null is fair."""
    vertices, faces, layout = blob
    suspect, _ = attacks.apply(attack, vertices, faces, seed=0)
    sample = resample(suspect, faces, layout, PEAK)
    assert np.count_nonzero(sample.details) > 0.5 * layout.n_slots
    z, p_values = [], []
    for i in range(600):
        bit_of_slot, chips = slot_assignment(Key.from_passphrase(f"two-sided null key {i}"), layout.n_slots, 16)
        expected = np.random.default_rng(i).integers(0, 2, 16) * 2.0 - 1.0
        zi, p = statistics.sign_flip_bound(sample.details * chips * expected[bit_of_slot], two_sided=True)
        z.append(zi)
        p_values.append(p)
    z, p_values = np.array(z), np.array(p_values)
    n = len(p_values)
    for alpha in (0.01, 0.05, 0.2):
        assert (p_values <= alpha).mean() <= alpha + 3 * np.sqrt(alpha * (1 - alpha) / n)
        for side in (z > 0, z < 0):
            assert ((p_values <= alpha) & side).mean() <= alpha / 2 + 3 * np.sqrt(alpha / 2 * (1 - alpha / 2) / n)
    # Fair signs: about as many keys read the copy positively as negatively.
    assert abs((z > 0).mean() - 0.5) <= 3 * np.sqrt(0.25 / n)


def test_the_cosine_weight_changes_the_details_of_a_noisy_suspect_but_not_the_masks(blob):
    vertices, faces, layout = blob
    noisy = vertices + np.random.default_rng(0).normal(scale=1e-3 * layout.diagonal, size=vertices.shape)
    weighted = resample(noisy, faces, layout, PEAK)
    flat = resample(noisy, faces, layout, PEAK, options=DetectorOptions(cosine_weight_power=0))
    np.testing.assert_array_equal(weighted.readable, flat.readable)
    np.testing.assert_array_equal(weighted.valid, flat.valid)
    np.testing.assert_array_equal(weighted.deviation, flat.deviation)
    assert np.max(np.abs(weighted.details - flat.details)) > 0.05 * np.max(np.abs(weighted.details))


def test_a_cropped_suspect_marks_the_vertices_of_the_removed_part_as_gone(blob):
    vertices, faces, layout = blob
    cut = 0.3
    kept_faces = faces[~(vertices[faces][:, :, 0] > cut).any(axis=1)]
    used = np.unique(kept_faces)
    index = np.full(len(vertices), -1)
    index[used] = np.arange(len(used))
    result = resample(vertices[used], index[kept_faces], layout, PEAK)
    removed = result.readable & (vertices[:, 0] > cut + 0.05)
    kept = result.readable & (vertices[:, 0] < cut - 0.05)
    assert removed.sum() > 100 and kept.sum() > 100
    assert result.gone[removed].all()
    assert not result.gone[kept].any()
    assert not result.valid[removed].any()
    assert np.max(np.abs(result.deviation[kept])) <= 1e-12 * layout.diagonal
    assert not (result.gone & ~result.readable).any()  # only readable vertices can be gone


def test_a_copy_that_differs_only_by_rounding_reports_no_smoothing_cancelled(blob):
    vertices, faces, layout = blob
    suspect = layout.centre + (vertices - layout.centre) * (1 + 1e-15)  # what registration leaves
    result = resample(suspect, faces, layout, PEAK)
    assert np.max(np.abs(result.deviation[result.readable])) <= 1e-12 * layout.diagonal
    np.testing.assert_array_equal(result.details, 0.0)
    assert result.cancelled == {}


def test_parts_made_once_are_waited_for_taken_over_and_made_again_when_stopped():
    import threading
    import time

    from meshmark.resample import _Once

    once, made = _Once(), []

    def slow(value, seconds=0.2):
        def make():
            made.append(value)
            time.sleep(seconds)
            return value
        return make

    first = threading.Thread(target=lambda: once.get("a", slow(1)))
    first.start()
    time.sleep(0.05)
    assert once.get("a", slow(2)) == 1  # waited for
    first.join()
    stop = threading.Event()

    def until_stopped():
        while not stop.is_set():
            time.sleep(0.01)
        return None

    ahead = threading.Thread(target=lambda: once.get("b", until_stopped))
    ahead.start()
    time.sleep(0.05)
    stop.set()
    assert once.get("b", slow(3, 0.0), wait=False) == 3  # made beside it, kept
    ahead.join()
    assert once.get("b", slow(4)) == 3
    stop2 = threading.Event()
    ahead = threading.Thread(target=lambda: once.get("c", lambda: None if stop2.wait() else 5))
    ahead.start()
    time.sleep(0.05)
    threading.Timer(0.05, stop2.set).start()
    assert once.get("c", slow(6, 0.0)) == 6  # its maker stopped: made here
    ahead.join()
    assert made == [1, 3, 6]


@pytest.mark.parametrize("steps", [1, 3])
def test_the_two_step_columns_follow_the_suspects_face_order(blob, steps):
    """A marked copy whose faces were stored in another order and then two-step smoothed (the
    smoother's output depends on the face order), in the original's vertex order: it is fitted on
    the vertices, and with the two-step columns made in its own face order the fit explains
    nearly all of the change and leaves the mark, far better than with the original's order."""
    vertices, faces, layout = blob
    rng = np.random.default_rng(3)
    mark = 2e-4 * layout.diagonal * rng.choice([-1.0, 1.0], size=len(vertices))
    shuffled = faces[rng.permutation(len(faces))]
    smoothed = two_step_smoothing(vertices + mark[:, None] * layout.rays, shuffled, steps=steps)
    own = resample(smoothed, shuffled, layout, PEAK)
    original_order = resample(smoothed, faces, layout, PEAK)
    assert own.cancelled["vertices"] >= 0.95 and original_order.cancelled["vertices"] <= 0.5

    def correlation(sample):
        known = sample.valid
        return np.corrcoef(sample.deviation[known], mark[known])[0, 1]

    assert correlation(own) >= correlation(original_order) + 0.1
