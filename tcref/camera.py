# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
r"""The pinhole camera: projection, backprojection, intrinsics per pyramid level.

Conventions:

- Camera frame as in OpenCV: x right, y down, z forward (along the optical axis).
- ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, shape ``(..., 3, 3)``.
- **Pixel centres are at integer coordinates** (OpenCV): the top-left pixel covers
  ``[-0.5, 0.5]²`` and its centre is ``(0, 0)``. Coordinates are ``(x, y)`` =
  (column, row).
- Level ``l`` of the image pyramid halves the image ``l`` times, so
  :math:`f_l = f / 2^l` and :math:`c_l = (c + \tfrac12)/2^l - \tfrac12` (the image's
  edge, at :math:`-\tfrac12`, stays at the edge). Level 0 is the finest.

.. math::
    \pi_K(p) = \begin{bmatrix} f_x\, x/z + c_x \\ f_y\, y/z + c_y \end{bmatrix},
    \qquad \pi_K^{-1}(u, d) = d\, K^{-1} \begin{bmatrix} u \\ 1 \end{bmatrix},
    \qquad J_{\pi_K}(p) = \frac{\partial \pi_K}{\partial p}
        = \begin{bmatrix} f_x/z & 0 & -f_x x/z^2 \\ 0 & f_y/z & -f_y y/z^2 \end{bmatrix},

for :math:`p = (x, y, z)`: the subscript is the camera whose intrinsics :math:`K` they use
(once, inside :math:`\pi_K`), so the warp of the paper reads
:math:`u' = \pi_{K_q}(T_{q,r}\, \pi_{K_r}^{-1}(u, D_r(u)))`.
"""

import math

import torch

from .checks import check_image, check_tensor

# Depths below this (metres) are clamped before dividing, so that a point behind or
# at the camera yields a finite (and invalid, see tcref.warp) projection.
MIN_DEPTH = 1e-6


def check_intrinsics(**intrinsics):
    """Check that each ``K`` ``(..., 3, 3)`` of ``intrinsics`` (by the name of the argument it was, e.g. ``K_r=K_r``) is
    the pinhole matrix of this module, ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, finite, with positive focal lengths. A skew or a last row other than ``[0, 0, 1]`` is not modelled
    by :func:`project` and :func:`backproject`, which read only ``fx, fy, cx, cy`` (nor by the compiled backend):
    ``tcref.align`` calls this on its inputs, so that such a ``K`` is an error there, not silently misread.

    Raises:
        ValueError: naming the argument and what was expected.
    """
    for name, K in intrinsics.items():
        check_tensor(K, name, (3, 3))
        for fx, skew, cx, zero, fy, cy, *last_row in K.detach().reshape(-1, 9).tolist():  # few numbers: Python is fastest
            if not (all(map(math.isfinite, (fx, cx, fy, cy))) and fx > 0 and fy > 0 and skew == zero == 0
                    and last_row == [0, 0, 1]):
                raise ValueError(f"{name}: expected finite pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                                 f"with fx, fy > 0 (no skew), got {[[fx, skew, cx], [zero, fy, cy], last_row]}")


def valid_depth(depth):
    """``depth`` with NaN and infinite pixels set to 0 (invalid, as every depth <= 0 is); itself if all are finite."""
    return depth if torch.isfinite(depth.sum()) else torch.where(torch.isfinite(depth), depth, 0.0)


def _fxfycxcy(K):
    """The four intrinsics of ``K (..., 3, 3)``, each ``(..., 1)`` for broadcasting over N."""
    return K[..., 0, 0, None], K[..., 1, 1, None], K[..., 0, 2, None], K[..., 1, 2, None]


def project(p, K):
    r"""Project camera-frame points to pixels, :math:`u = \pi_K(p)`.

    Args:
        p: ``(..., N, 3)`` points in the camera frame (metres).
        K: ``(..., 3, 3)`` intrinsics (batch shape broadcast with p's).

    Returns:
        ``(..., N, 2)`` pixel coordinates ``(x, y)``. Points with
        :math:`z \le` ``MIN_DEPTH`` are divided by ``MIN_DEPTH``: finite, far away.
    """
    check_tensor(p, "p", (None, 3))
    check_tensor(K, "K", (3, 3))
    fx, fy, cx, cy = _fxfycxcy(K)
    x, y, z = p.unbind(-1)
    z = z.clamp(min=MIN_DEPTH)
    return torch.stack([fx * x / z + cx, fy * y / z + cy], -1)


def J_project(p, K):
    r"""The Jacobian of :func:`project` with respect to the point, :math:`\partial u/\partial p`.

    .. math::
        J = \begin{bmatrix} f_x/z & 0 & -f_x x/z^2 \\ 0 & f_y/z & -f_y y/z^2 \end{bmatrix}

    Args:
        p: ``(..., N, 3)`` points in the camera frame.
        K: ``(..., 3, 3)``.

    Returns:
        ``(..., N, 2, 3)``.
    """
    check_tensor(p, "p", (None, 3))
    check_tensor(K, "K", (3, 3))
    fx, fy, _, _ = _fxfycxcy(K)
    x, y, z = p.unbind(-1)
    z_inv = 1 / z.clamp(min=MIN_DEPTH)
    zero = torch.zeros_like(x)
    row_x = torch.stack([fx * z_inv, zero, -fx * x * z_inv ** 2], -1)
    row_y = torch.stack([zero, fy * z_inv, -fy * y * z_inv ** 2], -1)
    return torch.stack([row_x, row_y], -2)


def pixel_grid(height, width, dtype=torch.float32, device=None):
    """The pixel centres of an image, ``(H*W, 2)`` in ``(x, y)`` order, row-major."""
    y, x = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([x, y], -1).reshape(-1, 2)


def backproject(depth, K):
    r"""Lift every pixel to 3D, :math:`p = \pi_K^{-1}(u, D(u)) = D(u)\, K^{-1} [u; 1]`.

    Args:
        depth: ``(B, 1, H, W)`` depth along the optical axis (metres, 0 = invalid;
            invalid pixels give the camera centre, ``(0, 0, 0)``).
        K: ``(B, 3, 3)``.

    Returns:
        ``(B, H*W, 3)`` points in the camera frame, row-major pixel order.
    """
    check_image(depth, "depth", channels=1)
    check_tensor(K, "K", (3, 3))
    if K.dim() != 3 or K.shape[0] != depth.shape[0]:
        raise ValueError(f"K: expected shape ({depth.shape[0]}, 3, 3) to match depth's batch, "
                         f"got {tuple(K.shape)}")
    B, _, H, W = depth.shape
    fx, fy, cx, cy = _fxfycxcy(K)  # each (B, 1)
    uv = pixel_grid(H, W, depth.dtype, depth.device)  # (H*W, 2)
    d = depth.reshape(B, H * W)  # (B, H*W)
    x = (uv[:, 0] - cx) / fx * d
    y = (uv[:, 1] - cy) / fy * d
    return torch.stack([x, y, d], -1)  # (B, H*W, 3)


def scale_intrinsics(K, level):
    r"""Intrinsics of pyramid level ``level``: :math:`f/2^l`, :math:`(c + \tfrac12)/2^l - \tfrac12`.

    Args:
        K: ``(..., 3, 3)`` intrinsics at level 0.
        level: int >= 0.

    Returns:
        ``(..., 3, 3)``.
    """
    check_tensor(K, "K", (3, 3))
    if not isinstance(level, int) or level < 0:
        raise ValueError(f"level: expected an int >= 0, got {level!r}")
    if level == 0:
        return K.clone()  # exactly: (c + 1/2) - 1/2 may round
    s = 2.0 ** -level
    K_l = K.clone()
    K_l[..., 0, 0] = K[..., 0, 0] * s
    K_l[..., 1, 1] = K[..., 1, 1] * s
    K_l[..., 0, 2] = (K[..., 0, 2] + 0.5) * s - 0.5
    K_l[..., 1, 2] = (K[..., 1, 2] + 0.5) * s - 0.5
    return K_l
