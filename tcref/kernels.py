r"""One level's Gauss-Newton iterations and their backward pass as compiled CPU loops (numba).

``tcref.gauss_newton`` writes an iteration as some forty tensor operations; on a CPU, at
160×96 and below, their cost is memory traffic and per-operation overhead, not arithmetic
(an iteration's ``(B, C, N)`` tensors are written and read a dozen times, and the 6×6
update alone is ~30 operations of a few microseconds). Here the same arithmetic runs as
loops compiled by numba (``njit``):

- :func:`level_forward`: ``iterations`` steps from ``T``. Per iteration and batch element,
  one pass over the reference pixels (:func:`_pixels`) warps, samples the query (features
  and saliency, bilinear, as ``F.grid_sample`` with ``align_corners=True`` and zero padding),
  forms the residual, the Huber weight and :math:`w_u`; :math:`H` and :math:`g` are then two
  matrix products over the :math:`2N` rows (the factorisation of ``tcref.gauss_newton``),
  followed by the damped solve, the step limit and :math:`T \exp(-\delta)`
  (``tcref.gauss_newton.update``) on 6×6 and 4×4 arrays.
- :func:`level_backward`: the chain rule of ``tcref.unrolled`` (its module docstring has
  the equations), iteration by iteration in reverse. Its pixel pass recomputes each pixel's
  forward quantities from the recorded pose instead of storing them.

Pixels that are not valid (no depth, behind the query camera, outside the query) have
:math:`w_u = 0`: they add nothing to :math:`H, g` and receive no gradient, so both passes
skip them. Per pixel the arithmetic is in float64 whatever the inputs' dtype, the products
for :math:`H, g` in the inputs' dtype (as ``torch.bmm``); the poses are rounded to the dtype
after each iteration, so that the recorded iterates are the ones the next iteration used.
The 6×6 solve is Gaussian elimination with partial pivoting, LAPACK's ``getrf`` algorithm.

Equal to the torch iteration (``tcref.gauss_newton.step``) and to the straightforward
solver of ``tcref.bench`` to rounding (``tests/test_align.py``: every iterate, the
gradients, ``gradcheck`` in float64, degenerate inputs). ``tcref.unrolled`` calls them for
CPU tensors; other devices run the torch iteration. The first call in a process compiles
(~40 s per dtype; cached in ``tcref/__pycache__`` for the next processes).
"""

import math

import numpy as np
import torch
from numba import njit

from tcref.camera import MIN_DEPTH
from tcref.gauss_newton import DAMPING
from tcref.se3 import _SMALL_ANGLE

# Below this angle (radians) exp(-delta)'s coefficients B, C use their Taylor series (to theta^6), as
# tcref.se3 does in float64, the precision of these loops.
SMALL_ANGLE = _SMALL_ANGLE[torch.float64]


@njit(cache=True, error_model="numpy")
def _pixels(M, b, p_r, query, F_r, gradient, bound, gamma, w, projected, G_J=None, d_w_G_J=None, d_projected=None,
            d_M=None, d_p_r=None, d_query=None, d_F_r=None, d_gradient=None, d_G_J=None):
    r"""One pass over the reference pixels of batch element ``b`` at ``M = K_grid T[:3]`` ``(3, 4)``.

    Forward, per pixel ``n``: the warp, the bilinear sample of features and saliency (as
    ``F.grid_sample`` with ``align_corners=True``, zeros outside), the residual
    :math:`r = F_q(u') - F_r(u)`, the Huber weight, and into ``w`` ``(N,)`` :math:`w_u / S_r(u)`
    and into ``projected`` ``(2N,)`` :math:`\nabla F_r^\top w_u r_u` (x then y), both 0 for an
    invalid pixel.

    Given the gradients (``d_query`` not ``None``), also the pixel's part of the chain rule of
    ``tcref.unrolled``, from the gradients of :math:`w G_J` ``(6, 2N)`` and of ``projected``
    ``(2N,)``: accumulated into
    ``d_M`` ``(3, 4)`` and ``d_p_r``, ``d_query``, ``d_F_r``, ``d_gradient``, ``d_G_J``.
    One loop for both, so that nothing per pixel is stored between them (and numba's calls
    of a helper per pixel would cost more than the pixel's arithmetic).
    """
    N, C = F_r.shape[1], F_r.shape[2]
    H_q, W_q = query.shape[1], query.shape[2]
    scale_x, scale_y = (W_q - 1) / 2, (H_q - 1) / 2  # grid -> query pixels
    r, d_sample_d_x, d_sampled = np.empty(C), np.empty((2, C + 1)), np.empty(C + 1)
    for n in range(N):
        w[n], projected[n], projected[N + n] = 0.0, 0.0, 0.0
        x = M[0, 0] * p_r[b, n, 0] + M[0, 1] * p_r[b, n, 1] + M[0, 2] * p_r[b, n, 2] + M[0, 3] * p_r[b, n, 3]
        y = M[1, 0] * p_r[b, n, 0] + M[1, 1] * p_r[b, n, 1] + M[1, 2] * p_r[b, n, 2] + M[1, 3] * p_r[b, n, 3]
        z = M[2, 0] * p_r[b, n, 0] + M[2, 1] * p_r[b, n, 1] + M[2, 2] * p_r[b, n, 2] + M[2, 3] * p_r[b, n, 3]
        z_safe = max(z, MIN_DEPTH)
        gx, gy = x / z_safe, y / z_safe  # grid_sample coordinates
        if not (abs(gx) <= bound[0] and abs(gy) <= bound[1] and z > MIN_DEPTH):
            continue  # not valid (tcref.warp): w = 0, no gradient
        # the bilinear sample: four neighbours, those outside the query weighted 0 (at a clamped index)
        ix, iy = (gx + 1) * scale_x, (gy + 1) * scale_y
        x0, y0 = int(math.floor(ix)), int(math.floor(iy))
        tx, ty = ix - x0, iy - y0
        in_x0, in_x1 = (1.0 if 0 <= x0 < W_q else 0.0), (1.0 if 0 <= x0 + 1 < W_q else 0.0)
        in_y0, in_y1 = (1.0 if 0 <= y0 < H_q else 0.0), (1.0 if 0 <= y0 + 1 < H_q else 0.0)
        wx0, wx1, wy0, wy1 = (1.0 - tx) * in_x0, tx * in_x1, (1.0 - ty) * in_y0, ty * in_y1
        xa, xb = min(max(x0, 0), W_q - 1), min(max(x0 + 1, 0), W_q - 1)
        ya, yb = min(max(y0, 0), H_q - 1), min(max(y0 + 1, 0), H_q - 1)
        squared, projected_x, projected_y, S_q = 0.0, 0.0, 0.0, 0.0
        for c in range(C + 1):
            q00, q01, q10, q11 = query[b, ya, xa, c], query[b, ya, xb, c], query[b, yb, xa, c], query[b, yb, xb, c]
            sample = wy0 * (wx0 * q00 + wx1 * q01) + wy1 * (wx0 * q10 + wx1 * q11)
            if d_query is not None:  # d sample / d ix, d iy (the sign of each neighbour's weight's slope)
                d_sample_d_x[0, c] = wy0 * (in_x1 * q01 - in_x0 * q00) + wy1 * (in_x1 * q11 - in_x0 * q10)
                d_sample_d_x[1, c] = in_y1 * (wx0 * q10 + wx1 * q11) - in_y0 * (wx0 * q00 + wx1 * q01)
            if c == C:
                S_q = sample
            else:
                r[c] = sample - F_r[b, n, c]
                squared += r[c] * r[c]
                projected_x += gradient[b, n, 0, c] * r[c]
                projected_y += gradient[b, n, 1, c] * r[c]
        robust = gamma / math.sqrt(max(squared, gamma * gamma))
        w[n] = S_q * robust
        projected[n], projected[N + n] = w[n] * projected_x, w[n] * projected_y
        if d_query is None:
            continue
        # H = J (w G_J)^T: the gradients of G_J and of w
        d_w = 0.0
        for l in range(6):
            d_G_J[b, l, n] += d_w_G_J[l, n] * w[n]
            d_G_J[b, l, N + n] += d_w_G_J[l, N + n] * w[n]
            d_w += d_w_G_J[l, n] * G_J[b, l, n] + d_w_G_J[l, N + n] * G_J[b, l, N + n]
        # projected = gradient^T weighted, weighted = w r
        d_projected_x, d_projected_y = d_projected[n], d_projected[N + n]
        for c in range(C):
            d_weighted = gradient[b, n, 0, c] * d_projected_x + gradient[b, n, 1, c] * d_projected_y
            d_gradient[b, n, 0, c] += d_projected_x * w[n] * r[c]
            d_gradient[b, n, 1, c] += d_projected_y * w[n] * r[c]
            d_w += d_weighted * r[c]
            d_sampled[c] = d_weighted * w[n]
        # w = S_q robust(r): the residual's and the sampled saliency's gradients
        J_robust = -gamma / (squared * math.sqrt(squared)) if squared >= gamma * gamma else 0.0
        d_robust_r = d_w * S_q * J_robust
        for c in range(C):
            d_sampled[c] += r[c] * d_robust_r
            d_F_r[b, n, c] -= d_sampled[c]
        d_sampled[C] = d_w * robust
        # the sample's adjoint: into the query's four neighbours, and into the grid point
        d_x, d_y = 0.0, 0.0
        for c in range(C + 1):
            d_query[b, ya, xa, c] += wy0 * wx0 * d_sampled[c]
            d_query[b, ya, xb, c] += wy0 * wx1 * d_sampled[c]
            d_query[b, yb, xa, c] += wy1 * wx0 * d_sampled[c]
            d_query[b, yb, xb, c] += wy1 * wx1 * d_sampled[c]
            d_x += d_sampled[c] * d_sample_d_x[0, c]
            d_y += d_sampled[c] * d_sample_d_x[1, c]
        d_x *= scale_x / z_safe
        d_y *= scale_y / z_safe
        d_z = -(d_x * gx + d_y * gy) if z >= MIN_DEPTH else 0.0
        for j in range(4):
            p = p_r[b, n, j]
            d_M[0, j] += d_x * p
            d_M[1, j] += d_y * p
            d_M[2, j] += d_z * p
            d_p_r[b, n, j] += M[0, j] * d_x + M[1, j] * d_y + M[2, j] * d_z


@njit(cache=True, error_model="numpy")
def _pose_matrix(K_grid, T, b):
    """``K_grid[b] @ T[b, :3]`` ``(3, 4)`` in float64."""
    M = np.zeros((3, 4))
    for i in range(3):
        for j in range(4):
            for k in range(3):
                M[i, j] += K_grid[b, i, k] * T[b, k, j]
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


@njit(cache=True, error_model="numpy")
def _weighted(G_J, b, w, out):
    r"""``out = G_J[b] * w`` ``(6, 2N)``: the factor :math:`w_u (G J_{\text{pixel}})_u` of :math:`H`."""
    N = w.shape[0]
    for l in range(6):
        for n in range(N):
            out[l, n] = G_J[b, l, n] * w[n]
            out[l, N + n] = G_J[b, l, N + n] * w[n]


@njit(cache=True, error_model="numpy")
def level_forward(T_init, p_r, K_grid, bound, query, F_r, gradient, J_pixel, G_J, metric, max_step, gamma,
                  iterates, Hs, gs):
    r"""``iterations = len(iterates)`` Gauss-Newton steps of one level, from ``T_init``.

    Args (numpy views of the system of ``tcref.gauss_newton.prepare_level``, one dtype):
        T_init: ``(B, 4, 4)``.
        p_r ``(B, N, 4)``, K_grid ``(B, 3, 3)``, bound ``(2,)``, query ``(B, H_q, W_q, C+1)``,
        F_r ``(B, N, C)``, gradient ``(B, N, 2, C)`` (pixel-major: a pixel's numbers side by
        side), J_pixel and G_J ``(B, 6, 2N)``, metric ``(B, 6, 6)``; max_step, gamma: floats.
        iterates ``(K, B, 4, 4)``, Hs ``(K, B, 6, 6)``, gs ``(K, B, 6)``: written, the k-th
        iterate and the system :math:`H_k, g_k` solved to reach it.
    """
    K, B = iterates.shape[0], iterates.shape[1]
    N = F_r.shape[1]
    w, projected = np.empty(N, J_pixel.dtype), np.empty(2 * N, J_pixel.dtype)  # _pixels' outputs
    w_G_J = np.empty((6, 2 * N), J_pixel.dtype)
    for k in range(K):
        T = T_init if k == 0 else iterates[k - 1]
        for b in range(B):
            _pixels(_pose_matrix(K_grid, T, b), b, p_r, query, F_r, gradient, bound, gamma, w, projected)
            # H = sum_u J_u^T w_u (G J_pixel)_u and g = sum_u J_u^T projected_u: two products over 2N rows
            _weighted(G_J, b, w, w_G_J)
            Hs[k, b] = np.dot(J_pixel[b], w_G_J.T)
            gs[k, b] = np.dot(J_pixel[b], projected)
            _update(T, b, Hs[k, b].astype(np.float64), gs[k, b].astype(np.float64), metric, max_step, iterates[k])


@njit(cache=True, error_model="numpy")
def level_backward(T_init, p_r, K_grid, bound, query, F_r, gradient, J_pixel, G_J, gamma, iterates, jacobians,
                   d_iterates, d_T, d_p_r, d_K_grid, d_query, d_F_r, d_gradient, d_J_pixel, d_G_J, d_metric):
    r"""The backward pass of :func:`level_forward` (``tcref.unrolled``'s equations), in reverse.

    Args:
        T_init ... gamma: as :func:`level_forward`; iterates ``(K, B, 4, 4)`` its output.
        jacobians: ``(K, B, 16, 94)`` of each update with respect to ``T_k, H_k, g_k`` and the
            metric (``tcref.unrolled._update_jacobians``).
        d_iterates: ``(K, B, 4, 4)`` the loss's gradient of every iterate.
        d_T ``(B, 4, 4)``, d_p_r, d_K_grid, d_query, d_F_r, d_gradient, d_J_pixel, d_G_J,
            d_metric: zero-filled, shaped as their inputs; written (accumulated). ``d_T`` is
            the gradient of ``T_init``.
    """
    K, B = iterates.shape[0], iterates.shape[1]
    N = F_r.shape[1]
    w, projected = np.empty(N, J_pixel.dtype), np.empty(2 * N, J_pixel.dtype)  # _pixels' outputs
    w_G_J = np.empty((6, 2 * N), J_pixel.dtype)
    d_H, d_g = np.empty((6, 6), J_pixel.dtype), np.empty(6, J_pixel.dtype)
    d_inputs = np.empty(94)
    for k in range(K - 1, -1, -1):
        T = T_init if k == 0 else iterates[k - 1]
        for b in range(B):
            # (d_iterate_k + d_T) @ jacobian_k: the gradients of T_k, H_k, g_k and the metric.
            d_inputs[:] = 0.0
            for i in range(16):
                d_out = d_iterates[k, b, i // 4, i % 4] + d_T[b, i // 4, i % 4]
                for j in range(94):
                    d_inputs[j] += d_out * jacobians[k, b, i, j]
            for i in range(16):
                d_T[b, i // 4, i % 4] = d_inputs[i]
            for i in range(36):
                d_H[i // 6, i % 6] = d_inputs[16 + i]
                d_metric[b, i // 6, i % 6] += d_inputs[58 + i]
            for i in range(6):
                d_g[i] = d_inputs[52 + i]
            # H = J (w G_J)^T, g = J projected: the gradients of w G_J and of projected, two products.
            d_w_G_J = np.dot(d_H.T, J_pixel[b])  # (6, 2N)
            d_projected = np.dot(d_g, J_pixel[b])  # (2N,)
            M, d_M = _pose_matrix(K_grid, T, b), np.zeros((3, 4))
            _pixels(M, b, p_r, query, F_r, gradient, bound, gamma, w, projected, G_J, d_w_G_J, d_projected, d_M, d_p_r,
                    d_query, d_F_r, d_gradient, d_G_J)
            # d J_pixel += d_H (w G_J) + d_g projected^T
            _weighted(G_J, b, w, w_G_J)
            d_J = np.dot(d_H, w_G_J)  # (6, 2N)
            for i in range(6):
                for m in range(2 * N):
                    d_J_pixel[b, i, m] += d_J[i, m] + d_g[i] * projected[m]
            # M = K_grid T[:3]
            for i in range(3):
                for j in range(4):
                    for l in range(3):
                        d_T[b, i, j] += K_grid[b, l, i] * d_M[l, j]
                for j in range(3):
                    for l in range(4):
                        d_K_grid[b, i, j] += d_M[i, l] * T[b, j, l]
