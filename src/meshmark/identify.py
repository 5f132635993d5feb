"""Which of my originals is this? Find a suspect's original in a catalogue, then prove it.

The catalogue (:class:`meshmark.catalogue.Catalogue`) ranks the originals by shape signature;
the full non-blind detector then runs on the best ``candidates`` of them, each with its record.
Every detection is a test at the false-alarm rate ``false_alarm / tried`` (Bonferroni, ``tried``
= the number of (original, record) pairs checked), and each p-value is reported multiplied by
``tried``, so the chance that any unmarked original is reported stays below ``false_alarm``
however many were tried. The answer is the original whose detection succeeds with the smallest
corrected p-value (a tie goes to the better signature rank); none when no detection succeeds.

Detections run in signature order and stop at the first success (a detection onto a wrong
original is the slow kind: its registration searches long for a fit that is not there). The
correction still counts every planned test: the chance that any of them succeeds falsely is at
most their number times ``false_alarm / tried``, whether or not the later ones ran.

Records are matched to candidates by content, not by name: a record names the SHA-256 of the
geometry it was made from, and the catalogue holds that hash of every original. ``record`` may
be a folder of records (every ``*.meshmark.json`` in it is read once), one record file, or
None (the record beside the suspect, if any; else the scheme's defaults). A candidate without
a record is not tried when records are given; with one record file only the original it names
is tried.

Many suspects (:func:`identify_files`) run in two batches on a :mod:`meshmark.batch` executor:
the suspects' descriptors, then every detection; the ranking happens in this process.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import batch
from .catalogue import Catalogue
from .errors import MeshmarkError, ParameterError, RecordError
from .keys import as_key
from .record import SUFFIX as RECORD_SUFFIX, record_path_for

__all__ = ["DEFAULT_CANDIDATES", "Identification", "RecordIndex", "identify", "identify_files"]

#: Detections run per suspect by default: in ``benchmarks/find_original.py retrieval`` (17
#: originals + 1,200 distractors, the issue's attacks, docs/catalogue.md) the true original was
#: within the first 1, 5, 10, 20 and 50 for 94.7, 98.3, 98.3, 98.9 and 99.7 % of 357 attacked
#: copies: 10 finds no more than 5, 20 few more at four times the worst-case detections (the
#: search stops at the first success, so a found original costs the same).
DEFAULT_CANDIDATES = 5
DEFAULT_FALSE_ALARM = 1e-6


@dataclass
class Identification:
    """The outcome for one suspect.

    Attributes
    ----------
    suspect : str
    original : str or None
        The original whose detection succeeded (smallest corrected p-value), or None.
    candidates : list of dict
        Every candidate in signature order: ``path``, ``rank``, ``signature_distance``, and,
        where a detection ran, ``record_path``, ``detected`` and ``p_false_positive``
        (corrected); else ``skipped`` (why) or ``error``.
    tried : int
        Detections planned (the Bonferroni factor): candidates with a record, or all of them
        when no records are given.
    ran : int
        Detections run (those after the first success are not).
    detection : dict or None
        The detection report (as ``meshmark detect --json``) of the original found, else of the
        candidate with the smallest p-value; None when no detection ran.
    false_alarm : float
    timing : dict
        ``signature`` (the suspect's descriptor and the query) and ``detection`` seconds.
    """

    suspect: str
    original: str | None
    candidates: list
    tried: int
    detection: dict | None
    false_alarm: float
    timing: dict = field(default_factory=dict)
    ran: int = 0

    @property
    def detected(self) -> bool:
        return self.original is not None

    @property
    def p_false_positive(self) -> float:
        """Corrected p-value of the answer (of the best candidate when none succeeded)."""
        return 1.0 if self.detection is None else self.detection["p_false_positive"]

    def to_dict(self) -> dict:
        """The usual detection fields (those of :attr:`detection`, its p-value corrected) plus
        ``original``, ``candidates``, ``tried`` and ``p_false_positive_uncorrected``."""
        out = dict(self.detection) if self.detection is not None else {
            "detected": False, "p_false_positive": 1.0, "polarity": None, "correlation": None, "ber": None,
            "message": None}
        out.update(input=self.suspect, original=self.original, detected=self.detected, candidates=self.candidates,
                   tried=self.tried, ran=self.ran)
        out.setdefault("p_false_positive_uncorrected", out.get("p_false_positive"))
        out["threshold"] = {**(out.get("threshold") or {}), "false_alarm": self.false_alarm,
                            "false_alarm_per_candidate": self.false_alarm / max(self.tried, 1)}
        timing = dict(out.get("timing") or {})
        timing.update({f"identify_{k}": v for k, v in self.timing.items()})
        out["timing"] = timing
        return out


class RecordIndex:
    """Records by the geometry hash of their original: a folder of ``*.meshmark.json``, one
    record file, or None (no records: every candidate is tried with the record beside the
    suspect, if any, else the scheme's defaults)."""

    def __init__(self, record=None):
        self.source = None if record is None else Path(record)
        self.given = record is not None
        self.by_hash: dict[str, list[str]] = {}
        if self.source is None:
            return
        if self.source.is_dir():
            files = sorted(p for p in self.source.iterdir() if p.name.endswith(RECORD_SUFFIX) and not p.name.startswith("."))
        elif self.source.is_file():
            files = [self.source]
        else:
            raise RecordError(f"{self.source}: no such record file or folder")
        for path in files:
            original = _original_hash(path)
            if original is None:
                if self.source.is_file():
                    raise RecordError(f"{path}: not a meshmark record")
                continue  # another JSON file in the folder: not ours to judge
            self.by_hash.setdefault(original, []).append(str(path))

    @classmethod
    def beside(cls, suspect):
        """The record beside a suspect file, if there is one (as a one-record index)."""
        path = record_path_for(suspect)
        return cls(path) if path.is_file() else cls(None)

    def records_for(self, entry):
        """``(record paths, why none)`` for a catalogue entry."""
        if not self.given:
            return [None], None
        found = self.by_hash.get(entry.mesh_sha256, [])
        if found:
            return found, None
        where = "record" if self.source.is_file() else f"record in {self.source}"
        return [], (f"the {where} names another original" if self.source.is_file() else f"no {where} names this original")


def _original_hash(path):
    try:
        record = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("format") != "meshmark-record":
        return None
    original = record.get("original")
    return original.get("sha256") if isinstance(original, dict) else None


@dataclass(frozen=True)
class DescribeJob:
    """Compute one suspect's descriptor (a job for a :mod:`meshmark.batch` executor)."""

    suspect: str
    spec: dict


def describe_file(job: DescribeJob, *shared):
    """Run one :class:`DescribeJob`: ``{"input", "descriptor"}`` or a Failure."""
    from . import io, signature

    def work():
        mesh = io.load_mesh(job.suspect)
        if not len(mesh.faces):
            raise ParameterError(f"{job.suspect}: has no faces (a point cloud); a catalogue search needs a surface")
        spec = signature.SignatureSpec.from_dict(job.spec)
        return {"input": job.suspect, "descriptor": signature.describe_query(mesh.vertices, mesh.faces, spec)}

    return batch._guarded(job.suspect, work)


def _check(candidates, false_alarm):
    if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
        raise ParameterError(f"candidates must be a whole number of at least 1, got {candidates!r}")
    if isinstance(false_alarm, bool) or not isinstance(false_alarm, (int, float)) or not 0 < false_alarm < 1:
        raise ParameterError(f"false_alarm must be a number between 0 and 1, got {false_alarm!r}")


def _as_catalogue(catalogue):
    return catalogue if isinstance(catalogue, Catalogue) else Catalogue.load(catalogue)


def _plan(suspect, matches, records, settings, false_alarm):
    """The detections to run for one suspect: ``(candidates, jobs)``, every job a DetectJob
    at the corrected rate, each candidate's dict naming the jobs it got (by position)."""
    candidates, pairs = [], []
    for match in matches:
        info = match.to_dict()
        paths, why = records.records_for(match.entry)
        if why:
            info["skipped"] = why
        info["_tests"] = []
        for record in paths:
            info["_tests"].append(len(pairs))
            pairs.append((match, record))
        candidates.append(info)
    tried = len(pairs)
    per_test = false_alarm / max(tried, 1)
    jobs = [batch.DetectJob(Path(suspect), Path(match.path), None if record is None else Path(record),
                            settings={**settings, "false_alarm": per_test}) for match, record in pairs]
    return candidates, jobs


def _conclude(suspect, candidates, outcomes, false_alarm, timing):
    """An Identification from the planned candidates and their detections' outcomes (None for
    a detection not run because an earlier one succeeded)."""
    tried = len(outcomes)
    best, best_key, errors = None, None, []
    for info in candidates:
        for test in info.pop("_tests"):
            outcome = outcomes[test]
            if outcome is None:
                info.setdefault("skipped", "not run: a better-ranked candidate was detected")
                continue
            if isinstance(outcome, batch.Failure):
                info.setdefault("error", outcome.error)
                errors.append(outcome.error)
                continue
            info.pop("skipped", None)
            raw = float(outcome["p_false_positive"])
            corrected = min(1.0, raw * tried)
            result = dict(outcome, p_false_positive=corrected, p_false_positive_uncorrected=raw)
            if "detected" not in info or (result["detected"] and not info["detected"]) or corrected < info["p_false_positive"]:
                info.update(record_path=outcome.get("record_path"), detected=bool(result["detected"]),
                            p_false_positive=corrected)
            key = (not result["detected"], corrected, info["rank"])
            if best_key is None or key < best_key:
                best, best_key = result, key
    ran = sum(o is not None for o in outcomes)
    if ran and len(errors) == ran:
        raise MeshmarkError(f"{suspect}: no candidate could be checked ({errors[0]})")
    if not tried:
        reasons = sorted({info.get("skipped", "") for info in candidates} - {""})
        raise RecordError(f"{suspect}: no candidate could be checked: {'; '.join(reasons) or 'the catalogue is empty'}")
    original = best["original"] if best is not None and best["detected"] else None
    return Identification(str(suspect), original, candidates, tried, best, false_alarm, timing, ran)


def identify(suspect, catalogue, key, *, record=None, candidates=DEFAULT_CANDIDATES,
             false_alarm=DEFAULT_FALSE_ALARM, message=None, scheme=None, executor=None,
             all_candidates=False) -> Identification:
    """Find ``suspect``'s original in ``catalogue`` and prove it with the detector.

    Parameters
    ----------
    suspect : path
        The suspect mesh file.
    catalogue : Catalogue or path
        An index (:meth:`Catalogue.load` reads a path).
    key : str, bytes or Key
    record : path, optional
        A folder of records, one record, or None (the record beside the suspect, if any).
    candidates : int
        Originals to run the detector on, best signature first.
    false_alarm : float
        For the whole search: each of the ``tried`` detections runs at ``false_alarm / tried``.
    message, scheme
        As for :func:`meshmark.detect`.
    executor : meshmark.batch.Executor, optional
        Runs the detections, as many at a time as it has workers (default: one after the other
        in this process).
    all_candidates : bool
        Run every planned detection, not only up to the first success.

    Raises
    ------
    MeshmarkError
        The suspect cannot be read, or no candidate could be checked (every detection failed,
        or no candidate has a record).
    """
    _check(candidates, false_alarm)
    catalogue = _as_catalogue(catalogue)
    suspect = str(suspect)
    started = time.perf_counter()
    matches = catalogue.query(suspect, top=candidates)
    searched = time.perf_counter()
    records = RecordIndex(record) if record is not None else RecordIndex.beside(suspect)
    planned, jobs = _plan(suspect, matches, records, {"message": message, "scheme": scheme}, false_alarm)
    owned = executor is None
    executor = executor or batch.make_executor("serial")
    try:
        outcomes = _run_in_waves([jobs], as_key(key), executor, all_candidates, lambda stage, outcome: None)[0]
    finally:
        if owned:
            executor.close()
    timing = {"signature": searched - started, "detection": time.perf_counter() - searched}
    return _conclude(suspect, planned, outcomes, false_alarm, timing)


def identify_files(suspects, catalogue, key, *, record=None, candidates=DEFAULT_CANDIDATES,
                   false_alarm=DEFAULT_FALSE_ALARM, message=None, scheme=None, executor=None, progress=None,
                   all_candidates=False):
    """:func:`identify` for many suspect files: ``(identifications, failures)`` in input order.

    The descriptors of all suspects are computed in one batch on ``executor``, the catalogue is
    queried here, and the detections run in waves: each wave the next candidates of every
    suspect not yet found. A suspect that cannot be read, or none of whose candidates could be
    checked, is a :class:`meshmark.batch.Failure`. ``progress`` is called with ``(stage,
    outcome)`` as each job finishes.
    """
    _check(candidates, false_alarm)
    catalogue = _as_catalogue(catalogue)
    secret = as_key(key)
    owned = executor is None
    executor = executor or batch.make_executor("serial")
    report = progress or (lambda stage, outcome: None)
    try:
        started = time.perf_counter()
        jobs = [DescribeJob(str(s), catalogue.spec.to_dict()) for s in suspects]
        described = [None] * len(jobs)
        for index, outcome in executor.run(describe_file, jobs):
            described[index] = outcome
            report("signature", outcome)
        records = RecordIndex(record) if record is not None else None
        plans, detect_jobs = [], []
        for job, outcome in zip(jobs, described):
            if isinstance(outcome, batch.Failure):
                plans.append(outcome)
                continue
            matches = catalogue.query_descriptor(outcome["descriptor"], top=candidates)
            planned, mine = _plan(job.suspect, matches, records or RecordIndex.beside(job.suspect),
                                  {"message": message, "scheme": scheme}, false_alarm)
            plans.append((planned, len(detect_jobs)))
            detect_jobs.append(mine)
        searched = time.perf_counter()
        outcomes = _run_in_waves(detect_jobs, secret, executor, all_candidates, report)
        done = time.perf_counter()
    finally:
        if owned:
            executor.close()
    results, failures = [], []
    share = max(len(jobs), 1)
    for job, plan in zip(jobs, plans):
        if isinstance(plan, batch.Failure):
            failures.append(plan)
            continue
        planned, which = plan
        timing = {"signature": (searched - started) / share, "detection": (done - searched) / share}
        try:
            results.append(_conclude(job.suspect, planned, outcomes[which], false_alarm, timing))
        except MeshmarkError as error:
            failures.append(batch.Failure(job.suspect, " ".join(str(error).split())))
    return results, failures


def _run_in_waves(plans, key, executor, all_candidates, report):
    """Run every suspect's detections in order on ``executor``: each wave the next ones of the
    suspects not yet found (as many per suspect as leaves no worker idle). Returns, per
    suspect, the outcome of each planned detection (None where it was not run)."""
    outcomes = [[None] * len(jobs) for jobs in plans]
    position = [0] * len(plans)
    found = [False] * len(plans)
    while True:
        open_ = [s for s, jobs in enumerate(plans) if position[s] < len(jobs) and (all_candidates or not found[s])]
        if not open_:
            return outcomes
        width = max(1, executor.workers // len(open_)) if not all_candidates else len(max(plans, key=len))
        wave = []
        for s in open_:
            for k in range(position[s], min(position[s] + width, len(plans[s]))):
                wave.append((s, k))
            position[s] = min(position[s] + width, len(plans[s]))
        for index, outcome in executor.run(batch.detect_file, [plans[s][k] for s, k in wave], key):
            s, k = wave[index]
            outcomes[s][k] = outcome
            if isinstance(outcome, dict) and outcome.get("detected"):
                found[s] = True
            report("detect", outcome)


def tamper_jobs(identifications, tamper_dir=None, report_dir=None, force=False, *, settings=None):
    """Detections that write the tamper maps (``NAME.tamper.ply``) and HTML reports
    (``NAME.report.html``) of the suspects whose original was found, into these folders."""
    jobs = []
    for found in identifications:
        if found.original is None:
            continue
        name = os.path.basename(found.suspect)
        chosen = found.detection
        jobs.append(batch.DetectJob(
            Path(found.suspect), Path(found.original), None if chosen.get("record_path") is None else Path(chosen["record_path"]),
            tamper_map=None if tamper_dir is None else Path(tamper_dir) / f"{name}{batch.TAMPER_MAP_SUFFIX}",
            report=None if report_dir is None else Path(report_dir) / f"{name}{batch.REPORT_SUFFIX}",
            settings={**(settings or {}), "false_alarm": found.false_alarm / max(found.tried, 1)}, force=force))
    return jobs
