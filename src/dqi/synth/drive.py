"""Drives in time: `dqi synth --drive`, sequences at 10 frames/s in KITTI's tracking layout.

A drive is the ego car driving down a long straight street for 30-120 s (`--seconds A:B`): the static world
(buildings, trees, poles, parked cars, lane markings, junctions) is laid out along the road once and moves
past as the ego advances; cars, vans, trucks and buses drive in their lanes (some oncoming) at their own
speeds, following each other (the intelligent driver model), overtaking the ego or overtaken by it;
cyclists ride on the cycle track and pedestrians walk on the sidewalks. A share of the drives (`--clean-share`)
stays clean; on the others, failure episodes happen in time (below). Drive i depends only on (seed, i) and
the settings, frame f of it only on the drive and f: a rerun resumes, a larger `--n` adds drives.

Layout (DIR is `--out`):

    DIR/synth.json                          generator, version, seed, size, seconds, clean share, fps, drives
    DIR/training/image_02/DDDD/FFFFFF.png   frame FFFFFF (6 digits, from 0) of drive DDDD (4 digits, from 0)
    DIR/training/label_02/DDDD.txt          KITTI tracking labels of drive DDDD: every object of every frame
    DIR/training/calib/DDDD.txt             KITTI tracking calib: P0-P3 the camera, R_rect / Tr_velo_cam /
                                            Tr_imu_velo identity
    DIR/training/drives.csv                 one row per drive
    DIR/training/schedule.csv               one row per failure episode (clean drives have none)
    DIR/.frames/DDDD/FFFFFF.txt             one frame's label lines, written before its image: what a rerun
                                            keeps; label_02/DDDD.txt is made from them when the drive is done

`label_02/DDDD.txt`: one line per object per frame, frames in order, 17 space-separated fields as the KITTI
tracking devkit has them: frame, track_id, type, truncated, occluded, alpha, left, top, right, bottom
(pixels), h, w, l (metres), x, y, z (camera coordinates, metres), rotation_y. The last 15 are those of
`dqi synth`'s object labels (docs/synth.md: types, truncation as a float in [0, 1], occlusion 0-2 from the
id map, DontCare ignore regions). A track id is the object's number in its drive's world: the same object
keeps it in every frame it is seen in (also when it leaves the view and comes back); ids are not
consecutive. DontCare lines have track id -1 (and the -1 / -10 / -1000 placeholders).

`drives.csv` columns: drive (DDDD), frames, fps, seconds (frames / fps), clean (1: no episode), seed (the
world seed), timeofday and weather (at the start), ego_speed (mean, m/s), lanes (driving lanes).

`schedule.csv` columns, one row per episode, in drive then time order:

    drive            DDDD
    episode          its number within the drive, from 0
    kind             fog, dusk, rain, tunnel_exit, lens_dirt, lens_drops, noise_burst, motion_blur
    start_frame      the first frame the episode touches
    end_frame        the last frame it touches (inclusive)
    start_s, end_s   start_frame / fps and end_frame / fps (frame f is at f / fps seconds)
    severity         peak severity in [0, 1]
    ramp_in_frames   frames over which it ramps in
    ramp_out_frames  frames over which it ramps out (0 for a dusk episode, which lasts to the drive's end)

The intensity of an episode at frame f is 0 outside [start_frame, end_frame] and
min(1, (f - start_frame + 1) / (ramp_in_frames + 1), (end_frame - f + 1) / (ramp_out_frames + 1)) inside it
(`dqi.datasets.kitti_tracking.Episode.intensity`); the effect at intensity w of an episode of severity s:

    fog          a fog bank, fog by depth (the renderer's fog_visibility): visibility 3.912 / (w beta),
                 beta = 3.912 / V, V = 250 m x (10 / 250)^s (s = 1: 10 m)
    dusk         dusk to night: the frame blends day -> dusk -> night (or dusk -> night) with w, the exposure
                 falls by 1.6 s w stops and the sensor noise rises by 6 s w; lasts to the drive's end
    rain         rain onset: the frame blends to the renderer's rain with w, spray and haze shorten the view
                 (fog by depth of visibility 600 m x (60 / 600)^s / w), and dqi.synth.artifacts' rain at
                 c = s w (streaks, blur, darkening)
    tunnel_exit  over-exposure at a tunnel exit: exposure + (1 + 2.6 s) w stops (fast in, the camera adapting out)
    lens_dirt    dirt on the lens: 10 + 40 s dark soft blotches of radius up to (0.1 + 0.2 s) H, each fading in
                 as w passes its turn
    lens_drops   drops on the lens: 12 + 50 s discs of radius up to (0.08 + 0.12 s) H that blur and brighten
                 what is behind them, likewise
    noise_burst  sensor noise sigma + 48 s w (the renderer's noise)
    motion_blur  motion blur (the renderer's) of (8 + 60 s) w pixels at 1242 px width (scaled), and
                 dqi.synth.artifacts' speed at c = s w

Episodes of a drive never overlap; a dusk episode, when there is one, is the last.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from dqi._util.files import write_atomic
from dqi._util.images import check_size
from dqi._util.journal import check_settings, read_manifest
from dqi._util.parallel import limit_threads, map_blocks
from dqi.datasets.kitti_tracking import Episode
from dqi.errors import ConfigError, DataError
from dqi.synth import artifacts
from dqi.synth.drive_world import World, build_world
from dqi.synth.render import ObjectLabel, render_scene
from dqi.synth.scene import _CLOUDS, KITTI_SIZE, Camera
from dqi.synth.writer import _PNG, check_count

FPS = 10
DRIVE_VERSION = "2"  # bump when the same (seed, drive, frame, settings) would draw another frame
KINDS = ("fog", "dusk", "rain", "tunnel_exit", "lens_dirt", "lens_drops", "noise_burst", "motion_blur")
SCHEDULE_COLUMNS = ("drive", "episode", "kind", "start_frame", "end_frame", "start_s", "end_s", "severity",
                    "ramp_in_frames", "ramp_out_frames")
DRIVE_COLUMNS = ("drive", "frames", "fps", "seconds", "clean", "seed", "timeofday", "weather", "ego_speed", "lanes")
DEFAULT_SECONDS = (30.0, 120.0)
DEFAULT_CLEAN_SHARE = 0.5
MAX_DRIVES = 10_000  # four-digit sequence names
MAX_SECONDS = 3600.0
LABEL_RANGE = 70.0  # metres: objects farther away are DontCare (KITTI: "too far away from the laser scanner")
SEVERITY = (0.3, 1.0)  # an episode's peak severity is drawn uniformly from this range
EPISODE_EVERY = 22.0  # seconds of drive per episode, on average (1-4 a drive)

# seconds: (ramp in, hold, ramp out), each drawn uniformly from its range; a dusk holds to the drive's end
_DURATIONS = {
    "fog": ((2.0, 5.0), (6.0, 15.0), (2.0, 5.0)),
    "dusk": ((8.0, 20.0), (8.0, 8.0), (0.0, 0.0)),
    "rain": ((3.0, 8.0), (8.0, 20.0), (3.0, 8.0)),
    "tunnel_exit": ((0.1, 0.3), (0.3, 1.5), (2.0, 5.0)),
    "lens_dirt": ((2.0, 6.0), (5.0, 15.0), (0.3, 1.0)),
    "lens_drops": ((1.0, 4.0), (5.0, 12.0), (0.3, 1.0)),
    "noise_burst": ((0.1, 0.5), (1.0, 5.0), (0.1, 0.5)),
    "motion_blur": ((1.0, 3.0), (3.0, 10.0), (1.0, 3.0)),
}
_LEAD, _GAP, _TAIL = 8.0, 6.0, 3.0  # seconds clean before the first episode, between two, after the last


@dataclass(frozen=True)
class DriveSettings:
    """What a folder of drives is made with (its synth.json); drive i depends on these and i alone."""

    seed: int
    size: tuple[int, int] = KITTI_SIZE
    seconds: tuple[float, float] = DEFAULT_SECONDS
    clean_share: float = DEFAULT_CLEAN_SHARE
    fps: int = FPS

    def check(self) -> DriveSettings:
        check_count("seed", self.seed)
        width, height = check_size(*(int(v) for v in self.size))
        low, high = (float(v) for v in self.seconds)
        if not (0.1 <= low <= high <= MAX_SECONDS):
            raise ConfigError(f"--seconds must be A:B with 0.1 <= A <= B <= {MAX_SECONDS:g}, got {low:g}:{high:g}")
        share = float(self.clean_share)
        if not 0.0 <= share <= 1.0:
            raise ConfigError(f"--clean-share must be in [0, 1], got {share:g}")
        return DriveSettings(int(self.seed), (width, height), (low, high), share, int(self.fps))

    def manifest(self) -> dict:
        return {"generator": "dqi.synth.drive", "version": DRIVE_VERSION, "seed": self.seed,
                "size": list(self.size), "seconds": list(self.seconds), "clean_share": self.clean_share,
                "fps": self.fps}


@dataclass(frozen=True)
class Drive:
    """One drive: its world, its look at the start and its failure episodes."""

    index: int
    settings: DriveSettings
    world: World
    look: dict  # timeofday, weather, clouds, exposure, noise, blur_angle, world_seed
    episodes: tuple[Episode, ...]

    @property
    def sequence(self) -> str:
        return f"{self.index:04d}"

    @property
    def frames(self) -> int:
        return self.world.frames

    @property
    def clean(self) -> bool:
        return not self.episodes

    def row(self) -> dict[str, object]:
        fps = self.settings.fps
        return {"drive": self.sequence, "frames": self.frames, "fps": fps, "seconds": round(self.frames / fps, 1),
                "clean": int(self.clean), "seed": self.settings.seed, "timeofday": self.look["timeofday"],
                "weather": self.look["weather"], "ego_speed": round(self.world.ego_speed(fps), 2),
                "lanes": len(self.world.road.driving)}


def _look(rng: np.random.Generator) -> dict:
    timeofday = str(rng.choice(["day", "dusk", "night"], p=[0.7, 0.18, 0.12]))
    weather = str(rng.choice(["clear", "overcast", "rain"], p=[0.55, 0.35, 0.10]))
    return {"timeofday": timeofday, "weather": weather, "clouds": round(float(rng.uniform(*_CLOUDS[weather])), 3),
            "exposure": float(np.clip(rng.normal(0, 0.15), -0.4, 0.4)),
            "noise": float(rng.uniform(0.5, 3.0) * (2.2 if timeofday == "night" else 1.0)),
            "blur_angle": float(rng.normal(0, 3)), "world_seed": int(rng.integers(0, 2**31 - 1))}


def _schedule(rng: np.random.Generator, sequence: str, frames: int, fps: int, look: dict) -> tuple[Episode, ...]:
    """Non-overlapping episodes over a drive of `frames` frames (a dusk last, to the end)."""
    seconds = frames / fps
    allowed = [kind for kind in KINDS
               if not (kind in ("dusk", "tunnel_exit") and look["timeofday"] == "night")
               and not (kind == "rain" and look["weather"] == "rain")]
    count = int(np.clip(round(seconds / EPISODE_EVERY * rng.uniform(0.8, 1.4)), 1, 4))
    kinds = [str(k) for k in rng.choice(allowed, size=min(count, len(allowed)), replace=False)]
    kinds.sort(key=lambda kind: kind == "dusk")  # a dusk, if drawn, comes last
    spans = [[rng.uniform(*_DURATIONS[kind][part]) * fps for part in range(3)] for kind in kinds]
    severities = [round(float(rng.uniform(*SEVERITY)), 3) for _ in kinds]
    split = rng.dirichlet(np.ones(len(kinds) + 1))

    def needed() -> float:
        dusk = kinds[-1] == "dusk"
        return (_LEAD + _GAP * (len(kinds) - 1) + (0.0 if dusk else _TAIL)) * fps + sum(sum(s) for s in spans)

    while needed() > frames and len(kinds) > 1:  # what does not fit is left out, the first-drawn kept
        drop = len(kinds) - (2 if kinds[-1] == "dusk" else 1)
        del kinds[drop], spans[drop], severities[drop]
        split = np.delete(split, drop + 1)
    split = split / split.sum()
    dusk = kinds[-1] == "dusk"
    scale = 1.0
    if needed() > frames:  # a short drive: its one episode and the clean time around it shrink in proportion
        scale = frames / needed()
    lead, gap, tail = (max(0, int(v * scale)) for v in (_LEAD * fps, _GAP * fps, _TAIL * fps))
    spans = [[max(0, int(round(v * scale))) for v in span] for span in spans]
    free = frames - lead - gap * (len(kinds) - 1) - (0 if dusk else tail) - sum(max(1, sum(s)) for s in spans)
    free = max(0, free)
    extra = [int(v) for v in np.floor(split * free)]
    episodes = []
    frame = lead + extra[0]
    for index, (kind, (ramp_in, hold, ramp_out), severity) in enumerate(zip(kinds, spans, severities)):
        length = max(1, ramp_in + hold + ramp_out)
        if kind == "dusk":
            end, ramp_out = frames - 1, 0
        else:
            end = frame + length - 1
        if frame > frames - 1 or end > frames - 1:
            break
        episodes.append(Episode(sequence, index, kind, int(frame), int(end), severity, int(ramp_in), int(ramp_out),
                                float(fps)))
        frame = end + 1 + gap + extra[index + 1]
    return tuple(episodes)


@lru_cache(maxsize=2)
def build_drive(settings: DriveSettings, index: int) -> Drive:
    """Drive `index` of a folder made with `settings` (its world simulated once per process)."""
    rng = np.random.default_rng([settings.seed, index, 0xD21E])
    seconds = float(rng.uniform(*settings.seconds))
    frames = max(1, int(round(seconds * settings.fps)))
    rng.random()  # (the draw that once decided `clean`, kept so the drives' other draws stay)
    # clean or not: a golden-ratio sequence from the seed's own offset, so that of any first n drives the share
    # that is clean is within 1/n of clean_share (a coin per drive can leave 8 drives with 1 clean)
    offset = float(np.random.default_rng([settings.seed, 0xC1EA]).random())
    clean = bool((offset + index * 0.6180339887498949) % 1.0 < settings.clean_share)
    look = _look(rng)
    ego_speed = float(rng.uniform(8.0, 15.0))
    world = build_world(np.random.default_rng([settings.seed, index, 0x3071D]), frames, settings.fps, ego_speed)
    sequence = f"{index:04d}"
    episodes = () if clean else _schedule(np.random.default_rng([settings.seed, index, 0xE915]), sequence, frames,
                                          settings.fps, look)
    return Drive(index, settings, world, look, episodes)


# ------------------------------------------------------------------------------------------- a frame

def _stages(base: str, w: float) -> tuple[str, str, float]:
    """Dusk to night at intensity w: the two times of day blended and the weight of the second."""
    if base == "day":
        return ("day", "dusk", 2 * w) if w <= 0.5 else ("dusk", "night", 2 * w - 1)
    return "dusk", "night", w


def _blend(a: np.ndarray, b: np.ndarray, alpha: float) -> np.ndarray:
    return cv2.addWeighted(a, 1.0 - alpha, b, alpha, 0.0)


def _artifact(name: str, image: np.ndarray, c: float, rng: np.random.Generator) -> np.ndarray:
    """dqi.synth.artifacts' `name` at coefficient c on a BGR image (the artifacts speak RGB)."""
    if c <= 0.005:
        return image
    rgb = np.ascontiguousarray(image[:, :, ::-1])
    out = artifacts.apply(name, rgb, artifacts.sample_params(name, rgb.shape, min(1.0, c), rng))
    return np.ascontiguousarray(out[:, :, ::-1])


def _lens(image: np.ndarray, episode: Episode, w: float, settings: DriveSettings, index: int) -> np.ndarray:
    """Dirt or drops on the lens: soft blobs fixed to the image, each fading in as the intensity passes its turn."""
    h, wd = image.shape[:2]
    rng = np.random.default_rng([settings.seed, index, 0x1E25, episode.index])
    s = episode.severity
    drops = episode.kind == "lens_drops"
    count = int((12 + 50 * s) if drops else (10 + 40 * s))
    centres = rng.uniform(0, 1, (count, 2)) * (wd, h)
    radii = rng.uniform(0.03, 0.08 + 0.12 * s, count) * h if drops else rng.uniform(0.04, 0.10 + 0.20 * s, count) * h
    turns = rng.uniform(0.0, 0.8, count)
    opacity = rng.uniform(0.8, 1.0, count) if drops else rng.uniform(0.7, 1.0, count)
    alpha = np.clip((w - turns) / 0.2, 0.0, 1.0) * opacity
    mask = np.zeros((h, wd), np.float32)
    for (u, v), r, a in zip(centres, radii, alpha):
        if a > 0:
            cv2.circle(mask, (int(round(u * 16)), int(round(v * 16))), max(1, int(round(r * 16))), float(a), -1,
                       cv2.LINE_AA, 4)
    if not mask.any():
        return image
    mask = cv2.GaussianBlur(mask, (0, 0), max(1.0, 0.012 * h))[..., None]
    frame = image.astype(np.float32)
    if drops:  # a drop blurs, and lightens a little, what lies behind it
        cover = cv2.GaussianBlur(frame, (0, 0), max(1.5, 0.08 * h)) * np.float32(1.15) + np.float32(15.0)
    else:  # dirt: a dark brown film
        cover = np.broadcast_to(np.array((28.0, 38.0, 48.0), np.float32), frame.shape)
    return np.clip(frame * (1.0 - mask) + cover * mask, 0, 255).astype(np.uint8)


def render_frame(drive: Drive, frame: int) -> tuple[np.ndarray, list[tuple[int, ObjectLabel]]]:
    """Frame `frame` of `drive`: the (H, W, 3) uint8 BGR image and its labels with their track ids (-1 DontCare)."""
    settings = drive.settings
    if not 0 <= frame < drive.frames:
        raise ConfigError(f"drive {drive.sequence} has frames 0-{drive.frames - 1}, not {frame}")
    rng = np.random.default_rng([settings.seed, drive.index, frame])
    width, height = settings.size
    look = dict(drive.look, width=width, height=height, texture_seed=int(rng.integers(0, 2**31 - 1)),
                motion_blur=0.0, fog_visibility=0.0)
    scale = width / KITTI_SIZE[0]
    second: dict | None = None  # the other look of a blend, and its weight
    alpha = 0.0
    posts = []
    for episode in drive.episodes:
        w = episode.intensity(frame)
        if w <= 0:
            continue
        s, kind = episode.severity, episode.kind
        if kind == "fog":
            visibility = 250.0 * (10.0 / 250.0) ** s
            look["fog_visibility"] = round(visibility / w, 3)
        elif kind == "dusk":
            first, other, alpha = _stages(drive.look["timeofday"], w)
            look["timeofday"] = first
            look["exposure"] -= 1.6 * s * w
            look["noise"] += 6.0 * s * w
            second = {"timeofday": other}
        elif kind == "rain":  # the rain's look, its streaks, and spray and haze that shorten the view
            second, alpha = {"weather": "rain", "clouds": max(look["clouds"], 0.85)}, w
            look["fog_visibility"] = round(600.0 * (60.0 / 600.0) ** s / w, 3)
            posts.append(("rain", s * w))
        elif kind == "tunnel_exit":
            look["exposure"] += (1.0 + 2.6 * s) * w
        elif kind == "noise_burst":
            look["noise"] += 48.0 * s * w
        elif kind == "motion_blur":
            look["motion_blur"] = (8.0 + 60.0 * s) * w * scale
            posts.append(("speed", s * w))
        else:
            posts.append((episode, w))
    params, ids = drive.world.scene(frame, look)
    if second is not None and alpha >= 1.0:
        params, second = replace(params, **second), None
    image, labels = render_scene(params)
    if second is not None and alpha > 0.0:
        other, other_labels = render_scene(replace(params, **second))
        image = _blend(image, other, alpha)
        if alpha > 0.5:
            labels = other_labels
    art_rng = np.random.default_rng([settings.seed, drive.index, frame, 0xA7])
    for what, value in posts:
        if isinstance(what, Episode):
            image = _lens(image, what, value, settings, drive.index)
        else:
            image = _artifact(what, image, value, art_rng)
    by_location = {obj.location: track_id for obj, track_id in zip(params.objects, ids)}
    out = []
    for label in labels:
        if label.kind != "DontCare" and label.location[2] > LABEL_RANGE:  # too far: an ignore region, as in KITTI
            label = ObjectLabel("DontCare", -1, -1, -10, label.box, (-1, -1, -1), (-1000, -1000, -1000), -10,
                                label.visible_fraction)
        out.append((-1 if label.kind == "DontCare" else by_location[label.location], label))
    return image, out


def label_lines(frame: int, labels: list[tuple[int, ObjectLabel]]) -> str:
    """A frame's lines of a KITTI tracking label file."""
    return "".join(f"{frame} {track_id} {label.kitti_line()}\n" for track_id, label in labels)


def calib_text(camera: Camera) -> str:
    """A KITTI tracking calib file: P0-P3 the camera; R_rect, Tr_velo_cam and Tr_imu_velo identity (no colon, as
    the tracking files write them)."""
    p2 = " ".join(f"{v:.12e}" for v in camera.projection_matrix().ravel())
    identity34 = " ".join(f"{v:.12e}" for v in np.eye(3, 4).ravel())
    identity33 = " ".join(f"{v:.12e}" for v in np.eye(3).ravel())
    return (f"P0: {p2}\nP1: {p2}\nP2: {p2}\nP3: {p2}\nR_rect {identity33}\nTr_velo_cam {identity34}\n"
            f"Tr_imu_velo {identity34}\n")


# ------------------------------------------------------------------------------------------ the folder

def _paths(out: Path, sequence: str, frame: int) -> tuple[Path, Path]:
    name = f"{frame:06d}"
    return out / "training" / "image_02" / sequence / f"{name}.png", out / ".frames" / sequence / f"{name}.txt"


def _make_frames(block: list[tuple[str, DriveSettings, int, int]]) -> list[tuple[int, int]]:
    """Render and write a block of (out, settings, drive, frame) jobs; runs in a worker."""
    done = []
    for out, settings, index, frame in block:
        drive = build_drive(settings, index)
        image_path, part_path = _paths(Path(out), drive.sequence, frame)
        try:
            image, labels = render_frame(drive, frame)
            ok, png = cv2.imencode(".png", image, _PNG)
            assert ok, "PNG encoding of a uint8 image cannot fail"
            write_atomic(part_path, label_lines(frame, labels))  # the labels first: an image means a whole frame
            write_atomic(image_path, png.tobytes())
        except OSError as error:
            raise DataError(f"cannot write frame {frame} of drive {drive.sequence}: {error}",
                            error.filename or str(out)) from None
        done.append((index, frame))
    return done


def _names(folder: Path, suffix: str) -> set[str]:
    if not folder.is_dir():
        return set()
    return {p.stem for p in folder.iterdir() if p.suffix == suffix and not p.name.startswith(".")}


def _check_own_folder(out: Path, wanted: dict) -> int:
    """The drives `out/synth.json` lists; ConfigError for a folder `dqi synth --drive` did not make here."""
    fix = "choose another folder or the same seed, size, seconds and clean share"
    manifest = read_manifest(out / "synth.json", fix)
    images = out / "training" / "image_02"
    present = sorted(p.name for p in images.iterdir() if not p.name.startswith(".")) if images.is_dir() else []
    if manifest is None:
        if present or any((out / "training" / name).exists() for name in ("label_02", "drives.csv")):
            raise ConfigError(f"{out} holds drives but no synth.json: not a folder of `dqi synth --drive` (or its "
                              "synth.json was removed); nothing was changed there; give an empty or new folder")
        return 0
    listed = manifest.pop("drives", None)
    check_settings(out / "synth.json", manifest, json.loads(json.dumps(wanted)), fix)
    if isinstance(listed, bool) or not isinstance(listed, int) or listed < 0:
        raise DataError(f"drives must be a non-negative integer, got {listed!r}; {fix}", out / "synth.json")
    foreign = [name for name in present if not (re.fullmatch(r"\d{4}", name) and int(name) < listed)]
    if foreign:
        raise ConfigError(f"{out} holds sequences its synth.json does not list ({', '.join(foreign[:3])}): not all "
                          "made by `dqi synth --drive` here; nothing was changed there; give an empty or new folder")
    return listed


def _csv_text(columns: tuple[str, ...], rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def schedule_rows(drive: Drive) -> list[dict[str, object]]:
    return [{"drive": drive.sequence, "episode": e.index, "kind": e.kind, "start_frame": e.start_frame,
             "end_frame": e.end_frame, "start_s": round(e.start_s, 3), "end_s": round(e.end_s, 3),
             "severity": e.severity, "ramp_in_frames": e.ramp_in_frames, "ramp_out_frames": e.ramp_out_frames}
            for e in drive.episodes]


def is_generated(out: str | os.PathLike, n: int) -> bool:
    """Whether `out` holds at least `n` finished drives (their label files, written when all frames are)."""
    labels = Path(out) / "training" / "label_02"
    return (Path(out) / "training" / "schedule.csv").is_file() and all(
        (labels / f"{i:04d}.txt").is_file() for i in range(n))


def generate_drives(out: str | os.PathLike, n: int, settings: DriveSettings, workers: int = 1,
                    progress: bool = True) -> list[Drive]:
    """Write `n` drives to `out` in KITTI's tracking layout (module docstring), skipping frames already written.

    Returns:
        The drives, in order.
    """
    check_count("n", n)
    if n > MAX_DRIVES:
        raise ConfigError(f"n must be at most {MAX_DRIVES:,} drives (four-digit sequence names), got {n:,}")
    check_count("workers", workers, 1)
    settings = settings.check()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} exists and is not a folder")
    wanted = settings.manifest()
    listed = _check_own_folder(out, wanted)
    training = out / "training"
    try:
        for folder in (training / "label_02", training / "calib", training / "image_02", out / ".frames"):
            folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise DataError(f"cannot create the output folders: {error}", str(out)) from None
    write_atomic(out / "synth.json", json.dumps({**wanted, "drives": max(n, listed)}, indent=2) + "\n")
    drives = [build_drive(settings, index) for index in range(n)]
    write_atomic(training / "drives.csv", _csv_text(DRIVE_COLUMNS, [drive.row() for drive in drives]))
    write_atomic(training / "schedule.csv",
                 _csv_text(SCHEDULE_COLUMNS, [row for drive in drives for row in schedule_rows(drive)]))
    jobs = []
    for drive in drives:
        image_dir, part_dir = _paths(out, drive.sequence, 0)[0].parent, _paths(out, drive.sequence, 0)[1].parent
        for folder in (image_dir, part_dir):
            folder.mkdir(parents=True, exist_ok=True)
            for stale in folder.glob(".*.tmp*"):  # left by a run that was killed mid-write
                stale.unlink()
        done = _names(image_dir, ".png") & _names(part_dir, ".txt")
        jobs += [(str(out), settings, drive.index, f) for f in range(drive.frames) if f"{f:06d}" not in done]
    with tqdm(total=len(jobs), desc="dqi synth --drive", unit="frame", disable=not progress) as bar:
        for done in map_blocks(_make_frames, jobs, workers=1 if len(jobs) <= 1 else workers, block_size=8,
                               initializer=limit_threads):
            bar.update(len(done))
    for drive in drives:
        part_dir = _paths(out, drive.sequence, 0)[1].parent
        text = "".join((part_dir / f"{f:06d}.txt").read_text(encoding="utf-8") for f in range(drive.frames))
        write_atomic(training / "label_02" / f"{drive.sequence}.txt", text)
        write_atomic(training / "calib" / f"{drive.sequence}.txt", calib_text(Camera.for_size(settings.size)))
    return drives
