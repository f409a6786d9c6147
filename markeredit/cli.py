"""The ``markeredit`` command line: it parses and reports; markeredit.pipeline does the work."""
from __future__ import annotations

import argparse
import sys

EXAMPLES = """examples:
  markeredit track clip.mp4 --marker poster.png -o track.json --csv corners.csv
"""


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
    t.add_argument("--method", default="sift-h", help="nm_core method (default sift-h)")
    t.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def cmd_track(a) -> int:
    from nm_core import load_image, load_matcher
    from nm_core.outputs import atomic_output, check_output

    from .pipeline import track_video
    from .track import tracks_to_csv, tracks_to_json
    from .video import probe

    marker = load_image(a.marker)
    info = probe(a.video)
    outs = [o for o in (a.output, a.csv) if o]
    for o in outs:
        check_output(o, inputs=(a.video, a.marker), overwrite=a.overwrite)
    matcher = load_matcher(a.method)
    tracks = list(track_video(a.video, marker, matcher, progress=not a.quiet))
    meta = {"video": a.video, "marker": a.marker, "method": a.method, "fps": info.fps,
            "size": [info.width, info.height], "marker_size": [marker.shape[1], marker.shape[0]],
            "convention": "pixel centres at integer coordinates, x right, y down; "
                          "homography maps marker pixels to frame pixels"}
    with atomic_output(a.output, inputs=(a.video, a.marker), overwrite=a.overwrite) as tmp:
        tmp.write_text(tracks_to_json(meta, tracks))
    if a.csv:
        with atomic_output(a.csv, inputs=(a.video, a.marker), overwrite=a.overwrite) as tmp:
            tmp.write_text(tracks_to_csv(tracks))
    seen = sum(t.visible for t in tracks)
    print(f"{a.video}: marker visible in {seen} of {len(tracks)} frames -> {a.output}")
    if seen == 0:
        print(f"markeredit: warning: the marker was not found in any frame of {a.video}", file=sys.stderr)
        return 3
    return 0


COMMANDS = {"track": cmd_track}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("markeredit: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, RuntimeError) as e:
        print(f"markeredit: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
