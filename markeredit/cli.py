"""The ``markeredit`` command line: it parses and reports; markeredit.pipeline does the work."""
from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass

from nm_core.cli import int_at_least, whole_number

from .exports import FORMATS as EXPORTS

log = logging.getLogger("markeredit")

EXAMPLES = """examples:
  markeredit track clip.mp4 --marker poster.png -o track.json --csv corners.csv
  markeredit insert-ad clip.mp4 --marker poster.png --ad my_ad.png -o out.mp4 --fit cover
  markeredit insert-ad clip.mp4 --marker a.png --ad a_ad.png --marker b.png --ad b_ad.png -o out.mp4
  markeredit propagate clip.mp4 --marker frame0_edited.png --keyframe 0 -o out.mp4
  markeredit insert-ad clip.mp4 --corners 412,230,741,218,760,690,420,705 --keyframe 36 --ad my_ad.png -o out.mp4
  markeredit track clip.mp4 --marker poster.png -o track.json --fix 120:410,228,738,216,757,688,418,703
  markeredit studio clip.mp4
  markeredit ar clip.mp4 --marker poster.png -o ar.mp4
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


def _corners(text: str):
    from .anchors import parse_corners

    try:
        return parse_corners(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _size(text: str) -> tuple[int, int]:
    from .anchors import MAX_SIDE, MIN_SIDE

    w, sep, h = text.lower().partition("x")
    if not sep or not w.strip().isdigit() or not h.strip().isdigit():
        raise argparse.ArgumentTypeError(f"a size must be WxH in pixels, not {text!r}")
    w, h = int(w), int(h)
    if not (MIN_SIDE <= w <= MAX_SIDE and MIN_SIDE <= h <= MAX_SIDE):
        raise argparse.ArgumentTypeError(f"each side must be {MIN_SIDE} to {MAX_SIDE} pixels, not {text!r}")
    return w, h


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


CAMERA_EXPORT = ("camera (the camera solved from the marker: a .camera.json file, and a Blender script, a "
                 "Nuke Camera node and an After Effects script that build it)")


def _export(p: argparse.ArgumentParser, beside: str, camera: bool = False, only_camera: bool = False) -> None:
    kinds = ("camera",) if only_camera else EXPORTS if camera else tuple(f for f in EXPORTS if f != "camera")
    what = (CAMERA_EXPORT if only_camera else
            "ae (After Effects corner pin), nuke (CornerPin2D), stmap (STMap sequence), matte (occlusion matte "
            "sequence)" + (", " + CAMERA_EXPORT if camera else ""))
    p.add_argument("--export", action="append", choices=kinds, default=[],
                   help=f"also write files for compositing apps, beside {beside} and named after it: {what}; "
                        "repeat for several")
    if camera or only_camera:
        p.add_argument("--focal", type=_positive, help="the camera's focal length in pixels, for --export camera "
                       "(default: told from the clip's perspective)")
        p.add_argument("--focal-mm", type=_positive, help="the focal length in mm, with --sensor-mm (in place "
                       "of --focal)")
        p.add_argument("--sensor-mm", type=_positive, help="the width in mm of the sensor area the frame shows")
        p.add_argument("--marker-width", type=_positive, default=1.0,
                       help="the marker's width in the camera's world units (default 1)")


def _xyz(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(abs(x) < float("inf") for x in v):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (three numbers), got {text!r}")
    return v


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _fixes(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fix", action="append", default=[],
                   help="N:X1,Y1,X2,Y2,X3,Y3,X4,Y4: the marker's true corners in frame N, where the track "
                        "goes wrong; it re-anchors the track there and re-locks it for a few frames around "
                        "(repeat it), or a .json or .csv file of fixes (docs/formats.md)")


def _footage(p: argparse.ArgumentParser) -> None:
    p.add_argument("--corners", type=_corners, action="append",
                   help="X1,Y1,X2,Y2,X3,Y3,X4,Y4: the marker's corners in the keyframe, top-left, top-right, "
                        "bottom-right, bottom-left, in frame pixels: the marker is what the keyframe shows "
                        "there, rectified (in place of --marker; repeat it for several; write --corners=-3,... "
                        "when the first value is negative)")
    p.add_argument("--keyframe", type=int_at_least(0), default=None,
                   help="the frame the track starts from, backward and forward (default 0, or the --project's)")
    p.add_argument("--marker-size", type=_size, action="append",
                   help="WxH of the marker taken from --corners (default: the lengths of the corners' "
                        "sides); one per --corners")
    p.add_argument("--marker-out", action="append",
                   help="also save the marker taken from --corners as a picture; one per --corners")
    _fixes(p)
    p.add_argument("--project", help="a markeredit studio project file: its keyframe, corners and fixes "
                   "(options given here come first)")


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
                              "         markeredit track clip.mp4 --corners 432,216,741,211,741,700,432,700 "
                              "--keyframe 0 -o track.json\n"
                              "         markeredit track clip.mp4 --marker a.png --marker b.png -o track.json\n"
                              "         markeredit track photo.jpg --marker cover.png -o track.json")
    t.add_argument("video", help="a video, or a photo")
    t.add_argument("--marker", action="append",
                   help="picture of the marker; repeat it to track several (or --corners)")
    t.add_argument("-o", "--output", required=True, help="track file (.json)")
    t.add_argument("--csv", help="also write corner pins as CSV")
    t.add_argument("--maps", help="also write the dense maps (.npz) at a reduced stride")
    t.add_argument("--stride", type=int_at_least(1), default=8, help="marker pixels between saved map samples (default 8)")
    t.add_argument("--report", help="also write an HTML report of the track (plots, worst frames)")
    _footage(t)
    _debug(t)
    _export(t, "the track file", camera=True)
    _common(t)

    a = sub.add_parser("insert-ad", help="replace the marker by another picture in every frame",
                       epilog="example: markeredit insert-ad clip.mp4 --marker poster.png --ad ad.png -o out.mp4\n"
                              "         markeredit insert-ad photo.jpg --marker cover.png --ad ad.png -o photo_ad.png")
    a.add_argument("video", help="a video, or a photo (image in, image out)")
    a.add_argument("--marker", action="append",
                   help="picture of the marker to replace; repeat --marker/--ad pairs for several (or "
                        "--corners)")
    a.add_argument("--ad", required=True, action="append", help="picture to put in its place")
    a.add_argument("-o", "--output", required=True, help="output video (.mp4), or image for a photo")
    a.add_argument("--fit", default="stretch", choices=("stretch", "contain", "cover"),
                   help="when the aspect ratios differ: stretch (default), contain or cover")
    _footage(a)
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
    g.add_argument("--corners", type=_corners, action="append",
                   help="X1,Y1,...,Y4: the corners of the surface the edit lives on in the keyframe, top-left, "
                        "top-right, bottom-right, bottom-left (in place of --region); one per --marker")
    _fixes(g)
    g.add_argument("-o", "--output", required=True, help="output video (.mp4)")
    _video_out(g)
    _common(g)

    r = sub.add_parser("ar", help="stand a 3-D model on the marker in every frame",
                       epilog="example: markeredit ar clip.mp4 --marker poster.png -o ar.mp4\n"
                              "         markeredit ar clip.mp4 --marker poster.png --model robot.glb --scale 0.5 "
                              "--offset 0,0,-0.1 -o ar.mp4 --export camera")
    r.add_argument("video")
    r.add_argument("--marker", action="append", help="picture of the marker the model stands on (or --corners)")
    r.add_argument("-o", "--output", required=True, help="output video (.mp4)")
    r.add_argument("--model", help="the model: a glTF/GLB or OBJ file (default: a bevelled box)")
    r.add_argument("--scale", type=_positive,
                   help="marker-world units per model unit (default: the model's widest side spans 40%% of "
                        "the marker's width; --marker-width sets the world's units)")
    r.add_argument("--offset", type=_xyz, default=(0.0, 0.0, 0.0),
                   help="X,Y,Z: move the model from the marker's centre, in the marker's world: X along its top "
                        "edge, Y down its left edge, Z into it (a negative Z lifts the model; write --offset=-0.2,0,0 "
                        "when the first value is negative)")
    for flag, what in (("--shadow", "a soft contact shadow on the marker under the model"),
                       ("--motion-blur", "the model blurred over the shutter as the frame's motion is"),
                       ("--occlusion", "what covers the marker stays in front of the model's base"),
                       ("--relight", "the model takes the light measured on the marker")):
        r.add_argument(flag, default="on", choices=("on", "off"), help=f"{what} (default on)")
    _footage(r)
    _debug(r)
    _export(r, "-o", only_camera=True)
    _common(r)

    s = sub.add_parser("studio", help="pick the marker, track, fix and export on a page in the browser",
                       epilog="example: markeredit studio clip.mp4\n"
                              "         markeredit studio clip.mp4 --no-browser --port 8765")
    s.add_argument("video")
    s.add_argument("--project", help="the project file (default: <video stem>.project.json beside the video); "
                   "read when it exists, written on save and export")
    s.add_argument("--port", type=int_at_least(0), default=0, help="the port on 127.0.0.1 (default: a free one)")
    s.add_argument("--no-browser", action="store_true", help="do not open the page in the browser")
    s.add_argument("--method", default=None, help="nm_core method of the tracks (default: the project's, else hybrid)")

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


def _fix_files(a) -> list[str]:
    from .anchors import fix_files

    return fix_files(getattr(a, "fix", None) or [])


def _inputs(a) -> tuple:
    return (a.video, *(a.marker or ()), *(getattr(a, "ad", None) or ()), *_fix_files(a), a.weights,
            getattr(a, "project", None))


@dataclass(frozen=True)
class Markers:
    """What a command tracks: the marker pictures, their names, and where it is anchored
    (``timeline.Keys``)."""

    pictures: list
    names: list[str]
    keys: object
    meta: dict


def _apply_project(a) -> None:
    """A studio project's keyframe, corners and fixes, where the command line gives none."""
    if not a.project:
        return
    from pathlib import Path

    import numpy as np

    from .studio.project import Project

    p = Project.load(a.project)
    if (Path(a.project).parent / p.video).resolve() != Path(a.video).resolve():
        raise ValueError(f"{a.project}: the project is for {p.video}, not {a.video}")
    if not a.marker and not a.corners and p.corners is not None:
        a.corners = [np.array(p.corners, np.float64)]
    if a.keyframe is None:
        a.keyframe = p.keyframe
    a.fix = [*a.fix, *(f"{f['frame']}:" + ",".join(str(v) for xy in f["corners"] for v in xy) for f in p.fixes)]


def _one_each(a, option: str, values, per: str, count: int) -> None:
    if values and len(values) != count:
        raise ValueError(f"give one {option} per {per} ({count} {per[2:]}, {len(values)} {option})")


def _markers(a, frames: int, image=None) -> Markers:
    """The --marker pictures, or what the keyframe (the photo ``image``) shows inside each
    --corners; the fixes; and what the track file records of them."""
    from nm_core import load_image

    from .anchors import check_fixes, fixes_from
    from .pipeline import frame_at, markers_from_corners
    from .timeline import Keys

    _apply_project(a)
    if a.keyframe is None:
        a.keyframe = 0
    if a.marker and a.corners:
        raise ValueError("give the marker as --marker pictures or as --corners in the keyframe, not both")
    if not a.marker and not a.corners:
        raise ValueError("give the marker: --marker PICTURE, or --corners X1,Y1,...,Y4 (its corners in "
                         "the --keyframe)")
    if not a.keyframe < frames:
        raise ValueError(f"{a.video}: keyframe {a.keyframe} is outside its {frames} frames")
    if not a.corners and (a.marker_size or a.marker_out):
        raise ValueError(f"{'--marker-size' if a.marker_size else '--marker-out'} is for a marker taken "
                         "from --corners")
    meta: dict = {}
    if a.corners:
        _one_each(a, "--marker-size", a.marker_size, "--corners", len(a.corners))
        _one_each(a, "--marker-out", a.marker_out, "--corners", len(a.corners))
        frame = image if image is not None else frame_at(a.video, a.keyframe)
        try:
            taken = markers_from_corners(frame, a.corners, a.marker_size or ())
        except ValueError as e:
            raise ValueError(f"{a.video}: --corners in frame {a.keyframe}: {e}") from None
        pictures, placed = [t.marker for t in taken], [t.homography for t in taken]
        names = a.marker_out or [f"corners {k + 1}" if len(a.corners) > 1 else "corners"
                                 for k in range(len(a.corners))]
        meta["corners"] = [c.tolist() for c in a.corners]
    else:
        pictures, placed, names = [load_image(m) for m in a.marker], [], list(a.marker)
    fixes = check_fixes(fixes_from(a.fix), frames, a.video)
    if fixes and len(pictures) > 1:
        raise ValueError("--fix places one marker's corners: track one marker at a time to fix it")
    if any(f.index == a.keyframe for f in fixes):
        raise ValueError(f"--fix: frame {a.keyframe} is the keyframe, where the track starts (give its corners "
                         "with --corners, or fix another frame)")
    if a.keyframe or a.corners:
        meta["keyframe"] = a.keyframe
    if fixes:
        meta["fixes"] = [{"frame": f.index, "corners": f.corners.tolist()} for f in fixes]
    hw = pictures[0].shape[:2]
    keys = Keys.of(a.keyframe, placed, [{f.index: f.homography(hw) for f in fixes}] if fixes else [])
    return Markers(pictures, names, keys, meta)


# What each data output holds, and the suffixes that say so.
DATA_SUFFIXES = {"-o": ((".json",), "a track file (-o)"), "--csv": ((".csv",), "a --csv of corner pins"),
                 "--maps": ((".npz",), "a --maps archive"), "--report": ((".html", ".htm"), "a --report page")}


def _check_outputs(a, photo: bool, media=(), others=()):
    """Before any work: every output against the inputs and the others, its folder
    writable, and its suffix one what it receives (a picture, a video, a track file, CSV,
    a map archive) can be written in. The --marker-out pictures are checked with them."""
    from nm_core.cli import check_device
    from nm_core.images import check_image_output
    from nm_core.matchers import uses_network
    from nm_core.outputs import check_outputs, check_suffix

    from .video import check_video_output

    from .exports import check_exports

    pictures = [(o, "--marker-out") for o in getattr(a, "marker_out", None) or ()]
    check_outputs([(o, "-o" if what == "output" else what) for o, what in (*media, *others, *pictures)],
                  inputs=_inputs(a), overwrite=a.overwrite)
    for o, what in pictures:
        check_image_output(o, what)
    if a.export:
        count = len(a.marker or a.corners or ())
        exported = check_exports(a.output, set(a.export), count, inputs=_inputs(a), overwrite=a.overwrite)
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


def _report(a, verb: str, tallies: list, frames: int, output: str, names: list[str] | None = None) -> int:
    """One line per marker; exit 3 (with a warning) when a marker was never found."""
    names = names or a.marker
    many = len(names) > 1
    for name, t in zip(names, tallies):
        who = f" {name}:" if many else ""
        print(f"{a.video}:{who} {verb} {t.seen} of {frames} {'frames' if frames != 1 else 'frame'}"
              f"{_checks(t)} -> {output}")
    missing = [name for name, t in zip(names, tallies) if t.seen == 0]
    for name in missing:
        log.warning(f"the marker {name} was not found in {a.video}")
    return 3 if missing else 0


def _render_options(a):
    from .options import RenderOptions

    from .occlusion import NetworkJudge

    judge = NetworkJudge(a.weights, a.device) if a.occlusion == "on" and a.occlusion_check == "network" else None
    return RenderOptions(planar=a.planar, relight=a.relight == "on", occlusion=a.occlusion == "on",
                         motion_blur=a.motion_blur == "on", grain=a.grain == "on", judge=judge)


def _camera(a, width: int, exported: bool = True):
    """How the camera is solved, from the options (``exported``: only for --export camera, as
    on track; ar always solves one)."""
    from .camera import CameraConfig

    if (a.focal_mm is None) != (a.sensor_mm is None):
        raise ValueError("--focal-mm and --sensor-mm go together (or give --focal in pixels)")
    if a.focal is not None and a.focal_mm is not None:
        raise ValueError("give --focal or --focal-mm with --sensor-mm, not both")
    if exported and "camera" not in a.export and (a.focal, a.focal_mm, a.marker_width) != (None, None, 1.0):
        raise ValueError("--focal, --focal-mm, --sensor-mm and --marker-width are for --export camera")
    focal = a.focal if a.focal_mm is None else a.focal_mm / a.sensor_mm * width
    return CameraConfig(focal=focal, marker_width=a.marker_width)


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

    photo = is_image(a.video)
    if photo:
        image = load_image(a.video)
        fps, (w, h), frames = 1.0, image.shape[1::-1], 1
    else:
        from .video import probe

        info = probe(a.video)
        image, fps, w, h, frames = None, info.fps, info.width, info.height, info.frames
    _check_outputs(a, photo, media=((a.debug, "--debug"),),
                   others=((a.output, "-o"), (a.csv, "--csv"), (a.maps, "--maps"), (a.report, "--report")))
    m = _markers(a, frames, image)
    matcher = _matcher(a)
    meta = {"video": a.video, "method": matcher.name, "fps": fps, "size": [w, h],
            "convention": "pixel centres at integer coordinates, x right, y down; "
                          "homography maps marker pixels to frame pixels", **m.meta}
    files = TrackFiles(a.output, csv=a.csv, maps=a.maps, stride=a.stride, debug=a.debug,
                       exports=_exports(a), report=a.report, camera=_camera(a, w))
    inputs = (*(a.marker or ()), *_fix_files(a))
    run = _run_options(a, (a.video, *inputs) if photo else inputs)
    with _landing(a, m, run):
        if photo:
            r = save_track_image(image, m.pictures, matcher, files, meta, names=m.names, run=run,
                                 placed=m.keys.placed)
        else:
            r = save_track(a.video, m.pictures, matcher, files, meta, names=m.names, run=run, keys=m.keys)
    return _report(a, "marker visible in", r.tallies, r.frames, a.output, m.names)


def cmd_insert_ad(a) -> int:
    from nm_core import load_image
    from nm_core.images import is_image

    from .pipeline import insert_ad, save_insert_ad_image
    from .tracker import Tally

    count = len(a.marker or a.corners or ())
    if count != len(a.ad):
        per = "--corners" if a.corners else "--marker"
        raise ValueError(f"give one --ad per {per} ({count} {'--corners' if a.corners else 'markers'}, "
                         f"{len(a.ad)} ads)")
    ads = [load_image(x) for x in a.ad]
    render = _render_options(a)
    inputs = (*(a.marker or ()), *a.ad, *_fix_files(a))
    if is_image(a.video):  # a photo: image in, image out
        if a.export:
            raise ValueError(f"{a.video}: --export is for videos (a photo's placement: markeredit track "
                             f"{a.video} --marker ... --export ...)")
        photo = load_image(a.video)
        _check_outputs(a, True, media=((a.output, "output"), (a.debug, "--debug")))
        m = _markers(a, 1, photo)
        run = _run_options(a, (a.video, *inputs))
        with _landing(a, m, run):
            r = save_insert_ad_image(photo, m.pictures, ads, a.output, _matcher(a), fit=a.fit, render=render,
                                     debug=a.debug, run=run, placed=m.keys.placed)
        return _report(a, "ad inserted in", [Tally.of([s]) for s in r.states], 1, a.output, m.names)
    from .video import probe

    info = probe(a.video)
    _check_outputs(a, False, media=((a.output, "output"), (a.debug, "--debug")))
    m = _markers(a, info.frames)
    run = _run_options(a, inputs)
    with _landing(a, m, run):
        r = insert_ad(a.video, m.pictures, ads, a.output, _matcher(a), fit=a.fit, render=render, debug=a.debug,
                      run=run, exports=_exports(a), keys=m.keys)
    return _report(a, "ad inserted in", r.tallies, r.frames, a.output, m.names)


def cmd_ar(a) -> int:
    from nm_core.images import is_image

    from .ar import ARConfig, render_ar
    from .model3d import load_model
    from .video import probe

    if is_image(a.video):
        raise ValueError(f"{a.video}: ar is for videos (the camera is solved over a clip's frames)")
    info = probe(a.video)
    _check_outputs(a, False, media=((a.output, "output"), (a.debug, "--debug")))
    if len(a.marker or a.corners or ()) != 1:
        raise ValueError("ar stands the model on one marker: give one --marker (or one --corners)")
    model = load_model(a.model) if a.model else None
    config = ARConfig(scale=a.scale, offset=a.offset, shadow=a.shadow == "on", motion_blur=a.motion_blur == "on",
                      occlusion=a.occlusion == "on", relight=a.relight == "on")
    m = _markers(a, info.frames)
    inputs = (*(a.marker or ()), *((a.model,) if a.model else ()), *_fix_files(a))
    run = _run_options(a, inputs)
    with _landing(a, m, run):
        r = render_ar(a.video, m.pictures[0], a.output, _matcher(a), model, config, camera=_camera(a, info.width, exported=False),
                      run=run, keys=m.keys, debug=a.debug, exports=_exports(a))
    return _report(a, "model drawn in", r.tallies, r.frames, a.output, m.names)


def _landing(a, m: Markers, run):
    """The command's block, whose outputs land together with the markers taken from
    --corners that --marker-out saves."""
    from .pipeline import landing_with

    return landing_with(list(zip(a.marker_out or (), m.pictures)), run)


def cmd_propagate(a) -> int:
    from nm_core.images import is_image, load_layer

    from .anchors import check_fixes, fixes_from
    from .edits import Edit
    from .pipeline import propagate
    from .video import probe

    if a.region and len(a.region) != len(a.marker):
        raise ValueError(f"give one --region per --marker, or none ({len(a.marker)} edits, "
                         f"{len(a.region)} regions)")
    if a.corners and a.region:
        raise ValueError("give the surfaces as --region boxes or as --corners, not both")
    if a.corners and len(a.corners) != len(a.marker):
        raise ValueError(f"give one --corners per --marker, or none ({len(a.marker)} edits, "
                         f"{len(a.corners)} --corners)")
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
    fixes = check_fixes(fixes_from(a.fix), info.frames, a.video)
    if fixes and len(a.marker) > 1:
        raise ValueError("--fix places one surface's corners: propagate one edit at a time to fix it")
    if any(f.index == a.keyframe for f in fixes):
        raise ValueError(f"--fix: frame {a.keyframe} is the keyframe, where the edit is drawn (give its surface "
                         "with --corners)")
    regions = a.region or [None] * len(layers)
    corners = a.corners or [None] * len(layers)
    edits = [Edit(rgb, alpha, region, name, c)
             for (rgb, alpha), region, name, c in zip(layers, regions, a.marker, corners)]
    r = propagate(a.video, edits, a.output, _matcher(a), keyframe=a.keyframe, render=_render_options(a),
                  debug=a.debug, run=_run_options(a, (*a.marker, *_fix_files(a))), exports=_exports(a),
                  fixes=[fixes] if fixes else ())
    return _report(a, "edit carried to", r.tallies, r.frames, a.output)


def cmd_studio(a) -> int:
    import webbrowser

    from .studio import open_studio
    from .studio.server import serve
    from .video import probe

    probe(a.video)
    with open_studio(a.video, a.project, a.port, a.method) as server:
        def ready(url: str) -> None:
            # the first line of the real stdout, at once: what a command prints is held until
            # it ends, and this one ends when it is stopped
            sys.__stdout__.write(url + "\n")
            sys.__stdout__.flush()
            if not a.no_browser:
                webbrowser.open(url)

        try:
            serve(server, ready)
        except KeyboardInterrupt:
            pass
    print("studio stopped")
    return 0


def cmd_batch(a) -> int:
    from .batch import BatchOptions, format_summary, run_batch

    r = run_batch(a.jobs_file, BatchOptions(jobs=a.jobs, engine=a.engine, address=a.address, logs=a.logs,
                                            force=a.force, quiet=a.quiet))
    print(format_summary(r.results))
    print(f"summary: {r.summary}")
    if r.interrupted:
        log.error(f"interrupted: the jobs that finished are in {r.summary}; run the batch again to go on")
    return r.exit_code


COMMANDS = {"track": cmd_track, "insert-ad": cmd_insert_ad, "propagate": cmd_propagate, "ar": cmd_ar,
            "studio": cmd_studio, "batch": cmd_batch}


def main(argv: list[str] | None = None) -> int:
    from nm_core.cli import dispatch

    return dispatch("markeredit", build_parser(), COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
