# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
r"""The step of a Gauss-Newton iteration from its 6×6 system: the safe solve and the step limit.

``tcref.align`` derives the iteration (module docstring) and runs it; this module holds the
two deviations from the paper's pure Gauss-Newton that make every step finite and bounded:
the damped solve of :math:`H \delta = g` (:func:`solve`, for empty, rank-deficient and
non-finite systems) and the trust region that shortens a step no linearisation can justify
(:func:`limit_step`, with the metric of :func:`step_metric`). The compiled backend (tcref's
``compiled/update.py``) runs the same arithmetic, with these constants as arguments.
Shapes: ``B`` batch, ``N = H W`` reference pixels (row-major).
"""

import torch

DAMPING = 1e-6  # relative damping of the 6x6 solve, lambda = DAMPING tr(H) / 6 (see solve)
MAX_STEP = 0.25  # a step may move the reference pixels by this fraction of the image size, RMS (see limit_step)


def solve(H, g, damping=DAMPING):
    r"""The Gauss-Newton step :math:`\delta = H^{-1} g`, safe for degenerate systems.

    Solves :math:`(H + \lambda I)\,\delta = g` with :math:`\lambda = \epsilon\,\mathrm{tr}(H)/6`,
    :math:`\epsilon` = ``damping`` (``DAMPING`` = :math:`10^{-6}`): a documented deviation from
    pure Gauss-Newton, which changes a well-conditioned step by about :math:`\epsilon\,
    \mathrm{cond}(H)` of itself. A rank-deficient :math:`H` gets the minimum-norm step (it
    moves only the observable directions: :math:`g` lies in the range of :math:`H`). An
    empty system (:math:`\mathrm{tr}(H) = 0`: no weight, no texture, no valid depth, hence
    :math:`g = 0`) gives :math:`\delta = 0` with zero gradient (the derivative of an empty
    system's step is undefined), and so does a system with a value that is not finite (an :math:`H`
    summed past the dtype's range): it is replaced before the solve, so that the backward pass never
    multiplies a zero gradient by it. A step that is still not finite is replaced by
    :math:`\delta = 0`. Differentiable; never raises.

    Args:
        H: ``(B, 6, 6)`` symmetric positive semi-definite.
        g: ``(B, 6)``.
        damping: :math:`\epsilon`.

    Returns:
        ``(B, 6)``.
    """
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    trace = H.diagonal(dim1=1, dim2=2).sum(1, keepdim=True)  # (B, 1)
    usable = (trace > 0) & torch.isfinite(torch.cat([H.flatten(1), g], 1)).all(1, keepdim=True)  # (B, 1)
    # The "double where": an empty or non-finite system solves I delta = 0, with zero gradient.
    H = torch.where(usable[..., None], torch.addcmul(H, trace[..., None], eye, value=damping / 6), eye)
    delta = torch.linalg.solve_ex(H, torch.where(usable, g, 0.0))[0]  # (B, 6); never raises
    return torch.where(torch.isfinite(delta.sum(1, keepdim=True)), delta, 0.0)


def step_metric(J_pixel, D_r):
    r"""The mean squared pixel motion of a step, as a quadratic form: :math:`\delta^\top M \delta`.

    :math:`M = \frac{1}{|V|} \sum_{u \in V} J_{\text{pixel}}(p_u)^\top J_{\text{pixel}}(p_u)`
    over the pixels :math:`V` with valid depth, so that :math:`\delta^\top M \delta` is the
    mean of :math:`\lVert J_{\text{pixel}}\, \delta \rVert^2`, the squared motion (pixels²)
    that the step would give them to first order.

    Args:
        J_pixel: ``(B, N, 2, 6)`` the pixel Jacobian of the warp of every reference pixel
            (``tcref.warp.J_warp``).
        D_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid), ``H W = N``.

    Returns:
        ``(B, 6, 6)``.
    """
    valid = (D_r > 0).reshape(D_r.shape[0], -1, 1, 1).to(J_pixel.dtype)  # (B, N, 1, 1)
    J_valid = J_pixel * valid  # (B, N, 2, 6)
    count = valid.sum((1, 2, 3)).clamp(min=1)[:, None, None]  # (B, 1, 1)
    return torch.einsum("bnak,bnal->bkl", J_valid, J_valid) / count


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
