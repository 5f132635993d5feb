"""The HTML report: what it says, that it is one file that asks no network address, that big
meshes are decimated for the view only, and that a real browser shows it (verdict, no console
errors, a 3D view that is not blank; a still image without WebGL)."""
import io as bytes_io
import os
import re
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import meshmark
from meshmark import attacks, io, report
from meshmark.demo import demo_mesh
from meshmark.errors import MeshFileError

from .browser import Browser, chromium_or_skip

KEY = "report key"


@pytest.fixture(scope="module")
def cropped(tmp_path_factory):
    """A key-payload detection of a cropped copy (files on disk, so hashes of files are shown)."""
    folder = tmp_path_factory.mktemp("report")
    vertices, faces = demo_mesh(subdivisions=5)
    original = io.write_mesh(folder / "blob.ply", vertices, faces)
    marked = meshmark.embed(original, KEY, bits=32)
    marked.save(folder / "marked.ply")
    suspect_vertices, suspect_faces = attacks.apply("crop:0.3", marked.vertices, faces, seed=1)
    suspect = io.write_mesh(folder / "suspect.ply", suspect_vertices, suspect_faces)
    detection = meshmark.detect(suspect, original, KEY, record=folder / "marked.ply.meshmark.json")
    assert detection.detected and detection.tampered_fraction > 0.1
    path = detection.write_report(folder / "report.html")
    return SimpleNamespace(folder=folder, detection=detection, path=path, html=path.read_text(encoding="utf-8"))


def test_the_report_says_the_verdict_p_value_threshold_and_provenance_in_words(cropped):
    html, detection = cropped.html, cropped.detection
    assert "Watermark detected" in html
    assert "accepted false-alarm rate of 1e-06" in html
    assert meshmark.statistics.format_p_value(detection.p_false_positive) in html
    assert detection.key_fingerprint in html and detection.record["key_fingerprint"] in html
    facts = report.describe(detection)
    assert facts["matching"] == int((detection.bits == detection.expected_bits).sum())
    assert f"the threshold needs {detection.threshold['min_matching_bits']}" in facts["bits"]
    for name in ("original file (blob.ply)", "suspect file (suspect.ply)", "record file (marked.ply.meshmark.json)"):
        assert name in facts["hashes"]
    import hashlib

    assert facts["hashes"]["suspect file (suspect.ply)"] == hashlib.sha256((cropped.folder / "suspect.ply").read_bytes()).hexdigest()
    assert facts["hashes"]["suspect file (suspect.ply)"] in html
    assert f"meshmark {meshmark.__version__}" in html and "plotly" in html
    assert KEY not in html  # the key itself never appears


def test_the_report_of_a_copy_carrying_the_mark_reversed_says_it_is_inverted_and_counts_the_bits_undone(tmp_path):
    vertices, faces = demo_mesh(subdivisions=4)
    marked = meshmark.embed((vertices, faces), KEY, bits=32, measure=False)
    detection = meshmark.detect((2 * vertices - marked.vertices, faces), (vertices, faces), KEY, record=marked.record)
    assert detection.detected and detection.polarity == "inverted"
    facts = report.describe(detection)
    assert facts["polarity"].startswith("inverted") and "sign reversed" in facts["plain"]
    assert facts["matching"] == 32  # every bit agrees once the sign is undone
    html = detection.write_report(tmp_path / "inverted.html").read_text(encoding="utf-8")
    assert "inverted: the key&#x27;s pattern with its sign reversed" in html


def test_the_report_is_one_file_with_everything_inline(cropped):
    html = cropped.html
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)=[\"'](?!data:)", html, re.I)
    for name in ("view3d", "bits", "null", "sections", "residuals"):
        assert f'data-figure="{name}"' in html
    assert "data:image/png;base64," in html  # the still image for browsers without WebGL
    assert os.path.getsize(cropped.path) < 15e6


def test_a_p_value_below_the_smallest_double_reads_less_than_1e_300():
    assert meshmark.statistics.format_p_value(0.0) == "< 1e-300"
    assert meshmark.statistics.format_p_value(5e-324) == "< 1e-300"
    assert meshmark.statistics.format_p_value(2.5e-300) == "2.50e-300"


def test_the_report_refuses_to_overwrite_and_never_replaces_the_suspect(cropped):
    with pytest.raises(MeshFileError, match="exists; use --force"):
        cropped.detection.write_report(cropped.path)
    before = (cropped.folder / "suspect.ply").read_bytes()
    with pytest.raises(MeshFileError):
        cropped.detection.write_report(cropped.folder / "suspect.ply", force=True)
    assert (cropped.folder / "suspect.ply").read_bytes() == before
    with pytest.raises(MeshFileError, match="does not exist"):
        cropped.detection.write_report(cropped.folder / "missing" / "r.html")
    assert not [p for p in cropped.folder.iterdir() if p.name.endswith(".tmp")]


def test_decimation_is_for_the_view_only_and_keeps_a_small_tampered_patch_visible():
    vertices, faces = demo_mesh(subdivisions=7)  # 163,842 vertices
    score = np.zeros(len(vertices))
    score[:40] = 1.0  # a tiny tampered patch
    score[1000:1100] = np.nan
    started = time.perf_counter()
    v, f, s = report.decimate(vertices, faces, score, limit=20_000)
    assert time.perf_counter() - started < 5
    assert len(v) <= 20_000 and len(f) > 10_000 and f.max() < len(v)
    assert np.nanmax(s) == 1.0  # the patch survived as at least one red cluster
    assert np.isfinite(s).mean() > 0.9
    untouched = report.decimate(vertices[:100], faces[:10], score[:100])
    assert untouched[0] is not None and len(untouched[0]) == 100


def test_a_million_vertex_view_stays_small(tmp_path):
    """The report of a 10^6-vertex mesh draws at most VIEW_VERTICES per mesh (a stand-in
    detection: only drawing is under test here)."""
    rows, cols = 1000, 1001  # a latitude-longitude sphere of 1,001,000 vertices, made in a blink
    theta, phi = np.meshgrid(np.linspace(0.01, np.pi - 0.01, rows), np.linspace(0, 2 * np.pi, cols), indexing="ij")
    vertices = np.column_stack([(np.sin(theta) * np.cos(phi)).ravel(), (np.sin(theta) * np.sin(phi)).ravel(),
                                (1.3 * np.cos(theta)).ravel()])
    corner = (np.arange(rows - 1)[:, None] * cols + np.arange(cols - 1)[None, :]).ravel()
    faces = np.concatenate([np.column_stack([corner, corner + cols, corner + 1]),
                            np.column_stack([corner + 1, corner + cols, corner + cols + 1])])
    n = len(vertices)
    assert n > 1_000_000
    rng = np.random.default_rng(0)
    mesh = SimpleNamespace(vertices=vertices, faces=faces, source=None, name="big")
    detection = SimpleNamespace(
        detected=True, correlation=1.0, ber=0.0, p_false_positive=0.0,
        threshold={"false_alarm": 1e-6, "min_matching_bits": 45, "correlation": 0.4, "z": 5.4},
        evidence={"z": 40.0}, message=None, message_ok=None, bits=np.ones(64, np.uint8),
        expected_bits=np.ones(64, np.uint8), tampered_fraction=0.0, vertex_tamper=rng.random(n),
        sections=[{"section": 0, "vertices": n, "read": n, "tampered": 0, "agreement": 1.0}],
        registration={"rotation_degrees": 0.0, "scale": 1.0, "translation": [0, 0, 0], "rms": 0.0, "overlap": 1.0},
        readable_fraction=1.0, warnings=[], original=mesh, suspect=mesh, scheme="bnbw", blind=False,
        bit_scores=rng.random(64), vertex_deviation=rng.random(n) * 1e-5, tolerance=4e-4,
        registered_suspect=(vertices, faces), record=None, record_source=None, key_fingerprint="0" * 16)
    path = report.write_report(detection, tmp_path / "big.html")
    assert "p(false positive)" in path.read_text() and "&lt; 1e-300" in path.read_text()
    assert path.stat().st_size < 15e6


# --------------------------------------------------------------------------- in a browser


def _open(path, webgl):
    browser = Browser(chromium_or_skip(), webgl=webgl, width=1280, height=1800)
    url = browser.open(path)
    assert browser.wait_until("document.body.getAttribute('data-ready') === 'yes'", timeout=90), "plots never drew"
    return browser, url


def _pixels(png):
    from PIL import Image

    return np.asarray(Image.open(bytes_io.BytesIO(png)).convert("RGB"), dtype=float)


def _rect(browser, selector):
    return browser.evaluate(f"(() => {{ const r = document.querySelector('{selector}').getBoundingClientRect();"
                            " return {x: r.x + window.scrollX, y: r.y + window.scrollY, width: r.width, height: r.height}; })()")


def test_in_a_browser_offline_the_report_shows_its_verdict_and_a_3d_view(cropped):
    browser, url = _open(cropped.path, webgl=True)
    with browser:
        time.sleep(1.0)  # let WebGL finish its first frame
        assert browser.evaluate("document.getElementById('verdict').textContent") == "Watermark detected"
        assert browser.evaluate("document.body.getAttribute('data-view')") == "webgl"
        assert browser.console_errors() == []
        assert [u for u in browser.requests() if not u.startswith("data:")] == [url]
        view = _pixels(browser.screenshot(_rect(browser, "#view3d")))
        coloured = (view.max(axis=2) - view.min(axis=2)) > 60  # green and red, not white or grey
        green = (view[..., 1] > view[..., 0] + 60)
        red = (view[..., 0] > view[..., 1] + 60)
        assert coloured.mean() > 0.03, "the 3D view is blank"
        assert green.mean() > 0.005 and red.mean() > 0.005, "the tamper map is not drawn in both colours"
        assert view.std() > 20



def test_the_readme_screenshot(cropped, monkeypatch):
    """MESHMARK_REPORT_SCREENSHOT=docs/images/report.png makes the README's picture of a report
    (the cropped copy, with short file names); skipped otherwise."""
    target = os.environ.get("MESHMARK_REPORT_SCREENSHOT")
    if not target:
        pytest.skip("set MESHMARK_REPORT_SCREENSHOT=PATH to write the README's screenshot")
    target = Path(target).resolve()
    monkeypatch.chdir(cropped.folder)
    detection = meshmark.detect("suspect.ply", "blob.ply", KEY, record="marked.ply.meshmark.json")
    path = detection.write_report("readme.html", force=True)
    browser, _ = _open(path, webgl=True)
    with browser:
        time.sleep(1.0)
        bottom = browser.evaluate("document.getElementById('view3d').getBoundingClientRect().bottom + window.scrollY")
        target.write_bytes(browser.screenshot({"x": 0, "y": 0, "width": 1280, "height": bottom + 10}))


def test_in_a_browser_without_webgl_the_report_shows_a_still_image(cropped):
    browser, url = _open(cropped.path, webgl=False)
    with browser:
        assert browser.evaluate("document.body.getAttribute('data-view')") == "still"
        assert browser.evaluate("getComputedStyle(document.getElementById('still')).display") == "block"
        assert browser.console_errors() == []
        assert [u for u in browser.requests() if not u.startswith("data:")] == [url]
        still = _pixels(browser.screenshot(_rect(browser, "#still img")))
        assert ((still.max(axis=2) - still.min(axis=2)) > 60).mean() > 0.05


# --------------------------------------------------------------------------- from the command line


def test_detect_report_writes_the_page_and_refuses_to_overwrite_it(cropped):
    from click.testing import CliRunner

    from meshmark.cli import main

    out = cropped.folder / "cli.html"
    args = ["detect", str(cropped.folder / "suspect.ply"), "--original", str(cropped.folder / "blob.ply"),
            "--record", str(cropped.folder / "marked.ply.meshmark.json"), "--key", KEY, "--report", str(out)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert f"report written to {out}" in result.output
    assert "Watermark detected" in out.read_text(encoding="utf-8")
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 2 and "exists; use --force" in again.output


def test_a_catalogue_detection_writes_one_report_per_suspect_and_an_index_linking_them(tmp_path):
    from click.testing import CliRunner

    from meshmark.cli import main

    for name, seed in (("one", 1), ("two", 2)):
        (tmp_path / "parts").mkdir(exist_ok=True)
        io.write_mesh(tmp_path / "parts" / f"{name}.ply", *demo_mesh(subdivisions=4, seed=seed))
    runner = CliRunner()
    embedded = runner.invoke(main, ["embed", str(tmp_path / "parts"), "-o", str(tmp_path / "marked"), "--key", KEY,
                                    "--jobs", "1"])
    assert embedded.exit_code == 0, embedded.output
    result = runner.invoke(main, ["detect", str(tmp_path / "marked"), "--original", str(tmp_path / "parts"),
                                  "--key", KEY, "--report", str(tmp_path / "reports"), "--jobs", "1", "--json"])
    assert result.exit_code == 0, result.output
    index = (tmp_path / "reports" / "index.html").read_text(encoding="utf-8")
    for name in ("one", "two"):
        page = tmp_path / "reports" / f"{name}.ply.report.html"
        assert "Watermark detected" in page.read_text(encoding="utf-8")
        assert f'href="{name}.ply.report.html"' in index
    assert "Detected in 2 of 2 suspects" in index
