r"""Materials and light: the colour each camera ray brings back.

For a ray that hits a surface at distance :math:`\ell` (metres along the ray):

.. math::
    L = \big(\rho\, E + L_e\big)\, e^{-\ell / v} + L_{fog} \big(1 - e^{-\ell / v}\big),

with the albedo :math:`\rho` and emission :math:`L_e` of the surface's material
(:data:`MATERIALS`, looked up from world or shape-local coordinates, so that a surface
looks the same from every viewpoint), the irradiance :math:`E` of the condition's sky
dome (ambient), sun (with cast shadows, by casting rays towards it), street lamps and
headlights (point and spot lights, :math:`1/r^2`), and fog of visibility :math:`v`. A
wet road adds the sky mirrored by Fresnel's law, brighter at grazing angles. A ray that
hits nothing sees the sky (:func:`sky`). All colours are linear RGB; ``tcref.synth.render``
applies exposure and tone mapping.
"""

import numpy as np

from tcref.synth import textures
from tcref.synth.road import LANE_CENTRE, ROAD_HALF
from tcref.synth.shapes import cast
from tcref.synth.world import LABELS, ground_layout

LAMP_POWER = 30.0  # irradiance LAMP_POWER / r^2 at r metres below a lamp, times the condition's `lamps`
LAMP_COLOUR = np.array([1.0, 0.62, 0.28])  # sodium, ~2000 K
HEADLIGHT_POWER = 60.0  # as LAMP_POWER, on the beam's axis, times the condition's `headlights`
HEADLIGHT_COLOUR = np.array([1.0, 0.96, 0.88])  # ~4500 K
HEADLIGHT_CONE = 0.8  # cos of the half angle of a headlight's beam
WINDOW_COLOUR = np.array([1.0, 0.72, 0.42])  # lit rooms, ~2800 K
SNOW_ALBEDO = 0.85  # of fresh snow on the ground and on upward-facing surfaces
SHADOW_RANGE = 90.0  # m, shapes farther than this from the camera cast no shadow into the view
LAMP_RANGE = 80.0  # m, lamps farther than this from the camera light nothing in the view


def _octaves(noise, x, y, footprint, scales, weights):
    """Sum of ``noise`` sampled at several scales (metres per texel); an octave fades out
    where the pixel footprint (metres) exceeds its scale, a cheap anti-aliasing."""
    total = np.zeros(len(x), np.float32)
    for scale, weight in zip(scales, weights):
        fade = np.clip(2.0 - footprint / scale, 0, 1)
        total += weight * fade * textures.bilinear(noise, x / scale, y / scale, wrap=True)
    return total


def ground(shape, p, normal, view, footprint, scene):
    """Asphalt with tyre tracks and paint; kerb stones; paving slabs; snow."""
    road, noise, cond = scene.town.road, scene.town.noise, scene.condition
    along, lateral, _, distance, label = ground_layout(road, p[:, :2])
    x, y = p[:, 0], p[:, 1]
    grain = _octaves(noise, x, y, footprint, (1.5, 0.3, 0.1, 0.035), (0.2, 0.12, 0.14, 0.16))
    on_road = distance <= ROAD_HALF
    tracks = np.abs(np.abs(np.abs(lateral) - LANE_CENTRE) - 0.8) < 0.3
    asphalt = 0.1 * (1 + grain) * np.where(tracks, 0.85, 1.0)
    paint = 0.62 * (1 + 0.5 * grain)
    slab_i, slab_j = np.floor(along / 0.75), np.floor(distance / 0.75)
    joint = np.minimum(np.abs(np.mod(along, 0.75) - 0.375), np.abs(np.mod(distance, 0.75) - 0.375)) > 0.35
    slabs = 0.3 * (1 + 0.35 * grain) * (0.85 + 0.3 * textures.cell_random(slab_i, slab_j)) * np.where(joint, 0.6, 1.0)
    kerb = (distance > ROAD_HALF) & (distance < ROAD_HALF + 0.3)
    grey = np.where(on_road, np.where(label == LABELS["road_marking"], paint, asphalt),
                    np.where(kerb, 0.4 * (1 + 0.3 * grain), slabs))
    grey = np.maximum(grey, 0.0)  # the grain's tail (below -1) would make a negative albedo, then NaN after tone mapping
    albedo = grey[:, None] * np.array([1.0, 0.98, 0.95])
    reflection = np.zeros_like(albedo)
    if cond.wet:  # darker, and the road mirrors the sky by Fresnel's law (Schlick), puddles most
        albedo *= 1 - 0.45 * cond.wet
        puddles = np.clip(textures.bilinear(noise, x / 0.8, y / 0.8, wrap=True) - 0.3, 0, 1)
        fresnel = 0.04 + 0.96 * (1 - np.abs(view[:, 2])) ** 5
        gloss = on_road * cond.wet * np.clip(fresnel + 0.35 * puddles, 0, 1)
        reflection = gloss[:, None] * sky(view * [1, 1, -1], cond, noise)
    if cond.snow:
        slush = np.where(on_road & tracks, 0.3, np.where(on_road, 0.6, SNOW_ALBEDO))
        snow = slush * (1 + 0.15 * grain)
        albedo = albedo * (1 - cond.snow) + cond.snow * snow[:, None] * np.array([0.97, 0.98, 1.0])
    return albedo, reflection


def facade(shape, local, normal, view, footprint, scene):
    """The building's facade texture (mip-mapped), lit windows, a gravel roof."""
    hx, hy, hz = shape.half
    x, y, z = local.T
    axis = np.argmax(np.abs(local) / shape.half, -1)
    front, right, back = (axis == 1) & (y < 0), (axis == 0) & (x > 0), (axis == 1) & (y > 0)
    u = np.select([front, right, back], [x + hx, 2 * hx + y + hy, 2 * hx + 2 * hy + hx - x],
                  4 * hx + 2 * hy + hy - y)  # metres around the building, as the texture is unrolled
    v = hz - z  # metres below the roof line
    mips = scene.town.textures[shape.params["texture"]]
    texels = np.maximum(footprint * textures.PIXELS_PER_METRE, 1.0)
    level = np.clip(np.floor(np.log2(texels)), 0, len(mips) - 1).astype(int)
    sample = np.zeros((len(u), 5), np.float32)
    for lv in np.unique(level):
        rows = level == lv
        scale = textures.PIXELS_PER_METRE / 2 ** lv
        sample[rows, :4] = textures.bilinear(mips[lv][..., :4], u[rows] * scale - 0.5, v[rows] * scale - 0.5)
        h, w = mips[lv].shape[:2]
        ix = np.clip(np.floor(u[rows] * scale), 0, w - 1).astype(int)
        iy = np.clip(np.floor(v[rows] * scale), 0, h - 1).astype(int)
        sample[rows, 4] = mips[lv][iy, ix, 4]
    sample /= 255
    albedo, glass, window_id = sample[:, :3], sample[:, 3], sample[:, 4]
    cond = scene.condition
    lit = (window_id > 0) & (np.mod(window_id * 7.31 + scene.window_phase, 1.0) < cond.windows_lit)
    warmth = 0.45 + 0.6 * np.mod(window_id * 31.7, 1.0)
    emission = (lit * glass * warmth)[:, None] * WINDOW_COLOUR
    roof = axis == 2
    gravel = textures.bilinear(scene.town.noise, x[roof] / 0.2, y[roof] / 0.2, wrap=True)
    albedo[roof] = 0.22 * (1 + 0.3 * gravel)[:, None]
    return albedo, emission


def car_body(shape, local, normal, view, footprint, scene):
    """Paint, dark sills and bumpers, wheels on the sides, head and tail lights."""
    hx, hy, hz = shape.half
    x, y, z = local.T
    albedo = np.tile(np.array(shape.params["paint"], np.float32), (len(x), 1))
    emission = np.zeros_like(albedo)
    albedo[z < -hz + 0.18] = 0.04
    side = np.abs(y) > hy - 1e-3
    height = z + shape.center[2]  # above the road
    for wheel_x in (-1.35, 1.35):
        r2 = (x - wheel_x) ** 2 + (height - 0.33) ** 2
        albedo[side & (r2 < 0.33 ** 2)] = 0.03
        albedo[side & (r2 < 0.18 ** 2)] = 0.35
    front, back = x > hx - 1e-3, x < -hx + 1e-3
    lamp = (np.abs(y) > 0.5) & (np.abs(y) < 0.82) & (z > 0.02) & (z < 0.25)
    albedo[front & (np.abs(y) < 0.45) & (z > -0.25) & (z < 0.1)] = 0.05  # grille
    albedo[(front | back) & (np.abs(y) < 0.25) & (z > -0.32) & (z < -0.18)] = 0.8  # number plate
    albedo[front & lamp] = 0.8
    albedo[back & lamp] = (0.45, 0.02, 0.02)
    on = shape.params["lights"] * scene.condition.headlights
    emission[front & lamp] = 2.5 * on * HEADLIGHT_COLOUR
    emission[back & lamp] = 0.6 * on * np.array([1.0, 0.05, 0.02])
    return albedo, emission


def car_cabin(shape, local, normal, view, footprint, scene):
    """Glass all round with pillars, a painted roof."""
    hx, hy, hz = shape.half
    x, y, z = local.T
    albedo = np.tile(np.array(shape.params["paint"], np.float32), (len(x), 1))
    side = np.abs(y) > hy - 1e-3
    ends = np.abs(x) > hx - 1e-3
    glass = (z > -hz + 0.06) & (z < hz - 0.05) & (
        (side & (np.abs(x) < hx - 0.12) & (np.abs(x + 0.1) > 0.06)) | (ends & (np.abs(y) < hy - 0.1)))
    albedo[glass] = (0.03, 0.04, 0.05)
    return albedo, np.zeros_like(albedo)


def person(shape, local, normal, view, footprint, scene):
    """Shoes, trousers, a top."""
    z = local[:, 2]
    albedo = np.where((z < 0.8)[:, None], shape.params["trousers"], shape.params["top"]).astype(np.float32)
    albedo[z < 0.08] = 0.05
    return albedo, np.zeros_like(albedo)


def head(shape, local, normal, view, footprint, scene):
    """Skin, dark hair on top."""
    albedo = np.where((local[:, 2] > 0.02)[:, None], (0.08, 0.05, 0.03), shape.params["skin"]).astype(np.float32)
    return albedo, np.zeros_like(albedo)


def _angle_coordinates(local):
    """(around, up) surface coordinates in metres on a vertical-axis shape."""
    return np.arctan2(local[:, 1], local[:, 0]) * np.hypot(local[:, 0], local[:, 1]), local[:, 2]


def bark(shape, local, normal, view, footprint, scene):
    """Brown bark with vertical grain."""
    around, up = _angle_coordinates(local)
    grain = _octaves(scene.town.noise, around * 4, up, footprint, (0.3, 0.05), (0.25, 0.2))
    albedo = (0.16 * (1 + grain))[:, None] * np.array([1.0, 0.75, 0.5])
    return albedo, np.zeros_like(albedo)


def leaves(shape, local, normal, view, footprint, scene):
    """Foliage: dark and light clumps of leaves; frosted under snow."""
    around, up = _angle_coordinates(local)
    clumps = _octaves(scene.town.noise, around + shape.center[0], up + shape.center[1], footprint,
                      (0.5, 0.12, 0.04), (0.3, 0.35, 0.3))
    green = np.array([0.07, 0.16, 0.04]) * shape.params["tint"]
    albedo = np.clip(1 + clumps, 0.25, 2.0)[:, None] * green
    if scene.condition.snow:
        frost = scene.condition.snow * np.clip(normal[:, 2] + 0.3 * clumps, 0, 1)[:, None] ** 0.7
        albedo = albedo * (1 - frost) + frost * SNOW_ALBEDO
    return albedo, np.zeros_like(albedo)


def metal(shape, local, normal, view, footprint, scene):
    """Dark painted metal (poles, lamp arms)."""
    albedo = np.tile(np.array([0.12, 0.14, 0.14], np.float32), (len(local), 1))
    return albedo, np.zeros_like(albedo)


def lamp(shape, local, normal, view, footprint, scene):
    """A lamp housing whose underside glows when the lamps are on."""
    lens = normal[:, 2] < -0.5
    albedo = np.where(lens[:, None], 0.7, 0.25).astype(np.float32) * np.ones(3)
    emission = (lens * 4.0 * scene.condition.lamps)[:, None] * LAMP_COLOUR
    return albedo, emission


def bollard(shape, local, normal, view, footprint, scene):
    """A dark bollard with a white band."""
    band = (local[:, 2] > 0.65) & (local[:, 2] < 0.78)
    albedo = np.where(band[:, None], 0.75, 0.08).astype(np.float32) * np.ones(3)
    return albedo, np.zeros_like(albedo)


MATERIALS = {"ground": ground, "facade": facade, "car_body": car_body, "car_cabin": car_cabin, "person": person,
             "head": head, "bark": bark, "leaves": leaves, "metal": metal, "lamp": lamp, "bollard": bollard}


def sky(direction, condition, noise):
    """Radiance (N, 3) of the sky in the unit directions ``direction`` (N, 3): a gradient from
    horizon to zenith, clouds on a plane high above, the sun and its glow."""
    up = np.clip(direction[:, 2], 0, 1)
    blend = (1 - up)[:, None] ** 3
    radiance = np.array(condition.sky_zenith) * (1 - blend) + np.array(condition.sky_horizon) * blend
    plane = direction[:, :2] / (up + 0.06)[:, None]  # where the ray meets a cloud layer
    cloud = 0.5 + 0.3 * textures.bilinear(noise, plane[:, 0] * 9, plane[:, 1] * 9, wrap=True) \
        + 0.12 * textures.bilinear(noise, plane[:, 0] * 37 + 91, plane[:, 1] * 37, wrap=True)
    cover = np.clip((cloud - 1.0 + condition.clouds) * 3, 0, 1) * np.clip(up * 8, 0, 1)
    radiance = radiance * (1 - cover[:, None]) + cover[:, None] * np.array(condition.sky_horizon) * 1.1
    sun = condition.sun_direction
    if sun is not None:
        c = direction @ sun
        glow = 0.15 * np.exp((c - 1) * 40) + 3.0 * (c > 0.9995)  # a halo and the disc
        radiance = radiance + np.array(condition.sun_colour) * glow[:, None]
    return radiance


def _lights(p, normal, positions, directions, colour, power, cone):
    """Irradiance (N, 3) from spot lights at ``positions`` (L, 3) pointing along ``directions``
    (L, 3): ``power / r^2`` inside a beam whose edge is at ``cos(angle) = cone``; no shadows."""
    total = np.zeros(len(p))
    for light, direction in zip(positions, directions):
        to_light = light - p
        r2 = (to_light * to_light).sum(-1)
        cos_surface = np.maximum((normal * to_light).sum(-1), 0) / np.sqrt(r2)
        cos_beam = -(to_light @ direction) / np.sqrt(r2) / np.linalg.norm(direction)
        total += power * cos_surface / (r2 + 1.0) * np.clip((cos_beam - cone) / (1 - cone), 0, 1) ** 1.5
    return total[:, None] * colour


def shade(scene, shapes, o, d, t, index, focal):
    """Radiance (N, 3) of the rays ``o + t d`` (``tcref.synth.shapes.cast``'s answer).

    Args:
        scene: ``tcref.synth.render.Scene``; shapes: the list ``index`` points into.
        o: (3,) camera centre; d: (N, 3) ray directions; t: (N,) ray parameters; index: (N,).
        focal: px, for each pixel's footprint on the surface it sees (texture filtering).
    """
    cond = scene.condition
    length = np.linalg.norm(d, axis=-1)
    view = d / length[:, None]
    radiance = np.zeros((len(d), 3))
    hit = index >= 0
    radiance[~hit] = sky(view[~hit], cond, scene.town.noise)
    p = o + t[hit, None] * d[hit]
    normal = np.zeros_like(p)
    albedo, emission = np.zeros_like(p), np.zeros_like(p)
    rows_hit = np.flatnonzero(hit)
    for i in np.unique(index[hit]):
        rows = index[hit] == i
        shape = shapes[i]
        n, local = shape.surface(p[rows])
        distance = t[rows_hit[rows]] * length[rows_hit[rows]]
        footprint = distance / focal / np.maximum(np.abs((n * view[rows_hit[rows]]).sum(-1)), 0.2)
        a, e = MATERIALS[shape.material](shape, local, n, view[rows_hit[rows]], footprint, scene)
        if cond.snow and shape.material != "ground":
            cover = cond.snow * np.clip((n[:, 2] - 0.5) * 3, 0, 1)[:, None]
            a = a * (1 - cover) + cover * SNOW_ALBEDO
        normal[rows], albedo[rows], emission[rows] = n, a, e
    irradiance = np.array(cond.ambient) * (0.6 + 0.4 * normal[:, 2:3])
    sun = cond.sun_direction
    if sun is not None:
        facing = normal @ sun
        lit = np.flatnonzero(facing > 0)
        blocked, _ = cast(p[lit] + 0.02 * normal[lit], np.broadcast_to(sun, (len(lit), 3)), scene.near(o, SHADOW_RANGE))
        visible = np.zeros(len(p))
        visible[lit] = ~np.isfinite(blocked)
        irradiance = irradiance + np.array(cond.sun_colour) * (facing * visible)[:, None]
    if cond.lamps:  # lamps shine downwards, fading towards the horizontal
        near = scene.town.lamps[np.linalg.norm(scene.town.lamps - o, axis=1) < LAMP_RANGE]
        down = np.broadcast_to([0.0, 0.0, -1.0], near.shape)
        irradiance = irradiance + _lights(p, normal, near, down, LAMP_COLOUR, LAMP_POWER * cond.lamps, 0.0)
    if cond.headlights and scene.headlights:
        positions, directions = map(np.array, zip(*scene.headlights))
        irradiance = irradiance + _lights(p, normal, positions, directions, HEADLIGHT_COLOUR,
                                          HEADLIGHT_POWER * cond.headlights, HEADLIGHT_CONE)
    surface = albedo * irradiance + emission
    transmit = np.exp(-t[hit] * length[hit] / cond.visibility)[:, None]
    radiance[hit] = surface * transmit + np.array(cond.fog_colour) * (1 - transmit)
    return radiance
