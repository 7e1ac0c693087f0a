"""Write synthetic scenes as a KITTI-layout dataset, resumably and in parallel.

Frame i is drawn from `np.random.default_rng([seed, i])` alone, so a larger `n`, a rerun after a
kill and any number of workers all give the same bytes. Each file is written to a temporary name
and moved into place; the image goes last, so a frame whose image exists is complete.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from dqi._util.files import atomic_path, write_atomic
from dqi._util.images import check_size
from dqi._util.journal import check_settings, read_manifest
from dqi._util.parallel import limit_threads, map_blocks
from dqi.errors import ConfigError, DataError
from dqi.synth.render import ObjectLabel, render_scene
from dqi.synth.scene import KITTI_SIZE, REQUESTABLE_WEATHERS, Camera, SceneParams, sample_scene

GENERATOR_VERSION = "4"  # bump when the same (seed, index, size) would draw a different frame
# zlib level 1, Huffman coding only, one row filter (Average) instead of trying all five per row:
# noisy frames come out 3% larger than when all five are tried, and encode about 1.7x faster.
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
        cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_AVG]


MAX_FRAMES = 1_000_000  # KITTI's frame ids have six digits (000000-999999)


def frame_id(index: int) -> str:
    return f"{index:06d}"


def synthesize(index: int, seed: int, size: tuple[int, int] = KITTI_SIZE, weathers: tuple[str, ...] | None = None
               ) -> tuple[np.ndarray, list[ObjectLabel], SceneParams]:
    """Frame `index` of the world `seed`: (H, W, 3) uint8 BGR image, its labels and parameters.

    `weathers`: None for the world's own weather, else the names to draw it from (`sample_scene`).
    """
    params = sample_scene(np.random.default_rng([int(seed), int(index)]), size, weathers)
    image, labels = render_scene(params)
    return image, labels, params


def calib_text(camera: Camera) -> str:
    """A KITTI object calib file: P2 is the camera; rectification and the rig transforms are identity."""
    p2 = " ".join(f"{v:.12e}" for v in camera.projection_matrix().ravel())
    identity34 = " ".join(f"{v:.12e}" for v in np.eye(3, 4).ravel())
    identity33 = " ".join(f"{v:.12e}" for v in np.eye(3).ravel())
    return (f"P0: {p2}\nP1: {p2}\nP2: {p2}\nP3: {p2}\nR0_rect: {identity33}\n"
            f"Tr_velo_to_cam: {identity34}\nTr_imu_to_velo: {identity34}\n")


def _paths(out: Path, index: int) -> tuple[Path, Path, Path]:
    name = frame_id(index)
    return out / "image_2" / f"{name}.png", out / "label_2" / f"{name}.txt", out / "calib" / f"{name}.txt"


def _row(index: int, params: SceneParams, kinds: list[str], weathers) -> dict[str, object]:
    fog = {} if weathers is None or "foggy" not in weathers else {"fog_visibility": params.fog_visibility}
    return {"frame_id": frame_id(index), **params.attributes(), **fog,
            "n_objects": sum(kind != "DontCare" for kind in kinds), "n_dontcare": kinds.count("DontCare")}


def _make_frame(job: tuple[str, int, int, tuple[int, int], tuple[str, ...] | None]) -> dict[str, object]:
    out, index, seed, size, weathers = job
    out = Path(out)
    image_path, label_path, calib_path = _paths(out, index)
    try:
        if image_path.exists() and label_path.exists() and calib_path.exists():  # done by an earlier run
            params = sample_scene(np.random.default_rng([seed, index]), size, weathers)
            kinds = [line.split(" ", 1)[0] for line in label_path.read_text().splitlines() if line.strip()]
            return _row(index, params, kinds, weathers)
        image, labels, params = synthesize(index, seed, size, weathers)
        ok, png = cv2.imencode(".png", image, _PNG)
        assert ok, "PNG encoding of a uint8 image cannot fail"
        write_atomic(calib_path, calib_text(params.camera).encode())
        write_atomic(label_path, "".join(label.kitti_line() + "\n" for label in labels).encode())
        write_atomic(image_path, png.tobytes())
    except OSError as error:
        raise DataError(f"cannot write frame {frame_id(index)}: {error}", error.filename or str(out)) from None
    return _row(index, params, [label.kind for label in labels], weathers)


def _make_frames(block: list[tuple[str, int, int, tuple[int, int], tuple[str, ...] | None]]
                 ) -> list[tuple[int, dict[str, object]]]:
    """(index, attribute row) of each frame of a block of jobs; runs in a worker."""
    return [(job[1], _make_frame(job)) for job in block]


def is_generated(out: str | os.PathLike, n: int) -> bool:
    """Whether `out` holds a finished world of at least `n` scenes (`attributes.csv`, written last, and the images)."""
    out = Path(out)
    return (out / "attributes.csv").is_file() and len(list((out / "image_2").glob("*.png"))) >= n


def check_count(name: str, value, least: int = 0) -> None:
    """ConfigError unless `value` is an integer (a bool is not) of at least `least` (0 or 1): the library's check
    of a count argument (`n`, `seed`, `workers`) of `generate` and `generate_drives`."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
        kind = "a positive" if least == 1 else "a non-negative"
        raise ConfigError(f"{name} must be {kind} integer, got {value!r}")


def generate(out: str | os.PathLike, n: int, seed: int, size: tuple[int, int] = KITTI_SIZE, workers: int = 1,
             progress: bool = True, weathers: tuple[str, ...] | None = None) -> list[dict[str, object]]:
    """Write `n` scenes to `out` in KITTI layout, skipping frames already complete.

    Writes `image_2/NNNNNN.png`, `label_2/NNNNNN.txt` (15 KITTI fields), `calib/NNNNNN.txt`,
    `attributes.csv` (one row per frame: `frame_id` and the scene parameters) and `synth.json`
    (seed, size, generator version; a rerun with other values is refused). `weathers`: None for the
    world's own weather, else names of `REQUESTABLE_WEATHERS` ("foggy": fog rendered by depth) to draw
    each scene's weather from; everything else about the scene is the same as without it.

    Returns:
        The attribute rows, in frame order.
    """
    check_count("n", n)
    if n > MAX_FRAMES:
        raise ConfigError(f"n must be at most {MAX_FRAMES:,} (KITTI's six-digit frame ids), got {n:,}")
    check_count("seed", seed)
    width, height = check_size(*(int(v) for v in size))
    check_count("workers", workers, 1)
    if weathers is not None:
        weathers = tuple(weathers)
        unknown = [name for name in weathers if name not in REQUESTABLE_WEATHERS]
        if unknown or not weathers:
            raise ConfigError(f"weather must be names of {', '.join(REQUESTABLE_WEATHERS)}, got {list(weathers)}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} exists and is not a folder")
    wanted = {"generator": "dqi.synth", "version": GENERATOR_VERSION, "seed": int(seed), "size": [width, height]}
    if weathers is not None:
        wanted["weather"] = list(weathers)
    listed = _check_own_folder(out, wanted)  # before anything is made or removed there
    try:
        for folder in ("image_2", "label_2", "calib"):
            (out / folder).mkdir(parents=True, exist_ok=True)
            for stale in (out / folder).glob(".*.tmp*"):  # left by a run that was killed mid-write
                stale.unlink()
    except OSError as error:
        raise DataError(f"cannot create the output folders: {error}", str(out)) from None
    # the manifest lists the frames before they are written, so a killed run's frames stay ours
    write_atomic(out / "synth.json", json.dumps({**wanted, "frames": max(n, listed)}, indent=2) + "\n")
    jobs = ((str(out), index, int(seed), (width, height), weathers) for index in range(n))  # consumed lazily
    rows: list[dict[str, object]] = [{}] * n
    # frames come back in completion order; each is put in its place, so the output does not depend on workers
    with tqdm(total=n, desc="dqi synth", unit="scene", disable=not progress) as bar:
        for done in map_blocks(_make_frames, jobs, workers=1 if n <= 1 else workers, block_size=2,
                               initializer=limit_threads):
            for index, row in done:
                rows[index] = row
            bar.update(len(done))
    _write_attributes(out / "attributes.csv", rows)
    return rows


def _check_own_folder(out: Path, wanted: dict) -> int:
    """The number of frames `out/synth.json` lists; ConfigError for a folder this generator did not make.

    A folder with frames but no synth.json, or with more frames (or other names) than its synth.json
    lists, holds someone else's images: writing there would keep them as if generated (and the
    attributes would describe other scenes), so it is refused and nothing in it is touched.
    """
    fix = "choose another folder or the same seed and size"
    manifest = read_manifest(out / "synth.json", fix)
    present = {file.stem for folder in ("image_2", "label_2", "calib") if (out / folder).is_dir()
               for file in (out / folder).iterdir() if not file.name.startswith(".")}
    if manifest is None:
        if present or (out / "attributes.csv").exists():
            raise ConfigError(f"{out} holds {len(present)} frames but no synth.json: not a folder of `dqi synth` "
                              "(or its synth.json was removed); nothing was changed there; give an empty or new "
                              "folder")
        return 0
    listed = manifest.pop("frames", None)
    check_settings(out / "synth.json", manifest, json.loads(json.dumps(wanted)), fix)
    if listed is None:  # written before synth.json listed its frames: attributes.csv does
        listed = _attribute_rows(out / "attributes.csv")
    if isinstance(listed, bool) or not isinstance(listed, int) or listed < 0:
        raise DataError(f"frames must be a non-negative integer, got {listed!r}; {fix}", out / "synth.json")
    foreign = sorted(present - {frame_id(index) for index in range(listed)})
    if foreign:
        raise ConfigError(f"{out} holds {len(foreign)} frames its synth.json does not list ({', '.join(foreign[:3])}"
                          f"{', ...' if len(foreign) > 3 else ''}): not all made by `dqi synth` here; nothing was "
                          "changed there; give an empty or new folder")
    return listed


def _attribute_rows(path: Path) -> int:
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            return sum(1 for _ in csv.DictReader(handle))
    except (OSError, UnicodeDecodeError, csv.Error):
        return 0


def _write_attributes(path: Path, rows: list[dict[str, object]]) -> None:
    with atomic_path(path) as temp, open(temp, "w", newline="") as handle:
        if rows:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        else:
            handle.write("frame_id\n")
