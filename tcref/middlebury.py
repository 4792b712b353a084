r"""Real images: a rectified stereo pair with ground-truth disparity, as an RGB-D relocalization pair.

A rectified stereo pair is a relocalization pair whose answer is known exactly: the reference is the
left image with the depth of its ground-truth disparity, the query the right image, and the right
camera sits one baseline :math:`B` to the right of the left one with the same orientation, so

.. math::
    Z = \frac{f B}{d + d_\mathrm{offs}}, \qquad T_{q,r} = \begin{bmatrix} I & (-B, 0, 0)^\top \\ 0 & 1
    \end{bmatrix}, \qquad d_\mathrm{offs} = c_{x,1} - c_{x,0},

for a left pixel of disparity :math:`d` (its match is :math:`d` pixels to the left in the right image)
and :math:`c_{x,0}, c_{x,1}` the two cameras' principal points (Middlebury 2014's ``doffs``).

Two sources:

- :func:`read_middlebury`: a folder in the layout of the Middlebury 2014 stereo benchmark, ``im0.png``,
  ``im1.png``, ``disp0.pfm`` (little- or big-endian PFM, ``inf`` = unknown) and ``calib.txt``
  (``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``cam1=...``, ``doffs``, ``baseline`` in mm, ``width``, ``height``, ...);
- :func:`skimage_motorcycle`: the Middlebury 2014 *Motorcycle* pair as scikit-image ships it
  (``skimage.data.stereo_motorcycle``, 741×500, downsampled 4× by them, with the calibration of its
  docstring), the real pair of the tests, notebook 11 and ``python -m tcref real-bench``.

:func:`real_pairs` cuts the pairs of the real-image benchmark out of one stereo pair: the whole image
at 1/1, 1/2 and 1/4 of its size, and crops of 320×192 and 160×96 (the training sizes of the bundled
networks) at 1/1, 1/2 and 1/4, each as tcref's tensors (``tcref.camera`` conventions).
"""

import re
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch

from tcref.cascade import resize_depth, resize_image, resize_intrinsics
from tcref.files import read_rgb

# scikit-image's docstring of stereo_motorcycle: the calibration of its 4x-downsampled Middlebury 2014 pair
MOTORCYCLE = dict(f=994.978, cx=311.193, cy=254.877, doffs=31.086, baseline_mm=193.001)


class StereoPair(NamedTuple):
    left: np.ndarray  # (H, W, 3) uint8 RGB, the reference
    right: np.ndarray  # (H, W, 3) uint8 RGB, the query
    disparity: np.ndarray  # (H, W) float32 pixels of the left image; NaN, inf or <= 0 = unknown
    K_left: np.ndarray  # (3, 3) float64
    K_right: np.ndarray  # (3, 3) float64, K_left with c_x shifted by doffs
    baseline_m: float  # metres


def _intrinsics(f, cx, cy):
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def read_calib(path):
    """Middlebury 2014's ``calib.txt``: ``{"cam0": (3, 3), "cam1": (3, 3), "doffs": float, "baseline": float mm,
    ...}`` (every ``key=value`` line; matrices as ``[a b c; d e f; g h i]``).

    Raises:
        FileNotFoundError: no such file. ValueError: naming the file and line, for a malformed or missing entry.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (Middlebury's calib.txt: cam0, cam1, doffs, baseline)")
    calib = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        try:
            if not sep:
                raise ValueError
            if value.strip().startswith("["):
                rows = [[float(x) for x in row.split()] for row in value.strip(" []").split(";")]
                calib[key.strip()] = np.array(rows, dtype=np.float64).reshape(3, 3)
            else:
                calib[key.strip()] = float(value)
        except ValueError:
            raise ValueError(f"{path}, line {number}: expected key=number or key=[a b c; d e f; g h i], "
                             f"got {line!r}") from None
    missing = [key for key in ("cam0", "cam1", "doffs", "baseline") if key not in calib]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)} (expected Middlebury 2014's calib.txt)")
    return calib


def read_pfm(path):
    """A PFM image (``Pf`` one channel, ``PF`` three) as a float32 array, top row first; ``inf`` kept.

    Raises:
        FileNotFoundError: no such file. ValueError: naming the file, when it is not a complete PFM.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (a PFM disparity map)")
    data = path.read_bytes()
    header = re.match(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+(-?[\d.eE+-]+)\s", data)
    if header is None:
        raise ValueError(f"{path}: not a PFM file (expected a 'Pf' or 'PF' header, width, height, scale)")
    channels, width, height, scale = 3 if header[1] == b"PF" else 1, int(header[2]), int(header[3]), float(header[4])
    count = width * height * channels
    body = data[header.end():]
    if len(body) < 4 * count:
        raise ValueError(f"{path}: truncated PFM ({len(body)} bytes of pixels, expected {4 * count})")
    image = np.frombuffer(body, dtype="<f4" if scale < 0 else ">f4", count=count)
    image = image.reshape(height, width, channels)[::-1]  # PFM stores the bottom row first
    return np.ascontiguousarray(image[..., 0] if channels == 1 else image, dtype=np.float32)


def read_middlebury(folder):
    """A Middlebury 2014 scene folder (``im0.png``, ``im1.png``, ``disp0.pfm``, ``calib.txt``) as a :class:`StereoPair`.

    Raises:
        FileNotFoundError: a file is missing. ValueError: naming the file, when it cannot be read or its size
        differs from the left image's.
    """
    folder = Path(folder)
    calib = read_calib(folder / "calib.txt")
    left, right = read_rgb(folder / "im0.png", "Middlebury"), read_rgb(folder / "im1.png", "Middlebury")
    disparity = read_pfm(folder / "disp0.pfm")
    for name, image in (("im1.png", right), ("disp0.pfm", disparity)):
        if image.shape[:2] != left.shape[:2]:
            raise ValueError(f"{folder / name}: size {image.shape[1]}x{image.shape[0]}, expected im0.png's "
                             f"{left.shape[1]}x{left.shape[0]}")
    return StereoPair(left, right, disparity, calib["cam0"], calib["cam1"], calib["baseline"] / 1000.0)


def skimage_motorcycle():
    """The Middlebury 2014 *Motorcycle* pair as scikit-image ships it (741×500), with its docstring's calibration."""
    try:
        from skimage.data import stereo_motorcycle  # an optional dependency: tcref's extra [real]
    except ImportError:
        raise ValueError("the Motorcycle pair comes with scikit-image, which is not installed: pip install "
                         "scikit-image (pip install -e .[real]), or give a Middlebury folder") from None

    left, right, disparity = stereo_motorcycle()
    c = MOTORCYCLE
    return StereoPair(left, right, disparity.astype(np.float32), _intrinsics(c["f"], c["cx"], c["cy"]),
                      _intrinsics(c["f"], c["cx"] + c["doffs"], c["cy"]), c["baseline_mm"] / 1000.0)


def depth_from_disparity(stereo):
    r"""The left image's depth :math:`Z = f B / (d + d_\mathrm{offs})` ``(H, W)`` float32 metres, 0 where unknown."""
    d = stereo.disparity.astype(np.float64)
    doffs = stereo.K_right[0, 2] - stereo.K_left[0, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = stereo.K_left[0, 0] * stereo.baseline_m / (d + doffs)
    return np.where(np.isfinite(depth) & (d > 0) & (depth > 0), depth, 0.0).astype(np.float32)


def save_rgbd(stereo, folder):
    """Write the pair as ``python -m tcref register`` reads it: ``left.png``, ``right.png`` (8-bit RGB) and
    ``depth.png`` (the left image's depth, 16-bit millimetres, 0 = unknown) in ``folder``; returns the ``--K``
    and ``--K-query`` arguments ``"fx,fy,cx,cy"`` of the two cameras."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, rgb in (("left.png", stereo.left), ("right.png", stereo.right)):
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    millimetres = np.clip(np.rint(depth_from_disparity(stereo) * 1000), 0, 65535).astype(np.uint16)
    cv2.imwrite(str(folder / "depth.png"), millimetres)
    return tuple(",".join(f"{x:g}" for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])) for K in (stereo.K_left, stereo.K_right))


def true_pose(stereo):
    """``T_q_r`` ``(4, 4)`` float64 of the right camera (query) from the left (reference): ``(-B, 0, 0)``."""
    T = np.eye(4)
    T[0, 3] = -stereo.baseline_m
    return T


def as_tensors(stereo):
    """The pair as tcref's tensors: ``rgb_r`` ``(1, 3, H, W)`` in [0, 1], ``depth_r`` ``(1, 1, H, W)``, ``K_r``
    ``(1, 3, 3)``, ``rgb_q``, ``K_q``, ``T_q_r`` ``(1, 4, 4)`` float64."""
    image = lambda rgb: torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255  # noqa: E731
    return {"rgb_r": image(stereo.left), "depth_r": torch.from_numpy(depth_from_disparity(stereo))[None, None],
            "K_r": torch.from_numpy(stereo.K_left)[None].float(), "rgb_q": image(stereo.right),
            "K_q": torch.from_numpy(stereo.K_right)[None].float(), "T_q_r": torch.from_numpy(true_pose(stereo))[None]}


def scaled(pair, scale):
    """A pair of :func:`as_tensors` resized by ``scale`` (both images; depth by its valid mean; ``K`` to match)."""
    if scale == 1:
        return dict(pair)
    H, W = pair["rgb_r"].shape[-2:]
    size = (round(H * scale), round(W * scale))
    sx, sy = size[1] / W, size[0] / H
    return {**pair, "rgb_r": resize_image(pair["rgb_r"], size), "rgb_q": resize_image(pair["rgb_q"], size),
            "depth_r": resize_depth(pair["depth_r"], size), "K_r": resize_intrinsics(pair["K_r"], sx, sy),
            "K_q": resize_intrinsics(pair["K_q"], sx, sy)}


def cropped(pair, top, left, height, width):
    """The same window ``[top, top + height) × [left, left + width)`` of both images of a pair (``K``'s principal
    points shifted by the window's corner)."""
    window = (..., slice(top, top + height), slice(left, left + width))
    shift = torch.tensor([[0.0, 0.0, left], [0.0, 0.0, top], [0.0, 0.0, 0.0]])
    return {**pair, "rgb_r": pair["rgb_r"][window], "rgb_q": pair["rgb_q"][window],
            "depth_r": pair["depth_r"][window], "K_r": pair["K_r"] - shift, "K_q": pair["K_q"] - shift}


CROP_CORNERS = ((0.5, 0.5), (0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0))  # (down, across): the centre, 4 corners
CROPS = (((192, 320), 1), ((192, 320), 0.5), ((96, 160), 0.5), ((96, 160), 0.25))  # ((H, W), scale) of the crops


def real_pairs(stereo):
    """The pairs of the real-image benchmark cut from ``stereo``: ``[(name, pair)]``, ``pair`` as :func:`as_tensors`.

    The whole image at 1/1, 1/2 and 1/4 (``whole@1``, ...), then for each ``CROPS`` entry (320×192 at 1/1 and
    1/2, 160×96 at 1/2 and 1/4) the 5 windows of ``CROP_CORNERS`` (``320x192@0.5/centre``, ...): 23 pairs.
    """
    full = as_tensors(stereo)
    pairs = [(f"whole@{scale:g}", scaled(full, scale)) for scale in (1, 0.5, 0.25)]
    names = ("centre", "top-left", "top-right", "bottom-left", "bottom-right")
    for (height, width), scale in CROPS:
        image = scaled(full, scale)
        H, W = image["rgb_r"].shape[-2:]
        if height > H or width > W:
            raise ValueError(f"stereo: a {width}x{height} crop does not fit the image at {scale:g} ({W}x{H})")
        for name, (fy, fx) in zip(names, CROP_CORNERS):
            top, left = round(fy * (H - height)), round(fx * (W - width))
            pairs.append((f"{width}x{height}@{scale:g}/{name}", cropped(image, top, left, height, width)))
    return pairs
