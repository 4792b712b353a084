r"""The shapes of the world and the ray caster that finds what each ray hits first.

World frame: **x east, y north, z up**, metres; the ground is the plane ``z = 0``.

A ray is :math:`o + t\,d`. Camera rays are built with :math:`d = R_{wc} K^{-1} [u, v, 1]^\top`
(not normalised), so that the ray parameter ``t`` of a hit *is* its depth along the
optical axis, the depth convention of ``tcref.camera``.

Every shape answers three questions:

- ``bounds()``: a bounding sphere ``(centre, radius)`` (``None``: unbounded), so that
  :func:`cast` tests a shape exactly only against the rays that pass near it;
- ``intersect(o, d)``: the ray parameter of the first hit from outside, ``inf`` on a miss;
- ``surface(p)``: the outward unit normal and the point in the shape's own frame, for
  texturing (see ``tcref.synth.shading``).

A shape also carries its Cityscapes ``label``, a ``material`` name and the material's
``params`` (a colour, a texture index, ...).
"""

from dataclasses import dataclass, field

import numpy as np

EPS = 1e-6  # smallest ray parameter that counts as a hit (avoids self-shadowing at 0)


@dataclass(eq=False)
class Shape:
    label: int  # Cityscapes id
    material: str  # key of tcref.synth.shading.MATERIALS
    params: dict = field(default_factory=dict)  # material parameters


@dataclass(eq=False)
class Ground(Shape):
    """The plane z = 0, seen from above."""

    def bounds(self):
        return None

    def intersect(self, o, d):
        oz = np.broadcast_to(o, d.shape)[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -oz / d[:, 2]
        return np.where((d[:, 2] < 0) & (oz > 0) & (t > EPS), t, np.inf)

    def surface(self, p):
        normal = np.zeros_like(p)
        normal[:, 2] = 1
        return normal, p


@dataclass(eq=False)
class Box(Shape):
    """A box standing on its own axes, turned by ``yaw`` about the vertical."""

    center: np.ndarray = None  # (3,) world
    half: np.ndarray = None  # (3,) half sizes along the box's own x, y, z
    yaw: float = 0.0  # rad, the box's x axis is (cos yaw, sin yaw, 0)

    def _to_local(self, v):
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1], v[..., 2]], -1)

    def bounds(self):
        return self.center, float(np.linalg.norm(self.half))

    def intersect(self, o, d):
        o_l = self._to_local(o - self.center)  # (N, 3) or (3,)
        d_l = self._to_local(d)  # (N, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(d_l == 0, 1e-30, d_l)
            t1 = (-self.half - o_l) * inv
            t2 = (self.half - o_l) * inv
        t_near = np.minimum(t1, t2).max(-1)
        t_far = np.maximum(t1, t2).min(-1)
        return np.where((t_near <= t_far) & (t_near > EPS), t_near, np.inf)

    def surface(self, p):
        p_l = self._to_local(p - self.center)  # (N, 3)
        axis = np.argmax(np.abs(p_l) / self.half, -1)  # which face was hit
        normal_l = np.zeros_like(p_l)
        normal_l[np.arange(len(p)), axis] = np.sign(p_l[np.arange(len(p)), axis])
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        normal = np.stack([c * normal_l[:, 0] - s * normal_l[:, 1],
                           s * normal_l[:, 0] + c * normal_l[:, 1], normal_l[:, 2]], -1)
        return normal, p_l


@dataclass(eq=False)
class Cylinder(Shape):
    """A vertical cylinder with a flat top, standing at ``base``."""

    base: np.ndarray = None  # (3,) centre of the bottom disc
    radius: float = 0.1
    height: float = 1.0

    def bounds(self):
        return self.base + [0, 0, self.height / 2], float(np.hypot(self.radius, self.height / 2))

    def intersect(self, o, d):
        w = np.broadcast_to(o - self.base, d.shape)  # (N, 3)
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = w[:, 0] * d[:, 0] + w[:, 1] * d[:, 1]
        c = w[:, 0] ** 2 + w[:, 1] ** 2 - self.radius ** 2
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to the side or the top
            t_side = (-b - np.sqrt(np.maximum(disc, 0))) / a
            t_top = (self.height - w[:, 2]) / d[:, 2]
            z_side = w[:, 2] + t_side * d[:, 2]
            x_top, y_top = w[:, 0] + t_top * d[:, 0], w[:, 1] + t_top * d[:, 1]
        side = (disc >= 0) & (a > 0) & (t_side > EPS) & (z_side >= 0) & (z_side <= self.height)
        top = (d[:, 2] < 0) & (t_top > EPS) & (x_top ** 2 + y_top ** 2 <= self.radius ** 2)
        return np.minimum(np.where(side, t_side, np.inf), np.where(top, t_top, np.inf))

    def surface(self, p):
        p_l = p - self.base
        normal = np.zeros_like(p)
        on_top = p_l[:, 2] > self.height - 1e-4
        normal[:, :2] = p_l[:, :2] / self.radius
        normal[on_top] = [0, 0, 1]
        return normal, p_l


@dataclass(eq=False)
class Ellipsoid(Shape):
    """An axis-aligned ellipsoid (tree crowns, bushes, heads)."""

    center: np.ndarray = None  # (3,)
    radii: np.ndarray = None  # (3,)

    def bounds(self):
        return self.center, float(np.max(self.radii))

    def intersect(self, o, d):
        w = np.broadcast_to((o - self.center) / self.radii, d.shape)  # in the unit sphere's frame
        e = d / self.radii
        a = (e * e).sum(-1)
        b = (w * e).sum(-1)
        c = (w * w).sum(-1) - 1
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
        return np.where((disc >= 0) & (t > EPS), t, np.inf)

    def surface(self, p):
        p_l = p - self.center
        normal = p_l / self.radii ** 2
        return normal / np.linalg.norm(normal, axis=-1, keepdims=True), p_l


def _frame(axis):
    """Two unit vectors (2, 3) completing the unit ``axis`` (3,) to an orthonormal basis."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(axis, e1)])


class _Packets:
    """Rays grouped into coherent packets, each with a bound that a shape's sphere is tested against.

    Rays from one origin are grouped by direction (cells of their gnomonic projection) and
    bounded by a cone; parallel rays are grouped by origin (cells on the plane across
    them) and bounded by a cylinder.
    """

    def __init__(self, o, d):
        self.one_origin = np.ndim(o) == 1
        if self.one_origin:
            unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
            axis = unit.mean(0) / np.linalg.norm(unit.mean(0))
            coords = (unit @ _frame(axis).T) / (unit @ axis)[:, None]  # tangent-plane coordinates
            cell = 0.08  # ~7° packets
        else:
            self.across = _frame(d[0] / np.linalg.norm(d[0]))  # (2, 3)
            coords = o @ self.across.T  # origins on the plane across the rays
            cell = 2.0  # m
        key = np.floor(coords / cell).astype(np.int64)
        key = key[:, 0] * 1_000_003 + key[:, 1]
        self.order = np.argsort(key, kind="stable")
        _, self.starts, self.sizes = np.unique(key[self.order], return_index=True, return_counts=True)
        packet = np.repeat(np.arange(len(self.starts)), self.sizes)  # packet of each sorted ray
        if self.one_origin:
            sums = np.add.reduceat(unit[self.order], self.starts, axis=0)
            self.axes = sums / np.linalg.norm(sums, axis=1, keepdims=True)
            cos = (unit[self.order] * self.axes[packet]).sum(-1)
            self.half_angle = np.arccos(np.clip(np.minimum.reduceat(cos, self.starts), -1, 1))
        else:
            flat = coords[self.order]
            self.centres = np.add.reduceat(flat, self.starts, axis=0) / self.sizes[:, None]
            self.spread = np.sqrt(np.maximum.reduceat(((flat - self.centres[packet]) ** 2).sum(-1), self.starts))

    def rays_near(self, o, centre, radius):
        """Indices of the rays in packets whose bound meets the sphere (``centre``, ``radius``)."""
        if self.one_origin:
            w = centre - o
            distance = np.linalg.norm(w)
            if distance <= radius:
                return self.order
            angle = np.arccos(np.clip(self.axes @ w / distance, -1, 1))
            near = angle <= self.half_angle + np.arcsin(radius / distance)
        else:
            near = np.linalg.norm(self.centres - self.across @ centre, axis=1) <= radius + self.spread
        chosen = np.flatnonzero(near)
        sizes = self.sizes[chosen]
        first = np.repeat(self.starts[chosen] - np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes)
        return self.order[first + np.arange(sizes.sum())]


def cast(o, d, shapes):
    r"""The first hit of every ray :math:`o + t d` among ``shapes`` (a z-buffer over shapes).

    Rays either share one origin (a camera) or one direction (towards the sun). Each
    shape is tested exactly only against the rays of the packets (:class:`_Packets`)
    its bounding sphere meets, and of those only the rays that pass through the sphere
    closer than the nearest hit found so far.

    Args:
        o: ``(3,)`` one origin for all rays, or ``(N, 3)`` one per ray.
        d: ``(N, 3)`` directions (any length; parallel when ``o`` is per ray).
        shapes: sequence of shapes.

    Returns:
        t: ``(N,)`` ray parameter of the first hit (``inf``: none).
        index: ``(N,)`` int, index into ``shapes`` of the shape hit (-1: none).
    """
    n = len(d)
    t = np.full(n, np.inf)
    index = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return t, index
    packets = _Packets(o, d)
    dd = (d * d).sum(-1)  # (N,)
    per_ray_origin = np.ndim(o) == 2
    for i, shape in enumerate(shapes):
        sphere = shape.bounds()
        if sphere is None:
            rays = np.arange(n)
        else:
            centre, radius = sphere
            rays = packets.rays_near(o, centre, radius)
            w = centre - (o[rays] if per_ray_origin else o)  # (M, 3) or (3,)
            dr = d[rays]
            wd = (w * dr).sum(-1) if per_ray_origin else dr @ w
            miss2 = (w * w).sum(-1) - wd * wd / dd[rays]  # squared distance of the centre from the ray's line
            half_chord = np.sqrt(np.maximum(radius ** 2 - miss2, 0) / dd[rays])
            t_centre = wd / dd[rays]
            rays = rays[(miss2 <= radius ** 2) & (t_centre + half_chord > EPS) & (t_centre - half_chord < t[rays])]
            if len(rays) == 0:
                continue
        t_hit = shape.intersect(o[rays] if per_ray_origin else o, d[rays])
        closer = t_hit < t[rays]
        t[rays[closer]] = t_hit[closer]
        index[rays[closer]] = i
    return t, index
