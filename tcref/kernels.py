r"""A level's Gauss-Newton iterations and their backward pass as compiled CPU loops (numba).

``tcref.gauss_newton`` writes a level as tensor operations: a dozen to prepare its system
and some forty per iteration. On a CPU, at 160×96 and below, their cost is memory traffic
and per-operation overhead, not arithmetic. Here the same arithmetic runs as loops
compiled by numba (``njit``), one batch element at a time, from the level's inputs
(features, saliency, depth and intrinsics, NCHW) to its iterates:

- :func:`_constants`: what does not change with the pose, per reference pixel: the point
  :math:`p_u`, the features, their gradient :math:`\nabla F_r(u)` (central differences,
  one-sided at the border, as ``torch.gradient``), the pixel Jacobian :math:`J_{\text{pixel}}`
  ``(2, 6)`` (``tcref.warp.J_warp``), and the 21 entries of the symmetric
  :math:`A_u = J_{\text{pixel}}^\top G_u J_{\text{pixel}}`, :math:`G_u = \nabla F_r^\top \nabla F_r`,
  so that :math:`J_u^\top J_u = A_u` costs 21 numbers whatever the channel count.
- :func:`_pixels`: one iteration's pass over the reference pixels at the pose ``T``: the
  warp, the bilinear sample of the query's features and saliency (as ``F.grid_sample``
  with ``align_corners=True`` and zero padding), the residual, the Huber weight and
  :math:`w_u = S_r(u) S_q(u') w_\gamma(r_u)`, accumulated into

  .. math::
      H = \sum_u w_u A_u, \qquad
      g = \sum_u w_u J_{\text{pixel}}(p_u)^\top \nabla F_r(u)^\top r_u .

  Given the gradients of :math:`H` and :math:`g`, the same pass also runs the pixel's part
  of the chain rule (``tcref.unrolled``'s module docstring has the equations).
- :func:`level_forward`: every iteration of a level, each followed by the damped solve,
  the step limit and :math:`T \exp(-\delta)` (``tcref.gauss_newton.update``) on 6×6 and 4×4
  arrays. :func:`level_backward`: the iterations in reverse, recomputing each pixel from
  the recorded pose instead of storing it, then the gradients of the constants (of
  :math:`A_u` and :math:`\nabla F_r`) back into the features and saliency.

Pixels that are not valid (no depth, behind the query camera, outside the query) have
:math:`w_u = 0`: they add nothing to :math:`H, g` and receive no gradient, so both passes
skip them. The per-pixel constants are stored in the inputs' dtype (as the torch form
computes them); the arithmetic is float64, :math:`H` and :math:`g` are rounded to the dtype,
and so is each pose, so that the recorded iterates are the ones the next iteration used.
The 6×6 solve is Gaussian elimination with partial pivoting, LAPACK's ``getrf`` algorithm.

Equal to the torch form (``tcref.gauss_newton``) and to the straightforward solver of
``tcref.bench`` to rounding (``tests/test_align.py``: every iterate, the gradients,
``gradcheck`` in float64, degenerate inputs). ``tcref.unrolled`` calls them for CPU
tensors; other devices run the torch form. The first call in a process compiles (~30 s per
dtype; cached in ``tcref/__pycache__`` for the next processes).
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


@njit(cache=True, error_model="numpy")
def _query(F_q, b, query):
    """``query[y, x, c] = F_q[b, c, y, x]``: a pixel's channels side by side."""
    for y in range(F_q.shape[2]):
        for x in range(F_q.shape[3]):
            for c in range(F_q.shape[1]):
                query[y, x, c] = F_q[b, c, y, x]


@njit(cache=True, error_model="numpy")
def _planes(pixels, out):
    """``out[c, y, x] = pixels[y, x, c]``: the inverse of :func:`_query`."""
    for c in range(out.shape[0]):
        for y in range(out.shape[1]):
            for x in range(out.shape[2]):
                out[c, y, x] = pixels[y, x, c]


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _constants(F_r, S_r, D_r, K_r, b, F, gradient, P, J, A, S):
    r"""The pose-independent part of a level for batch element ``b``, per reference pixel ``n``.

    Reads ``F_r`` ``(B, C, H, W)``, ``S_r`` and ``D_r`` ``(B, 1, H, W)``, ``K_r`` ``(B, 3, 3)``;
    writes (``N = H W``, row-major) ``F`` ``(N, C)`` the features, ``gradient`` ``(N, 2, C)``
    (x, y), ``P`` ``(N, 3)`` the point :math:`D(u) K_r^{-1} [u; 1]`, ``J`` ``(N, 2, 6)`` the pixel
    Jacobian :math:`J_{\pi}(p) [I \mid -[p]_\times]`, ``A`` ``(N, 21)`` the upper triangle of
    :math:`J^\top G J` (``UPPER``), ``S`` ``(N,)`` :math:`S_r(u) [D(u) > 0]`. Returns the step
    metric :math:`\frac{1}{|V|}\sum_{u \in V} J^\top J` ``(6, 6)`` over the pixels with depth
    (``tcref.gauss_newton.step_metric``).
    """
    C, H, W = F_r.shape[1], F_r.shape[2], F_r.shape[3]
    _query(F_r, b, F.reshape(H, W, C))
    fx, fy, cx, cy = K_r[b, 0, 0], K_r[b, 1, 1], K_r[b, 0, 2], K_r[b, 1, 2]
    metric, count = np.zeros((6, 6)), 0
    Jn = np.empty((2, 6))
    for v in range(H):
        for u in range(W):
            n = v * W + u
            # torch.gradient: central differences, one-sided at the border
            u0, u1, v0, v1 = max(u - 1, 0), min(u + 1, W - 1), max(v - 1, 0), min(v + 1, H - 1)
            scale_x, scale_y = 1.0 / (u1 - u0), 1.0 / (v1 - v0)
            n_x0, n_x1, n_y0, n_y1 = v * W + u0, v * W + u1, v0 * W + u, v1 * W + u
            G_xx, G_xy, G_yy = 0.0, 0.0, 0.0
            for c in range(C):
                gradient[n, 0, c] = (np.float64(F[n_x1, c]) - F[n_x0, c]) * scale_x
                gradient[n, 1, c] = (np.float64(F[n_y1, c]) - F[n_y0, c]) * scale_y
            for c in range(C):
                gx, gy = np.float64(gradient[n, 0, c]), np.float64(gradient[n, 1, c])  # as stored
                G_xx += gx * gx
                G_xy += gx * gy
                G_yy += gy * gy
            d = np.float64(D_r[b, 0, v, u])
            P[n, 0], P[n, 1], P[n, 2] = (u - cx) / fx * d, (v - cy) / fy * d, d
            S[n] = S_r[b, 0, v, u] if d > 0 else 0.0
            x, y, z = np.float64(P[n, 0]), np.float64(P[n, 1]), np.float64(P[n, 2])
            z_inv = 1 / max(z, MIN_DEPTH)
            # J_project (tcref.camera), then row j of -J_p [p]x is p x (row j of J_p)
            a0, a1, a2 = fx * z_inv, 0.0, -fx * x * z_inv * z_inv
            e0, e1, e2 = 0.0, fy * z_inv, -fy * y * z_inv * z_inv
            Jn[0, 0], Jn[0, 1], Jn[0, 2] = a0, a1, a2
            Jn[1, 0], Jn[1, 1], Jn[1, 2] = e0, e1, e2
            Jn[0, 3], Jn[0, 4], Jn[0, 5] = y * a2 - z * a1, z * a0 - x * a2, x * a1 - y * a0
            Jn[1, 3], Jn[1, 4], Jn[1, 5] = y * e2 - z * e1, z * e0 - x * e2, x * e1 - y * e0
            m = 0
            for i in range(6):
                J[n, 0, i], J[n, 1, i] = Jn[0, i], Jn[1, i]
                G_J_x, G_J_y = G_xx * Jn[0, i] + G_xy * Jn[1, i], G_xy * Jn[0, i] + G_yy * Jn[1, i]
                for j in range(i, 6):  # UPPER's order
                    A[n, m] = G_J_x * Jn[0, j] + G_J_y * Jn[1, j]
                    m += 1
            if d > 0:
                count += 1
                for i in range(6):
                    for j in range(6):
                        metric[i, j] += Jn[0, i] * Jn[0, j] + Jn[1, i] * Jn[1, j]
    return metric / max(count, 1)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _pixels(M, F, gradient, P, J, A, S, query, saliency, gamma, H, g, d_H=None, d_g=None, d_M=None, d_F=None,
            d_gradient=None, w_out=None, d_S=None, d_query=None, d_saliency=None):
    r"""One iteration's pass over the reference pixels at ``M = K_q T[:3]`` ``(3, 4)``.

    Forward, per valid pixel ``n``: the warp to :math:`u' = \pi(M [p; 1])`, the bilinear
    sample of ``query`` ``(H_q, W_q, C)`` and ``saliency`` ``(H_q, W_q)`` at :math:`u'` (as
    ``F.grid_sample`` with ``align_corners=True``, zeros outside), the residual
    :math:`r = F_q(u') - F_r(u)`, the Huber weight, and :math:`w_u = S_r S_q(u') w_\gamma(r)`;
    accumulated into ``H`` ``(21,)`` (``UPPER``) :math:`\sum w_u A_u` and ``g`` ``(6,)``
    :math:`\sum w_u J^\top \nabla F_r^\top r`. The constants are :func:`_constants`'.

    Given the gradients ``d_H`` ``(21,)`` (each entry that of both (i, j) and (j, i)) and
    ``d_g`` ``(6,)`` (``d_query`` not ``None``), also the pixel's part of the chain rule
    (``tcref.unrolled``), accumulated into ``d_M`` ``(3, 4)`` and the gradients of the
    constants and of the query, shaped as they are. One loop for both, so that nothing per
    pixel is stored between them (and numba's calls of a helper per pixel would cost more
    than the pixel's arithmetic).
    """
    N, C = F.shape[0], F.shape[1]
    H_q, W_q = saliency.shape[0], saliency.shape[1]
    r, d_r = np.empty(C, F.dtype), np.empty(C, F.dtype)  # the channel loops run in the inputs' dtype
    for n in range(N):
        if w_out is not None:
            w_out[n] = 0.0
        if not P[n, 2] > 0:
            continue  # no depth: S = 0 and A = 0, J = 0 in effect
        x = M[0, 0] * P[n, 0] + M[0, 1] * P[n, 1] + M[0, 2] * P[n, 2] + M[0, 3]
        y = M[1, 0] * P[n, 0] + M[1, 1] * P[n, 1] + M[1, 2] * P[n, 2] + M[1, 3]
        z = M[2, 0] * P[n, 0] + M[2, 1] * P[n, 1] + M[2, 2] * P[n, 2] + M[2, 3]
        z_safe = max(z, MIN_DEPTH)
        ix, iy = x / z_safe, y / z_safe  # query pixel coordinates
        if not (-INSIDE_TOLERANCE <= ix <= W_q - 1 + INSIDE_TOLERANCE
                and -INSIDE_TOLERANCE <= iy <= H_q - 1 + INSIDE_TOLERANCE and z > MIN_DEPTH):
            continue  # not valid (tcref.warp): w = 0, no gradient
        # the bilinear sample: four neighbours, those outside the query weighted 0 (at a clamped index)
        x0, y0 = int(math.floor(ix)), int(math.floor(iy))
        tx, ty = ix - x0, iy - y0
        in_x0, in_x1 = (1.0 if 0 <= x0 < W_q else 0.0), (1.0 if 0 <= x0 + 1 < W_q else 0.0)
        in_y0, in_y1 = (1.0 if 0 <= y0 < H_q else 0.0), (1.0 if 0 <= y0 + 1 < H_q else 0.0)
        wx0, wx1, wy0, wy1 = (1.0 - tx) * in_x0, tx * in_x1, (1.0 - ty) * in_y0, ty * in_y1
        xa, xb = min(max(x0, 0), W_q - 1), min(max(x0 + 1, 0), W_q - 1)
        ya, yb = min(max(y0, 0), H_q - 1), min(max(y0 + 1, 0), H_q - 1)
        w00, w01, w10, w11 = wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1
        # the channel loops in the inputs' dtype (as many vector lanes as it allows): v.. are the weights
        v00, v01, v10, v11 = F.dtype.type(w00), F.dtype.type(w01), F.dtype.type(w10), F.dtype.type(w11)
        squared, projected_x, projected_y = F.dtype.type(0), F.dtype.type(0), F.dtype.type(0)
        for c in range(C):
            sample = (v00 * query[ya, xa, c] + v01 * query[ya, xb, c]) + (v10 * query[yb, xa, c] + v11 * query[yb, xb, c])
            r_c = sample - F[n, c]
            squared += r_c * r_c
            projected_x += gradient[n, 0, c] * r_c
            projected_y += gradient[n, 1, c] * r_c
            if d_query is not None:  # kept for the backward part
                r[c] = r_c
        S_q = (w00 * saliency[ya, xa] + w01 * saliency[ya, xb]) + (w10 * saliency[yb, xa] + w11 * saliency[yb, xb])
        robust = gamma / math.sqrt(max(squared, gamma * gamma))
        w = S[n] * S_q * robust
        if d_query is None:  # forward
            for m in range(21):
                H[m] += w * A[n, m]
            for i in range(6):
                g[i] += w * (J[n, 0, i] * projected_x + J[n, 1, i] * projected_y)
            continue
        # H = sum w A, g = sum w J^T (gradient^T r): the gradients of w, A and the projections
        d_w, J_d_g_x, J_d_g_y = 0.0, 0.0, 0.0
        w_out[n] = w  # for the gradient of A_u, sum_k w_k d_H_k (level_backward)
        for m in range(21):
            d_w += d_H[m] * A[n, m]
        for i in range(6):
            J_d_g_x += J[n, 0, i] * d_g[i]
            J_d_g_y += J[n, 1, i] * d_g[i]
        d_w += J_d_g_x * projected_x + J_d_g_y * projected_y
        d_projected_x, d_projected_y = F.dtype.type(w * J_d_g_x), F.dtype.type(w * J_d_g_y)
        # w = S_r S_q w_gamma(r): d w_gamma / d r = f r, f = -gamma / s^3 above the threshold
        d_S[n] += d_w * S_q * robust
        d_S_q = d_w * S[n] * robust
        f = -gamma / (squared * math.sqrt(squared)) if squared >= gamma * gamma else 0.0
        d_robust_r = F.dtype.type(d_w * S[n] * S_q * f)
        d_x, d_y = F.dtype.type(0), F.dtype.type(0)
        s_x0, s_x1, s_y0, s_y1 = F.dtype.type(in_x0), F.dtype.type(in_x1), F.dtype.type(in_y0), F.dtype.type(in_y1)
        u_x0, u_x1, u_y0, u_y1 = F.dtype.type(wx0), F.dtype.type(wx1), F.dtype.type(wy0), F.dtype.type(wy1)
        for c in range(C):  # one simple loop per array written, so that each vectorises
            d_r[c] = gradient[n, 0, c] * d_projected_x + gradient[n, 1, c] * d_projected_y + d_robust_r * r[c]
            # the sample's slope (each neighbour's weight's), for the gradient of u'
            q00, q01, q10, q11 = query[ya, xa, c], query[ya, xb, c], query[yb, xa, c], query[yb, xb, c]
            d_x += d_r[c] * (u_y0 * (s_x1 * q01 - s_x0 * q00) + u_y1 * (s_x1 * q11 - s_x0 * q10))
            d_y += d_r[c] * (s_y1 * (u_x0 * q10 + u_x1 * q11) - s_y0 * (u_x0 * q00 + u_x1 * q01))
        for c in range(C):
            d_gradient[n, 0, c] += d_projected_x * r[c]
            d_gradient[n, 1, c] += d_projected_y * r[c]
        for c in range(C):
            d_F[n, c] -= d_r[c]
        # the sample's adjoint: into the four neighbours
        for c in range(C):
            d_query[ya, xa, c] += v00 * d_r[c]
        for c in range(C):
            d_query[ya, xb, c] += v01 * d_r[c]
        for c in range(C):
            d_query[yb, xa, c] += v10 * d_r[c]
        for c in range(C):
            d_query[yb, xb, c] += v11 * d_r[c]
        q00, q01, q10, q11 = saliency[ya, xa], saliency[ya, xb], saliency[yb, xa], saliency[yb, xb]
        d_saliency[ya, xa] += w00 * d_S_q
        d_saliency[ya, xb] += w01 * d_S_q
        d_saliency[yb, xa] += w10 * d_S_q
        d_saliency[yb, xb] += w11 * d_S_q
        d_x += d_S_q * (wy0 * (in_x1 * q01 - in_x0 * q00) + wy1 * (in_x1 * q11 - in_x0 * q10))
        d_y += d_S_q * (in_y1 * (wx0 * q10 + wx1 * q11) - in_y0 * (wx0 * q00 + wx1 * q01))
        # u' = (x, y) / z
        d_x, d_y = d_x / z_safe, d_y / z_safe
        d_z = -(d_x * ix + d_y * iy)
        for j in range(3):
            d_M[0, j] += d_x * P[n, j]
            d_M[1, j] += d_y * P[n, j]
            d_M[2, j] += d_z * P[n, j]
        d_M[0, 3] += d_x
        d_M[1, 3] += d_y
        d_M[2, 3] += d_z


@njit(cache=True, error_model="numpy")
def _pose_matrix(K_q, T, b):
    """``K_q[b] @ T[b, :3]`` ``(3, 4)`` in float64."""
    M = np.zeros((3, 4))
    for i in range(3):
        for j in range(4):
            for k in range(3):
                M[i, j] += K_q[b, i, k] * T[b, k, j]
    return M


@njit(cache=True, error_model="numpy")
def _solve(H, g):
    r"""``tcref.gauss_newton.solve`` of one system ``(6, 6)``, ``(6,)`` (float64): :math:`\delta`."""
    trace = H[0, 0] + H[1, 1] + H[2, 2] + H[3, 3] + H[4, 4] + H[5, 5]
    delta = np.zeros(6)
    if not trace > 0:  # an empty system (or a NaN trace)
        return delta
    A = H.copy()
    for i in range(6):
        A[i, i] += DAMPING / 6 * trace
    x = g.copy()
    for col in range(6):  # Gaussian elimination with partial pivoting
        pivot = col
        for row in range(col + 1, 6):
            if abs(A[row, col]) > abs(A[pivot, col]):
                pivot = row
        if pivot != col:
            for j in range(6):
                A[col, j], A[pivot, j] = A[pivot, j], A[col, j]
            x[col], x[pivot] = x[pivot], x[col]
        for row in range(col + 1, 6):
            factor = A[row, col] / A[col, col]
            for j in range(col, 6):
                A[row, j] -= factor * A[col, j]
            x[row] -= factor * x[col]
    for row in range(5, -1, -1):
        total = x[row]
        for j in range(row + 1, 6):
            total -= A[row, j] * delta[j]
        delta[row] = total / A[row, row]
    if not np.isfinite(delta.sum()):
        delta[:] = 0.0
    return delta


@njit(cache=True, error_model="numpy")
def _update(T, b, H, g, metric, max_step, T_next):
    r"""``tcref.gauss_newton.update`` for batch element ``b``: ``T_next[b] = T[b] exp(-limit(solve(H, g)))``."""
    delta = _solve(H, g)
    squared = 0.0
    for i in range(6):
        for j in range(6):
            squared += delta[i] * metric[b, i, j] * delta[j]
    delta /= math.sqrt(max(squared / (max_step * max_step), 1.0))
    v, w = -delta[:3], -delta[3:]
    theta_sq = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    if theta_sq < SMALL_ANGLE * SMALL_ANGLE:  # the series of tcref.se3 (theta^0 .. theta^6)
        B = 1 / 2 + theta_sq * (-1 / 24 + theta_sq * (1 / 720 - theta_sq / 40320))
        C = 1 / 6 + theta_sq * (-1 / 120 + theta_sq * (1 / 5040 - theta_sq / 362880))
    else:
        theta = math.sqrt(theta_sq)
        half_sin = math.sin(theta / 2)
        B = 2 * half_sin * half_sin / theta_sq
        C = (theta - math.sin(theta)) / (theta_sq * theta)
    X = np.zeros((4, 4))  # hat(-delta)
    X[0, 1], X[0, 2], X[1, 2] = -w[2], w[1], -w[0]
    X[1, 0], X[2, 0], X[2, 1] = w[2], -w[1], w[0]
    X[0, 3], X[1, 3], X[2, 3] = v[0], v[1], v[2]
    X2 = X @ X
    E = np.eye(4) + X + B * X2 + C * (X2 @ X)  # exp(X) = I + X + B X^2 + C X^3 (tcref.se3.exp)
    for i in range(4):
        for j in range(4):
            total = 0.0
            for k in range(4):
                total += T[b, i, k] * E[k, j]
            T_next[b, i, j] = total


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _constants_backward(J, gradient, d_A, d_gradient, d_F, d_S, D_r, b, d_F_r, d_S_r):
    r"""The gradients of :func:`_constants`' outputs (``d_A``, ``d_gradient``, ``d_F``, ``d_S``), into
    ``d_F_r[b]`` ``(C, H, W)`` and ``d_S_r[b]`` ``(1, H, W)`` (written; ``d_F`` is overwritten).

    :math:`A = J^\top G J` with :math:`G = [g_x^\top g_x,\ g_x^\top g_y;\ g_x^\top g_y,\ g_y^\top g_y]`
    gives :math:`\bar g_x \mathrel{+}= 2 \bar G_{xx} g_x + \bar G_{xy} g_y` (and y alike); then the
    adjoint of the central differences carries :math:`\bar\nabla F_r` into :math:`\bar F_r`.
    """
    C, H, W = d_F_r.shape[1], d_F_r.shape[2], d_F_r.shape[3]
    for v in range(H):
        for u in range(W):
            n = v * W + u
            d_S_r[b, 0, v, u] = d_S[n] if D_r[b, 0, v, u] > 0 else 0.0
            d_G_xx, d_G_xy, d_G_yy, m = 0.0, 0.0, 0.0, 0
            for i in range(6):
                for j in range(i, 6):  # UPPER's order
                    d_G_xx += d_A[n, m] * J[n, 0, i] * J[n, 0, j]
                    d_G_xy += d_A[n, m] * (J[n, 0, i] * J[n, 1, j] + J[n, 1, i] * J[n, 0, j])
                    d_G_yy += d_A[n, m] * J[n, 1, i] * J[n, 1, j]
                    m += 1
            u0, u1, v0, v1 = max(u - 1, 0), min(u + 1, W - 1), max(v - 1, 0), min(v + 1, H - 1)
            scale_x, scale_y = 1.0 / (u1 - u0), 1.0 / (v1 - v0)
            n_x0, n_x1, n_y0, n_y1 = v * W + u0, v * W + u1, v0 * W + u, v1 * W + u
            for c in range(C):
                gx, gy = gradient[n, 0, c], gradient[n, 1, c]
                d_gradient[n, 0, c] = (d_gradient[n, 0, c] + 2 * d_G_xx * gx + d_G_xy * gy) * scale_x
                d_gradient[n, 1, c] = (d_gradient[n, 1, c] + d_G_xy * gx + 2 * d_G_yy * gy) * scale_y
            for c in range(C):
                d_F[n_x1, c] += d_gradient[n, 0, c]
            for c in range(C):
                d_F[n_x0, c] -= d_gradient[n, 0, c]
            for c in range(C):
                d_F[n_y1, c] += d_gradient[n, 1, c]
            for c in range(C):
                d_F[n_y0, c] -= d_gradient[n, 1, c]
    _planes(d_F.reshape(H, W, C), d_F_r[b])


@njit(cache=True, error_model="numpy")
def _scratch(F_r, F_q):
    """The per-pixel arrays of one batch element, in ``F_r``'s dtype: F, gradient, P, J, A, S, query."""
    C, N = F_r.shape[1], F_r.shape[2] * F_r.shape[3]
    dtype = F_r.dtype
    return (np.empty((N, C), dtype), np.empty((N, 2, C), dtype), np.empty((N, 3), dtype),
            np.empty((N, 2, 6), dtype), np.empty((N, 21), dtype), np.empty(N, dtype),
            np.empty((F_q.shape[2], F_q.shape[3], C), dtype))


@njit(cache=True, error_model="numpy")
def level_forward(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init, max_step, gamma, iterates, Hs, gs, metrics):
    r"""``iterations = len(iterates)`` Gauss-Newton steps of one level, from ``T_init``.

    Args (numpy views of contiguous tensors, one dtype):
        F_r ``(B, C, H, W)``, S_r and D_r ``(B, 1, H, W)``, K_r ``(B, 3, 3)``: the reference.
        F_q ``(B, C, H_q, W_q)``, S_q ``(B, 1, H_q, W_q)``, K_q ``(B, 3, 3)``: the query.
        T_init: ``(B, 4, 4)``; max_step (pixels), gamma: floats.
        iterates ``(K, B, 4, 4)``, Hs ``(K, B, 6, 6)``, gs ``(K, B, 6)``, metrics ``(B, 6, 6)``:
            written, the k-th iterate, the system :math:`H_k, g_k` solved to reach it, and
            the step metric of ``tcref.gauss_newton.limit_step``.
    """
    K, B = iterates.shape[0], iterates.shape[1]
    F, gradient, P, J, A, S, query = _scratch(F_r, F_q)
    H, g = np.empty(21), np.empty(6)
    for b in range(B):
        metrics[b] = _constants(F_r, S_r, D_r, K_r, b, F, gradient, P, J, A, S)
        _query(F_q, b, query)
        for k in range(K):
            T = T_init if k == 0 else iterates[k - 1]
            H[:], g[:] = 0.0, 0.0
            _pixels(_pose_matrix(K_q, T, b), F, gradient, P, J, A, S, query, S_q[b, 0], gamma, H, g)
            for m in range(21):
                Hs[k, b, UPPER[m, 0], UPPER[m, 1]] = H[m]
                Hs[k, b, UPPER[m, 1], UPPER[m, 0]] = H[m]
            gs[k, b] = g
            _update(T, b, Hs[k, b].astype(np.float64), gs[k, b].astype(np.float64), metrics, max_step, iterates[k])


@njit(cache=True, error_model="numpy")
def level_backward(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init, gamma, iterates, jacobians, d_iterates,
                   d_T, d_F_r, d_S_r, d_F_q, d_S_q):
    r"""The backward pass of :func:`level_forward` (``tcref.unrolled``'s equations), in reverse.

    Args:
        F_r ... gamma: as :func:`level_forward`; iterates ``(K, B, 4, 4)`` its output.
        jacobians: ``(K, B, 16, 58)`` of each update with respect to ``T_k, H_k, g_k``
            (``tcref.unrolled._update_jacobians``).
        d_iterates: ``(K, B, 4, 4)`` the loss's gradient of every iterate.
        d_T ``(B, 4, 4)``: zero-filled; written, the gradient of ``T_init``.
        d_F_r, d_S_r, d_F_q, d_S_q: shaped as their inputs; written.
    """
    K, B = iterates.shape[0], iterates.shape[1]
    F, gradient, P, J, A, S, query = _scratch(F_r, F_q)
    H, g = np.empty(21), np.empty(6)  # not read
    d_F, d_gradient = np.empty(F.shape, F.dtype), np.empty(gradient.shape, F.dtype)
    w_k, d_H_k = np.empty((A.shape[0], K)), np.empty((K, 21))  # every iteration's w_u and d_H
    d_S, d_query, d_saliency = np.empty(S.shape, F.dtype), np.empty(query.shape, F.dtype), np.empty(S_q.shape[2:], F.dtype)
    d_inputs = np.empty(58)
    for b in range(B):
        _constants(F_r, S_r, D_r, K_r, b, F, gradient, P, J, A, S)
        _query(F_q, b, query)
        d_F[:], d_gradient[:], d_S[:], d_query[:], d_saliency[:] = 0.0, 0.0, 0.0, 0.0, 0.0
        for k in range(K - 1, -1, -1):
            T = T_init if k == 0 else iterates[k - 1]
            # (d_iterate_k + d_T) @ jacobian_k: the gradients of T_k, H_k and g_k.
            d_inputs[:] = 0.0
            for i in range(16):
                d_out = d_iterates[k, b, i // 4, i % 4] + d_T[b, i // 4, i % 4]
                for j in range(58):
                    d_inputs[j] += d_out * jacobians[k, b, i, j]
            for i in range(16):
                d_T[b, i // 4, i % 4] = d_inputs[i]
            for m in range(21):  # H is symmetric: an entry of A_u feeds (i, j) and (j, i)
                i, j = UPPER[m, 0], UPPER[m, 1]
                d_H_k[k, m] = d_inputs[16 + 6 * i + j] + (d_inputs[16 + 6 * j + i] if i != j else 0.0)
            M, d_M = _pose_matrix(K_q, T, b), np.zeros((3, 4))
            _pixels(M, F, gradient, P, J, A, S, query, S_q[b, 0], gamma, H, g, d_H_k[k], d_inputs[52:58], d_M, d_F,
                    d_gradient, w_k[:, k], d_S, d_query, d_saliency)
            for i in range(3):  # M = K_q T[:3]
                for j in range(4):
                    for m in range(3):
                        d_T[b, i, j] += K_q[b, m, i] * d_M[m, j]
        _constants_backward(J, gradient, np.dot(w_k, d_H_k), d_gradient, d_F, d_S, D_r, b, d_F_r, d_S_r)
        _planes(d_query, d_F_q[b])
        d_S_q[b, 0] = d_saliency
