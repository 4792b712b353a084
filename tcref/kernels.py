r"""A level's Gauss-Newton iterations and their backward pass as compiled CPU loops (numba).

``tcref.gauss_newton`` writes a level as tensor operations: a dozen to prepare its system
and some forty per iteration. On a CPU, at 160×96 and below, their cost is memory traffic
and per-operation overhead, not arithmetic. Here the same arithmetic (``tcref.unrolled``'s
module docstring has the equations, forward and backward) runs as loops compiled by numba
(``njit``), one batch element at a time, from the level's inputs to its iterates:

- :func:`_constants`: what does not change with the pose, per reference pixel: the image
  gradient (central differences, one-sided at the border, as ``torch.gradient``), the point
  :math:`P_u`, the pixel Jacobian :math:`J_u` ``(2, 6)`` (``tcref.warp.J_warp``) and the 21
  entries of the symmetric :math:`A_u = J_u^\top G_u J_u`, :math:`G_u = \nabla F_r^\top \nabla F_r`.
- One iteration, as phases over all pixels: :func:`_warp` (the warp and the bilinear
  footprint, :func:`_footprint`, as ``F.grid_sample`` with ``align_corners=True`` and zero
  padding), :func:`_sample` (the residual and its projection on the gradient), :func:`_weigh`
  (the Huber weight and :math:`w_u`), then :math:`H = \sum_u w_u A_u` and
  :math:`g = \sum_u w_u J_u^\top p_u` as three matrix-vector products (:func:`_matvec`).
- :func:`level_forward`: every iteration of a level, each followed by the damped solve,
  the step limit and :math:`T \exp(-\delta)` (``tcref.gauss_newton.update``) on 6×6 and 4×4
  arrays. :func:`level_backward`: the iterations in reverse, each recomputed from its
  recorded pose and then differentiated (the update by its analytic Jacobian, :func:`_update`,
  then :func:`_weigh_backward`, :func:`_sample_backward`, :func:`_warp_backward`), then the
  gradients of the constants (:func:`_constants_backward`).

**Why phases.** A pixel's warp, footprint, samples and weight are a chain of dependent
operations (a division, a floor, indexed loads, a square root): one loop doing all of them
per pixel waits on that chain, and its branches and many stores keep the compiler from
vectorising it. Split into loops that each do one thing over all pixels, without branches
and over planar ``(·, N)`` arrays, the warp and the weights vectorise across pixels and the
samples across channels. Measured on one core, in one run (160×96, 16 channels, a 16/12/8/4-
iteration registration as ``python -m tcref bench`` times it): 67 ms with one fused loop per
pixel, 13 ms with the phases.

**Layouts.** Features are pixel-major, ``(B, H, W, C)`` (a pixel's channels side by side:
what the samples read), the per-pixel constants planar, ``(·, N)``, ``N = H W`` row-major.
Pixels that are not valid (no depth, behind the query camera, outside the query) have
:math:`w_u = 0`: they add nothing to :math:`H, g` and receive no gradient.

**Precision.** The loops over channels (but the Gram matrix :math:`G_u`, summed in float64) and
the matrix-vector products run in the inputs' dtype, as the torch form does; the geometry
(warp, footprint, Jacobians) is computed in float64 and stored in the dtype; :math:`H` and
:math:`g` are rounded to the dtype, and so is each pose, so that the recorded iterates are the
ones the next iteration used. The loops may reorder sums (``FAST``): results move by rounding,
not more (float32 iterates within 6e-7 of the torch form in ``tests/test_align.py``), but their
last digits depend on the CPU's vector width (CI runs the notebooks a second time with the
loops built for a generic x86-64 CPU, ``NUMBA_CPU_NAME=generic``, to show that no stored output
does). The 6×6 solve is Gaussian elimination with partial pivoting, LAPACK's ``getrf``
algorithm.

Equal to the torch form (``tcref.gauss_newton``) and to the straightforward solver of
``tcref.bench`` to rounding (``tests/test_align.py``: every iterate, the gradients,
``gradcheck`` in float64, degenerate inputs). ``tcref.unrolled`` calls them for CPU
tensors; other devices run the torch form. The first call in a process compiles (measured: 25 s for
float32, 17 s for float64; cached in ``tcref/__pycache__`` for the next processes, ~1 s to load).
"""

import math

import numpy as np
import torch
from numba import njit

from tcref.camera import MIN_DEPTH
from tcref.gauss_newton import DAMPING
from tcref.se3 import _SMALL_ANGLE
from tcref.warp import INSIDE_TOLERANCE

# Below this angle (radians) exp(-delta)'s coefficients B, C use their Taylor series (to theta^6), as
# tcref.se3 does in float64, the precision of these loops.
SMALL_ANGLE = _SMALL_ANGLE[torch.float64]
# The floating-point liberties of the pixel loops: sums may be reordered (so that the channel loops
# vectorise), multiplications fused; NaN and infinity keep their meaning (no "nnan", "ninf").
FAST = {"contract", "reassoc", "nsz", "arcp"}
# The 21 entries (i, j), i <= j, of a symmetric 6x6 matrix, row-major: A_u's layout.
UPPER = np.array([(i, j) for i in range(6) for j in range(i, 6)], dtype=np.int64)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _difference(a, b, scale, out):
    """``out = (a - b) * scale`` for 1-d arrays (a plain loop, so that it vectorises)."""
    scale = out.dtype.type(scale)
    for i in range(out.shape[0]):
        out[i] = (a[i] - b[i]) * scale


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _add_scaled(out, a, scale):
    """``out += a * scale`` for 1-d arrays."""
    scale = out.dtype.type(scale)
    for i in range(out.shape[0]):
        out[i] += a[i] * scale


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _matvec(A, x):
    """``A @ x`` ``(M,)`` for ``A`` ``(M, N)``, ``x`` ``(N,)``, summed in ``A``'s dtype. A loop, not BLAS's
    ``gemv``: it runs on the calling thread only, and sums in the same order on every CPU of one vector width."""
    out = np.empty(A.shape[0], A.dtype)
    for m in range(A.shape[0]):
        total = A.dtype.type(0)
        for n in range(A.shape[1]):
            total += A[m, n] * x[n]
        out[m] = total
    return out


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _vecmat(x, A):
    """``x @ A`` ``(N,)`` for ``x`` ``(M,)``, ``A`` ``(M, N)``: the rows of ``A``, scaled and added."""
    out = np.zeros(A.shape[1], A.dtype)
    for m in range(A.shape[0]):
        _add_scaled(out, A[m], x[m])
    return out


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _constants(F, S_r, D_r, K_r, b, gradient, G, P, J, A, S):
    r"""The pose-independent part of a level for batch element ``b``, per reference pixel ``n``.

    Reads ``F`` ``(N, C)`` the features of element ``b`` (``N = H W``, row-major pixels, a pixel's
    channels side by side), ``S_r`` and ``D_r`` ``(B, 1, H, W)``, ``K_r`` ``(B, 3, 3)``; writes
    ``gradient`` ``(2, N, C)`` (x, y: central differences, one-sided at the border, as
    ``torch.gradient``), ``G`` ``(3, N)`` the Gram matrix :math:`\nabla F_r^\top \nabla F_r` (xx, xy,
    yy), ``P`` ``(3, N)`` the point :math:`D(u) K_r^{-1} [u; 1]`, ``J`` ``(2, 6, N)`` the pixel
    Jacobian :math:`J_{\pi}(p) [I \mid -[p]_\times]`, ``A`` ``(21, N)`` the upper triangle of
    :math:`J^\top G J` (``UPPER``), ``S`` ``(N,)`` :math:`S_r(u) [D(u) > 0]`; ``J`` and ``A`` are 0
    without depth. Returns the step metric :math:`\frac{1}{|V|}\sum_{u \in V} J^\top J` ``(6, 6)``
    over the pixels with depth (``tcref.gauss_newton.step_metric``).
    """
    H, W, C = D_r.shape[2], D_r.shape[3], F.shape[1]
    rows, g_x, g_y = F.reshape(H, W * C), gradient[0].reshape(H, W * C), gradient[1].reshape(H, W * C)
    for v in range(H):  # a row of W C numbers at a time
        v0, v1 = max(v - 1, 0), min(v + 1, H - 1)
        _difference(rows[v1], rows[v0], 1.0 / (v1 - v0), g_y[v])
        _difference(rows[v][2 * C:], rows[v][:-2 * C], 0.5, g_x[v][C:-C])
        _difference(rows[v][C:2 * C], rows[v][:C], 1.0, g_x[v][:C])  # one-sided at the left and right border
        _difference(rows[v][-C:], rows[v][-2 * C:-C], 1.0, g_x[v][-C:])
    for n in range(H * W):
        G_xx, G_xy, G_yy = 0.0, 0.0, 0.0
        for c in range(C):
            G_xx += gradient[0, n, c] * gradient[0, n, c]
            G_xy += gradient[0, n, c] * gradient[1, n, c]
            G_yy += gradient[1, n, c] * gradient[1, n, c]
        G[0, n], G[1, n], G[2, n] = G_xx, G_xy, G_yy
    fx, fy, cx, cy = K_r[b, 0, 0], K_r[b, 1, 1], K_r[b, 0, 2], K_r[b, 1, 2]
    count = 0.0
    # the pixel's 2-d views (H, W): loops without branches over them, so that they vectorise
    depth, saliency, x_, y_, z_ = D_r[b, 0], S_r[b, 0], P[0].reshape(H, W), P[1].reshape(H, W), P[2].reshape(H, W)
    S_, J_x, J_y = S.reshape(H, W), J[0].reshape(6, H, W), J[1].reshape(6, H, W)
    for v in range(H):
        for u in range(W):
            d = np.float64(depth[v, u])
            valid = 1.0 if d > 0 else 0.0
            count += valid
            x_[v, u], y_[v, u], z_[v, u] = (u - cx) / fx * d, (v - cy) / fy * d, d
            S_[v, u] = saliency[v, u] * valid
            x, y, z = np.float64(x_[v, u]), np.float64(y_[v, u]), np.float64(z_[v, u])  # as stored
            z_inv = valid / max(z, MIN_DEPTH)
            # J_project (tcref.camera), then row j of -J_p [p]x is p x (row j of J_p)
            a0, a2 = fx * z_inv, -fx * x * z_inv * z_inv
            e1, e2 = fy * z_inv, -fy * y * z_inv * z_inv
            J_x[0, v, u], J_x[1, v, u], J_x[2, v, u] = a0, 0.0, a2
            J_x[3, v, u], J_x[4, v, u], J_x[5, v, u] = y * a2, z * a0 - x * a2, -y * a0
            J_y[0, v, u], J_y[1, v, u], J_y[2, v, u] = 0.0, e1, e2
            J_y[3, v, u], J_y[4, v, u], J_y[5, v, u] = y * e2 - z * e1, -x * e2, x * e1
    metric = np.zeros((6, 6))
    for m in range(21):  # A_ij = J_x,i (G_xx J_x,j + G_xy J_y,j) + J_y,i (G_xy J_x,j + G_yy J_y,j)
        i, j = UPPER[m, 0], UPPER[m, 1]
        total = 0.0
        for n in range(H * W):
            A[m, n] = (J[0, i, n] * (G[0, n] * J[0, j, n] + G[1, n] * J[1, j, n])
                       + J[1, i, n] * (G[1, n] * J[0, j, n] + G[2, n] * J[1, j, n]))
            total += J[0, i, n] * J[0, j, n] + J[1, i, n] * J[1, j, n]
        metric[i, j] = metric[j, i] = total / max(count, 1.0)
    return metric


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _constants_backward(J, gradient, d_A, d_gradient, d_S, D_r, b, d_F, d_S_r):
    r"""The gradients of :func:`_constants`' outputs ``d_A`` ``(21, N)``, ``d_gradient`` ``(2, N, C)``
    and ``d_S``, into ``d_F`` ``(N, C)`` and ``d_S_r[b]`` ``(1, H, W)`` (written). ``d_gradient`` and
    ``d_F`` hold the residuals' part already (the iterations'); this adds the constants' part to them.

    :math:`A = J^\top G J` with :math:`G = [g_x^\top g_x,\ g_x^\top g_y;\ g_x^\top g_y,\ g_y^\top g_y]`
    gives :math:`\bar g_x \mathrel{+}= 2 \bar G_{xx} g_x + \bar G_{xy} g_y` (and y alike); then the
    adjoint of the central differences carries :math:`\bar\nabla F_r` into :math:`\bar F_r`.
    """
    H, W, C = D_r.shape[2], D_r.shape[3], d_F.shape[1]
    for v in range(H):
        for u in range(W):
            d_S_r[b, 0, v, u] = d_S[v * W + u] if D_r[b, 0, v, u] > 0 else 0.0
    d_G = np.zeros((3, H * W))  # xx, xy, yy
    for m in range(21):  # A_ij = J_x,i (G_xx J_x,j + G_xy J_y,j) + J_y,i (G_xy J_x,j + G_yy J_y,j)
        i, j = UPPER[m, 0], UPPER[m, 1]
        for n in range(H * W):
            d_G[0, n] += d_A[m, n] * J[0, i, n] * J[0, j, n]
            d_G[1, n] += d_A[m, n] * (J[0, i, n] * J[1, j, n] + J[1, i, n] * J[0, j, n])
            d_G[2, n] += d_A[m, n] * J[1, i, n] * J[1, j, n]
    for n in range(H * W):
        d_G_xx, d_G_xy, d_G_yy = d_F.dtype.type(2 * d_G[0, n]), d_F.dtype.type(d_G[1, n]), d_F.dtype.type(2 * d_G[2, n])
        for c in range(C):
            gx, gy = gradient[0, n, c], gradient[1, n, c]
            d_gradient[0, n, c] += d_G_xx * gx + d_G_xy * gy
            d_gradient[1, n, c] += d_G_xy * gx + d_G_yy * gy
    rows, d_x, d_y = d_F.reshape(H, W * C), d_gradient[0].reshape(H, W * C), d_gradient[1].reshape(H, W * C)
    for v in range(H):  # the adjoint of _constants' differences, a row at a time
        v0, v1 = max(v - 1, 0), min(v + 1, H - 1)
        _add_scaled(rows[v1], d_y[v], 1.0 / (v1 - v0))
        _add_scaled(rows[v0], d_y[v], -1.0 / (v1 - v0))
        _add_scaled(rows[v][2 * C:], d_x[v][C:-C], 0.5)
        _add_scaled(rows[v][:-2 * C], d_x[v][C:-C], -0.5)
        _add_scaled(rows[v][C:2 * C], d_x[v][:C], 1.0)
        _add_scaled(rows[v][:C], d_x[v][:C], -1.0)
        _add_scaled(rows[v][-C:], d_x[v][-C:], 1.0)
        _add_scaled(rows[v][-2 * C:-C], d_x[v][-C:], -1.0)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _footprint(ix, iy, H_q, W_q):
    r"""The bilinear footprint of the query point ``(ix, iy)`` (pixels), as ``F.grid_sample`` with
    ``align_corners=True`` and zero padding samples it: the column and row weights ``wx0, wx1, wy0,
    wy1`` (0 for a neighbour outside the query), the neighbours' indicators of being inside
    ``in_x0, in_x1, in_y0, in_y1`` (the weights' slopes) and their indices, clamped into the image,
    ``xa, xb, ya, yb``. Finite for any point (clamped first)."""
    ix, iy = min(max(ix, -1.0), W_q + 0.0), min(max(iy, -1.0), H_q + 0.0)
    x0, y0 = math.floor(ix), math.floor(iy)
    tx, ty = ix - x0, iy - y0
    in_x0, in_x1 = 1.0 if (x0 >= 0) & (x0 <= W_q - 1) else 0.0, 1.0 if (x0 >= -1) & (x0 <= W_q - 2) else 0.0
    in_y0, in_y1 = 1.0 if (y0 >= 0) & (y0 <= H_q - 1) else 0.0, 1.0 if (y0 >= -1) & (y0 <= H_q - 2) else 0.0
    xa, xb = min(max(int(x0), 0), W_q - 1), min(max(int(x0) + 1, 0), W_q - 1)
    ya, yb = min(max(int(y0), 0), H_q - 1), min(max(int(y0) + 1, 0), H_q - 1)
    return ((1.0 - tx) * in_x0, tx * in_x1, (1.0 - ty) * in_y0, ty * in_y1, in_x0, in_x1, in_y0, in_y1,
            xa, xb, ya, yb)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _warp(M, P, H_q, W_q, u, z_safe, corner, step, weights, valid):
    r"""Every reference pixel's warp at ``M = K_q T[:3]`` ``(3, 4)``, and its bilinear footprint.

    Per pixel ``n``, written: ``u`` ``(2, N)`` its query pixel :math:`u' = (x, y) / z` of
    :math:`(x, y, z) = M [p; 1]`, ``z_safe`` ``(N,)`` :math:`\max(z, \text{MIN\_DEPTH})`,
    ``valid`` ``(N,)`` 1 or 0 (depth, in front of the query camera, inside the query within
    ``INSIDE_TOLERANCE``: ``tcref.warp``), ``corner`` ``(N,)`` the flat index of the top-left
    neighbour and ``step`` ``(2, N)`` the flat offsets of the right and the lower one (0 where
    clamped to the border), ``weights`` ``(4, N)`` of the neighbours 00, 01, 10, 11
    (:func:`_footprint`). One loop without branches over the pixels, so that it vectorises.
    """
    m00, m01, m02, m03 = M[0, 0], M[0, 1], M[0, 2], M[0, 3]
    m10, m11, m12, m13 = M[1, 0], M[1, 1], M[1, 2], M[1, 3]
    m20, m21, m22, m23 = M[2, 0], M[2, 1], M[2, 2], M[2, 3]
    for n in range(P.shape[1]):
        x = m00 * P[0, n] + m01 * P[1, n] + m02 * P[2, n] + m03
        y = m10 * P[0, n] + m11 * P[1, n] + m12 * P[2, n] + m13
        z = m20 * P[0, n] + m21 * P[1, n] + m22 * P[2, n] + m23
        zs = max(z, MIN_DEPTH)
        ix, iy = x / zs, y / zs
        inside = ((P[2, n] > 0) & (z > MIN_DEPTH) & (-INSIDE_TOLERANCE <= ix) & (ix <= W_q - 1 + INSIDE_TOLERANCE)
                  & (-INSIDE_TOLERANCE <= iy) & (iy <= H_q - 1 + INSIDE_TOLERANCE))
        u[0, n], u[1, n], z_safe[n], valid[n] = ix, iy, zs, 1.0 if inside else 0.0
        wx0, wx1, wy0, wy1, _, _, _, _, xa, xb, ya, yb = _footprint(ix, iy, H_q, W_q)
        weights[0, n], weights[1, n], weights[2, n], weights[3, n] = wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1
        corner[n], step[0, n], step[1, n] = ya * W_q + xa, xb - xa, (yb - ya) * W_q


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _sample(F, gradient, query, saliency, corner, step, weights, valid, squared, projected, S_q, r=None):
    r"""The residual of every valid pixel: the bilinear sample of ``query`` ``(H_q W_q, C)`` and
    ``saliency`` ``(H_q W_q,)`` over :func:`_warp`'s footprint, :math:`r = F_q(u') - F_r(u)`.

    Written per pixel: ``squared`` ``(N,)`` :math:`\lVert r \rVert^2`, ``projected`` ``(2, N)``
    :math:`\nabla F_r^\top r` (x, y), ``S_q`` ``(N,)`` :math:`S_q(u')`, all 0 for an invalid pixel,
    and, if given, ``r`` ``(N, C)``. The channel loops run in the inputs' dtype (as many vector
    lanes as it allows).
    """
    N, C = F.shape[0], F.shape[1]
    for n in range(N):
        squared[n], projected[0, n], projected[1, n], S_q[n] = 0.0, 0.0, 0.0, 0.0
        if valid[n] == 0.0:
            continue
        i00 = corner[n]
        i01, i10 = i00 + step[0, n], i00 + step[1, n]
        i11 = i10 + step[0, n]
        v00, v01, v10, v11 = (F.dtype.type(weights[0, n]), F.dtype.type(weights[1, n]),
                              F.dtype.type(weights[2, n]), F.dtype.type(weights[3, n]))
        s, p_x, p_y = F.dtype.type(0), F.dtype.type(0), F.dtype.type(0)
        for c in range(C):
            r_c = (v00 * query[i00, c] + v01 * query[i01, c]) + (v10 * query[i10, c] + v11 * query[i11, c]) - F[n, c]
            s += r_c * r_c
            p_x += gradient[0, n, c] * r_c
            p_y += gradient[1, n, c] * r_c
            if r is not None:
                r[n, c] = r_c
        squared[n], projected[0, n], projected[1, n] = s, p_x, p_y
        S_q[n] = (v00 * saliency[i00] + v01 * saliency[i01]) + (v10 * saliency[i10] + v11 * saliency[i11])


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _huber_weight(squared, gamma):
    r"""The Huber weight :math:`w_\gamma = \gamma / \max(\lVert r \rVert, \gamma)` of ``tcref.robust``, from
    :math:`\lVert r \rVert^2`."""
    return gamma / math.sqrt(max(squared, gamma * gamma))


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _weigh(S, S_q, squared, projected, gamma, w, weighted):
    r""":math:`w_u = S_r(u)\, S_q(u')\, w_\gamma(r_u)` ``(N,)`` (0 for an invalid pixel, whose ``S_q`` is 0)
    and ``weighted`` ``(2, N)`` :math:`w_u \nabla F_r^\top r_u` (:func:`_huber_weight`)."""
    for n in range(S.shape[0]):
        w[n] = S[n] * S_q[n] * _huber_weight(squared[n], gamma)
        weighted[0, n], weighted[1, n] = w[n] * projected[0, n], w[n] * projected[1, n]


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _weigh_backward(S, S_q, squared, projected, w, gamma, d_w, J_d_g, d_S, d_S_q, d_projected, d_robust):
    r"""The backward pass of :func:`_weigh` and of :math:`H, g`: from ``d_w`` ``(N,)``
    :math:`\langle \bar H, A_u \rangle` and ``J_d_g`` ``(2, N)`` :math:`J_{\text{pixel}}\, \bar g`,
    written: ``d_S_q``, ``d_projected`` ``(2, N)`` and ``d_robust`` ``(N,)``
    :math:`\bar w\, S_r S_q f` (:math:`\partial w_\gamma / \partial r = f\, r`); accumulated: ``d_S``.
    """
    for n in range(S.shape[0]):
        d_weight = d_w[n] + J_d_g[0, n] * projected[0, n] + J_d_g[1, n] * projected[1, n]  # the gradient of w_u
        robust = _huber_weight(squared[n], gamma)
        f = -gamma / (squared[n] * math.sqrt(squared[n])) if squared[n] >= gamma * gamma else 0.0
        d_projected[0, n], d_projected[1, n] = w[n] * J_d_g[0, n], w[n] * J_d_g[1, n]
        d_S[n] += d_weight * S_q[n] * robust
        d_S_q[n] = d_weight * S[n] * robust
        d_robust[n] = d_weight * S[n] * S_q[n] * f


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _sample_backward(gradient, query, saliency, u, H_q, W_q, corner, step, weights, valid, r, d_projected, d_robust,
                     d_S_q, d_F, d_gradient, d_query, d_saliency, d_u):
    r"""The backward pass of :func:`_sample`: per valid pixel, :math:`\bar r = \nabla F_r\, \bar p +
    \bar\rho\, r` (``d_projected`` :math:`\bar p`, ``d_robust`` :math:`\bar\rho`), accumulated into
    ``d_F`` (:math:`-\bar r`), ``d_gradient`` (:math:`\bar p\, r^\top`), ``d_query`` and ``d_saliency``
    (the sample's adjoint: the four neighbours, weighted); written: ``d_u`` ``(2, N)`` the gradient
    of :math:`u'` (the neighbours' values times the weights' slopes, :func:`_footprint`). One simple loop per array
    written, so that each vectorises.
    """
    N, C = d_F.shape[0], d_F.shape[1]
    d_r, real = np.empty(C, d_F.dtype), d_F.dtype.type
    for n in range(N):
        d_u[0, n], d_u[1, n] = 0.0, 0.0
        if valid[n] == 0.0:
            continue
        i00 = corner[n]
        i01, i10 = i00 + step[0, n], i00 + step[1, n]
        i11 = i10 + step[0, n]
        d_p_x, d_p_y, d_rho = real(d_projected[0, n]), real(d_projected[1, n]), real(d_robust[n])
        v00, v01, v10, v11 = real(weights[0, n]), real(weights[1, n]), real(weights[2, n]), real(weights[3, n])
        # the weights' derivatives with respect to u'_x (x..) and u'_y (y..)
        wx0, wx1, wy0, wy1, in_x0, in_x1, in_y0, in_y1, _, _, _, _ = _footprint(u[0, n], u[1, n], H_q, W_q)
        x00, x01, x10, x11 = real(-wy0 * in_x0), real(wy0 * in_x1), real(-wy1 * in_x0), real(wy1 * in_x1)
        y00, y01, y10, y11 = real(-in_y0 * wx0), real(-in_y0 * wx1), real(in_y1 * wx0), real(in_y1 * wx1)
        d_x, d_y = real(0), real(0)
        for c in range(C):
            d_r[c] = gradient[0, n, c] * d_p_x + gradient[1, n, c] * d_p_y + d_rho * r[n, c]
            q00, q01, q10, q11 = query[i00, c], query[i01, c], query[i10, c], query[i11, c]
            d_x += d_r[c] * ((x00 * q00 + x01 * q01) + (x10 * q10 + x11 * q11))
            d_y += d_r[c] * ((y00 * q00 + y01 * q01) + (y10 * q10 + y11 * q11))
        for c in range(C):
            d_gradient[0, n, c] += d_p_x * r[n, c]
            d_gradient[1, n, c] += d_p_y * r[n, c]
        for c in range(C):
            d_F[n, c] -= d_r[c]
        for c in range(C):
            d_query[i00, c] += v00 * d_r[c]
        for c in range(C):
            d_query[i01, c] += v01 * d_r[c]
        for c in range(C):
            d_query[i10, c] += v10 * d_r[c]
        for c in range(C):
            d_query[i11, c] += v11 * d_r[c]
        d = real(d_S_q[n])
        d_saliency[i00] += v00 * d
        d_saliency[i01] += v01 * d
        d_saliency[i10] += v10 * d
        d_saliency[i11] += v11 * d
        q00, q01, q10, q11 = saliency[i00], saliency[i01], saliency[i10], saliency[i11]
        d_u[0, n] = d_x + d * ((x00 * q00 + x01 * q01) + (x10 * q10 + x11 * q11))
        d_u[1, n] = d_y + d * ((y00 * q00 + y01 * q01) + (y10 * q10 + y11 * q11))


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _warp_backward(P, u, z_safe, d_u):
    r"""The gradient of ``M`` ``(3, 4)`` from that of every :math:`u' = (x, y) / z` (``d_u`` ``(2, N)``,
    0 for an invalid pixel), :math:`(x, y, z) = M [p; 1]`."""
    d_M = np.zeros((3, 4))
    for n in range(P.shape[1]):
        d_x, d_y = d_u[0, n] / z_safe[n], d_u[1, n] / z_safe[n]
        d_z = -(d_x * u[0, n] + d_y * u[1, n])
        for j in range(3):
            d_M[0, j] += d_x * P[j, n]
            d_M[1, j] += d_y * P[j, n]
            d_M[2, j] += d_z * P[j, n]
        d_M[0, 3] += d_x
        d_M[1, 3] += d_y
        d_M[2, 3] += d_z
    return d_M


@njit(cache=True, error_model="numpy")
def _pose_matrix(K_q, T, b):
    """``K_q[b] @ T[b, :3]`` ``(3, 4)``, a float64 array (products in the inputs' dtype, summed in float64)."""
    M = np.zeros((3, 4))
    for i in range(3):
        for j in range(4):
            for k in range(3):
                M[i, j] += K_q[b, i, k] * T[b, k, j]
    return M


@njit(cache=True, error_model="numpy")
def _eliminate(A, X):
    """``A^{-1} X`` ``(6, m)`` for ``A`` ``(6, 6)``, ``X`` ``(6, m)`` (float64): Gaussian elimination with
    partial pivoting, each column of ``X`` as LAPACK's ``getrf`` + ``getrs`` would (inputs not changed)."""
    A, X = A.copy(), X.copy()
    for col in range(6):
        pivot = col
        for row in range(col + 1, 6):
            if abs(A[row, col]) > abs(A[pivot, col]):
                pivot = row
        if pivot != col:
            for j in range(6):
                A[col, j], A[pivot, j] = A[pivot, j], A[col, j]
            for j in range(X.shape[1]):
                X[col, j], X[pivot, j] = X[pivot, j], X[col, j]
        for row in range(col + 1, 6):
            factor = A[row, col] / A[col, col]
            for j in range(col, 6):
                A[row, j] -= factor * A[col, j]
            for j in range(X.shape[1]):
                X[row, j] -= factor * X[col, j]
    Y = np.zeros(X.shape)
    for row in range(5, -1, -1):
        for m in range(X.shape[1]):
            total = X[row, m]
            for j in range(row + 1, 6):
                total -= A[row, j] * Y[j, m]
            Y[row, m] = total / A[row, row]
    return Y


@njit(cache=True, error_model="numpy")
def _solve(H, g, with_inverse):
    r"""``tcref.gauss_newton.solve`` of one system ``(6, 6)``, ``(6,)`` (float64): :math:`\delta`, whether
    it is differentiable (a filled system and a finite step; else :math:`\delta = 0` with zero gradient),
    and, if ``with_inverse``, :math:`(H + \lambda I)^{-1}` ``(6, 6)`` (else zeros)."""
    trace = H[0, 0] + H[1, 1] + H[2, 2] + H[3, 3] + H[4, 4] + H[5, 5]
    delta, inverse = np.zeros(6), np.zeros((6, 6))
    if not trace > 0:  # an empty system (or a NaN trace)
        return delta, False, inverse
    A = H.copy()
    for i in range(6):
        A[i, i] += DAMPING / 6 * trace
    X = np.zeros((6, 7 if with_inverse else 1))  # g, then the identity
    X[:, 0] = g
    if with_inverse:
        for i in range(6):
            X[i, 1 + i] = 1.0
    Y = _eliminate(A, X)
    if not np.isfinite(Y[:, 0].sum()):
        return delta, False, inverse
    delta[:] = Y[:, 0]
    if with_inverse:
        inverse[:] = Y[:, 1:]
    return delta, True, inverse


@njit(cache=True, error_model="numpy")
def _exp_coefficients(theta_sq):
    r"""``B, C`` of ``tcref.se3.exp`` (:math:`(1 - \cos\theta)/\theta^2`, :math:`(\theta - \sin\theta)/\theta^3`)
    and their derivatives with respect to :math:`t = \theta^2`. Below ``SMALL_ANGLE`` the values are
    ``tcref.se3``'s series; the derivatives are series (to :math:`t^7`) below 1 rad, where the closed forms
    lose digits to cancellation."""
    if theta_sq < SMALL_ANGLE * SMALL_ANGLE:  # the series of tcref.se3 (theta^0 .. theta^6)
        B = 1 / 2 + theta_sq * (-1 / 24 + theta_sq * (1 / 720 - theta_sq / 40320))
        C = 1 / 6 + theta_sq * (-1 / 120 + theta_sq * (1 / 5040 - theta_sq / 362880))
    else:
        theta = math.sqrt(theta_sq)
        half_sin = math.sin(theta / 2)
        B = 2 * half_sin * half_sin / theta_sq
        C = (theta - math.sin(theta)) / (theta_sq * theta)
    if theta_sq < 1.0:  # dB/dt = sum_k>=1 (-1)^k k t^(k-1) / (2k+2)!, dC/dt the same with (2k+3)!
        d_B, d_C = 0.0, 0.0
        for k in range(8, 0, -1):
            d_B = d_B * theta_sq + (-1) ** k * k / math.gamma(2 * k + 3)
            d_C = d_C * theta_sq + (-1) ** k * k / math.gamma(2 * k + 4)
    else:
        theta = math.sqrt(theta_sq)
        sin, one_minus_cos = math.sin(theta), 1 - math.cos(theta)
        d_B = (theta * sin - 2 * one_minus_cos) / (2 * theta_sq * theta_sq)
        d_C = (theta * one_minus_cos - 3 * (theta - sin)) / (2 * theta_sq * theta_sq * theta)
    return B, C, d_B, d_C


@njit(cache=True, error_model="numpy")
def _hat(xi):
    r""":math:`\xi^\wedge` ``(4, 4)`` of a twist ``(v, w)`` ``(6,)``."""
    X = np.zeros((4, 4))
    X[0, 1], X[0, 2], X[1, 2] = -xi[5], xi[4], -xi[3]
    X[1, 0], X[2, 0], X[2, 1] = xi[5], -xi[4], xi[3]
    X[0, 3], X[1, 3], X[2, 3] = xi[0], xi[1], xi[2]
    return X


@njit(cache=True, error_model="numpy")
def _limited_step(H, g, metric, max_step, with_jacobian):
    r""":math:`\delta` = ``limit_step(solve(H, g))`` (float64, ``metric`` ``(6, 6)``) and, if
    ``with_jacobian``, :math:`\partial\delta / \partial (H, g)` ``(6, 42)`` (the 36 entries of H
    row-major, then g): with :math:`A = H + \lambda I`, :math:`\lambda = \epsilon\,\mathrm{tr}(H)/6`,
    :math:`\partial\delta_0/\partial g = A^{-1}` and :math:`\partial\delta_0/\partial H_{ij} =
    -A^{-1}_{:i}\,\delta_{0,j} - [i = j]\,(\epsilon/6)\,A^{-1}\delta_0`; then the trust region's
    :math:`\delta = s\,\delta_0`, :math:`s = (\max(1, \delta_0^\top M \delta_0 / d^2))^{-1/2}`."""
    delta, differentiable, inverse = _solve(H, g, with_jacobian)
    squared = 0.0
    for i in range(6):
        for j in range(6):
            squared += delta[i] * metric[i, j] * delta[j]
    ratio = squared / (max_step * max_step)
    scale = 1 / math.sqrt(max(ratio, 1.0))
    jacobian = np.zeros((6, 42))
    if with_jacobian and differentiable:
        d_delta = scale * np.eye(6)  # d delta / d delta_0
        if ratio >= 1.0:  # the clamp passes its gradient at equality, as torch's
            d_scale = -0.5 * ratio ** -1.5 / (max_step * max_step) * ((metric + metric.T) @ delta)  # (6,)
            for i in range(6):
                for j in range(6):
                    d_delta[i, j] += delta[i] * d_scale[j]
        d_g = d_delta @ inverse  # (6, 6)
        damped = DAMPING / 6 * (d_g @ delta)  # (6,)
        for i in range(6):
            for j in range(6):
                jacobian[:, 6 * i + j] = -d_g[:, i] * delta[j]
            jacobian[:, 7 * i] -= damped
        jacobian[:, 36:] = d_g
    return delta * scale, jacobian


@njit(cache=True, error_model="numpy")
def _update(T, H, g, metric, max_step, T_next, jacobian=None):
    r"""``tcref.gauss_newton.update`` of one pose: ``T_next = T exp(-limit(solve(H, g)))`` (``T``
    ``(4, 4)``, ``metric`` ``(6, 6)``). If ``jacobian`` ``(16, 58)`` is given, it is written: the
    derivatives of the 16 entries of ``T_next`` (row-major) with respect to those of ``T``, ``H``
    and ``g``, analytically: :math:`\partial T_{\text{next}} / \partial \xi_a = T\, \partial
    \exp(X) / \partial \xi_a` with :math:`\exp(X) = I + X + B X^2 + C X^3` (``tcref.se3.exp``),
    :math:`\partial X / \partial \xi_a = G_a` the generators, and :math:`B, C` functions of
    :math:`\theta^2`."""
    delta, d_delta = _limited_step(H, g, metric, max_step, jacobian is not None)
    xi = -delta
    theta_sq = xi[3] * xi[3] + xi[4] * xi[4] + xi[5] * xi[5]
    B, C, d_B, d_C = _exp_coefficients(theta_sq)
    X = _hat(xi)
    X2 = X @ X
    X3 = X2 @ X
    E = np.eye(4) + X + B * X2 + C * X3  # exp(X) = I + X + B X^2 + C X^3 (tcref.se3.exp)
    for i in range(4):
        for j in range(4):
            total = 0.0
            for k in range(4):
                total += T[i, k] * E[k, j]
            T_next[i, j] = total
    if jacobian is None:
        return
    jacobian[:] = 0.0
    for i in range(4):  # d T_next[i, j] / d T[i, k] = E[k, j]
        for j in range(4):
            for k in range(4):
                jacobian[4 * i + j, 4 * i + k] = E[k, j]
    T64 = np.empty((4, 4))
    T64[:] = T
    d_T_d_xi = np.zeros((16, 6))
    unit = np.zeros(6)
    for a in range(6):
        unit[:] = 0.0
        unit[a] = 1.0
        G = _hat(unit)
        d_E = G + B * (G @ X + X @ G) + C * (G @ X2 + X @ G @ X + X2 @ G)
        if a >= 3:  # d theta^2 / d xi_a = 2 xi_a
            d_E += 2 * xi[a] * (d_B * X2 + d_C * X3)
        d_E = T64 @ d_E
        for i in range(4):
            for j in range(4):
                d_T_d_xi[4 * i + j, a] = d_E[i, j]
    jacobian[:, 16:] = -(d_T_d_xi @ d_delta)  # xi = -delta
@njit(cache=True, error_model="numpy")
def _arrays(N, C, dtype):
    """The per-pixel arrays of one batch element: the constants of :func:`_constants` (gradient, G, P, J,
    A, S) in the inputs' dtype, then those of one iteration."""
    constants = (np.empty((2, N, C), dtype), np.empty((3, N), dtype), np.empty((3, N), dtype),
                 np.empty((2, 6, N), dtype), np.empty((21, N), dtype), np.empty(N, dtype))
    # u, z_safe, corner, step, weights, valid (_warp); squared, projected, S_q (_sample); w, weighted (_weigh)
    iteration = (np.empty((2, N)), np.empty(N), np.empty(N, np.int64), np.empty((2, N), np.int64), np.empty((4, N)),
                 np.empty(N), np.empty(N, dtype), np.empty((2, N), dtype), np.empty(N, dtype), np.empty(N, dtype),
                 np.empty((2, N), dtype))
    return constants, iteration


@njit(cache=True, error_model="numpy")
def level_forward(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init, max_step, gamma, iterates, Hs, gs, metrics):
    r"""``iterations = len(iterates)`` Gauss-Newton steps of one level, from ``T_init``.

    Args (numpy views of contiguous tensors, one dtype):
        F_r ``(B, H, W, C)`` (a pixel's channels side by side), S_r and D_r ``(B, 1, H, W)``,
            K_r ``(B, 3, 3)``: the reference.
        F_q ``(B, H_q, W_q, C)``, S_q ``(B, 1, H_q, W_q)``, K_q ``(B, 3, 3)``: the query.
        T_init: ``(B, 4, 4)``; max_step (pixels), gamma: floats.
        iterates ``(K, B, 4, 4)``, Hs ``(K, B, 6, 6)``, gs ``(K, B, 6)``, metrics ``(B, 6, 6)``:
            written, the k-th iterate, the system :math:`H_k, g_k` solved to reach it, and
            the step metric of ``tcref.gauss_newton.limit_step``.
    """
    K, B = iterates.shape[0], iterates.shape[1]
    H, W, C, H_q, W_q = F_r.shape[1], F_r.shape[2], F_r.shape[3], F_q.shape[1], F_q.shape[2]
    (gradient, G, P, J, A, S), (u, z_safe, corner, step, weights, valid, squared, projected, S_q_u, w,
                                weighted) = _arrays(H * W, C, F_r.dtype)
    for b in range(B):
        F, query, saliency = F_r[b].reshape(H * W, C), F_q[b].reshape(H_q * W_q, C), S_q[b, 0].reshape(H_q * W_q)
        metrics[b] = _constants(F, S_r, D_r, K_r, b, gradient, G, P, J, A, S)
        metric = metrics[b].astype(np.float64)  # as stored, as the backward reads it
        for k in range(K):
            T = T_init if k == 0 else iterates[k - 1]
            _warp(_pose_matrix(K_q, T, b), P, H_q, W_q, u, z_safe, corner, step, weights, valid)
            _sample(F, gradient, query, saliency, corner, step, weights, valid, squared, projected, S_q_u)
            _weigh(S, S_q_u, squared, projected, gamma, w, weighted)
            # H = sum_u w_u A_u and g = sum_u J_pixel^T (w_u gradient^T r_u): three matrix-vector products
            H_k = _matvec(A, w)
            for m in range(21):
                Hs[k, b, UPPER[m, 0], UPPER[m, 1]] = H_k[m]
                Hs[k, b, UPPER[m, 1], UPPER[m, 0]] = H_k[m]
            gs[k, b] = _matvec(J[0], weighted[0]) + _matvec(J[1], weighted[1])
            _update(T[b], Hs[k, b].astype(np.float64), gs[k, b].astype(np.float64), metric, max_step, iterates[k, b])


@njit(cache=True, error_model="numpy")
def level_backward(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init, max_step, gamma, iterates, Hs, gs, metrics,
                   d_iterates, d_T, d_F_r, d_S_r, d_F_q, d_S_q):
    r"""The backward pass of :func:`level_forward` (``tcref.unrolled``'s equations), in reverse.

    Args:
        F_r ... metrics: as :func:`level_forward`, with its outputs ``iterates`` ... ``metrics``.
        d_iterates: ``(K, B, 4, 4)`` the loss's gradient of every iterate.
        d_T ``(B, 4, 4)``: zero-filled; written, the gradient of ``T_init``.
        d_F_r, d_S_r, d_F_q, d_S_q: shaped as their inputs (``d_F_r``, ``d_F_q`` pixel-major); written.
    """
    K, B = iterates.shape[0], iterates.shape[1]
    H, W, C, H_q, W_q = F_r.shape[1], F_r.shape[2], F_r.shape[3], F_q.shape[1], F_q.shape[2]
    N, dtype = H * W, F_r.dtype
    (gradient, G, P, J, A, S), (u, z_safe, corner, step, weights, valid, squared, projected, S_q_u, w,
                                weighted) = _arrays(N, C, dtype)
    r, d_gradient, d_S = np.empty((N, C), dtype), np.empty((2, N, C), dtype), np.empty(N, dtype)
    d_S_q_u, d_robust, d_projected, d_u = np.empty(N), np.empty(N), np.empty((2, N)), np.empty((2, N))
    J_d_g, w_k = np.empty((2, N), dtype), np.empty((K, N), dtype)  # w_k, d_H_k: every iteration's w_u and d_H
    d_H_k, d_g, d_inputs, d_A = np.empty((K, 21), dtype), np.empty(6, dtype), np.empty(58), np.empty((21, N), dtype)
    jacobian, T_next = np.empty((16, 58)), np.empty((4, 4))  # of an update with respect to T_k, H_k, g_k
    for b in range(B):
        F, query, saliency = F_r[b].reshape(N, C), F_q[b].reshape(H_q * W_q, C), S_q[b, 0].reshape(H_q * W_q)
        d_F, d_query = d_F_r[b].reshape(N, C), d_F_q[b].reshape(H_q * W_q, C)
        d_saliency = d_S_q[b, 0].reshape(H_q * W_q)
        _constants(F, S_r, D_r, K_r, b, gradient, G, P, J, A, S)
        metric = metrics[b].astype(np.float64)
        d_F[:], d_gradient[:], d_S[:], d_query[:], d_saliency[:] = 0.0, 0.0, 0.0, 0.0, 0.0
        for k in range(K - 1, -1, -1):
            T = T_init if k == 0 else iterates[k - 1]
            # (d_iterate_k + d_T) @ jacobian_k: the gradients of T_k, H_k and g_k.
            _update(T[b], Hs[k, b].astype(np.float64), gs[k, b].astype(np.float64), metric, max_step, T_next, jacobian)
            d_inputs[:] = 0.0
            for i in range(16):
                d_out = d_iterates[k, b, i // 4, i % 4] + d_T[b, i // 4, i % 4]
                for j in range(58):
                    d_inputs[j] += d_out * jacobian[i, j]
            for i in range(16):
                d_T[b, i // 4, i % 4] = d_inputs[i]
            for m in range(21):  # H is symmetric: an entry of A_u feeds (i, j) and (j, i)
                i, j = UPPER[m, 0], UPPER[m, 1]
                d_H_k[k, m] = d_inputs[16 + 6 * i + j] + (d_inputs[16 + 6 * j + i] if i != j else 0.0)
            d_g[:] = d_inputs[52:58]
            # the forward pass of iteration k again, then its chain rule
            M = _pose_matrix(K_q, T, b)
            _warp(M, P, H_q, W_q, u, z_safe, corner, step, weights, valid)
            _sample(F, gradient, query, saliency, corner, step, weights, valid, squared, projected, S_q_u, r)
            _weigh(S, S_q_u, squared, projected, gamma, w, weighted)
            w_k[k] = w
            J_d_g[0], J_d_g[1] = _vecmat(d_g, J[0]), _vecmat(d_g, J[1])
            _weigh_backward(S, S_q_u, squared, projected, w, gamma, _vecmat(d_H_k[k], A), J_d_g, d_S, d_S_q_u,
                            d_projected, d_robust)
            _sample_backward(gradient, query, saliency, u, H_q, W_q, corner, step, weights, valid, r, d_projected,
                             d_robust, d_S_q_u, d_F, d_gradient, d_query, d_saliency, d_u)
            d_M = _warp_backward(P, u, z_safe, d_u)
            for i in range(3):  # M = K_q T[:3]
                for j in range(4):
                    for m in range(3):
                        d_T[b, i, j] += K_q[b, m, i] * d_M[m, j]
        # d A_u = sum_k w_u,k d_H_k, then the constants' chain rule
        d_H_T = np.ascontiguousarray(d_H_k.T)  # (21, K)
        for m in range(21):
            d_A[m] = _vecmat(d_H_T[m], w_k)
        _constants_backward(J, gradient, d_A, d_gradient, d_S, D_r, b, d_F, d_S_r)
