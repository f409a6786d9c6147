"""The ``nm_core`` command line: it parses and reports; the library does the work."""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

EXAMPLES = """examples:
  nm_core synth -o fm_test --n 200 --seed 1 --photometric default
  nm_core match marker.png photo.jpg -o match.npz --viz match.png
  nm_core eval fm_test --method sift-h,orb-h --json scores.json
  nm_core convert-oxford ../shared/data/oxford/graf -o oxford_graf
"""


def _size(text: str) -> tuple[int, int]:
    """'640x480' -> (480, 640), i.e. (height, width)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, not {text!r}")
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"size {text} is too small (16x16 at least)")
    return h, w


def _methods(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError("no method named")
    return names


def build_parser() -> argparse.ArgumentParser:
    from .matchers import METHODS

    p = argparse.ArgumentParser(prog="nm_core", description="Marker correspondence: match, "
                                "synthesize FlyingMarkers, evaluate.", epilog=EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("match", help="find a marker in an image",
                       epilog="example: nm_core match marker.png photo.jpg -o match.npz --viz match.png")
    m.add_argument("marker")
    m.add_argument("image")
    m.add_argument("-o", "--output", required=True, help=".npz with map, confidence, homography")
    m.add_argument("--method", help=f"one of {', '.join(METHODS)} (default: neural where its "
                   "weights ship, else sift-h)")
    m.add_argument("--viz", help="also write a picture of the result (.png)")
    m.add_argument("--weights", help="MarkerNet checkpoint for the neural methods")
    m.add_argument("--device", default="cpu", help="cpu, cuda ... (neural methods)")
    m.add_argument("--overwrite", action="store_true", help="replace existing outputs")

    s = sub.add_parser("synth", help="write a FlyingMarkers pair folder",
                       epilog="example: nm_core synth -o fm_test --n 200 --seed 1")
    s.add_argument("-o", "--output", required=True, help="folder to create")
    s.add_argument("--n", type=int_at_least(1), default=100, help="number of pairs")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--size", type=_size, default=(480, 640), help="image size WxH (default 640x480)")
    s.add_argument("--marker-size", type=_size, default=None, help="marker size WxH (default: --size)")
    s.add_argument("--photometric", default="default", choices=("none", "default", "harsh"))
    s.add_argument("--images", default="builtin:test",
                   help="image folder, or builtin:test (default) / builtin:train")
    s.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    s.add_argument("--quiet", action="store_true")

    e = sub.add_parser("eval", help="score methods on a pair folder",
                       epilog="example: nm_core eval fm_test --method sift-h,orb-h")
    e.add_argument("folder")
    e.add_argument("--method", type=_methods, default=["sift-h"], help="comma-separated names")
    e.add_argument("--json", help="also write per-pair scores as JSON")
    e.add_argument("--weights", help="MarkerNet checkpoint for the neural methods")
    e.add_argument("--device", default="cpu", help="cpu, cuda ... (neural methods)")
    e.add_argument("--overwrite", action="store_true")
    e.add_argument("--quiet", action="store_true")

    c = sub.add_parser("convert-oxford", help="Oxford affine sequence -> pair folder",
                       epilog="example: nm_core convert-oxford oxford/graf -o oxford_graf")
    c.add_argument("sequence")
    c.add_argument("-o", "--output", required=True)
    c.add_argument("--overwrite", action="store_true")
    t = sub.add_parser("train", help="train MarkerNet on FlyingMarkers",
                       epilog="example: nm_core train --preset cpu-small -o runs/small --steps 4000")
    t.add_argument("--preset",
                   help="cpu-small (default); cpu-small-fine (fine-tunes a cpu-small run given by "
                   "--init, for the second pass too); paper; tiny (tests)")
    t.add_argument("-o", "--output", required=True, help="run folder (checkpoints, log, curve)")
    t.add_argument("--steps", type=int_at_least(1), help="override the preset's step count")
    t.add_argument("--batch", type=int_at_least(1), help="override the preset's batch size")
    t.add_argument("--images", help="train on this image folder instead of builtin:train")
    t.add_argument("--sfm", help="posed pairs for L_SED: a COLMAP project (sparse/0 + images/) "
                   "or a MegaDepth root (scene_info/); default: synthetic posed scenes")
    t.add_argument("--trust-sfm", action="store_true",
                   help="allow a MegaDepth scene_info file that only unpickling can read (it can "
                   "run code: only for files you trust)")
    t.add_argument("--seed", type=int, help="override the preset's seed")
    t.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt with the "
                   "run's own config (RUN_DIR/config.json); only a larger --steps, --workers and "
                   "--threads may be given with it")
    t.add_argument("--init", help="fine-tune: start from these weights (a checkpoint of the same "
                   "preset, e.g. RUN_DIR/best.pt) with a fresh schedule")
    t.add_argument("--stop-after", type=int_at_least(1), help="stop (with a checkpoint) after N steps of this run")
    t.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ...")
    t.add_argument("--threads", type=int_at_least(1), help="torch CPU threads")
    t.add_argument("--workers", type=int_at_least(0), help="data-loading processes (the synthesis is on the "
                   "CPU: on a GPU give it most cores)")
    t.add_argument("--quiet", action="store_true")
    return p


def cmd_match(a) -> int:
    from . import load_matcher
    from .matchers import uses_network
    from .images import check_image_output, load_image, save_image
    from .outputs import atomic_output, check_outputs, check_suffix
    from .viz import visualize

    marker, image = load_image(a.marker), load_image(a.image)
    ins = (a.marker, a.image, a.weights)
    check_outputs(((a.output, "-o"), (a.viz, "--viz")), inputs=ins, overwrite=a.overwrite)
    check_suffix(a.output, (".npz",), "a match archive (-o)")
    if a.viz:
        check_image_output(a.viz, "--viz")
    if a.method is None or uses_network(a.method):
        check_device(a.device)
    matcher = load_matcher(a.method, weights=a.weights, device=a.device)
    t0 = time.perf_counter()
    c = matcher.match(marker, image)
    dt = time.perf_counter() - t0
    H = c.homography if c.homography is not None else np.full((3, 3), np.nan)
    with atomic_output(a.output, inputs=(a.marker, a.image), overwrite=a.overwrite) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, map=c.map, confidence=c.confidence, homography=H)
    if a.viz:
        with atomic_output(a.viz, inputs=(a.marker, a.image), overwrite=a.overwrite) as tmp:
            save_image(tmp, visualize(marker, image, c))
    vis = float(c.visible.mean())
    state = f"found, {vis:.0%} of the marker visible" if c.found else "marker not found"
    print(f"{matcher.name}: {state} ({dt:.2f} s) -> {a.output}")
    return 0 if c.found else 3


def cmd_synth(a) -> int:
    from tqdm import tqdm

    from .outputs import atomic_folder
    from .pairs import write_pair
    from .synth import ImagePool, make_pair
    from .synth.flyingmarkers import config_for

    if a.n < 1:
        raise ValueError("--n must be at least 1")
    cfg = config_for(a.photometric, a.size, a.marker_size)
    pool = ImagePool(a.images)
    with atomic_folder(a.output, overwrite=a.overwrite) as tmp:
        kinds = {}
        for i in tqdm(range(a.n), desc="synth", unit="pair", disable=a.quiet):
            p = make_pair(pool, cfg, a.seed, i)
            kinds[p.kind] = kinds.get(p.kind, 0) + 1
            write_pair(tmp / f"{i:04d}", p.marker, p.image, homography=p.homography,
                       map=p.map, valid=p.valid, image_ref=p.image_ref)
        meta = {"seed": a.seed, "n": a.n, "images": a.images, "photometric": a.photometric,
                "config": asdict(cfg)}
        (tmp / "synth.json").write_text(json.dumps(meta, indent=1, default=list))
    print(f"wrote {a.n} pair{'s' if a.n > 1 else ''} to {a.output} ({', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))})")
    return 0


def cmd_eval(a) -> int:
    from . import load_matcher
    from .matchers import uses_network
    from .evaluate import evaluate, format_table, to_json
    from .outputs import atomic_output, check_output, check_suffix
    from .pairs import pair_dirs

    pair_dirs(a.folder)  # fail on a bad folder before loading any model
    if a.json:
        check_output(a.json, inputs=(a.folder, a.weights), overwrite=a.overwrite)
        check_suffix(a.json, (".json",), "a --json of scores")
    if any(uses_network(m) for m in a.method):
        check_device(a.device)
    matchers = [load_matcher(n, weights=a.weights, device=a.device) for n in a.method]
    summaries, scores = evaluate(a.folder, matchers, quiet=a.quiet)
    print(f"{a.folder}: {summaries[0].pairs} pairs")
    print(format_table(summaries))
    if a.json:
        with atomic_output(a.json, overwrite=a.overwrite) as tmp:
            tmp.write_text(to_json(summaries, scores))
    return 0


def cmd_convert_oxford(a) -> int:
    from .datasets import convert_oxford
    from .outputs import atomic_folder

    with atomic_folder(a.output, overwrite=a.overwrite) as tmp:
        n = len(convert_oxford(a.sequence, tmp))
    print(f"wrote {n} pairs to {a.output}")
    return 0


def cmd_train(a) -> int:
    from dataclasses import replace

    from .training import RUNTIME_FIELDS, TRAIN_PRESETS, check_resumable, read_config, train

    if a.preset is not None and a.preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown preset {a.preset!r}; choose from {', '.join(TRAIN_PRESETS)}")
    if a.resume and a.init:
        raise ValueError("give --resume (continue RUN_DIR) or --init (start from weights), not both")
    over = {k: v for k, v in (("steps", a.steps), ("batch", a.batch), ("images", a.images),
                              ("seed", a.seed), ("threads", a.threads), ("sfm", a.sfm),
                              ("init", a.init), ("workers", a.workers))
            if v is not None}
    if a.resume:
        # the run's own config; train() refuses a flag that would change it
        check_resumable(a.output)
        base = read_config(Path(a.output) / "config.json")
        if a.preset is not None:
            kept = ("steps", "batch", "images", "seed", "sfm", "init", *RUNTIME_FIELDS)
            if replace(TRAIN_PRESETS[a.preset], **{k: getattr(base, k) for k in kept}) != base:
                raise ValueError(f"--preset {a.preset}: the run in {a.output} was not started from "
                                 "this preset; a resumed run keeps its config")
    else:
        base = TRAIN_PRESETS[a.preset or "cpu-small"]
    cfg = replace(base, **over)
    check_device(a.device)
    if cfg.images != "builtin:train":
        from .synth import ImagePool

        ImagePool(cfg.images)  # a bad folder fails now, not inside a worker
    best = train(cfg, a.output, resume=a.resume, quiet=a.quiet, device=a.device,
                 stop_after=a.stop_after, trust_sfm=a.trust_sfm)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"best validation at step {best.get('step')}: "
              + ", ".join(f"{k} {v:.3f}" for k, v in best.items() if k.startswith("pck")))
    return 0


COMMANDS = {"match": cmd_match, "synth": cmd_synth, "eval": cmd_eval,
            "convert-oxford": cmd_convert_oxford, "train": cmd_train}


class Terminated(BaseException):
    """SIGTERM or SIGHUP, raised like Ctrl-C so that temporary outputs are cleaned up on the
    way out."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_stopping = False


def _on_signal(signum, frame):
    global _stopping
    if _stopping:
        return      # already stopping: a second signal cutting into the cleanup aborts native code
    _stopping = True
    raise Terminated(signum)


@contextlib.contextmanager
def _signals_ignored():
    """Ignore the stopping signals (those ``outputs`` holds) over the block, then restore their
    handlers: once a command's work is done, one that comes while its outputs are renamed into
    place would report a failure with every output in place."""
    import signal

    from .outputs import HELD

    sigs = sorted(HELD)
    old = [signal.signal(s, signal.SIG_IGN) for s in sigs]
    try:
        yield
    finally:
        for s, h in zip(sigs, old):
            signal.signal(s, h)


# Errors a user's input or environment causes: reported as one line. Anything else is a
# bug, reported as one line that says so (the traceback under --verbose).
EXPECTED = (ValueError, OSError, RuntimeError, FloatingPointError, LookupError)


def whole_number(text: str) -> int:
    """An argparse type: an integer, or a usage error that says what it got."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, not {text!r}") from None


def int_at_least(low: int):
    """An argparse type: an integer of at least ``low``."""
    def parse(text: str) -> int:
        v = whole_number(text)
        if v < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, not {v}")
        return v
    return parse


def check_device(device: str) -> None:
    """Refuse a torch device this machine does not have, before any model is loaded."""
    if device == "cpu":
        return
    import torch

    try:
        d = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device {device}: not a torch device (cpu, cuda, cuda:1, mps ...)") from None
    if d.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: no CUDA device is available to this torch "
                             f"({torch.__version__}); use --device cpu")
        if d.index is not None and d.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: there are {torch.cuda.device_count()} CUDA devices")
    elif d.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"--device {device}: MPS is not available on this machine; use --device cpu")


def _usage_error(parser: argparse.ArgumentParser):
    def error(message: str):
        parser.exit(2, f"{parser.prog}: error: {message} (see {parser.prog} --help)\n")
    return error


def add_global_flags(parser: argparse.ArgumentParser, prog: str, version: str) -> None:
    """--version, --verbose on the program and on each of its commands, and usage errors
    in one line."""
    parser.add_argument("--version", action="version", version=f"{prog} {version}")
    parser.add_argument("--verbose", action="store_true",
                        help="show the full traceback of an error (or set MARKEREDIT_DEBUG=1)")
    parser.error = _usage_error(parser)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                sub.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS,
                                 help="show the full traceback of an error")
                sub.error = _usage_error(sub)


class _Format(logging.Formatter):
    """``prog: warning: text`` / ``prog: error: text``; info as it is."""

    def __init__(self, prog: str):
        super().__init__()
        self.prog = prog

    def format(self, record):
        text = record.getMessage()
        if record.levelno >= logging.WARNING:
            text = f"{self.prog}: {record.levelname.lower()}: {text}"
        if record.exc_info:
            text = self.formatException(record.exc_info) + "\n" + text
        return text


class _OwnStop(logging.Filter):
    """imageio-ffmpeg's note that it killed an ffmpeg we had asked to stop and that was slow to
    exit (a busy machine, after Ctrl-C): our own doing, not the user's to read."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "had to kill ffmpeg" not in record.getMessage()


def setup_logging(prog: str, verbose: bool) -> logging.Logger:
    """Diagnostics of the nm_core and markeredit libraries and CLIs on stderr, as ``prog``'s,
    and imageio-ffmpeg's warnings in the same form (without Python's bare fallback)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Format(prog))
    for name in ("nm_core", "markeredit"):
        lg = logging.getLogger(name)
        lg.handlers[:] = [handler]
        lg.setLevel(logging.DEBUG if verbose else logging.INFO)
        lg.propagate = False
    ff = logging.getLogger("imageio_ffmpeg")
    ff.handlers[:] = [handler]
    ff.filters[:] = [_OwnStop()]
    ff.setLevel(logging.WARNING)
    ff.propagate = False
    return logging.getLogger(prog)


def _message(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename and e.strerror:
        return f"{e.filename}: {e.strerror}"
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def dispatch(prog: str, parser: argparse.ArgumentParser, commands: dict, argv: list[str] | None) -> int:
    """Run the chosen command; failures become one line on stderr and an exit code (1 for
    errors, 130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP), never a traceback unless
    ``--verbose`` or ``MARKEREDIT_DEBUG=1`` asks for it. The command's outputs land together
    when it succeeds, and none of them when it fails."""
    import signal

    from . import __version__
    from .entry import INTERRUPTED, interrupted
    from .outputs import output_group

    add_global_flags(parser, prog, __version__)
    args = parser.parse_args(argv)
    verbose = bool(getattr(args, "verbose", False)) or os.environ.get("MARKEREDIT_DEBUG", "") not in ("", "0")
    log = setup_logging(prog, verbose)
    global _stopping
    _stopping = False
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _on_signal)
    # What a command prints is held until its outputs have landed: a summary that cannot be
    # written (a closed pipe, a full device) must not take the finished outputs with it, and
    # no line may announce an output before it is in place.
    held = io.StringIO()
    with contextlib.ExitStack() as landing:     # the stopping signals, ignored once the work is done
        try:
            with contextlib.redirect_stdout(held):
                with output_group():
                    code = commands[args.command](args)
                    landing.enter_context(_signals_ignored())
        except KeyboardInterrupt:
            signal.signal(signal.SIGINT, signal.SIG_IGN)   # stopping: a second press changes nothing
            log.error("interrupted", exc_info=verbose)
            return INTERRUPTED
        except Terminated as e:
            log.error("terminated" if e.signum == signal.SIGTERM else "hung up (SIGHUP)", exc_info=verbose)
            return 128 + e.signum
        except Exception as e:
            if interrupted():      # what a library made of the Ctrl-C (see ``entry.interrupted``)
                log.error("interrupted", exc_info=verbose)
                return INTERRUPTED
            if isinstance(e, EXPECTED):
                log.error(_message(e), exc_info=verbose)
                return 1
            hint = "" if verbose else " (run with --verbose for the traceback)"
            log.error(f"internal error, {type(e).__name__}: {_message(e)}{hint}", exc_info=verbose)
            return 1
        return _print_held(held.getvalue(), log, code)


def _print_held(text: str, log: logging.Logger, code: int) -> int:
    """Print a finished command's summary; when stdout fails, say so in one line (the
    outputs are in place) and exit 1."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except (OSError, ValueError) as e:
        # what is left in stdout's buffer must not fail again when Python exits
        with contextlib.suppress(OSError, ValueError, AttributeError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        log.error(f"stdout: the summary could not be written ({why}); the outputs are in place")
        return 1
    return code


def main(argv: list[str] | None = None) -> int:
    return dispatch("nm_core", build_parser(), COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
