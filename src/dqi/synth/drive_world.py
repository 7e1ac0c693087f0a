"""The world of one drive (`dqi.synth.drive`): a long straight street laid out once, and who moves on it.

World coordinates are the camera's (x right, y down) with Z along the road, fixed to the ground; the camera
stays at x = 0 in the ego's lane and moves along Z. Everything is drawn once per drive from its generator:
the road (driving lanes, some oncoming, parking lanes), the static world along it (buildings, trees,
street lights and sign posts, parked cars, junctions with traffic waiting on the crossing street) and the
road users. A frame's `SceneParams` is then the world seen from the camera at that frame's position
(`World.scene`), so the static world moves past consistently and every object keeps its track id.

Motion: vehicles drive in their lanes, cyclists on the cycle tracks at the sidewalks' road edge, pedestrians
in two walking bands on each sidewalk (one per direction). Each of these is a queue whose members follow
each other by the intelligent driver model (Treiber, Hennecke and Helbing 2000): each has its own desired
speed and keeps a safe gap to the one ahead, so faster ones close up behind slower ones and nobody passes
through anybody; the ego car is one vehicle of its lane's queue. Queues do not interact (no lane changes),
so overtaking happens between lanes: the ego passes slower lanes and faster ones pass it. The simulation
runs once per drive (20 s of warm-up, then at 20 steps/s) and keeps each mover's position at each frame.

Sidewalk bands, metres from the kerb: street furniture (trees, poles) at 0.35, the cycle track at 1.0,
the walking bands from 1.85; buildings stand behind the sidewalk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from dqi.synth.scene import (
    _CLOTHES,
    _LEAVES,
    _SKIN,
    _VEHICLE_COLOURS,
    CAMERA_HEIGHT,
    Building,
    Pole,
    SceneObject,
    SceneParams,
    Tree,
    _colour,
    _dims,
    _vehicle,
    sample_building,
)

WARM_UP = 20.0  # seconds simulated before frame 0, so the queues have settled
STEPS_PER_SECOND = 20
FAR = 140.0  # metres ahead within which objects are placed in a frame (the renderer drops what it cannot see)
BEHIND = 15.0  # metres behind the camera kept (a long vehicle beside the ego)
MAX_OBJECTS = 250  # the renderer's id map is uint8
CAMERA_BEHIND_FRONT = 1.5  # metres from the ego car's front to the camera
FURNITURE, CYCLE_TRACK, WALKING = 0.35, 1.0, 1.85  # metres from the kerb
JUNCTION_HALF = 5.0  # half width of a crossing street (the renderer's gap)

# desired speed (m/s) spread and driver-model parameters by kind: a, b (m/s^2), s0 (m), T (s)
_IDM = {"vehicle": (1.2, 2.0, 2.0, 1.4), "heavy": (0.8, 2.0, 2.5, 1.6), "Cyclist": (1.0, 2.0, 1.5, 1.0),
        "Pedestrian": (0.8, 1.5, 0.8, 1.0)}


@dataclass(frozen=True)
class Road:
    """The street's cross-section: the `SceneParams` road fields and what each lane is for."""

    lanes: int  # all lanes of the renderer's road: parking and driving
    ego_lane: int  # the renderer's index of the ego's lane
    lane_width: float
    sidewalk: float
    road_tint: float
    sun: float
    parking: tuple[bool, bool]  # a parking lane on the left, on the right
    oncoming: int  # driving lanes (from the left) of oncoming traffic

    @property
    def kerbs(self) -> tuple[float, float]:
        left = -(self.ego_lane + 0.5) * self.lane_width
        return left, left + self.lanes * self.lane_width

    def centre(self, lane: int) -> float:
        return self.kerbs[0] + (lane + 0.5) * self.lane_width

    @property
    def driving(self) -> range:
        """The renderer's indices of the driving lanes."""
        return range(int(self.parking[0]), self.lanes - int(self.parking[1]))


@dataclass(frozen=True)
class Mover:
    """A road user; its positions over the drive are `World.z[row]`."""

    track_id: int
    look: SceneObject  # kind, dimensions, colours; location x and rotation_y fixed, z replaced per frame
    direction: int  # +1 along the road with the ego, -1 towards it
    gait: float  # metres per walking or pedalling cycle (0: a vehicle, whose stride is its body style)


@dataclass(frozen=True)
class World:
    road: Road
    length: float  # metres of road laid out (from -100)
    buildings: tuple[Building, ...]  # z0/z1 in world Z
    trees: tuple[Tree, ...]
    poles: tuple[Pole, ...]
    junctions: tuple[float, ...]  # Z of each crossing street's centre line
    parked: tuple[tuple[int, SceneObject], ...]  # (track id, object at world Z): parked and waiting vehicles
    movers: tuple[Mover, ...]
    z: np.ndarray  # (movers, frames) float64 world Z of each mover's box centre
    camera: np.ndarray  # (frames,) world Z of the camera
    skyline: tuple[float, ...]

    @property
    def frames(self) -> int:
        return len(self.camera)

    def ego_speed(self, fps: int) -> float:
        """Mean speed of the ego over the drive, m/s."""
        return float((self.camera[-1] - self.camera[0]) * fps / max(1, self.frames - 1))

    def objects(self, frame: int) -> tuple[list[SceneObject], list[int]]:
        """The objects within reach of the camera at `frame`, in camera coordinates, and their track ids."""
        cam = float(self.camera[frame])
        found: list[tuple[float, SceneObject, int]] = []
        for track_id, obj in self.parked:
            z = obj.location[2] - cam
            if -BEHIND < z < FAR:
                found.append((z, replace(obj, location=(obj.location[0], CAMERA_HEIGHT, round(z, 3))), track_id))
        zs = self.z[:, frame] - cam
        for row in np.nonzero((zs > -BEHIND) & (zs < FAR))[0]:
            mover = self.movers[row]
            z = float(zs[row])
            look = mover.look
            stride = look.stride
            if mover.gait > 0:  # the walking or pedalling phase follows the distance covered
                stride = float((look.stride + abs(self.z[row, frame] - self.z[row, 0]) / mover.gait) % 1.0)
            found.append((z, replace(look, location=(look.location[0], CAMERA_HEIGHT, round(z, 3)),
                                     stride=round(stride, 3)), mover.track_id))
        found.sort(key=lambda item: abs(item[0]))
        found = found[:MAX_OBJECTS]  # the nearest, should a street ever hold more
        return [obj for _, obj, _ in found], [track_id for _, _, track_id in found]

    def scene(self, frame: int, look: dict) -> tuple[SceneParams, list[int]]:
        """The `SceneParams` of `frame` with the drive's `look` (the non-geometric fields), and the track
        id of each of its objects."""
        cam = float(self.camera[frame])
        objects, ids = self.objects(frame)
        buildings = tuple(replace(b, z0=round(b.z0 - cam, 3), z1=round(b.z1 - cam, 3)) for b in self.buildings
                          if b.z1 - cam > 0.5 and b.z0 - cam < 170.0)
        trees = tuple(replace(t, z=round(t.z - cam, 3)) for t in self.trees if 1.5 < t.z - cam < 100.0)
        poles = tuple(replace(q, z=round(q.z - cam, 3)) for q in self.poles if 1.0 < q.z - cam < 140.0)
        ahead = [zj - cam for zj in self.junctions if 0.05 < zj - cam < 200.0]
        r = self.road
        params = SceneParams(
            width=look["width"], height=look["height"], timeofday=look["timeofday"], weather=look["weather"],
            exposure=look["exposure"], noise=look["noise"], motion_blur=look["motion_blur"],
            blur_angle=look["blur_angle"], lanes=r.lanes, ego_lane=r.ego_lane, lane_width=r.lane_width,
            sidewalk=r.sidewalk, road_tint=r.road_tint, sun=r.sun, objects=tuple(objects), buildings=buildings,
            trees=trees, poles=poles, texture_seed=look["texture_seed"], skyline=self.skyline,
            cross_street=round(min(ahead), 3) if ahead else 0.0, clouds=look["clouds"],
            fog_visibility=look["fog_visibility"], marking_phase=round(-cam % 12.0, 4),  # dashes from Z = 0
            world_seed=look["world_seed"])
        return params, ids


# ----------------------------------------------------------------------------------------------- road

def _road(rng: np.random.Generator) -> Road:
    driving = int(rng.choice([2, 3, 4], p=[0.4, 0.35, 0.25]))
    oncoming = int(rng.integers(0, driving // 2 + 1))
    parking = (bool(rng.random() < 0.45), bool(rng.random() < 0.55))
    ego = int(rng.integers(max(oncoming, driving // 2), driving))  # a lane of our direction
    return Road(lanes=driving + sum(parking), ego_lane=ego + int(parking[0]), lane_width=float(rng.uniform(3.2, 3.7)),
                sidewalk=float(rng.uniform(3.2, 4.5)), road_tint=float(rng.uniform(0.75, 1.25)),
                sun=float(rng.choice([-1.0, 1.0])), parking=parking, oncoming=oncoming)


def _junctions(rng: np.random.Generator, length: float) -> tuple[float, ...]:
    if rng.random() < 0.35:
        return ()
    junctions, z = [], float(rng.uniform(60.0, 250.0))
    while z < length - 20:
        junctions.append(round(z, 2))
        z += float(rng.uniform(150.0, 450.0))
    return tuple(junctions)


def _free(z0: float, z1: float, junctions: tuple[float, ...], margin: float = 0.0) -> bool:
    """Whether [z0, z1] keeps clear of every crossing street (widened by `margin`)."""
    return all(z1 < zj - JUNCTION_HALF - margin or z0 > zj + JUNCTION_HALF + margin for zj in junctions)


def _buildings(rng, road: Road, length: float, junctions) -> list[Building]:
    left, right = road.kerbs
    out: list[Building] = []
    for side, kerb in ((-1, left), (1, right)):
        setback = kerb + side * (road.sidewalk + float(rng.uniform(0.5, 5.0)))
        z = -100.0
        while z < length + 200:
            if rng.random() < 0.08:  # an open field
                z += float(rng.uniform(30, 150))
                continue
            span = float(rng.uniform(8, 35))
            if not _free(z, z + span, junctions):
                nearest = min(junctions, key=lambda zj: abs(zj - z))
                if z < nearest - JUNCTION_HALF - 4:
                    span = nearest - JUNCTION_HALF - z
                else:
                    z = nearest + JUNCTION_HALF
                    continue
            out.append(sample_building(rng, side, setback, z, span))
            z += span + (float(rng.uniform(0, 6)) if rng.random() < 0.5 else 0.0)
    return out


def _furniture(rng, road: Road, length: float, junctions) -> tuple[list[Tree], list[Pole]]:
    """Street lights on one side, trees between them on both, a few sign posts: all in the furniture band."""
    left, right = road.kerbs
    trees: list[Tree] = []
    poles: list[Pole] = []
    taken: dict[int, list[float]] = {-1: [], 1: []}
    spacing = float(rng.uniform(20, 35))
    lamp_side = int(rng.choice([-1, 1]))
    kerb = right if lamp_side > 0 else left
    z = float(rng.uniform(-100, -100 + spacing))
    while z < length + 150:
        if _free(z - 1, z + 1, junctions):
            poles.append(Pole(round(kerb + lamp_side * FURNITURE, 2), round(z, 2),
                              round(float(rng.uniform(6.5, 8.5)), 2), True))
            taken[lamp_side].append(z)
        z += spacing
    for side, kerb in ((-1, left), (1, right)):
        z = float(rng.uniform(-100, -90))
        while z < length + 110:
            clear = all(abs(z - other) > 3.0 for other in taken[side])
            if clear and rng.random() < 0.5 and _free(z - 2.5, z + 2.5, junctions):
                tall = float(rng.uniform(3.5, 9))
                trees.append(Tree(round(kerb + side * (FURNITURE + float(rng.uniform(0, 0.1))), 2), round(z, 2),
                                  round(tall, 2), round(float(rng.uniform(0.2, 0.33)) * tall, 2),
                                  _colour(rng, _LEAVES, 12), seed=int(rng.integers(0, 2**31 - 1))))
                taken[side].append(z)
            elif clear and rng.random() < 0.08 and _free(z - 1, z + 1, junctions):
                poles.append(Pole(round(kerb + side * FURNITURE, 2), round(z, 2),
                                  round(float(rng.uniform(1.0, 3.0)), 2), False))
                taken[side].append(z)
            z += float(rng.uniform(6, 20))
    return trees, poles


def _kind(rng, choices=("Car", "Van", "Truck", "Bus"), p=(0.68, 0.14, 0.10, 0.08)) -> str:
    return str(rng.choice(list(choices), p=list(p)))


def _parked(rng, road: Road, length: float, junctions, next_id) -> list[tuple[int, SceneObject]]:
    """Cars in the parking lanes, and traffic waiting on the crossing streets (side views)."""
    left, right = road.kerbs
    out = []
    for side, kerb, present in ((-1, left, road.parking[0]), (1, right, road.parking[1])):
        if not present:
            continue
        z = -100.0 + float(rng.uniform(0, 8))
        occupancy = float(rng.uniform(0.25, 0.7))
        while z < length + 150:
            kind = _kind(rng, ("Car", "Van", "Truck"), (0.8, 0.15, 0.05))
            dims = _dims(rng, kind)
            if rng.random() < occupancy and _free(z - 4.0, z + dims[2] + 1.0, junctions):
                x = kerb - side * (dims[1] / 2 + 0.3)
                ry = float(rng.choice([-1.0, 1.0])) * math.pi / 2 + float(rng.normal(0, 0.03))
                out.append((next_id(), _vehicle(rng, kind, dims, (x, z + dims[2] / 2), ry)))
                z += dims[2] + float(rng.uniform(0.8, 3.0))
            else:
                z += float(rng.uniform(4, 10))
    for zj in junctions:  # waiting at the crossing: facing the main road, in their right-hand lane
        for side, kerb in ((-1, left), (1, right)):
            x = kerb + side * (road.sidewalk + 1.5)
            for _ in range(int(rng.integers(0, 4))):
                kind = _kind(rng, p=(0.75, 0.12, 0.08, 0.05))
                dims = _dims(rng, kind)
                ry = 0.0 if side < 0 else math.pi  # heading +x from the left, -x from the right
                z = zj + (-1.8 if side < 0 else 1.8)
                out.append((next_id(), _vehicle(rng, kind, dims, (x + side * dims[2] / 2, z), ry)))
                x += side * (dims[2] + float(rng.uniform(1.5, 4.0)))
    return out


# ------------------------------------------------------------------------------------------- movers

@dataclass
class _Queue:
    """Members of one queue, rear to front along their direction: u = direction * Z."""

    direction: int
    members: list[tuple[Mover, float, float, str]]  # (mover, u at the start of the warm-up, desired speed, idm)


def _fill(rng, u_lo: float, u_hi: float, speed, mean_gap: float, make) -> list[tuple[Mover, float, float, str]]:
    """Members from u_lo to u_hi with gaps of at least their safe distance plus an exponential spread."""
    out = []
    u = u_lo + float(rng.exponential(mean_gap))
    while u < u_hi:
        mover, idm = make()
        v0 = speed(mover.look.kind)
        length = mover.look.dimensions[2]
        out.append((mover, u + length / 2, v0, idm))
        _, _, s0, headway = _IDM[idm]
        u += length + s0 + headway * v0 + float(rng.exponential(mean_gap))
    return out


def _movers(rng, road: Road, seconds: float, ego_speed: float, next_id) -> tuple[list[_Queue], int]:
    """Every queue of the drive and the index (in the flattened order) of the ego."""
    left, right = road.kerbs
    span = seconds + WARM_UP
    queues: list[_Queue] = []
    ego_index = -1
    count = 0

    def vehicle(x: float, direction: int):
        def make():
            kind = _kind(rng)
            dims = _dims(rng, kind)
            look = _vehicle(rng, kind, dims, (x + float(rng.normal(0, 0.12)), 0.0), -direction * math.pi / 2)
            return Mover(next_id(), look, direction, 0.0), "heavy" if kind in ("Truck", "Bus") else "vehicle"
        return make

    # the ego is at u = 0 at the start of the warm-up; the others are placed where they can come into view
    for k, lane in enumerate(road.driving):
        direction = -1 if k < road.oncoming else 1
        x = road.centre(lane)
        lane_speed = ego_speed * float(rng.uniform(0.75, 1.3)) if direction > 0 else float(rng.uniform(8.0, 15.0))

        def speed(kind, base=lane_speed):
            return base * float(rng.uniform(0.92, 1.08)) * (0.85 if kind in ("Truck", "Bus") else 1.0)

        lo, hi = _range(direction, ego_speed, 0.7 * lane_speed, 1.1 * lane_speed, span, 150.0)
        mean_gap = float(rng.uniform(15, 60))
        if lane == road.ego_lane:  # its queue behind the ego, the ego, the vehicles ahead of it
            ego_look = _vehicle(rng, "Car", (1.53, 1.63, 3.88), (x, 0.0), -math.pi / 2)
            behind = _fill(rng, lo, -25.0, speed, mean_gap, vehicle(x, 1))
            ahead = _fill(rng, 15.0, hi, speed, mean_gap, vehicle(x, 1))
            members = [*behind, (Mover(-1, ego_look, 1, 0.0), 0.0, ego_speed, "vehicle"), *ahead]
            ego_index = count + len(behind)
        else:
            members = _fill(rng, lo, hi, speed, mean_gap, vehicle(x, direction))
        queues.append(_Queue(direction, members))
        count += len(members)

    # cyclists: with the traffic of their side of the street; pedestrians: one walking band each way
    for side, kerb in ((-1, left), (1, right)):
        direction = 1 if side > 0 or road.oncoming == 0 else -1
        x = kerb + side * (CYCLE_TRACK + float(rng.uniform(-0.1, 0.1)))

        def rider(x=x, direction=direction):
            look = SceneObject("Cyclist", _dims(rng, "Cyclist"), (round(x, 2), CAMERA_HEIGHT, 0.0),
                               -direction * math.pi / 2, _colour(rng, _CLOTHES, 25), _colour(rng, _VEHICLE_COLOURS, 20),
                               _colour(rng, _SKIN, 8), round(float(rng.random()), 3))
            return Mover(next_id(), look, direction, 4.5), "Cyclist"

        lo, hi = _range(direction, ego_speed, 3.0, 7.0, span)
        queues.append(_Queue(direction, _fill(rng, lo, hi, lambda kind: float(rng.uniform(3.5, 6.5)),
                                              float(rng.uniform(150, 400)), rider)))
        count += len(queues[-1].members)
        for band, walking in ((0, 1), (1, -1)):
            x = kerb + side * (WALKING + 0.8 * band + float(rng.uniform(-0.05, 0.05)))

            def walker(x=x, walking=walking):
                look = SceneObject("Pedestrian", _dims(rng, "Pedestrian"), (round(x, 2), CAMERA_HEIGHT, 0.0),
                                   -walking * math.pi / 2, _colour(rng, _CLOTHES, 25), _colour(rng, _CLOTHES, 25),
                                   _colour(rng, _SKIN, 8), round(float(rng.random()), 3))
                return Mover(next_id(), look, walking, 1.4), "Pedestrian"

            lo, hi = _range(walking, ego_speed, 0.9, 1.8, span)
            queues.append(_Queue(walking, _fill(rng, lo, hi, lambda kind: float(rng.uniform(1.0, 1.7)),
                                                float(rng.uniform(60, 200)), walker)))
            count += len(queues[-1].members)
    return queues, ego_index


def _range(direction: int, ego_speed: float, slow: float, fast: float, span: float,
           margin: float = 50.0) -> tuple[float, float]:
    """The u range from which a member at speeds in [slow, fast] can come into view during `span` seconds.

    The ego starts at Z = 0 and covers between 0.7 and 1 times `ego_speed` each second (it may follow a
    slower vehicle).
    """
    if direction > 0:  # its distance ahead of the ego changes by between (slow - v) t and (fast - 0.7 v) t
        return (-BEHIND - max(0.0, (fast - 0.7 * ego_speed) * span) - margin,
                FAR - min(0.0, (slow - ego_speed) * span) + margin)
    # coming towards: u = -Z, its distance ahead falls from -u0 by between (slow + 0.7 v) t and (fast + v) t
    return -FAR - (fast + ego_speed) * span - margin, BEHIND + margin


def simulate(queues: list[_Queue], frames: int, fps: int) -> np.ndarray:
    """(members, frames) world Z of every queue member's centre at each frame, by the intelligent driver model."""
    members = [(queue.direction, *member) for queue in queues for member in queue.members]
    n = len(members)
    direction = np.array([m[0] for m in members], np.float64)
    u = np.array([m[2] for m in members], np.float64)
    desired = np.array([m[3] for m in members], np.float64)
    length = np.array([m[1].look.dimensions[2] for m in members], np.float64)
    a, b, s0, headway = (np.array([_IDM[m[4]][k] for m in members], np.float64) for k in range(4))
    leader = np.full(n, -1)
    start = 0
    for queue in queues:
        count = len(queue.members)
        leader[start:start + count - 1] = np.arange(start + 1, start + count)
        start += count
    has = leader >= 0
    lead = leader[has]
    v = desired.copy()
    root = 2.0 * np.sqrt(a * b)
    dt = 1.0 / STEPS_PER_SECOND
    per_frame = STEPS_PER_SECOND // fps
    assert per_frame * fps == STEPS_PER_SECOND, "the frame rate divides the simulation rate"
    warm = int(round(WARM_UP * STEPS_PER_SECOND))
    z = np.zeros((n, frames), np.float64)
    gap = np.full(n, np.inf)
    for step in range(warm + (frames - 1) * per_frame + 1):
        if step >= warm and (step - warm) % per_frame == 0:
            z[:, (step - warm) // per_frame] = direction * u
        gap[has] = np.maximum(u[lead] - length[lead] / 2 - u[has] - length[has] / 2, 0.1)
        closing = np.zeros(n)
        closing[has] = v[has] - v[lead]
        wanted = s0 + np.maximum(0.0, v * headway + v * closing / root)
        accel = a * (1.0 - (v / desired) ** 4 - (wanted / gap) ** 2)
        v = np.maximum(v + np.clip(accel, -9.0, a) * dt, 0.0)
        u = u + v * dt
    return z


def build_world(rng: np.random.Generator, frames: int, fps: int, ego_speed: float) -> World:
    """Lay out one drive's street and simulate its road users for `frames` frames at `fps`."""
    counter = iter(range(10**9))

    def next_id() -> int:
        return next(counter)

    road = _road(rng)
    seconds = frames / fps
    queues, ego_index = _movers(rng, road, seconds, ego_speed, next_id)
    z = simulate(queues, frames, fps)
    flat = [member[0] for queue in queues for member in queue.members]
    ego = flat[ego_index]
    camera = z[ego_index] + ego.look.dimensions[2] / 2 - CAMERA_BEHIND_FRONT
    keep = [row for row in range(len(flat)) if row != ego_index]
    length = float(camera[-1] - camera[0]) + 100.0
    start = float(camera[0])
    junctions = tuple(round(start + zj, 2) for zj in _junctions(rng, length))
    buildings = [replace(b, z0=round(b.z0 + start, 2), z1=round(b.z1 + start, 2))
                 for b in _buildings(rng, road, length, tuple(zj - start for zj in junctions))]
    trees, poles = _furniture(rng, road, length, tuple(zj - start for zj in junctions))
    parked = _parked(rng, road, length, tuple(zj - start for zj in junctions), next_id)
    return World(road=road, length=length, buildings=tuple(buildings),
                 trees=tuple(replace(t, z=round(t.z + start, 2)) for t in trees),
                 poles=tuple(replace(q, z=round(q.z + start, 2)) for q in poles), junctions=junctions,
                 parked=tuple((tid, replace(obj, location=(obj.location[0], CAMERA_HEIGHT,
                                                           round(obj.location[2] + start, 2))))
                              for tid, obj in parked),
                 movers=tuple(flat[row] for row in keep), z=z[keep], camera=camera,
                 skyline=tuple(round(float(v), 3) for v in rng.uniform(0.0, 1.0, 24)))
