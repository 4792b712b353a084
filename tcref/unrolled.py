r"""The unrolled Gauss-Newton iterations of one level, as one ``torch.autograd.Function``.

Training back-propagates through every iteration of every alignment (``tcref.losses``).
Recorded by autograd, one iteration of ``tcref.gauss_newton.step`` is some forty
operations, a dozen of them on ``(B, C, N)`` tensors, and their backward pass
materialises as many again (expanded sums, zero-filled buffers, accumulations). This
Function runs the forward iterations without a graph and differentiates them by hand,
in reverse, with the chain rule written out below; the ``6 × 6`` part of an iteration,
:math:`T_{k+1} = T_k \exp(-\mathrm{limit}(\mathrm{solve}(H_k, g_k)))`, is small and is
differentiated by autograd, recomputed from the recorded :math:`T_k, H_k, g_k`.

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
:math:`\partial w_\gamma / \partial r` from ``tcref.robust.J_huber_weight``. The sampled
values' gradient :math:`(\bar r, \overline{S_q})` goes through the bilinear sampling
(``aten::grid_sampler_2d_backward``, the backward of ``F.grid_sample``) into the sample points
(and, in one call at the end for all iterations, into the query), then through the projection
and :math:`T_k` into :math:`\bar T_k`,
which is added to the iterate's own gradient and carried to iteration k − 1. The
constants' gradients are sums over the iterations, :math:`\bar P = \sum_k w_k J \bar H_k`, and
:math:`\bar J = \sum_k \bar H_k (w_k P)^\top + \bar g_k p_k^\top` as one product at the end.

Same numbers as autograd through the plain iteration, to rounding
(``tests/test_align.py``: every iterate and the gradients against ``tcref.bench``'s
straightforward solver, and ``gradcheck`` in float64).
"""

import torch
from torch.autograd.function import once_differentiable

from tcref import camera, gauss_newton
from tcref.robust import J_huber_weight

# The entries of tcref.gauss_newton.prepare_level's system that gradients flow through.
DIFFERENTIABLE = ("G_J", "gradient", "J_pixel", "F_r", "query", "p_r", "K_grid", "metric")


def iterate(system, T, iterations, gamma):
    """``iterations`` Gauss-Newton steps from ``T`` ``(B, 4, 4)``: the list of iterates.

    Differentiable with respect to ``T`` and the system's ``DIFFERENTIABLE`` tensors, by
    :class:`UnrolledLevel` when any of them requires a gradient.
    """
    tensors = [system[name] for name in DIFFERENTIABLE]
    if iterations > 0 and torch.is_grad_enabled() and any(x.requires_grad for x in [T, *tensors]):
        constants = {name: x for name, x in system.items() if name not in DIFFERENTIABLE}
        return list(UnrolledLevel.apply(constants, iterations, gamma, T, *tensors).unbind(0))
    iterates = []
    for _ in range(iterations):
        T = gauss_newton.step(system, T, gamma)[0]
        iterates.append(T)
    return iterates


class UnrolledLevel(torch.autograd.Function):
    """``apply(constants, iterations, gamma, T_init, *DIFFERENTIABLE)`` -> iterates ``(K, B, 4, 4)``."""

    @staticmethod
    def forward(ctx, constants, iterations, gamma, T, *tensors):
        system = dict(constants, **dict(zip(DIFFERENTIABLE, tensors)))
        iterates, records = [], []
        for _ in range(iterations):
            T, record = gauss_newton.step(system, T, gamma)
            iterates.append(T)
            records.append(record)
        ctx.system, ctx.records, ctx.gamma = system, records, gamma
        return torch.stack(iterates)

    @staticmethod
    @once_differentiable
    def backward(ctx, d_iterates):
        system, records, gamma = ctx.system, ctx.records, ctx.gamma
        needs = dict(zip(DIFFERENTIABLE, ctx.needs_input_grad[4:]))
        G_J, gradient, J_pixel, F_r, query, p_r, K_grid = (system[name] for name in DIFFERENTIABLE[:-1])
        B, C, N = F_r.shape
        d = {name: torch.zeros_like(system[name]) for name in ("G_J", "gradient", "F_r", "p_r", "K_grid", "metric")
             if needs[name]}
        d_H, d_g, d_sampled = [None] * len(records), [None] * len(records), [None] * len(records)
        jacobian = _update_jacobians(records, system)  # (K, B, 16, 94)
        d_T = torch.zeros_like(d_iterates[0])  # the gradient reaching T_k from the later iterations
        for k in reversed(range(len(records))):
            r = records[k]
            d_inputs = ((d_iterates[k] + d_T).reshape(B, 1, 16) @ jacobian[k])[:, 0]  # (B, 94)
            d_T, d_H[k], d_g[k], d_metric = (x.reshape(shape) for x, shape in zip(
                d_inputs.split((16, 36, 6, 36), 1), ((B, 4, 4), (B, 6, 6), (B, 6), (B, 6, 6))))
            if needs["metric"]:
                d["metric"] += d_metric
            d_weighted_G_J = d_H[k].transpose(1, 2) @ J_pixel  # (B, 6, 2N)
            if needs["G_J"]:
                d["G_J"].reshape(B, 6, 2, N).addcmul_(d_weighted_G_J.reshape(B, 6, 2, N), r["w"][:, :, None])
            d_projected = (d_g[k][:, None] @ J_pixel).reshape(B, 2, 1, N)  # (B, 2, 1, N)
            d_weighted = torch.addcmul(gradient[:, 0] * d_projected[:, 0], gradient[:, 1], d_projected[:, 1])
            if needs["gradient"]:
                d["gradient"].addcmul_(d_projected, r["weighted"][:, None])  # (B, 2, C, N)
            d_w = ((d_weighted_G_J * G_J).reshape(B, 12, N).sum(1, keepdim=True)
                   + (d_weighted * r["residual"]).sum(1, keepdim=True))  # (B, 1, N)
            d_robust = d_w * r["S_q"] * r["valid"]  # (B, 1, N)
            d_residual = torch.addcmul(d_weighted * r["w"], r["residual"],
                                       d_robust * J_huber_weight(r["residual"], gamma))  # (B, C, N)
            d_sampled[k] = torch.cat([d_residual, d_w * r["robust"] * r["valid"]], 1)[:, :, None]  # (B, C+1, 1, N)
            d_points = torch.ops.aten.grid_sampler_2d_backward(  # bilinear, zeros, corners; the points only
                d_sampled[k], query, r["points"], 0, 0, True, [False, True])[1]
            if needs["F_r"]:
                d["F_r"] -= d_residual
            d_xy = d_points[:, 0].transpose(1, 2) / r["z_safe"]  # (B, 2, N)
            d_z = -(d_xy * r["grid"]).sum(1, keepdim=True) * (r["z"] >= camera.MIN_DEPTH)  # (B, 1, N)
            d_p_q = torch.cat([d_xy, d_z], 1)  # (B, 3, N)
            d_M = d_p_q @ p_r.transpose(1, 2)  # (B, 3, 4)
            d_T[:, :3] += K_grid.transpose(1, 2) @ d_M
            if needs["p_r"]:
                d["p_r"] += r["M"].transpose(1, 2) @ d_p_q  # (B, 4, N)
            if needs["K_grid"]:
                d["K_grid"] += d_M @ r["T"][:, :3].transpose(1, 2)  # (B, 3, 3)
        if needs["J_pixel"]:  # sum_k d_H_k (w_k G_J)^T + d_g_k projected_k^T, one product
            d["J_pixel"] = torch.cat(d_H + [torch.stack(d_g, 2)], 2) @ torch.cat(
                [r["weighted_G_J"] for r in records] + [r["projected"].transpose(1, 2) for r in records], 1)
        if needs["query"]:  # the query's gradient of all K iterations, one call: K rows of sample points
            d["query"] = torch.ops.aten.grid_sampler_2d_backward(
                torch.cat(d_sampled, 2), query, torch.cat([r["points"] for r in records], 1), 0, 0, True,
                [True, False])[0]
        return (None, None, None, d_T, *(d.get(name) for name in DIFFERENTIABLE))


def _update_jacobians(records, system):
    r"""The Jacobians of every iteration's :math:`T_{k+1} = ` ``update(T_k, H_k, g_k, metric)``, by one
    batched autograd call: ``(K, B, 16, 16 + 36 + 6 + 36)``, the rows the entries of :math:`T_{k+1}`,
    the columns those of :math:`T_k, H_k, g_k` and the metric (row-major).

    The recorded inputs of all K iterations, repeated 16 times, are one batch; the vector-Jacobian
    product with the 16 unit cotangents gives the 16 rows. The iterations are then chained in
    reverse with one ``(1, 16) × (16, 94)`` product each, instead of differentiating the ~40 small
    operations of ``update`` once per iteration.
    """
    K, (B, C, N) = len(records), system["F_r"].shape
    inputs = [torch.stack([r[name] for r in records]) for name in ("T", "H", "g")]  # (K, B, ...) each
    inputs.append(system["metric"].expand(K, B, 6, 6))
    with torch.enable_grad():
        leaves = [x.detach().reshape(1, K * B, *x.shape[2:]).expand(16, -1, *x.shape[2:]).reshape(
            16 * K * B, *x.shape[2:]).requires_grad_(True) for x in inputs]  # (16 K B, ...)
        T_next = gauss_newton.update(*leaves, system["max_step"])  # (16 K B, 4, 4)
        unit = torch.eye(16, dtype=T_next.dtype, device=T_next.device)[:, None].expand(16, K * B, 16)
        grads = torch.autograd.grad(T_next, leaves, unit.reshape(16 * K * B, 4, 4))
    return torch.cat([x.reshape(16, K, B, -1) for x in grads], -1).permute(1, 2, 0, 3)  # (K, B, 16, 94)
