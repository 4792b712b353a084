"""The street: a polyline of straight segments, its road surface and the path driven along it.

World frame: x east, y north, z up (metres). The street's **centre line** is a polyline;
a point of the ground is described by the nearest segment, the distance ``along`` it
from its start and its signed ``lateral`` offset (positive to the left of the
segment's direction). Across the street, from the centre line outwards::

    |lateral| < 3.5 m   driving lane (right-hand traffic: we drive at lateral = -1.75 m)
    3.5 .. 5.5 m        parking strip (parked cars)
    5.5 .. 9.0 m        sidewalk, then the building line

Where two segments meet there is a junction: no lane markings, a zebra crossing and
a stop line before it. The driven **path** follows the centre line and turns through
each bend on a circular arc of radius ``TURN_RADIUS``; :meth:`Road.pose` gives its
position and heading at arc length ``s`` for any lateral offset.
"""

import numpy as np

LANE_HALF = 3.5  # m, centre line to the line between driving lane and parking strip
LANE_CENTRE = 1.75  # m, |lateral| of a lane's centre
ROAD_HALF = 5.5  # m, centre line to kerb
SIDEWALK = 3.5  # m, kerb to building line
JUNCTION = ROAD_HALF + SIDEWALK  # m, how far a junction reaches along each segment
TURN_RADIUS = 12.0  # m, the path's radius through a bend
PATH_STEP = 0.05  # m, sampling of the path before interpolation


class Road:
    """A street along the polyline ``vertices`` (K+1, 2), with its driven path."""

    def __init__(self, vertices):
        self.vertices = np.asarray(vertices, dtype=np.float64)  # (K+1, 2)
        delta = np.diff(self.vertices, axis=0)
        self.lengths = np.linalg.norm(delta, axis=1)  # (K,)
        self.directions = delta / self.lengths[:, None]  # (K, 2) unit
        self.headings = np.unwrap(np.arctan2(delta[:, 1], delta[:, 0]))  # (K,)
        self.path_s, self.path_xy, self.path_heading = self._path()

    def _path(self):
        """Sample the centre line with each corner replaced by an arc: s (M,), xy (M, 2), heading (M,)."""
        turns = np.diff(self.headings)  # (K-1,) turn angle at each inner vertex
        cut = np.concatenate([[0], TURN_RADIUS * np.tan(np.abs(turns) / 2), [0]])  # tangent lengths
        xy, heading = [], []
        for k, (start, direction, length) in enumerate(zip(self.vertices[:-1], self.directions, self.lengths)):
            along = np.arange(cut[k], length - cut[k + 1], PATH_STEP)
            xy.append(start + along[:, None] * direction)
            heading.append(np.full(len(along), self.headings[k]))
            if k + 1 < len(self.lengths):  # the arc into the next segment
                turn = turns[k]
                side = np.sign(turn)  # +1: a left turn, the arc's centre is on the left
                left = np.array([-direction[1], direction[0]])
                centre = self.vertices[k + 1] - cut[k + 1] * direction + side * TURN_RADIUS * left
                angle = np.arange(0, abs(turn), PATH_STEP / TURN_RADIUS)
                phi = self.headings[k] + side * angle  # heading along the arc
                radial = -side * np.stack([-np.sin(phi), np.cos(phi)], -1)  # centre -> path
                xy.append(centre + TURN_RADIUS * radial)
                heading.append(phi)
        xy, heading = np.concatenate(xy), np.concatenate(heading)
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        return s, xy, heading

    @property
    def path_length(self):
        return float(self.path_s[-1])

    def pose(self, s, lateral):
        """Position ``(N, 2)`` and heading ``(N,)`` (rad, from +x towards +y) of the path at
        arc length ``s`` (N,), shifted by ``lateral`` (N,) metres to its left."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.path_s, self.path_xy[:, 0])
        y = np.interp(s, self.path_s, self.path_xy[:, 1])
        heading = np.interp(s, self.path_s, self.path_heading)
        left = np.stack([-np.sin(heading), np.cos(heading)], -1)
        return np.stack([x, y], -1) + np.asarray(lateral)[..., None] * left, heading

    def coordinates(self, xy):
        """Street coordinates of ground points ``xy`` (N, 2), relative to the nearest segment.

        Returns:
            along (N,), lateral (N,) in metres, segment (N,) int, distance (N,) to the
            centre line (equal to ``|lateral|`` beside a segment, larger beyond its ends).
        """
        rel = xy[:, None, :] - self.vertices[None, :-1, :]  # (N, K, 2)
        along = (rel * self.directions).sum(-1)  # (N, K)
        lateral = self.directions[:, 0] * rel[..., 1] - self.directions[:, 1] * rel[..., 0]
        beyond = along - np.clip(along, 0, self.lengths)
        distance = np.hypot(lateral, beyond)  # (N, K)
        segment = np.argmin(distance, axis=1)
        pick = np.arange(len(xy)), segment
        return along[pick], lateral[pick], segment, distance[pick]

    def junction_distance(self, along, segment):
        """Distance (N,) along the segment to the nearest junction (inf where there is none)."""
        to_start = np.where(segment > 0, along, np.inf)
        to_end = np.where(segment < len(self.lengths) - 1, self.lengths[segment] - along, np.inf)
        return np.minimum(to_start, to_end)

    def markings(self, along, lateral, segment):
        """Which ground points (N,) are white paint: lane lines, zebra crossings, stop lines."""
        junction = self.junction_distance(along, segment)
        a = np.abs(lateral)
        in_lanes = junction > JUNCTION + 4.0
        centre_line = (a < 0.08) & (np.mod(along, 6.0) < 3.0)
        edge_line = np.abs(a - LANE_HALF) < 0.07
        bays = (a > LANE_HALF) & (a < ROAD_HALF - 0.3) & (np.mod(along, 5.5) < 0.12)
        zebra = ((junction > JUNCTION) & (junction < JUNCTION + 3.0) & (a < ROAD_HALF - 0.4)
                 & (np.mod(lateral, 1.0) < 0.5))
        towards_start = along < self.lengths[segment] / 2  # which junction is the nearer
        own_lane = np.where(towards_start, lateral > 0, lateral < 0)  # traffic entering it
        stop = (junction > JUNCTION + 3.3) & (junction < JUNCTION + 3.8) & own_lane & (a < LANE_HALF)
        return (in_lanes & (centre_line | edge_line | bays)) | zebra | stop
