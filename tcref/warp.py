# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
r"""Warping reference pixels into the query image, and bilinear sampling.

Every reference pixel :math:`u` with depth :math:`D_r(u)` lands in the query at

.. math::
    u' = \pi_{K_q}\big(T_{q,r}\, \pi_{K_r}^{-1}(u, D_r(u))\big),

the map of Eq. (photometric-error) of the paper. Pixel coordinates follow
``tcref.camera`` (pixel centres at integers, ``(x, y)`` order). A warped pixel is
**valid** when its reference depth is positive, the point lies in front of the query
camera, and it lands inside the query image, :math:`0 \le x' \le W_q-1`,
:math:`0 \le y' \le H_q-1`, where all four bilinear neighbours exist (the query may have
another size than the reference).
"""

import torch
import torch.nn.functional as F

from . import camera, se3
from .checks import check_batch, check_image, check_tensor

# Pixels this close outside the image (in pixels) still count as inside, so that the
# border pixels of an identity warp do not flicker invalid with floating-point rounding.
INSIDE_TOLERANCE = 1e-4


def warp_coords(depth_r, K_r, K_q, T_q_r, query_size=None):
    r"""Where each reference pixel lands in the query: :math:`u' = \pi_{K_q}(T_{q,r} \pi_{K_r}^{-1}(u, D_r(u)))`.

    Args:
        depth_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid).
        K_r: ``(B, 3, 3)`` reference intrinsics.
        K_q: ``(B, 3, 3)`` query intrinsics.
        T_q_r: ``(B, 4, 4)`` pose mapping reference-frame points to the query frame.
        query_size: ``(H_q, W_q)`` of the query image; ``None`` for the reference's ``(H, W)``.

    Returns:
        uv: ``(B, H, W, 2)`` query pixel coordinates ``(x, y)`` of every reference pixel.
        valid: ``(B, 1, H, W)`` bool, see the module docstring.
    """
    check_image(depth_r, "depth_r", channels=1)
    for name, x, shape in (("K_r", K_r, (3, 3)), ("K_q", K_q, (3, 3)), ("T_q_r", T_q_r, (4, 4))):
        check_tensor(x, name, shape)
        if x.dim() != 3:
            raise ValueError(f"{name}: expected shape (B, {shape[0]}, {shape[1]}), got {tuple(x.shape)}")
        check_batch("depth_r", depth_r, name, x)
    B, _, H, W = depth_r.shape
    H_q, W_q = (H, W) if query_size is None else query_size
    p_r = camera.backproject(depth_r, K_r)  # (B, H*W, 3)
    p_q = se3.act(T_q_r, p_r)  # (B, H*W, 3)
    uv = camera.project(p_q, K_q)  # (B, H*W, 2)
    x, y, e = uv[..., 0], uv[..., 1], INSIDE_TOLERANCE
    inside = (x >= -e) & (x <= W_q - 1 + e) & (y >= -e) & (y <= H_q - 1 + e)
    valid = (depth_r.reshape(B, -1) > 0) & torch.isfinite(depth_r.reshape(B, -1)) & (p_q[..., 2] > camera.MIN_DEPTH) & inside  # (B, H*W)
    return uv.reshape(B, H, W, 2), valid.reshape(B, 1, H, W)


def sample(image, uv):
    r"""Bilinear interpolation of ``image`` at pixel coordinates ``uv``.

    Built on :func:`torch.nn.functional.grid_sample` with ``align_corners=True``, which
    maps the normalised coordinate -1 to the centre of the first pixel, so pixel
    ``x`` becomes :math:`2x/(W-1) - 1`. Samples outside the image read zeros
    (``padding_mode="zeros"``); :func:`warp_coords` marks them invalid.

    Args:
        image: ``(B, C, H, W)``.
        uv: ``(B, H', W', 2)`` pixel coordinates ``(x, y)`` in ``image``.

    Returns:
        ``(B, C, H', W')``, differentiable with respect to ``image`` and ``uv``.
    """
    check_image(image, "image")
    check_tensor(uv, "uv", (2,))
    if uv.dim() != 4:
        raise ValueError(f"uv: expected shape (B, H', W', 2), got {tuple(uv.shape)}")
    check_batch("image", image, "uv", uv)
    H, W = image.shape[-2:]
    scale = uv.new_tensor([2 / max(W - 1, 1), 2 / max(H - 1, 1)])
    grid = uv * scale - 1  # (B, H', W', 2) in [-1, 1]
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def J_warp(p, K):
    r"""The Jacobian of a pixel with respect to a twist applied to its point.

    For :math:`u(\delta) = \pi_K(\exp(\delta)\, p)`, with
    :math:`\exp(\delta) p \approx p + \rho + \omega \times p` for
    :math:`\delta = (\rho, \omega)`:

    .. math::
        \frac{\partial u}{\partial \delta}\Big|_{\delta = 0}
            = J_{\pi_K}(p) \begin{bmatrix} I_3 & -[p]_\times \end{bmatrix}.

    Inverse-compositional alignment (``tcref.align``) evaluates it once, at the
    reference points.

    Args:
        p: ``(..., N, 3)`` points in the camera frame.
        K: ``(..., 3, 3)`` intrinsics.

    Returns:
        ``(..., N, 2, 6)``.
    """
    J_p = camera.J_project(p, K)  # (..., N, 2, 3)
    # Row j of -J_p [p]x is p x (row j of J_p): cheaper than multiplying by [I | -[p]x].
    J_rotation = torch.linalg.cross(p[..., None, :].expand_as(J_p), J_p, dim=-1)  # (..., N, 2, 3)
    return torch.cat([J_p, J_rotation], -1)
