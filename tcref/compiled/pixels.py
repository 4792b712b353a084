r"""The passes over the pixels of one compiled iteration, and the pose-independent constants of a level.

Per batch element, over planar ``(·, N)`` arrays (``N = H W``, row-major; features pixel-major,
``(N, C)``): :func:`constants` (once per level: the image gradient, the points, the pixel
Jacobian :math:`J_{\text{pixel}}` ``(2, 6)`` and the 21 entries of :math:`A_u = J_u^\top J_u =
J_{\text{pixel}}^\top G_u J_{\text{pixel}}`), then per iteration :func:`warp` (the warp and the
bilinear footprint, :func:`footprint`), :func:`sample` (the residual and its projection on
the gradient) and :func:`weigh` (the Huber weight and :math:`w_u`); :func:`matvec` and
:func:`vecmat` sum :math:`H` and :math:`g`. ``tcref.compiled.level`` runs them; their adjoints
are in ``tcref.compiled.pixels_backward``. Every constant (``min_depth`` of ``tcref.camera``,
``inside_tolerance`` of ``tcref.warp``, ``gamma``) is an argument.
"""

import math

import numpy as np

from tcref.compiled.jit import jit

# The 21 entries (i, j), i <= j, of a symmetric 6x6 matrix, row-major: A_u's layout.
UPPER = np.array([(i, j) for i in range(6) for j in range(i, 6)], dtype=np.int64)


@jit(fast=True)
def difference(a, b, scale, out):
    """``out = (a - b) * scale`` for 1-d arrays (a plain loop, so that it vectorises)."""
    scale = out.dtype.type(scale)
    for i in range(out.shape[0]):
        out[i] = (a[i] - b[i]) * scale


@jit(fast=True)
def add_scaled(out, a, scale):
    """``out += a * scale`` for 1-d arrays."""
    scale = out.dtype.type(scale)
    for i in range(out.shape[0]):
        out[i] += a[i] * scale


@jit(fast=True)
def matvec(A, x):
    """``A @ x`` ``(M,)`` for ``A`` ``(M, N)``, ``x`` ``(N,)``, summed in ``A``'s dtype. A loop, not BLAS's
    ``gemv``: it runs on the calling thread only, and sums in the same order on every CPU of one vector width."""
    out = np.empty(A.shape[0], A.dtype)
    for m in range(A.shape[0]):
        total = A.dtype.type(0)
        for n in range(A.shape[1]):
            total += A[m, n] * x[n]
        out[m] = total
    return out


@jit(fast=True)
def vecmat(x, A):
    """``x @ A`` ``(N,)`` for ``x`` ``(M,)``, ``A`` ``(M, N)``: the rows of ``A``, scaled and added."""
    out = np.zeros(A.shape[1], A.dtype)
    for m in range(A.shape[0]):
        add_scaled(out, A[m], x[m])
    return out


@jit(fast=True)
def constants(F, S_r, D_r, K_r, b, min_depth, gradient, G, points, J_pixel, A, S):
    r"""The pose-independent part of a level for batch element ``b``, per reference pixel ``n``.

    Reads ``F`` ``(N, C)`` the features of element ``b`` (``N = H W``, row-major pixels, a pixel's
    channels side by side), ``S_r`` and ``D_r`` ``(B, 1, H, W)``, ``K_r`` ``(B, 3, 3)``; writes
    ``gradient`` ``(2, N, C)`` (x, y: central differences, one-sided at the border, as
    ``torch.gradient``), ``G`` ``(3, N)`` the Gram matrix :math:`\nabla F_r^\top \nabla F_r` (xx, xy,
    yy), ``points`` ``(3, N)`` the point :math:`D(u) K_r^{-1} [u; 1]`, ``J_pixel`` ``(2, 6, N)`` the pixel
    Jacobian :math:`J_{\pi}(p) [I \mid -[p]_\times]`, ``A`` ``(21, N)`` the upper triangle of
    :math:`J^\top G J` (``UPPER``), ``S`` ``(N,)`` :math:`S_r(u) [D(u) > 0]`; ``J_pixel`` and ``A`` are 0
    without depth. Returns the step metric :math:`\frac{1}{|V|}\sum_{u \in V} J^\top J` ``(6, 6)``
    over the pixels with depth (``tcref.solver.step_metric``); ``min_depth``: ``tcref.camera.MIN_DEPTH``.
    """
    H, W, C = D_r.shape[2], D_r.shape[3], F.shape[1]
    rows, g_x, g_y = F.reshape(H, W * C), gradient[0].reshape(H, W * C), gradient[1].reshape(H, W * C)
    for v in range(H):  # a row of W C numbers at a time
        v0, v1 = max(v - 1, 0), min(v + 1, H - 1)
        difference(rows[v1], rows[v0], 1.0 / (v1 - v0), g_y[v])
        difference(rows[v][2 * C:], rows[v][:-2 * C], 0.5, g_x[v][C:-C])
        difference(rows[v][C:2 * C], rows[v][:C], 1.0, g_x[v][:C])  # one-sided at the left and right border
        difference(rows[v][-C:], rows[v][-2 * C:-C], 1.0, g_x[v][-C:])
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
    depth, saliency, x_, y_, z_ = (D_r[b, 0], S_r[b, 0], points[0].reshape(H, W), points[1].reshape(H, W),
                                       points[2].reshape(H, W))
    S_, J_x, J_y = S.reshape(H, W), J_pixel[0].reshape(6, H, W), J_pixel[1].reshape(6, H, W)
    for v in range(H):
        for u in range(W):
            d = np.float64(depth[v, u])
            valid = 1.0 if d > 0 else 0.0
            count += valid
            x_[v, u], y_[v, u], z_[v, u] = (u - cx) / fx * d, (v - cy) / fy * d, d
            S_[v, u] = saliency[v, u] * valid
            x, y, z = np.float64(x_[v, u]), np.float64(y_[v, u]), np.float64(z_[v, u])  # as stored
            z_inv = valid / max(z, min_depth)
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
            A[m, n] = (J_pixel[0, i, n] * (G[0, n] * J_pixel[0, j, n] + G[1, n] * J_pixel[1, j, n])
                       + J_pixel[1, i, n] * (G[1, n] * J_pixel[0, j, n] + G[2, n] * J_pixel[1, j, n]))
            total += J_pixel[0, i, n] * J_pixel[0, j, n] + J_pixel[1, i, n] * J_pixel[1, j, n]
        metric[i, j] = metric[j, i] = total / max(count, 1.0)
    return metric


@jit(fast=True)
def footprint(ix, iy, H_q, W_q):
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


@jit(fast=True)
def warp(M, points, H_q, W_q, min_depth, inside_tolerance, u, z_safe, corner, step, weights, valid):
    r"""Every reference pixel's warp at ``M = K_q T[:3]`` ``(3, 4)``, and its bilinear footprint.

    Per pixel ``n``, written: ``u`` ``(2, N)`` its query pixel :math:`u' = (x, y) / z` of
    :math:`(x, y, z) = M [p; 1]` (``points`` ``(3, N)``), ``z_safe`` ``(N,)``
    :math:`\max(z, \text{min\_depth})`, ``valid`` ``(N,)`` 1 or 0 (depth, in front of the query
    camera, inside the query within ``inside_tolerance`` pixels: ``tcref.warp``; ``min_depth``:
    ``tcref.camera``), ``corner`` ``(N,)`` the flat index of the top-left neighbour and ``step``
    ``(2, N)`` the flat offsets of the right and the lower one (0 where clamped to the border),
    ``weights`` ``(4, N)`` of the neighbours 00, 01, 10, 11
    (:func:`footprint`). One loop without branches over the pixels, so that it vectorises.
    """
    m00, m01, m02, m03 = M[0, 0], M[0, 1], M[0, 2], M[0, 3]
    m10, m11, m12, m13 = M[1, 0], M[1, 1], M[1, 2], M[1, 3]
    m20, m21, m22, m23 = M[2, 0], M[2, 1], M[2, 2], M[2, 3]
    for n in range(points.shape[1]):
        x = m00 * points[0, n] + m01 * points[1, n] + m02 * points[2, n] + m03
        y = m10 * points[0, n] + m11 * points[1, n] + m12 * points[2, n] + m13
        z = m20 * points[0, n] + m21 * points[1, n] + m22 * points[2, n] + m23
        zs = max(z, min_depth)
        ix, iy = x / zs, y / zs
        inside = ((points[2, n] > 0) & (z > min_depth) & (-inside_tolerance <= ix) & (ix <= W_q - 1 + inside_tolerance)
                  & (-inside_tolerance <= iy) & (iy <= H_q - 1 + inside_tolerance))
        u[0, n], u[1, n], z_safe[n], valid[n] = ix, iy, zs, 1.0 if inside else 0.0
        wx0, wx1, wy0, wy1, _, _, _, _, xa, xb, ya, yb = footprint(ix, iy, H_q, W_q)
        weights[0, n], weights[1, n], weights[2, n], weights[3, n] = wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1
        corner[n], step[0, n], step[1, n] = ya * W_q + xa, xb - xa, (yb - ya) * W_q


@jit(fast=True)
def sample(F, gradient, query, saliency, corner, step, weights, valid, squared, projected, S_q, r=None):
    r"""The residual of every valid pixel: the bilinear sample of ``query`` ``(H_q W_q, C)`` and
    ``saliency`` ``(H_q W_q,)`` over :func:`warp`'s footprint, :math:`r = F_q(u') - F_r(u)`.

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


@jit(fast=True)
def huber_weight(squared, gamma):
    r"""The Huber weight :math:`w_\gamma = \gamma / \max(\lVert r \rVert, \gamma)` of ``tcref.robust``, from
    :math:`\lVert r \rVert^2`."""
    return gamma / math.sqrt(max(squared, gamma * gamma))


@jit(fast=True)
def weigh(S, S_q, squared, projected, gamma, w, weighted):
    r""":math:`w_u = S_r(u)\, S_q(u')\, w_\gamma(r_u)` ``(N,)`` (0 for an invalid pixel, whose ``S_q`` is 0)
    and ``weighted`` ``(2, N)`` :math:`w_u \nabla F_r^\top r_u` (:func:`huber_weight`)."""
    for n in range(S.shape[0]):
        w[n] = S[n] * S_q[n] * huber_weight(squared[n], gamma)
        weighted[0, n], weighted[1, n] = w[n] * projected[0, n], w[n] * projected[1, n]


@jit
def pose_matrix(K_q, T, b):
    """``K_q[b] @ T[b, :3]`` ``(3, 4)``, a float64 array (products in the inputs' dtype, summed in float64)."""
    M = np.zeros((3, 4))
    for i in range(3):
        for j in range(4):
            for k in range(3):
                M[i, j] += K_q[b, i, k] * T[b, k, j]
    return M
