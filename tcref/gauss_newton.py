r"""One level of the inverse-compositional Gauss-Newton solver: its system, one step, the safe solve.

The method is derived in ``tcref.align`` (module docstring); this module holds its
arithmetic. Once per level, :func:`prepare_level` computes everything that does not
change with the pose: the reference points, the two factors of :math:`J_u = \nabla F_r(u)\,
J_{\text{pixel}}(p_u)` (``(C, 2)`` and ``(2, 6)``), the 2×2 Gram matrix of the image
gradient :math:`G_u = \nabla F_r(u)^\top \nabla F_r(u)` applied to the second,
:math:`G_u J_{\text{pixel}}(p_u)`, and the metric of the step limit. Every iteration,
:func:`step` warps, samples features and saliency together, and forms the normal equations
without ever forming :math:`J_u` or a per-pixel 6×6 block,

.. math::
    H = \sum_u w_u J_u^\top J_u = \sum_u (S_r J_{\text{pixel}})_u^\top\, \frac{w_u}{S_r(u)}\, (G J_{\text{pixel}})_u,
    \qquad g = \sum_u (S_r J_{\text{pixel}})_u^\top \Big(\nabla F_r^\top \frac{w_u}{S_r(u)} r_u\Big),

(each one product over the :math:`2N` rows of the stacked x and y Jacobians),

solves (:func:`solve`), shortens the step if it is huge (:func:`limit_step`) and returns
:math:`T \exp(-\delta)`. On the CPU ``tcref.kernels`` runs the same arithmetic as compiled loops
(with :math:`J_u^\top J_u` summed as the 21 entries of :math:`A_u`, ``tcref.unrolled``).
Shapes: ``B`` batch, ``C`` channels, ``N = H W`` reference pixels (row-major).
"""

import torch
import torch.nn.functional as F

from tcref import camera, se3, warp
from tcref.robust import huber_weight

DAMPING = 1e-6  # relative damping of the 6x6 solve, lambda = DAMPING tr(H) / 6 (see solve)
MAX_STEP = 0.25  # a step may move the reference pixels by this fraction of the image size, RMS (see limit_step)

def jacobian_factors(F_r, D_r, K_r):
    """The two factors of :math:`J_u`: image gradients ``(B, 2, C, N)`` (x, y) and the
    pixel Jacobian of the warp ``(B, 2, 6, N)`` (finite, but meaningless where the depth
    is invalid)."""
    B, C, H, W = F_r.shape
    gradient_y, gradient_x = torch.gradient(F_r, dim=(2, 3))  # each (B, C, H, W)
    gradient = torch.stack([gradient_x, gradient_y], 1).reshape(B, 2, C, H * W)  # (B, 2, C, N)
    J_pixel = warp.J_warp(camera.backproject(D_r, K_r), K_r)  # (B, N, 2, 6)
    return gradient, J_pixel.permute(0, 2, 3, 1).contiguous()  # (B, 2, C, N), (B, 2, 6, N)


def solve(H, g):
    r"""The Gauss-Newton step :math:`\delta = H^{-1} g`, safe for degenerate systems.

    Solves :math:`(H + \lambda I)\,\delta = g` with :math:`\lambda = \epsilon\,\mathrm{tr}(H)/6`,
    :math:`\epsilon` = ``DAMPING`` = :math:`10^{-6}`: a documented deviation from pure
    Gauss-Newton, which changes a well-conditioned step by about :math:`\epsilon\,
    \mathrm{cond}(H)` of itself. A rank-deficient :math:`H` gets the minimum-norm step (it
    moves only the observable directions: :math:`g` lies in the range of :math:`H`). An
    empty system (:math:`\mathrm{tr}(H) = 0`: no weight, no texture, no valid depth, hence
    :math:`g = 0`) gives :math:`\delta = 0` with zero gradient (the derivative of an empty
    system's step is undefined), and a step that is not finite (from a non-finite
    :math:`H` or :math:`g`) is replaced by :math:`\delta = 0`. Differentiable; never raises.

    Args:
        H: ``(B, 6, 6)`` symmetric positive semi-definite.
        g: ``(B, 6)``.

    Returns:
        ``(B, 6)``.
    """
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    trace = H.diagonal(dim1=1, dim2=2).sum(1, keepdim=True)  # (B, 1)
    filled = trace > 0  # (B, 1): False for empty systems, and for a NaN trace
    # The "double where": an empty system solves I delta = 0, with zero gradient.
    H = torch.where(filled[..., None], torch.addcmul(H, trace[..., None], eye, value=DAMPING / 6), eye)
    delta = torch.linalg.solve_ex(H, g * filled)[0]  # (B, 6); never raises
    return torch.where(torch.isfinite(delta.sum(1, keepdim=True)), delta, 0.0)


def step_metric(J_pixel, D_r):
    r"""The mean squared pixel motion of a step, as a quadratic form: :math:`\delta^\top M \delta`.

    :math:`M = \frac{1}{|V|} \sum_{u \in V} J_{\text{pixel}}(p_u)^\top J_{\text{pixel}}(p_u)`
    over the pixels :math:`V` with valid depth, so that :math:`\delta^\top M \delta` is the
    mean of :math:`\lVert J_{\text{pixel}}\, \delta \rVert^2`, the squared motion (pixels²)
    that the step would give them to first order.

    Args:
        J_pixel: ``(B, 2, 6, N)`` the pixel Jacobian of the warp of every reference pixel.
        D_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid), ``H W = N``.

    Returns:
        ``(B, 6, 6)``.
    """
    valid = (D_r > 0).reshape(D_r.shape[0], 1, 1, -1).to(J_pixel.dtype)  # (B, 1, 1, N)
    J_valid = J_pixel * valid  # (B, 2, 6, N)
    count = valid.sum((1, 2, 3)).clamp(min=1)[:, None, None]  # (B, 1, 1)
    return torch.einsum("bakn,baln->bkl", J_valid, J_valid) / count


def limit_step(delta, metric, max_pixels):
    r"""Shorten a step that would move the pixels by more than ``max_pixels`` (RMS): a trust region.

    :math:`\delta \leftarrow \delta \,/\, \max\big(1, \sqrt{\delta^\top M \delta}\,/\,d_{\max}\big)`,
    with :math:`M` from :func:`step_metric`. A deviation from pure Gauss-Newton that only
    binds for steps no linearisation can justify (a quarter of the image, ``MAX_STEP``),
    as a nearly textureless system gives. Differentiable, and finite at :math:`\delta = 0`.

    Args:
        delta: ``(B, 6)``.
        metric: ``(B, 6, 6)``.
        max_pixels: the largest RMS pixel motion of one step.

    Returns:
        ``(B, 6)``.
    """
    squared = (delta * (metric @ delta[..., None])[..., 0]).sum(-1, keepdim=True)  # (B, 1) pixels^2
    return delta * torch.rsqrt((squared / max_pixels ** 2).clamp(min=1))


def update(T, H, g, metric, max_step):
    r"""The new pose :math:`T \exp(-\delta)`, :math:`\delta` = ``limit_step(solve(H, g))``: ``(B, 4, 4)``."""
    return T @ se3.exp(-limit_step(solve(H, g), metric, max_step))


def prepare_level(F_r, S_r, D_r, K_r, F_q, S_q, K_q):
    """Everything an iteration needs that does not change with the pose (module docstring).

    Returns a dict of tensors, differentiable with respect to every input (autograd). The torch form
    of the solver: ``tcref.kernels`` computes the same per-pixel constants inside its loops.
    """
    B, C, H, W = F_r.shape
    H_q, W_q = F_q.shape[-2:]
    N = H * W
    gradient, J_pixel = jacobian_factors(F_r, D_r, K_r)  # (B, 2, C, N), (B, 2, 6, N)
    # J_u = gradient_u J_pixel_u is never formed. S_r(u), and the depth's validity, are
    # folded into J_pixel where it meets the weights: they do not change.
    saliency = (S_r * (D_r > 0)).reshape(B, 1, 1, N)  # (B, 1, 1, N)
    J_salient = J_pixel * saliency  # (B, 2, 6, N)
    (gradient_x, gradient_y), (J_x, J_y) = gradient.unbind(1), J_pixel.unbind(1)  # (B, C, N), (B, 6, N) x 2
    # J_u^T J_u = J_pixel^T G J_pixel with G = gradient^T gradient: a 2x2 middle, cost independent of C.
    G_xx, G_xy, G_yy = ((a * b).sum(1, keepdim=True)  # (B, 1, N) each
                        for a, b in ((gradient_x, gradient_x), (gradient_x, gradient_y), (gradient_y, gradient_y)))
    G_J = torch.cat([torch.addcmul(G_xx * J_x, G_xy, J_y), torch.addcmul(G_xy * J_x, G_yy, J_y)], 2)  # (B, 6, 2N)
    p_r = camera.backproject(D_r, K_r)  # (B, N, 3)
    # K_q followed by pixel -> grid_sample coordinate (align_corners=True): x -> 2x/(W-1) - 1.
    to_grid = torch.tensor([[2 / max(W_q - 1, 1), 0, -1], [0, 2 / max(H_q - 1, 1), -1], [0, 0, 1]],
                           dtype=F_r.dtype, device=F_r.device)
    return dict(
        p_r=torch.cat([p_r, torch.ones_like(p_r[..., :1])], -1).transpose(1, 2).contiguous(),  # (B, 4, N)
        K_grid=to_grid @ K_q,  # (B, 3, 3)
        # |grid| <= bound is tcref.warp's "inside": 0 <= x <= W-1 within INSIDE_TOLERANCE pixels.
        bound=(1 + warp.INSIDE_TOLERANCE * to_grid.diagonal()[:2]).reshape(1, 2, 1),  # (1, 2, 1)
        # (B, C+1, H_q, W_q): one sampling call per iteration; channels-last samples faster on CPUs.
        query=torch.cat([F_q, S_q], 1).contiguous(memory_format=torch.channels_last),
        F_r=F_r.reshape(B, C, N),  # (B, C, N)
        gradient=gradient,  # (B, 2, C, N)
        J_pixel=J_salient.transpose(1, 2).reshape(B, 6, 2 * N),  # (B, 6, 2N) S_r J_pixel^T, x then y
        G_J=G_J,  # (B, 6, 2N) (G J_pixel)^T, x then y
        metric=step_metric(J_pixel, D_r),  # (B, 6, 6)
        max_step=MAX_STEP * max(H, W),  # pixels
    )


def step(system, T, gamma):
    """One Gauss-Newton iteration at the pose ``T`` ``(B, 4, 4)``: ``T exp(-delta)`` ``(B, 4, 4)``.

    The torch form of the iteration (differentiated by autograd); ``tcref.kernels`` runs the
    same arithmetic as compiled loops over the pixels on the CPU.
    """
    B, C, N = system["F_r"].shape
    M = system["K_grid"] @ T[:, :3]  # (B, 3, 4)
    p_q = M @ system["p_r"]  # (B, 3, N): grid_sample coordinates times depth
    z = p_q[:, 2:]  # (B, 1, N)
    z_safe = z.clamp(min=camera.MIN_DEPTH)
    grid = p_q[:, :2] / z_safe  # (B, 2, N), in [-1, 1] inside the query
    inside = grid.abs() <= system["bound"]  # (B, 2, N)
    valid = inside[:, :1] & inside[:, 1:] & (z > camera.MIN_DEPTH)  # (B, 1, N)
    points = grid.transpose(1, 2)[:, None]  # (B, 1, N, 2) as grid_sample reads them
    sampled = F.grid_sample(system["query"], points, mode="bilinear", padding_mode="zeros",
                            align_corners=True)[:, :, 0]  # (B, C+1, N)
    residual = sampled[:, :C] - system["F_r"]  # (B, C, N)
    robust = huber_weight(residual, gamma)  # (B, 1, N)
    S_q = sampled[:, C:]  # (B, 1, N)
    w = S_q * robust * valid  # (B, 1, N): w_u / S_r(u)
    # H = sum_u (S_r J_pixel_u)^T w (G J_pixel)_u and g = sum_u (S_r J_pixel_u)^T gradient_u^T (w r_u),
    # w = w_u / S_r(u): the C channels meet the gradient once, and J_u is never formed.
    weighted_G_J = (system["G_J"].reshape(B, 6, 2, N) * w[:, :, None]).reshape(B, 6, 2 * N)  # (B, 6, 2N)
    H = system["J_pixel"] @ weighted_G_J.transpose(1, 2)  # (B, 6, 6)
    weighted = residual * w  # (B, C, N)
    projected = (system["gradient"] * weighted[:, None]).sum(2).reshape(B, 2 * N, 1)  # (B, 2N, 1)
    g = (system["J_pixel"] @ projected)[..., 0]  # (B, 6)
    return update(T, H, g, system["metric"], system["max_step"])
