r"""The compiled backend: a level's unrolled Gauss-Newton iterations as one ``torch.autograd.Function``.

Training back-propagates through every iteration of every alignment (``tcref.losses``).
Recorded by autograd, a level of ``tcref.align.reference_iterations`` is a few tensor
operations to prepare and a dozen per iteration, and their backward pass as many again,
each a pass over memory or a few microseconds of overhead on 6×6 tensors. On the CPU,
:class:`UnrolledLevel` runs a level from its inputs (features, saliency, depth, intrinsics)
through all its iterations without a graph, and differentiates them by hand, in reverse,
with the chain rule below, both as the compiled loops of ``tcref.compiled``; the ``6 × 6``
part of an iteration, :math:`T_{k+1} = T_k \exp(-\mathrm{limit}(\mathrm{solve}(H_k, g_k)))`,
is differentiated analytically there too, from the recorded :math:`T_k, H_k, g_k`
(``tcref.compiled.update``: its Jacobian ``(16, 58)`` with respect to :math:`T_k, H_k, g_k`).
``tcref.align`` runs this backend for ``backend="compiled"``, and for ``"auto"`` where
:func:`supports` says it can; elsewhere (other devices, gradients of the depth or the
intrinsics) the reference. The backward pass is not itself differentiable: a second
derivative (``create_graph=True``) raises an error that names ``backend="reference"``.

**The forward pass** (``tcref.compiled``), per pixel :math:`u` with depth: the constants
:math:`\nabla F_r(u)` ``(C, 2)``, the pixel Jacobian :math:`J_{\text{pixel}}(p_u)` ``(2, 6)``
(:math:`p_u` the point), so that :math:`J_u = \nabla F_r(u)\, J_{\text{pixel}}`, and
:math:`A_u = J_u^\top J_u = J_{\text{pixel}}^\top G_u J_{\text{pixel}}` with
:math:`G_u = \nabla F_r(u)^\top \nabla F_r(u)` (21 numbers whatever ``C``); every
iteration, the residual :math:`r_u = F_q(u') - F_r(u)`, the projected residual
:math:`\hat r_u = \nabla F_r(u)^\top r_u` ``(2,)``, the weight :math:`w_u = S_r(u)\, S_q(u')\,
w_\gamma(r_u)` (0 unless valid), and

.. math::
    H_k = \sum_u w_u A_u, \qquad g_k = \sum_u w_u J_u^\top r_u = \sum_u w_u J_{\text{pixel}}^\top \hat r_u .

**Backward of iteration k** (a bar is the gradient of the loss, :math:`\bar x = \partial L /
\partial x`). From :math:`\bar H_k` (symmetrised) and :math:`\bar g_k`:

.. math::
    \bar w_u &= \langle \bar H_k, A_u \rangle + (J_{\text{pixel}} \bar g_k)^\top \hat r_u, \qquad
    \bar{\hat r}_u = w_u\, J_{\text{pixel}} \bar g_k, \qquad
    \bar r_u = \nabla F_r(u)\, \bar{\hat r}_u + \bar w_u\, S_r(u)\, S_q(u')\, f_u\, r_u, \\
    \overline{S_r(u)} &\mathrel{+}= \bar w_u\, S_q(u')\, w_\gamma(r_u), \qquad
    \overline{S_q(u')} = \bar w_u\, S_r(u)\, w_\gamma(r_u), \qquad
    \overline{\nabla F_r(u)} \mathrel{+}= r_u \bar{\hat r}_u^\top, \qquad
    \bar A_u \mathrel{+}= w_u \bar H_k,

with :math:`\partial w_\gamma / \partial r = f\, r^\top` for the weight :math:`w_\gamma = \min(1, \gamma/s)` of
``tcref.robust``, :math:`s = \lVert r \rVert`, :math:`f = -\gamma / s^3` for :math:`s \ge \gamma` and
0 below (the linear branch's derivative at :math:`s = \gamma`, as autograd takes it through the
clamp). The sampled values' gradient :math:`(\bar r, \overline{S_q})` goes through the bilinear
sampling (the adjoint of ``F.grid_sample``) into the query's four neighbours and into the
sample point :math:`u'`, then through the projection and :math:`T_k` into :math:`\bar T_k`,
which is added to the iterate's own gradient and carried to iteration k − 1; :math:`\bar F_r(u)`
receives :math:`-\bar r_u`. After the last (first) iteration, :math:`\bar A_u = \sum_k w_{u,k}
\bar H_k` gives :math:`\bar G_u = J_{\text{pixel}} \bar A_u J_{\text{pixel}}^\top`, hence
:math:`\overline{\nabla F_r(u)} \mathrel{+}= 2 \nabla F_r(u) \bar G_u`, and the adjoint of the central
differences carries :math:`\overline{\nabla F_r}` into :math:`\bar F_r`.

Same numbers as autograd through the reference, to rounding (``tests/test_unrolled.py``:
every iterate and the gradients, ``gradcheck`` in float64, degenerate inputs).
"""

import torch

from tcref import camera, se3, solver, warp
from tcref.compiled.level import Settings, level_backward, level_forward


def supports(F_r, D_r, K_r, K_q):
    """Whether the compiled loops can run this level: CPU tensors, float32 or float64, images of at least
    2×2 pixels, and no gradient asked of the depth or the intrinsics (the loops differentiate with respect
    to the features, the saliency and ``T_init``)."""
    return (F_r.device.type == "cpu" and F_r.dtype in (torch.float32, torch.float64) and min(F_r.shape[-2:]) >= 2
            and not (torch.is_grad_enabled() and any(x.requires_grad for x in (D_r, K_r, K_q))))


def loop_settings(gamma, height, width):
    """The constants of the loops (``tcref.compiled.level.Settings``), read from their home modules now."""
    return Settings(gamma=float(gamma), max_step=float(solver.MAX_STEP * max(height, width)),
                    damping=float(solver.DAMPING), min_depth=float(camera.MIN_DEPTH),
                    inside_tolerance=float(warp.INSIDE_TOLERANCE), small_angle=float(se3._SMALL_ANGLE[torch.float64]))


def iterate(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T, iterations, gamma):
    """``iterations`` Gauss-Newton steps of one level from ``T`` ``(B, 4, 4)``, compiled: the list of iterates.

    The arguments are ``tcref.align.align``'s, checked and cast to one dtype and device.
    Differentiable (once) with respect to the features, the saliency and ``T``, by
    :class:`UnrolledLevel`. Raises ``ValueError`` where :func:`supports` is false.
    """
    if not supports(F_r, D_r, K_r, K_q):
        raise ValueError("backend='compiled': the compiled loops need CPU float32/float64 tensors of at least "
                         "2x2 pixels and no gradient of the depth or intrinsics; use backend='auto' or 'reference'")
    if iterations == 0:
        return []
    images = (F_r, S_r, F_q, S_q)
    if torch.is_grad_enabled() and any(x.requires_grad for x in (T, *images)):
        return list(UnrolledLevel.apply(iterations, gamma, D_r, K_r, K_q, T, *images).unbind(0))
    images = (_pixel_major(F_r), S_r, _pixel_major(F_q), S_q)
    return list(_forward(iterations, loop_settings(gamma, *F_r.shape[-2:]), D_r, K_r, K_q, T, *images)[0].unbind(0))


def _numpy(*tensors):
    return [x.detach().contiguous().numpy() for x in tensors]


def _pixel_major(x):
    """``(B, C, H, W)`` -> ``(B, H, W, C)``, contiguous (a view of a channels-last tensor, else a copy)."""
    return x.detach().permute(0, 2, 3, 1).contiguous()


def _forward(iterations, settings, D_r, K_r, K_q, T, F_r, S_r, F_q, S_q):
    """``tcref.compiled.level.level_forward`` on pixel-major features ``F_r``, ``F_q`` ``(B, H, W, C)``
    (:func:`_pixel_major`) with the ``Settings`` ``settings``: the iterates ``(K, B, 4, 4)``, ``H_k``
    ``(K, B, 6, 6)``, ``g_k`` ``(K, B, 6)`` and the step metric ``(B, 6, 6)``."""
    B = F_r.shape[0]
    iterates, Hs, gs = (T.new_empty((iterations, B) + shape) for shape in ((4, 4), (6, 6), (6,)))
    metric = T.new_empty(B, 6, 6)
    level_forward(*_numpy(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T), settings, iterates.numpy(), Hs.numpy(), gs.numpy(),
                  metric.numpy())
    return iterates, Hs, gs, metric


class UnrolledLevel(torch.autograd.Function):
    """``apply(iterations, gamma, D_r, K_r, K_q, T_init, F_r, S_r, F_q, S_q)`` -> iterates ``(K, B, 4, 4)``."""

    @staticmethod
    def forward(ctx, iterations, gamma, D_r, K_r, K_q, T, F_r, S_r, F_q, S_q):
        ctx.settings = loop_settings(gamma, *F_r.shape[-2:])
        F_r, F_q = _pixel_major(F_r), _pixel_major(F_q)  # (B, H, W, C), kept for the backward
        iterates, Hs, gs, metric = _forward(iterations, ctx.settings, D_r, K_r, K_q, T, F_r, S_r, F_q, S_q)
        ctx.save_for_backward(D_r, K_r, K_q, T, F_r, S_r, F_q, S_q, iterates, Hs, gs, metric)
        return iterates

    @staticmethod
    def backward(ctx, d_iterates):
        if torch.is_grad_enabled():  # create_graph=True: a second derivative was asked for
            raise RuntimeError("a second derivative through the compiled solver (create_graph=True): its backward "
                               "pass is not differentiable; use backend='reference' in tcref.align")
        D_r, K_r, K_q, T, F_r, S_r, F_q, S_q, iterates, Hs, gs, metric = ctx.saved_tensors
        d_T = torch.zeros(T.shape, dtype=T.dtype)
        # the features' gradients written pixel-major, (B, H, W, C), and returned as (B, C, H, W) views
        d_F_r, d_F_q, d_S_r, d_S_q = (torch.empty(x.shape, dtype=x.dtype) for x in (F_r, F_q, S_r, S_q))
        level_backward(*_numpy(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T), ctx.settings,
                       *_numpy(iterates, Hs, gs, metric, d_iterates), d_T.numpy(),
                       d_F_r.numpy(), d_S_r.numpy(), d_F_q.numpy(), d_S_q.numpy())
        d_images = (d_F_r.permute(0, 3, 1, 2), d_S_r, d_F_q.permute(0, 3, 1, 2), d_S_q)
        needs = ctx.needs_input_grad
        return (None, None, None, None, None, d_T if needs[5] else None,
                *(d if need else None for d, need in zip(d_images, needs[6:])))
