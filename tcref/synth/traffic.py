"""Dynamic objects: cars (parked, oncoming, driving ahead) and pedestrians.

Each traversal draws its own traffic (:func:`traffic`), so that the same place holds
different cars and people every time it is visited; and everything but the parked cars
moves while the traversal is driven, so two frames of one traversal differ too. Objects
move along the street's path (``tcref.synth.road.Road.pose``) at a fixed lateral offset:
arc length :math:`s(t) = s_0 + v t`, with ``t`` in seconds since the traversal began.

Cars are two boxes (body and cabin, Cityscapes ``car``); pedestrians a cylinder with a
head (``person``).
"""

from dataclasses import dataclass

import numpy as np

from tcref.synth.road import JUNCTION, LANE_CENTRE, ROAD_HALF
from tcref.synth.shapes import Box, Cylinder, Ellipsoid
from tcref.synth.world import LABELS

CAR_COLOURS = [(0.6, 0.02, 0.02), (0.02, 0.05, 0.25), (0.7, 0.7, 0.7), (0.05, 0.05, 0.05), (0.9, 0.9, 0.88),
               (0.15, 0.3, 0.12), (0.5, 0.35, 0.05), (0.25, 0.25, 0.28)]
CLOTHES = [(0.05, 0.05, 0.08), (0.5, 0.05, 0.05), (0.1, 0.2, 0.5), (0.6, 0.55, 0.45), (0.15, 0.35, 0.15),
           (0.8, 0.8, 0.75), (0.7, 0.45, 0.05), (0.3, 0.3, 0.3)]
SKIN = [(0.75, 0.5, 0.38), (0.45, 0.28, 0.18), (0.25, 0.15, 0.1), (0.85, 0.65, 0.5)]


@dataclass(frozen=True)
class Mover:
    kind: str  # "car" or "person"
    s0: float  # m, arc length along the path at t = 0
    lateral: float  # m, to the left of the path
    speed: float  # m/s along the path (negative: driving/walking against it; 0: standing)
    colours: tuple  # car: (paint,); person: (top, trousers, skin)

    def placement(self, road, t):
        """Position (2,) and heading (rad) at time ``t`` (s); ``None`` once it has left the street."""
        s = self.s0 + self.speed * t
        if not 0 <= s <= road.path_length:
            return None
        xy, heading = road.pose(np.array([s]), np.array([self.lateral]))
        return xy[0], heading[0] + (np.pi if self.speed < 0 else 0.0)

    def shapes(self, road, t):
        """The shapes of this object at time ``t`` (s)."""
        placed = self.placement(road, t)
        if placed is None:
            return []
        xy, heading = placed
        forward = np.array([np.cos(heading), np.sin(heading)])
        if self.kind == "car":
            params = {"paint": self.colours[0], "lights": self.speed != 0}
            return [Box(LABELS["car"], "car_body", params, center=np.array([*xy, 0.62]),
                        half=np.array([2.2, 0.9, 0.42]), yaw=heading),
                    Box(LABELS["car"], "car_cabin", params, center=np.array([*(xy - 0.25 * forward), 1.32]),
                        half=np.array([1.2, 0.78, 0.28]), yaw=heading)]
        top, trousers, skin = self.colours
        return [Cylinder(LABELS["person"], "person", {"top": top, "trousers": trousers},
                         base=np.array([*xy, 0.0]), radius=0.22, height=1.5),
                Ellipsoid(LABELS["person"], "head", {"skin": skin}, center=np.array([*xy, 1.63]),
                          radii=np.array([0.11, 0.11, 0.13]))]

    def headlight(self, road, t):
        """(position (3,), direction (3,)) of a moving car's headlights, else ``None``."""
        placed = self.placement(road, t) if self.kind == "car" and self.speed != 0 else None
        if placed is None:
            return None
        xy, heading = placed
        forward = np.array([np.cos(heading), np.sin(heading), 0.0])
        return np.array([*xy, 0.7]) + 2.25 * forward, forward + [0, 0, -0.08]


def _pick(rng, palette):
    return tuple(float(c) for c in palette[rng.integers(len(palette))])


def traffic(rng, road, route, ego_speed, duration):
    """Draw the cars and pedestrians of one traversal.

    Args:
        rng: the traversal's ``numpy.random.Generator``.
        road: the town's ``Road``; route: ``(s_begin, s_end)`` of the drive.
        ego_speed: m/s of the camera's car; duration: s of the traversal.

    Returns:
        list of :class:`Mover`.
    """
    movers = []
    s_lo, s_hi = 5.0, road.path_length - 5.0
    for side in (-1.0, 1.0):  # parked cars in both parking strips, none at junctions
        for s in np.arange(s_lo + rng.uniform(0, 6), s_hi, 6.0):
            if rng.random() < 0.35:
                xy, _ = road.pose(np.array([s]), np.array([side * (ROAD_HALF - 1.05)]))
                along, _, segment, _ = road.coordinates(xy)
                if road.junction_distance(along, segment)[0] > JUNCTION + 4:
                    movers.append(Mover("car", s, side * (ROAD_HALF - 1.05), 0.0, (_pick(rng, CAR_COLOURS),)))
    for _ in range(rng.integers(6, 11)):  # oncoming cars, spread so that they meet us along the route
        speed = rng.uniform(6, 12)
        meet = rng.uniform(route[0], route[1] + 40)  # where (s) we pass each other
        t_meet = rng.uniform(0, duration)
        s0 = meet + speed * t_meet  # it is at `meet` at time t_meet, driving against the path
        movers.append(Mover("car", s0, LANE_CENTRE, -speed, (_pick(rng, CAR_COLOURS),)))
    for _ in range(rng.integers(1, 3)):  # cars ahead of us in our lane, pulling away
        movers.append(Mover("car", route[0] + rng.uniform(15, 40), -LANE_CENTRE, ego_speed + rng.uniform(1.0, 3.0),
                            (_pick(rng, CAR_COLOURS),)))
    for _ in range(rng.integers(25, 40)):  # pedestrians on both sidewalks
        side = rng.choice([-1.0, 1.0])
        speed = 0.0 if rng.random() < 0.3 else rng.choice([-1.0, 1.0]) * rng.uniform(0.9, 1.6)
        movers.append(Mover("person", rng.uniform(route[0] - 10, route[1] + 30), side * rng.uniform(6.3, 8.4), speed,
                            (_pick(rng, CLOTHES), _pick(rng, CLOTHES), _pick(rng, SKIN))))
    return movers
