"""Random scene parameters, drawn apart from rendering them.

`sample_scene(rng, size)` makes every random choice of one frame and returns a plain `SceneParams`;
`dqi.synth.render.render_scene(params)` is a pure function of it. A study can therefore record
and replay exactly what was drawn.

World and camera follow KITTI's conventions: camera coordinates with x right, y down, z forward,
the camera 1.65 m above a flat road with no pitch, intrinsics those of KITTI's P2 scaled to the
image size. An object's location is the bottom centre of its 3D box, its dimensions are
(height, width, length) in metres and `rotation_y` turns its length axis about the camera's y axis
(KITTI: -pi/2 drives away from the camera, +pi/2 comes towards it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

CAMERA_HEIGHT = 1.65  # metres above the road (KITTI's Velodyne rig)
KITTI_SIZE = (1242, 375)
KITTI_FOCAL = 721.5377
KITTI_CENTRE = (609.5593, 172.854)

TIMES_OF_DAY = ("day", "dusk", "night")
WEATHERS = ("clear", "overcast", "rain")
# their names in attributes.csv: BDD100K's `timeofday` and `weather` values
BDD100K_TIMEOFDAY = {"day": "daytime", "dusk": "dawn/dusk", "night": "night"}
BDD100K_WEATHER = {"clear": "clear", "overcast": "overcast", "rain": "rainy", "foggy": "foggy"}
# Weathers a caller may ask for (`dqi synth --weather`); "foggy" is drawn as overcast light seen through
# fog of a meteorological visibility in FOG_VISIBILITY (metres), rendered by depth (`dqi.synth.sensor`).
REQUESTABLE_WEATHERS = ("clear", "overcast", "rain", "foggy")
FOG_VISIBILITY = (30.0, 250.0)
_CLOUDS = {"clear": (0.0, 0.45), "overcast": (0.6, 0.95), "rain": (0.75, 1.0)}
# KITTI's type names; "Bus" is a documented extension (KITTI has no bus class).
CLASSES = ("Car", "Van", "Truck", "Bus", "Pedestrian", "Cyclist")

# Mean (h, w, l) in metres and their spread; the KITTI means for Car/Van/Truck/Pedestrian/Cyclist.
_DIMENSIONS = {
    "Car": ((1.53, 1.63, 3.88), (0.12, 0.10, 0.40)),
    "Van": ((2.21, 1.90, 5.08), (0.20, 0.10, 0.50)),
    "Truck": ((3.25, 2.59, 10.1), (0.35, 0.12, 1.80)),
    "Bus": ((3.10, 2.55, 11.5), (0.20, 0.05, 1.20)),
    "Pedestrian": ((1.76, 0.66, 0.84), (0.11, 0.08, 0.15)),
    "Cyclist": ((1.73, 0.60, 1.76), (0.09, 0.06, 0.12)),
}
# BGR: white, silver, grey, black, red, dark red, blue, navy, green, yellow, beige, orange
_VEHICLE_COLOURS = np.array([
    (235, 235, 235), (190, 192, 195), (120, 120, 125), (35, 35, 38), (40, 40, 200), (30, 30, 120),
    (190, 110, 40), (90, 50, 25), (60, 120, 50), (40, 200, 230), (150, 180, 200), (30, 120, 230)], np.float64)
_CLOTHES = np.array([
    (40, 40, 40), (120, 70, 30), (60, 60, 160), (180, 180, 180), (30, 100, 40), (90, 40, 100),
    (20, 60, 120), (150, 120, 60), (200, 200, 60), (70, 70, 70)], np.float64)
_SKIN = np.array([(140, 170, 220), (110, 140, 190), (70, 95, 140), (50, 70, 100)], np.float64)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: KITTI's P2 intrinsics scaled to the image size (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def for_size(cls, size: tuple[int, int]) -> Camera:
        width, height = size
        sx, sy = width / KITTI_SIZE[0], height / KITTI_SIZE[1]
        return cls(width, height, KITTI_FOCAL * sx, KITTI_FOCAL * sy, KITTI_CENTRE[0] * sx, KITTI_CENTRE[1] * sy)

    def projection_matrix(self) -> np.ndarray:
        """(3, 4) P2 as KITTI's calib files write it."""
        return np.array([[self.fx, 0, self.cx, 0], [0, self.fy, self.cy, 0], [0, 0, 1, 0]], np.float64)


@dataclass(frozen=True)
class SceneObject:
    """One annotated object: KITTI 3D box (camera coordinates, metres) and its look."""

    kind: str  # one of CLASSES
    dimensions: tuple[float, float, float]  # h, w, l
    location: tuple[float, float, float]  # x, y, z of the bottom centre
    rotation_y: float
    colour: tuple[float, float, float]  # main BGR colour (body, clothes)
    colour2: tuple[float, float, float]  # second BGR colour (cargo, trousers, bike)
    skin: tuple[float, float, float] = (140.0, 170.0, 220.0)
    stride: float = 0.0  # walking / pedalling phase in [0, 1); for vehicles, the body style


@dataclass(frozen=True)
class Building:
    side: int  # -1 left of the road, +1 right
    x: float  # facade plane, metres from the camera axis
    z0: float
    z1: float
    height: float
    colour: tuple[float, float, float]
    window_colour: tuple[float, float, float]
    floors: int
    columns: int
    lit: tuple[bool, ...]  # per window at night, row-major


@dataclass(frozen=True)
class Tree:
    x: float
    z: float
    height: float
    crown: float  # crown radius, metres
    colour: tuple[float, float, float]
    seed: int = -1  # draws the crown's blobs (a drive's trees keep their shape); -1: the frame's generator


@dataclass(frozen=True)
class Pole:
    x: float
    z: float
    height: float
    lamp: bool  # a street light (lit at dusk and night)


@dataclass(frozen=True)
class SceneParams:
    """Everything `render_scene` needs; a pure record of one frame's random draws."""

    width: int
    height: int
    timeofday: str
    weather: str
    exposure: float  # stops, added to the frame's exposure
    noise: float  # sensor noise standard deviation, [0, 255] scale
    motion_blur: float  # blur length in pixels (0: none)
    blur_angle: float  # degrees
    lanes: int
    ego_lane: int  # 0 = leftmost
    lane_width: float
    sidewalk: float  # width in metres
    road_tint: float  # asphalt brightness factor
    sun: float  # -1 light from the left, +1 from the right
    objects: tuple[SceneObject, ...]
    buildings: tuple[Building, ...]
    trees: tuple[Tree, ...]
    poles: tuple[Pole, ...]
    texture_seed: int  # picks noise, rain streaks and texture offsets
    skyline: tuple[float, ...] = field(default=())
    cross_street: float = 0.0  # z of a crossing street's centre line, metres (0: none)
    clouds: float = 0.0  # cloud cover of the sky, [0, 1]
    fog_visibility: float = 0.0  # metres at which fog leaves 2 % contrast (0: no fog)
    # A frame of a drive (`dqi.synth.drive`): the dashes and slab joints at the ego's position, and a drive's
    # own cloud field offset and verge colour. -1 for a still frame: the frame's generator draws them.
    marking_phase: float = -1.0  # z of the first lane dash, metres in [0, 12)
    world_seed: int = -1

    @property
    def camera(self) -> Camera:
        return Camera.for_size((self.width, self.height))

    def road_edges(self) -> tuple[float, float]:
        """x of the road's left and right kerb, metres."""
        left = -(self.ego_lane + 0.5) * self.lane_width
        return left, left + self.lanes * self.lane_width

    def attributes(self) -> dict[str, object]:
        """The columns of `attributes.csv` that come from the parameters alone.

        Time of day and weather are written in BDD100K's words (as the nuScenes reader gives them), so
        `dqi stats` pools synthetic and real frames by condition.
        """
        counts = {f"n_{kind.lower()}": sum(o.kind == kind for o in self.objects) for kind in CLASSES}
        weather = "foggy" if self.fog_visibility > 0 else self.weather
        return {"timeofday": BDD100K_TIMEOFDAY[self.timeofday], "weather": BDD100K_WEATHER[weather],
                "exposure": round(self.exposure, 4),
                "noise": round(self.noise, 4), "motion_blur": round(self.motion_blur, 4), "lanes": self.lanes,
                "clouds": round(self.clouds, 3), "street_lights": sum(p.lamp for p in self.poles),
                "junction": int(self.cross_street > 0),
                "n_placed": len(self.objects), **counts}


def _dims(rng: np.random.Generator, kind: str) -> tuple[float, float, float]:
    mean, spread = _DIMENSIONS[kind]
    values = np.asarray(mean) + rng.normal(0, 1, 3).clip(-2, 2) * np.asarray(spread)
    return tuple(round(float(v), 2) for v in values)


def _colour(rng: np.random.Generator, palette: np.ndarray, jitter: float = 18) -> tuple[float, float, float]:
    base = palette[rng.integers(len(palette))] + rng.normal(0, jitter, 3)
    return tuple(float(v) for v in base.clip(0, 255))


def _distance(rng: np.random.Generator, near: float, far: float) -> float:
    # Denser near the camera in depth, which spreads object heights evenly over the log scale.
    return float(near * (far / near) ** rng.random())


def _footprint(obj: SceneObject) -> tuple[float, float, float, float]:
    """Axis-aligned ground extent (x0, x1, z0, z1) of an object, metres."""
    _, w, length = obj.dimensions
    c, s = abs(math.cos(obj.rotation_y)), abs(math.sin(obj.rotation_y))
    half_x, half_z = (c * length + s * w) / 2, (s * length + c * w) / 2
    x, _, z = obj.location
    return x - half_x, x + half_x, z - half_z, z + half_z


def _fits(obj: SceneObject, objects: list[SceneObject], margin: float = 0.4) -> bool:
    """True when `obj` does not overlap any of `objects` on the ground (with a margin)."""
    a = _footprint(obj)
    for other in objects:
        b = _footprint(other)
        if a[0] < b[1] + margin and b[0] < a[1] + margin and a[2] < b[3] + margin and b[2] < a[3] + margin:
            return False
    return True


def _place_traffic(rng, params_road, objects: list[SceneObject]) -> None:
    lanes, ego_lane, lane_width, left, right = params_road
    oncoming_lanes = int(rng.integers(0, lanes // 2 + 1)) if lanes > 1 else 0
    for lane in range(lanes):
        centre = left + (lane + 0.5) * lane_width
        towards = lane < oncoming_lanes
        count = int(rng.poisson(2.2))
        for _ in range(count):
            kind = str(rng.choice(["Car", "Van", "Truck", "Bus"], p=[0.64, 0.14, 0.12, 0.10]))
            dims = _dims(rng, kind)
            z = _distance(rng, 4.0 + dims[2] / 2, 110.0)
            x = centre + float(rng.normal(0, 0.25))
            ry = (math.pi / 2 if towards else -math.pi / 2) + float(rng.normal(0, 0.04))
            vehicle = _vehicle(rng, kind, dims, (x, z), ry)
            if (lane != ego_lane or z >= 6 + dims[2] / 2) and _fits(vehicle, objects, 1.0):
                objects.append(vehicle)


def _vehicle(rng, kind, dims, xz, ry) -> SceneObject:
    colour = _colour(rng, _VEHICLE_COLOURS)
    if kind == "Bus":
        second = _colour(rng, _VEHICLE_COLOURS[[0, 4, 9, 6, 11]], 10)
    elif kind == "Truck":
        second = _colour(rng, _VEHICLE_COLOURS[[0, 1, 2, 10]], 12)
    else:
        second = colour
    return SceneObject(kind, dims, (round(xz[0], 2), CAMERA_HEIGHT, round(xz[1], 2)), round(ry, 3), colour, second,
                       stride=round(float(rng.random()), 3))


@dataclass(frozen=True)
class _Layout:
    """Where things may stand: kerb lines, sidewalk width and the junction's gap in z (metres)."""

    left: float
    right: float
    sidewalk: float
    gap: tuple[float, float]  # (-1, -1) without a junction

    def in_gap(self, z0: float, z1: float) -> bool:
        return z0 < self.gap[1] and self.gap[0] < z1


def _parked(rng, layout: _Layout, objects: list[SceneObject]) -> None:
    """Parked vehicles along both kerbs: the near ones are cut by the frame border."""
    for side, kerb in ((-1, layout.left), (1, layout.right)):
        z = float(rng.uniform(3.0, 9.0))
        while z < 70:
            if rng.random() >= 0.45:
                z += float(rng.uniform(4, 14))
                continue
            kind = str(rng.choice(["Car", "Van", "Truck"], p=[0.78, 0.16, 0.06]))
            dims = _dims(rng, kind)
            zc = z + dims[2] / 2
            if layout.in_gap(z - 0.5, zc + dims[2] / 2 + 0.5):
                z = layout.gap[1] + 0.5
                continue
            x = kerb - side * (dims[1] / 2 + 0.3)
            ry = float(rng.choice([-1.0, 1.0])) * math.pi / 2 + float(rng.normal(0, 0.05))
            parked = _vehicle(rng, kind, dims, (x, zc), ry)
            if _fits(parked, objects, 0.3):  # not on top of a car driving in the outer lane
                objects.append(parked)
            z = zc + dims[2] / 2 + float(rng.uniform(0.8, 4.0))


def _people(rng, layout: _Layout, objects: list[SceneObject]) -> None:
    """Pedestrians on the sidewalks and crossing the road, cyclists by the kerb or beside parked cars."""
    left, right = layout.left, layout.right
    for _ in range(int(rng.poisson(3.0))):
        side = float(rng.choice([-1.0, 1.0]))
        kerb = right if side > 0 else left
        crossing = rng.random() < 0.15
        if crossing:
            x = float(rng.uniform(left, right))
        else:
            x = kerb + side * float(rng.uniform(0.6, layout.sidewalk - 0.3))
        z = _distance(rng, 4.0, 70.0)
        ry = float(rng.choice([-1.0, 1.0])) * (0.0 if crossing else math.pi / 2) + float(rng.normal(0, 0.3))
        person = SceneObject("Pedestrian", _dims(rng, "Pedestrian"), (round(x, 2), CAMERA_HEIGHT, round(z, 2)),
                             round(math.remainder(ry, 2 * math.pi), 3), _colour(rng, _CLOTHES, 25),
                             _colour(rng, _CLOTHES, 25), _colour(rng, _SKIN, 8), float(rng.random()))
        if _fits(person, objects, 0.1):
            objects.append(person)
    for _ in range(int(rng.poisson(1.6))):
        towards = rng.random() < 0.3
        kerb = left if towards else right
        x = kerb - (-1 if towards else 1) * float(rng.uniform(0.6, 3.0))
        z = _distance(rng, 5.0, 80.0)
        ry = (math.pi / 2 if towards else -math.pi / 2) + float(rng.normal(0, 0.08))
        rider = SceneObject("Cyclist", _dims(rng, "Cyclist"), (round(x, 2), CAMERA_HEIGHT, round(z, 2)),
                            round(ry, 3), _colour(rng, _CLOTHES, 25), _colour(rng, _VEHICLE_COLOURS, 20),
                            _colour(rng, _SKIN, 8), float(rng.random()))
        if _fits(rider, objects, 0.2):
            objects.append(rider)


def _crossing_traffic(rng, cross_street: float, objects: list[SceneObject]) -> None:
    """Side views: traffic on the crossing street, both directions."""
    for _ in range(int(rng.integers(1, 4))):
        kind = str(rng.choice(["Car", "Van", "Truck", "Bus"], p=[0.7, 0.12, 0.1, 0.08]))
        dims = _dims(rng, kind)
        heading = float(rng.choice([0.0, math.pi]))
        z = cross_street + (-1.8 if heading == 0.0 else 1.8)
        vehicle = _vehicle(rng, kind, dims, (float(rng.uniform(-30, 30)), z),
                           math.remainder(heading + float(rng.normal(0, 0.05)), 2 * math.pi))
        if _fits(vehicle, objects):
            objects.append(vehicle)


_FACADES = np.array([(150, 160, 170), (90, 110, 140), (200, 205, 210), (70, 80, 90), (110, 140, 170), (160, 150, 120)])
_WINDOWS = np.array([(90, 70, 50), (120, 110, 100), (60, 60, 60)])
_LEAVES = np.array([(40, 110, 50), (30, 90, 60), (50, 130, 90), (30, 70, 40)])


def sample_building(rng: np.random.Generator, side: int, setback: float, z: float, length: float) -> Building:
    """One building of `length` m from depth `z` behind the sidewalk at `setback` (x, m) on `side`: its floors,
    windows (some lit), height, set-back jitter and colours drawn from `rng` (the still scenes' and the drives'
    streets draw theirs alike)."""
    floors = int(rng.integers(1, 9))
    storey = float(rng.uniform(2.8, 3.5))
    columns = max(1, int(length / rng.uniform(2.5, 4.5)))
    lit = tuple(bool(v) for v in rng.random(floors * columns) < rng.uniform(0.1, 0.6))
    return Building(side, round(setback + side * float(rng.uniform(0, 3)), 2), round(z, 2), round(z + length, 2),
                    round(floors * storey + float(rng.uniform(0.5, 2)), 2), _colour(rng, _FACADES, 20),
                    _colour(rng, _WINDOWS, 10), floors, columns, lit)


def _buildings(rng, layout: _Layout) -> list[Building]:
    """Rows of buildings behind both sidewalks, with a gap at the junction; sometimes an open field."""
    buildings: list[Building] = []
    for side, kerb in ((-1, layout.left), (1, layout.right)):
        if rng.random() < 0.12:
            continue  # an open field on this side
        x = kerb + side * (layout.sidewalk + float(rng.uniform(0.5, 6.0)))
        z = float(rng.uniform(-5.0, 5.0))
        while z < 160:
            length = float(rng.uniform(8, 35))
            if layout.in_gap(z, z + length):
                if z < layout.gap[0] - 4:
                    length = layout.gap[0] - z
                else:
                    z = layout.gap[1]
                    continue
            buildings.append(sample_building(rng, side, x, z, length))
            z += length + float(rng.uniform(0, 6) if rng.random() < 0.5 else 0)
    return buildings


def _trees(rng, layout: _Layout) -> list[Tree]:
    trees = []
    for side, kerb in ((-1, layout.left), (1, layout.right)):
        z = float(rng.uniform(4, 15))
        while z < 100:
            if rng.random() < 0.5 and not layout.in_gap(z - 2.5, z + 2.5):
                tall = float(rng.uniform(3.5, 9))
                trees.append(Tree(round(kerb + side * float(rng.uniform(0.8, layout.sidewalk)), 2), round(z, 2),
                                  round(tall, 2), round(float(rng.uniform(0.2, 0.33)) * tall, 2),
                                  _colour(rng, _LEAVES, 12)))
            z += float(rng.uniform(6, 20))
    return trees


def _poles(rng, layout: _Layout) -> list[Pole]:
    """Street lights along one side, and a few sign posts and bollards."""
    poles = []
    spacing = float(rng.uniform(18, 35))
    lamp_side = float(rng.choice([-1.0, 1.0]))
    z = float(rng.uniform(3, spacing))
    while z < 140:
        kerb = layout.right if lamp_side > 0 else layout.left
        if not layout.in_gap(z - 1, z + 1):
            poles.append(Pole(round(kerb + lamp_side * 0.5, 2), round(z, 2), round(float(rng.uniform(6.5, 8.5)), 2),
                              True))
        z += spacing
    for _ in range(int(rng.integers(0, 4))):
        side = float(rng.choice([-1.0, 1.0]))
        kerb = layout.right if side > 0 else layout.left
        z, tall = float(rng.uniform(4, 60)), float(rng.uniform(1.0, 3.0))
        if not layout.in_gap(z - 1, z + 1):
            poles.append(Pole(round(kerb + side * 0.4, 2), round(z, 2), round(tall, 2), False))
    return poles


def sample_scene(rng: np.random.Generator, size: tuple[int, int] = KITTI_SIZE,
                 weathers: tuple[str, ...] | None = None) -> SceneParams:
    """Draw the parameters of one driving scene.

    Args:
        rng: the frame's generator (`generate` seeds it from (seed, frame index)).
        size: image (width, height) in pixels.
        weathers: None for the world's own weather (clear, overcast, rain); else the scene's weather is
            drawn uniformly from these names (`REQUESTABLE_WEATHERS`). Every other draw of the scene is
            the same whatever `weathers`, so a scene can be seen in clear air and in fog.
    """
    width, height = int(size[0]), int(size[1])
    timeofday = str(rng.choice(TIMES_OF_DAY, p=[0.55, 0.2, 0.25]))
    weather = str(rng.choice(WEATHERS, p=[0.5, 0.3, 0.2]))
    exposure = float(np.clip(rng.normal(0, 0.3), -0.8, 0.8))
    noise = float(rng.uniform(0.5, 4.0) * (2.2 if timeofday == "night" else 1.0))
    motion_blur = float(rng.uniform(3, 14) * width / KITTI_SIZE[0]) if rng.random() < 0.25 else 0.0
    blur_angle = float(rng.normal(0, 8))
    lanes = int(rng.choice([2, 3, 4], p=[0.4, 0.35, 0.25]))
    ego_lane = int(rng.integers(lanes // 2, lanes))
    lane_width = float(rng.uniform(3.2, 3.8))
    sidewalk = float(rng.uniform(2.0, 4.5))
    road_tint = float(rng.uniform(0.75, 1.25))
    sun = float(rng.choice([-1.0, 1.0]))
    left = -(ego_lane + 0.5) * lane_width
    right = left + lanes * lane_width
    cross_street = float(rng.uniform(18.0, 60.0)) if rng.random() < 0.3 else 0.0
    layout = _Layout(left, right, sidewalk, (cross_street - 5.0, cross_street + 5.0) if cross_street else (-1.0, -1.0))

    objects: list[SceneObject] = []
    _place_traffic(rng, (lanes, ego_lane, lane_width, left, right), objects)
    _parked(rng, layout, objects)
    _people(rng, layout, objects)
    if cross_street:
        _crossing_traffic(rng, cross_street, objects)
    buildings = _buildings(rng, layout)
    trees = _trees(rng, layout)
    poles = _poles(rng, layout)
    skyline = tuple(round(float(v), 3) for v in rng.uniform(0.0, 1.0, 24))
    clouds = float(rng.uniform(*_CLOUDS[weather]))
    texture_seed = int(rng.integers(0, 2**31 - 1))
    fog_visibility = 0.0
    if weathers is not None:
        # a stream of its own, so the world's draws above stay those of the default
        own = np.random.default_rng([texture_seed, 0xF06])
        weather = str(weathers[int(own.integers(len(weathers)))])
        if weather == "foggy":
            weather, fog_visibility = "overcast", round(float(own.uniform(*FOG_VISIBILITY)), 2)
        clouds = float(own.uniform(*_CLOUDS[weather]))
    return SceneParams(width, height, timeofday, weather, exposure, noise, motion_blur, blur_angle, lanes, ego_lane,
                       lane_width, sidewalk, road_tint, sun, tuple(objects), tuple(buildings), tuple(trees),
                       tuple(poles), texture_seed, skyline, round(cross_street, 2), round(clouds, 3),
                       fog_visibility)
