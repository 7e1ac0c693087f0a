"""`dqi synth --out DIR --n N [--seed S] [--size WxH] [--workers N] [--weather NAMES]`.

Frame i depends only on (seed, i), so a rerun resumes exactly (frames already written are kept) and
needs no `--restart`.
"""

from __future__ import annotations

import argparse

from dqi._util.arguments import add_out, add_workers
from dqi._util.images import parse_size


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_out(parser, "DIR", "output folder (KITTI layout: image_2/, label_2/, calib/, attributes.csv); a rerun "
                           "resumes")
    parser.add_argument("--n", type=int, metavar="N", required=True, help="number of scenes")
    parser.add_argument("--seed", type=int, metavar="N", default=0,
                        help="world seed; frame i depends only on (seed, i)")
    parser.add_argument("--size", metavar="WxH", default="1242x375", help="image size WIDTHxHEIGHT (KITTI's)")
    add_workers(parser, "processes (the output does not depend on it); auto: every core")
    parser.add_argument("--weather", metavar="NAMES",
                        help="draw each scene's weather from these comma-separated names instead of the world's own "
                             "(clear, overcast, rain, foggy: fog rendered by depth); the scenes are otherwise the same")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output
    from dqi._util.parallel import default_workers
    from dqi.synth.writer import generate

    check_output(args.out, "dir")
    size = parse_size(args.size)
    workers = args.workers or default_workers()
    weathers = None
    if args.weather is not None:  # an empty --weather '' is an error of generate(), not the default
        aliases = {"rainy": "rain"}  # BDD100K's word, as attributes.csv writes it
        weathers = tuple(aliases.get(name.strip(), name.strip()) for name in args.weather.split(",") if name.strip())
    rows = generate(args.out, args.n, args.seed, size=size, workers=workers, progress=not args.no_progress,
                    weathers=weathers)
    objects = sum(int(row["n_objects"]) for row in rows)
    print(f"dqi synth: {len(rows)} scenes ({objects} labelled objects) in {args.out}")
    return 0
