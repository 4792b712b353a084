r"""The renderer: one camera's view of one moment of a traversal, by ray casting.

A :class:`Scene` is the town under a condition at time ``t``: its static shapes, the
traffic at ``t``, the headlights that are on. :func:`render` casts one ray per pixel
(``tcref.synth.shapes.cast``) and returns, exactly,

- the depth along the optical axis (the ray parameter, since rays are built as
  :math:`d = R_{wc} K^{-1}[u, v, 1]^\top`, see ``tcref.synth.shapes``), ``inf`` for the sky,
- the Cityscapes label of what each ray hits,
- optionally the colour (``tcref.synth.shading``), exposed and tone mapped:
  :math:`c = (1 - e^{-k L})^{1/2.2}` with exposure :math:`k`, after a glow (bloom) around
  lights brighter than the sensor's white.

Anti-aliasing is done by the caller: render at ``scale`` times the resolution with
``tcref.synth.rig.intrinsics(scale)`` and average each ``scale x scale`` block
(:func:`downsample`).
"""

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from tcref.synth.shading import shade
from tcref.synth.shapes import cast
from tcref.synth.world import LABELS, ground_layout

VIEW_RANGE = 160.0  # m, shapes farther than this are not drawn (fog hides them anyway)


@dataclass(eq=False)
class Scene:
    town: object  # tcref.synth.world.Town
    condition: object  # tcref.synth.conditions.Condition
    dynamic: list  # shapes of the traffic at this moment
    headlights: list  # (position (3,), direction (3,)) of every headlight that is on
    window_phase: float  # in [0, 1): which windows are lit differs between traversals

    def __post_init__(self):
        self.shapes = self.town.shapes[1:] + self.dynamic  # everything but the ground
        bounds = [shape.bounds() for shape in self.dynamic]
        self.centres = np.concatenate([self.town.centres, np.array([c for c, _ in bounds]).reshape(-1, 3)])
        self.radii = np.concatenate([self.town.radii, np.array([r for _, r in bounds])])

    def near(self, position, radius):
        """The shapes (all but the ground) within ``radius`` metres of ``position`` (3,)."""
        distance = np.linalg.norm(self.centres - position, axis=1)
        return [self.shapes[i] for i in np.flatnonzero(distance < radius + self.radii)]

    def visible(self, T_w_c, K, width, height):
        """The ground, then the shapes whose bounding spheres meet the view frustum, nearest first."""
        c = (self.centres - T_w_c[:3, 3]) @ T_w_c[:3, :3]  # (S, 3) in the camera frame
        distance = np.linalg.norm(c, axis=1)
        inside = (c[:, 2] > -self.radii) & (distance < VIEW_RANGE + self.radii)
        for axis, size, focal, centre in ((0, width, K[0, 0], K[0, 2]), (1, height, K[1, 1], K[1, 2])):
            for edge in (-0.5 - centre, size - 0.5 - centre):  # the frustum's side planes through the image edges
                normal = np.array([np.sign(edge) * focal, -abs(edge)]) / np.hypot(focal, edge)
                inside &= normal[0] * c[:, axis] + normal[1] * c[:, 2] <= self.radii
        order = np.flatnonzero(inside)[np.argsort(distance[inside])]
        return [self.town.shapes[0]] + [self.shapes[i] for i in order]


@functools.lru_cache(maxsize=4)
def _pixel_rays(fx, fy, cx, cy, width, height):
    """Directions (H*W, 3) through every pixel centre in the camera frame, with z = 1."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([(x.ravel() - cx) / fx, (y.ravel() - cy) / fy, np.ones(x.size)], -1)


def camera_rays(T_w_c, K, width, height):
    """Origin (3,) and directions (H*W, 3) of the rays through every pixel centre, row-major:
    :math:`d = R_{wc} K^{-1} [u, v, 1]^\top`."""
    return T_w_c[:3, 3], _pixel_rays(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height) @ T_w_c[:3, :3].T


def render(scene, T_w_c, K, width, height, colour=True):
    """Render one view.

    Args:
        scene: :class:`Scene`; T_w_c: (4, 4) camera pose; K: (3, 3) at ``width x height``.
        colour: also shade (else only depth and labels).

    Returns:
        dict with ``depth`` (H, W) float64 metres along the optical axis (``inf``: sky),
        ``labels`` (H, W) uint8 Cityscapes ids, and with ``colour`` ``rgb`` (H, W, 3)
        float32 in [0, 1].
    """
    o, d = camera_rays(T_w_c, K, width, height)
    shapes = scene.visible(T_w_c, K, width, height)
    t, index = cast(o, d, shapes)
    labels = np.full(len(d), LABELS["sky"], np.uint8)
    for i in np.unique(index[index >= 0]):
        rows = index == i
        if i == 0:  # the ground: road, marking or sidewalk by position
            labels[rows] = ground_layout(scene.town.road, (o + t[rows, None] * d[rows])[:, :2])[4]
        else:
            labels[rows] = shapes[i].label
    out = {"depth": t.reshape(height, width), "labels": labels.reshape(height, width)}
    if colour:
        radiance = shade(scene, shapes, o, d, t, index, K[0, 0]).reshape(height, width, 3)
        out["rgb"] = tone_map(radiance, scene.condition.exposure, glow_px=K[0, 0] / 30)
    return out


def tone_map(radiance, exposure, glow_px):
    """Exposure, bloom of lights brighter than white (Gaussian of ``glow_px`` pixels), and
    the tone curve :math:`(1 - e^{-x})^{1/2.2}`. (H, W, 3) float32 in [0, 1]."""
    x = (exposure * radiance).astype(np.float32)
    x += 0.25 * cv2.GaussianBlur(np.maximum(x - 1.5, 0), (0, 0), glow_px)
    return ((1 - np.exp(-x)) ** (1 / 2.2)).astype(np.float32)


def downsample(image, scale):
    """Average ``scale x scale`` blocks of an (H*scale, W*scale[, C]) image."""
    h, w = image.shape[0] // scale, image.shape[1] // scale
    return image.reshape(h, scale, w, scale, *image.shape[2:]).mean(axis=(1, 3))


def scene_at(town, condition, movers, time, T_w_c, window_phase):
    """The :class:`Scene` of a traversal at ``time`` (s), the camera car at ``T_w_c``; its own
    headlights sit 0.8 m below the camera and point along the road ahead."""
    dynamic = [shape for mover in movers for shape in mover.shapes(town.road, time)]
    lights = [light for light in (mover.headlight(town.road, time) for mover in movers) if light is not None]
    forward = T_w_c[:3, 2] * [1, 1, 0]
    lights.append((T_w_c[:3, 3] - [0, 0, 0.8], forward / np.linalg.norm(forward) + [0, 0, -0.08]))
    return Scene(town, condition, dynamic, lights, window_phase)
