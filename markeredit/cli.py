"""The ``markeredit`` command line: it parses and reports; markeredit.pipeline does the work."""
from __future__ import annotations

import argparse
import logging
import sys

from nm_core.cli import int_at_least, whole_number

from .exports import FORMATS as EXPORTS

log = logging.getLogger("markeredit")

EXAMPLES = """examples:
  markeredit track clip.mp4 --marker poster.png -o track.json --csv corners.csv
  markeredit insert-ad clip.mp4 --marker poster.png --ad my_ad.png -o out.mp4 --fit cover
  markeredit insert-ad clip.mp4 --marker a.png --ad a_ad.png --marker b.png --ad b_ad.png -o out.mp4
  markeredit propagate clip.mp4 --marker frame0_edited.png --keyframe 0 -o out.mp4
  markeredit track clip.mp4 --marker poster.png -o track.json --export ae --export nuke --export stmap --report report.html
"""


def _region(text: str) -> tuple[int, int, int, int]:
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"region must be x,y,w,h in pixels, not {text!r}") from None
    if x < 0 or y < 0 or w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"region must be x,y,w,h with x, y >= 0 and a width and "
                                         f"height of 1 or more, not {text!r}")
    return x, y, w, h


def _crf(text: str) -> int:
    v = whole_number(text)
    if not 0 <= v <= 51:
        raise argparse.ArgumentTypeError(f"{v} is outside H.264's 0 (lossless) to 51 range")
    return v


def _common(p: argparse.ArgumentParser) -> None:
    # The hybrid by default on video: SIFT+H polished by optical flow (as exact as the network
    # on flat markers, it follows bends, several times faster), with MarkerNet only where that
    # doubts, in dim light above all (see the README's benchmarks).
    p.add_argument("--method", default="hybrid", help="nm_core method: hybrid (default: sift-h+flow, "
                   "with MarkerNet where it doubts, as in dim light), sift-h+flow, sift-h, neural, "
                   "neural+flow, neural-only, orb-h")
    p.add_argument("--weights", help="MarkerNet checkpoint for the neural methods")
    p.add_argument("--device", default="cpu", help="cpu, cuda ... (neural methods)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--jobs", type=int_at_least(1), default=None,
                   help="2 or more: decode, track, composite and encode as concurrent stages (default: the "
                        "machine's cores); 1: one after another. The output is the same either way")


def _debug(p: argparse.ArgumentParser) -> None:
    p.add_argument("--crf", type=_crf, default=18, help="H.264 quality, 0 (lossless) to 51 (default 18)")
    p.add_argument("--debug", help="also write a debug video (a picture for a photo): tracked "
                   "outline, confidence, occlusion matte, frame number")


def _export(p: argparse.ArgumentParser, beside: str) -> None:
    p.add_argument("--export", action="append", choices=EXPORTS, default=[],
                   help=f"also write files for compositing apps, beside {beside} and named after it: ae "
                        "(After Effects corner pin), nuke (CornerPin2D), stmap (STMap sequence), matte "
                        "(occlusion matte sequence); repeat for several")


def _video_out(p: argparse.ArgumentParser) -> None:
    _debug(p)
    _export(p, "-o")
    p.add_argument("--planar", action="store_true", help="follow the homography only, not bends")
    p.add_argument("--relight", default="on", choices=("on", "off"),
                   help="give the insert the light the marker is under (default on)")
    p.add_argument("--occlusion", default="on", choices=("on", "off"),
                   help="keep what covers the marker in front of the insert (default on)")
    p.add_argument("--occlusion-check", default="network", choices=("network", "off"),
                   help="network: MarkerNet's visibility must confirm what the occlusion matte finds "
                        "covering the marker (in a sharp frame, what does not reach its outline), asked "
                        "only when the matte finds something (default); off: the matte alone")
    p.add_argument("--motion-blur", default="on", choices=("on", "off"),
                   help="blur the insert as the frame blurs the moving marker (default on)")
    p.add_argument("--grain", default="off", choices=("on", "off"),
                   help="add the frame's noise, measured on the marker, to the insert (default off)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="markeredit", description="Edit videos through marker "
                                "correspondence.", epilog=EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("track", help="export the marker's position in every frame",
                       epilog="example: markeredit track clip.mp4 --marker poster.png -o track.json\n"
                              "         markeredit track clip.mp4 --marker a.png --marker b.png -o track.json\n"
                              "         markeredit track photo.jpg --marker cover.png -o track.json")
    t.add_argument("video", help="a video, or a photo")
    t.add_argument("--marker", required=True, action="append",
                   help="picture of the marker; repeat it to track several")
    t.add_argument("-o", "--output", required=True, help="track file (.json)")
    t.add_argument("--csv", help="also write corner pins as CSV")
    t.add_argument("--maps", help="also write the dense maps (.npz) at a reduced stride")
    t.add_argument("--stride", type=int_at_least(1), default=8, help="marker pixels between saved map samples (default 8)")
    t.add_argument("--report", help="also write an HTML report of the track (plots, worst frames)")
    _debug(t)
    _export(t, "the track file")
    _common(t)

    a = sub.add_parser("insert-ad", help="replace the marker by another picture in every frame",
                       epilog="example: markeredit insert-ad clip.mp4 --marker poster.png --ad ad.png -o out.mp4\n"
                              "         markeredit insert-ad photo.jpg --marker cover.png --ad ad.png -o photo_ad.png")
    a.add_argument("video", help="a video, or a photo (image in, image out)")
    a.add_argument("--marker", required=True, action="append",
                   help="picture of the marker to replace; repeat --marker/--ad pairs for several")
    a.add_argument("--ad", required=True, action="append", help="picture to put in its place")
    a.add_argument("-o", "--output", required=True, help="output video (.mp4), or image for a photo")
    a.add_argument("--fit", default="stretch", choices=("stretch", "contain", "cover"),
                   help="when the aspect ratios differ: stretch (default), contain or cover")
    _video_out(a)
    _common(a)

    g = sub.add_parser("propagate", help="carry an edit of one frame to the whole video",
                       epilog="example: markeredit propagate clip.mp4 --marker frame0_edited.png -o out.mp4")
    g.add_argument("video")
    g.add_argument("--marker", required=True, action="append",
                   help="frame N after editing, or an RGBA layer of the frame's size; repeat it "
                        "for edits on surfaces that move apart")
    g.add_argument("--keyframe", type=int_at_least(0), default=0, help="the edited frame's index (default 0)")
    g.add_argument("--region", type=_region, action="append",
                   help="x,y,w,h of the surface to track (default: around the edit); one per --marker")
    g.add_argument("-o", "--output", required=True, help="output video (.mp4)")
    _video_out(g)
    _common(g)

    b = sub.add_parser("batch", help="run many track, insert-ad and propagate jobs from a jobs file, in parallel",
                       epilog="example: markeredit batch campaign.csv --jobs 4\n"
                              "         markeredit batch campaign.jsonl --engine dask --address tcp://host:8786\n"
                              "a row: command,video,output,marker,ad,fit,keyframe,region,method,args "
                              "(see docs/cli.md)")
    b.add_argument("jobs_file", help="the jobs: .csv (a header row, then one job a row) or .jsonl (a JSON "
                   "object a line); relative paths are taken from its folder")
    b.add_argument("--jobs", type=int_at_least(1), help="jobs at once (default: the number of cores)")
    b.add_argument("--engine", default="local", choices=("local", "dask"),
                   help="local: processes on this machine (default); dask: a Dask cluster")
    b.add_argument("--address", help="the Dask scheduler, e.g. tcp://host:8786 (default: a local "
                   "cluster of --jobs workers)")
    b.add_argument("--logs", help="folder of the job logs (default: <jobs stem>.logs beside the jobs file)")
    b.add_argument("--force", action="store_true", help="rerun every job, replacing its outputs")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _matcher(a):
    from nm_core import load_matcher

    return load_matcher(a.method, weights=a.weights, device=a.device)


def _inputs(a) -> tuple:
    return (a.video, *a.marker, *(getattr(a, "ad", None) or ()), a.weights)


# What each data output holds, and the suffixes that say so.
DATA_SUFFIXES = {"-o": ((".json",), "a track file (-o)"), "--csv": ((".csv",), "a --csv of corner pins"),
                 "--maps": ((".npz",), "a --maps archive"), "--report": ((".html", ".htm"), "a --report page")}


def _check_outputs(a, photo: bool, media=(), others=()):
    """Before any work: every output against the inputs and the others, its folder
    writable, and its suffix one what it receives (a picture, a video, a track file, CSV,
    a map archive) can be written in."""
    from nm_core.cli import check_device
    from nm_core.images import check_image_output
    from nm_core.matchers import uses_network
    from nm_core.outputs import check_outputs, check_suffix

    from .video import check_video_output

    from .exports import check_exports

    check_outputs([(o, "-o" if what == "output" else what) for o, what in (*media, *others)],
                  inputs=_inputs(a), overwrite=a.overwrite)
    if a.export:
        exported = check_exports(a.output, set(a.export), len(a.marker), inputs=_inputs(a), overwrite=a.overwrite)
        clash = {str(p) for p in exported} & {str(o) for o, _ in (*media, *others) if o}
        if clash:
            raise ValueError(f"{sorted(clash)[0]}: is both an export and another output")
    for o, what in others:
        if o:
            check_suffix(o, *DATA_SUFFIXES[what])
    for o, what in media:
        if o and photo:
            check_image_output(o, f"{what} (the input {a.video} is a photo)")
        elif o:
            check_video_output(o, what)
    if uses_network(a.method):
        check_device(a.device)


def _checks(t) -> str:
    """What a user must look at in a track (``tracker.Tally``), or nothing."""
    said = []
    if t.refound:
        said.append(f"re-found {t.refound} {'time' if t.refound == 1 else 'times'} after a loss")
    if t.doubtful:
        said.append(f"doubtful in {t.doubtful}")
    return f" ({', '.join(said)})" if said else ""


def _report(a, verb: str, tallies: list, frames: int, output: str) -> int:
    """One line per marker; exit 3 (with a warning) when a marker was never found."""
    many = len(a.marker) > 1
    for name, t in zip(a.marker, tallies):
        who = f" {name}:" if many else ""
        print(f"{a.video}:{who} {verb} {t.seen} of {frames} {'frames' if frames != 1 else 'frame'}"
              f"{_checks(t)} -> {output}")
    missing = [name for name, t in zip(a.marker, tallies) if t.seen == 0]
    for name in missing:
        log.warning(f"the marker {name} was not found in {a.video}")
    return 3 if missing else 0


def _render_options(a):
    from .options import RenderOptions

    from .occlusion import NetworkJudge

    judge = NetworkJudge(a.weights, a.device) if a.occlusion == "on" and a.occlusion_check == "network" else None
    return RenderOptions(planar=a.planar, relight=a.relight == "on", occlusion=a.occlusion == "on",
                         motion_blur=a.motion_blur == "on", grain=a.grain == "on", judge=judge)


def _exports(a) -> tuple[str, ...]:
    return tuple(dict.fromkeys(a.export))   # each format once, in the order asked


def _run_options(a, inputs: tuple):
    from .options import RunOptions

    return RunOptions(overwrite=a.overwrite, crf=a.crf, progress=not a.quiet, inputs=inputs, jobs=a.jobs)


def cmd_track(a) -> int:
    from nm_core import load_image
    from nm_core.images import is_image

    from .options import TrackFiles
    from .pipeline import save_track, save_track_image

    markers = [load_image(m) for m in a.marker]
    photo = is_image(a.video)
    if photo:
        image = load_image(a.video)
        fps, (w, h) = 1.0, image.shape[1::-1]
    else:
        from .video import probe

        info = probe(a.video)
        fps, w, h = info.fps, info.width, info.height
    _check_outputs(a, photo, media=((a.debug, "--debug"),),
                   others=((a.output, "-o"), (a.csv, "--csv"), (a.maps, "--maps"), (a.report, "--report")))
    matcher = _matcher(a)
    meta = {"video": a.video, "method": matcher.name, "fps": fps, "size": [w, h],
            "convention": "pixel centres at integer coordinates, x right, y down; "
                          "homography maps marker pixels to frame pixels"}
    files = TrackFiles(a.output, csv=a.csv, maps=a.maps, stride=a.stride, debug=a.debug,
                       exports=_exports(a), report=a.report)
    if photo:
        r = save_track_image(image, markers, matcher, files, meta, names=a.marker, run=_run_options(a, (a.video, *a.marker)))
    else:
        r = save_track(a.video, markers, matcher, files, meta, names=a.marker, run=_run_options(a, tuple(a.marker)))
    return _report(a, "marker visible in", r.tallies, r.frames, a.output)


def cmd_insert_ad(a) -> int:
    from nm_core import load_image
    from nm_core.images import is_image

    from .pipeline import insert_ad, save_insert_ad_image
    from .tracker import Tally

    if len(a.marker) != len(a.ad):
        raise ValueError(f"give one --ad per --marker ({len(a.marker)} markers, {len(a.ad)} ads)")
    markers, ads = [load_image(m) for m in a.marker], [load_image(x) for x in a.ad]
    render = _render_options(a)
    if is_image(a.video):  # a photo: image in, image out
        if a.export:
            raise ValueError(f"{a.video}: --export is for videos (a photo's placement: markeredit track "
                             f"{a.video} --marker ... --export ...)")
        photo = load_image(a.video)
        _check_outputs(a, True, media=((a.output, "output"), (a.debug, "--debug")))
        r = save_insert_ad_image(photo, markers, ads, a.output, _matcher(a), fit=a.fit, render=render,
                                 debug=a.debug, run=_run_options(a, (a.video, *a.marker, *a.ad)))
        return _report(a, "ad inserted in", [Tally.of([s]) for s in r.states], 1, a.output)
    from .video import probe

    probe(a.video)
    _check_outputs(a, False, media=((a.output, "output"), (a.debug, "--debug")))
    r = insert_ad(a.video, markers, ads, a.output, _matcher(a), fit=a.fit, render=render, debug=a.debug,
                  run=_run_options(a, (*a.marker, *a.ad)), exports=_exports(a))
    return _report(a, "ad inserted in", r.tallies, r.frames, a.output)


def cmd_propagate(a) -> int:
    from nm_core.images import is_image, load_layer

    from .edits import Edit
    from .pipeline import propagate
    from .video import probe

    if a.region and len(a.region) != len(a.marker):
        raise ValueError(f"give one --region per --marker, or none ({len(a.marker)} edits, "
                         f"{len(a.region)} regions)")
    if is_image(a.video):
        raise ValueError(f"{a.video}: propagate carries an edit through a video; this is a "
                         "picture (edit it directly)")
    layers = [load_layer(m) for m in a.marker]
    info = probe(a.video)
    for name, (rgb, _) in zip(a.marker, layers):
        if rgb.shape[:2] != (info.height, info.width):
            raise ValueError(f"{name}: the edit is {rgb.shape[1]}x{rgb.shape[0]} but the frames of "
                             f"{a.video} are {info.width}x{info.height}")
    if not a.keyframe < info.frames:
        raise ValueError(f"{a.video}: keyframe {a.keyframe} is outside its {info.frames} frames")
    _check_outputs(a, False, media=((a.output, "output"), (a.debug, "--debug")))
    regions = a.region or [None] * len(layers)
    edits = [Edit(rgb, alpha, region, name) for (rgb, alpha), region, name in zip(layers, regions, a.marker)]
    r = propagate(a.video, edits, a.output, _matcher(a), keyframe=a.keyframe, render=_render_options(a),
                  debug=a.debug, run=_run_options(a, tuple(a.marker)), exports=_exports(a))
    return _report(a, "edit carried to", r.tallies, r.frames, a.output)


def cmd_batch(a) -> int:
    from .batch import BatchOptions, format_summary, run_batch

    r = run_batch(a.jobs_file, BatchOptions(jobs=a.jobs, engine=a.engine, address=a.address, logs=a.logs,
                                            force=a.force, quiet=a.quiet))
    print(format_summary(r.results))
    print(f"summary: {r.summary}")
    if r.interrupted:
        log.error(f"interrupted: the jobs that finished are in {r.summary}; run the batch again to go on")
    return r.exit_code


COMMANDS = {"track": cmd_track, "insert-ad": cmd_insert_ad, "propagate": cmd_propagate, "batch": cmd_batch}


def main(argv: list[str] | None = None) -> int:
    from nm_core.cli import dispatch

    return dispatch("markeredit", build_parser(), COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
