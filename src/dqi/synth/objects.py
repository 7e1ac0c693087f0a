"""The shapes of the annotated classes, in object coordinates.

Object coordinates: `x` along the length (front at +l/2), `h` the height above the road, `w`
across (left to right when seen from behind). A shape is a list of parts drawn far to near:
`Box` (an axis-aligned box, optionally with window panes on its vertical faces and a lamp flag),
`Ball` (a head), `Rod` (a bike tube or a limb, as a thick line). `draw_object` projects them all
at once and fills the faces that look towards the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from dqi.synth.canvas import NEAR, SCALE, SHIFT, Canvas, bgr, fixed, project
from dqi.synth.scene import SceneObject

Colour = tuple[float, float, float]
_TYRE = (28.0, 28.0, 30.0)
_GLASS = (70.0, 55.0, 45.0)
_TAIL = (30.0, 30.0, 190.0)
_HEAD = (200.0, 225.0, 235.0)
_BUMPER = (45.0, 45.0, 50.0)


@dataclass(frozen=True)
class Box:
    x: tuple[float, float]
    h: tuple[float, float]
    w: tuple[float, float]
    colour: Colour
    glass: tuple[float, float] | None = None  # band of window panes, as fractions of the face height
    panes: int = 1  # panes across a side face
    lamp: str | None = None  # "head" or "tail": glows when the lights are on


@dataclass(frozen=True)
class Ball:
    x: float
    h: float
    w: float
    radius: float
    colour: Colour


@dataclass(frozen=True)
class Rod:
    start: tuple[float, float, float]  # (x, h, w)
    end: tuple[float, float, float]
    thickness: float  # metres
    colour: Colour


Part = Box | Ball | Rod


def _wheels(length: float, width: float, radius: float, axles: tuple[float, ...]) -> list[Part]:
    parts: list[Part] = []
    for axle in axles:
        x = axle * length / 2
        for w0, w1 in ((-width / 2, -width / 2 + 0.25), (width / 2 - 0.25, width / 2)):
            parts.append(Box((x - radius, x + radius), (0.0, 2 * radius), (w0, w1), _TYRE))
    return parts


def _lamps(length: float, width: float, h0: float, h1: float) -> list[Part]:
    inner, outer = width / 2 - 0.38, width / 2 - 0.06
    parts: list[Part] = []
    for w0, w1 in ((-outer, -inner), (inner, outer)):
        parts.append(Box((-length / 2 - 0.03, -length / 2), (h0, h1), (w0, w1), _TAIL, lamp="tail"))
        parts.append(Box((length / 2, length / 2 + 0.03), (h0 - 0.05, h1 - 0.05), (w0, w1), _HEAD, lamp="head"))
    return parts


def shape(obj: SceneObject) -> list[Part]:
    """The parts of one object (metres, object coordinates)."""
    h, w, l = obj.dimensions  # noqa: E741 - KITTI's names
    c1, c2 = obj.colour, obj.colour2
    if obj.kind == "Car":
        r = 0.2 * h
        style = obj.stride  # 0: saloon with a boot ... 1: hatchback / SUV with the cabin to the rear
        rear, front, waist = -0.32 - 0.14 * style, 0.18 - 0.06 * style, 0.56 + 0.06 * style
        return [*_wheels(l, w, r, (-0.62, 0.64)),
                Box((-l / 2, l / 2), (0.16 * h, waist * h), (-w / 2, w / 2), c1),
                Box((-l / 2 - 0.04, -l / 2), (0.18 * h, 0.3 * h), (-w / 2, w / 2), _BUMPER),
                Box((rear * l, front * l), (waist * h, h), (-0.44 * w, 0.44 * w), c1, glass=(0.1, 0.9), panes=2),
                *_lamps(l, w, (waist - 0.14) * h, (waist - 0.04) * h)]
    if obj.kind == "Van":
        r = 0.15 * h
        return [*_wheels(l, w, r, (-0.66, 0.62)),
                Box((-l / 2, 0.3 * l), (0.13 * h, h), (-w / 2, w / 2), c1, glass=(0.62, 0.9), panes=3),
                Box((0.3 * l, l / 2), (0.13 * h, 0.5 * h), (-w / 2, w / 2), c1),
                Box((-l / 2 - 0.04, -l / 2), (0.14 * h, 0.24 * h), (-w / 2, w / 2), _BUMPER),
                *_lamps(l, w, 0.3 * h, 0.4 * h)]
    if obj.kind == "Truck":
        r = 0.15 * h
        return [*_wheels(l, w, r, (-0.8, -0.6, 0.7)),
                Box((-l / 2, 0.3 * l), (0.17 * h, h), (-w / 2, w / 2), c2),
                Box((0.31 * l, l / 2), (0.14 * h, 0.8 * h), (-w / 2, w / 2), c1, glass=(0.58, 0.92)),
                *_lamps(l, w, 0.2 * h, 0.27 * h)]
    if obj.kind == "Bus":
        r = 0.16 * h
        return [*_wheels(l, w, r, (-0.62, 0.72)),
                Box((-l / 2, l / 2), (0.1 * h, h), (-w / 2, w / 2), c1, glass=(0.45, 0.85), panes=7),
                Box((-l / 2 - 0.02, l / 2 + 0.02), (0.28 * h, 0.36 * h), (-w / 2 - 0.02, w / 2 + 0.02), c2),
                *_lamps(l, w, 0.15 * h, 0.23 * h)]
    if obj.kind == "Pedestrian":
        swing = 0.22 * l * math.sin(2 * math.pi * obj.stride)
        gap, hip, shoulder = 0.015 + 0.03 * w, 0.47 * h, 0.8 * h
        return [Box((swing - 0.07, swing + 0.07), (0.0, hip), (-0.15, -gap), obj.colour2),
                Box((-swing - 0.07, -swing + 0.07), (0.0, hip), (gap, 0.15), obj.colour2),
                Box((-0.12, 0.12), (hip - 0.03, shoulder), (-0.19, 0.19), c1),
                Box((-swing - 0.05, -swing + 0.05), (0.52 * h, shoulder - 0.02), (-0.26, -0.19), c1),
                Box((swing - 0.05, swing + 0.05), (0.52 * h, shoulder - 0.02), (0.19, 0.26), c1),
                Ball(0.0, 0.875 * h, 0.0, 0.105, obj.skin)]
    if obj.kind == "Cyclist":
        wheel, base = 0.33, 0.52
        crank = 2 * math.pi * obj.stride
        seat, bar = (-0.18, 0.95, 0.0), (0.42, 1.02, 0.0)
        rear, front, pedal = (-base, wheel, 0.0), (base, wheel, 0.0), (0.0, wheel, 0.0)
        foot_a = (0.17 * math.cos(crank), wheel + 0.17 * math.sin(crank), -0.12)
        foot_b = (-0.17 * math.cos(crank), wheel - 0.17 * math.sin(crank), 0.12)
        shoulder = (0.12, 0.84 * h, 0.0)
        parts: list[Part] = []
        for centre in (rear, front):  # each wheel as a ring of short rods
            for k in range(10):
                a0, a1 = 2 * math.pi * k / 10, 2 * math.pi * (k + 1) / 10
                parts.append(Rod((centre[0] + wheel * math.cos(a0), wheel + wheel * math.sin(a0), 0.0),
                                 (centre[0] + wheel * math.cos(a1), wheel + wheel * math.sin(a1), 0.0), 0.05, _TYRE))
        parts += [Rod(rear, seat, 0.04, obj.colour2), Rod(seat, bar, 0.04, obj.colour2),
                  Rod(bar, front, 0.04, obj.colour2), Rod(rear, pedal, 0.04, obj.colour2),
                  Rod(pedal, seat, 0.04, obj.colour2), Rod(pedal, bar, 0.04, obj.colour2),
                  Rod((seat[0], seat[1], -0.08), foot_a, 0.12, _BUMPER),
                  Rod((seat[0], seat[1], 0.08), foot_b, 0.12, _BUMPER),
                  Rod(seat, shoulder, 0.34, c1),
                  Rod(shoulder, bar, 0.08, c1),
                  Ball(0.2, 0.92 * h, 0.0, 0.11, obj.skin)]
        return parts
    raise ValueError(f"unknown object kind {obj.kind!r}")


# A box's corners are indexed ix * 4 + ih * 2 + iw (0: low, 1: high end of each object axis).
_BITS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], bool)
# Faces but the bottom (never seen from 1.65 m): corner indices in order round the face.
_FACES = np.array([[4, 6, 7, 5], [0, 2, 3, 1], [1, 3, 7, 5], [0, 2, 6, 4], [2, 3, 7, 6]])
_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1], [0, 1, 0]], float)
_FACE_AXIS = (0, 0, 2, 2, 1)
_FACE_SIDE = (1, 0, 1, 0, 1)


def _axes(obj: SceneObject) -> np.ndarray:
    """(3, 3) rows: the object's x (length), h (up) and w (across) axes in camera coordinates."""
    c, s = math.cos(obj.rotation_y), math.sin(obj.rotation_y)
    return np.array([[c, 0.0, -s], [0.0, -1.0, 0.0], [s, 0.0, c]])


def draw_object(canvas: Canvas, obj: SceneObject, oid: int) -> None:
    """Draw one object into the image and, as `oid`, into the id map; lamps add glow when lit."""
    cam, params = canvas.camera, canvas.params
    parts = shape(obj)
    axes = _axes(obj)
    origin = np.array(obj.location, float)
    _shadow(canvas, obj, axes, origin)
    boxes = [part for part in parts if isinstance(part, Box)]
    others = [part for part in parts if not isinstance(part, Box)]
    lo = np.array([[b.x[0], b.h[0], b.w[0]] for b in boxes], float).reshape(-1, 3)
    hi = np.array([[b.x[1], b.h[1], b.w[1]] for b in boxes], float).reshape(-1, 3)
    corners = np.where(_BITS[None], hi[:, None], lo[:, None]) @ axes + origin  # (B, 8, 3)
    uv = project(cam, corners.reshape(-1, 3)).reshape(-1, 8, 2)
    points = fixed(uv)
    centres = corners[:, _FACES].mean(2)  # (B, 5, 3)
    normals = _NORMALS @ axes  # (5, 3)
    visible = np.einsum("fk,bfk->bf", normals, -centres) > 0
    light = np.array([0.9, 0.9, 0.8 + canvas.shade * params.sun * normals[2, 0],
                      0.8 + canvas.shade * params.sun * normals[3, 0], 1.12])
    base = np.array([b.colour for b in boxes], float).reshape(-1, 3)
    colours = np.clip(np.round(base[:, None, :] * light[None, :, None]), 0, 255).astype(int).tolist()  # (B, 5, 3)
    depth = list(zip(np.linalg.norm(corners.mean(1), axis=1).tolist(), range(len(boxes))))
    ends = []
    for part in others:
        ends.append((part.start, part.end) if isinstance(part, Rod) else ((part.x, part.h, part.w),) * 2)
    if others:
        world = np.array(ends, float).reshape(-1, 3) @ axes + origin
        world = world.reshape(-1, 2, 3)
        depth += list(zip(np.linalg.norm(world.mean(1), axis=1).tolist(), range(len(boxes), len(parts))))
    for _, index in sorted(depth, reverse=True):
        if index < len(boxes):
            part = boxes[index]
            for face in np.nonzero(visible[index])[0].tolist():
                pts = points[index, _FACES[face]]
                cv2.fillConvexPoly(canvas.image, pts, colours[index][face], cv2.LINE_8, SHIFT)
                cv2.fillConvexPoly(canvas.ids, pts, oid, cv2.LINE_8, SHIFT)
                axis, side = _FACE_AXIS[face], _FACE_SIDE[face]
                if part.glass is not None and axis != 1:
                    _panes(canvas, part, axis, side, axes, origin)
                if part.lamp is not None and axis == 0 and side == (part.lamp == "head") and canvas.lights_on:
                    u, v = uv[index, _FACES[face]].mean(0)
                    z = max(float(centres[index, face, 2]), NEAR)
                    radius = cam.fx * (0.3 if part.lamp == "head" else 0.18) / z
                    glow = (230, 245, 255) if part.lamp == "head" else (40, 40, 255)
                    canvas.glow.append((float(u), float(v), radius, glow, oid))
                    canvas.lamp(uv[index, _FACES[face]][None], glow, oid)
            continue
        part = others[index - len(boxes)]
        segment = world[index - len(boxes)]
        z = max(float(segment[:, 2].mean()), NEAR)
        if isinstance(part, Ball):
            u, v = project(cam, segment[:1])[0]
            centre = tuple(int(c) for c in fixed(np.array([u, v])))
            radii = (int(round(cam.fx * part.radius / z * SCALE)), int(round(cam.fy * part.radius * 1.2 / z * SCALE)))
            cv2.ellipse(canvas.image, centre, radii, 0, 0, 360, bgr(part.colour), -1, cv2.LINE_8, SHIFT)
            cv2.ellipse(canvas.ids, centre, radii, 0, 0, 360, oid, -1, cv2.LINE_8, SHIFT)
        else:
            a, b = (tuple(int(v) for v in p) for p in fixed(project(cam, segment)))
            thick = max(1, int(round(cam.fx * part.thickness / z)))
            cv2.line(canvas.image, a, b, bgr(part.colour), thick, cv2.LINE_8, SHIFT)
            cv2.line(canvas.ids, a, b, oid, thick, cv2.LINE_8, SHIFT)


def _shadow(canvas: Canvas, obj: SceneObject, axes: np.ndarray, origin: np.ndarray) -> None:
    """Darken the road under the object (not part of it: the id map is left alone)."""
    _, w, length = obj.dimensions
    person = obj.kind in ("Pedestrian", "Cyclist")
    x, z = length / 2 + (0.0 if person else 0.25), w / 2 + (-0.1 if person else 0.25)
    corners = np.array([[-x, 0.0, -z], [-x, 0.0, z], [x, 0.0, z], [x, 0.0, -z]]) @ axes + origin
    if corners[:, 2].min() <= NEAR:
        return
    p = canvas.params
    uv = project(canvas.camera, corners)
    c0, r0 = (max(0, int(v) - 1) for v in uv.min(0))
    c1, r1 = min(p.width, int(uv[:, 0].max()) + 2), min(p.height, int(uv[:, 1].max()) + 2)
    if c1 <= c0 or r1 <= r0:
        return
    mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
    cv2.fillConvexPoly(mask, fixed(uv - (c0, r0)), 1, cv2.LINE_8, SHIFT)
    depth = 0.45 if p.weather == "clear" and p.timeofday == "day" else 0.3
    crop = canvas.image[r0:r1, c0:c1]
    crop[mask > 0] = (crop[mask > 0] * (1 - depth)).astype(np.uint8)


def _panes(canvas: Canvas, part: Box, axis: int, side: int, axes: np.ndarray, origin: np.ndarray) -> None:
    """Window panes on a vertical face: a band of the face's height, split into panes on side faces."""
    across = 2 if axis == 0 else 0  # the face's horizontal axis in object coordinates
    bounds = (part.x, part.h, part.w)
    lo, hi = bounds[across]
    h0, h1 = part.h
    g0, g1 = h0 + part.glass[0] * (h1 - h0), h0 + part.glass[1] * (h1 - h0)
    panes = 1 if axis == 0 else part.panes
    span = (hi - lo) / panes
    start = lo + (np.arange(panes) + 0.08) * span
    end = lo + (np.arange(panes) + 0.92) * span
    quads = np.zeros((panes, 4, 3))
    quads[:, :, axis] = bounds[axis][side] + (0.01 if side else -0.01)
    quads[:, :, across] = np.stack([start, start, end, end], 1)
    quads[:, :, 1] = [g0, g1, g1, g0]
    uv = project(canvas.camera, (quads.reshape(-1, 3) @ axes + origin)).reshape(panes, 4, 2)
    tone = _GLASS if canvas.params.timeofday == "day" else (40.0, 30.0, 25.0)
    canvas.polys(uv, tone)
