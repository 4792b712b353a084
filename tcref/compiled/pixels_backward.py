r"""The adjoints of the passes of ``tcref.compiled.pixels``, for the compiled backward loop.

In the reverse order of an iteration: :func:`weigh_backward` (the weights and :math:`H, g`),
:func:`sample_backward` (the bilinear sample, into the query, the features and the sample
point), :func:`warp_backward` (the warp, into the pose) and, once per level,
:func:`constants_backward` (the Gram matrix and the central differences, into the reference
features). The equations are those of ``tcref.unrolled``'s module docstring.
"""

import math

import numpy as np

from tcref.compiled.jit import jit
from tcref.compiled.pixels import UPPER, add_scaled, footprint, huber_weight


@jit(fast=True)
def constants_backward(J_pixel, gradient, d_A, d_gradient, d_S, D_r, b, d_F, d_S_r):
    r"""The gradients of :func:`constants`' outputs ``d_A`` ``(21, N)``, ``d_gradient`` ``(2, N, C)``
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
            d_G[0, n] += d_A[m, n] * J_pixel[0, i, n] * J_pixel[0, j, n]
            d_G[1, n] += d_A[m, n] * (J_pixel[0, i, n] * J_pixel[1, j, n] + J_pixel[1, i, n] * J_pixel[0, j, n])
            d_G[2, n] += d_A[m, n] * J_pixel[1, i, n] * J_pixel[1, j, n]
    for n in range(H * W):
        d_G_xx, d_G_xy, d_G_yy = d_F.dtype.type(2 * d_G[0, n]), d_F.dtype.type(d_G[1, n]), d_F.dtype.type(2 * d_G[2, n])
        for c in range(C):
            gx, gy = gradient[0, n, c], gradient[1, n, c]
            d_gradient[0, n, c] += d_G_xx * gx + d_G_xy * gy
            d_gradient[1, n, c] += d_G_xy * gx + d_G_yy * gy
    rows, d_x, d_y = d_F.reshape(H, W * C), d_gradient[0].reshape(H, W * C), d_gradient[1].reshape(H, W * C)
    for v in range(H):  # the adjoint of constants' differences, a row at a time
        v0, v1 = max(v - 1, 0), min(v + 1, H - 1)
        add_scaled(rows[v1], d_y[v], 1.0 / (v1 - v0))
        add_scaled(rows[v0], d_y[v], -1.0 / (v1 - v0))
        add_scaled(rows[v][2 * C:], d_x[v][C:-C], 0.5)
        add_scaled(rows[v][:-2 * C], d_x[v][C:-C], -0.5)
        add_scaled(rows[v][C:2 * C], d_x[v][:C], 1.0)
        add_scaled(rows[v][:C], d_x[v][:C], -1.0)
        add_scaled(rows[v][-C:], d_x[v][-C:], 1.0)
        add_scaled(rows[v][-2 * C:-C], d_x[v][-C:], -1.0)


@jit(fast=True)
def weigh_backward(S, S_q, squared, projected, w, gamma, d_w, J_d_g, d_S, d_S_q, d_projected, d_robust):
    r"""The backward pass of :func:`weigh` and of :math:`H, g`: from ``d_w`` ``(N,)``
    :math:`\langle \bar H, A_u \rangle` and ``J_d_g`` ``(2, N)`` :math:`J_{\text{pixel}}\, \bar g`,
    written: ``d_S_q``, ``d_projected`` ``(2, N)`` and ``d_robust`` ``(N,)``
    :math:`\bar w\, S_r S_q f` (:math:`\partial w_\gamma / \partial r = f\, r`); accumulated: ``d_S``.
    """
    for n in range(S.shape[0]):
        d_weight = d_w[n] + J_d_g[0, n] * projected[0, n] + J_d_g[1, n] * projected[1, n]  # the gradient of w_u
        robust = huber_weight(squared[n], gamma)
        f = -gamma / (squared[n] * math.sqrt(squared[n])) if squared[n] >= gamma * gamma else 0.0
        d_projected[0, n], d_projected[1, n] = w[n] * J_d_g[0, n], w[n] * J_d_g[1, n]
        d_S[n] += d_weight * S_q[n] * robust
        d_S_q[n] = d_weight * S[n] * robust
        d_robust[n] = d_weight * S[n] * S_q[n] * f


@jit(fast=True)
def sample_backward(gradient, query, saliency, u, H_q, W_q, corner, step, weights, valid, r, d_projected, d_robust,
                     d_S_q, d_F, d_gradient, d_query, d_saliency, d_u):
    r"""The backward pass of :func:`sample`: per valid pixel, :math:`\bar r = \nabla F_r\, \bar p +
    \bar\rho\, r` (``d_projected`` :math:`\bar p`, ``d_robust`` :math:`\bar\rho`), accumulated into
    ``d_F`` (:math:`-\bar r`), ``d_gradient`` (:math:`\bar p\, r^\top`), ``d_query`` and ``d_saliency``
    (the sample's adjoint: the four neighbours, weighted); written: ``d_u`` ``(2, N)`` the gradient
    of :math:`u'` (the neighbours' values times the weights' slopes, :func:`footprint`). One simple loop per array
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
        wx0, wx1, wy0, wy1, in_x0, in_x1, in_y0, in_y1, _, _, _, _ = footprint(u[0, n], u[1, n], H_q, W_q)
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


@jit(fast=True)
def warp_backward(points, u, z_safe, d_u):
    r"""The gradient of ``M`` ``(3, 4)`` from that of every :math:`u' = (x, y) / z` (``d_u`` ``(2, N)``,
    0 for an invalid pixel), :math:`(x, y, z) = M [p; 1]`."""
    d_M = np.zeros((3, 4))
    for n in range(points.shape[1]):
        d_x, d_y = d_u[0, n] / z_safe[n], d_u[1, n] / z_safe[n]
        d_z = -(d_x * u[0, n] + d_y * u[1, n])
        for j in range(3):
            d_M[0, j] += d_x * points[j, n]
            d_M[1, j] += d_y * points[j, n]
            d_M[2, j] += d_z * points[j, n]
        d_M[0, 3] += d_x
        d_M[1, 3] += d_y
        d_M[2, 3] += d_z
    return d_M
