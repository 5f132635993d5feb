"""Evidence people can look at: a detection as one self-contained HTML page.

:func:`write_report` reads a :class:`meshmark.api.Detection` and draws it; it decides nothing and
scores nothing (the verdict comes from ``statistics``, the tamper scores and their colours from
``tamper``). The page holds:

- the verdict, the p-value and the threshold in plain words, the message and its verification,
  the key fingerprint, the hashes of the original, the suspect and the record, versions, date;
- an interactive 3D view (rotate, zoom) of the original coloured by the tamper map (as expected,
  changed, unreadable) with the registered suspect over it, and a still image instead where the
  browser has no WebGL;
- plots: per-bit evidence against the threshold, per-section agreement, the null distribution
  with the observed statistics marked, the residuals after registration.

Everything is inline (plotly's JavaScript, the data, a PNG), so the file opens offline and asks
no network address for anything. Large meshes are decimated for the VIEW only (vertex
clustering to at most ``VIEW_VERTICES`` vertices, a vertex keeping the highest tamper score of
the vertices it stands for); the analysis was made on every vertex. A report took 9.5 MB for
horse (48,485 vertices) and 11.4 MB at 10^6 vertices, 4.8 MB of it plotly's JavaScript.

:func:`write_index` writes the page of a catalogue run that links every suspect's report.

plotly is imported when a report is drawn, never by ``import meshmark``.
"""
from __future__ import annotations

import datetime
import hashlib
import html
import json
import math
import platform
import struct
import zlib
from pathlib import Path

import numpy as np

from . import tamper
from ._version import __version__
from .errors import MeshFileError
from .io.atomic import check_target, write_atomic

#: Vertices of each mesh drawn in the 3D view at most (the analysis uses all of them).
VIEW_VERTICES = 60_000
#: Size of the still image shown where the browser has no WebGL.
STILL_SIZE = (720, 540)
#: Vertices drawn in the still image at most (a picture of 720 x 540 pixels needs no more).
STILL_VERTICES = 25_000
#: Where the 3D view and the still image look from (plotly's camera eye, data units of the box).
EYE = (1.05, 1.05, 0.8)
#: Colour of the registered suspect drawn over the original.
SUSPECT_COLOUR = "rgb(70, 110, 220)"
REPORT_SUFFIX = ".report.html"


# --------------------------------------------------------------------------- public


def write_report(detection, path, *, force=False, title=None):
    """Write ``detection`` as a self-contained HTML report to ``path`` (atomically).

    Parameters
    ----------
    detection : meshmark.api.Detection
    path : str or os.PathLike
        The ``.html`` file to write; never the suspect or the original, never an existing file
        unless ``force``.
    title : str, optional
        The page's title (default: the suspect's name).

    Returns
    -------
    pathlib.Path
    """
    path = Path(path)
    check_target(path, force=force)
    for mesh in (detection.original, detection.suspect):
        source = getattr(mesh, "source", None)
        if source is not None and _same(path, source.path):
            raise MeshFileError(path, "the report cannot replace the original or the suspect; choose another path")
    text = render(detection, title=title)
    try:
        write_atomic(path, [text.encode("utf-8")], replace=force)  # exclusive without --force
    except OSError as error:
        raise MeshFileError(path, f"cannot write: {error.strerror or error}") from None
    return path


def render(detection, *, title=None):
    """The report's HTML text."""
    import plotly.offline

    facts = describe(detection)
    source = getattr(detection.suspect, "source", None)
    title = title or f"meshmark: {source.path.name if source is not None else facts['suspect_name']}"
    figures = {}
    view = _view(detection)
    if view is not None:
        figures["view3d"] = view
    for name, make in (("bits", _bits_figure), ("null", _null_figure), ("sections", _sections_figure),
                       ("residuals", _residuals_figure)):
        figure = make(detection, facts)
        if figure is not None:
            figures[name] = figure
    still = _still_image(detection)
    return _page(title, facts, figures, still, plotly.offline.get_plotlyjs())


def describe(detection):
    """What the report says in words, as a dict of strings and numbers (also used by tests)."""
    from . import statistics

    threshold = detection.threshold or {}
    false_alarm = threshold.get("false_alarm")
    p_text = statistics.format_p_value(detection.p_false_positive)
    n_bits = len(detection.bits)
    matching = None if detection.expected_bits is None else int(np.sum(detection.bits == detection.expected_bits))
    polarity = getattr(detection, "polarity", None)
    if detection.detected:
        verdict = "Watermark detected"
        plain = (f"This copy carries the watermark of this key. The chance that a mesh without it (or a wrong key) "
                 f"scores this well is {p_text}, at or below the accepted false-alarm rate of {false_alarm:g}.")
        if polarity == "inverted":
            plain += (" It carries the key's pattern with its sign reversed (an operator with a negative response, "
                      "or the mark subtracted twice), which is as much evidence; its bits are read with the sign undone.")
    else:
        verdict = "No watermark detected"
        plain = (f"The evidence is not strong enough: the chance that a mesh without this watermark scores this well "
                 f"is {p_text}, above the accepted false-alarm rate of {false_alarm:g}.")
    verified = getattr(detection, "message_verified", None)
    if detection.message is None and detection.message_ok is None and verified is None:
        message, check = "none (a key-derived payload)", "not applicable"
    else:
        message = repr(detection.message) if detection.message is not None else "unread"
        check = ("its keyed tag checks (a wrong message passes it once in 2^32)" if detection.message_ok else
                 "its keyed tag does not check")
        if verified is not None:
            check += "; the message you expected: " + ("verified, the copy carries it" if verified else "NOT carried")
    record = detection.record or {}
    blind = bool(getattr(detection, "blind", False))
    reg = detection.registration or {}
    if blind:
        registration = "not available for a blind scheme"
        tampered = "not available for a blind scheme"
    else:
        registration = (f"rotation {reg.get('rotation_degrees', 0.0):.2f} deg, scale {reg.get('scale', 1.0):.4f}, "
                        f"translation {_vector(reg.get('translation'))}"
                        + (f", RMS {reg['rms']:.2e}" if reg.get("rms") is not None else "")
                        + (f", overlap {100 * reg['overlap']:.0f} %" if reg.get("overlap") is not None else ""))
        tampered = f"{100 * detection.tampered_fraction:.1f} % of the readable vertices"
    bits_text = (f"{matching} of {n_bits} bits agree with the expected ones; the threshold needs "
                 f"{threshold.get('min_matching_bits')}" if matching is not None else
                 f"{n_bits} bits decoded; the expected bits are unknown")
    return {
        "verdict": verdict,
        "detected": bool(detection.detected),
        "polarity": {"inverted": "inverted: the key's pattern with its sign reversed, read with the sign undone",
                     "normal": "normal: as embedded"}.get(polarity, "n/a (nothing detected)"),
        "plain": plain,
        "p_value": p_text,
        "false_alarm": false_alarm,
        "bits": bits_text,
        "matching": matching,
        "n_bits": n_bits,
        "correlation": "n/a" if detection.correlation is None else f"{detection.correlation:.3f}",
        "ber": "n/a" if detection.ber is None else f"{detection.ber:.3f}",
        "message": message,
        "message_check": check,
        "scheme": getattr(detection, "scheme", None) or record.get("scheme", "?"),
        "blind": blind,
        "key_fingerprint": getattr(detection, "key_fingerprint", None) or "unknown",
        "record_key_fingerprint": record.get("key_fingerprint", "no record"),
        "tampered": tampered,
        "readable": f"{100 * detection.readable_fraction:.1f} % of the original's vertices",
        "registration": registration,
        "suspect_name": _name(detection.suspect),
        "original_name": _name(detection.original) if not blind else "none (blind scheme)",
        "hashes": _hashes(detection),
        "versions": _versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "record_created": record.get("created", "unknown"),
        "record_source": getattr(detection, "record_source", None) or "none",
        "warnings": list(detection.warnings),
    }


def report_name(suspect):
    """The file name of a suspect's report in a catalogue folder: ``NAME.report.html``."""
    return Path(suspect).name + REPORT_SUFFIX


def write_index(results, failures, path, *, force=False, title="meshmark: catalogue detection"):
    """Write the page of a catalogue run linking every suspect's report.

    Parameters
    ----------
    results : list of dict
        One per suspect, as :func:`meshmark.batch.detect_file` returns them (``input``,
        ``original``, ``detected``, ``p_false_positive``, ``message``, ``message_ok``,
        ``tampered_fraction``, ``report``: the report's path or None).
    failures : list of meshmark.batch.Failure or dict
    path : str or os.PathLike
        The index file; report links are made relative to its folder.
    """
    from . import statistics

    path = Path(path)
    check_target(path, force=force)
    rows = []
    for result in results:
        report = result.get("report")
        link = (f'<a href="{html.escape(_relative(report, path.parent))}">report</a>' if report else "-")
        detected = result.get("detected")
        tampered = result.get("tampered_fraction")
        rows.append(
            f'<tr class="{"yes" if detected else "no"}"><td>{html.escape(str(result.get("input")))}</td>'
            f'<td>{html.escape(str(result.get("original") or "-"))}</td>'
            f'<td>{"detected" if detected else "NOT detected"}</td>'
            f'<td>{html.escape(statistics.format_p_value(result.get("p_false_positive", 1.0)))}</td>'
            f'<td>{html.escape(repr(result.get("message"))) if result.get("message_ok") else "-"}</td>'
            f'<td>{"-" if tampered is None else f"{100 * tampered:.0f} %"}</td><td>{link}</td></tr>')
    for failure in failures:
        item = failure.to_dict() if hasattr(failure, "to_dict") else dict(failure)
        rows.append(f'<tr class="failed"><td>{html.escape(str(item["input"]))}</td><td colspan="6">failed: '
                    f'{html.escape(str(item["error"]))}</td></tr>')
    detected = sum(bool(r.get("detected")) for r in results)
    body = (f"<h1>{html.escape(title)}</h1><p>Detected in {detected} of {len(results) + len(failures)} suspects"
            f"{f'; {len(failures)} failed' if failures else ''}. Made {html.escape(_now())} by meshmark "
            f"{html.escape(__version__)}.</p><table><tr><th>suspect</th><th>original</th><th>verdict</th>"
            f"<th>p(false positive)</th><th>message</th><th>tampered</th><th></th></tr>{''.join(rows)}</table>")
    text = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{_CSS}</style></head><body>{body}</body></html>")
    try:
        write_atomic(path, [text.encode("utf-8")], replace=force)  # exclusive without --force
    except OSError as error:
        raise MeshFileError(path, f"cannot write: {error.strerror or error}") from None
    return path


# --------------------------------------------------------------------------- the view


def decimate(vertices, faces, values, limit=VIEW_VERTICES):
    """A coarser copy of a mesh for drawing: vertex clustering on a grid fine enough to leave at
    most ``limit`` vertices and about ``2.5 limit`` faces. Each cluster sits at its members' mean
    and keeps the highest finite value of its members (NaN where none is finite), so a small
    tampered patch stays visible.

    Returns ``(vertices, faces, values)`` unchanged when the mesh is small enough.

    >>> v = np.random.default_rng(0).random((5000, 3)); f = np.arange(4998).reshape(-1, 3)
    >>> dv, df, dd = decimate(v, f, np.zeros(5000), limit=500)
    >>> len(dv) <= 500, bool(df.max() < len(dv))
    (True, True)
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    values = None if values is None else np.asarray(values, dtype=float)
    if len(vertices) <= limit and len(faces) <= 2.5 * limit:
        return vertices, faces, values
    low, span = vertices.min(axis=0), np.ptp(vertices, axis=0).max() or 1.0
    unit = (vertices - low) / span

    def clusters(cells, points):
        grid = np.minimum(points * cells, cells - 1).astype(np.int64)
        return (grid[:, 0] * cells + grid[:, 1]) * cells + grid[:, 2]

    # The resolution is bisected on a sample (cheap), then shrunk until the whole mesh fits.
    sample = unit if len(unit) <= 200_000 else unit[np.random.default_rng(0).choice(len(unit), 200_000, replace=False)]
    target = min(limit, len(sample)) * 0.9
    cells_low, cells_high, cells = 1, 1 << 16, 1
    while cells_low <= cells_high:
        middle = (cells_low + cells_high) // 2
        if len(np.unique(clusters(middle, sample))) <= target:
            cells, cells_low = middle, middle + 1
        else:
            cells_high = middle - 1
    for _ in range(8):
        unique, inverse = np.unique(clusters(cells, unit), return_inverse=True)
        inverse = inverse.ravel()
        mapped = inverse[faces]
        keep = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
        mapped = mapped[keep]
        if len(mapped):
            _, first = np.unique(np.sort(mapped, axis=1), axis=0, return_index=True)
            mapped = mapped[np.sort(first)]
        excess = max(len(unique) / limit, len(mapped) / (2.5 * limit))
        if excess <= 1 or cells <= 1:
            break
        cells = max(1, int(cells / np.sqrt(excess) * 0.97))
    count = np.bincount(inverse, minlength=len(unique)).astype(float)
    coarse = np.column_stack([np.bincount(inverse, vertices[:, axis], len(unique)) / count for axis in range(3)])
    coarse_values = None
    if values is not None:
        coarse_values = np.full(len(unique), -np.inf)
        finite = ~np.isnan(values)
        np.maximum.at(coarse_values, inverse[finite], values[finite])
        coarse_values[np.isneginf(coarse_values)] = np.nan
    return coarse, mapped, coarse_values


def _tamper_colourscale():
    """plotly colour stops for intensities in [-1, 1]: -1 unreadable (grey), 0..1 the tamper
    score, with the colours of :func:`meshmark.tamper.colours`, which are linear between 0, 1/2
    and 1."""
    grey, *stops = tamper.colours(np.array([np.nan, 0.0, 0.5, 1.0]))
    rgb = lambda c: f"rgb({int(c[0])}, {int(c[1])}, {int(c[2])})"  # noqa: E731
    return [[0.0, rgb(grey)], [0.4999, rgb(grey)], [0.5, rgb(stops[0])], [0.75, rgb(stops[1])], [1.0, rgb(stops[2])]]


def _mesh_trace(vertices, faces, **style):
    import plotly.graph_objects as go

    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int32)
    return go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], **style)


def _view(detection):
    """The 3D figure: the original coloured by tamper score, the registered suspect over it."""
    import plotly.graph_objects as go

    traces = []
    blind = bool(getattr(detection, "blind", False))
    original = detection.original
    if original is not None and len(original.faces) and not blind:
        vertices, faces, score = decimate(original.vertices, original.faces, detection.vertex_tamper)
        intensity = np.where(np.isfinite(score), np.clip(np.nan_to_num(score), 0.0, 1.0), -1.0).astype(np.float32)
        traces.append(_mesh_trace(
            vertices, faces, intensity=intensity, intensitymode="vertex", colorscale=_tamper_colourscale(),
            cmin=-1.0, cmax=1.0, showscale=False, name="original, coloured by the tamper map", showlegend=True,
            hovertemplate="tamper score %{intensity:.2f} (-1: unreadable)<extra>original</extra>",
            flatshading=False, lighting={"ambient": 0.55, "diffuse": 0.7, "specular": 0.1},
        ))
    registered = getattr(detection, "registered_suspect", None)
    if registered is not None and len(registered[1]):
        vertices, faces, _ = decimate(registered[0], registered[1], None)
        traces.append(_mesh_trace(vertices, faces, color=SUSPECT_COLOUR, opacity=0.25 if traces else 1.0,
                                  name="suspect, registered onto the original", showlegend=True,
                                  hoverinfo="skip"))
    elif blind and detection.suspect is not None and len(detection.suspect.faces):
        vertices, faces, _ = decimate(detection.suspect.vertices, detection.suspect.faces, None)
        traces.append(_mesh_trace(vertices, faces, color="rgb(170, 170, 170)", name="suspect", showlegend=True,
                                  hoverinfo="skip"))
    if not traces:
        return None
    figure = go.Figure(traces)
    buttons = []
    if len(traces) == 2:
        buttons = [{"label": label, "method": "restyle", "args": [{"visible": visible}]}
                   for label, visible in (("both", [True, True]), ("original", [True, False]),
                                          ("suspect", [False, True]))]
    figure.update_layout(
        margin={"l": 0, "r": 0, "t": 0, "b": 0}, height=640, paper_bgcolor="white",
        scene={"aspectmode": "data", "xaxis": {"visible": False}, "yaxis": {"visible": False},
               "zaxis": {"visible": False}, "camera": {"eye": dict(zip("xyz", EYE))}},
        legend={"x": 0.01, "y": 0.99, "bgcolor": "rgba(255,255,255,0.8)"},
        updatemenus=[{"type": "buttons", "direction": "right", "x": 0.01, "xanchor": "left", "y": 0.01,
                      "yanchor": "bottom", "buttons": buttons}] if buttons else [],
    )
    return figure


def _still_image(detection):
    """A PNG of the original coloured by tamper score (or of the suspect, for a blind scheme),
    for browsers without WebGL; None when there is no surface to draw."""
    blind = bool(getattr(detection, "blind", False))
    mesh = detection.suspect if blind else detection.original
    if mesh is None or not len(mesh.faces):
        return None
    values = None if blind else detection.vertex_tamper
    vertices, faces, values = decimate(mesh.vertices, mesh.faces, values, limit=STILL_VERTICES)
    if values is None:
        colours = np.tile(np.array([170, 170, 170], dtype=float), (len(vertices), 1))
    else:
        colours = tamper.colours(values)[:, :3].astype(float)
    return _png(*_rasterise(vertices, faces, colours, *STILL_SIZE))


def _rasterise(vertices, faces, colours, width, height):
    """An orthographic, Lambert-shaded picture of a mesh with a depth buffer: every pixel centre
    is tested against the triangles whose bounding box holds it (vectorised by box size).
    Returns (RGB uint8 image (height, width, 3), width, height)."""
    eye = np.array(EYE) / np.linalg.norm(EYE)  # as the 3D view looks
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(up, eye)
    right /= np.linalg.norm(right)
    true_up = np.cross(eye, right)
    centred = vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    screen = np.column_stack([centred @ right, -(centred @ true_up)])  # rows grow downwards
    depth = centred @ eye  # larger: nearer the eye
    scale = 0.92 * min(width / max(np.ptp(screen[:, 0]), 1e-300), height / max(np.ptp(screen[:, 1]), 1e-300))
    px = screen * scale + np.array([width / 2, height / 2])
    normal = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    length = np.linalg.norm(normal, axis=1)
    shade = 0.35 + 0.65 * np.abs(normal @ eye) / np.where(length > 0, length, 1.0)
    face_colour = colours[faces].mean(axis=1) * shade[:, None]
    corners = px[faces]  # (m, 3, 2)
    low = np.floor(corners.min(axis=1)).astype(np.int64)
    high = np.ceil(corners.max(axis=1)).astype(np.int64)
    size = (high - low).max(axis=1) + 1
    hits_pixel, hits_depth, hits_face = [], [], []
    box = 1
    while True:
        group = np.flatnonzero((size <= box) & (size > box // 2)) if box > 1 else np.flatnonzero(size <= 1)
        step = max(1, 4_000_000 // (box * box))  # candidate pixels per pass, bounded
        for chosen in (group[i:i + step] for i in range(0, len(group), step)):
            dy, dx = np.mgrid[0:box, 0:box]
            x = low[chosen, 0][:, None] + dx.ravel()[None, :]
            y = low[chosen, 1][:, None] + dy.ravel()[None, :]
            a, b, c = (corners[chosen, i][:, None, :] for i in range(3))
            area = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])
            w0 = (b[..., 0] - x) * (c[..., 1] - y) - (b[..., 1] - y) * (c[..., 0] - x)
            w1 = (c[..., 0] - x) * (a[..., 1] - y) - (c[..., 1] - y) * (a[..., 0] - x)
            w2 = area - w0 - w1
            with np.errstate(divide="ignore", invalid="ignore"):
                w0, w1, w2 = w0 / area, w1 / area, w2 / area
            inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0) & (area != 0) & (x >= 0) & (x < width) & (y >= 0) & (y < height)
            d = depth[faces[chosen]]
            z = w0 * d[:, 0:1] + w1 * d[:, 1:2] + w2 * d[:, 2:3]
            hits_pixel.append((y * width + x)[inside])
            hits_depth.append(z[inside])
            hits_face.append(np.broadcast_to(chosen[:, None], x.shape)[inside])
        if box >= size.max(initial=1):
            break
        box *= 2
    image = np.full((height * width, 3), 255.0)
    if hits_pixel:
        pixel, z, face = (np.concatenate(part) for part in (hits_pixel, hits_depth, hits_face))
        order = np.lexsort((-z, pixel))  # per pixel, the nearest hit first
        first = order[np.unique(pixel[order], return_index=True)[1]]
        image[pixel[first]] = face_colour[face[first]]
    return np.clip(image, 0, 255).astype(np.uint8).reshape(height, width, 3), width, height


def _png(image, width, height):
    """PNG bytes of an RGB uint8 image (no library needed)."""
    rows = np.concatenate([np.zeros((height, 1), dtype=np.uint8), image.reshape(height, width * 3)], axis=1)

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.tobytes(), 9))
            + chunk(b"IEND", b""))


# --------------------------------------------------------------------------- the plots


def _bits_figure(detection, facts):
    """Per-bit evidence: the matched filter's output per bit, signed so that agreeing with the
    expected bit is positive, beside the count of agreeing bits and the threshold."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    scores = getattr(detection, "bit_scores", None)
    if scores is None or not len(scores):
        return None
    scores = np.asarray(scores, dtype=float)
    expected = detection.expected_bits
    sign = 2.0 * np.asarray(expected if expected is not None else detection.bits, dtype=float) - 1.0
    signed = scores * sign
    scale = float(np.median(np.abs(signed))) or float(np.abs(signed).max()) or 1.0
    evidence = signed / scale
    agree = evidence > 0
    colour = np.where(agree, "rgb(40, 160, 70)", "rgb(210, 50, 40)")
    label = "agrees with the expected bit" if expected is not None else "decoded bit (expected unknown)"
    figure = make_subplots(rows=1, cols=2, column_widths=[0.78, 0.22], specs=[[{"type": "xy"}, {"type": "domain"}]],
                           horizontal_spacing=0.06)
    figure.add_trace(go.Bar(x=np.arange(len(evidence)), y=evidence, marker_color=colour.tolist(), name=label,
                            hovertemplate="bit %{x}: evidence %{y:.2f}<extra></extra>"), row=1, col=1)
    figure.update_xaxes(title_text="bit", row=1, col=1)
    figure.update_yaxes(title_text="evidence (median |evidence| = 1; > 0 agrees)", row=1, col=1)
    threshold = (detection.threshold or {}).get("min_matching_bits")
    if facts["matching"] is not None and threshold is not None:
        n = facts["n_bits"]
        figure.add_trace(go.Indicator(
            mode="number+gauge", value=facts["matching"], number={"suffix": f" of {n}"},
            title={"text": f"bits agreeing<br><span style='font-size:0.8em'>threshold {threshold}</span>"},
            gauge={"axis": {"range": [0, n]}, "bar": {"color": "rgb(40, 160, 70)" if detection.detected
                                                      else "rgb(210, 50, 40)"},
                   "threshold": {"line": {"color": "black", "width": 3}, "value": min(threshold, n)}}),
            row=1, col=2)
    figure.update_layout(height=340, margin={"l": 60, "r": 20, "t": 30, "b": 50}, showlegend=False,
                         title={"text": facts["bits"], "font": {"size": 14}})
    return figure


def _null_figure(detection, facts):
    """The null distribution (no watermark, or a wrong key) of the two statistics the p-value
    combines: the number of agreeing bits (binomial, n, 1/2) and the slot-level z (the
    Hoeffding bound exp(-z^2/2), next to a standard normal), each with the observed value and
    the threshold marked."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    if facts["matching"] is None:
        return None
    n = facts["n_bits"]
    threshold = detection.threshold or {}
    k = np.arange(n + 1)
    log_pmf = np.array([math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) for i in k]) - n * math.log(2)
    pmf = np.exp(log_pmf)
    visible = pmf > 1e-300
    figure = make_subplots(rows=1, cols=2, subplot_titles=(
        "agreeing bits, if there were no watermark", "slot-level z, if there were no watermark"))
    figure.add_trace(go.Bar(x=k[visible], y=pmf[visible], marker_color="rgb(150, 150, 170)", name="null (binomial)",
                            hovertemplate="%{x} bits: probability %{y:.2e}<extra></extra>"), row=1, col=1)
    marks = [(facts["matching"], "observed", "rgb(40, 160, 70)" if detection.detected else "rgb(210, 50, 40)"),
             (threshold.get("min_matching_bits"), "threshold", "black")]
    for value, label, colour in marks:
        if value is not None:
            figure.add_vline(x=value, line_color=colour, line_width=3, line_dash="solid" if label == "observed"
                             else "dash", annotation_text=f"{label} {value}", row=1, col=1)
    figure.update_yaxes(type="log", title_text="probability", row=1, col=1)
    figure.update_xaxes(title_text=f"bits agreeing (of {n})", range=[-0.5, n + 0.5], row=1, col=1)
    z = (detection.evidence or {}).get("z")
    z_threshold = threshold.get("z")
    if z is not None:
        top = max(6.0, abs(float(z)) * 1.1 if np.isfinite(z) else 6.0, (z_threshold or 0) * 1.1)
        grid = np.linspace(-top, top, 400)
        figure.add_trace(go.Scatter(x=grid, y=np.exp(-0.5 * grid**2) / math.sqrt(2 * math.pi), mode="lines",
                                    line_color="rgb(150, 150, 170)", name="null (standard normal)"), row=1, col=2)
        # The test is two-sided: |z| beyond the threshold on either side decides.
        for value, label, colour in ((z, "observed", marks[0][2]), (z_threshold, "threshold", "black"),
                                     (-z_threshold if z_threshold else None, "threshold", "black")):
            if value is not None and np.isfinite(value):
                figure.add_vline(x=value, line_color=colour, line_width=3,
                                 line_dash="solid" if label == "observed" else "dash",
                                 annotation_text=f"{label} {value:.1f}", row=1, col=2)
        figure.update_xaxes(title_text="z = sum of evidence / its norm", row=1, col=2)
        figure.update_yaxes(title_text="density", row=1, col=2)
    figure.update_layout(height=340, margin={"l": 60, "r": 20, "t": 40, "b": 50}, showlegend=False)
    return figure


def _sections_figure(detection, facts):
    """Per-section agreement: the share of each angular section's slot evidence that agrees with
    the bits (1: all of it, 0: none either way, -1: all against), with its vertex counts."""
    import plotly.graph_objects as go

    sections = detection.sections or []
    if not sections or "agreement" not in sections[0]:
        return None
    index = [s.get("section", i) for i, s in enumerate(sections)]
    agreement = np.array([s.get("agreement", 0.0) for s in sections], dtype=float)
    read = np.array([s.get("read", 0) for s in sections])
    colour = np.where(read == 0, "rgb(170, 170, 170)", np.where(agreement > 0, "rgb(40, 160, 70)", "rgb(210, 50, 40)"))
    hover = [f"section {s.get('section', i)}: agreement {s.get('agreement', 0.0):.2f}<br>{s.get('vertices', 0)} vertices, "
             f"{s.get('read', 0)} read, {s.get('tampered', 0)} tampered" for i, s in enumerate(sections)]
    figure = go.Figure(go.Bar(x=index, y=agreement, marker_color=colour.tolist(), hovertext=hover, hoverinfo="text"))
    figure.update_layout(height=300, margin={"l": 60, "r": 20, "t": 30, "b": 50},
                         title={"text": "agreement per angular section (grey: nothing read)", "font": {"size": 14}},
                         xaxis_title="section", yaxis={"title": "agreement", "range": [-1.05, 1.05]})
    return figure


def _residuals_figure(detection, facts):
    """Residuals after registration: how far the registered suspect lies from the surface the
    watermark predicts, along each original vertex's ray, with the tamper tolerance marked."""
    import plotly.graph_objects as go

    deviation = getattr(detection, "vertex_deviation", None)
    if deviation is None or facts["blind"]:
        return None
    deviation = np.asarray(deviation, dtype=float)
    finite = deviation[np.isfinite(deviation)]
    gone = int(np.isposinf(deviation).sum())
    unreadable = int(np.isnan(deviation).sum())
    floor = 1e-9
    values = np.log10(np.maximum(finite, floor))
    counts, edges = np.histogram(values, bins=60) if len(values) else (np.zeros(0), np.zeros(1))
    centres = (edges[:-1] + edges[1:]) / 2  # binned here: the page carries 60 bars, not a value per vertex
    figure = go.Figure(go.Bar(x=centres, y=counts, width=np.diff(edges), marker_color="rgb(100, 120, 170)",
                              hovertemplate="10^%{x:.2f}: %{y} vertices<extra></extra>"))
    tolerance = getattr(detection, "tolerance", None)
    if tolerance:
        figure.add_vline(x=math.log10(tolerance), line_color="black", line_dash="dash", line_width=3,
                         annotation_text=f"tolerance {tolerance:.1e}")
    reg = detection.registration or {}
    rms = f"registration RMS {reg['rms']:.2e}, " if reg.get("rms") is not None else ""
    figure.update_layout(
        height=300, margin={"l": 60, "r": 20, "t": 30, "b": 50},
        title={"text": f"residuals after registration ({rms}{gone} vertices with no surface, {unreadable} unreadable)",
               "font": {"size": 14}},
        xaxis_title="log10(distance from the expected surface / bbox diagonal)", yaxis_title="vertices")
    return figure


# --------------------------------------------------------------------------- the page


_CSS = """
body { font-family: system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif; margin: 0 auto; max-width: 1200px;
       padding: 16px 24px; color: #222; }
h1 { font-size: 1.5em; margin: 0.2em 0; } h2 { font-size: 1.15em; margin: 1.4em 0 0.4em; }
.verdict { padding: 14px 18px; border-radius: 8px; margin: 10px 0; }
.verdict.yes { background: #e3f4e6; border: 2px solid #2a9d46; } .verdict.no { background: #fbe9e7; border: 2px solid #c7392b; }
.verdict .big { font-size: 1.6em; font-weight: 700; }
table { border-collapse: collapse; margin: 6px 0; } td, th { padding: 3px 10px; text-align: left; vertical-align: top; }
tr:nth-child(even) { background: #f5f5f7; } code { font-size: 0.85em; word-break: break-all; }
.legend span { display: inline-block; width: 14px; height: 14px; margin: 0 4px -2px 12px; border-radius: 3px; }
#still { display: none; } #still img { max-width: 100%; border: 1px solid #ddd; }
.note { color: #555; font-size: 0.9em; } tr.no td, tr.failed td { color: #a12; }
"""

_SCRIPT = """
(function () {
  function webgl() {
    try { var c = document.createElement('canvas');
          return !!(window.WebGLRenderingContext && (c.getContext('webgl') || c.getContext('experimental-webgl'))); }
    catch (e) { return false; }
  }
  var config = {displaylogo: false, responsive: true, showLink: false, showSendToCloud: false,
                showEditInChartStudio: false};
  var pending = [];
  var has3d = webgl();
  document.querySelectorAll('script[type="application/json"][data-figure]').forEach(function (node) {
    var name = node.getAttribute('data-figure');
    var target = document.getElementById(name);
    if (!target) return;
    if (name === 'view3d' && !has3d) return;
    var figure = JSON.parse(node.textContent);
    pending.push(Plotly.newPlot(target, figure.data, figure.layout, config));
  });
  var view = document.getElementById('view3d');
  if (!has3d || !view) {
    if (view) view.style.display = 'none';
    var still = document.getElementById('still');
    if (still) still.style.display = 'block';
  }
  document.body.setAttribute('data-view', has3d && view ? 'webgl' : 'still');
  Promise.all(pending).then(function () { document.body.setAttribute('data-ready', 'yes'); });
})();
"""


def _page(title, facts, figures, still, plotly_js):
    e = html.escape
    verdict_class = "yes" if facts["detected"] else "no"
    rows = [
        ("verdict", facts["verdict"]),
        ("polarity", facts["polarity"]),
        ("p(false positive)", f"{facts['p_value']} (accepted false-alarm rate {facts['false_alarm']:g})"),
        ("bits", facts["bits"]),
        ("correlation / bit error rate", f"{facts['correlation']} / {facts['ber']}"),
        ("message", facts["message"]),
        ("message verification", facts["message_check"]),
        ("scheme", facts["scheme"]),
        ("key fingerprint", f"{facts['key_fingerprint']} (the record's: {facts['record_key_fingerprint']})"),
        ("tampered", facts["tampered"]),
        ("readable", facts["readable"]),
        ("registration", facts["registration"]),
        ("suspect", facts["suspect_name"]),
        ("original", facts["original_name"]),
        ("record", f"{facts['record_source']} (made {facts['record_created']})"),
    ]
    hashes = [(name, value) for name, value in facts["hashes"].items()]
    versions = ", ".join(f"{name} {value}" for name, value in facts["versions"].items())
    table = "".join(f"<tr><th>{e(k)}</th><td>{e(str(v))}</td></tr>" for k, v in rows)
    hash_table = "".join(f"<tr><th>{e(k)}</th><td><code>{e(v)}</code></td></tr>" for k, v in hashes)
    warnings = "".join(f"<li>{e(w)}</li>" for w in facts["warnings"])
    colours = _tamper_colourscale()
    legend = (f'<span style="background:{colours[2][1]}"></span>as expected'
              f'<span style="background:{colours[3][1]}"></span>partly changed'
              f'<span style="background:{colours[4][1]}"></span>changed or gone'
              f'<span style="background:{colours[0][1]}"></span>unreadable'
              f'<span style="background:{SUSPECT_COLOUR}"></span>registered suspect')
    blocks = [f"<h1>{e(title)}</h1>",
              f'<div class="verdict {verdict_class}"><div class="big" id="verdict">{e(facts["verdict"])}</div>'
              f'<div id="plain">{e(facts["plain"])}</div></div>']
    if warnings:
        blocks.append(f"<ul class=\"note\">{warnings}</ul>")
    blocks.append(f"<table>{table}</table>")
    if "view3d" in figures or still is not None:
        if facts["blind"]:
            blocks.append("<h2>The suspect</h2><p class=\"note\">Tamper localisation and registration are not "
                          "available for a blind scheme: this is the suspect as read.</p>")
        else:
            blocks.append(f"<h2>Where the copy matches</h2><p class=\"legend note\">{legend}. Drag to rotate, scroll "
                          "to zoom; the buttons show the original, the suspect or both. Large meshes are drawn "
                          "simplified; the analysis used every vertex.</p>")
        if "view3d" in figures:
            blocks.append('<div id="view3d" style="height:640px"></div>')
        if still is not None:
            data = "data:image/png;base64," + __import__("base64").b64encode(still).decode("ascii")
            blocks.append(f'<div id="still"><p class="note">This browser has no WebGL: a still picture instead.</p>'
                          f'<img alt="the original coloured by the tamper map" src="{data}"></div>'
                          f"<noscript><img alt=\"the original coloured by the tamper map\" src=\"{data}\"></noscript>")
    titles = {"bits": "Evidence per bit", "null": "How unlikely this is without the watermark",
              "sections": "Agreement per section", "residuals": "Residuals after registration"}
    for name, heading in titles.items():
        if name in figures:
            blocks.append(f'<h2>{heading}</h2><div id="{name}"></div>')
    blocks.append(f"<h2>Hashes (SHA-256)</h2><table>{hash_table}</table>")
    blocks.append(f"<p class=\"note\">Made {e(facts['created'])} with {e(versions)}. The key itself is in no part "
                  "of this page; the fingerprint tells keys apart without revealing them.</p>")
    data = "".join(f'<script type="application/json" data-figure="{name}">{_json_for_html(figure.to_json())}</script>'
                   for name, figure in figures.items())
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{e(title)}</title><style>{_CSS}</style>"
            f"<script>{_script_for_html(plotly_js)}</script></head><body>"
            + "".join(blocks) + data + f"<script>{_SCRIPT}</script></body></html>\n")


def _json_for_html(text):
    """JSON that cannot close the script element holding it."""
    return text.replace("</", "<\\/").replace("<!--", "<\\!--")


def _script_for_html(text):
    return text.replace("</script", "<\\/script")


# --------------------------------------------------------------------------- facts


def _hashes(detection):
    from .record import mesh_hash

    out = {}
    for role, mesh in (("original", detection.original), ("suspect", detection.suspect)):
        if mesh is None or (role == "original" and getattr(detection, "blind", False)):
            continue
        source = getattr(mesh, "source", None)
        if source is not None:
            out[f"{role} file ({source.path.name})"] = _file_hash(source.path)
        out[f"{role} geometry"] = mesh_hash(mesh.vertices, mesh.faces)
    record = getattr(detection, "record", None)
    where = getattr(detection, "record_source", None)
    if where and Path(where).is_file():
        out[f"record file ({Path(where).name})"] = _file_hash(where)
    elif record:
        out["record (canonical JSON)"] = hashlib.sha256(json.dumps(record, sort_keys=True,
                                                                   separators=(",", ":")).encode()).hexdigest()
    return out


def _file_hash(path):
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    except OSError as error:
        return f"unreadable ({error.strerror or error})"
    return digest.hexdigest()


def _versions():
    import importlib.metadata

    versions = {"meshmark": __version__, "python": platform.python_version()}
    for name in ("numpy", "scipy", "trimesh", "embreex", "plotly"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return versions


def _name(mesh):
    if mesh is None:
        return "none"
    source = getattr(mesh, "source", None)
    return str(source.path) if source is not None else f"{getattr(mesh, 'name', 'mesh')} (in memory)"


def _vector(values):
    return "(" + ", ".join(f"{float(v):.3g}" for v in (values or [0, 0, 0])) + ")"


def _now():
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _relative(target, folder):
    import os

    try:
        return Path(os.path.relpath(target, folder)).as_posix()
    except ValueError:  # another drive on Windows
        return Path(target).resolve().as_uri()


def _same(a, b):
    try:
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, RuntimeError):  # RuntimeError: a symbolic link loop
        return False
