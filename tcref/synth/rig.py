r"""The camera rig and the traversals that carry it along the street.

Conventions (those of tcref, DESIGN §2):

- Camera frame as in OpenCV: x right, y down, z forward. ``T_w_c`` (4×4, float64) maps
  camera points to the world, :math:`p_w = T_{wc}\, p_c`; the world is x east, y north,
  z up, with the road at z = 0.
- ``K`` is a pinhole with pixel centres at integers; the images are ``WIDTH x HEIGHT``.
  Rendering at ``scale`` times the resolution uses ``intrinsics(scale)``:
  :math:`f s` and :math:`(c + \tfrac12) s - \tfrac12`, the pyramid rule of
  ``tcref.camera`` run upwards, so that a block of ``scale x scale`` fine pixels
  covers exactly one output pixel.
- The rig is a rectified stereo pair ~1.5 m above the road: the **left camera is the
  frame's camera**, the right one sits ``BASELINE`` metres along its +x axis.

A traversal drives the route once. Its path is the street's, shifted sideways by a
slowly varying lateral offset and turned by a slowly varying yaw (the heading of the
camera relative to the road), plus small pitch and roll; the offsets differ between
traversals, so that matched frames of two traversals are typically ~1.3 m and a few
degrees apart, and up to ~6 m and ~15°.
"""

from dataclasses import dataclass

import numpy as np

from tcref.synth.road import LANE_CENTRE

WIDTH, HEIGHT = 160, 96  # px, the dataset's images (1/4 of the paper's 640 x 384)
FOCAL = 90.0  # px, fx = fy at WIDTH x HEIGHT (83° x 56° field of view)
BASELINE = 0.5  # m, left to right camera
CAMERA_HEIGHT = 1.5  # m above the road
CAMERA_FROM_VEHICLE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: camera x, y, z


def intrinsics(scale=1):
    """K (3, 3) float64 of the rig at ``scale`` times ``WIDTH x HEIGHT``."""
    c = lambda centre: (centre + 0.5) * scale - 0.5  # noqa: E731
    return np.array([[FOCAL * scale, 0.0, c((WIDTH - 1) / 2)], [0.0, FOCAL * scale, c((HEIGHT - 1) / 2)],
                     [0.0, 0.0, 1.0]])


def camera_pose(position, yaw, pitch, roll):
    """T_w_c (4, 4) of a camera at ``position`` (3,) looking along heading ``yaw`` (rad,
    from +x towards +y), tilted down by ``pitch`` and rolled by ``roll`` (rad)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    R_z = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    R_y = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])  # positive pitch turns forward (x) down
    R_x = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    T = np.eye(4)
    T[:3, :3] = R_z @ R_y @ R_x @ CAMERA_FROM_VEHICLE
    T[:3, 3] = position
    return T


def right_camera(T_w_c):
    """T_w_c of the right camera of the rig whose left camera is ``T_w_c``."""
    T_c_right = np.eye(4)
    T_c_right[0, 3] = BASELINE
    return T_w_c @ T_c_right


@dataclass(frozen=True)
class Drive:
    s: np.ndarray  # (F,) m, arc length along the street's path of each frame
    time: np.ndarray  # (F,) s since the start
    T_w_c: np.ndarray  # (F, 4, 4) left camera poses
    speed: float  # m/s


def frame_count(route_length, spacing):
    """Frames of a traversal of ``route_length`` metres with a frame every ``spacing`` metres."""
    return int(route_length // spacing)


def drive(rng, road, route, spacing):
    """One traversal of ``route = (s_begin, s_end)`` with a frame every ~``spacing`` metres.

    The camera drives in the right-hand lane with its own lateral offset (±1.2 m, plus a
    slow ±0.3-0.7 m weave) and yaw relative to the road (±5°, plus a slow ±1-2.5° wave),
    and small pitch, roll and height changes, all drawn from ``rng``.
    """
    n = frame_count(route[1] - route[0], spacing)
    s = route[0] + rng.uniform(0, spacing) + spacing * (np.arange(n) + rng.uniform(-0.15, 0.15, n))

    def wave(amplitude, period):  # a slow sine of random phase along the route
        return amplitude * np.sin(2 * np.pi * s / period + rng.uniform(0, 2 * np.pi))

    lateral = -LANE_CENTRE + rng.uniform(-1.2, 1.2) + wave(rng.uniform(0.3, 0.7), rng.uniform(50, 110))
    slope = np.gradient(lateral, s) if n > 1 else np.zeros(n)
    yaw = np.radians(rng.uniform(-5, 5)) + wave(np.radians(rng.uniform(1.0, 2.5)), rng.uniform(40, 90))
    pitch = np.radians(0.6) * np.sin(s / 7.0 + rng.uniform(0, 6)) + np.radians(rng.normal(0, 0.3, n))
    roll = np.radians(0.5) * np.sin(s / 9.0 + rng.uniform(0, 6)) + np.radians(rng.normal(0, 0.2, n))
    height = CAMERA_HEIGHT + 0.02 * np.sin(s / 5.0) + rng.normal(0, 0.01, n)
    xy, heading = road.pose(s, lateral)
    T_w_c = np.stack([camera_pose([*p, z], h + np.arctan(m) + y, pt, r)
                      for p, z, h, m, y, pt, r in zip(xy, height, heading, slope, yaw, pitch, roll)])
    speed = rng.uniform(7, 9)
    return Drive(s, (s - route[0]) / speed, T_w_c, speed)
