"""Shared drawing state and pinhole geometry of the renderer.

Polygons are filled with OpenCV at 1/16-pixel precision (`SHIFT` fractional bits). Every annotated
object is drawn twice, into the image and, with its id, into `Canvas.ids`; occluders draw 0 there.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from dqi.synth.scene import CAMERA_HEIGHT, Camera, SceneObject, SceneParams

SHIFT = 4  # cv2 fixed-point bits: polygon vertices at 1/16 pixel
SCALE = 1 << SHIFT
NEAR = 0.5  # metres: geometry closer than this is clamped
OCCLUDER = 255  # id-map value of trees and poles (0: the static world behind everything, 1-254: objects)


def project(camera: Camera, points: np.ndarray) -> np.ndarray:
    """(N, 3) camera coordinates -> (N, 2) pixels."""
    z = np.maximum(points[:, 2], NEAR)
    return np.stack([camera.fx * points[:, 0] / z + camera.cx, camera.fy * points[:, 1] / z + camera.cy], 1)


def fixed(uv: np.ndarray) -> np.ndarray:
    """Image coordinates (pixel i spans [i, i + 1), as boxes count them) -> cv2 fixed-point vertices.

    OpenCV centres pixel i on the coordinate i, hence the half-pixel shift.
    """
    return np.round((np.asarray(uv) - 0.5) * SCALE).astype(np.int32)


def ground(x: np.ndarray, z: np.ndarray, height: np.ndarray | float = 0.0) -> np.ndarray:
    x, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(z, float))
    return np.stack([x, CAMERA_HEIGHT - np.broadcast_to(height, x.shape), z], -1)


def to_camera(obj: SceneObject, points: np.ndarray) -> np.ndarray:
    """(N, 3) object coordinates (x length, h height, w across) -> camera coordinates."""
    c, s = math.cos(obj.rotation_y), math.sin(obj.rotation_y)
    x, h, w = points[:, 0], points[:, 1], points[:, 2]
    lx, ly, lz = obj.location
    return np.stack([lx + c * x + s * w, ly - h, lz - s * x + c * w], 1)


def box_corners(obj: SceneObject) -> np.ndarray:
    """(8, 3) corners of the object's KITTI 3D box, camera coordinates."""
    height, width, length = obj.dimensions
    xs, hs, ws = np.meshgrid([-length / 2, length / 2], [0, height], [-width / 2, width / 2], indexing="ij")
    return to_camera(obj, np.stack([xs.ravel(), hs.ravel(), ws.ravel()], 1))


class Canvas:
    """The image, the id map and the light layers, drawn together.

    In fog (`SceneParams.fog_visibility` > 0) the canvas also keeps, per pixel, which surface is seen
    there (`surface`, a code into `surfaces`): the sky, the ground plane, a facade plane x = const or
    a thing at one distance. `depth()` turns them into metres along each pixel's ray.
    """

    def __init__(self, params: SceneParams) -> None:
        self.params = params
        self.camera = params.camera
        h, w = params.height, params.width
        self.image = np.zeros((h, w, 3), np.uint8)
        self.ids = np.zeros((h, w), np.uint8)
        # Light sources, each with the id-map value of what it belongs to, so that a lamp hidden by a
        # nearer thing does not shine through it: (u, v, radius, colour, owner) and (polygons, colour, owner).
        self.glow: list[tuple[float, float, float, tuple[float, float, float], int]] = []
        self.lamps: list[tuple[list[np.ndarray], tuple[int, int, int], int]] = []
        self.pools: list[tuple[np.ndarray, float]] = []  # ground polygons lit at night, intensity
        self.lights_on = params.timeofday != "day"
        self.shade = 0.35 if params.weather == "clear" and params.timeofday == "day" else 0.15
        # (kind, value): ("sky", inf), ("ground", 0), ("x", x of a vertical plane), ("z", distance)
        self.surfaces: list[tuple[str, float]] = [("sky", math.inf), ("ground", 0.0)]
        self.surface = np.zeros((h, w), np.float32) if params.fog_visibility > 0 else None
        self._code: float | None = None

    def on(self, kind: str, value: float = 0.0) -> None:
        """What the next drawing calls paint, for the depth map: "ground", ("x", x) or ("z", distance)."""
        if self.surface is None:
            return
        if kind == "ground":
            self._code = 1.0
        else:
            self.surfaces.append((kind, float(value)))
            self._code = float(len(self.surfaces) - 1)

    def mark(self, draw) -> None:
        """Paint the current surface with `draw(surface_buffer, code)` (for shapes drawn with cv2 directly)."""
        if self.surface is not None and self._code is not None:
            draw(self.surface, self._code)

    def poly(self, uv: np.ndarray, colour, oid: int | None = None) -> None:
        pts = fixed(uv)
        cv2.fillConvexPoly(self.image, pts, bgr(colour), cv2.LINE_8, SHIFT)
        if oid is not None:
            cv2.fillConvexPoly(self.ids, pts, oid, cv2.LINE_8, SHIFT)
        self.mark(lambda buffer, code: cv2.fillConvexPoly(buffer, pts, code, cv2.LINE_8, SHIFT))

    def lamp(self, uvs: np.ndarray, colour, owner: int) -> None:
        """Polygons (N, K, 2) that emit light at dusk and night (not darkened), where `owner` stays visible."""
        if len(uvs):
            self.lamps.append((list(fixed(uvs)), bgr(colour), owner))

    def polys(self, uvs: np.ndarray, colour, layer: np.ndarray | None = None) -> None:
        if len(uvs):
            pts = list(fixed(uvs))
            cv2.fillPoly(self.image if layer is None else layer, pts, bgr(colour), cv2.LINE_8, SHIFT)
            if layer is None:
                self.mark(lambda buffer, code: cv2.fillPoly(buffer, pts, code, cv2.LINE_8, SHIFT))

    def depth(self) -> np.ndarray:
        """(H, W) float32 distance in metres along each pixel's ray to what it sees (inf: the sky).

        Objects (id map 1-254) are at their location's distance; the static world at its surface's.
        """
        p, cam = self.params, self.camera
        h, w = p.height, p.width
        kinds = [kind for kind, _ in self.surfaces]
        values = np.array([value for _, value in self.surfaces], np.float64)
        codes = self.surface.astype(np.int32)
        u = np.arange(w, dtype=np.float64) + 0.5 - cam.cx  # pixel centres relative to the principal point
        v = np.arange(h, dtype=np.float64) + 0.5 - cam.cy
        with np.errstate(divide="ignore", invalid="ignore"):
            ground_z = np.where(v > 0, cam.fy * CAMERA_HEIGHT / v, np.inf)[:, None]
            plane_z = cam.fx * values[codes] / u[None, :]
        kind_of = np.array([{"sky": 0, "ground": 1, "x": 2, "z": 3}[kind] for kind in kinds])[codes]
        z = np.select([kind_of == 1, kind_of == 2, kind_of == 3], [np.broadcast_to(ground_z, (h, w)), plane_z,
                                                                   values[codes]], np.inf)
        object_z = np.full(256, np.nan)
        object_z[1:len(p.objects) + 1] = [obj.location[2] for obj in p.objects]
        on_object = ~np.isnan(object_z[self.ids])
        z = np.where(on_object, object_z[self.ids], z)
        z = np.where(np.isfinite(z) & (z > 0), np.maximum(z, NEAR), np.inf)
        ray = np.sqrt(1.0 + (u[None, :] / cam.fx) ** 2 + (v[:, None] / cam.fy) ** 2)
        return (z * ray).astype(np.float32)


def bgr(colour) -> tuple[int, int, int]:
    return tuple(int(min(255, max(0, round(c)))) for c in colour)


def scaled(colour, factor: float) -> tuple[float, float, float]:
    return tuple(min(255.0, c * factor) for c in colour)
