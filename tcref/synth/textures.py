"""Procedural textures: a tileable noise, and building facades drawn with OpenCV.

Textures are looked up by the renderer from world (or shape-local) coordinates in
metres, so the same wall or paving stone looks the same from every viewpoint: what
direct alignment needs. Two kinds:

- :func:`noise_tile`: a periodic fractal (1/f) noise, sampled at several scales for
  asphalt, paving, bark, leaves and clouds;
- :func:`facade`: the four walls of one building unrolled into one strip
  (``PIXELS_PER_METRE`` texels per metre): bricks, plaster or concrete panels, floors of
  windows, shop fronts with a door and a sign on the street side. Besides the colour
  (albedo) it stores which texels are glass and a random id per window, so that the
  renderer can light windows at night. :func:`mipmaps` prepares it for distant views.

:func:`bilinear` samples either, with pixel centres at integers.
"""

import cv2
import numpy as np

PIXELS_PER_METRE = 20  # facade texture resolution
FLOOR_HEIGHT = 3.0  # m, upper floors
GROUND_FLOOR = 4.2  # m
SHOP_NAMES = ["CAFE", "BAR", "BOOKS", "BAKERY", "PHARMACY", "HOTEL", "PIZZA", "SHOES", "BANK",
              "MARKET", "DELI", "SALON", "TAXI", "OPTIC", "FLOWERS", "SUSHI", "KIOSK", "MUSIC"]
WALLS = {  # style -> candidate albedos (linear RGB)
    "brick": [(0.42, 0.16, 0.10), (0.30, 0.14, 0.10), (0.60, 0.45, 0.28), (0.50, 0.24, 0.15)],
    "plaster": [(0.72, 0.64, 0.48), (0.78, 0.77, 0.72), (0.50, 0.60, 0.66), (0.70, 0.52, 0.46),
                (0.58, 0.66, 0.50), (0.80, 0.70, 0.40)],
    "concrete": [(0.45, 0.45, 0.44), (0.56, 0.54, 0.50), (0.36, 0.37, 0.40)],
}


def noise_tile(rng, size=256, beta=2.0):
    """A periodic fractal noise ``(size, size)`` float32 with zero mean and unit std.

    White noise filtered in the Fourier domain with amplitude :math:`1/f^{\\beta/2}`,
    so that it tiles seamlessly (sample it with ``wrap=True``).
    """
    frequency = np.hypot(*np.meshgrid(np.fft.fftfreq(size), np.fft.fftfreq(size), indexing="ij"))
    frequency[0, 0] = 1.0
    spectrum = np.fft.fft2(rng.standard_normal((size, size))) / frequency ** (beta / 2)
    spectrum[0, 0] = 0.0
    tile = np.real(np.fft.ifft2(spectrum))
    return (tile / tile.std()).astype(np.float32)


def bilinear(texture, x, y, wrap=False):
    """Sample ``texture`` (H, W[, C]) at texel coordinates ``x, y`` (N,) (pixel centres at integers).

    ``wrap``: the texture repeats (else coordinates are clamped to its edge).
    Returns ``(N[, C])`` float32.
    """
    h, w = texture.shape[:2]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    if wrap:
        xs, ys = (x0 % w, (x0 + 1) % w), (y0 % h, (y0 + 1) % h)
    else:
        xs, ys = (np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)), (np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1))
    if texture.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    top = texture[ys[0], xs[0]] * (1 - fx) + texture[ys[0], xs[1]] * fx
    bottom = texture[ys[1], xs[0]] * (1 - fx) + texture[ys[1], xs[1]] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def _rect(image, x0, y0, x1, y1, value):
    """Fill the rectangle of metres ``[x0, x1] x [y0, y1]`` (y down from the roof line)."""
    p = PIXELS_PER_METRE
    cv2.rectangle(image, (int(round(x0 * p)), int(round(y0 * p))), (int(round(x1 * p)) - 1, int(round(y1 * p)) - 1),
                  value, thickness=-1)


def cell_random(i, j):
    """A pseudo-random number in [0, 1) for every integer cell ``(i, j)`` (arrays broadcast)."""
    return np.mod(np.sin(i * 12.9898 + j * 78.233) * 43758.5453, 1.0)


def _wall(style, colour, shape, noise):
    """The bare wall: bricks, rendered plaster or concrete panels, with grime. (H, W, 3) float32."""
    rows, cols = shape
    n = noise.shape[0]
    tiled = np.tile(noise, (rows // n + 1, cols // n + 2))  # the noise repeated over the strip
    grain, blotches = tiled[:rows, :cols], tiled[:rows, n // 2:n // 2 + cols]
    y, x = np.ogrid[0:rows, 0:cols]
    shade = 1 + 0.06 * grain
    mortar = np.zeros((rows, cols), bool)
    if style == "brick":  # courses of 0.2 m, bricks of 0.5 m, every other course shifted
        course = y // 4
        along = x + 5 * (course % 2)
        shade = shade * (0.88 + 0.24 * cell_random(course, along // 10)).astype(np.float32)
        mortar = (y % 4 == 0) | (along % 10 == 0)
    elif style == "concrete":  # panels of 3 m x 1.5 m
        shade = shade * np.where((y % 30 == 0) | (x % 60 == 0), 0.6, 1.0).astype(np.float32)
    above_street = (rows - np.arange(rows)) / PIXELS_PER_METRE  # m
    grime = np.exp(-above_street / 1.2).astype(np.float32)[:, None]  # darker at street level
    shade = shade * (1 - 0.25 * grime * (1 + 0.5 * blotches))
    albedo = shade[..., None] * np.float32(colour)
    albedo[mortar] = 0.55 * albedo[mortar] + 0.45 * 0.62
    return albedo


def facade(rng, width, depth, height, noise):
    """The walls of a ``width x depth x height`` m building, unrolled into one strip.

    Columns run around the building as seen from outside: the street-facing front
    (``0 .. width``), the right side, the back, the left side; row 0 is the roof line.

    Returns:
        ``(H, W, 5)`` uint8 texture, 255 meaning 1: albedo RGB, glass coverage, and a
        per-window random id in (0, 1] (0 outside windows).
    """
    style = rng.choice(list(WALLS))
    colour = WALLS[style][rng.integers(len(WALLS[style]))]
    p = PIXELS_PER_METRE
    rows, cols = int(round(height * p)), int(round(2 * (width + depth) * p))
    albedo = _wall(style, colour, (rows, cols), noise)
    glass = np.zeros((rows, cols), np.float32)
    window_id = np.zeros((rows, cols), np.float32)
    frame = tuple(float(c) for c in rng.choice([(0.85, 0.85, 0.82), (0.12, 0.12, 0.12), (0.35, 0.22, 0.12)]))
    window_w, window_h = rng.uniform(1.0, 1.5), rng.uniform(1.4, 1.9)
    bay = rng.uniform(2.6, 3.6)
    upper_floors = int((height - GROUND_FLOOR - 0.6) // FLOOR_HEIGHT)
    corners = np.cumsum([0.0, width, depth, width, depth])  # metres along the strip where each wall starts
    faces = list(zip(corners[:-1], corners[1:]))  # front, right side, back, left side
    trim = tuple(min(1.0, c * 1.35 + 0.1) for c in colour)
    _rect(albedo, 0, 0, 2 * (width + depth), 0.45, trim)  # cornice
    for face, (u0, u1) in enumerate(faces):
        n_bays = max(1, int((u1 - u0) // bay))
        centres = u0 + (np.arange(n_bays) + 0.5) * (u1 - u0) / n_bays
        for floor in range(upper_floors):
            top = height - GROUND_FLOOR - (floor + 1) * FLOOR_HEIGHT + (FLOOR_HEIGHT - window_h) / 2 - 0.2
            if style == "plaster":  # a string course under each floor's windows
                _rect(albedo, u0, top + window_h + 0.35, u1, top + window_h + 0.5, trim)
            for c in centres:
                x0, x1, y0, y1 = c - window_w / 2, c + window_w / 2, top, top + window_h
                _rect(albedo, x0 - 0.08, y0 - 0.08, x1 + 0.08, y1 + 0.16, frame)
                shade = 0.06 + 0.1 * rng.random()
                _rect(albedo, x0, y0, x1, y1, (shade * 0.8, shade * 0.9, shade * 1.2))
                _rect(albedo, c - 0.03, y0, c + 0.03, y1, frame)  # mullion
                _rect(albedo, x0, y0 + 0.4 * window_h, x1, y0 + 0.4 * window_h + 0.06, frame)  # transom
                _rect(glass, x0, y0, x1, y1, 1.0)
                _rect(window_id, x0, y0, x1, y1, float(rng.uniform(0.01, 1.0)))
        ground_top = height - GROUND_FLOOR
        if face == 0:  # the street front: shops with windows, a door, a sign
            _shop_front(rng, albedo, glass, window_id, u0, u1, ground_top, height)
        elif rng.random() < 0.5:  # a side or back door
            c = rng.uniform(u0 + 1, max(u0 + 1, u1 - 1))
            _rect(albedo, c - 0.5, height - 2.2, c + 0.5, height, (0.2, 0.14, 0.1))
    texture = np.concatenate([albedo.clip(0, 1), glass[..., None], window_id[..., None]], -1)
    return np.round(texture * 255).astype(np.uint8)


def _shop_front(rng, albedo, glass, window_id, u0, u1, top, bottom):
    """Shop windows, a door and a sign along ``[u0, u1]`` of the ground floor (rows ``top .. bottom``)."""
    n_shops = max(1, int((u1 - u0) // 6.0))
    edges = np.linspace(u0, u1, n_shops + 1)
    for a, b in zip(edges[:-1], edges[1:]):
        sign = tuple(float(c) for c in rng.choice([(0.7, 0.08, 0.06), (0.06, 0.25, 0.6), (0.08, 0.4, 0.15),
                                                   (0.85, 0.65, 0.05), (0.1, 0.1, 0.1), (0.9, 0.9, 0.88)]))
        door = rng.uniform(a + 0.6, b - 1.6)
        _rect(albedo, a + 0.3, top + 0.5, b - 0.3, top + 1.2, sign)  # the sign board
        name = SHOP_NAMES[rng.integers(len(SHOP_NAMES))]
        text_colour = (0.95, 0.95, 0.9) if sum(sign) < 1.5 else (0.08, 0.08, 0.08)
        p = PIXELS_PER_METRE
        (w, h), _ = cv2.getTextSize(name, cv2.FONT_HERSHEY_DUPLEX, 1.0, 1)
        scale = min(0.5 * p / h, (b - a - 1.0) * p / w)  # fits the board: 0.5 m high, its width less 0.7 m
        rows = slice(int((top + 0.5) * p), int((top + 1.2) * p))  # cv2.putText draws on 8-bit images only
        ink = np.zeros((rows.stop - rows.start, albedo.shape[1]), np.uint8)
        baseline = (rows.stop - rows.start + int(h * scale)) // 2
        cv2.putText(ink, name, (int((a + 0.65) * p), baseline), cv2.FONT_HERSHEY_DUPLEX, scale, 255, 1, cv2.LINE_AA)
        coverage = (ink / np.float32(255))[..., None]
        albedo[rows] = albedo[rows] * (1 - coverage) + np.float32(text_colour) * coverage
        _rect(albedo, a + 0.3, top + 1.5, b - 0.3, bottom - 0.4, (0.15, 0.15, 0.16))  # window frames
        for x0, x1 in ((a + 0.4, door - 0.1), (door + 1.2, b - 0.4)):
            if x1 - x0 > 0.4:
                _rect(albedo, x0, top + 1.6, x1, bottom - 0.5, (0.05, 0.07, 0.09))
                _rect(glass, x0, top + 1.6, x1, bottom - 0.5, 1.0)
                _rect(window_id, x0, top + 1.6, x1, bottom - 0.5, float(rng.uniform(0.01, 1.0)))
        _rect(albedo, door, top + 1.7, door + 1.1, bottom, (0.22, 0.13, 0.08))  # the door
        _rect(albedo, door + 0.15, top + 1.9, door + 0.95, top + 2.9, (0.05, 0.06, 0.08))


def mipmaps(texture, levels=4):
    """A list of ``levels`` uint8 textures, each half the size of the one before (2x2 box filter)."""
    pyramid = [texture]
    for _ in range(levels - 1):
        h, w = pyramid[-1].shape[:2]
        t = pyramid[-1][:h // 2 * 2, :w // 2 * 2].astype(np.uint16)
        pyramid.append(((t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2] + 2) // 4).astype(np.uint8))
    return pyramid
