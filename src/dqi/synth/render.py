"""Render one `SceneParams` into a BGR image and its KITTI labels.

Drawing is painter's order, far to near, with OpenCV polygon fills at 1/16-pixel precision. Each
annotated object is also drawn, with its own id, into an id map (trees and poles draw 0 there), so
the pixels an object keeps at the end are exactly the ones a nearer thing does not cover: the
occlusion level and the visible 2D box come from that map, not from a guess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from dqi.synth import objects as shapes
from dqi.synth.scene import CAMERA_HEIGHT, KITTI_SIZE, Camera, SceneObject, SceneParams

_SHIFT = 4  # cv2 fixed-point bits: polygon vertices at 1/16 pixel
_SCALE = 1 << _SHIFT
_NEAR = 0.5  # metres: geometry closer than this is dropped
# Occlusion level from the fraction of the object's own pixels hidden by nearer things.
OCCLUSION_LEVELS = (0.1, 0.4, 0.8)  # < 0.1: 0 (fully visible), < 0.4: 1, < 0.8: 2; more: DontCare
MIN_HEIGHT = 10.0  # visible box height in pixels at 375 rows (scaled with the image height)

_SKY = {  # (top, horizon) BGR per time of day and weather
    ("day", "clear"): ((200, 130, 60), (235, 205, 170)), ("day", "overcast"): ((170, 165, 160), (205, 200, 195)),
    ("day", "rain"): ((130, 125, 120), (165, 160, 155)), ("dusk", "clear"): ((120, 60, 50), (110, 150, 235)),
    ("dusk", "overcast"): ((110, 95, 95), (120, 135, 165)), ("dusk", "rain"): ((90, 80, 80), (110, 115, 130)),
    ("night", "clear"): ((30, 12, 8), (60, 40, 30)), ("night", "overcast"): ((30, 25, 25), (55, 50, 50)),
    ("night", "rain"): ((25, 22, 22), (45, 42, 42)),
}
_KITTI_FACES = (  # box faces: (axis, side) in object coordinates
    (0, 1), (0, 0), (2, 1), (2, 0), (1, 1))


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


# ---------------------------------------------------------------- geometry

def _project(camera: Camera, points: np.ndarray) -> np.ndarray:
    """(N, 3) camera coordinates -> (N, 2) pixels."""
    z = np.maximum(points[:, 2], _NEAR)
    return np.stack([camera.fx * points[:, 0] / z + camera.cx, camera.fy * points[:, 1] / z + camera.cy], 1)


def _fixed(uv: np.ndarray) -> np.ndarray:
    return np.round(uv * _SCALE).astype(np.int32)


def _ground(x: np.ndarray, z: np.ndarray, height: np.ndarray | float = 0.0) -> np.ndarray:
    x, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(z, float))
    return np.stack([x, CAMERA_HEIGHT - np.broadcast_to(height, x.shape), z], -1)


def _to_camera(obj: SceneObject, points: np.ndarray) -> np.ndarray:
    """(N, 3) object coordinates (x length, h height, w across) -> camera coordinates."""
    c, s = math.cos(obj.rotation_y), math.sin(obj.rotation_y)
    x, h, w = points[:, 0], points[:, 1], points[:, 2]
    lx, ly, lz = obj.location
    return np.stack([lx + c * x + s * w, ly - h, lz - s * x + c * w], 1)


def box_corners(obj: SceneObject) -> np.ndarray:
    """(8, 3) corners of the object's KITTI 3D box, camera coordinates."""
    height, width, length = obj.dimensions
    xs, hs, ws = np.meshgrid([-length / 2, length / 2], [0, height], [-width / 2, width / 2], indexing="ij")
    return _to_camera(obj, np.stack([xs.ravel(), hs.ravel(), ws.ravel()], 1))


# ---------------------------------------------------------------- drawing helpers

class _Canvas:
    """The image, the id map and the light layers, drawn together."""

    def __init__(self, params: SceneParams) -> None:
        self.params = params
        self.camera = params.camera
        h, w = params.height, params.width
        self.image = np.zeros((h, w, 3), np.uint8)
        self.ids = np.zeros((h, w), np.uint8)
        self.glow: list[tuple[float, float, float, tuple[float, float, float]]] = []  # u, v, radius, colour
        self.emissive = np.zeros((h, w, 3), np.uint8)  # lit windows, lamps: not darkened at night
        self.pools: list[tuple[np.ndarray, float]] = []  # ground polygons lit at night, intensity
        self.lights_on = params.timeofday != "day"
        self.shade = 0.35 if params.weather == "clear" and params.timeofday == "day" else 0.15

    def poly(self, uv: np.ndarray, colour, oid: int | None = None) -> None:
        pts = _fixed(uv)
        cv2.fillConvexPoly(self.image, pts, _bgr(colour), cv2.LINE_8, _SHIFT)
        if oid is not None:
            cv2.fillConvexPoly(self.ids, pts, oid, cv2.LINE_8, _SHIFT)

    def polys(self, uvs: np.ndarray, colour, layer: np.ndarray | None = None) -> None:
        if len(uvs):
            cv2.fillPoly(self.image if layer is None else layer, list(_fixed(uvs)), _bgr(colour), cv2.LINE_8, _SHIFT)


def _bgr(colour) -> tuple[int, int, int]:
    return tuple(int(min(255, max(0, round(c)))) for c in colour)


def _scaled(colour, factor: float) -> tuple[float, float, float]:
    return tuple(min(255.0, c * factor) for c in colour)


@lru_cache(maxsize=4)
def _texture(height: int, width: int) -> np.ndarray:
    """Fixed (H + 64, W + 64) grain, [-1, 1]; frames take shifted windows of it."""
    rng = np.random.default_rng(20261214)
    fine = rng.standard_normal((height + 64, width + 64)).astype(np.float32)
    coarse = cv2.resize(rng.standard_normal(((height + 64) // 8 + 1, (width + 64) // 8 + 1)).astype(np.float32),
                        (width + 64, height + 64), interpolation=cv2.INTER_CUBIC)
    grain = 0.5 * fine + 0.8 * coarse
    return np.clip(grain / 2.0, -1, 1)


# ---------------------------------------------------------------- the world

def _sky(canvas: _Canvas) -> int:
    p, cam = canvas.params, canvas.camera
    horizon = int(round(cam.cy))
    top, bottom = (np.array(c, np.float32) for c in _SKY[(p.timeofday, p.weather)])
    rows = max(horizon + 1, 1)
    t = np.linspace(0, 1, rows, dtype=np.float32)[:, None] ** 0.7
    column = (top * (1 - t) + bottom * t).astype(np.uint8)
    canvas.image[:rows] = column[:, None, :]
    # The skyline: distant blocks at the horizon, in a hazy tone between sky and grey.
    tone = 0.75 * bottom + 0.25 * np.array((90, 90, 95), np.float32) if p.timeofday == "day" else 0.8 * bottom
    n = len(p.skyline)
    edges = np.linspace(0, p.width, n + 1)
    quads = np.array([[[edges[i], horizon + 1], [edges[i], horizon - v * 0.1 * p.height],
                       [edges[i + 1], horizon - v * 0.1 * p.height], [edges[i + 1], horizon + 1]]
                      for i, v in enumerate(p.skyline)])
    canvas.polys(quads, tone)
    return horizon


def _road(canvas: _Canvas, rng: np.random.Generator) -> None:
    p, cam = canvas.params, canvas.camera
    left, right = p.road_edges()
    far, near = 400.0, 0.8
    verge = (60, 100, 95) if rng.random() < 0.5 else (70, 120, 80)
    horizon = int(round(cam.cy))
    canvas.image[horizon:] = _bgr(verge)
    asphalt = _scaled((95, 92, 90), p.road_tint * (0.8 if p.weather == "rain" else 1.0))
    pavement = (150, 150, 148)

    def quad(x0, x1, z0=near, z1=far, h=0.0):
        return _project(cam, _ground(np.array([x0, x0, x1, x1]), np.array([z0, z1, z1, z0]), h))

    canvas.poly(quad(left - p.sidewalk, left), pavement)
    canvas.poly(quad(right, right + p.sidewalk), pavement)
    canvas.poly(quad(left, right), asphalt)
    kerb = (185, 185, 185)
    canvas.poly(quad(left - 0.15, left, h=0.12), kerb)
    canvas.poly(quad(right, right + 0.15, h=0.12), kerb)
    # Lane markings: solid edge lines, dashed lane dividers (3 m dashes every 12 m).
    white = (225, 228, 230)
    edge = np.array([[quad(left + 0.15, left + 0.3)], [quad(right - 0.3, right - 0.15)]])[:, 0]
    canvas.polys(edge, white)
    start = float(rng.uniform(0, 12))
    z0 = np.arange(start, 160, 12.0)
    z0 = z0[z0 > 1.5]
    dashes = []
    for k in range(1, p.lanes):
        x = left + k * p.lane_width
        for z in z0:
            dashes.append(quad(x - 0.07, x + 0.07, z, z + 3.0))
    if dashes:
        canvas.polys(np.array(dashes), white)
    # Sidewalk slabs: joints every 2 m on both sides.
    joints = [quad(x0, x1, z, z + 0.08) for x0, x1 in ((left - p.sidewalk, left), (right, right + p.sidewalk))
              for z in np.arange(2.0, 60.0, 2.0)]
    canvas.polys(np.array(joints), (120, 120, 120))
    if canvas.lights_on:  # the ego car's headlights on the road ahead
        canvas.pools.append((quad(-2.0, 2.0, 2.0, 35.0)[[0, 1, 2, 3]], 0.9))


def _buildings(canvas: _Canvas) -> None:
    p, cam = canvas.params, canvas.camera
    night = p.timeofday == "night"
    for b in sorted(p.buildings, key=lambda b: -b.z0):
        z0, z1 = max(b.z0, _NEAR + 0.3), b.z1
        if z1 <= z0:
            continue
        facade = _project(cam, _ground(np.array([b.x] * 4), np.array([z0, z0, z1, z1]),
                                       np.array([0, b.height, b.height, 0])))
        if b.z0 > _NEAR + 0.3:  # the end wall facing the camera
            depth = b.x + b.side * 12.0
            end = _project(cam, _ground(np.array([b.x, b.x, depth, depth]), np.array([b.z0] * 4),
                                        np.array([0, b.height, b.height, 0])))
            canvas.poly(end, _scaled(b.colour, 0.75))
        canvas.poly(facade, _scaled(b.colour, 1.0 + 0.15 * b.side * p.sun))
        storey = b.height / (b.floors + 0.3)
        bay = (b.z1 - b.z0) / b.columns
        row, col = np.meshgrid(np.arange(b.floors), np.arange(b.columns), indexing="ij")
        wz0, wz1 = b.z0 + (col + 0.22) * bay, b.z0 + (col + 0.78) * bay
        wh0, wh1 = (row + 0.3) * storey, (row + 0.8) * storey
        zs = np.stack([wz0, wz0, wz1, wz1], -1).reshape(-1, 4)
        hs = np.stack([wh0, wh1, wh1, wh0], -1).reshape(-1, 4)
        keep = zs.min(1) > _NEAR + 0.3
        lit = np.array(b.lit, bool)[keep]
        zs, hs = zs[keep], hs[keep]
        if not len(zs):
            continue
        uv = _project(cam, _ground(np.full(zs.shape, b.x), zs, hs).reshape(-1, 3)).reshape(-1, 4, 2)
        if night:
            canvas.polys(uv[~lit], b.window_colour)
            canvas.polys(uv[lit], (90, 190, 235), canvas.emissive)
            canvas.polys(uv[lit], (90, 190, 235))
        else:
            canvas.polys(uv, b.window_colour)


def _tree(canvas: _Canvas, tree, rng: np.random.Generator) -> None:
    cam = canvas.camera
    trunk_top = tree.height - 1.2 * tree.crown
    trunk = _project(cam, _ground(np.array([tree.x - 0.15, tree.x - 0.15, tree.x + 0.15, tree.x + 0.15]),
                                  np.full(4, tree.z), np.array([0, trunk_top, trunk_top, 0])))
    canvas.poly(trunk, (40, 60, 80), 0)
    centre = tree.height - tree.crown
    for k in range(5):
        dx, dh = rng.normal(0, 0.35 * tree.crown, 2)
        radius = tree.crown * float(rng.uniform(0.55, 0.85))
        uv = _project(cam, _ground(np.array([tree.x + dx]), np.array([tree.z]), np.array([centre + dh])))[0]
        r = cam.fx * radius / tree.z
        colour = _scaled(tree.colour, 0.75 + 0.12 * k)
        c = tuple(int(round(v * _SCALE)) for v in uv)
        rr = int(round(r * _SCALE))
        cv2.circle(canvas.image, c, rr, _bgr(colour), -1, cv2.LINE_8, _SHIFT)
        cv2.circle(canvas.ids, c, rr, 0, -1, cv2.LINE_8, _SHIFT)


def _pole(canvas: _Canvas, pole) -> None:
    cam = canvas.camera
    r = 0.08
    uv = _project(cam, _ground(np.array([pole.x - r, pole.x - r, pole.x + r, pole.x + r]), np.full(4, pole.z),
                               np.array([0, pole.height, pole.height, 0])))
    colour = (110, 110, 115) if pole.lamp else (60, 60, 200) if pole.x > 0 else (160, 160, 160)
    canvas.poly(uv, colour, 0)
    if not pole.lamp:
        return
    toward = -1.0 if pole.x > 0 else 1.0
    arm_end = pole.x + toward * 1.6
    arm = _project(cam, _ground(np.array([pole.x, pole.x, arm_end, arm_end]), np.full(4, pole.z),
                                np.array([pole.height - 0.1, pole.height, pole.height, pole.height - 0.1])))
    canvas.poly(arm, colour, 0)
    head = _project(cam, _ground(np.array([arm_end - 0.3, arm_end - 0.3, arm_end + 0.3, arm_end + 0.3]),
                                 np.full(4, pole.z), np.array([pole.height - 0.25, pole.height - 0.05,
                                                              pole.height - 0.05, pole.height - 0.25])))
    canvas.poly(head, (200, 230, 240) if canvas.lights_on else (150, 150, 150), 0)
    if canvas.lights_on:
        u, v = head.mean(0)
        canvas.glow.append((u, v, cam.fx * 0.9 / pole.z, (120, 200, 255)))
        cv2.fillConvexPoly(canvas.emissive, _fixed(head), (200, 235, 255), cv2.LINE_8, _SHIFT)
        pool = _project(cam, _ground(arm_end + 5.0 * np.cos(np.linspace(0, 2 * np.pi, 12)),
                                     pole.z + 5.0 * np.sin(np.linspace(0, 2 * np.pi, 12))))
        if pole.z > 5.5:
            canvas.pools.append((pool, 0.6))


def _box_faces(lo: np.ndarray, hi: np.ndarray):
    """Yield (axis, side, (4, 3) corners in object coordinates) of a box's faces but its bottom."""
    for axis, side in _KITTI_FACES:
        a, b = [i for i in range(3) if i != axis]
        fixed = hi[axis] if side else lo[axis]
        corners = np.zeros((4, 3))
        corners[:, axis] = fixed
        corners[:, a] = [lo[a], lo[a], hi[a], hi[a]]
        corners[:, b] = [lo[b], hi[b], hi[b], lo[b]]
        yield axis, side, corners


def _draw_object(canvas: _Canvas, obj: SceneObject, oid: int) -> None:
    cam, p = canvas.camera, canvas.params
    parts = shapes.shape(obj)
    c, s = math.cos(obj.rotation_y), math.sin(obj.rotation_y)
    axes_world = np.array([[c, 0, -s], [0, -1, 0], [s, 0, c]])  # object x, h, w in camera coordinates

    def centre_depth(part) -> float:
        if isinstance(part, shapes.Box):
            point = np.array([[sum(part.x) / 2, sum(part.h) / 2, sum(part.w) / 2]])
        elif isinstance(part, shapes.Ball):
            point = np.array([[part.x, part.h, part.w]])
        else:
            point = (np.array([part.start]) + np.array([part.end])) / 2
        return float(np.linalg.norm(_to_camera(obj, point)))

    for part in sorted(parts, key=centre_depth, reverse=True):
        if isinstance(part, shapes.Box):
            lo = np.array([part.x[0], part.h[0], part.w[0]])
            hi = np.array([part.x[1], part.h[1], part.w[1]])
            for axis, side, corners in _box_faces(lo, hi):
                world = _to_camera(obj, corners)
                normal = axes_world[axis] * (1 if side else -1)
                if normal @ (-world.mean(0)) <= 0:
                    continue  # back face
                light = 1.12 if axis == 1 else 0.9 if axis == 0 else 0.8 + canvas.shade * p.sun * normal[0]
                canvas.poly(_project(cam, world), _scaled(part.colour, light), oid)
                if part.glass is not None and axis != 1:
                    _panes(canvas, obj, part, axis, side, corners)
                outward = side == (part.lamp == "head")
                if part.lamp is not None and axis == 0 and outward and canvas.lights_on:
                    u, v = _project(cam, world).mean(0)
                    z = world[:, 2].mean()
                    radius = cam.fx * (0.3 if part.lamp == "head" else 0.18) / z
                    colour = (230, 245, 255) if part.lamp == "head" else (40, 40, 255)
                    canvas.glow.append((u, v, radius, colour))
                    cv2.fillConvexPoly(canvas.emissive, _fixed(_project(cam, world)), colour, cv2.LINE_8, _SHIFT)
        elif isinstance(part, shapes.Ball):
            centre = _to_camera(obj, np.array([[part.x, part.h, part.w]]))
            uv = _project(cam, centre)[0]
            z = max(centre[0, 2], _NEAR)
            axes = (int(round(cam.fx * part.radius / z * _SCALE)), int(round(cam.fy * part.radius * 1.2 / z * _SCALE)))
            cu = (int(round(uv[0] * _SCALE)), int(round(uv[1] * _SCALE)))
            cv2.ellipse(canvas.image, cu, axes, 0, 0, 360, _bgr(part.colour), -1, cv2.LINE_8, _SHIFT)
            cv2.ellipse(canvas.ids, cu, axes, 0, 0, 360, oid, -1, cv2.LINE_8, _SHIFT)
        else:
            ends = _to_camera(obj, np.array([part.start, part.end]))
            uv = _fixed(_project(cam, ends))
            z = max(float(ends[:, 2].mean()), _NEAR)
            thick = max(1, int(round(cam.fx * part.thickness / z)))
            cv2.line(canvas.image, tuple(uv[0]), tuple(uv[1]), _bgr(part.colour), thick, cv2.LINE_8, _SHIFT)
            cv2.line(canvas.ids, tuple(uv[0]), tuple(uv[1]), oid, thick, cv2.LINE_8, _SHIFT)


def _panes(canvas: _Canvas, obj: SceneObject, part, axis: int, side: int, corners: np.ndarray) -> None:
    """Window panes on a vertical face: a band of the face's height, split into panes on side faces."""
    across = 2 if axis == 0 else 0  # the face's horizontal axis in object coordinates
    lo, hi = corners[:, across].min(), corners[:, across].max()
    h0, h1 = part.h
    g0, g1 = h0 + part.glass[0] * (h1 - h0), h0 + part.glass[1] * (h1 - h0)
    panes = 1 if axis == 0 else part.panes
    span = (hi - lo) / panes
    quads = []
    offset = corners[0, axis] + (0.01 if side else -0.01)
    for k in range(panes):
        a0, a1 = lo + (k + 0.08) * span, lo + (k + 0.92) * span
        quad = np.zeros((4, 3))
        quad[:, axis] = offset
        quad[:, across] = [a0, a0, a1, a1]
        quad[:, 1] = [g0, g1, g1, g0]
        quads.append(_project(canvas.camera, _to_camera(obj, quad)))
    tone = shapes._GLASS if canvas.params.timeofday == "day" else (40, 30, 25)
    canvas.polys(np.array(quads), tone)


# ---------------------------------------------------------------- light, weather, sensor

def _finish(canvas: _Canvas, rng: np.random.Generator) -> np.ndarray:
    p = canvas.params
    h, w = p.height, p.width
    image = canvas.image.astype(np.float32)
    ox, oy = (int(v) for v in rng.integers(0, 64, 2))
    grain = _texture(h, w)[oy:oy + h, ox:ox + w]
    image += (grain * 9.0)[..., None]
    if p.weather != "clear":  # flat light: less contrast
        mean = image.reshape(-1, 3).mean(0)
        image = 0.75 * image + 0.25 * mean
    if p.timeofday != "day":
        small = (max(1, w // 4), max(1, h // 4))
        light = np.full((small[1], small[0]), 0.55 if p.timeofday == "dusk" else 0.16, np.float32)
        for polygon, strength in canvas.pools:
            layer = np.zeros_like(light)
            cv2.fillPoly(layer, [_fixed(polygon / 4.0)], strength, cv2.LINE_8, _SHIFT)
            light += layer
        light = cv2.GaussianBlur(light, (0, 0), max(1.0, small[1] / 25))
        light = cv2.resize(np.minimum(light, 1.1), (w, h), interpolation=cv2.INTER_LINEAR)
        tint = np.array((0.85, 0.92, 1.08) if p.timeofday == "dusk" else (1.05, 0.95, 0.85), np.float32)
        image *= light[..., None] * tint
        image = np.maximum(image, canvas.emissive.astype(np.float32))
        if canvas.glow:
            glow = np.zeros((small[1], small[0], 3), np.float32)
            for u, v, radius, colour in canvas.glow:
                cv2.circle(glow, (int(round(u / 4 * _SCALE)), int(round(v / 4 * _SCALE))),
                           max(1, int(round(radius / 4 * _SCALE))), colour, -1, cv2.LINE_8, _SHIFT)
            glow = cv2.GaussianBlur(glow, (0, 0), max(1.0, small[1] / 40))
            image += cv2.resize(glow, (w, h), interpolation=cv2.INTER_LINEAR) * 0.9
    if p.weather == "rain":
        streaks = np.zeros((h, w), np.uint8)
        n = int(0.0012 * w * h)
        x = rng.uniform(0, w, n)
        y = rng.uniform(0, h, n)
        length = rng.uniform(0.02, 0.06, n) * h
        lines = np.stack([np.stack([x, y], 1), np.stack([x + 0.15 * length, y + length], 1)], 1)
        cv2.polylines(streaks, list(_fixed(lines)), False, 255, 1, cv2.LINE_8, _SHIFT)
        image += cv2.GaussianBlur(streaks, (3, 3), 0)[..., None].astype(np.float32) * 0.18
    image *= 2.0 ** p.exposure
    if p.motion_blur >= 1.5:
        size = int(math.ceil(p.motion_blur)) | 1
        kernel = np.zeros((size, size), np.float32)
        angle = math.radians(p.blur_angle)
        centre = size // 2
        for t in np.linspace(-0.5, 0.5, 2 * size):
            kernel[int(round(centre + t * p.motion_blur * math.sin(angle))),
                   int(round(centre + t * p.motion_blur * math.cos(angle)))] += 1
        image = cv2.filter2D(image, -1, kernel / kernel.sum())
    else:
        image = cv2.GaussianBlur(image, (3, 3), 0.6)
    image += rng.standard_normal(image.shape, dtype=np.float32) * np.float32(p.noise)
    return np.clip(image, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- labels

def _alpha(obj: SceneObject) -> float:
    x, _, z = obj.location
    return math.remainder(obj.rotation_y - math.atan2(x, z), 2 * math.pi)


def _label(canvas: _Canvas, obj: SceneObject, oid: int, own: int, full: np.ndarray) -> ObjectLabel | None:
    p = canvas.params
    x1, y1, x2, y2 = full
    cx1, cy1, cx2, cy2 = max(x1, 0), max(y1, 0), min(x2, p.width), min(y2, p.height)
    if own == 0 or cx2 <= cx1 or cy2 <= cy1:
        return None
    area = (x2 - x1) * (y2 - y1)
    truncation = float(np.clip(1 - (cx2 - cx1) * (cy2 - cy1) / area, 0, 1))
    r0, c0 = max(0, int(y1) - 2), max(0, int(x1) - 2)
    mask = canvas.ids[r0:int(math.ceil(y2)) + 2, c0:int(math.ceil(x2)) + 2] == oid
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
    canvas = _Canvas(params)
    rng = np.random.default_rng(params.texture_seed)
    _sky(canvas)
    _road(canvas, rng)
    _buildings(canvas)
    assert len(params.objects) < 255, "the id map is uint8"
    items: list[tuple[float, str, int, object]] = []
    items += [(t.z, "tree", i, t) for i, t in enumerate(params.trees)]
    items += [(q.z, "pole", i, q) for i, q in enumerate(params.poles)]
    items += [(o.location[2], "object", i, o) for i, o in enumerate(params.objects)]
    own_pixels: dict[int, int] = {}
    full_boxes: dict[int, np.ndarray] = {}
    for _, kind, index, item in sorted(items, key=lambda t: (-t[0], t[1], t[2])):
        if kind == "tree":
            _tree(canvas, item, rng)
        elif kind == "pole":
            _pole(canvas, item)
        else:
            corners = box_corners(item)
            if corners[:, 2].min() <= _NEAR:
                continue
            uv = _project(canvas.camera, corners)
            full = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
            if full[2] <= 0 or full[0] >= params.width or full[3] <= 0 or full[1] >= params.height:
                continue
            oid = index + 1
            _draw_object(canvas, item, oid)
            full_boxes[index] = full
            r0, c0 = max(0, int(full[1]) - 2), max(0, int(full[0]) - 2)
            own_pixels[index] = int((canvas.ids[r0:int(math.ceil(full[3])) + 2, c0:int(math.ceil(full[2])) + 2]
                                     == oid).sum())
    labels = []
    for index in sorted(full_boxes, key=lambda i: -params.objects[i].location[2]):
        label = _label(canvas, params.objects[index], index + 1, own_pixels[index], full_boxes[index])
        if label is not None:
            labels.append(label)
    return _finish(canvas, rng), labels
