"""`dqi synth --out DIR --n N [--seed S] [--size WxH] [--workers N] [--weather NAMES]`, and with `--drive`
(`[--seconds A:B] [--clean-share X]`) N drives in time in KITTI's tracking layout (`dqi.synth.drive`).

Frame i depends only on (seed, i) (a drive's frame on (seed, drive, frame) and the drive settings), so a rerun
resumes exactly (frames already written are kept) and needs no `--restart`.
"""

from __future__ import annotations

import argparse

from dqi._util.arguments import add_out, add_workers, parse_range
from dqi._util.images import parse_size
from dqi.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_out(parser, "DIR", "output folder (KITTI layout: image_2/, label_2/, calib/, attributes.csv; with --drive "
                           "KITTI's tracking layout under training/); a rerun resumes")
    parser.add_argument("--n", type=int, metavar="N", required=True, help="number of scenes (with --drive: of drives)")
    parser.add_argument("--seed", type=int, metavar="N", default=0,
                        help="world seed; frame i depends only on (seed, i)")
    parser.add_argument("--size", metavar="WxH", default="1242x375", help="image size WIDTHxHEIGHT (KITTI's)")
    add_workers(parser, "processes (the output does not depend on it); auto: every core")
    parser.add_argument("--weather", metavar="NAMES",
                        help="draw each scene's weather from these comma-separated names instead of the world's own "
                             "(clear, overcast, rain, foggy: fog rendered by depth); the scenes are otherwise the same")
    parser.add_argument("--drive", action="store_true",
                        help="N drives in time instead of N still scenes: sequences at 10 frames/s in KITTI's tracking "
                             "layout (training/image_02/, label_02/ with track ids, calib/), with failure episodes "
                             "(fog, dusk, rain, tunnel exit, lens dirt or drops, noise, motion blur) on a share of "
                             "them, listed in training/schedule.csv (docs/synth.md)")
    parser.add_argument("--seconds", metavar="A:B",
                        help="with --drive: each drive's length in seconds, drawn uniformly from A to B (30:120 when "
                             "not given)")
    parser.add_argument("--clean-share", type=float, metavar="X",
                        help="with --drive: the share of drives without failure episodes (0.5 when not given)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output
    from dqi._util.parallel import default_workers
    from dqi.synth.writer import generate

    check_output(args.out, "dir")
    size = parse_size(args.size)
    workers = args.workers or default_workers()
    if args.drive:
        return _drives(args, size, workers)
    for flag, value in (("--seconds", args.seconds), ("--clean-share", args.clean_share)):
        if value is not None:
            raise ConfigError(f"{flag} needs --drive (it sets the drives in time)")
    weathers = None
    if args.weather is not None:  # an empty --weather '' is an error of generate(), not the default
        aliases = {"rainy": "rain"}  # BDD100K's word, as attributes.csv writes it
        weathers = tuple(aliases.get(name.strip(), name.strip()) for name in args.weather.split(",") if name.strip())
    rows = generate(args.out, args.n, args.seed, size=size, workers=workers, progress=not args.no_progress,
                    weathers=weathers)
    objects = sum(int(row["n_objects"]) for row in rows)
    print(f"dqi synth: {len(rows)} scenes ({objects} labelled objects) in {args.out}")
    return 0


def _drives(args: argparse.Namespace, size: tuple[int, int], workers: int) -> int:
    from dqi.synth.drive import DEFAULT_CLEAN_SHARE, DEFAULT_SECONDS, DriveSettings, generate_drives

    if args.weather is not None:
        raise ConfigError("--weather is for still scenes; a drive's weather changes with its failure episodes "
                          "(drop --weather or --drive)")
    seconds = DEFAULT_SECONDS if args.seconds is None else parse_range(args.seconds, "--seconds", "e.g. 30:120")
    settings = DriveSettings(seed=args.seed, size=size, seconds=seconds,
                             clean_share=DEFAULT_CLEAN_SHARE if args.clean_share is None else args.clean_share)
    drives = generate_drives(args.out, args.n, settings, workers=workers, progress=not args.no_progress)
    frames = sum(drive.frames for drive in drives)
    episodes = sum(len(drive.episodes) for drive in drives)
    print(f"dqi synth --drive: {len(drives)} drives ({frames} frames, {frames / settings.fps / 60:.1f} min; "
          f"{episodes} failure episodes on {sum(not drive.clean for drive in drives)} drives) in {args.out}")
    return 0
