"""Markdown summaries of a grid's rows: ``summary.md`` and ``calibration.md``, and the helpers
every report shares (grouping rows, means that skip NaN, number formatting, Markdown tables).
"""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from .. import api, statistics
from .grids import setting_name

FALSE_ALARM = api.DEFAULT_FALSE_ALARM
PAPER_THRESHOLD = 0.5  # the paper's correlation threshold ThrD


def finite_mean(values):
    """Mean of the values that are not None or NaN; NaN when there are none."""
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(values)) if values else math.nan


def fmt(value, spec=".3f"):
    """``value`` formatted with ``spec``; a dash for None or NaN."""
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def setting_of(row):
    return row["scheme"], row["mode"], row["strength"]


def column_name(mesh, bits):
    return f"{mesh} ({bits} b)"


def markdown_table(headers, body):
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return "\n".join(lines)


def group(rows, *columns):
    groups = defaultdict(list)
    for row in rows:
        groups[tuple(row[c] for c in columns)].append(row)
    return groups


def ordered(values):
    """Distinct values in order of first appearance."""
    return list(dict.fromkeys(values))


def slug(text):
    """A file name from a label: "noise (% of mean distance)" -> "noise_of_mean_distance"."""
    words = "".join(c if c.isalnum() else " " for c in text.lower()).split()
    return "_".join(words)[:60]


def metric_tables(rows, metric, value_fmt=".3f"):
    """Mean ``metric`` of the watermarked trials per attack (rows) and mesh (columns), one
    table per setting, as Markdown."""
    marked = [r for r in rows if r["kind"] == "marked"]
    parts = []
    for setting, chunk in group(marked, "scheme", "mode", "strength").items():
        columns = ordered((r["mesh"], r["bits"]) for r in chunk)
        cells = group(chunk, "attack", "mesh", "bits")
        body = []
        for attack in ordered(r["attack"] for r in chunk):
            body.append([attack] + [_cell(cells.get((attack, *c), []), metric, value_fmt) for c in columns])
        table = markdown_table(["attack"] + [column_name(*c) for c in columns], body)
        parts.append(f"**{setting_name(setting)}**\n\n{table}")
    return "\n\n".join(parts)


def _cell(rows, metric, value_fmt):
    if not rows:
        return ""
    errors = [r for r in rows if r["error"]]
    if len(errors) == len(rows):
        return "error"
    values = [float(r[metric]) if metric == "detected" else r[metric] for r in rows if not r["error"]]
    return fmt(finite_mean(values), value_fmt)


def distortion_table(rows):
    """Achieved distortion and timing per setting and mesh (means over trials); "readable" is the
    share of vertices that gave evidence on the unattacked copy."""
    body = []
    marked = [r for r in rows if r["kind"] == "marked"]
    for key, chunk in group(marked, "scheme", "mode", "strength", "mesh", "bits").items():
        def mean(column, spec, chunk=chunk):
            return fmt(finite_mean(r[column] for r in chunk), spec)

        readable = fmt(finite_mean(r["readable_fraction"] for r in chunk if not r["spec"]), ".3f")
        body.append([setting_name(key[:3]), key[3], int(chunk[0]["vertices"]), key[4], mean("slots_per_bit", ".1f"),
                     mean("scale", ".3g"), mean("rms", ".2e"), mean("mrms", ".2e"), mean("hausdorff", ".2e"),
                     readable, mean("embed_seconds", ".1f"), mean("detect_seconds", ".1f")])
    return markdown_table(["setting", "mesh", "vertices", "bits", "slots/bit", "scale", "RMS", "MRMS", "Hausdorff",
                           "readable", "embed s", "detect s (mean)"], body)


def controls_table(rows):
    """Per setting, mesh and control: trials, detections, largest correlation, smallest p."""
    body = []
    controls = [r for r in rows if r["kind"] != "marked"]
    for key, chunk in group(controls, "scheme", "mode", "strength", "mesh", "bits", "kind", "attack").items():
        ok = [r for r in chunk if not r["error"]]
        body.append([setting_name(key[:3]), column_name(key[3], key[4]), key[5], key[6], len(chunk),
                     sum(bool(r["detected"]) for r in ok),
                     fmt(max((r["correlation"] for r in ok), default=math.nan)),
                     fmt(min((r["p_false_positive"] for r in ok), default=math.nan), ".2g")])
    return markdown_table(["setting", "mesh", "control", "attack", "trials", "detected", "max correlation", "min p"],
                          body)


def error_lines(rows):
    """One line per distinct failure, with the number of rows it cost."""
    failures = group([r for r in rows if r["error"]], "mesh", "scheme", "mode", "strength", "error")
    return [f"- {key[0]} {setting_name(key[1:4])}: {len(chunk)} rows: {key[4]}" for key, chunk in failures.items()]


def summary_markdown(grid, rows):
    """``summary.md``: distortion, mean BER, correlation and detection rate, controls, errors."""
    parts = [f"# Benchmark grid `{grid.name}`", grid.description,
             (f"{len(rows)} rows; {grid.trials} trial(s); detection at false-alarm rate {FALSE_ALARM:g}. "
             "Means over trials of the watermarked copies; columns are mesh (payload bits)."),
             "## Distortion of the embedding (fractions of the bbox diagonal)", distortion_table(rows),
             "## Mean bit error rate", metric_tables(rows, "ber"),
             "## Mean correlation", metric_tables(rows, "correlation"),
             "## Detection rate", metric_tables(rows, "detected", ".2f"),
             "## Controls (must not be detected)", controls_table(rows)]
    versions = ordered(r["code"] for r in rows)
    if len(versions) > 1:
        parts.insert(3, f"**Warning**: these rows come from {len(versions)} versions of the code "
                        f"({', '.join(versions)}); delete the stale rows of results.csv to recompute them.")
    errors = error_lines(rows)
    if errors:
        parts += ["## Errors", "\n".join(errors)]
    return "\n\n".join(p for p in parts if p) + "\n"


def calibration_markdown(rows=(), *, seeds=5):
    """``calibration.md``: the paper's empirical threshold (1000 random sequences, 500 embedded)
    beside the exact binomial false-positive probability, and the null correlations measured on
    this grid's controls."""
    lines = ["# Threshold calibration", "",
             ("The paper draws 1000 random +-1 sequences of length 100, embeds 500 of them, and correlates "
             "each embedded sequence with every other one; all correlations stayed below 0.45, so it set "
             "the threshold to 0.5 (`meshmark.statistics.calibrate_threshold`). The exact probability that "
             "an unmarked mesh or a wrong key reaches a threshold is a binomial tail: each decoded bit "
             "matches by a fair coin (`meshmark.statistics.false_positive_probability`)."), ""]
    body = []
    for length in (16, 40, 64, 100):
        seen = [statistics.calibrate_threshold(length=length, seed=s) for s in range(seeds)]
        matching = math.ceil(length * (1 + PAPER_THRESHOLD) / 2)
        p = statistics.false_positive_probability(matching, length)
        pairs = 500 * 999
        # What the decision's bit test alone needs (two-sided, with the Bonferroni factor).
        needed = statistics.threshold(length, FALSE_ALARM)["min_matching_bits"]
        any_pair = -math.expm1(pairs * math.log1p(-p))  # 1 - (1 - p)^pairs without rounding to 1
        body.append([length, f"{min(seen):.3f} – {max(seen):.3f}", f"{p:.2e}", f"{any_pair:.3g}",
                     needed if needed <= length else "impossible",
                     f"{2 * needed / length - 1:.3f}" if needed <= length else "–"])
    lines.append(markdown_table(
        ["bits", f"largest random correlation ({seeds} seeds)", "P(correlation >= 0.5), exact",
         "P(any of 500 x 999 pairs >= 0.5), if independent", f"bits to match at false alarm {FALSE_ALARM:g}",
         "equivalent correlation"], body))
    lines += ["", ("Correlation of balanced +-1 sequences is 1 - 2 BER, so correlation >= 0.5 means at least 75 % "
              "of the bits match. The fourth column treats the 500 x 999 comparisons of the calibration as "
              "independent: it is the chance that the paper's procedure sees a correlation of 0.5 at all. The "
              "0.5 threshold is only as strict as the payload is long, which is why detection decides on the "
              "exact p-value at a chosen false-alarm rate instead (last two columns: the matching bits that "
              "rate asks for, and the correlation that equals).")]
    controls = [r for r in rows if r["kind"] != "marked" and not r["error"] and not math.isnan(r["correlation"])]
    if controls:
        body = []
        for (kind, bits), chunk in group(controls, "kind", "bits").items():
            values = np.array([r["correlation"] for r in chunk])
            body.append([kind, bits, len(values), f"{values.mean():.3f}", f"{values.std():.3f}", f"{values.max():.3f}",
                         f"{min(r['p_false_positive'] for r in chunk):.2g}", sum(bool(r["detected"]) for r in chunk)])
        lines += ["", "## Null trials measured in this grid", "",
                  markdown_table(["control", "bits", "trials", "mean correlation", "std", "max", "min p", "detected"], body)]
    return "\n".join(lines) + "\n"
