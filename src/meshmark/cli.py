"""The ``meshmark`` command line: a thin layer over the Python API.

Exit codes: 0 success (for ``detect``: watermark detected), 1 ``detect`` found no watermark,
2 any error (one line on stderr, no traceback; set MESHMARK_DEBUG=1 to see one).
"""
from __future__ import annotations

import functools
import importlib.util
import json
import os
import sys
import warnings

import click

from ._version import __version__

# OpenBLAS's idle threads spin for about 2^28 cycles after each call before they sleep; through
# a detection's many small least squares and ICP products that was 4-6 % of its CPU (perf, the
# 10^6 simplified copy), taken from its other thread. OpenBLAS reads this when numpy loads, which
# the command line does later; a value already set is kept. The same threads split the same work,
# so every result is the same.
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")

EXIT_NOT_DETECTED = 1
EXIT_ERROR = 2
EXIT_CLOSED_PIPE = 128 + 13  # as if ended by SIGPIPE, what a shell reports for "yes | head -1"


def _fail(message):
    click.echo(f"meshmark: error: {message}", err=True)
    sys.exit(EXIT_ERROR)


def friendly_errors(command):
    """Turn every error into one line on stderr and exit code 2."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        from .errors import MeshmarkError

        try:
            return command(*args, **kwargs)
        except (click.exceptions.Exit, click.ClickException, SystemExit, KeyboardInterrupt):
            raise
        except BrokenPipeError:  # before click's own handling, which would exit 1 ("not detected")
            _closed_pipe()
        except MeshmarkError as error:
            _fail(str(error))
        except Exception as error:  # an internal error still gets one line, not a traceback
            if os.environ.get("MESHMARK_DEBUG"):
                raise
            _fail(f"internal error: {error.__class__.__name__}: {error} (set MESHMARK_DEBUG=1 for details)")

    return wrapper


#: The environment variable a passphrase may come from (never seen in the process table).
KEY_VARIABLE = "MESHMARK_KEY"
#: The longest passphrase read from a file descriptor.
MAX_PASSPHRASE_BYTES = 4096


def _key(key, key_file):
    """The secret key from exactly one source: --key-file, --key-fd or --key; else the
    MESHMARK_KEY variable; else a prompt on a terminal (the passphrase is not echoed)."""
    from .keys import Key

    meta = click.get_current_context().meta
    fd = meta.get("meshmark.key_fd")
    if sum(given is not None for given in (key, key_file, fd)) > 1:
        raise click.UsageError("give one of --key, --key-file and --key-fd")
    if key_file is not None:
        return Key.from_file(key_file, insecure=meta.get("meshmark.insecure_key", False))
    if fd is not None:
        return Key.from_passphrase(_passphrase_from_fd(fd))
    if key is not None:
        return Key.from_passphrase(key)
    if os.environ.get(KEY_VARIABLE):
        return Key.from_passphrase(os.environ[KEY_VARIABLE])
    if _interactive():
        return Key.from_passphrase(click.prompt("passphrase", hide_input=True, err=True))
    raise click.UsageError(f"give the key: --key-file FILE, --key-fd N, the {KEY_VARIABLE} environment variable, or "
                           "--key PASSPHRASE (which every user of the machine can read in the process table)")


def _key_given(key, key_file):
    """Whether the command line or the environment names a key (for commands where it is optional)."""
    meta = click.get_current_context().meta
    return key is not None or key_file is not None or "meshmark.key_fd" in meta or bool(os.environ.get(KEY_VARIABLE))


def _interactive():
    return sys.stdin.isatty()


def _passphrase_from_fd(fd):
    """The first line read from file descriptor `fd` (like gpg's --passphrase-fd)."""
    from .errors import MeshmarkError

    chunks, size = [], 0
    try:
        while size <= MAX_PASSPHRASE_BYTES and b"\n" not in (chunks[-1] if chunks else b""):
            chunk = os.read(fd, 1024)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as error:
        raise MeshmarkError(f"--key-fd {fd}: cannot read the passphrase ({error.strerror or error})") from None
    data = b"".join(chunks)
    if size > MAX_PASSPHRASE_BYTES and b"\n" not in data[:MAX_PASSPHRASE_BYTES]:
        raise MeshmarkError(f"--key-fd {fd}: the passphrase is longer than {MAX_PASSPHRASE_BYTES} bytes")
    line = data.split(b"\n", 1)[0].rstrip(b"\r")
    try:
        return line.decode("utf-8")
    except UnicodeDecodeError:
        raise MeshmarkError(f"--key-fd {fd}: the passphrase is not UTF-8 text") from None


def _remember(name):
    """A click callback keeping an option's value for `_key` (the commands' signatures stay as they are)."""

    def callback(ctx, param, value):
        if value is not None and value is not False:
            ctx.meta[name] = value
        return value

    return callback


def key_options(command):
    command = click.option("--insecure-key", is_flag=True, expose_value=False, callback=_remember("meshmark.insecure_key"),
                           help="Use a key file others can read (refused by default, as ssh refuses such keys).")(command)
    command = click.option("--key-fd", type=click.IntRange(min=0), metavar="N", expose_value=False,
                           callback=_remember("meshmark.key_fd"),
                           help="Read the passphrase from file descriptor N (its first line).")(command)
    command = click.option("--key-file", type=click.Path(dir_okay=False),
                           help="Key file made by 'meshmark keygen' (private to you: mode 600).")(command)
    command = click.option("--key", help=f"Secret passphrase (others can see it in the process table: prefer "
                                         f"--key-file, --key-fd, {KEY_VARIABLE} or the prompt).")(command)
    return command


def _json_default(value):
    import numpy as np  # only reached for values a command computed, so numpy is loaded already

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot serialise {type(value).__name__}")


def _print_json(data):
    click.echo(json.dumps(data, indent=2, default=_json_default, allow_nan=True))


def _table(rows, headers):
    """A plain aligned table for people."""
    text = [[str(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in text)) if text else len(h) for i, h in enumerate(headers)]
    line = "  ".join(h.ljust(w) for h, w in zip(headers, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in text]
    return "\n".join(out)


def _stages(total, show):
    from tqdm import tqdm

    bar = tqdm(total=total, disable=not show, leave=False, file=sys.stderr, bar_format="{desc} {bar} {n_fmt}/{total_fmt} [{elapsed}]")

    def advance(stage):
        bar.set_description_str(stage)
        bar.update(1) if bar.n < total else None

    return bar, advance


class LazyCommand(click.Command):
    """A subcommand that ``meshmark --help`` lists by its help text alone: the group imports the
    real command (``load()``) only when it runs, so that an optional part with heavy imports
    costs the other commands nothing."""

    def __init__(self, name, load, help):
        super().__init__(name, help=help)
        self.load = load


class OneLineErrors(click.Group):
    """A command group whose usage errors are one line on stderr with exit code 2, like every
    other error, instead of click's usage block; a :class:`LazyCommand` is loaded when it runs."""

    def resolve_command(self, ctx, args):
        name, command, rest = super().resolve_command(ctx, args)
        if isinstance(command, LazyCommand):
            command = command.load()
        return name, command, rest

    def main(self, *args, **kwargs):
        kwargs["standalone_mode"] = False
        warnings.showwarning = _one_line_warning
        try:
            return super().main(*args, **kwargs)
        except BrokenPipeError:
            _closed_pipe()
        except click.exceptions.Exit as done:
            sys.exit(done.exit_code)
        except click.Abort:
            _fail("aborted")
        except click.ClickException as error:
            context = getattr(error, "ctx", None)
            where = f"{context.command_path}: " if context is not None else ""
            _fail(f"{where}{error.format_message()} (see --help)")


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings as one line on stderr, like errors (not Python's file, line and source)."""
    click.echo(f"meshmark: warning: {' '.join(str(message).split())}", err=True)


def _closed_pipe():
    """The reader went away (``meshmark demo | head -1``): stop quietly, as Unix tools do, with
    the exit status of a process ended by SIGPIPE; stdout goes to /dev/null so that Python's
    own flush at exit cannot complain again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    sys.exit(EXIT_CLOSED_PIPE)


@click.group(cls=OneLineErrors, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="meshmark")
def main():
    """Hide a keyed, invisible watermark in a 3D mesh, and prove later that a copy is yours."""


@main.command()
@click.argument("output", type=click.Path(dir_okay=False))
@click.option("--force", is_flag=True, help="Overwrite an existing key file.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output (the path and the fingerprint).")
@friendly_errors
def keygen(output, force, as_json):
    """Write a new random key to OUTPUT (keep it secret; it is readable only by you)."""
    from .keys import Key, write_key_file

    key = Key.generate()
    write_key_file(output, key, force=force)
    if as_json:
        _print_json({"output": output, "key_fingerprint": key.fingerprint()})
    else:
        click.echo(f"wrote key {output} (fingerprint {key.fingerprint()})")


@main.command()
@click.argument("path", metavar="FILE", type=click.Path())
@key_options
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@friendly_errors
def info(path, key, key_file, as_json):
    """Say what FILE is: a record, a mesh with its record beside it, a copies manifest, a key
    file or a catalogue index; its scheme, parameters, payload, key fingerprint and original,
    and, with --key or --key-file, whether its MAC verifies (for an index: its format version,
    originals, signature and size)."""
    from . import info as about

    secret = _key(key, key_file) if _key_given(key, key_file) else None
    facts = about.describe(path, secret)
    if as_json:
        _print_json(facts)
    else:
        rows = about.lines(facts)
        width = max(len(label) for label, _ in rows)
        click.echo("\n".join(f"{label.ljust(width)}  {text}" for label, text in rows))


def catalogue_options(command):
    """--jobs and --scheduler: how a catalogue (several inputs, a folder or a glob) runs."""
    command = click.option("--scheduler", metavar="ADDRESS",
                           help="Catalogues: run on the Dask cluster of this scheduler, e.g. tcp://host:8786 "
                                "(pip install 'meshmark[cluster]'; files at the same paths on every worker).")(command)
    command = click.option("--jobs", type=click.IntRange(min=1),
                           help="Catalogues: worker processes on this machine [default: all cores].")(command)
    return command


@main.command()
@click.argument("inputs", metavar="IN...", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", "--out-dir", "output", type=click.Path(),
              help="Watermarked mesh to write; for a catalogue, the folder to write into.")
@key_options
@click.option("--message", help="UTF-8 message to carry (up to 16 bytes); default: 64 key-derived bits.")
@click.option("--copies", "copies_file", type=click.Path(dir_okay=False),
              help="One copy per line of this file (each line the copy's message: a buyer, a licence), "
              "written into -o FOLDER as NAME.<id>.<ext> with a manifest NAME.copies.json for 'meshmark trace'.")
@click.option("--bits", type=int, default=64, show_default=True, help="Length of the key-derived payload.")
@click.option("--strength", type=float, help="Target RMS vertex displacement / bbox diagonal [default 1e-4].")
@click.option("--mrms", type=float, help="Distortion budget as the field measures it, MRMS surface distance / bbox "
              "diagonal (e.g. 1e-4): the strength is searched to spend it (a few embeddings).")
@click.option("--mode", type=click.Choice(["additive", "paper"]), help="bnbw: modulation rule [default additive].")
@click.option("--alpha", type=float, help="bnbw --mode paper: the paper's factor (0.03 if no --strength); cho2007: its strength factor.")
@click.option("--sections", type=int, help="bnbw: angular sections [default 50].")
@click.option("--level", type=int, help="bnbw: analysis level that carries the mark [default 3].")
@click.option("--order", type=int, help="bnbw: spline order [default 4].")
@click.option("--layout", type=click.Choice(["angle", "area"]),
              help="bnbw: sections of equal (theta, phi) range, or equal-area bands [default angle].")
@click.option("--param", "extra", multiple=True, metavar="NAME=VALUE",
              help="Any other scheme parameter, e.g. --param method=2 for cho2007 (repeatable).")
@click.option("--scheme", default="bnbw", show_default=True, help="bnbw (non-blind) or cho2007 (blind).")
@click.option("--record", "record_path", type=click.Path(dir_okay=False), help="Record path [default OUT.meshmark.json].")
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@click.option("--resume", is_flag=True, help="Catalogues: skip the outputs already complete and verified (their record's "
              "MAC, both hashes and the same settings), as after an interrupted run; make the others.")
@click.option("--allow-float32", is_flag=True, help="Allow STL/GLB output (float32 coordinates).")
@catalogue_options
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@friendly_errors
def embed(inputs, output, key, key_file, message, copies_file, bits, strength, mrms, mode, alpha, sections, level, order,
          layout, extra, scheme, record_path, force, resume, allow_float32, jobs, scheduler, as_json):
    """Watermark IN and write OUT plus its record OUT.meshmark.json.

    A catalogue (several files, folders, quoted glob patterns such as 'parts/**/*.obj') needs
    -o/--out-dir FOLDER: every mesh is written there under its own name with its record, on all
    cores or a Dask cluster; a bad file is reported at the end (exit 2) and the others go on.
    """
    from . import pool

    if copies_file is None:  # a catalogue's workers start importing now, beside this process's imports
        pool.start_early(inputs, folders=[output], jobs=jobs, scheduler=scheduler)
    from . import batch

    if mrms is not None and strength is not None:
        raise click.UsageError("give --strength or --mrms, not both (--mrms searches for the strength that spends "
                               "its budget)")
    secret = _key(key, key_file)
    given = {"strength": strength, "mrms": mrms, "mode": mode, "alpha": alpha, "sections": sections, "level": level,
             "order": order, "layout": layout}
    params = {name: value for name, value in given.items() if value is not None}
    params.update(_name_values(extra))
    if copies_file is not None:
        if message is not None or len(inputs) != 1 or output is None or record_path is not None:
            raise click.UsageError("--copies takes one IN and -o FOLDER, and no --message or --record "
                                   "(each line of the file is a copy's message)")
        _embed_copies(inputs[0], output, secret, copies_file, scheme, params, force, as_json)
        return
    if batch.is_catalogue(inputs, folders=[output]):
        settings = {"message": message, "bits": bits, "scheme": scheme, **params}
        _embed_catalogue(inputs, output, secret, settings, record_path, force, allow_float32, jobs, scheduler, as_json,
                         resume=resume)
        return
    if resume:
        raise click.UsageError("--resume is for catalogues (several inputs, a folder or a glob, and -o FOLDER)")
    if output is None:
        raise click.UsageError("Missing option '-o' / '--output'.")
    _embed_one(inputs[0], output, secret, message, bits, scheme, params, record_path, force, allow_float32, as_json)


def _embed_one(input_path, output, secret, message, bits, scheme, params, record_path, force, allow_float32, as_json):
    from . import api, io
    from .io.atomic import check_target
    from .record import record_path_for

    check_target(output, force=force, source=input_path)  # refuse an output before the work, not after it
    check_target(record_path or record_path_for(output), force=force, source=input_path)
    bar, advance = _stages(3, not as_json and sys.stderr.isatty())
    with bar:
        advance("load")
        mesh = io.load_mesh(input_path)
        advance("embed")
        result = api.embed(mesh, secret, message=message, bits=bits, scheme=scheme, **params)
        advance("save")
        written = result.save(output, force=force, allow_float32=allow_float32, record_path=record_path, last=True)
    if as_json:
        _print_json({"output": output, "record_path": str(written), **result.to_dict()})
        return
    d = result.distortion
    rows = [
        ("output", output),
        ("record", str(written)),
        ("payload", f"{result.record['payload']['bits']} bits ({result.record['payload']['kind']})"),
        ("slots per bit", f"{result.info['slots_per_bit']:.1f}"),
        ("RMS displacement", f"{d['rms']:.3e} of the bbox diagonal"),
        ("MRMS / Hausdorff", f"{d.get('mrms', float('nan')):.3e} / {d.get('hausdorff', float('nan')):.3e}"),
        ("time", f"{result.timing['total']:.2f} s"),
    ]
    click.echo(_table(rows, ["embedded", ""]))


def _embed_copies(input_path, out_dir, secret, copies_file, scheme, params, force, as_json):
    from tqdm import tqdm

    from .copies import issue_copies, read_messages

    messages = read_messages(copies_file)
    with tqdm(total=len(messages), desc="copies", unit="copy", disable=as_json or not sys.stderr.isatty(),
              leave=False, file=sys.stderr) as bar:
        manifest, path = issue_copies(input_path, messages, out_dir, secret, force=force, scheme=scheme,
                                      progress=lambda message: bar.update(1), **params)
    if as_json:
        _print_json({"manifest": str(path), "copies": manifest["copies"], "payload": manifest["record"]["payload"]})
        return
    payload = manifest["record"]["payload"]
    rows = [("manifest", str(path)), ("copies", len(manifest["copies"])),
            ("payload", f"{payload['bits']} bits: pilot {payload['pilot']}, message {payload['coded']}, "
                        f"fingerprint {payload['fingerprint']}"),
            ("first", manifest["copies"][0]["file"]), ("last", manifest["copies"][-1]["file"])]
    click.echo(_table(rows, ["copies", ""]))


def _embed_catalogue(inputs, out_dir, secret, settings, record_path, force, allow_float32, jobs, scheduler, as_json,
                     resume=False):
    from . import batch

    if out_dir is None:
        raise click.UsageError("several inputs, a folder or a glob need -o/--out-dir FOLDER, where the watermarked copies go")
    if record_path is not None:
        raise click.UsageError("--record names one file; in a catalogue each record is written beside its mesh")
    inputs = batch.expand_inputs(inputs)
    # Connect before planning, so that an unreachable cluster leaves no empty output folder.
    with _catalogue_executor(jobs, scheduler, len(inputs)) as executor:
        planned = batch.plan_embedding(inputs, out_dir, force=force, allow_float32=allow_float32, resume=resume,
                                       **settings)
        report = _run_catalogue(batch.embed_file, planned, secret, executor, "embed", as_json)
    if as_json:
        _print_json(report.to_dict())
    else:
        rows = [(r["input"], r["output"], f"{r['distortion']['rms']:.2e}",
                 f"{r['distortion'].get('hausdorff', float('nan')):.2e}", f"{r['timing']['total']:.2f}")
                for r in report.results]
        if rows:
            click.echo(_table(rows, ["input", "output", "RMS", "Hausdorff", "seconds"]))
        for result in report.results:
            for warning in result.get("warnings", []):
                click.echo(f"note: {warning}")
        resumed = sum(bool(r.get("resumed")) for r in report.results)
        skipped = f" ({resumed} already complete, kept)" if resumed else ""
        click.echo(f"watermarked {len(report.results)} of {report.total} files{skipped}{_catalogue_tail(report)}")
        _echo_failures(report)
    sys.exit(EXIT_ERROR if report.failures else 0)


def _catalogue_executor(jobs, scheduler, inputs):
    """The backend for a catalogue of ``inputs`` files: Dask, a process pool, or this process."""
    from . import batch

    if scheduler is not None and jobs is not None:
        raise click.UsageError("give --jobs or --scheduler, not both (the cluster's workers set the parallelism)")
    if scheduler is not None:
        return batch.make_executor("dask", address=scheduler)
    if min(jobs or batch.available_cores(), inputs) <= 1:
        return batch.make_executor("serial")  # one worker: spare the process start-up
    return batch.make_executor("processes", workers=jobs)


def _run_catalogue(function, planned, secret, executor, verb, as_json):
    """Run a planned catalogue with one progress bar on stderr; returns the batch report."""
    from tqdm import tqdm

    from . import batch

    failed = 0
    bar = tqdm(total=len(planned), desc=verb, unit="file", file=sys.stderr, leave=False,
               disable=as_json or not sys.stderr.isatty())

    def advance(outcome):
        nonlocal failed
        if isinstance(outcome, batch.Failure):
            failed += 1
            bar.set_postfix_str(f"{failed} failed")
        bar.update(1)

    with bar:
        return batch.run(function, planned, secret, executor, progress=advance)


def _catalogue_tail(report):
    workers = f", {report.workers} worker{'s' if report.workers != 1 else ''}" if report.backend != "serial" else ""
    failed = f"; {len(report.failures)} failed (listed on stderr)" if report.failures else ""
    return f" in {report.seconds:.1f} s ({report.backend}{workers}){failed}"


def _echo_failures(report):
    for failure in report.failures:
        click.echo(f"meshmark: error: {failure.error}", err=True)
        if failure.traceback:
            click.echo(failure.traceback, err=True)


@main.command()
@click.argument("suspects", metavar="SUSPECT...", nargs=-1, required=True, type=click.Path())
@click.option("--original", type=click.Path(),
              help="The owner's original mesh (not needed by blind schemes); for a catalogue, a mesh for all "
                   "suspects or a folder of originals matched by file name, else by stem.")
@key_options
@click.option("--record", "record_path", type=click.Path(),
              help="Record [default SUSPECT.meshmark.json if present]; for a catalogue, a file or a folder of "
                   "NAME.meshmark.json (suspect's or original's name).")
@click.option("--message", help="The message expected, if known.")
@click.option("--false-alarm", type=float, default=1e-6, show_default=True, help="Accepted false-positive probability.")
@click.option("--scheme", help="Scheme to look for when there is no record [default bnbw].")
@click.option("--tamper-map", type=click.Path(),
              help="Write a vertex-coloured PLY of tampered regions; for a catalogue, a folder for NAME.tamper.ply.")
@click.option("--report", "report_path", type=click.Path(),
              help="Write a self-contained HTML report (verdict, evidence, a 3D view) that opens offline; for a "
                   "catalogue, a folder for NAME.report.html and an index.html linking them.")
@click.option("--force", is_flag=True, help="Overwrite an existing tamper map or report.")
@click.option("--catalogue", "catalogue_path", type=click.Path(dir_okay=False),
              help="An index made by 'meshmark index': find each suspect's original in it by shape, detect against "
                   "the best --candidates (p-values corrected for the number tried).")
@click.option("--candidates", type=click.IntRange(min=1),
              help="With --catalogue: originals to run the detector on, best signature first [default 5].")
@catalogue_options
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@friendly_errors
def detect(suspects, original, key, key_file, record_path, message, false_alarm, scheme, tamper_map, report_path,
           force, catalogue_path, candidates, jobs, scheduler, as_json):
    """Tell whether SUSPECT carries the watermark KEY put in ORIGINAL (exit 0 yes, 1 no, 2 error).

    A catalogue (several suspects, folders, quoted glob patterns) is checked on all cores or a
    Dask cluster; exit 2 if any file failed (after all others ran), else 1 if any suspect was not
    detected, else 0.
    """
    from . import pool

    if catalogue_path is None:  # a catalogue's workers start importing now, beside this process's imports
        pool.start_early(suspects, folders=[original, record_path, tamper_map, report_path], jobs=jobs,
                         scheduler=scheduler)
    from . import batch

    secret = _key(key, key_file)
    if catalogue_path is not None or candidates is not None:
        from .cli_catalogue import detect_in_catalogue

        if catalogue_path is None:
            raise click.UsageError("--candidates goes with --catalogue")
        if original is not None:
            raise click.UsageError("give --catalogue or --original, not both")
        detect_in_catalogue(suspects, catalogue_path, secret, record_path, message, false_alarm, scheme, candidates,
                            tamper_map, report_path, force, jobs, scheduler, as_json)
        return
    if batch.is_catalogue(suspects, folders=[original, record_path, tamper_map, report_path]):
        settings = {"message": message, "false_alarm": false_alarm, "scheme": scheme}
        _detect_catalogue(suspects, original, secret, record_path, tamper_map, force, settings, jobs, scheduler,
                          as_json, report_dir=report_path)
        return
    _detect_one(suspects[0], original, secret, record_path, message, false_alarm, scheme, tamper_map, force, as_json,
                report_path=report_path)


def _detect_one(suspect, original, secret, record_path, message, false_alarm, scheme, tamper_map, force, as_json,
                report_path=None):
    from . import api
    from .io.atomic import check_target

    for path in (tamper_map, report_path):  # refuse an output before the work, not after it
        if path:
            check_target(path, force=force, source=suspect)
    bar, advance = _stages(4, not as_json and sys.stderr.isatty())
    with bar:
        report = api.detect(suspect, original, secret, record=record_path, message=message,
                            false_alarm=false_alarm, scheme=scheme, progress=advance)
        if tamper_map and not report.blind:
            advance("tamper map")
            report.write_tamper_map(tamper_map, force=force)
        if report_path:
            report.write_report(report_path, force=force)
    if as_json:
        _print_json(report.to_dict())
    else:
        r = report.registration
        rows = [
            ("verdict", "WATERMARK DETECTED" if report.detected else "not detected"),
            *([("polarity", "INVERTED (the key's pattern with its sign reversed; bits read with the sign undone)"
                if report.polarity == "inverted" else "normal")] if report.polarity else []),
            ("correlation", _maybe(report.correlation, ".3f")),
            ("bit error rate", _maybe(report.ber, ".3f")),
            ("p(false positive)", f"{_p_text(report.p_false_positive)} (threshold {false_alarm:g})"),
            ("message", _message_text(report)),
            ("tampered", BLIND_NOTE if report.blind else f"{100 * report.tampered_fraction:.1f} % of readable vertices"),
            ("registration", BLIND_NOTE if report.blind else
             f"rotation {r['rotation_degrees']:.2f} deg, scale {r['scale']:.4f}"),
        ]
        fits = report.evidence.get("smoothing_cancelled") or {}
        if fits:  # the suspect was smoothed: say how much of its change the original's smoothing explained
            rows.append(("smoothing taken out", ", ".join(f"{100 * share:.1f} % ({stage})" for stage, share in fits.items())))
        rows.append(("time", f"{report.timing['total']:.2f} s"))
        click.echo(_table(rows, ["detection", ""]))
        for warning in report.warnings:
            click.echo(f"note: {warning}")
        if tamper_map:
            click.echo(f"tamper map: {BLIND_NOTE}; none written" if report.blind else f"tamper map written to {tamper_map}")
        if report_path:
            click.echo(f"report written to {report_path}")
    sys.exit(0 if report.detected else EXIT_NOT_DETECTED)


BLIND_NOTE = "not available for a blind scheme"


def _p_text(p):
    from .statistics import format_p_value

    return format_p_value(p)


def _message_text(report):
    """How the detect table shows the payload's message and its verification."""
    if report.message_ok is None and report.message_verified is None and report.message is None:
        return "n/a (key payload)"
    text = repr(report.message) + " (its keyed tag checks)" if report.message is not None else "unread"
    if report.message_verified is not None:
        text += "; the expected message: " + ("verified" if report.message_verified else "NOT carried")
    return text


def _maybe(value, spec):
    return "n/a" if value is None else format(value, spec)


def _detect_catalogue(suspects, original, secret, record_path, tamper_dir, force, settings, jobs, scheduler, as_json,
                      report_dir=None):
    from . import batch

    suspects = batch.expand_inputs(suspects)
    index = None
    if report_dir is not None:
        from .io.atomic import check_target

        index = os.path.join(report_dir, batch.REPORT_INDEX)
        if os.path.isdir(report_dir):
            check_target(index, force=force)
    with _catalogue_executor(jobs, scheduler, len(suspects)) as executor:
        planned = batch.plan_detection(suspects, original, record=record_path, tamper_dir=tamper_dir, force=force,
                                       report_dir=report_dir, **settings)
        report = _run_catalogue(batch.detect_file, planned, secret, executor, "detect", as_json)
    if index is not None:
        from .report import write_index

        write_index(report.results, report.failures, index, force=force)
    detected = sum(bool(r["detected"]) for r in report.results)
    if as_json:
        out = report.to_dict()
        out["summary"].update(detected=detected, not_detected=len(report.results) - detected)
        _print_json(out)
    else:
        rows = [(r["input"], r["original"] or "-", "yes" if r["detected"] else "NO", _maybe(r["ber"], ".3f"),
                 _p_text(r["p_false_positive"]), repr(r["message"]) if r["message"] is not None else "-",
                 f"{100 * r['tampered_fraction']:.0f} %", f"{r['timing']['total']:.2f}")
                for r in report.results]
        if rows:
            click.echo(_table(rows, ["suspect", "original", "detected", "BER", "p(false pos.)", "message",
                                     "tampered", "seconds"]))
        for result in report.results:
            for warning in result["warnings"]:
                click.echo(f"note: {result['input']}: {warning}")
        click.echo(f"detected in {detected} of {report.total} suspects{_catalogue_tail(report)}")
        if index is not None:
            click.echo(f"reports: {index}")
        _echo_failures(report)
    if report.failures:
        sys.exit(EXIT_ERROR)
    sys.exit(0 if detected == len(report.results) else EXIT_NOT_DETECTED)


@main.command()
@click.argument("suspect", type=click.Path())
@click.option("--original", required=True, type=click.Path(), help="The owner's original mesh.")
@key_options
@click.option("--copies", "manifest", required=True, type=click.Path(dir_okay=False),
              help="The manifest NAME.copies.json that 'meshmark embed --copies' wrote.")
@click.option("--false-alarm", type=float, default=1e-6, show_default=True,
              help="Accepted chance of accusing any innocent copy (and of a false detection).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@friendly_errors
def trace(suspect, original, key, key_file, manifest, false_alarm, as_json):
    """Name the issued copies SUSPECT derives from, also when recipients mixed their copies.

    Every copy listed in the manifest is scored; each p-value is corrected for the number of
    copies, so no innocent copy is accused but at the false-alarm rate. Exit 0 when a copy is
    named, 1 when none is.
    """
    from .copies import trace as run_trace

    secret = _key(key, key_file)
    bar, advance = _stages(4, not as_json and sys.stderr.isatty())
    with bar:
        result = run_trace(suspect, original, secret, manifest, false_alarm=false_alarm, progress=advance)
    if as_json:
        _print_json(result.to_dict())
    else:
        rows = [("owner's mark", ("DETECTED" if result.detected else "not detected") + f", p {result.p_false_positive:.2e}"),
                ("copies checked", result.checked),
                ("message read", repr(result.message) if result.message is not None else "unread (mixed or damaged)")]
        rows += [("ACCUSED", f"{a['message']} (p {a['p_false_positive']:.2e})") for a in result.accused] or [("accused", "none")]
        click.echo(_table(rows, ["trace", ""]))
        for warning in result.warnings:
            click.echo(f"note: {warning}")
    sys.exit(0 if result.accused else EXIT_NOT_DETECTED)


@main.command()
@click.argument("input_path", metavar="IN", type=click.Path(dir_okay=False))
@click.option("-o", "--output", metavar="OUT", required=True, type=click.Path(dir_okay=False),
              help="The attacked mesh to write (its extension picks the format).")
@click.argument("spec", nargs=-1, required=True)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the attacks' random choices.")
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@click.option("--allow-float32", is_flag=True, help="Allow STL/GLB output (float32 coordinates).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output (the output, its size and the RMS change).")
@friendly_errors
def attack(input_path, output, spec, seed, force, allow_float32, as_json):
    """Attack IN and write it to -o OUT. SPEC is a chain such as 'simplify:0.5+noise:0.003' or
    'noise amplitude=0.003 relative_to=max'. Attacks: every registered one (an unknown name
    lists them), e.g. noise, smooth, simplify, crop, affine, bilateral, meshlab_twostep."""
    from . import attacks, io, metrics

    text = _spec_text(spec)
    steps = attacks.parse(text)
    mesh = io.load_mesh(input_path)
    vertices, faces = attacks.apply(steps, mesh.vertices, mesh.faces, seed=seed)
    io.write_mesh(output, vertices, faces, force=force, allow_float32=allow_float32)
    summary = {"output": output, "attack": text, "seed": seed, "vertices": int(len(vertices)), "faces": int(len(faces))}
    if len(vertices) == len(mesh.vertices):
        summary["rms"] = metrics.vertex_rmse(mesh.vertices, vertices)
    if as_json:
        _print_json(summary)
    else:
        click.echo(_table([(k, v) for k, v in summary.items()], ["attack", ""]))


def _name_values(pairs):
    """``["method=2", "exclude=0"]`` -> ``{"method": 2, "exclude": 0}`` (numbers parsed)."""
    out = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not name:
            raise click.UsageError(f"--param takes NAME=VALUE, got {pair!r}")
        value = text
        for convert in (int, float):
            try:
                value = convert(text)
                break
            except ValueError:
                pass
        out[name.strip()] = {"true": True, "false": False, "none": None}.get(str(value).lower(), value)
    return out


def _spec_text(spec):
    """Join CLI words into one attack spec: 'noise 0.003' -> 'noise:0.003',
    'noise amplitude=0.003 distribution=gaussian' -> 'noise:amplitude=0.003,distribution=gaussian'."""
    words = list(spec)
    if len(words) == 1:
        return words[0]
    head, rest = words[0], words[1:]
    return head + (":" if ":" not in head else ",") + ",".join(rest)


#: The demo attack whose detection ``meshmark demo --report`` draws.
DEMO_REPORTED = "crop 30%"


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--report", "report_path", type=click.Path(dir_okay=False),
              help=f"Also write the HTML report of the '{DEMO_REPORTED}' detection (its tamper map shows the cut).")
@click.option("--force", is_flag=True, help="Overwrite an existing report.")
@friendly_errors
def demo(as_json, seed, report_path, force):
    """Watermark a built-in mesh, attack it several ways, detect, and print a table."""
    if report_path:
        from .io.atomic import check_target

        check_target(report_path, force=force)  # before the work, not after it
    from . import attacks
    from .api import detect as run_detect
    from .api import embed as run_embed
    from .demo import DEMO_ATTACKS, demo_mesh
    from tqdm import tqdm

    vertices, faces = demo_mesh()
    key = "meshmark demo key"
    marked = run_embed((vertices, faces), key, message="meshmark")
    rows, results = [], []
    show = not as_json and sys.stderr.isatty()
    for label, spec in tqdm(DEMO_ATTACKS, desc="attack and detect", disable=not show, leave=False, file=sys.stderr):
        attacked = attacks.apply(spec, marked.vertices, faces, seed=seed) if spec else (marked.vertices, faces)
        report = run_detect(attacked, (vertices, faces), key, record=marked.record)
        if report_path and label == DEMO_REPORTED:
            report.write_report(report_path, force=force, title=f"meshmark demo: {label}")
        results.append({"attack": label, **{k: report.to_dict()[k] for k in ("detected", "correlation", "ber", "p_false_positive", "message", "message_ok", "tampered_fraction")}})
        rows.append((label, "yes" if report.detected else "NO", "n/a" if report.ber is None else f"{report.ber:.3f}",
                     _p_text(report.p_false_positive), repr(report.message) if report.message is not None else "-",
                     f"{100 * report.tampered_fraction:.0f} %", f"{report.timing['total']:.2f}"))
    wrong = run_detect((marked.vertices, faces), (vertices, faces), "somebody else's key", record=marked.record)
    rows.append(("(wrong key)", "yes" if wrong.detected else "no", "n/a" if wrong.ber is None else f"{wrong.ber:.3f}",
                 f"{wrong.p_false_positive:.1e}", "-", "-", f"{wrong.timing['total']:.2f}"))
    collusion = _demo_collusion(vertices, faces, key, seed)
    if as_json:
        _print_json({"distortion": marked.distortion, "results": results, "wrong_key_detected": wrong.detected,
                     "collusion": collusion})
        return
    d = marked.distortion
    click.echo(f"demo mesh: {len(vertices)} vertices, message 'meshmark' embedded at RMS "
               f"{d['rms']:.1e}, MRMS {d['mrms']:.1e}, Hausdorff {d['hausdorff']:.1e} of the bbox diagonal\n")
    click.echo(_table(rows, ["attack", "detected", "BER", "p(false pos.)", "message", "tampered", "seconds"]))
    accused = ", ".join(f"{a['message']} (p {a['p_false_positive']:.1e})" for a in collusion["accused"]) or "nobody"
    click.echo(f"\n{collusion['issued']} copies issued to {', '.join(collusion['recipients'])}; "
               f"{' and '.join(collusion['colluders'])} averaged theirs and added noise 0.3 %: "
               f"trace accuses {accused}")
    if report_path:
        click.echo(f"report of the '{DEMO_REPORTED}' detection written to {report_path}")



def _demo_collusion(vertices, faces, key, seed):
    """Issue four fingerprinted copies of the demo mesh, average two, trace the mix."""
    import tempfile
    from pathlib import Path

    from . import attacks, io
    from .copies import issue_copies, trace

    recipients = ["alice", "bob", "carol", "dave"]
    with tempfile.TemporaryDirectory(prefix="meshmark-demo-") as folder:
        folder = Path(folder)
        io.write_mesh(folder / "demo.ply", vertices, faces)
        manifest, path = issue_copies(folder / "demo.ply", recipients, folder, key, measure=False)
        copies = [io.load_mesh(folder / copy["file"]).vertices for copy in manifest["copies"][1:3]]
        mixed = attacks.apply("noise:0.003", (copies[0] + copies[1]) / 2, faces, seed=seed)
        result = trace(mixed, (vertices, faces), key, path)
    return {"issued": len(recipients), "recipients": recipients, "colluders": recipients[1:3],
            "accused": result.accused, "detected": result.detected}


def _bench_command():
    """``meshmark bench``, imported when it runs: it needs the bench extra (matplotlib)."""
    if importlib.util.find_spec("matplotlib") is None:
        _fail("bench needs matplotlib for its plots and renders: pip install 'meshmark[bench]'")
    from .bench.command import bench_command

    return bench_command


# The same help as meshmark.bench.command.bench_command's (tests/bench/test_command.py checks).
main.add_command(LazyCommand("bench", _bench_command, help="Run a benchmark grid (resumable: rows already in "
                             "OUT/results.csv are skipped) and write Markdown tables, plots and renders to OUT."))


def _index_command():
    """``meshmark index``, imported when it runs (``meshmark.cli_catalogue``)."""
    from .cli_catalogue import index_command

    return index_command


# The same help as meshmark.cli_catalogue.index_command's (tests/test_cli_catalogue.py checks).
main.add_command(LazyCommand("index", _index_command, help="Index original meshes by shape into a catalogue "
                             "file, for 'meshmark detect --catalogue'; re-running updates it."))
