"""The static town: a street with a bend or two, buildings, trees, bushes and street lamps.

:func:`build_town` lays everything out from one seed (world frame x east, y north,
z up; metres). The street (``tcref.synth.road``) has ``bends`` bends of 55-90°; the
driven route is its middle part, with ``APPROACH`` metres of street before and after
so that the view never runs off the world, and a building closes each end. Buildings
stand along both sides behind the sidewalk, their street-facing wall textured with
windows, shop fronts and signs (``tcref.synth.textures``); trees line the kerbs and
lamps stand every 24 m on alternating sides.

Every shape carries a Cityscapes label id (:data:`LABELS`). Cityscapes has no class for
road markings; we use 6, the id CARLA gives its ``RoadLine`` class.
"""

from dataclasses import dataclass

import numpy as np

from tcref.synth import textures
from tcref.synth.road import JUNCTION, ROAD_HALF, Road
from tcref.synth.shapes import Box, Cylinder, Ellipsoid, Ground

LABELS = {"road_marking": 6, "road": 7, "sidewalk": 8, "building": 11, "pole": 17, "vegetation": 21,
          "sky": 23, "person": 24, "car": 26}
APPROACH = 45.0  # m of street before and after the route
LAMP_SPACING = 24.0  # m, along each segment, alternating sides
LAMP_HEIGHT = 7.0  # m


@dataclass(eq=False)
class Town:
    seed: int
    road: Road
    shapes: list  # static shapes; shapes[0] is the ground
    textures: list  # per building: mip levels of its facade texture (tcref.synth.textures.facade)
    noise: np.ndarray  # (256, 256) tileable noise for procedural surfaces
    lamps: np.ndarray  # (L, 3) positions of the street lamps' light sources
    route: tuple  # (s_begin, s_end) arc lengths of the driven part of the path

    def __post_init__(self):
        bounds = [shape.bounds() for shape in self.shapes[1:]]
        self.centres = np.array([c for c, _ in bounds])  # (S-1, 3) bounding spheres, for culling
        self.radii = np.array([r for _, r in bounds])


def ground_layout(road, xy):
    """Street coordinates (``Road.coordinates``) and the label (N,) of ground points ``xy`` (N, 2):
    road, road marking, or sidewalk (everything off the road)."""
    along, lateral, segment, distance = road.coordinates(xy)
    label = np.where(distance <= ROAD_HALF, LABELS["road"], LABELS["sidewalk"])
    label[(distance <= ROAD_HALF) & road.markings(along, lateral, segment)] = LABELS["road_marking"]
    return along, lateral, segment, distance, label


def _left(direction):
    return np.array([-direction[1], direction[0]])


def _street_vertices(rng, route_length, bends, approach):
    """Polyline vertices (bends + 2, 2) of a street ``route_length + 2 approach`` metres long."""
    total = route_length + 2 * approach
    lengths = rng.uniform(0.85, 1.15, bends + 1)
    lengths *= total / lengths.sum()
    turns = rng.choice([-1.0, 1.0], bends) * np.radians(rng.uniform(55, 90, bends))
    headings = rng.uniform(-np.pi, np.pi) + np.concatenate([[0], np.cumsum(turns)])
    steps = lengths[:, None] * np.stack([np.cos(headings), np.sin(headings)], -1)
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])


def _footprint(centre, half, yaw, n=6):
    """Sample points (n*n, 2) covering a rectangle with half sizes ``half`` turned by ``yaw``
    (to 1 cm inside its edges, so that touching neighbours do not overlap)."""
    a, b = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    half = np.asarray(half) - 0.01
    local = np.stack([a.ravel() * half[0], b.ravel() * half[1]], -1)
    c, s = np.cos(yaw), np.sin(yaw)
    return centre + local @ np.array([[c, s], [-s, c]])


def _inside(points, box):
    """Which ``points`` (N, 2) lie inside the footprint of ``box``."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    rel = points - box.center[:2]
    x, y = rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c
    return (np.abs(x) <= box.half[0]) & (np.abs(y) <= box.half[1])


def _building(rng, town_textures, noise, centre_xy, width, depth, height, yaw):
    """A building box; its local -y wall faces the street and starts its facade texture."""
    texture = textures.facade(rng, width, depth, height, noise)
    town_textures.append(textures.mipmaps(texture))
    return Box(LABELS["building"], "facade", {"texture": len(town_textures) - 1},
               center=np.array([*centre_xy, height / 2]), half=np.array([width / 2, depth / 2, height / 2]), yaw=yaw)


def _buildings(rng, road, town_textures, noise):
    """A building closing each end of the street, then rows of buildings behind both sidewalks
    of every segment, each kept only if it stays off the street and off the others."""
    boxes = []
    for vertex, outward in ((road.vertices[0], -road.directions[0]), (road.vertices[-1], road.directions[-1])):
        depth, width = 12.0, 2 * JUNCTION + 24
        centre = vertex + outward * (JUNCTION + depth / 2)
        yaw = np.arctan2(outward[1], outward[0]) - np.pi / 2  # local -y towards the street
        height = textures.GROUND_FLOOR + textures.FLOOR_HEIGHT * 4 + 0.8
        boxes.append(_building(rng, town_textures, noise, centre, width, depth, height, yaw))
    for start, direction, length, heading in zip(road.vertices[:-1], road.directions, road.lengths, road.headings):
        for side in (1.0, -1.0):  # left, right of the segment
            u = -12.0
            while u < length + 12.0:
                width, depth = rng.uniform(7, 16), rng.uniform(9, 15)
                height = textures.GROUND_FLOOR + textures.FLOOR_HEIGHT * rng.integers(1, 7) + 0.8
                setback = rng.uniform(0, 1.2) if rng.random() < 0.5 else 0.0
                lateral = side * (JUNCTION + setback + depth / 2)
                centre = start + (u + width / 2) * direction + lateral * _left(direction)
                yaw = heading if side > 0 else heading + np.pi  # local -y towards the street
                points = _footprint(centre, (width / 2, depth / 2), yaw)
                clear = road.coordinates(points)[3].min() >= JUNCTION
                if clear and not any(_inside(points, other).any() for other in boxes):
                    boxes.append(_building(rng, town_textures, noise, centre, width, depth, height, yaw))
                u += width + (0.0 if rng.random() < 0.6 else rng.uniform(1.5, 4.0))
    return boxes


def _lamps(road):
    """Street lamps every ``LAMP_SPACING`` m on alternating sides: (shapes, light positions (L, 3))."""
    shapes, lights = [], []
    for start, direction, length, heading in zip(road.vertices[:-1], road.directions, road.lengths, road.headings):
        for side, offset in ((1.0, 0.0), (-1.0, LAMP_SPACING / 2)):
            for along in np.arange(offset + 4.0, length - 4.0, LAMP_SPACING):
                foot = start + along * direction + side * (ROAD_HALF + 0.4) * _left(direction)
                inward = -side * _left(direction)  # towards the road
                arm, head = foot + 0.8 * inward, foot + 1.6 * inward
                across = heading + np.pi / 2  # the arm's box points across the street
                shapes += [Cylinder(LABELS["pole"], "metal", base=np.array([*foot, 0.0]), radius=0.09,
                                    height=LAMP_HEIGHT),
                           Box(LABELS["pole"], "metal", center=np.array([*arm, LAMP_HEIGHT - 0.1]),
                               half=np.array([0.8, 0.05, 0.05]), yaw=across),
                           Box(LABELS["pole"], "lamp", center=np.array([*head, LAMP_HEIGHT - 0.15]),
                               half=np.array([0.35, 0.18, 0.09]), yaw=across)]
                lights.append([*head, LAMP_HEIGHT - 0.35])
    return shapes, np.array(lights)


def _greenery_and_bollards(rng, road, lamps):
    """Trees along the kerbs (not at junctions or lamps), bushes by the buildings, bollards
    beside the zebra crossings."""
    shapes = []
    last = len(road.lengths) - 1
    for k, (start, direction, length) in enumerate(zip(road.vertices[:-1], road.directions, road.lengths)):
        for side in (1.0, -1.0):
            left = side * _left(direction)
            along = rng.uniform(3, 9)
            while along < length - 3:
                foot = start + along * direction + (ROAD_HALF + 1.1) * left
                at_junction = road.junction_distance(np.array([along]), np.array([k]))[0] < JUNCTION + 3
                near_lamp = np.min(np.linalg.norm(lamps[:, :2] - foot, axis=1)) < 3.0
                if not at_junction and not near_lamp and rng.random() < 0.75:
                    trunk = rng.uniform(2.2, 3.2)
                    radii = np.array([rng.uniform(1.5, 2.2), rng.uniform(1.5, 2.2), rng.uniform(1.8, 2.6)])
                    shapes += [Cylinder(LABELS["vegetation"], "bark", base=np.array([*foot, 0.0]),
                                        radius=rng.uniform(0.14, 0.24), height=trunk + radii[2]),
                               Ellipsoid(LABELS["vegetation"], "leaves", {"tint": rng.uniform(0.8, 1.2)},
                                         center=np.array([*foot, trunk + 0.8 * radii[2]]), radii=radii)]
                along += rng.uniform(9, 16)
            for along in np.arange(rng.uniform(2, 6), length - 2, 2.6):
                if rng.random() < 0.3:
                    foot = start + along * direction + (JUNCTION - 0.7) * left
                    radii = np.array([rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9), rng.uniform(0.45, 0.7)])
                    shapes.append(Ellipsoid(LABELS["vegetation"], "leaves", {"tint": rng.uniform(0.7, 1.0)},
                                            center=np.array([*foot, 0.8 * radii[2]]), radii=radii))
            crossings = ([JUNCTION + 0.2] if k > 0 else []) + ([length - JUNCTION - 0.2] if k < last else [])
            for a in crossings:
                away = 1.0 if a < length / 2 else -1.0  # away from the junction
                for step in (0.0, 1.4, 2.8):
                    foot = start + (a + away * step) * direction + (ROAD_HALF + 0.3) * left
                    shapes.append(Cylinder(LABELS["pole"], "bollard", base=np.array([*foot, 0.0]), radius=0.08,
                                           height=0.9))
    return shapes


def build_town(seed, route_length, bends, approach=APPROACH):
    """Lay out a town from ``seed``: a street of ``bends`` bends whose driven part is
    ``route_length`` metres long, ``approach`` metres more at each end, with everything
    that stands along it."""
    rng = np.random.default_rng([seed, 0])
    road = Road(_street_vertices(rng, route_length, bends, approach))
    noise = textures.noise_tile(rng)
    town_textures = []
    buildings = _buildings(rng, road, town_textures, noise)
    lamp_shapes, lamps = _lamps(road)
    furniture = lamp_shapes + _greenery_and_bollards(rng, road, lamps)
    ground = Ground(LABELS["road"], "ground")  # the label per point comes from the road layout
    s_begin = approach
    return Town(seed, road, [ground] + buildings + furniture, town_textures, noise, lamps,
                (s_begin, s_begin + route_length))
