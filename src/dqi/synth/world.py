"""The static world: sky and skyline, road, kerbs and markings, buildings, trees and poles."""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from dqi.synth.canvas import NEAR, OCCLUDER, SCALE, SHIFT, Canvas, bgr, fixed, ground, project, scaled

_SKY = {  # (top, horizon) BGR per time of day and weather
    ("day", "clear"): ((200, 130, 60), (235, 205, 170)), ("day", "overcast"): ((170, 165, 160), (205, 200, 195)),
    ("day", "rain"): ((130, 125, 120), (165, 160, 155)), ("dusk", "clear"): ((120, 60, 50), (110, 150, 235)),
    ("dusk", "overcast"): ((110, 95, 95), (120, 135, 165)), ("dusk", "rain"): ((90, 80, 80), (110, 115, 130)),
    ("night", "clear"): ((30, 12, 8), (60, 40, 30)), ("night", "overcast"): ((30, 25, 25), (55, 50, 50)),
    ("night", "rain"): ((25, 22, 22), (45, 42, 42)),
}


_CLOUD = {"day": (235, 235, 238), "dusk": (140, 165, 215), "night": (45, 42, 42)}


@lru_cache(maxsize=4)
def _cloud_field(rows: int, width: int) -> np.ndarray:
    """(rows, 2 W) float32 in [0, 1]: a fixed field of soft blobs, wider than the frame."""
    rng = np.random.default_rng(1234)
    field = np.zeros((rows, 2 * width), np.float32)
    for cells, weight in ((6, 1.0), (14, 0.5), (30, 0.25)):
        coarse = rng.standard_normal((max(2, rows * cells // width + 2), 2 * cells + 2)).astype(np.float32)
        field += weight * cv2.resize(coarse, (2 * width, rows), interpolation=cv2.INTER_CUBIC)
    return (field - field.min()) / max(float(field.max() - field.min()), 1e-6)


def sky(canvas: Canvas, rng: np.random.Generator) -> int:
    p, cam = canvas.params, canvas.camera
    horizon = int(round(cam.cy))
    top, bottom = (np.array(c, np.float32) for c in _SKY[(p.timeofday, p.weather)])
    rows = max(horizon + 1, 1)
    t = np.linspace(0, 1, rows, dtype=np.float32)[:, None] ** 0.7
    column = top * (1 - t) + bottom * t
    offset = int(rng.integers(0, p.width))
    if p.world_seed >= 0:  # a drive's sky: the same clouds in every frame (they are at infinity)
        offset = int(np.random.default_rng([p.world_seed, 1]).integers(0, p.width))
    if p.clouds > 0:  # clouds: the part of the field above a threshold set by the cover
        # blended at a quarter of the resolution (clouds are soft), then scaled up
        small_rows, small_width = max(2, rows // 4), max(2, p.width // 4)
        field = _cloud_field(small_rows, small_width)[:, offset // 4:offset // 4 + small_width]
        cover = np.clip((field - (1.0 - p.clouds)) * 4.0, 0.0, 0.85)[..., None]
        cloud = np.array(_CLOUD[p.timeofday], np.float32) * (0.75 if p.weather == "rain" else 1.0)
        small = np.linspace(0, 1, small_rows, dtype=np.float32)[:, None] ** 0.7
        blend = (top * (1 - small) + bottom * small)[:, None, :] * (1 - cover) + cloud * cover
        canvas.image[:rows] = cv2.resize(blend, (p.width, rows), interpolation=cv2.INTER_LINEAR).astype(np.uint8)
    else:
        canvas.image[:rows] = column.astype(np.uint8)[:, None, :]
    # The skyline: distant blocks at the horizon, in a hazy tone between sky and grey.
    tone = 0.75 * bottom + 0.25 * np.array((90, 90, 95), np.float32) if p.timeofday == "day" else 0.8 * bottom
    n = len(p.skyline)
    edges = np.linspace(0, p.width, n + 1)
    quads = np.array([[[edges[i], horizon + 1], [edges[i], horizon - v * 0.1 * p.height],
                       [edges[i + 1], horizon - v * 0.1 * p.height], [edges[i + 1], horizon + 1]]
                      for i, v in enumerate(p.skyline)])
    canvas.polys(quads, tone)
    return horizon


def _quads(cam, x0, x1, z0, z1, h=0.0) -> np.ndarray:
    """(N, 4, 2) pixel quads of ground rectangles [x0, x1] x [z0, z1] at height h (arrays broadcast)."""
    x0, x1, z0, z1, h = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, float)) for v in (x0, x1, z0, z1, h)))
    xs = np.stack([x0, x0, x1, x1], 1)
    zs = np.stack([z0, z1, z1, z0], 1)
    return project(cam, ground(xs, zs, h[:, None]).reshape(-1, 3)).reshape(-1, 4, 2)


def _segments(near: float, far: float, gap: tuple[float, float] | None) -> list[tuple[float, float]]:
    if gap is None:
        return [(near, far)]
    return [(near, max(near, gap[0])), (min(far, gap[1]), far)]


def road(canvas: Canvas, rng: np.random.Generator) -> None:
    p, cam = canvas.params, canvas.camera
    left, right = p.road_edges()
    far, near = 400.0, 0.8
    verge = (60, 100, 95) if rng.random() < 0.5 else (70, 120, 80)
    if p.world_seed >= 0:
        verge = (60, 100, 95) if np.random.default_rng([p.world_seed, 2]).random() < 0.5 else (70, 120, 80)
    horizon = int(round(cam.cy))
    canvas.image[horizon:] = bgr(verge)
    canvas.on("ground")
    canvas.mark(lambda buffer, code: buffer.__setitem__(slice(max(0, horizon), None), code))
    asphalt = scaled((95, 92, 90), p.road_tint * (0.8 if p.weather == "rain" else 1.0))
    pavement, kerb, white = (150, 150, 148), (185, 185, 185), (225, 228, 230)
    gap = None if p.cross_street <= 0 else (p.cross_street - 5.0, p.cross_street + 5.0)
    spans = _segments(near, far, gap)
    for z0, z1 in spans:
        canvas.polys(_quads(cam, [left - p.sidewalk, right], [left, right + p.sidewalk], z0, z1), pavement)
    if gap is not None:
        canvas.polys(_quads(cam, -150.0, 150.0, gap[0] + 0.5, gap[1] - 0.5), asphalt)
    canvas.poly(_quads(cam, left, right, near, far)[0], asphalt)
    for z0, z1 in spans:
        canvas.polys(_quads(cam, [left - 0.15, right], [left, right + 0.15], z0, z1, 0.12), kerb)
        # solid edge lines
        canvas.polys(_quads(cam, [left + 0.15, right - 0.3], [left + 0.3, right - 0.15], z0, z1), white)
    # dashed lane dividers: 3 m dashes every 12 m, none inside the crossing
    first = float(rng.uniform(0, 12))
    if p.marking_phase >= 0:  # a drive: the dashes stay where they are on the road as the ego moves
        first = p.marking_phase % 12.0
    z0 = np.arange(first, 160, 12.0)
    z0 = z0[z0 > 1.5]
    if gap is not None:
        z0 = z0[(z0 + 3.0 < gap[0]) | (z0 > gap[1])]
    x = left + np.arange(1, p.lanes) * p.lane_width
    xs, zs = np.meshgrid(x, z0, indexing="ij")
    if xs.size:
        canvas.polys(_quads(cam, xs.ravel() - 0.07, xs.ravel() + 0.07, zs.ravel(), zs.ravel() + 3.0), white)
    if gap is not None:  # a zebra crossing before the junction
        stripes = left + 0.3 + np.arange(0, right - left - 0.6, 1.0)
        canvas.polys(_quads(cam, stripes, stripes + 0.5, gap[0] - 3.5, gap[0] - 0.5), white)
    # sidewalk slabs: joints every 2 m on both sides
    zj = np.arange(2.0, 60.0, 2.0) if p.marking_phase < 0 else np.arange(2.0 + p.marking_phase % 2.0, 60.0, 2.0)
    if gap is not None:
        zj = zj[(zj < gap[0]) | (zj > gap[1])]
    canvas.polys(_quads(cam, np.r_[np.full(len(zj), left - p.sidewalk), np.full(len(zj), right)],
                        np.r_[np.full(len(zj), left), np.full(len(zj), right + p.sidewalk)],
                        np.r_[zj, zj], np.r_[zj, zj] + 0.08), (120, 120, 120))
    if canvas.lights_on:  # the ego car's headlights on the road ahead
        canvas.pools.append((_quads(cam, -2.0, 2.0, 2.0, 35.0)[0], 0.9))


def buildings(canvas: Canvas) -> None:
    p, cam = canvas.params, canvas.camera
    night = p.timeofday == "night"
    for b in sorted(p.buildings, key=lambda b: -b.z0):
        z0, z1 = max(b.z0, NEAR + 0.3), b.z1
        if z1 <= z0:
            continue
        facade = project(cam, ground(np.array([b.x] * 4), np.array([z0, z0, z1, z1]),
                                       np.array([0, b.height, b.height, 0])))
        if b.z0 > NEAR + 0.3:  # the end wall facing the camera
            depth = b.x + b.side * 12.0
            end = project(cam, ground(np.array([b.x, b.x, depth, depth]), np.array([b.z0] * 4),
                                        np.array([0, b.height, b.height, 0])))
            canvas.on("z", b.z0)
            canvas.poly(end, scaled(b.colour, 0.75))
        canvas.on("x", b.x)
        canvas.poly(facade, scaled(b.colour, 1.0 + 0.15 * b.side * p.sun))
        storey = b.height / (b.floors + 0.3)
        bay = (b.z1 - b.z0) / b.columns
        row, col = np.meshgrid(np.arange(b.floors), np.arange(b.columns), indexing="ij")
        wz0, wz1 = b.z0 + (col + 0.22) * bay, b.z0 + (col + 0.78) * bay
        wh0, wh1 = (row + 0.3) * storey, (row + 0.8) * storey
        zs = np.stack([wz0, wz0, wz1, wz1], -1).reshape(-1, 4)
        hs = np.stack([wh0, wh1, wh1, wh0], -1).reshape(-1, 4)
        keep = zs.min(1) > NEAR + 0.3
        lit = np.array(b.lit, bool)[keep]
        zs, hs = zs[keep], hs[keep]
        if not len(zs):
            continue
        uv = project(cam, ground(np.full(zs.shape, b.x), zs, hs).reshape(-1, 3)).reshape(-1, 4, 2)
        if night:
            canvas.polys(uv[~lit], b.window_colour)
            canvas.lamp(uv[lit], (90, 190, 235), 0)
            canvas.polys(uv[lit], (90, 190, 235))
        else:
            canvas.polys(uv, b.window_colour)


def tree(canvas: Canvas, tree, rng: np.random.Generator) -> None:
    cam = canvas.camera
    if tree.seed >= 0:  # a drive's tree: the same crown in every frame
        rng = np.random.default_rng(tree.seed)
    trunk_top = tree.height - 1.2 * tree.crown
    trunk = project(cam, ground(np.array([tree.x - 0.15, tree.x - 0.15, tree.x + 0.15, tree.x + 0.15]),
                                  np.full(4, tree.z), np.array([0, trunk_top, trunk_top, 0])))
    canvas.on("z", tree.z)
    canvas.poly(trunk, (40, 60, 80), OCCLUDER)
    centre = tree.height - tree.crown
    for k in range(5):
        dx, dh = rng.normal(0, 0.35 * tree.crown, 2)
        radius = tree.crown * float(rng.uniform(0.55, 0.85))
        uv = project(cam, ground(np.array([tree.x + dx]), np.array([tree.z]), np.array([centre + dh])))[0]
        r = cam.fx * radius / tree.z
        colour = scaled(tree.colour, 0.75 + 0.12 * k)
        c = tuple(int(v) for v in fixed(uv))
        rr = int(round(r * SCALE))
        cv2.circle(canvas.image, c, rr, bgr(colour), -1, cv2.LINE_8, SHIFT)
        cv2.circle(canvas.ids, c, rr, OCCLUDER, -1, cv2.LINE_8, SHIFT)
        canvas.mark(lambda buffer, code, c=c, rr=rr: cv2.circle(buffer, c, rr, code, -1, cv2.LINE_8, SHIFT))


def pole(canvas: Canvas, pole) -> None:
    cam = canvas.camera
    r = 0.08
    uv = project(cam, ground(np.array([pole.x - r, pole.x - r, pole.x + r, pole.x + r]), np.full(4, pole.z),
                               np.array([0, pole.height, pole.height, 0])))
    colour = (110, 110, 115) if pole.lamp else (60, 60, 200) if pole.x > 0 else (160, 160, 160)
    canvas.on("z", pole.z)
    canvas.poly(uv, colour, OCCLUDER)
    if not pole.lamp:
        return
    toward = -1.0 if pole.x > 0 else 1.0
    arm_end = pole.x + toward * 1.6
    arm = project(cam, ground(np.array([pole.x, pole.x, arm_end, arm_end]), np.full(4, pole.z),
                                np.array([pole.height - 0.1, pole.height, pole.height, pole.height - 0.1])))
    canvas.poly(arm, colour, OCCLUDER)
    head = project(cam, ground(np.array([arm_end - 0.3, arm_end - 0.3, arm_end + 0.3, arm_end + 0.3]),
                                 np.full(4, pole.z), np.array([pole.height - 0.25, pole.height - 0.05,
                                                              pole.height - 0.05, pole.height - 0.25])))
    canvas.poly(head, (200, 230, 240) if canvas.lights_on else (150, 150, 150), OCCLUDER)
    if canvas.lights_on:
        u, v = head.mean(0)
        canvas.glow.append((u, v, cam.fx * 0.9 / pole.z, (120, 200, 255), OCCLUDER))
        canvas.lamp(head[None], (200, 235, 255), OCCLUDER)
        pool = project(cam, ground(arm_end + 5.0 * np.cos(np.linspace(0, 2 * np.pi, 12)),
                                     pole.z + 5.0 * np.sin(np.linspace(0, 2 * np.pi, 12))))
        if pole.z > 5.5:
            canvas.pools.append((pool, 0.6))
