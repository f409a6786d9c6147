"""The ``markeredit`` command line: it parses and reports; markeredit.pipeline does the work."""
from __future__ import annotations

import argparse
import sys

EXAMPLES = """examples:
  markeredit track clip.mp4 --marker poster.png -o track.json --csv corners.csv
  markeredit insert-ad clip.mp4 --marker poster.png --ad my_ad.png -o out.mp4 --fit cover
  markeredit propagate clip.mp4 --marker frame0_edited.png --keyframe 0 -o out.mp4
"""


def _region(text: str) -> tuple[int, int, int, int]:
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"region must be x,y,w,h in pixels, not {text!r}")
    return x, y, w, h


def _common(p: argparse.ArgumentParser, default_method: str) -> None:
    p.add_argument("--method", default=default_method, help=f"nm_core method (default {default_method})")
    p.add_argument("--weights", help="MarkerNet checkpoint for the neural methods")
    p.add_argument("--device", default="cpu", help="cpu, cuda ... (neural methods)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _video_out(p: argparse.ArgumentParser) -> None:
    p.add_argument("--crf", type=int, default=18, help="H.264 quality, 0 (lossless) to 51 (default 18)")
    p.add_argument("--planar", action="store_true", help="follow the homography only, not bends")
    p.add_argument("--debug", help="also write a debug video: tracked outline, confidence, frame number")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="markeredit", description="Edit videos through marker "
                                "correspondence.", epilog=EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("track", help="export the marker's position in every frame",
                       epilog="example: markeredit track clip.mp4 --marker poster.png -o track.json")
    t.add_argument("video")
    t.add_argument("--marker", required=True, help="picture of the marker")
    t.add_argument("-o", "--output", required=True, help="track file (.json)")
    t.add_argument("--csv", help="also write corner pins as CSV")
    t.add_argument("--maps", help="also write the dense maps (.npz) at a reduced stride")
    t.add_argument("--stride", type=int, default=8, help="marker pixels between saved map samples (default 8)")
    _common(t, "sift-h")

    a = sub.add_parser("insert-ad", help="replace the marker by another picture in every frame",
                       epilog="example: markeredit insert-ad clip.mp4 --marker poster.png --ad ad.png -o out.mp4\n"
                              "         markeredit insert-ad photo.jpg --marker cover.png --ad ad.png -o photo_ad.png")
    a.add_argument("video", help="a video, or a photo (image in, image out)")
    a.add_argument("--marker", required=True, help="picture of the marker to replace")
    a.add_argument("--ad", required=True, help="picture to put in its place")
    a.add_argument("-o", "--output", required=True, help="output video (.mp4)")
    a.add_argument("--fit", default="stretch", choices=("stretch", "contain", "cover"),
                   help="when the aspect ratios differ: stretch (default), contain or cover")
    a.add_argument("--relight", default="on", choices=("on", "off"),
                   help="give the ad the light the marker is under (default on)")
    _video_out(a)
    _common(a, "sift-h")

    g = sub.add_parser("propagate", help="carry an edit of one frame to the whole video",
                       epilog="example: markeredit propagate clip.mp4 --marker frame0_edited.png -o out.mp4")
    g.add_argument("video")
    g.add_argument("--marker", required=True,
                   help="frame N after editing, or an RGBA layer of the frame's size")
    g.add_argument("--keyframe", type=int, default=0, help="the edited frame's index (default 0)")
    g.add_argument("--region", type=_region, help="x,y,w,h of the surface to track (default: around the edit)")
    g.add_argument("-o", "--output", required=True, help="output video (.mp4)")
    _video_out(g)
    _common(g, "sift-h")
    return p


def _matcher(a):
    from nm_core import load_matcher

    return load_matcher(a.method, weights=a.weights, device=a.device)


def _check_outputs(a, *outs):
    from nm_core.outputs import check_output

    for o in outs:
        if o:
            check_output(o, inputs=(a.video, a.marker, getattr(a, "ad", None)), overwrite=a.overwrite)


def cmd_track(a) -> int:
    from nm_core import load_image

    from .pipeline import save_track
    from .video import probe

    marker = load_image(a.marker)
    info = probe(a.video)
    _check_outputs(a, a.output, a.csv, a.maps)
    meta = {"video": a.video, "marker": a.marker, "method": a.method, "fps": info.fps,
            "size": [info.width, info.height], "marker_size": [marker.shape[1], marker.shape[0]],
            "convention": "pixel centres at integer coordinates, x right, y down; "
                          "homography maps marker pixels to frame pixels"}
    r = save_track(a.video, marker, _matcher(a), a.output, meta, csv=a.csv, maps=a.maps, stride=a.stride,
                   overwrite=a.overwrite, progress=not a.quiet, inputs=(a.marker,))
    print(f"{a.video}: marker visible in {r.visible} of {r.frames} frames -> {a.output}")
    return _report_unseen(a, r.visible)


def _report_unseen(a, seen: int) -> int:
    if seen == 0:
        print(f"markeredit: warning: the marker was not found in {a.video}", file=sys.stderr)
        return 3
    return 0


def cmd_insert_ad(a) -> int:
    from nm_core import load_image

    from .composite import debug_frame
    from nm_core.images import is_image

    from .pipeline import insert_ad, insert_ad_image
    from .video import probe

    marker, ad = load_image(a.marker), load_image(a.ad)
    if is_image(a.video):  # a photo: image in, image out
        from nm_core.images import save_image
        from nm_core.outputs import atomic_output

        photo = load_image(a.video)
        _check_outputs(a, a.output, a.debug)
        out, s = insert_ad_image(photo, marker, ad, _matcher(a), fit=a.fit, planar=a.planar,
                                 relight=a.relight == "on")
        with atomic_output(a.output, inputs=(a.video, a.marker, a.ad), overwrite=a.overwrite) as t:
            save_image(t, out)
        if a.debug:
            with atomic_output(a.debug, inputs=(a.video, a.marker, a.ad), overwrite=a.overwrite) as t:
                save_image(t, debug_frame(photo, s, marker.shape[:2], a.planar))
        print(f"{a.video}: ad {'inserted' if s.visible else 'not inserted'} -> {a.output}")
        return _report_unseen(a, int(s.visible))
    probe(a.video)
    _check_outputs(a, a.output, a.debug)
    r = insert_ad(a.video, marker, ad, a.output, _matcher(a), fit=a.fit, planar=a.planar,
                  relight=a.relight == "on", crf=a.crf,
                  overwrite=a.overwrite, progress=not a.quiet, inputs=(a.marker, a.ad), debug=a.debug)
    print(f"{a.video}: ad inserted in {r.visible} of {r.frames} frames -> {a.output}")
    return _report_unseen(a, r.visible)


def cmd_propagate(a) -> int:
    from nm_core.images import load_layer

    from .pipeline import propagate
    from .video import probe

    rgb, alpha = load_layer(a.marker)
    probe(a.video)
    _check_outputs(a, a.output, a.debug)
    r = propagate(a.video, rgb, a.output, _matcher(a), keyframe=a.keyframe, edit_alpha=alpha,
                  region=a.region, planar=a.planar, crf=a.crf, overwrite=a.overwrite,
                  progress=not a.quiet, inputs=(a.marker,), debug=a.debug)
    print(f"{a.video}: edit carried to {r.visible} of {r.frames} frames -> {a.output}")
    return _report_unseen(a, r.visible)


COMMANDS = {"track": cmd_track, "insert-ad": cmd_insert_ad, "propagate": cmd_propagate}


def main(argv: list[str] | None = None) -> int:
    from nm_core.cli import dispatch

    return dispatch("markeredit", build_parser(), COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
