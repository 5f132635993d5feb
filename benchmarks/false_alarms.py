"""False alarms: how often detection accuses an unwatermarked mesh or a wrong key.

Run: python benchmarks/false_alarms.py [--mesh-dir ../shared/meshes] [--keys 250] [--csv trials.csv]
     [--message-keys 100] [--wrong-messages 50] [--message-csv message_trials.csv]
     [--extra-attack LABEL SPEC ...]

For every shared mesh, every attack (none, noise 0.1 / 0.3 %, Laplacian smoothing x10,
simplification 50 %, cropping 30 %, an affine map alone and with 0.3 % noise; and any
``--extra-attack``, e.g. ``--extra-attack "two-step x1" meshlab_twostep:1``) and both states of the suspect (the owner's unmarked original,
attacked; and the owner's watermarked copy, attacked), the suspect is registered and resampled
once (the key-independent, slow part of detection), then decoded with ``--keys`` random keys that
are not the owner's (cheap). Every decode is one trial under the null hypothesis "this suspect
does not carry this key's mark". The statistics are exactly those of ``meshmark.detect``
(checked once per mesh against a full call): ``p_bits`` (exact two-sided binomial tail of the
matching bits), ``z`` and ``p_slots`` (two-sided Hoeffding bound of the slot correlation), their
Bonferroni combination ``p_false_positive``, and the Pearson correlation of the bits; a trial
whose evidence would be detected inverted counts as a false alarm like any other.

Prints Markdown tables: the null distributions, the empirical false-positive rate at several
thresholds beside the analytic probability, a breakdown per attack, the owner's own key for
contrast, and the paper's empirical threshold calibration beside the binomial tail.

Message payloads (``--message-keys``, ``--wrong-messages``; 0 skips them): the owner also embeds
a message copy at MRMS 1e-4 (a 4-byte message on meshes of 10,000 vertices and more, 2 bytes
below) and, where the mesh carries it, a fingerprinted per-copy payload (a 10-byte copy id,
``fingerprint=True``). The same suspects (unmarked original and each marked copy, every attack)
are resampled with that record's parameters and decoded as ``meshmark.detect`` does for a message
payload (pilot decision, soft Viterbi read of the coded channel, tag check):

- with ``--message-keys`` wrong keys each, and once with the owner's key on the unmarked original:
  a detection at 1e-6 is a false alarm, and any message whose tag checks is a wrong message
  reported as right;
- with the owner's key and ``--wrong-messages`` expected messages that are not the embedded one
  (near misses and random ones of the same length, other copy ids): ``message_verified`` or
  ``message_ok`` true would report a wrong message as right (the library's own check,
  ``api._verify_message``); for the fingerprinted payload the fingerprint test of every wrong
  message (the one ``detect --message`` falls back on when the message cannot be read) is
  counted too, readable or not.

The shortcut is checked against full ``meshmark.detect`` calls (an owner's wrong message and a
wrong key) once per mesh and payload.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats

import meshmark
from meshmark import api, attacks, decoding, io, payload, schemes, statistics
from meshmark.geometry import Welded
from meshmark.suspect import prepare_suspect
from meshmark.keys import Key

MESHES = ["bunny.obj", "horse.ply", "venus_head.ply", "dragon_10k.obj", "fandisk.obj", "spot.obj", "teapot.obj"]
SMALL = {"dragon_10k.obj", "fandisk.obj", "spot.obj", "teapot.obj"}  # 2.9k-10k vertices: 16-bit payload
ATTACKS = [
    ("none", ""),
    ("noise 0.1 %", "noise:0.001"),
    ("noise 0.3 %", "noise:0.003"),
    ("smoothing x10", "smooth:10"),
    ("simplify 50 %", "simplify:0.5"),
    ("crop 30 %", "crop:0.3"),
    # Affine maps (singular values in [0.7, 1.4], random axes), which the registration undoes
    # only when a similarity cannot explain them: the fit must add no false alarm.
    ("affine", "affine"),
    ("affine + noise 0.3 %", "affine+noise:0.003"),
]
THRESHOLDS = [1e-2, 1e-3, 1e-4, 1e-6]
OWNER = "false alarm benchmark owner"


def trial_key(*labels):
    """A random-looking key, reproducible from its labels (no PBKDF2: thousands are needed)."""
    return Key(hashlib.sha256("|".join(map(str, labels)).encode()).digest())


def evidence(scheme, layout, sample, key, n_bits, params):
    """The statistics ``meshmark.detect`` computes for one key on one resampled suspect.

    Returns
    -------
    dict
        ``matching`` bits, ``p_bits``, ``z``, ``p_slots``, ``p`` (Bonferroni) and ``correlation``.
    """
    expected = payload.key_bits(key, n_bits).bits
    extraction = scheme.decode(layout, sample, key, n_bits, params, expected_bits=expected)
    # The library's own decision (two-sided tests; the bits as decoded, sign not undone).
    decision = statistics.decide(extraction.bits, expected, extraction.terms, 1e-6, erased=extraction.scores == 0)
    return {
        "matching": int((extraction.bits == expected).sum()),
        "p_bits": decision.p_bits,
        "z": decision.z,
        "p_slots": decision.p_slots,
        "p": decision.p_value,
        "correlation": statistics.pearson(extraction.bits, expected),
        "inverted": decision.inverted,
    }


def run_mesh(path, n_keys, scheme, log, message_keys=0, wrong_messages=0, attack_list=ATTACKS):
    """All trials on one mesh: (null trials, owner's-key trials, message-payload trials)."""
    name = path.name
    original = io.load_mesh(path)
    n_bits = 16 if name in SMALL else 64
    marked = meshmark.embed(original, OWNER, bits=n_bits, measure=False)
    params = marked.record["params"]
    welded = Welded.of(original.vertices, original.faces)
    layout = scheme.layout(welded.vertices, welded.faces, params)
    owner = Key.from_passphrase(OWNER)
    copies = message_copies(original, log) if message_keys or wrong_messages else []
    null, own, message_trials = [], [], []
    for attack_name, spec in attack_list:
        for state, vertices in (("unmarked", original.vertices), ("marked", marked.vertices)):
            started = time.perf_counter()
            suspect, faces = attacks.apply(spec, vertices, original.faces, seed=1) if spec else (vertices, original.faces)
            moved, moved_faces, _, _ = prepare_suspect(suspect, faces, original.vertices, original.faces, welded)
            if state == "unmarked":
                for copy in copies:  # the unmarked suspect, read as each message copy's record says
                    message_trials += message_null(scheme, welded, copy, moved, moved_faces, (suspect, faces), original,
                                                   {"mesh": name, "attack": attack_name, "state": "unmarked"},
                                                   message_keys, wrong_messages, check=attack_name == "noise 0.1 %")
            if n_keys == 0:
                continue
            sample = scheme.resample(moved, moved_faces, layout, params)
            cell = {"mesh": name, "attack": attack_name, "state": state, "bits": n_bits}
            for i in range(n_keys):
                key = trial_key(name, attack_name, state, i)
                null.append({**cell, "key": i, **evidence(scheme, layout, sample, key, n_bits, params)})
            if state == "marked":
                own.append({**cell, **evidence(scheme, layout, sample, owner, n_bits, params)})
                if attack_name == "noise 0.1 %":  # the shortcut must agree with the public API
                    full = meshmark.detect((suspect, faces), original, OWNER, record=marked.record)
                    assert abs(full.evidence["z"] - own[-1]["z"]) < 1e-9 * max(1.0, abs(full.evidence["z"])), (full.evidence, own[-1])
            log(f"{name:16s} {attack_name:14s} {state:9s} {time.perf_counter() - started:6.1f} s")
        for copy in copies:  # each message copy, attacked, read with wrong keys and wrong messages
            started = time.perf_counter()
            suspect, faces = (attacks.apply(spec, copy["marked"].vertices, original.faces, seed=1) if spec
                              else (copy["marked"].vertices, original.faces))
            moved, moved_faces, _, _ = prepare_suspect(suspect, faces, original.vertices, original.faces, welded)
            message_trials += message_null(scheme, welded, copy, moved, moved_faces, (suspect, faces), original,
                                           {"mesh": name, "attack": attack_name, "state": "marked"},
                                           message_keys, wrong_messages, check=attack_name == "noise 0.1 %")
            log(f"{name:16s} {attack_name:14s} {copy['payload']:9s} {time.perf_counter() - started:6.1f} s")
    return null, own, message_trials


# --------------------------------------------------------------------------- message payloads

MESSAGE_FALSE_ALARM = 1e-6
OWNER_MESSAGE = {4: "ACME", 2: "AC"}  # the plain message copy's message, by its length in bytes
COPY_ID = "buyer-0042"  # the fingerprinted copy's id; wrong ones are other buyer-NNNN


def message_copies(original, log):
    """The owner's message copies of one mesh: the plain message (4 bytes on meshes of 10,000
    vertices and more, else 2), and the fingerprinted copy id where the mesh carries it."""
    n_bytes = 4 if len(original.vertices) >= 10_000 else 2
    wanted = [("message", dict(message=OWNER_MESSAGE[n_bytes])),
              ("copy", dict(message=COPY_ID, fingerprint=True, message_width=len(COPY_ID)))]
    made = []
    for name, settings in wanted:
        try:
            marked = meshmark.embed(original, OWNER, mrms=1e-4, **settings)
        except meshmark.ParameterError as error:
            log(f"{name} payload not embedded: {error}")
            continue
        made.append({"payload": name, "message": settings["message"], "marked": marked,
                     "channels": payload.channels_of(marked.record["payload"]), "params": marked.record["params"]})
    return made


def wrong_expected_messages(message, count, seed):
    """``count`` messages that are not ``message``: for a copy id other buyer-NNNN, else one
    character changed (near misses) and random letters and digits of the same length."""
    rng = np.random.default_rng(seed)
    if message.startswith("buyer-"):
        numbers = [n for n in rng.permutation(10_000)[: count + 1] if f"buyer-{n:04d}" != message][:count]
        return [f"buyer-{n:04d}" for n in numbers]
    alphabet = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"))
    out = []
    for position in range(len(message)):  # near misses first
        for step in (1, 2):
            changed = list(message)
            changed[position] = alphabet[(np.flatnonzero(alphabet == changed[position])[0] + step) % len(alphabet)]
            out.append("".join(changed))
    while len(out) < count:
        candidate = "".join(rng.choice(alphabet, len(message)))
        if candidate != message and candidate not in out:
            out.append(candidate)
    return out[:count]


def message_decision(scheme, layout, sample, key, channels, params):
    """What ``meshmark.detect`` decides and reads for a message payload: the pilot's decision,
    the message and whether its tag checks, and the extraction's scores."""
    extraction = scheme.decode(layout, sample, key, channels.total, params)
    pilot = payload.key_bits(key, channels.pilot).bits
    terms = decoding.evidence_terms(extraction.unit_evidence, extraction.bit_of_unit, pilot, channels.pilot_slice)
    decision = statistics.decide(extraction.bits[channels.pilot_slice], pilot, terms, MESSAGE_FALSE_ALARM,
                                 erased=extraction.scores[channels.pilot_slice] == 0)
    # As meshmark.detect does: the message read with the sign the pilot's evidence points to.
    scores = decoding.undo_polarity(extraction.scores, decision.direction)
    message, ok = payload.read_message(key, scores, channels)
    if ok:  # as meshmark.detect does: a checked keyed tag is evidence of its own
        decision = statistics.either(decision, 2.0 ** -payload.TAG_BITS, MESSAGE_FALSE_ALARM)
    return decision, message, ok, scores


def message_null(scheme, welded, copy, moved, moved_faces, suspect, original, cell, n_keys, n_messages, check):
    """The null trials of one suspect for one message copy's record: wrong keys (and, on the
    unmarked suspect, the owner's key), then the owner's key with wrong expected messages."""
    channels, params = copy["channels"], copy["params"]
    layout = scheme.layout(welded.vertices, welded.faces, params)
    sample = scheme.resample(moved, moved_faces, layout, params)
    cell = {**cell, "payload": copy["payload"], "bits": channels.total}
    trials = []
    keys = [("wrong key", i, trial_key("message", cell["mesh"], cell["attack"], cell["state"], copy["payload"], i))
            for i in range(n_keys)]
    if cell["state"] == "unmarked":
        keys.append(("owner key, unmarked", 0, Key.from_passphrase(OWNER)))
    for test, i, key in keys:
        decision, message, ok, _ = message_decision(scheme, layout, sample, key, channels, params)
        trials.append({**cell, "test": test, "key": i, "expected": "", "p": decision.p_value, "z": decision.z,
                       "detected": decision.detected, "message": message, "message_ok": ok, "verified": None,
                       "p_fingerprint": None})
    owner = Key.from_passphrase(OWNER)
    decision, message, ok, scores = message_decision(scheme, layout, sample, owner, channels, params)
    wrong = wrong_expected_messages(copy["message"], n_messages, seed=int.from_bytes(hashlib.sha256(repr(sorted(cell.items())).encode()).digest()[:4], "big"))
    for i, expected in enumerate(wrong):
        verified, message_ok, _ = api._verify_message(owner, expected, message, ok, scores, channels, MESSAGE_FALSE_ALARM)
        p_fingerprint = None
        if channels.fingerprint:  # the fallback test, whether or not the message was readable
            bits = payload.fingerprint_bits(owner, payload.message_bytes(expected), channels.fingerprint)
            p_fingerprint = statistics.sign_flip_bound(scores[channels.fingerprint_slice] * (bits * 2.0 - 1.0))[1]
        trials.append({**cell, "test": "wrong message", "key": i, "expected": expected, "p": decision.p_value,
                       "z": decision.z, "detected": decision.detected, "message": message, "message_ok": message_ok,
                       "verified": verified, "p_fingerprint": p_fingerprint})
    if check:  # the shortcut must agree with the public API
        full = meshmark.detect(suspect, original, OWNER, record=copy["marked"].record, message=wrong[0])
        assert (full.detected, full.message, full.message_verified) == (decision.detected, message, trials[-len(wrong)]["verified"]), (full, decision)
        assert abs(np.log(max(full.p_false_positive, 1e-300)) - np.log(max(decision.p_value, 1e-300))) < 1e-6
        first = keys[0][2]
        full = meshmark.detect(suspect, original, first, record=copy["marked"].record)
        assert (full.detected, full.message, full.message_ok) == (trials[0]["detected"], trials[0]["message"], trials[0]["message_ok"])
        assert abs(full.p_false_positive - trials[0]["p"]) <= 1e-9 * max(1.0, trials[0]["p"])
    return trials


def print_messages(trials, copies_seen):
    print("## Message payloads: false detections and wrong messages\n")
    total = len(trials)
    keyed = [t for t in trials if t["test"] != "wrong message"]
    wrong = [t for t in trials if t["test"] == "wrong message"]
    print(f"{total:,} trials: {len(keyed):,} decodes with a key that did not mark the suspect (wrong keys on "
          f"unmarked and marked copies, the owner's key on unmarked originals) and {len(wrong):,} wrong expected "
          f"messages checked with the owner's key. Payloads embedded: {copies_seen}.\n")
    print("| payload | test | state | trials | detected at 1e-6 | at 1e-3 | at 1e-2 | smallest p | "
          "message reported as right | fingerprint test of a wrong message at 1e-6 |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for kind in dict.fromkeys(t["payload"] for t in trials):
        for test in dict.fromkeys(t["test"] for t in trials):
            for state in ("unmarked", "marked"):
                chunk = [t for t in trials if t["payload"] == kind and t["test"] == test and t["state"] == state]
                if not chunk:
                    continue
                p = np.array([t["p"] for t in chunk])
                if test == "wrong message":  # the owner's own mark: detection is right, not a false alarm
                    detected = ["(owner's mark)"] * 3
                    smallest = "–"
                    right = sum(bool(t["message_ok"]) or t["verified"] is True for t in chunk)
                else:
                    detected = [str(int((p <= t).sum())) for t in (1e-6, 1e-3, 1e-2)]
                    smallest = fmt(p.min())
                    right = sum(bool(t["message_ok"]) for t in chunk)
                fingerprints = [t["p_fingerprint"] for t in chunk if t["p_fingerprint"] is not None]
                fp = str(sum(x <= MESSAGE_FALSE_ALARM for x in fingerprints)) if fingerprints else "–"
                print(f"| {kind} | {test} | {state} | {len(chunk):,} | {' | '.join(detected)} | {smallest} | {right} | {fp} |")
    false_detections = sum(t["p"] <= MESSAGE_FALSE_ALARM for t in keyed)
    reported = sum(bool(t["message_ok"]) for t in keyed) + sum(bool(t["message_ok"]) or t["verified"] is True for t in wrong)
    expected_1e2 = 1e-2 * len(keyed)
    print(f"\nFalse detections at 1e-6: {false_detections} of {len(keyed):,} "
          f"(95 % upper bound of the rate {upper_95(false_detections, len(keyed)):.1e}); at 1e-2: "
          f"{sum(t['p'] <= 1e-2 for t in keyed)} (at most {expected_1e2:.0f} expected from the bound). Wrong messages "
          f"reported as right: {reported} of {total:,}.\n")
    owner = [t for t in wrong if t["key"] == 0]
    print("The owner's key on its own copies (one row per mesh, payload, attack and state; the cell the wrong "
          "messages were checked on):\n")
    print("| mesh | payload | " + " | ".join(dict.fromkeys(t["attack"] for t in owner)) + " |")
    print("|---|---|" + "---:|" * len(dict.fromkeys(t["attack"] for t in owner)))
    for mesh in dict.fromkeys(t["mesh"] for t in owner):
        for kind in dict.fromkeys(t["payload"] for t in owner if t["mesh"] == mesh):
            cells = {t["attack"]: t for t in owner if t["mesh"] == mesh and t["payload"] == kind and t["state"] == "marked"}
            print(f"| {mesh} | {kind} | " + " | ".join(
                f"{fmt_p(c['p'])}{'' if c['detected'] else ' (missed)'}, "
                f"{'read' if c['message'] is not None else 'unread'}" for c in cells.values()) + " |")
    print()


# --------------------------------------------------------------------------- analysis


def exact_bits_rate(n_bits, threshold):
    """P(p_bits <= threshold) under the null: each bit a fair coin (exact, discrete; p_bits the
    two-sided tail)."""
    matching = np.arange(n_bits + 1)
    tail = np.minimum(1.0, 2.0 * stats.binom.sf(np.maximum(matching, n_bits - matching) - 1, n_bits, 0.5))
    return float(stats.binom.pmf(matching, n_bits, 0.5)[tail <= threshold].sum())


def gaussian_slots_rate(threshold):
    """P(p_slots <= threshold) if z were standard normal (its large-sample law under the null;
    p_slots = 2 exp(-z^2 / 2), two-sided)."""
    if threshold >= 2.0:
        return 1.0
    return float(2.0 * stats.norm.sf(np.sqrt(2.0 * np.log(2.0 / threshold))))


def upper_95(count, total):
    """One-sided 95 % Clopper-Pearson upper bound of a rate."""
    return 1.0 if count == total else float(stats.beta.ppf(0.95, count + 1, total - count))


def consistent(count, total, analytic):
    """Is ``count`` of ``total`` compatible with a rate of at most ``analytic`` (one-sided binomial
    test at the 1 % level)?"""
    return stats.binom.sf(count - 1, total, min(analytic, 1.0)) >= 0.01


def fmt(x, spec=".2e"):
    return "0" if x == 0 else format(x, spec)


def fmt_p(p):
    """A tiny probability; 0.0 means it underflowed double precision."""
    return "<1e-308" if p == 0 else format(p, ".0e")


def print_distributions(null):
    print("### Null distributions (unmarked meshes and wrong keys)\n")
    print("| payload | trials | z mean | z sd | z min | z 99.9 % | z max | correlation sd (1/sqrt(bits)) | "
          "correlation max | min p_bits | min p_slots | min p_false_positive |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n_bits in sorted({t["bits"] for t in null}, reverse=True):
        rows = [t for t in null if t["bits"] == n_bits]
        z = np.array([t["z"] for t in rows])
        c = np.array([t["correlation"] for t in rows])
        print(f"| {n_bits} bits | {len(rows):,} | {z.mean():+.3f} | {z.std():.3f} | {z.min():.2f} | {np.quantile(z, 0.999):.2f} | "
              f"{z.max():.2f} | {c.std():.3f} ({1 / np.sqrt(n_bits):.3f}) | {c.max():.3f} | "
              f"{fmt(min(t['p_bits'] for t in rows))} | {fmt(min(t['p_slots'] for t in rows))} | "
              f"{fmt(min(t['p'] for t in rows))} |")
    z = np.array([t["z"] for t in null])
    print(f"\nStandard normal for comparison: sd 1, 99.9 % quantile {stats.norm.ppf(0.999):.2f}, expected "
          f"maximum of {len(z):,} draws about {stats.norm.ppf(1 - 1 / len(z)):.2f}. Share of trials with z = 0 "
          f"exactly (an unmarked, unattacked copy gives no evidence at all): {np.mean(z == 0):.3f}.\n")


def print_rates(null):
    total = len(null)
    print("### Empirical false-positive rate beside the analytic probability\n")
    print("`p_false_positive <= t` is the verdict; its analytic bound is t (a valid p-value). The "
          "bit test alone has an exact (two-sided) binomial law; the slot test alone is bounded by t (two-sided Hoeffding) "
          "and is about the normal tail when z is near-Gaussian.\n")
    print("| threshold t | verdict: observed | rate | 95 % upper | analytic bound | "
          "p_bits <= t: observed | exact expected | p_slots <= t: observed | Gaussian expected | agree |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for t in THRESHOLDS:
        k = sum(x["p"] <= t for x in null)
        k_bits = sum(x["p_bits"] <= t for x in null)
        k_slots = sum(x["p_slots"] <= t for x in null)
        e_bits = sum(exact_bits_rate(x["bits"], t) for x in null)
        e_slots = total * gaussian_slots_rate(t)
        ok = consistent(k, total, t) and consistent(k_bits, total, e_bits / total) and consistent(k_slots, total, t)
        print(f"| {t:g} | {k} | {fmt(k / total)} | {fmt(upper_95(k, total))} | {t:g} | {k_bits} | "
              f"{e_bits:.1f} | {k_slots} | {e_slots:.2f} | {'yes' if ok else 'NO'} |")
    print()


def print_breakdown(null, key):
    print(f"### Per {key}\n")
    print(f"| {key} | trials | z sd | z max | correlation max | min p_false_positive | "
          "p <= 1e-2 | p <= 1e-3 | p <= 1e-6 |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for value in dict.fromkeys(t[key] for t in null):
        rows = [t for t in null if t[key] == value]
        z = np.array([t["z"] for t in rows])
        p = np.array([t["p"] for t in rows])
        print(f"| {value} | {len(rows):,} | {z.std():.3f} | {z.max():.2f} | {max(t['correlation'] for t in rows):.3f} | "
              f"{fmt(p.min())} | {(p <= 1e-2).sum()} | {(p <= 1e-3).sum()} | {(p <= 1e-6).sum()} |")
    print()


def print_owner(own):
    print("### For contrast: the owner's key on the owner's watermarked copy\n")
    attacks_seen = list(dict.fromkeys(t["attack"] for t in own))
    print("| mesh | " + " | ".join(attacks_seen) + " |")
    print("|---|" + "---:|" * len(attacks_seen))
    for mesh in dict.fromkeys(t["mesh"] for t in own):
        cells = {t["attack"]: t for t in own if t["mesh"] == mesh}
        print(f"| {mesh} | " + " | ".join(
            f"{fmt_p(cells[a]['p'])}{'' if cells[a]['p'] <= 1e-6 else ' (missed)'}" for a in attacks_seen) + " |")
    detected = sum(t["p"] <= 1e-6 for t in own)
    print(f"\np_false_positive of the owner's key (one attack seed); detected at 1e-6 in {detected} of {len(own)} cells.\n")


def print_calibration(seeds=5):
    """The paper's section 4: 1000 random +-1 sequences of length 100, 500 of them 'embedded';
    the largest correlation between an embedded sequence and any other, beside the binomial law."""
    length, sequences, embedded = 100, 1000, 500
    pairs = embedded * (sequences - 1)
    print("### The paper's threshold calibration beside the binomial tail\n")
    print(f"`statistics.calibrate_threshold()`: {sequences} random sequences of length {length}, "
          f"{embedded} embedded, {pairs:,} pairs of different sequences.\n")
    print("| seed | largest correlation | P(one pair >= it), binomial | expected pairs >= it |")
    print("|---:|---:|---:|---:|")
    for seed in range(seeds):
        top = statistics.calibrate_threshold(length, sequences, embedded, seed=seed)
        tail = pair_tail(top, length)
        print(f"| {seed} | {top:.3f} | {tail:.2e} | {pairs * tail:.2f} |")
    # The whole empirical law of the pair correlations beside the binomial one.
    rng = np.random.default_rng(0)
    pool = rng.choice([-1.0, 1.0], size=(sequences, length))
    centred = pool - pool.mean(axis=1, keepdims=True)
    centred /= np.linalg.norm(centred, axis=1, keepdims=True)
    chosen = rng.choice(sequences, size=embedded, replace=False)
    correlation = centred[chosen] @ centred.T
    correlation[np.arange(embedded), chosen] = np.nan
    values = correlation[np.isfinite(correlation)]
    print("\n| correlation c | share of pairs >= c (seed 0) | binomial P(2m/n - 1 >= c) |")
    print("|---:|---:|---:|")
    for c in (0.1, 0.2, 0.3, 0.4, 0.45, 0.5):
        print(f"| {c:.2f} | {np.mean(values >= c - 1e-12):.2e} | {pair_tail(c, length):.2e} |")
    print(f"\nThe paper's threshold 0.5 on 100 bits: binomial P = {pair_tail(0.5, length):.1e} per comparison. "
          "Bits needed by meshmark's bit test alone at a false-alarm rate of 1e-6: "
          + ", ".join(bit_threshold(n, 1e-6) for n in (16, 64, 100)) + ".\n")


def bit_threshold(n_bits, false_alarm):
    # The decision's bit test alone: 2 (Bonferroni) x its two-sided tail <= false_alarm.
    needed = statistics.threshold(n_bits, false_alarm)["min_matching_bits"]
    if needed > n_bits:
        return f"{n_bits} bits: out of reach (2^-{n_bits - 2} > {false_alarm:g}; the slot test decides)"
    return f"{n_bits} bits: {needed} matching (correlation {2 * needed / n_bits - 1:.3f})"


def pair_tail(correlation, length):
    """Binomial probability that two independent random +-1 sequences agree on enough bits to
    reach ``correlation`` (2 m / n - 1, the correlation without the mean correction)."""
    needed = int(np.ceil(length * (1.0 + correlation) / 2.0 - 1e-9))
    return float(stats.binom.sf(needed - 1, length, 0.5))


def main():
    default_dir = os.environ.get("MESHMARK_SHARED_MESHES", Path(__file__).resolve().parents[2] / "shared" / "meshes")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh-dir", default=str(default_dir))
    parser.add_argument("--keys", type=int, default=250, help="wrong keys per resampled suspect")
    parser.add_argument("--meshes", nargs="*", default=MESHES)
    parser.add_argument("--csv", help="also write every trial to this CSV file")
    parser.add_argument("--message-keys", type=int, default=100, help="wrong keys per suspect and message payload")
    parser.add_argument("--wrong-messages", type=int, default=50, help="wrong expected messages per suspect and payload")
    parser.add_argument("--message-csv", help="also write every message trial to this CSV file")
    parser.add_argument("--extra-attack", nargs=2, action="append", default=[], metavar=("LABEL", "SPEC"),
                        help="one more attack after the eight (e.g. 'two-step x1' meshlab_twostep:1); repeatable")
    args = parser.parse_args()
    attack_list = ATTACKS + [tuple(pair) for pair in args.extra_attack]
    scheme = schemes.get("bnbw")
    started = time.perf_counter()
    null, own, message_trials = [], [], []
    for name in args.meshes:
        path = Path(args.mesh_dir) / name
        if not path.is_file():
            print(f"skipping {path}: not found", file=sys.stderr)
            continue
        more_null, more_own, more_messages = run_mesh(path, args.keys, scheme, lambda line: print(line, file=sys.stderr),
                                                      args.message_keys, args.wrong_messages, attack_list)
        null += more_null
        own += more_own
        message_trials += more_messages
    elapsed = time.perf_counter() - started
    if message_trials:
        seen = sorted({(t["mesh"], t["payload"], t["bits"]) for t in message_trials})
        print_messages(message_trials, "; ".join(f"{m} {p} ({b} bits)" for m, p, b in seen))
        print(f"meshmark {meshmark.__version__}, additive mode at MRMS 1e-4; {platform.machine()}; "
              f"{elapsed / 60:.1f} min in all.\n")
        if args.message_csv:
            with open(args.message_csv, "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(message_trials[0]))
                writer.writeheader()
                writer.writerows(message_trials)
    if not null:
        return
    print(f"## False alarms: {len(null):,} trials on {len({t['mesh'] for t in null})} meshes x {len(attack_list)} "
          f"attacks x (unmarked, marked with another key) x {args.keys} keys\n")
    print(f"meshmark {meshmark.__version__}, additive mode, strength 1e-4, 50 sections, level 3; "
          f"64-bit payload, 16 bits on {', '.join(sorted(SMALL))}; {platform.machine()}; {elapsed / 60:.1f} min.\n")
    print_distributions(null)
    print_rates(null)
    print_breakdown(null, "attack")
    print_breakdown(null, "mesh")
    print_breakdown(null, "state")
    print_owner(own)
    print_calibration()
    if args.csv:
        with open(args.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(null[0]))
            writer.writeheader()
            writer.writerows(null)


if __name__ == "__main__":
    main()
