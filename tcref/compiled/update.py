r"""The 6×6 part of a compiled iteration: the step from :math:`H, g`, the pose update, and its Jacobian.

:func:`update` is ``T exp(-limit_step(solve(H, g)))`` of ``tcref.solver`` for one pose, in
float64: the damped solve by Gaussian elimination with partial pivoting (:func:`eliminate`,
LAPACK's ``getrf`` algorithm), the trust region (:func:`limited_step`) and the SE(3)
exponential of ``tcref.se3`` (:func:`exp_coefficients`, :func:`hat`). Given an array for it,
it also writes its Jacobian ``(16, 58)`` with respect to :math:`T, H, g`, analytically, which
the backward loop of ``tcref.compiled.level`` chains. Every constant (the damping, the step
limit, the small-angle threshold) is an argument. Tested against autograd through
``tcref.solver`` and ``tcref.se3`` (``torch.func.jacrev``) in ``tests/test_kernels.py``.
"""

import math

import numpy as np

from tcref.compiled.jit import jit


@jit
def product(A, B):
    """``A @ B`` for small float64 matrices, as a plain loop: numba's ``@`` calls BLAS, and the code it generates
    for that took most of this module's compile time (``tcref/compiled/README.md``)."""
    out = np.zeros((A.shape[0], B.shape[1]))
    for i in range(A.shape[0]):
        for k in range(A.shape[1]):
            for j in range(B.shape[1]):
                out[i, j] += A[i, k] * B[k, j]
    return out


@jit
def eliminate(A, X):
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


@jit
def solve(H, g, damping, with_inverse):
    r"""``tcref.solver.solve`` of one system ``(6, 6)``, ``(6,)`` (float64): :math:`\delta`, whether
    it is differentiable (a filled system and a finite step; else :math:`\delta = 0` with zero gradient),
    and, if ``with_inverse``, :math:`(H + \lambda I)^{-1}` ``(6, 6)`` (else zeros)."""
    trace = H[0, 0] + H[1, 1] + H[2, 2] + H[3, 3] + H[4, 4] + H[5, 5]
    delta, inverse = np.zeros(6), np.zeros((6, 6))
    if not trace > 0:  # an empty system (or a NaN trace)
        return delta, False, inverse
    A = H.copy()
    for i in range(6):
        A[i, i] += damping / 6 * trace
    X = np.zeros((6, 7 if with_inverse else 1))  # g, then the identity
    for i in range(6):
        X[i, 0] = g[i]
        if with_inverse:
            X[i, 1 + i] = 1.0
    Y = eliminate(A, X)
    total = 0.0
    for i in range(6):
        total += Y[i, 0]
    if not np.isfinite(total):
        return delta, False, inverse
    for i in range(6):
        delta[i] = Y[i, 0]
        if with_inverse:
            for j in range(6):
                inverse[i, j] = Y[i, 1 + j]
    return delta, True, inverse


@jit
def exp_coefficients(theta_sq, small_angle):
    r"""``B, C`` of ``tcref.se3.exp`` (:math:`(1 - \cos\theta)/\theta^2`, :math:`(\theta - \sin\theta)/\theta^3`)
    and their derivatives with respect to :math:`t = \theta^2`. Below ``small_angle`` (radians) the values are
    ``tcref.se3``'s series; the derivatives are series (to :math:`t^7`) below 1 rad, where the closed forms
    lose digits to cancellation."""
    if theta_sq < small_angle * small_angle:  # the series of tcref.se3 (theta^0 .. theta^6)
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


@jit
def hat(xi):
    r""":math:`\xi^\wedge` ``(4, 4)`` of a twist ``(v, w)`` ``(6,)``."""
    X = np.zeros((4, 4))
    X[0, 1], X[0, 2], X[1, 2] = -xi[5], xi[4], -xi[3]
    X[1, 0], X[2, 0], X[2, 1] = xi[5], -xi[4], xi[3]
    X[0, 3], X[1, 3], X[2, 3] = xi[0], xi[1], xi[2]
    return X


@jit
def limited_step(H, g, metric, max_step, damping, with_jacobian):
    r""":math:`\delta` = ``limit_step(solve(H, g))`` (float64, ``metric`` ``(6, 6)``) and, if
    ``with_jacobian``, :math:`\partial\delta / \partial (H, g)` ``(6, 42)`` (the 36 entries of H
    row-major, then g): with :math:`A = H + \lambda I`, :math:`\lambda = \epsilon\,\mathrm{tr}(H)/6`,
    :math:`\partial\delta_0/\partial g = A^{-1}` and :math:`\partial\delta_0/\partial H_{ij} =
    -A^{-1}_{:i}\,\delta_{0,j} - [i = j]\,(\epsilon/6)\,A^{-1}\delta_0`; then the trust region's
    :math:`\delta = s\,\delta_0`, :math:`s = (\max(1, \delta_0^\top M \delta_0 / d^2))^{-1/2}`."""
    delta, differentiable, inverse = solve(H, g, damping, with_jacobian)
    squared = 0.0
    for i in range(6):
        for j in range(6):
            squared += delta[i] * metric[i, j] * delta[j]
    ratio = squared / (max_step * max_step)
    scale = 1 / math.sqrt(max(ratio, 1.0))
    jacobian = np.zeros((6, 42))
    if with_jacobian and differentiable:
        d_delta = np.zeros((6, 6))  # d delta / d delta_0
        for i in range(6):
            d_delta[i, i] = scale
        if ratio >= 1.0:  # the clamp passes its gradient at equality, as torch's
            d_scale = product(metric + metric.T, delta.reshape(6, 1))  # (6, 1), times the factor below
            for i in range(6):
                for j in range(6):
                    d_delta[i, j] += delta[i] * (-0.5 * ratio ** -1.5 / (max_step * max_step) * d_scale[j, 0])
        d_g = product(d_delta, inverse)  # (6, 6)
        damped = product(d_g, delta.reshape(6, 1))  # (6, 1), times damping / 6
        for r in range(6):
            for i in range(6):
                for j in range(6):
                    jacobian[r, 6 * i + j] = -d_g[r, i] * delta[j]
                jacobian[r, 7 * i] -= damping / 6 * damped[r, 0]
                jacobian[r, 36 + i] = d_g[r, i]
    step = np.empty(6)
    for i in range(6):
        step[i] = delta[i] * scale
    return step, jacobian


@jit
def update(T, H, g, metric, max_step, damping, small_angle, T_next, jacobian=None):
    r"""One pose's step, ``T_next = T exp(-limit_step(solve(H, g)))`` (``tcref.solver``), float64.

    ``T`` ``(4, 4)`` (float64, as every argument: one compiled specialisation), ``H`` ``(6, 6)``, ``g`` ``(6,)``,
    ``metric`` ``(6, 6)`` and ``max_step`` (pixels) of
    ``limit_step``, ``damping`` of ``solve``, ``small_angle`` of :func:`exp_coefficients`; ``T_next``
    ``(4, 4)`` is written. If ``jacobian`` ``(16, 58)`` is given, it is written too: the
    derivatives of the 16 entries of ``T_next`` (row-major) with respect to those of ``T``, ``H``
    and ``g``, analytically: :math:`\partial T_{\text{next}} / \partial \xi_a = T\, \partial
    \exp(X) / \partial \xi_a` with :math:`\exp(X) = I + X + B X^2 + C X^3` (``tcref.se3.exp``),
    :math:`\partial X / \partial \xi_a = G_a` the generators, and :math:`B, C` functions of
    :math:`\theta^2`.
    """
    delta, d_delta = limited_step(H, g, metric, max_step, damping, jacobian is not None)
    xi = np.empty(6)
    for i in range(6):
        xi[i] = -delta[i]
    theta_sq = xi[3] * xi[3] + xi[4] * xi[4] + xi[5] * xi[5]
    B, C, d_B, d_C = exp_coefficients(theta_sq, small_angle)
    X = hat(xi)
    X2 = product(X, X)
    X3 = product(X2, X)
    E = np.empty((4, 4))  # exp(X) = I + X + B X^2 + C X^3 (tcref.se3.exp)
    for i in range(4):
        for j in range(4):
            E[i, j] = ((1.0 if i == j else 0.0) + X[i, j]) + B * X2[i, j] + C * X3[i, j]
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
    d_T_d_xi = np.zeros((16, 6))
    unit = np.zeros(6)
    for a in range(6):
        unit[:] = 0.0
        unit[a] = 1.0
        G = hat(unit)
        GX, XG, GX2, XGX, X2G = product(G, X), product(X, G), product(G, X2), product(product(X, G), X), product(X2, G)
        d_E = np.empty((4, 4))
        for i in range(4):
            for j in range(4):
                d_E[i, j] = G[i, j] + B * (GX[i, j] + XG[i, j]) + C * (GX2[i, j] + XGX[i, j] + X2G[i, j])
                if a >= 3:  # d theta^2 / d xi_a = 2 xi_a
                    d_E[i, j] += 2 * xi[a] * (d_B * X2[i, j] + d_C * X3[i, j])
        d_E = product(T, d_E)
        for i in range(4):
            for j in range(4):
                d_T_d_xi[4 * i + j, a] = d_E[i, j]
    d_T_d_delta = product(d_T_d_xi, d_delta)
    for i in range(16):
        for j in range(42):
            jacobian[i, 16 + j] = -d_T_d_delta[i, j]  # xi = -delta
