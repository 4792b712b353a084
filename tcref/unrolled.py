r"""The unrolled Gauss-Newton iterations of one level, as one ``torch.autograd.Function``.

Training back-propagates through every iteration of every alignment (``tcref.losses``).
Recorded by autograd, one iteration of ``tcref.gauss_newton.step`` is some forty tensor
operations, and their backward pass as many again, each a pass over memory or a few
microseconds of overhead on 6×6 tensors. On the CPU, :class:`UnrolledLevel` runs a level's
iterations forward without a graph and differentiates them by hand, in reverse, with the
chain rule below, both as the compiled loops of ``tcref.kernels``; the ``6 × 6`` part of an
iteration, :math:`T_{k+1} = T_k \exp(-\mathrm{limit}(\mathrm{solve}(H_k, g_k)))`, is
differentiated by autograd, for all iterations at once, recomputed from the recorded
:math:`T_k, H_k, g_k` (:func:`_update_jacobians`). On other devices autograd differentiates
``tcref.gauss_newton.step`` itself.

**Backward of iteration k** (shapes ``(B, ·, N)``, per pixel :math:`u`; a bar is the
gradient of the loss, :math:`\bar x = \partial L / \partial x`; :math:`J` is
:math:`S_r J_{\text{pixel}}` and :math:`P = G J_{\text{pixel}}`, the factors of
``tcref.gauss_newton``, so that :math:`H = \sum_u J_u^\top w_u P_u` and
:math:`g = \sum_u J_u^\top p_u`). From :math:`\bar H_k` and :math:`\bar g_k`:

.. math::
    \bar w_u &= \langle J_u \bar H_k, P_u \rangle + \bar r_w{}_u^\top r_u, \qquad
    \bar p_u = J_u\, \bar g_k, \qquad
    \bar r_w{}_u = \nabla F_r(u)\, \bar p_u, \\
    \bar r_u &= w_u\, \bar r_w{}_u + \bar w_u\, S_q(u')\, [u\ \text{valid}]\,
               \frac{\partial w_\gamma}{\partial r_u}, \qquad
    \overline{S_q(u')} = \bar w_u\, w_\gamma(r_u)\, [u\ \text{valid}],

with :math:`r_w = w\, r` (``weighted``), :math:`p` (``projected``) and
:math:`\partial w_\gamma / \partial r = f\, r^\top` for the weight :math:`w_\gamma = \min(1, \gamma/s)` of
``tcref.robust``, :math:`s = \lVert r \rVert`, with :math:`f = -\gamma / s^3` for :math:`s \ge \gamma` and
0 below (the linear branch's derivative at :math:`s = \gamma`, as autograd takes it through the
clamp). The sampled
values' gradient :math:`(\bar r, \overline{S_q})` goes through the bilinear sampling
(the adjoint of ``F.grid_sample``) into the query's four neighbours and into the sample
point, then through the projection and :math:`T_k` into :math:`\bar T_k`,
which is added to the iterate's own gradient and carried to iteration k − 1. The
constants' gradients are sums over the iterations, :math:`\bar P = \sum_k w_k J \bar H_k`, and
:math:`\bar J = \sum_k \bar H_k (w_k P)^\top + \bar g_k p_k^\top`, one product per iteration.

Same numbers as autograd through the plain iteration, to rounding
(``tests/test_align.py``: every iterate and the gradients against ``tcref.bench``'s
straightforward solver, and ``gradcheck`` in float64).
"""

import torch
from torch.autograd.function import once_differentiable

from tcref import gauss_newton, kernels

# The entries of tcref.gauss_newton.prepare_level's system that gradients flow through.
DIFFERENTIABLE = ("G_J", "gradient", "J_pixel", "F_r", "query", "p_r", "K_grid", "metric")


def compiled(system):
    """Whether the compiled loops of ``tcref.kernels`` run this system: CPU tensors, float32 or float64."""
    F_r = system["F_r"]
    return F_r.device.type == "cpu" and F_r.dtype in (torch.float32, torch.float64)


def iterate(system, T, iterations, gamma):
    """``iterations`` Gauss-Newton steps from ``T`` ``(B, 4, 4)``: the list of iterates.

    Differentiable with respect to ``T`` and the system's ``DIFFERENTIABLE`` tensors: on the
    CPU by :class:`UnrolledLevel` (``tcref.kernels``), elsewhere by autograd through
    ``tcref.gauss_newton.step``.
    """
    if iterations == 0:
        return []
    if not compiled(system):
        iterates = []
        for _ in range(iterations):
            T = gauss_newton.step(system, T, gamma)
            iterates.append(T)
        return iterates
    tensors = [system[name] for name in DIFFERENTIABLE]
    if torch.is_grad_enabled() and any(x.requires_grad for x in [T, *tensors]):
        constants = {name: x for name, x in system.items() if name not in DIFFERENTIABLE}
        return list(UnrolledLevel.apply(constants, iterations, gamma, T, *tensors).unbind(0))
    return list(_forward(_arrays(system, T), system, T, iterations, gamma)[0].unbind(0))


# Layouts the compiled loops read: per pixel, its numbers side by side. name -> permutation of the system's tensor.
PIXEL_MAJOR = {"p_r": (0, 2, 1), "F_r": (0, 2, 1), "gradient": (0, 3, 1, 2), "query": (0, 2, 3, 1)}


def _arrays(system, T):
    """The system and ``T`` as the contiguous numpy arrays of ``tcref.kernels``: ``p_r`` ``(B, N, 4)``,
    ``F_r`` ``(B, N, C)``, ``gradient`` ``(B, N, 2, C)``, ``query`` ``(B, H_q, W_q, C+1)``, the others as they are."""
    arrays = {name: system[name].detach().permute(PIXEL_MAJOR.get(name, tuple(range(system[name].dim())))).contiguous()
              .numpy() for name in ("p_r", "K_grid", "F_r", "gradient", "J_pixel", "G_J", "metric", "query")}
    arrays["bound"] = system["bound"].detach().reshape(2).contiguous().numpy()
    arrays["T_init"] = T.detach().contiguous().numpy()
    return arrays


def _forward(a, system, T, iterations, gamma):
    """:func:`tcref.kernels.level_forward` on the arrays ``a`` of :func:`_arrays`: the iterates
    ``(K, B, 4, 4)``, ``H_k`` ``(K, B, 6, 6)``, ``g_k``."""
    B = T.shape[0]
    iterates, H, g = (T.new_empty((iterations, B) + shape) for shape in ((4, 4), (6, 6), (6,)))
    kernels.level_forward(a["T_init"], a["p_r"], a["K_grid"], a["bound"], a["query"], a["F_r"], a["gradient"],
                          a["J_pixel"], a["G_J"], a["metric"], float(system["max_step"]), float(gamma),
                          iterates.numpy(), H.numpy(), g.numpy())
    return iterates, H, g


class UnrolledLevel(torch.autograd.Function):
    """``apply(constants, iterations, gamma, T_init, *DIFFERENTIABLE)`` -> iterates ``(K, B, 4, 4)``."""

    @staticmethod
    def forward(ctx, constants, iterations, gamma, T, *tensors):
        system = dict(constants, **dict(zip(DIFFERENTIABLE, tensors)))
        a = _arrays(system, T)
        iterates, H, g = _forward(a, system, T, iterations, gamma)
        ctx.system, ctx.gamma, ctx.arrays, ctx.solved = system, gamma, a, (T.detach(), iterates, H, g)
        return iterates

    @staticmethod
    @once_differentiable
    def backward(ctx, d_iterates):
        system, gamma, a, (T, iterates, H, g) = ctx.system, ctx.gamma, ctx.arrays, ctx.solved
        jacobians = _update_jacobians(torch.cat([T[None], iterates[:-1]]), H, g, system)  # (K, B, 16, 94)
        d = {name: torch.zeros(a[name].shape, dtype=T.dtype) for name in DIFFERENTIABLE}  # in the arrays' layouts
        d_T = torch.zeros_like(T, memory_format=torch.contiguous_format)
        kernels.level_backward(a["T_init"], a["p_r"], a["K_grid"], a["bound"], a["query"], a["F_r"], a["gradient"],
                               a["J_pixel"], a["G_J"], float(gamma), iterates.numpy(), jacobians.contiguous().numpy(),
                               d_iterates.contiguous().numpy(), d_T.numpy(), d["p_r"].numpy(), d["K_grid"].numpy(),
                               d["query"].numpy(), d["F_r"].numpy(), d["gradient"].numpy(), d["J_pixel"].numpy(),
                               d["G_J"].numpy(), d["metric"].numpy())
        for name, order in PIXEL_MAJOR.items():  # back to the system's layouts (views)
            d[name] = d[name].permute(tuple(order.index(i) for i in range(len(order))))
        needs = ctx.needs_input_grad[4:]
        return (None, None, None, d_T if ctx.needs_input_grad[3] else None,
                *(d[name] if need else None for name, need in zip(DIFFERENTIABLE, needs)))


def _update_jacobians(T, H, g, system):
    r"""The Jacobians of every iteration's :math:`T_{k+1} = ` ``update(T_k, H_k, g_k, metric)``, by one
    batched autograd call: ``(K, B, 16, 16 + 36 + 6 + 36)``, the rows the entries of :math:`T_{k+1}`,
    the columns those of :math:`T_k, H_k, g_k` and the metric (row-major).

    The inputs of all K iterations (``T, H, g``: ``(K, B, ...)``), repeated 16 times, are one batch;
    the vector-Jacobian product with the 16 unit cotangents gives the 16 rows. The backward pass
    chains the iterations with one ``(1, 16) × (16, 94)`` product each, instead of differentiating
    the ~40 small operations of ``update`` once per iteration.
    """
    K, B = T.shape[:2]
    inputs = [T, H, g, system["metric"].detach().expand(K, B, 6, 6)]
    with torch.enable_grad():
        leaves = [x.detach().reshape(1, K * B, *x.shape[2:]).expand(16, -1, *x.shape[2:]).reshape(
            16 * K * B, *x.shape[2:]).requires_grad_(True) for x in inputs]  # (16 K B, ...)
        T_next = gauss_newton.update(*leaves, system["max_step"])  # (16 K B, 4, 4)
        unit = torch.eye(16, dtype=T_next.dtype, device=T_next.device)[:, None].expand(16, K * B, 16)
        grads = torch.autograd.grad(T_next, leaves, unit.reshape(16 * K * B, 4, 4))
    return torch.cat([x.reshape(16, K, B, -1) for x in grads], -1).permute(1, 2, 0, 3)  # (K, B, 16, 94)
