"""Many ``markeredit`` commands from one jobs file, run in parallel on this machine or a Dask cluster.

A jobs file holds one job per row: a ``track``, ``insert-ad`` or ``propagate`` run with its
video, output and options (``.csv`` with a header row, or ``.jsonl`` with one JSON object a
line; the columns are listed in ``COLUMNS``). Every row is checked before anything runs. Each
job then runs the command itself, ``markeredit.cli.main(argv)``, in a worker process, with its
output captured in a log of its own, so the command's checks, atomic outputs and one-line
errors apply unchanged; a failed job does not stop the others. A summary of every job is
written beside the jobs file, and a rerun skips the jobs it records as complete.

The row format, the engines and the reruns are documented in docs/cli.md (``markeredit batch``).
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import shlex
import signal
import subprocess
import sys
import time
import traceback
from argparse import Namespace
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator, Sequence
from urllib.parse import urlparse

from .options import cores

COMMANDS = ("track", "insert-ad", "propagate")
# Every column a row may have. ``marker``, ``ad`` and ``region`` take several values (``;``
# between them in CSV, a list in JSONL); ``args`` holds any other options of the command, as
# typed on a command line.
COLUMNS = ("command", "video", "output", "marker", "ad", "fit", "keyframe", "region", "method", "args", "corners",
           "fix")
ALWAYS = ("command", "video", "output")
REQUIRED = {"track": ("video", "output"), "insert-ad": ("video", "output", "ad"),
            "propagate": ("video", "output", "marker")}
MARKER_FROM = {"track": ("marker", "corners"), "insert-ad": ("marker", "corners")}   # one of these
LISTS = ("marker", "ad", "region", "corners", "fix")
LIST_SEPARATOR = ";"
OPTIONS = {"marker": "--marker", "ad": "--ad", "fit": "--fit", "keyframe": "--keyframe", "region": "--region",
           "method": "--method", "corners": "--corners", "fix": "--fix"}
SUFFIXES = (".csv", ".jsonl")
ENGINES = ("local", "dask")

SUMMARY_FIELDS = ("job", "command", "output", "status", "exit_code", "seconds", "log", "row_hash")
OK, FAILED, SKIPPED = "ok", "failed", "skipped"
WROTE_OUTPUTS = (0, 3)      # the commands' exit codes that leave outputs: success, a marker never found
HASH_CHARS = 16

# Thread pools of the libraries a job uses: one job per core must not start one pool thread per
# core each. Set before torch is imported (it reads them once); numpy's BLAS is already loaded
# by then, but a job's linear algebra is a few 3x3 and small least-squares problems.
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
# A job's process under the dask engine: a fresh interpreter running the command (see _run_child).
CHILD = "import sys; from markeredit.batch import _child; sys.exit(_child(sys.argv[1:]))"


class BatchError(ValueError):
    """A jobs file, or batch options, that cannot run; the message is one line naming the file
    and the row."""


@dataclass(frozen=True)
class Job:
    """One row of a jobs file, checked: the command line to run and what it reads and writes.

    ``argv`` keeps the paths as the row gives them: the job runs in the jobs file's folder
    (``cwd``), so paths inside ``args`` resolve as those of the columns do. ``inputs`` and
    ``outputs`` are resolved; an image sequence of ``--export`` is its %04d pattern."""

    row: int
    command: str
    output: str
    argv: tuple[str, ...]
    cwd: Path
    inputs: tuple[Path, ...]
    outputs: tuple[Path, ...]
    log: Path
    row_hash: str


@dataclass(frozen=True)
class BatchOptions:
    """How to run a batch. ``jobs``: jobs at once (local engine, and the workers of a dask
    LocalCluster); ``address``: a running Dask scheduler (``tcp://host:8786``), else the dask
    engine starts a LocalCluster; ``logs``: the folder of the job logs (default
    ``<jobs stem>.logs`` beside the jobs file); ``force``: rerun every job, replacing its
    outputs; ``quiet``: no progress bar."""

    jobs: int | None = None
    engine: str = "local"
    address: str | None = None
    logs: str | os.PathLike | None = None
    force: bool = False
    quiet: bool = False


@dataclass(frozen=True)
class JobResult:
    """One job's line of the summary. ``exit_code``: the command's (None when skipped, or when
    its worker process died); ``seconds``: its run time (None when skipped)."""

    row: int
    command: str
    output: str
    status: str
    exit_code: int | None
    seconds: float | None
    log: str
    row_hash: str


@dataclass(frozen=True)
class BatchResult:
    """What ``run_batch`` did: a result per job in row order (an interrupted batch leaves out
    the jobs it did not finish that no summary recorded before), and where the summary is.
    ``interrupted``: the signal (SIGINT, SIGTERM ...) that stopped the batch early, else 0."""

    results: tuple[JobResult, ...]
    summary: Path
    interrupted: int = 0

    @property
    def exit_code(self) -> int:
        """0 when every job is ok or skipped, 1 when any failed, 128 + the signal when stopped."""
        if self.interrupted:
            return 128 + self.interrupted
        return 1 if any(r.status == FAILED for r in self.results) else 0


# --------------------------------------------------------------------------- the jobs file

def _read_rows(path: Path) -> Iterator[tuple[int, dict]]:
    """(row, values) of every job in the file; a row is the line it starts on (the CSV
    header is row 1). Blank lines are skipped."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise BatchError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BatchError(f"{path}: cannot be read ({getattr(e, 'strerror', None) or e})") from None
    if path.suffix.lower() == ".jsonl":
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                values = json.loads(line)
            except json.JSONDecodeError as e:
                raise BatchError(f"{path}: row {n}: not JSON ({e.msg})") from None
            if not isinstance(values, dict):
                raise BatchError(f"{path}: row {n}: a job is a JSON object, not {type(values).__name__}")
            yield n, values
        return
    reader = csv.reader(io.StringIO(text))
    header = None
    while True:
        start = reader.line_num + 1
        try:
            cells = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            raise BatchError(f"{path}: row {start}: not CSV ({e})") from None
        if not any(c.strip() for c in cells):
            continue
        if header is None:
            header = [c.strip() for c in cells]
            _check_columns(path, start, header)
            for need in ALWAYS:
                if need not in header:
                    raise BatchError(f"{path}: row {start}: missing column {need!r} (every job needs "
                                     f"{', '.join(ALWAYS)})")
            continue
        if len(cells) > len(header):
            raise BatchError(f"{path}: row {start}: {len(cells)} cells but the header has {len(header)} columns")
        yield start, {k: v for k, v in zip(header, cells) if v.strip()}


def _check_columns(path: Path, row: int, names) -> None:
    unknown = [c for c in names if c not in COLUMNS]
    if unknown:
        raise BatchError(f"{path}: row {row}: unknown column {unknown[0]!r} (the columns are "
                         f"{', '.join(COLUMNS)})")


def _values(where: str, name: str, value) -> list[str]:
    """A column's values as strings: ``;``-separated text, or (JSONL) a list; a region may
    also be four whole numbers, and a list of those."""
    if (name == "region" and _box(value)) or (name == "corners" and _quad(value)):
        value = [value]
    if isinstance(value, str):
        items = value.split(LIST_SEPARATOR) if name in LISTS else [value]
    elif isinstance(value, int) and not isinstance(value, bool) and name == "keyframe":
        items = [str(value)]
    elif isinstance(value, list) and name in LISTS:
        items = value
    else:
        raise BatchError(f"{where}: {name} must be " + ("text or a list" if name in LISTS else "text")
                         + f", not {json.dumps(value)}")
    out = []
    for item in items:
        if name == "region" and _box(item):
            item = ",".join(map(str, item))
        elif name == "corners" and _quad(item):
            item = ",".join(str(v) for xy in item for v in xy)
        if not isinstance(item, str):
            raise BatchError(f"{where}: {name} must be text or a list of text, not {json.dumps(value)}")
        if item.strip():
            out.append(item.strip())
    return out


def _box(value) -> bool:
    """A region given as JSON numbers: [x, y, w, h]."""
    return isinstance(value, list) and len(value) == 4 and all(type(v) is int for v in value)


def _quad(value) -> bool:
    """Corners given as JSON numbers: [[x, y], [x, y], [x, y], [x, y]]."""
    return isinstance(value, list) and len(value) == 4 and all(
        isinstance(xy, list) and len(xy) == 2 and all(type(v) in (int, float) for v in xy) for xy in value)


def _args(where: str, value) -> list[str]:
    if isinstance(value, str):
        try:
            return shlex.split(value)
        except ValueError as e:
            raise BatchError(f"{where}: args: {e}") from None
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return list(value)
    raise BatchError(f"{where}: args must be text or a list of text, not {json.dumps(value)}")


def _argv(where: str, values: dict) -> tuple[str, list[str]]:
    """The command and its argument list. Options are given as ``--name=value`` and the video
    last after ``--``, so that a value starting with ``-`` is never read as an option."""
    command = values.get("command")
    if not isinstance(command, str) or not command.strip():
        raise BatchError(f"{where}: missing 'command' ({', '.join(COMMANDS)})")
    command = command.strip()
    if command not in COMMANDS:
        raise BatchError(f"{where}: unknown command {command!r} (choose from {', '.join(COMMANDS)})")
    for need in REQUIRED[command]:
        if values.get(need) in (None, "", []):
            raise BatchError(f"{where}: missing {need!r} ({command} needs {', '.join(REQUIRED[command])})")
    either = MARKER_FROM.get(command, ())
    if either and all(values.get(k) in (None, "", []) for k in either):
        raise BatchError(f"{where}: missing 'marker' ({command} needs a marker or its corners)")
    video, output = (_values(where, k, values[k]) for k in ("video", "output"))
    if not video or not output:
        raise BatchError(f"{where}: missing {'video' if not video else 'output'!r}")
    argv = [command]
    for name, flag in OPTIONS.items():
        if name in values:
            argv += [f"{flag}={v}" for v in _values(where, name, values[name])]
    argv.append(f"--output={output[0]}")
    extra = _args(where, values["args"]) if "args" in values else []
    return command, [*argv, *extra, "--quiet", "--", video[0]]


def _parse(where: str, argv: Sequence[str]) -> Namespace:
    """The command line read by the command's own parser: a row with an option the command
    does not have, or a bad value, fails here as it would on the command line."""
    from nm_core.cli import add_global_flags

    from . import __version__
    from .cli import build_parser

    parser = build_parser()
    add_global_flags(parser, "markeredit", __version__)
    said = io.StringIO()
    try:
        with contextlib.redirect_stderr(said):
            return parser.parse_args(list(argv))
    except SystemExit:
        lines = said.getvalue().strip().splitlines()
        message = lines[-1] if lines else "the options cannot be read"
        raise BatchError(f"{where}: {message.split(': error: ', 1)[-1]}") from None


def _files(a: Namespace, base: Path) -> tuple[list[tuple[str, Path]], list[Path]]:
    """What a parsed command reads (each with what it is to the command) and writes,
    resolved against ``base``."""
    from .exports import export_paths

    at = lambda p: (base / p).resolve()
    from .anchors import fix_files

    inputs = [("video", a.video), *(("marker", m) for m in a.marker or ()),
              *(("ad", x) for x in getattr(a, "ad", None) or ()), ("--weights", a.weights),
              *(("--fix", f) for f in fix_files(a.fix)), ("--project", getattr(a, "project", None))]
    outputs = [getattr(a, k, None) for k in ("output", "csv", "maps", "report", "debug")]
    outs = [at(o) for o in [*outputs, *(getattr(a, "marker_out", None) or ())] if o]
    if a.export:
        outs += [at(p) for p in export_paths(a.output, set(a.export), len(a.marker or a.corners or ()))]
    return [(what, at(p)) for what, p in inputs if p], outs


def _row_hash(argv: Sequence[str]) -> str:
    """What the summary remembers of a row: its command line (so the same job written in CSV
    or JSONL, with its columns in any order, hashes alike)."""
    return hashlib.sha256(json.dumps(list(argv)).encode()).hexdigest()[:HASH_CHARS]


def _shown(path: Path, base: Path) -> str:
    """A path as the summary shows it: relative to the jobs file's folder when inside it."""
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path.resolve())


def logs_folder(jobs_file: str | os.PathLike, logs: str | os.PathLike | None = None) -> Path:
    """The job logs' folder: ``logs``, else ``<jobs stem>.logs`` beside the jobs file."""
    p = Path(jobs_file)
    return Path(logs) if logs is not None else p.with_name(f"{p.stem}.logs")


def summary_path(jobs_file: str | os.PathLike) -> Path:
    """``<jobs stem>.summary.csv`` beside the jobs file."""
    p = Path(jobs_file)
    return p.with_name(f"{p.stem}.summary.csv")


def load_jobs(jobs_file: str | os.PathLike, logs: str | os.PathLike | None = None) -> list[Job]:
    """Read and check every row of a jobs file, before anything runs: the command, the
    columns, the options (as the command's parser reads them), the inputs present, the output
    folders there, no two jobs writing one file, and no job reading another's output (jobs run
    in any order). Raises BatchError naming the file and the row."""
    path = Path(jobs_file)
    if path.suffix.lower() not in SUFFIXES:
        raise BatchError(f"{path}: a jobs file is .csv or .jsonl, not {path.suffix or 'without a suffix'}")
    base = path.resolve().parent
    folder = logs_folder(path, logs)
    jobs: list[Job] = []
    writers: dict[Path, int] = {}
    reads: list[list[tuple[str, Path]]] = []
    for row, values in _read_rows(path):
        where = f"{path}: row {row}"
        _check_columns(path, row, values)
        command, argv = _argv(where, values)
        a = _parse(where, argv)
        if a.overwrite:
            raise BatchError(f"{where}: args: --overwrite is the batch's to give (markeredit batch --force "
                             "reruns every job, replacing its outputs)")
        if a.output != values["output"].strip():
            raise BatchError(f"{where}: args: the output goes in the output column, not in args")
        inputs, outputs = _files(a, base)
        for o in outputs:
            if writers.get(o, row) != row:
                raise BatchError(f"{where}: {_shown(o, base)} is also the output of row {writers[o]}; "
                                 "give each job its own outputs")
            if not o.parent.is_dir():
                raise BatchError(f"{where}: the folder {_shown(o.parent, base)} of {_shown(o, base)} does not exist")
            writers[o] = row
        stem = Path(a.output).stem
        jobs.append(Job(row=row, command=command, output=a.output, argv=tuple(argv), cwd=base,
                        inputs=tuple(i for _, i in inputs), outputs=tuple(outputs),
                        log=folder / f"{row:03d}_{stem}.log", row_hash=_row_hash(argv)))
        reads.append(inputs)
    if not jobs:
        raise BatchError(f"{path}: no jobs in the file")
    # The inputs once every output is known: one that another job writes is that problem, not a
    # missing file.
    for job, inputs in zip(jobs, reads):
        where = f"{path}: row {job.row}"
        for what, i in inputs:
            if writers.get(i) == job.row:
                raise BatchError(f"{where}: {_shown(i, base)} is both an input and an output")
            if i in writers:
                raise BatchError(f"{where}: reads {_shown(i, base)}, the output of row {writers[i]} "
                                 "(jobs run in any order: run that one in an earlier batch)")
            if not i.exists():
                raise BatchError(f"{where}: {what} {_shown(i, base)} does not exist")
    return jobs


# --------------------------------------------------------------------------- reruns and the summary

def read_summary(path: Path) -> dict[str, dict]:
    """The last summary's records by output; none when there is no summary or it cannot be
    read (every job is then run again)."""
    try:
        with path.open(newline="", encoding="utf-8") as f:
            return {r["output"]: r for r in csv.DictReader(f) if r.get("output")}
    except (OSError, UnicodeDecodeError, csv.Error):
        return {}


def _exists(p: Path) -> bool:
    """An output is there; a sequence when any of its frames is."""
    from .exports import is_sequence, sequence_frames

    return bool(sequence_frames(p)) if is_sequence(p) else p.is_file()


def _newer_than_inputs(job: Job) -> bool:
    """Every output is newer than every input: an input replaced since (a new cut of the ad
    under the same name) makes the job run again."""
    from .exports import is_sequence, sequence_frames

    times = [f.stat().st_mtime for o in job.outputs for f in (sequence_frames(o) if is_sequence(o) else [o])]
    return min(times) >= max(i.stat().st_mtime for i in job.inputs)


def is_complete(job: Job, record: dict | None) -> bool:
    """A job need not run again: the last summary recorded this same row as done (ok or
    skipped), and all its outputs exist (outputs land only when complete) and are newer than
    its inputs."""
    return (record is not None and record.get("status") in (OK, SKIPPED) and record.get("row_hash") == job.row_hash
            and all(_exists(o) for o in job.outputs) and _newer_than_inputs(job))


def _ours(record: dict | None) -> bool:
    """The last summary says the batch wrote this output: a rerun may replace it."""
    if record is None:
        return False
    return record.get("status") in (OK, SKIPPED) or record.get("exit_code") in {str(c) for c in WROTE_OUTPUTS}


def _record(job: Job, record: dict | None) -> JobResult | None:
    """A record of the last summary as a result, or None when it has none or a damaged one."""
    if record is None:
        return None
    try:
        return JobResult(job.row, job.command, job.output, record["status"],
                         int(record["exit_code"]) if record["exit_code"] else None,
                         float(record["seconds"]) if record["seconds"] else None, record["log"], record["row_hash"])
    except (KeyError, ValueError):
        return None


def write_summary(path: Path, results: Sequence[JobResult]) -> None:
    """The summary CSV, written atomically: a rerun trusts it, so it is never half written."""
    from nm_core.outputs import atomic_output

    with atomic_output(path, overwrite=True) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(SUMMARY_FIELDS)
        for r in results:
            w.writerow([r.row, r.command, r.output, r.status, "" if r.exit_code is None else r.exit_code,
                        "" if r.seconds is None else f"{r.seconds:.2f}", r.log, r.row_hash])


def format_summary(results: Sequence[JobResult]) -> str:
    """The summary as an aligned table, and a line of totals."""
    rows = [("job", "command", "output", "status", "exit", "seconds", "log")]
    rows += [(str(r.row), r.command, r.output, r.status, "-" if r.exit_code is None else str(r.exit_code),
              "-" if r.seconds is None else f"{r.seconds:.1f}", r.log) for r in results]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    counts = Counter(r.status for r in results)
    lines.append(f"{len(results)} jobs: {counts[OK]} ok, {counts[FAILED]} failed, {counts[SKIPPED]} skipped")
    return "\n".join(lines)


# --------------------------------------------------------------------------- running one job

def with_threads(argv: Sequence[str], threads: int) -> list[str]:
    """The command line with the command's own thread count (its concurrent stages) set to
    ``threads``, ahead of the row's options so that a ``--jobs`` in its args still wins. The
    commands write the same bytes for any count, so it is not part of the row."""
    return [argv[0], f"--jobs={threads}", *argv[1:]]


def limit_threads(threads: int) -> None:
    """Give a job's libraries ``threads`` threads each (OpenCV, torch when loaded, OpenMP and
    BLAS pools loaded later), so that parallel jobs share the cores instead of each filling them."""
    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    import cv2

    cv2.setNumThreads(threads)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


@contextlib.contextmanager
def _captured(log: Path) -> Iterator[None]:
    """Send this process's stdout and stderr (file descriptors 1 and 2, so what ffmpeg or
    OpenCV print as well) to ``log`` for the block."""
    with open(log, "w", encoding="utf-8") as f:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        saved = [os.dup(1), os.dup(2)]
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(OSError, ValueError):
                    stream.flush()
            for fd, saved_fd in zip((1, 2), saved):
                os.dup2(saved_fd, fd)
                os.close(saved_fd)


# What Ctrl-C does in a local worker while it runs a job: what it did when the worker started
# (Python's KeyboardInterrupt, or nothing where the batch was started with SIGINT ignored).
_JOB_SIGINT: list = [signal.default_int_handler]


def _init_worker(threads: int) -> None:
    """A local worker process: its thread limits, and Ctrl-C left to the job it runs (an idle
    worker that died of it would break its pool)."""
    limit_threads(threads)
    _JOB_SIGINT[0] = signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_in_worker(job: Job, threads: int) -> tuple[int, float]:
    """Run one job in this (pool worker) process, on ``threads`` threads: the command's exit
    code and its seconds."""
    from .cli import main

    start, here = time.perf_counter(), os.getcwd()
    with _captured(job.log):
        signal.signal(signal.SIGINT, _JOB_SIGINT[0])
        try:
            os.chdir(job.cwd)
            code = main(with_threads(job.argv, threads))
        except SystemExit as e:     # a usage error, printed by argparse
            code = e.code if isinstance(e.code, int) else 1
        except Exception:           # main reports its own errors; this would be a bug in it
            traceback.print_exc()
            code = 1
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            os.chdir(here)
    return code, time.perf_counter() - start


def _child(argv: list[str]) -> int:
    """A job's own interpreter (dask engine): ``threads`` then the command line."""
    from .cli import main

    threads = int(argv[0])
    limit_threads(threads)
    return main(with_threads(argv[1:], threads))


def _run_child(job: Job, slots: dict[str, int]) -> tuple[int, float]:
    """Run one job in a fresh interpreter on a dask worker, its threads shared among the
    ``slots`` (tasks at once) of the worker's host. A job of its own, not in the worker's
    thread: the command handles signals, which only a main thread can."""
    from distributed import get_worker

    host = urlparse(get_worker().address).hostname or ""
    threads = max(1, cores() // max(1, slots.get(host, 1)))
    start = time.perf_counter()
    env = {**os.environ, **{v: str(threads) for v in THREAD_VARS}}
    with open(job.log, "w", encoding="utf-8") as log:
        p = subprocess.run([sys.executable, "-c", CHILD, str(threads), *job.argv], cwd=job.cwd, env=env,
                           stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        if p.returncode < 0:
            log.write(f"markeredit batch: the job was killed by {signal.Signals(-p.returncode).name}\n")
    code = p.returncode if p.returncode >= 0 else 128 - p.returncode
    return code, time.perf_counter() - start


def _died(job: Job, why: str) -> tuple[None, None]:
    """A job whose process died (killed, out of memory): said at the end of its log."""
    with contextlib.suppress(OSError), open(job.log, "a", encoding="utf-8") as log:
        log.write(f"markeredit batch: {why}\n")
    return None, None


# --------------------------------------------------------------------------- engines

Done = Callable[[Job, "int | None", "float | None"], None]


def _run_local(jobs: Sequence[Job], workers: int, done: Done) -> None:
    """A pool of ``workers`` processes (spawned: no state forked from this one), each
    reused for job after job so the imports are paid once. Each process is a pool of its own,
    so one that dies (killed, out of memory) fails only the job it ran and is replaced."""
    import multiprocessing
    from collections import deque
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    threads = max(1, cores() // workers)
    new = lambda: ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_init_worker, initargs=(threads,))
    pools = [new() for _ in range(workers)]
    todo, running, free = deque(jobs), {}, list(range(workers))
    try:
        while todo or running:
            while todo and free:
                slot, job = free.pop(), todo.popleft()
                running[pools[slot].submit(_run_in_worker, job, threads)] = (slot, job)
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                slot, job = running.pop(f)
                try:
                    code, seconds = f.result()
                except BrokenProcessPool:
                    code, seconds = _died(job, "the worker process died (killed, or out of memory?)")
                    pools[slot].shutdown(wait=False)
                    pools[slot] = new()
                free.append(slot)
                done(job, code, seconds)
    finally:
        for pool in pools:
            pool.shutdown(wait=True, cancel_futures=True)


def _dask():
    try:
        import distributed
    except ImportError:
        raise BatchError("the dask engine needs Dask: pip install 'markeredit[dask]' "
                         "(or dask and distributed)") from None
    return distributed


def _run_dask(jobs: Sequence[Job], workers: int, address: str | None, done: Done) -> None:
    """On a Dask cluster: the scheduler at ``address``, else a LocalCluster of ``workers``
    processes of one thread each. Every worker must see the jobs file's folder at the same path."""
    distributed = _dask()
    cluster = contextlib.nullcontext(address) if address else distributed.LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    with cluster as target, distributed.Client(target) as client:
        slots: Counter = Counter()
        for worker, n in client.nthreads().items():
            slots[urlparse(worker).hostname or ""] += n
        futures = {client.submit(_run_child, job, dict(slots), key=f"markeredit-{job.row}-{job.row_hash}",
                                 pure=False): job for job in jobs}
        try:
            for f in distributed.as_completed(futures):
                try:
                    code, seconds = f.result()
                except Exception as e:      # the task's worker died (KilledWorker) or its host failed
                    code, seconds = _died(futures[f], f"the job's dask task failed ({type(e).__name__}: {e})")
                done(futures[f], code, seconds)
        finally:
            client.cancel(list(futures))


# --------------------------------------------------------------------------- a batch

def _check_options(options: BatchOptions) -> None:
    if options.engine not in ENGINES:
        raise BatchError(f"unknown engine {options.engine!r} (choose from {', '.join(ENGINES)})")
    if options.address and options.engine != "dask":
        raise BatchError("an address is for the dask engine (--engine dask)")
    if options.jobs is not None and options.jobs < 1:
        raise BatchError(f"jobs must be at least 1, not {options.jobs}")
    if options.engine == "dask":
        _dask()


def run_batch(jobs_file: str | os.PathLike, options: BatchOptions = BatchOptions()) -> BatchResult:
    """Run every job of a jobs file that is not already complete, ``options.jobs`` at once,
    and write the summary. Raises BatchError (nothing run, nothing written) when the file or a
    row is wrong; a job that fails is marked so and the others go on. Ctrl-C (or SIGTERM under
    the CLI) stops the batch: what finished is still recorded, so a rerun picks up from there."""
    from nm_core.cli import Terminated
    from nm_core.outputs import check_writable
    from tqdm import tqdm

    _check_options(options)
    jobs = load_jobs(jobs_file, options.logs)
    base, summary = jobs[0].cwd, summary_path(jobs_file)
    check_writable(summary.parent, summary.name)
    folder = logs_folder(jobs_file, options.logs)
    folder.mkdir(parents=True, exist_ok=True)
    check_writable(folder)
    before = {} if options.force else read_summary(summary)
    results: dict[int, JobResult] = {}
    todo = []
    for job in jobs:
        record = before.get(job.output)
        if is_complete(job, record):
            results[job.row] = JobResult(job.row, job.command, job.output, SKIPPED, None, None,
                                         record.get("log", ""), job.row_hash)
        else:
            overwrite = options.force or _ours(record)
            todo.append(replace(job, argv=(job.argv[0], "--overwrite", *job.argv[1:])) if overwrite else job)
    bar = tqdm(total=len(jobs), initial=len(results), unit="job", desc="batch", disable=options.quiet)

    def done(job: Job, code: int | None, seconds: float | None) -> None:
        status = OK if code == 0 else FAILED
        results[job.row] = JobResult(job.row, job.command, job.output, status, code, seconds,
                                     _shown(job.log, base), job.row_hash)
        bar.update(1)

    stopped = 0
    workers = min(options.jobs or cores(), max(1, len(todo)))
    try:
        if todo and options.engine == "dask":
            _run_dask(todo, workers, options.address, done)
        elif todo:
            _run_local(todo, workers, done)
    except KeyboardInterrupt:
        stopped = signal.SIGINT
    except Terminated as e:
        stopped = e.signum
    finally:
        bar.close()
    # A job the interruption left unrun keeps its last record, so that a rerun still knows
    # which outputs the batch wrote.
    kept = {j.row: r for j in jobs if j.row not in results and (r := _record(j, before.get(j.output)))}
    ordered = tuple(results.get(j.row) or kept[j.row] for j in jobs if j.row in results or j.row in kept)
    write_summary(summary, ordered)
    return BatchResult(ordered, summary, int(stopped))
