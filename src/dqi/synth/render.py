"""Render one `SceneParams` into a BGR image and its KITTI labels.

Drawing is painter's order, far to near, with OpenCV polygon fills at 1/16-pixel precision. Each
annotated object is also drawn, with its own id, into an id map (trees and poles draw `OCCLUDER`), so
the pixels an object keeps at the end are exactly the ones a nearer thing does not cover: the
occlusion level and the visible 2D box come from that map, not from a guess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dqi.synth import world
from dqi.synth.canvas import NEAR, OCCLUDER, Canvas, box_corners, project
from dqi.synth.objects import draw_object
from dqi.synth.scene import KITTI_SIZE, SceneObject, SceneParams
from dqi.synth.sensor import expose

# Occlusion level from the fraction of the object's own pixels hidden by nearer things.
OCCLUSION_LEVELS = (0.1, 0.4, 0.8)  # < 0.1: 0 (fully visible), < 0.4: 1, < 0.8: 2; more: DontCare
MIN_HEIGHT = 10.0  # visible box height in pixels at 375 rows (scaled with the image height)


@dataclass(frozen=True)
class ObjectLabel:
    """One line of a KITTI label file (all 15 fields)."""

    kind: str  # KITTI type, or "DontCare"
    truncation: float
    occlusion: int
    alpha: float
    box: tuple[float, float, float, float]  # x1 y1 x2 y2, pixels, visible extent clipped to the frame
    dimensions: tuple[float, float, float]  # h w l, metres
    location: tuple[float, float, float]  # x y z, metres
    rotation_y: float
    visible_fraction: float = 1.0

    def kitti_line(self) -> str:
        if self.kind == "DontCare":
            x1, y1, x2, y2 = self.box
            return f"DontCare -1 -1 -10 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} -1 -1 -1 -1000 -1000 -1000 -10"
        fields = [self.kind, f"{self.truncation:.2f}", str(self.occlusion), f"{self.alpha:.2f}",
                  *(f"{v:.2f}" for v in self.box), *(f"{v:.2f}" for v in self.dimensions),
                  *(f"{v:.2f}" for v in self.location), f"{self.rotation_y:.2f}"]
        return " ".join(fields)


def _alpha(obj: SceneObject) -> float:
    x, _, z = obj.location
    return math.remainder(obj.rotation_y - math.atan2(x, z), 2 * math.pi)


def _crop(ids: np.ndarray, full: np.ndarray) -> tuple[tuple[int, int], np.ndarray]:
    """The id map around an object's projected 3D box, padded for the few centimetres that lamps,
    tyres and limbs reach past it."""
    x1, y1, x2, y2 = full
    pad = 2 + int(0.1 * max(x2 - x1, y2 - y1))
    r0, c0 = max(0, int(y1) - pad), max(0, int(x1) - pad)
    return (r0, c0), ids[r0:max(r0, int(math.ceil(y2)) + pad), c0:max(c0, int(math.ceil(x2)) + pad)]


def _label(canvas: Canvas, obj: SceneObject, oid: int, own: int, full: np.ndarray) -> ObjectLabel | None:
    p = canvas.params
    x1, y1, x2, y2 = full
    cx1, cy1, cx2, cy2 = max(x1, 0), max(y1, 0), min(x2, p.width), min(y2, p.height)
    if own == 0 or cx2 <= cx1 or cy2 <= cy1:
        return None
    area = (x2 - x1) * (y2 - y1)
    truncation = float(np.clip(1 - (cx2 - cx1) * (cy2 - cy1) / area, 0, 1))
    (r0, c0), crop = _crop(canvas.ids, full)
    mask = crop == oid
    visible = int(mask.sum())
    if visible == 0:
        return None
    rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    box = (float(c0 + cols[0]), float(r0 + rows[0]), float(c0 + cols[-1] + 1), float(r0 + rows[-1] + 1))
    hidden = 1 - visible / own
    level = int(np.searchsorted(OCCLUSION_LEVELS, hidden, side="right"))
    min_height = max(3.0, MIN_HEIGHT * p.height / KITTI_SIZE[1])
    if level >= 3 or box[3] - box[1] < min_height:
        return ObjectLabel("DontCare", -1, -1, -10, box, (-1, -1, -1), (-1000, -1000, -1000), -10, visible / own)
    return ObjectLabel(obj.kind, truncation, level, _alpha(obj), box, obj.dimensions, obj.location,
                       obj.rotation_y, visible / own)


def render_scene(params: SceneParams) -> tuple[np.ndarray, list[ObjectLabel]]:
    """Draw a scene.

    Returns:
        (H, W, 3) uint8 BGR image and its labels (annotated objects and DontCare regions, nearest
        last); objects left with no visible pixel are omitted.
    """
    canvas = Canvas(params)
    rng = np.random.default_rng(params.texture_seed)
    world.sky(canvas, rng)
    world.road(canvas, rng)
    world.buildings(canvas)
    assert len(params.objects) < OCCLUDER, "the id map is uint8"
    items: list[tuple[float, str, int, object]] = []
    items += [(t.z, "tree", i, t) for i, t in enumerate(params.trees)]
    items += [(q.z, "pole", i, q) for i, q in enumerate(params.poles)]
    items += [(o.location[2], "object", i, o) for i, o in enumerate(params.objects)]
    own_pixels: dict[int, int] = {}
    full_boxes: dict[int, np.ndarray] = {}
    for _, kind, index, item in sorted(items, key=lambda t: (-t[0], t[1], t[2])):
        if kind == "tree":
            world.tree(canvas, item, rng)
        elif kind == "pole":
            world.pole(canvas, item)
        else:
            corners = box_corners(item)
            if corners[:, 2].min() <= NEAR:
                continue
            uv = project(canvas.camera, corners)
            full = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
            if full[2] <= 0 or full[0] >= params.width or full[3] <= 0 or full[1] >= params.height:
                continue
            oid = index + 1
            draw_object(canvas, item, oid)
            full_boxes[index] = full
            own_pixels[index] = int((_crop(canvas.ids, full)[1] == oid).sum())
    labels = []
    for index in sorted(full_boxes, key=lambda i: -params.objects[i].location[2]):
        label = _label(canvas, params.objects[index], index + 1, own_pixels[index], full_boxes[index])
        if label is not None:
            labels.append(label)
    return expose(canvas, rng), labels
