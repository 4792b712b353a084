r"""A level's Gauss-Newton iterations and their backward pass, as compiled CPU loops (numba).

``tcref.align.reference_iterations`` writes a level as tensor operations. On a CPU, at 160×96
and below, their cost is memory traffic and per-operation overhead, not arithmetic. Here
the same arithmetic (``tcref.unrolled``'s module docstring has the equations, forward and
backward) runs as loops compiled by numba, one batch element at a time, from the level's
inputs to its iterates:

- :func:`level_forward`: the constants of the level (``tcref.compiled.pixels.constants``),
  then every iteration as passes over all pixels (warp, sample, weigh), the sums
  :math:`H = \sum_u w_u A_u` and :math:`g = \sum_u w_u J_{\text{pixel}}^\top \hat r_u` as three
  matrix-vector products, and the 6×6 step (``tcref.compiled.update``).
- :func:`level_backward`: the iterations in reverse, each recomputed from its recorded pose
  and then differentiated (the update by its analytic Jacobian, then the adjoints of
  ``tcref.compiled.pixels_backward``), then the gradients of the constants.

**Why phases.** A pixel's warp, footprint, samples and weight are a chain of dependent
operations (a division, a floor, indexed loads, a square root): one loop doing all of them
per pixel waits on that chain, and its branches and many stores keep the compiler from
vectorising it. Split into loops that each do one thing over all pixels, without branches
and over planar ``(·, N)`` arrays, the warp and the weights vectorise across pixels and the
samples across channels, several times faster than one fused loop per pixel (``python -m tcref
bench`` times a registration).

**Layouts.** Features are pixel-major, ``(B, H, W, C)`` (a pixel's channels side by side:
what the samples read), the per-pixel constants (:class:`Constants`) and the arrays of an
iteration (:class:`Iteration`) planar, ``(·, N)``, ``N = H W`` row-major. Pixels that are not
valid (no depth, behind the query camera, outside the query) have :math:`w_u = 0`: they add
nothing to :math:`H, g` and receive no gradient.

**Constants.** Every number the loops use that has a home elsewhere arrives in
:class:`Settings` (built by ``tcref.unrolled.loop_settings`` from ``tcref.solver``,
``tcref.camera``, ``tcref.warp`` and ``tcref.se3`` at each call): a compiled, cached function
does not see a changed global.

**Precision.** The loops over channels (but the Gram matrix :math:`G_u`, summed in float64) and
the matrix-vector products run in the inputs' dtype, as the reference does; the geometry
(warp, footprint, Jacobians) is computed in float64 and stored in the dtype; :math:`H` and
:math:`g` are rounded to the dtype, and so is each pose, so that the recorded iterates are the
ones the next iteration used. The loops may reorder sums (``tcref.compiled.jit.FAST``):
results move by rounding, not more (float32 iterates within 5e-6 of the reference in
``tests/test_unrolled.py``), but their last digits depend on the CPU's vector width (CI runs
the notebooks a second time with the loops built for a generic x86-64 CPU,
``NUMBA_CPU_NAME=generic``, to show that no stored output does).

The first call in a process compiles (about half a minute), cached for the next processes
(``tcref.compiled.jit``).
"""

from collections import namedtuple

import numpy as np

from tcref.compiled.jit import jit
from tcref.compiled.pixels import UPPER, constants, matvec, pose_matrix, sample, vecmat, warp, weigh
from tcref.compiled.pixels_backward import constants_backward, sample_backward, warp_backward, weigh_backward
from tcref.compiled.update import update

Settings = namedtuple("Settings", [
    "gamma",  # Huber threshold, feature units (tcref.robust)
    "max_step",  # the step limit, pixels RMS (tcref.solver.limit_step)
    "damping",  # relative damping of the 6x6 solve (tcref.solver.DAMPING)
    "min_depth",  # metres (tcref.camera.MIN_DEPTH)
    "inside_tolerance",  # pixels (tcref.warp.INSIDE_TOLERANCE)
    "small_angle",  # radians, below which exp's coefficients are series (tcref.se3, float64)
])
Constants = namedtuple("Constants", [  # per reference pixel, once per level (pixels.constants)
    "gradient",  # (2, N, C) image gradient, x then y
    "G",  # (3, N) Gram matrix of the gradient: xx, xy, yy
    "points",  # (3, N) the reference point p_u
    "J_pixel",  # (2, 6, N) pixel Jacobian of the warp
    "A",  # (21, N) upper triangle of J_u^T J_u
    "S",  # (N,) S_r(u) [D_r(u) > 0]
])
Iteration = namedtuple("Iteration", [  # per reference pixel, rewritten every iteration
    "u",  # (2, N) float64, the query pixel u' (warp)
    "z_safe",  # (N,) float64, max(z, min_depth)
    "corner",  # (N,) int64, flat index of the top-left neighbour
    "step",  # (2, N) int64, flat offsets of the right and the lower neighbour
    "weights",  # (4, N) float64, bilinear weights of the neighbours 00, 01, 10, 11
    "valid",  # (N,) float64, 1 or 0
    "squared",  # (N,) ||r_u||^2 (sample)
    "projected",  # (2, N) the projected residual gradient^T r_u
    "S_q",  # (N,) S_q(u')
    "w",  # (N,) w_u (weigh)
    "weighted",  # (2, N) w_u gradient^T r_u
])


@jit
def copy(a, out):
    """``out[...] = a`` for arrays of one shape (1-d or 2-d), cast to ``out``'s dtype: a loop, where numba's array
    assignment compiles a general broadcast for every call site (seconds each, ``tcref/compiled/README.md``)."""
    flat, source = out.reshape(-1), a.reshape(-1)
    for i in range(flat.shape[0]):
        flat[i] = source[i]


@jit
def allocate(N, C, dtype):
    """The per-pixel arrays of one batch element: :class:`Constants` in the inputs' dtype and an
    :class:`Iteration`."""
    c = Constants(np.empty((2, N, C), dtype), np.empty((3, N), dtype), np.empty((3, N), dtype),
                  np.empty((2, 6, N), dtype), np.empty((21, N), dtype), np.empty(N, dtype))
    it = Iteration(np.empty((2, N)), np.empty(N), np.empty(N, np.int64), np.empty((2, N), np.int64),
                   np.empty((4, N)), np.empty(N), np.empty(N, dtype), np.empty((2, N), dtype), np.empty(N, dtype),
                   np.empty(N, dtype), np.empty((2, N), dtype))
    return c, it


@jit
def iteration_forward(F, query, saliency, H_q, W_q, M, c, it, settings, r=None):
    """One iteration's passes over the pixels at ``M = K_q T[:3]`` ``(3, 4)``: fills ``it`` (and the residual
    ``r`` ``(N, C)`` if given)."""
    warp(M, c.points, H_q, W_q, settings.min_depth, settings.inside_tolerance, it.u, it.z_safe, it.corner, it.step,
         it.weights, it.valid)
    sample(F, c.gradient, query, saliency, it.corner, it.step, it.weights, it.valid, it.squared, it.projected,
           it.S_q, r)
    weigh(c.S, it.S_q, it.squared, it.projected, settings.gamma, it.w, it.weighted)


@jit
def level_forward(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init, settings, iterates, Hs, gs, metrics):
    r"""``iterations = len(iterates)`` Gauss-Newton steps of one level, from ``T_init``.

    Args (numpy views of contiguous tensors, one dtype):
        F_r ``(B, H, W, C)`` (a pixel's channels side by side), S_r and D_r ``(B, 1, H, W)``,
            K_r ``(B, 3, 3)``: the reference.
        F_q ``(B, H_q, W_q, C)``, S_q ``(B, 1, H_q, W_q)``, K_q ``(B, 3, 3)``: the query.
        T_init: ``(B, 4, 4)``.
        settings: :class:`Settings`.
        iterates ``(K, B, 4, 4)``, Hs ``(K, B, 6, 6)``, gs ``(K, B, 6)``, metrics ``(B, 6, 6)``:
            written, the k-th iterate, the system :math:`H_k, g_k` solved to reach it, and
            the step metric of ``tcref.solver.limit_step``.
    """
    K, B = iterates.shape[0], iterates.shape[1]
    H, W, C, H_q, W_q = F_r.shape[1], F_r.shape[2], F_r.shape[3], F_q.shape[1], F_q.shape[2]
    c, it = allocate(H * W, C, F_r.dtype)
    T_next = np.empty((4, 4))
    for b in range(B):
        F, query, saliency = F_r[b].reshape(H * W, C), F_q[b].reshape(H_q * W_q, C), S_q[b, 0].reshape(H_q * W_q)
        level_metric = constants(F, S_r, D_r, K_r, b, settings.min_depth, c.gradient, c.G, c.points, c.J_pixel, c.A,
                                 c.S)
        copy(level_metric, metrics[b])
        metric = metrics[b].astype(np.float64)  # as stored, as the backward reads it
        for k in range(K):
            T = T_init if k == 0 else iterates[k - 1]
            iteration_forward(F, query, saliency, H_q, W_q, pose_matrix(K_q, T, b), c, it, settings)
            # H = sum_u w_u A_u and g = sum_u J_pixel^T (w_u gradient^T r_u): three matrix-vector products
            H_k = matvec(c.A, it.w)
            for m in range(21):
                Hs[k, b, UPPER[m, 0], UPPER[m, 1]] = H_k[m]
                Hs[k, b, UPPER[m, 1], UPPER[m, 0]] = H_k[m]
            g_x, g_y = matvec(c.J_pixel[0], it.weighted[0]), matvec(c.J_pixel[1], it.weighted[1])
            for i in range(6):
                gs[k, b, i] = g_x[i] + g_y[i]
            update(T[b].astype(np.float64), Hs[k, b].astype(np.float64), gs[k, b].astype(np.float64), metric,
                   settings.max_step, settings.damping, settings.small_angle, T_next)
            copy(T_next, iterates[k, b])  # rounded to the dtype


@jit
def level_backward(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init, settings, iterates, Hs, gs, metrics,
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
    c, it = allocate(N, C, dtype)
    r, d_gradient, d_S = np.empty((N, C), dtype), np.empty((2, N, C), dtype), np.empty(N, dtype)
    d_S_q_u, d_robust, d_projected, d_u = np.empty(N), np.empty(N), np.empty((2, N)), np.empty((2, N))
    J_d_g, w_k = np.empty((2, N), dtype), np.empty((K, N), dtype)  # w_k, d_H_k: every iteration's w_u and d_H
    d_H_k, d_g, d_inputs, d_A = np.empty((K, 21), dtype), np.empty(6, dtype), np.empty(58), np.empty((21, N), dtype)
    jacobian, T_next = np.empty((16, 58)), np.empty((4, 4))  # of an update with respect to T_k, H_k, g_k
    for b in range(B):
        F, query, saliency = F_r[b].reshape(N, C), F_q[b].reshape(H_q * W_q, C), S_q[b, 0].reshape(H_q * W_q)
        d_F, d_query = d_F_r[b].reshape(N, C), d_F_q[b].reshape(H_q * W_q, C)
        d_saliency = d_S_q[b, 0].reshape(H_q * W_q)
        constants(F, S_r, D_r, K_r, b, settings.min_depth, c.gradient, c.G, c.points, c.J_pixel, c.A, c.S)
        metric = metrics[b].astype(np.float64)
        d_F[:], d_gradient[:], d_S[:], d_query[:], d_saliency[:] = 0.0, 0.0, 0.0, 0.0, 0.0
        for k in range(K - 1, -1, -1):
            T = T_init if k == 0 else iterates[k - 1]
            # (d_iterate_k + d_T) @ jacobian_k: the gradients of T_k, H_k and g_k.
            update(T[b].astype(np.float64), Hs[k, b].astype(np.float64), gs[k, b].astype(np.float64), metric,
                   settings.max_step, settings.damping, settings.small_angle, T_next, jacobian)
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
            for i in range(6):
                d_g[i] = d_inputs[52 + i]
            # the forward pass of iteration k again, then its chain rule
            iteration_forward(F, query, saliency, H_q, W_q, pose_matrix(K_q, T, b), c, it, settings, r)
            copy(it.w, w_k[k])
            copy(vecmat(d_g, c.J_pixel[0]), J_d_g[0])
            copy(vecmat(d_g, c.J_pixel[1]), J_d_g[1])
            weigh_backward(c.S, it.S_q, it.squared, it.projected, it.w, settings.gamma, vecmat(d_H_k[k], c.A), J_d_g,
                           d_S, d_S_q_u, d_projected, d_robust)
            sample_backward(c.gradient, query, saliency, it.u, H_q, W_q, it.corner, it.step, it.weights, it.valid, r,
                            d_projected, d_robust, d_S_q_u, d_F, d_gradient, d_query, d_saliency, d_u)
            d_M = warp_backward(c.points, it.u, it.z_safe, d_u)
            for i in range(3):  # M = K_q T[:3]
                for j in range(4):
                    for m in range(3):
                        d_T[b, i, j] += K_q[b, m, i] * d_M[m, j]
        # d A_u = sum_k w_u,k d_H_k, then the constants' chain rule
        d_H_T = np.empty((21, K), dtype)
        for m in range(21):
            for k in range(K):
                d_H_T[m, k] = d_H_k[k, m]
        for m in range(21):
            copy(vecmat(d_H_T[m], w_k), d_A[m])
        constants_backward(c.J_pixel, c.gradient, d_A, d_gradient, d_S, D_r, b, d_F, d_S_r)
