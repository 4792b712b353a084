# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
r"""The rigid-body groups SO(3) and SE(3): hat, vee, exp, log, inverse, action, adjoint.

Conventions (used everywhere in tcref):

- **Poses** are ``(..., 4, 4)`` homogeneous matrices. ``T_ab`` is the paper's
  :math:`T_{a,b}`: it maps points from frame *b* to frame *a*, ``p_a = T_ab @ p_b``,
  so adjacent indices cancel: ``T_ab @ T_bc = T_ac``.
- **Twists** are ``xi = (v, w)``, shape ``(..., 6)``, **translation first** (as Sophus,
  lietorch and manif). :math:`\exp(\xi)` is the true SE(3) exponential, with the
  left Jacobian :math:`V` coupling rotation and translation.
- Every function is batched over any leading shape ``...`` and works in float32 and
  float64.
- **Numerics**: exp and log are exact for every rotation angle in :math:`[0, \pi]`.
  The coefficients :math:`\sin\theta/\theta`, :math:`(1-\cos\theta)/\theta^2`, ... are
  0/0 at :math:`\theta = 0`; below a small angle they are replaced by their Taylor
  series, and the division is done on a *safe* input (:math:`\theta := 1`) so that
  the unused branch of ``torch.where`` cannot put a NaN into the backward pass
  ("double where"). Near :math:`\pi` the logarithm reads the rotation axis from the
  symmetric part of :math:`R` instead of the vanishing skew part.

Formulas (Barfoot, *State Estimation for Robotics*, §7.1; Eade, *Lie Groups for
Computer Vision*), with :math:`W = [w]_\times`, :math:`\theta = \|w\|`:

.. math::
    R = I + \frac{\sin\theta}{\theta} W + \frac{1-\cos\theta}{\theta^2} W^2, \qquad
    V = I + \frac{1-\cos\theta}{\theta^2} W + \frac{\theta-\sin\theta}{\theta^3} W^2,
    \qquad \exp(\xi) = \begin{bmatrix} R & V v \\ 0 & 1 \end{bmatrix}.
"""

import functools
import math

import torch

from .checks import check_tensor

# Below these angles (radians) the Taylor series (to theta^6) replace the closed forms.
# There the series' truncation error (~theta^8 / 9!) is far below the cancellation
# error of the closed form (~eps / theta^2); see tcref's tests/test_se3.py for the sweep.
_SMALL_ANGLE = {torch.float64: 0.05, torch.float32: 0.5, torch.float16: 0.5, torch.bfloat16: 0.5}
# so3_log needs the series only to avoid 0/0: theta/sin(theta) is well conditioned.
_LOG_SMALL_ANGLE = 1e-2
# Above this angle so3_log takes the rotation axis from the symmetric part of R.
_NEAR_PI = math.pi - 0.5


def skew(w):
    r"""The skew-symmetric matrix :math:`[w]_\times`, so that ``skew(w) @ p = w × p``.

    Args:
        w: ``(..., 3)``.

    Returns:
        ``(..., 3, 3)``.
    """
    check_tensor(w, "w", (3,))
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(w.shape[:-1] + (3, 3))


def hat(xi):
    r"""The twist matrix :math:`\xi^\wedge = \begin{bmatrix}[w]_\times & v\\0&0\end{bmatrix}`.

    hat: :math:`\mathbb{R}^6 \to \mathfrak{se}(3) \subset \mathbb{R}^{4\times4}`.

    Args:
        xi: ``(..., 6)`` twist ``(v, w)``.

    Returns:
        ``(..., 4, 4)``.
    """
    check_tensor(xi, "xi", (6,))
    X = xi.new_zeros(xi.shape[:-1] + (4, 4))
    X[..., :3, :3] = skew(xi[..., 3:])
    X[..., :3, 3] = xi[..., :3]
    return X


def vee(X):
    r"""The inverse of :func:`hat`: :math:`\mathfrak{se}(3) \to \mathbb{R}^6`.

    Args:
        X: ``(..., 4, 4)``; only the skew part of the rotation block and the
            translation column are read.

    Returns:
        ``(..., 6)`` twist ``(v, w)``.
    """
    check_tensor(X, "X", (4, 4))
    w = torch.stack([X[..., 2, 1], X[..., 0, 2], X[..., 1, 0]], -1)
    return torch.cat([X[..., :3, 3], w], -1)


def _angle_terms(theta_sq, dtype):
    """``theta`` and a flag for the small-angle branch, with a safe ``theta`` there."""
    small = theta_sq < _SMALL_ANGLE[dtype] ** 2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))  # never sqrt(0)
    return theta, small


def _exp_coefficients(w):
    r"""The coefficients A, B, C of R and V as functions of :math:`\theta = \|w\|`, stacked ``(..., 3)``.

    :math:`A = \sin\theta/\theta`, :math:`B = (1-\cos\theta)/\theta^2 = 2\sin^2(\theta/2)/\theta^2`,
    :math:`C = (\theta-\sin\theta)/\theta^3`; below ``_SMALL_ANGLE`` their Taylor series
    (:math:`1 - \theta^2/6 + \theta^4/120 - \theta^6/5040`, :math:`1/2 - \theta^2/24 + \dots`,
    :math:`1/6 - \theta^2/120 + \dots`), all three in one Horner evaluation.
    """
    t2 = (w * w).sum(-1, keepdim=True)  # (..., 1)
    theta, small = _angle_terms(t2, w.dtype)
    taylor, powers = _exp_constants(w.dtype, w.device)[1:]
    sin, half_sin = torch.sin(theta), torch.sin(theta / 2)
    closed = torch.cat([sin, 2 * half_sin * half_sin, theta - sin], -1) / theta ** powers  # (..., 3)
    series = taylor[3]
    for k in (2, 1, 0):
        series = torch.addcmul(taylor[k], series, t2)  # (..., 3)
    return torch.where(small, series, closed)


@functools.cache
def _exp_constants(dtype, device):
    r"""The basis of :math:`\mathfrak{se}(3)` ``(6, 16)`` (``xi @ G`` is ``hat(xi)`` flattened), the
    Taylor coefficients of A, B, C ``(4, 3)`` (row k: the coefficients of :math:`\theta^{2k}`) and
    the powers ``(1, 2, 3)`` of their closed-form denominators; made once per dtype and device,
    never as inference tensors."""
    with torch.inference_mode(False):
        taylor = torch.tensor([[1, 1 / 2, 1 / 6], [-1 / 6, -1 / 24, -1 / 120], [1 / 120, 1 / 720, 1 / 5040],
                               [-1 / 5040, -1 / 40320, -1 / 362880]], dtype=dtype, device=device)
        return (hat(torch.eye(6, dtype=dtype, device=device)).reshape(6, 16), taylor,
                torch.arange(1, 4, dtype=dtype, device=device))


def so3_exp(w):
    r"""Rodrigues' formula :math:`R = \exp([w]_\times) = I + A W + B W^2`.

    Args:
        w: ``(..., 3)`` rotation vector (axis times angle, radians).

    Returns:
        ``(..., 3, 3)`` rotation matrix.
    """
    check_tensor(w, "w", (3,))
    W = skew(w)
    A, B, _ = _exp_coefficients(w)[..., None, None].unbind(-3)  # (..., 1, 1) each
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + A * W + B * (W @ W)


def exp(xi):
    r"""The SE(3) exponential :math:`\exp(\xi) = \begin{bmatrix}R & Vv\\0&1\end{bmatrix}`.

    Computed as the series of the twist matrix :math:`X = \xi^\wedge` that the closed
    forms of R and V sum to: :math:`X^3 = -\theta^2 X` (rotation block :math:`W^3 = -\theta^2 W`,
    translation :math:`W^2 v`), so

    .. math::
        \exp(X) = I + X + B X^2 + C X^3,

    whose rotation block is :math:`I + (1 - C\theta^2) W + B W^2 = I + A W + B W^2` and whose
    translation is :math:`(I + B W + C W^2) v = V v`: two 4×4 products, in few operations
    (the solver calls it every iteration).

    Args:
        xi: ``(..., 6)`` twist ``(v, w)``, translation first.

    Returns:
        ``(..., 4, 4)`` pose.
    """
    check_tensor(xi, "xi", (6,))
    X = (xi @ _exp_constants(xi.dtype, xi.device)[0]).reshape(xi.shape[:-1] + (4, 4))  # hat(xi)
    X2 = X @ X
    _, B, C = _exp_coefficients(xi[..., 3:])[..., None, None].unbind(-3)  # (..., 1, 1) each
    eye = torch.eye(4, dtype=xi.dtype, device=xi.device)
    return torch.addcmul(torch.addcmul(X + eye, B, X2), C, X2 @ X)


def _compose_matrix(R, t):
    """Stack ``R (..., 3, 3)`` and ``t (..., 3)`` into ``(..., 4, 4)``."""
    bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2)


def so3_log(R):
    r"""The SO(3) logarithm: the rotation vector :math:`w` with :math:`\exp([w]_\times) = R`.

    The angle is :math:`\theta = \operatorname{atan2}(\|s\|, c)` with
    :math:`s = \operatorname{vee}(R - R^\top)/2 = \sin\theta\, n` and
    :math:`c = (\operatorname{tr}R - 1)/2 = \cos\theta`, well conditioned at every angle.
    Away from :math:`\pi`, :math:`w = \theta/\sin\theta \cdot s`. Near :math:`\pi`,
    :math:`s \to 0` carries no axis, so the axis :math:`n` is read from
    :math:`(R + R^\top)/2 - cI = (1-c)\,n n^\top` (its largest column), with the sign
    of :math:`s`. At exactly :math:`\pi` both :math:`\pm\pi n` are logarithms.

    Args:
        R: ``(..., 3, 3)`` rotation matrix.

    Returns:
        ``(..., 3)`` rotation vector with :math:`\|w\| \le \pi`.
    """
    check_tensor(R, "R", (3, 3))
    s = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                           R[..., 1, 0] - R[..., 0, 1]], -1)  # (..., 3) = sin(theta) n
    c = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)  # (...,) = cos(theta)
    s_sq = (s * s).sum(-1)
    s_norm = torch.sqrt(torch.where(s_sq > 0, s_sq, torch.ones_like(s_sq)))
    s_norm = torch.where(s_sq > 0, s_norm, torch.zeros_like(s_norm))
    theta = torch.atan2(s_norm, c)  # (...,) in [0, pi]

    # Generic and small angles: w = theta / sin(theta) * s.
    t2 = theta * theta
    small = theta < _LOG_SMALL_ANGLE
    near_pi = theta > _NEAR_PI
    safe_sin = torch.where(small | near_pi, torch.ones_like(theta), torch.sin(theta))
    theta_over_sin = torch.where(small, 1 + t2 / 6 * (1 + t2 * 7 / 60 * (1 + t2 * 31 / 294)),
                                 theta / safe_sin)
    w_generic = theta_over_sin[..., None] * s

    # Near pi: the axis from the symmetric part, column with the largest diagonal.
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    M = 0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * eye  # (..., 3, 3) = (1-c) n n^T
    j = M.diagonal(dim1=-2, dim2=-1).argmax(-1)  # (...,)
    col = torch.gather(M, -1, j[..., None, None].expand(M.shape[:-1] + (1,)))[..., 0]  # (..., 3)
    col_sq = (col * col).sum(-1, keepdim=True)
    safe_col_sq = torch.where(near_pi[..., None], col_sq, torch.ones_like(col_sq))
    axis = col / torch.sqrt(safe_col_sq)
    sign = torch.where((axis * s).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    w_pi = theta[..., None] * sign * axis

    return torch.where(near_pi[..., None], w_pi, w_generic)


def log(T):
    r"""The SE(3) logarithm: the twist :math:`\xi = (v, w)` with :math:`\exp(\xi) = T`.

    :math:`w = \log_{SO(3)}(R)` and :math:`v = V^{-1} t` with
    :math:`V^{-1} = I - \tfrac12 W + D\, W^2`,
    :math:`D = \frac{1}{\theta^2}\big(1 - \frac{\theta \sin\theta}{2(1-\cos\theta)}\big)`
    (Taylor :math:`\tfrac1{12} + \tfrac{\theta^2}{720} + \tfrac{\theta^4}{30240}` near 0;
    finite up to and including :math:`\theta = \pi`).

    Args:
        T: ``(..., 4, 4)`` pose.

    Returns:
        ``(..., 6)`` twist ``(v, w)``, translation first.
    """
    check_tensor(T, "T", (4, 4))
    w = so3_log(T[..., :3, :3])
    W = skew(w)
    t2 = (w * w).sum(-1)[..., None, None]
    theta, small = _angle_terms(t2, T.dtype)
    half = theta / 2
    # theta sin(theta) / (2 (1 - cos theta)) = (theta/2) / tan(theta/2)
    D = torch.where(small, 1 / 12 + t2 / 720 * (1 + t2 / 42 * (1 + t2 / 40)),
                    (1 - half * torch.cos(half) / torch.sin(half)) / theta ** 2)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    V_inv = eye - 0.5 * W + D * (W @ W)
    v = (V_inv @ T[..., :3, 3:])[..., 0]
    return torch.cat([v, w], -1)


def inv(T):
    r"""The inverse pose :math:`T^{-1} = \begin{bmatrix}R^\top & -R^\top t\\0&1\end{bmatrix}`.

    Args:
        T: ``(..., 4, 4)``.

    Returns:
        ``(..., 4, 4)``.
    """
    check_tensor(T, "T", (4, 4))
    Rt = T[..., :3, :3].transpose(-1, -2)
    return _compose_matrix(Rt, -(Rt @ T[..., :3, 3:])[..., 0])


def act(T, p):
    r"""Apply a pose to points: :math:`p' = R p + t`.

    Args:
        T: ``(..., 4, 4)`` pose ``T_ab``.
        p: ``(..., N, 3)`` points in frame *b* (batch shape broadcast with T's).

    Returns:
        ``(..., N, 3)`` the same points in frame *a*.
    """
    check_tensor(T, "T", (4, 4))
    check_tensor(p, "p", (None, 3))
    R, t = T[..., None, :3, :3], T[..., None, :3, 3]  # (..., 1, 3, 3), (..., 1, 3)
    return (R @ p[..., None])[..., 0] + t


def adjoint(T):
    r"""The adjoint :math:`\mathrm{Ad}_T = \begin{bmatrix}R & [t]_\times R\\0 & R\end{bmatrix}`.

    It moves twists between frames: :math:`T \exp(\xi) T^{-1} = \exp(\mathrm{Ad}_T\, \xi)`
    (translation-first ordering).

    Args:
        T: ``(..., 4, 4)``.

    Returns:
        ``(..., 6, 6)``.
    """
    check_tensor(T, "T", (4, 4))
    R, t = T[..., :3, :3], T[..., :3, 3]
    zero = torch.zeros_like(R)
    top = torch.cat([R, skew(t) @ R], -1)
    return torch.cat([top, torch.cat([zero, R], -1)], -2)
