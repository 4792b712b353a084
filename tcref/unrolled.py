r"""The unrolled Gauss-Newton iterations of one level, as one ``torch.autograd.Function``.

Training back-propagates through every iteration of every alignment (``tcref.losses``).
Recorded by autograd, one level is a dozen tensor operations to prepare its system
(``tcref.gauss_newton.prepare_level``) and some forty per iteration, and their backward
pass as many again, each a pass over memory or a few microseconds of overhead on 6×6
tensors. On the CPU, :class:`UnrolledLevel` runs a level from its inputs (features,
saliency, depth, intrinsics) through all its iterations without a graph, and
differentiates them by hand, in reverse, with the chain rule below, both as the compiled
loops of ``tcref.kernels``; the ``6 × 6`` part of an iteration,
:math:`T_{k+1} = T_k \exp(-\mathrm{limit}(\mathrm{solve}(H_k, g_k)))`, is differentiated
analytically there too, from the recorded :math:`T_k, H_k, g_k` (``tcref.kernels._update``:
its Jacobian ``(16, 58)`` with respect to :math:`T_k, H_k, g_k`). On other devices, and
where the depth or the intrinsics need a gradient, autograd differentiates
``tcref.gauss_newton`` itself.

**The forward pass** (``tcref.kernels``), per pixel :math:`u` with depth: the constants
:math:`\nabla F_r(u)` ``(C, 2)``, :math:`J_u = J_{\text{pixel}}(P_u)` ``(2, 6)`` (:math:`P_u` the point), and
:math:`A_u = J_u^\top G_u J_u` with :math:`G_u = \nabla F_r(u)^\top \nabla F_r(u)` (so that
:math:`(\nabla F_r J_u)^\top (\nabla F_r J_u) = A_u`, 21 numbers whatever ``C``); every
iteration, the residual :math:`r_u = F_q(u') - F_r(u)`, its projection
:math:`p_u = \nabla F_r(u)^\top r_u` ``(2,)``, the weight :math:`w_u = S_r(u)\, S_q(u')\,
w_\gamma(r_u)` (0 unless valid), and

.. math::
    H_k = \sum_u w_u A_u, \qquad g_k = \sum_u w_u J_u^\top p_u .

**Backward of iteration k** (a bar is the gradient of the loss, :math:`\bar x = \partial L /
\partial x`). From :math:`\bar H_k` (symmetrised) and :math:`\bar g_k`:

.. math::
    \bar w_u &= \langle \bar H_k, A_u \rangle + (J_u \bar g_k)^\top p_u, \qquad
    \bar p_u = w_u\, J_u \bar g_k, \qquad
    \bar r_u = \nabla F_r(u)\, \bar p_u + \bar w_u\, S_r(u)\, S_q(u')\, f_u\, r_u, \\
    \overline{S_r(u)} &\mathrel{+}= \bar w_u\, S_q(u')\, w_\gamma(r_u), \qquad
    \overline{S_q(u')} = \bar w_u\, S_r(u)\, w_\gamma(r_u), \qquad
    \overline{\nabla F_r(u)} \mathrel{+}= r_u \bar p_u^\top, \qquad
    \bar A_u \mathrel{+}= w_u \bar H_k,

with :math:`\partial w_\gamma / \partial r = f\, r^\top` for the weight :math:`w_\gamma = \min(1, \gamma/s)` of
``tcref.robust``, :math:`s = \lVert r \rVert`, :math:`f = -\gamma / s^3` for :math:`s \ge \gamma` and
0 below (the linear branch's derivative at :math:`s = \gamma`, as autograd takes it through the
clamp). The sampled values' gradient :math:`(\bar r, \overline{S_q})` goes through the bilinear
sampling (the adjoint of ``F.grid_sample``) into the query's four neighbours and into the
sample point :math:`u'`, then through the projection and :math:`T_k` into :math:`\bar T_k`,
which is added to the iterate's own gradient and carried to iteration k − 1; :math:`\bar F_r(u)`
receives :math:`-\bar r_u`. After the last (first) iteration, :math:`\bar A_u = \sum_k w_{u,k}
\bar H_k` gives :math:`\bar G_u = J_u \bar A_u J_u^\top`, hence :math:`\overline{\nabla F_r(u)}
\mathrel{+}= 2 \nabla F_r(u) \bar G_u`, and the adjoint of the central differences carries
:math:`\overline{\nabla F_r}` into :math:`\bar F_r`.

Same numbers as autograd through the torch form, to rounding (``tests/test_align.py``:
every iterate and the gradients against it and against ``tcref.bench``'s straightforward
solver, and ``gradcheck`` in float64).
"""

import torch
from torch.autograd.function import once_differentiable

from tcref import gauss_newton, kernels


def compiled(F_r, D_r, K_r, K_q):
    """Whether the compiled loops of ``tcref.kernels`` run this level: CPU tensors, float32 or float64,
    images of at least 2×2 pixels, and no gradient asked of the depth or the intrinsics (the loops
    differentiate with respect to the features, the saliency and ``T_init``)."""
    return (F_r.device.type == "cpu" and F_r.dtype in (torch.float32, torch.float64) and min(F_r.shape[-2:]) >= 2
            and not (torch.is_grad_enabled() and any(x.requires_grad for x in (D_r, K_r, K_q))))


def iterate(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T, iterations, gamma, backend="auto"):
    """``iterations`` Gauss-Newton steps of one level from ``T`` ``(B, 4, 4)``: the list of iterates.

    The arguments are ``tcref.align.align``'s, checked and cast to one dtype and device.
    Differentiable with respect to the features, the saliency and ``T``: on the CPU by
    :class:`UnrolledLevel` (``tcref.kernels``), elsewhere (and for gradients of the depth or
    the intrinsics) by autograd through ``tcref.gauss_newton.step``.
    """
    if iterations == 0:
        return []
    if backend == "compiled" and not compiled(F_r, D_r, K_r, K_q):
        raise ValueError("backend='compiled': the compiled loops need CPU float32/float64 tensors of at least "
                         "2x2 pixels and no gradient of the depth or intrinsics; use backend='auto' or 'reference'")
    if backend == "reference" or not compiled(F_r, D_r, K_r, K_q):
        system = gauss_newton.prepare_level(F_r, S_r, D_r, K_r, F_q, S_q, K_q)
        iterates = []
        for _ in range(iterations):
            T = gauss_newton.step(system, T, gamma)
            iterates.append(T)
        return iterates
    images = (F_r, S_r, F_q, S_q)
    if torch.is_grad_enabled() and any(x.requires_grad for x in (T, *images)):
        return list(UnrolledLevel.apply(iterations, gamma, D_r, K_r, K_q, T, *images).unbind(0))
    images = (_pixel_major(F_r), S_r, _pixel_major(F_q), S_q)
    return list(_forward(iterations, gamma, D_r, K_r, K_q, T, *images)[0].unbind(0))


def _numpy(*tensors):
    return [x.detach().contiguous().numpy() for x in tensors]


def _pixel_major(x):
    """``(B, C, H, W)`` -> ``(B, H, W, C)``, contiguous (a view of a channels-last tensor, else a copy)."""
    return x.detach().permute(0, 2, 3, 1).contiguous()


def _forward(iterations, gamma, D_r, K_r, K_q, T, F_r, S_r, F_q, S_q):
    """:func:`tcref.kernels.level_forward` on pixel-major features ``F_r``, ``F_q`` ``(B, H, W, C)``
    (:func:`_pixel_major`): the iterates ``(K, B, 4, 4)``, ``H_k`` ``(K, B, 6, 6)``, ``g_k`` ``(K, B, 6)``,
    the step metric ``(B, 6, 6)`` and the step limit (pixels)."""
    B, H, W, _ = F_r.shape
    iterates, Hs, gs = (T.new_empty((iterations, B) + shape) for shape in ((4, 4), (6, 6), (6,)))
    metric, max_step = T.new_empty(B, 6, 6), gauss_newton.MAX_STEP * max(H, W)
    kernels.level_forward(*_numpy(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T),
                          float(max_step), float(gamma), iterates.numpy(), Hs.numpy(), gs.numpy(), metric.numpy())
    return iterates, Hs, gs, metric, max_step


class UnrolledLevel(torch.autograd.Function):
    """``apply(iterations, gamma, D_r, K_r, K_q, T_init, F_r, S_r, F_q, S_q)`` -> iterates ``(K, B, 4, 4)``."""

    @staticmethod
    def forward(ctx, iterations, gamma, D_r, K_r, K_q, T, F_r, S_r, F_q, S_q):
        F_r, F_q = _pixel_major(F_r), _pixel_major(F_q)  # (B, H, W, C), kept for the backward
        iterates, Hs, gs, metric, ctx.max_step = _forward(iterations, gamma, D_r, K_r, K_q, T, F_r, S_r, F_q, S_q)
        ctx.gamma = gamma
        ctx.save_for_backward(D_r, K_r, K_q, T, F_r, S_r, F_q, S_q, iterates, Hs, gs, metric)
        return iterates

    @staticmethod
    @once_differentiable
    def backward(ctx, d_iterates):
        D_r, K_r, K_q, T, F_r, S_r, F_q, S_q, iterates, Hs, gs, metric = ctx.saved_tensors
        d_T = torch.zeros(T.shape, dtype=T.dtype)
        # the features' gradients written pixel-major, (B, H, W, C), and returned as (B, C, H, W) views
        d_F_r, d_F_q, d_S_r, d_S_q = (torch.empty(x.shape, dtype=x.dtype) for x in (F_r, F_q, S_r, S_q))
        kernels.level_backward(*_numpy(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T), float(ctx.max_step), float(ctx.gamma),
                               *_numpy(iterates, Hs, gs, metric, d_iterates), d_T.numpy(),
                               d_F_r.numpy(), d_S_r.numpy(), d_F_q.numpy(), d_S_q.numpy())
        d_images = (d_F_r.permute(0, 3, 1, 2), d_S_r, d_F_q.permute(0, 3, 1, 2), d_S_q)
        needs = ctx.needs_input_grad
        return (None, None, None, None, None, d_T if needs[5] else None,
                *(d if need else None for d, need in zip(d_images, needs[6:])))
