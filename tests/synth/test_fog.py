"""Fog rendered by depth (`dqi synth --weather foggy`): Koschmieder's law on the world's own distances."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
from scipy import stats

from dqi.cli import main
from dqi.errors import ConfigError
from dqi.synth.canvas import Canvas
from dqi.synth.render import render_scene
from dqi.synth.scene import FOG_VISIBILITY, sample_scene
from dqi.synth.sensor import _AIRLIGHT
from dqi.synth.writer import generate

SIZE = (320, 112)


def day_scene(index=0):
    for i in range(index, index + 50):
        params = sample_scene(np.random.default_rng([0, i]), SIZE)
        if params.timeofday == "day" and params.motion_blur == 0 and len(params.objects) >= 4:
            return params
    raise AssertionError("no day scene found")


def test_a_foggy_scene_is_the_same_scene_with_the_same_labels():
    for index in range(6):
        plain = sample_scene(np.random.default_rng([0, index]), SIZE)
        foggy = sample_scene(np.random.default_rng([0, index]), SIZE, ("foggy",))
        assert foggy.objects == plain.objects and foggy.buildings == plain.buildings
        assert FOG_VISIBILITY[0] <= foggy.fog_visibility <= FOG_VISIBILITY[1]
        assert foggy.attributes()["weather"] == "foggy" and plain.fog_visibility == 0
        _, labels = render_scene(plain)
        _, fog_labels = render_scene(foggy)
        assert [label.kitti_line() for label in labels] == [label.kitti_line() for label in fog_labels]


def test_ground_plane_depth_is_the_pinhole_distance():
    params = dataclasses.replace(day_scene(), fog_visibility=100.0, weather="overcast")
    canvas = Canvas(params)
    canvas.on("ground")
    canvas.mark(lambda buffer, code: buffer.__setitem__(slice(None), code))
    depth = canvas.depth()
    cam = params.camera
    row = params.height - 1
    v, u = row + 0.5 - cam.cy, int(cam.cx)
    z = cam.fy * 1.65 / v
    expected = z * math.sqrt(1 + ((u + 0.5 - cam.cx) / cam.fx) ** 2 + (v / cam.fy) ** 2)
    assert depth[row, u] == pytest.approx(expected, rel=1e-5)
    assert np.isinf(depth[0]).all()  # above the horizon the ground plane is never seen


def test_far_objects_fade_into_the_airlight_as_koschmieder_says():
    params = dataclasses.replace(day_scene(), weather="overcast", noise=0.0)
    clear, _ = render_scene(params)
    visibility = 60.0
    foggy, _ = render_scene(dataclasses.replace(params, fog_visibility=visibility))
    # transmission measured on the objects' inner pixels (the camera's blur mixes their edges with what
    # is behind them): (foggy - A) / (clear - A)
    airlight = np.array(_AIRLIGHT["day"], np.float32) * np.float32(2.0 ** params.exposure)
    measured, expected = [], []
    ids = _ids_of(params)
    for index, obj in enumerate(params.objects):
        mask = cv2.erode((ids == index + 1).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        if mask.sum() < 30:
            continue
        c, f = clear[mask].astype(np.float64), foggy[mask].astype(np.float64)
        contrast = c - airlight
        keep = np.abs(contrast) > 30
        if keep.sum() < 20:
            continue
        measured.append(float(np.median(((f - airlight)[keep]) / contrast[keep])))
        distance = float(np.linalg.norm(obj.location))
        expected.append(math.exp(-3.912 * distance / visibility))
    assert len(measured) >= 3
    assert stats.spearmanr(measured, expected).statistic > 0.8
    assert np.max(np.abs(np.array(measured) - np.array(expected))) < 0.15
    sky = (ids == 0) & (np.arange(params.height)[:, None] < params.camera.cy - 5)
    assert np.abs(foggy[sky].astype(np.float64) - np.minimum(airlight, 255)).mean() < 12  # the sky is the airlight


def _ids_of(params):
    """The id map of a scene, as the renderer leaves it (drawing again into a canvas we keep)."""
    import dqi.synth.render as render

    kept = {}
    original = render.expose

    def keep(canvas, rng):
        kept["ids"] = canvas.ids.copy()
        return original(canvas, rng)

    render.expose = keep
    try:
        render.render_scene(params)
    finally:
        render.expose = original
    return kept["ids"]


def test_synth_command_writes_foggy_scenes_and_records_the_choice(tmp_path, capsys):
    out = tmp_path / "fog"
    assert main(["synth", "--out", str(out), "--n", "3", "--size", "160x64", "--weather", "clear,foggy",
                 "--no-progress"]) == 0
    with open(out / "attributes.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {row["weather"] for row in rows} <= {"clear", "foggy"} and "fog_visibility" in rows[0]
    assert all((float(row["fog_visibility"]) > 0) == (row["weather"] == "foggy") for row in rows)
    assert json.loads((out / "synth.json").read_text())["weather"] == ["clear", "foggy"]
    with pytest.raises(ConfigError, match="other|holds scenes"):
        generate(out, 3, 0, (160, 64), progress=False, weathers=("foggy",))
    with pytest.raises(ConfigError, match="weather must be"):
        generate(tmp_path / "x", 1, 0, (160, 64), progress=False, weathers=("snowy",))


def test_an_empty_weather_list_is_an_error_not_the_default(tmp_path, capsys):
    """Issue 40, row 12: `--weather ''` meant the world's own weather, silently."""
    assert main(["synth", "--out", str(tmp_path / "s"), "--n", "1", "--size", "64x32", "--weather", "",
                 "--no-progress"]) == 2
    assert "weather must be" in capsys.readouterr().err and not (tmp_path / "s" / "synth.json").exists()
