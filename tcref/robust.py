# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
r"""The Huber norm of a feature-vector residual and its IRLS weight.

The registration cost of the paper (Eq. photometric-error) puts the Huber norm
:math:`\lVert\cdot\rVert_\gamma` on the residual *vector* :math:`r_u = F_q(u') - F_r(u)
\in \mathbb{R}^C` of a pixel, so a pixel gets one robust cost and one weight, whatever
the number of channels. With :math:`s = \lVert r \rVert_2`:

.. math::
    \rho_\gamma(s) = \begin{cases} \tfrac12 s^2 & s \le \gamma \\
                                   \gamma\,(s - \tfrac12\gamma) & s > \gamma \end{cases},
    \qquad
    w(s) = \frac{\rho_\gamma'(s)}{s} = \min\!\Big(1, \frac{\gamma}{s}\Big).

This is the convention of ``torch.nn.functional.huber_loss(s, 0, delta=gamma)`` (a
quadratic with curvature 1, *not* ``smooth_l1_loss``, which divides by ``beta``).
Iteratively reweighted least squares (IRLS) minimises :math:`\sum_u \rho(\lVert r_u\rVert)`
by solving :math:`\min \sum_u \tfrac12 w_u \lVert r_u \rVert^2` with :math:`w_u` held at
the current residuals: both have the gradient :math:`\sum_u w_u\, r_u^\top \partial r_u`.

``gamma`` is in the units of the features (intensity in [0, 1] for raw images, the
sigmoid outputs of the network for learned features).
"""

import torch

from .checks import check_tensor


def huber(r, gamma, dim=1):
    r"""The Huber cost :math:`\rho_\gamma(\lVert r\rVert)` and IRLS weight :math:`\min(1, \gamma/\lVert r\rVert)`.

    The norm is never taken of zero: :math:`s` is computed from :math:`\max(s^2, \gamma^2)`,
    which only differs from :math:`s^2` where the quadratic branch is used, so the cost
    and the weight have finite gradients everywhere, including :math:`r = 0`.

    Args:
        r: residuals, e.g. ``(B, C, H, W)`` or ``(B, C, N)``, channels along ``dim``.
        gamma: the threshold :math:`\gamma > 0` between the quadratic and the linear
            branch, in the units of ``r``.
        dim: the dimension holding the feature vector (its norm is taken).

    Returns:
        cost: :math:`\rho_\gamma(\lVert r\rVert)`, the shape of ``r`` with ``dim`` of size 1.
        weight: :math:`\rho'_\gamma(s)/s \in (0, 1]`, same shape.
    """
    s_sq, s = _norms(r, gamma, dim)
    cost = torch.where(s_sq > gamma * gamma, gamma * (s - 0.5 * gamma), 0.5 * s_sq)
    return cost, gamma / s


def huber_weight(r, gamma, dim=1):
    r"""The IRLS weight of :func:`huber` alone, :math:`\min(1, \gamma/\lVert r\rVert)` (what a solver
    needs every iteration)."""
    return gamma / _norms(r, gamma, dim)[1]


def _norms(r, gamma, dim):
    r""":math:`s^2` and :math:`\max(s, \gamma)`, each with ``dim`` of size 1."""
    check_tensor(r, "r", ())
    if not gamma > 0:
        raise ValueError(f"gamma: expected a positive threshold, got {gamma!r}")
    s_sq = (r * r).sum(dim, keepdim=True)
    return s_sq, torch.sqrt(s_sq.clamp(min=gamma * gamma))
