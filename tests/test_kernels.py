"""tcref.compiled, on its own: the 6×6 update and its analytic Jacobian, the per-pixel constants.

The update (``tcref.compiled.update``) against ``tcref.solver`` and ``tcref.se3`` in torch, its
Jacobian ``(16, 58)`` against ``torch.func.jacrev`` of the same, float64, for small and large
rotations, a binding step limit and another damping; the constants of a level
(``tcref.compiled.pixels.constants``) against ``tcref.align.reference_jacobian``. Tolerances:
values 1e-12, Jacobians 1e-9 relative to their largest entry.
"""

import numpy as np
import pytest
import torch

from tcref import align, camera, se3, solver, unrolled, warp
from tcref.compiled import level, pixels, update

SMALL_ANGLE = unrolled.loop_settings(align.GAMMA, 1, 1).small_angle


def reference_update(T, H, g, metric, max_step, damping):
    """``T exp(-limit_step(solve(H, g)))`` in torch, for one pose."""
    delta = solver.limit_step(solver.solve(H[None], g[None], damping), metric[None], max_step)  # (1, 6)
    return T @ se3.exp(-delta)[0]


def system(seed, angle):
    """A pose, a well-conditioned ``H``, a ``g`` whose step turns by about ``angle`` radians, a metric."""
    generator = torch.Generator().manual_seed(seed)
    A = torch.randn(3, 30, 6, generator=generator, dtype=torch.float64)
    H, metric = A[0].T @ A[0], A[1].T @ A[1] / 30
    delta = torch.randn(6, generator=generator, dtype=torch.float64)
    delta[3:] *= angle / delta[3:].norm()
    T = se3.exp(0.3 * torch.randn(1, 6, generator=generator, dtype=torch.float64))[0]
    return T, H, H @ delta, metric


def compiled_update(T, H, g, metric, max_step, damping, small_angle=SMALL_ANGLE):
    T_next, jacobian = np.empty((4, 4)), np.empty((16, 58))
    update.update(T.numpy(), H.numpy(), g.numpy(), metric.numpy(), max_step, damping, small_angle, T_next, jacobian)
    return torch.from_numpy(T_next), torch.from_numpy(jacobian)


@pytest.mark.parametrize("angle", [1e-3, 0.3, 1.5])  # exp's series, the closed form with series slopes, closed form
@pytest.mark.parametrize("damping", [solver.DAMPING, 0.5])
@pytest.mark.parametrize("limited", [False, True])
def test_update_and_its_jacobian_follow_autograd(angle, damping, limited):
    T, H, g, metric = system(seed=60, angle=angle)
    delta = solver.solve(H[None], g[None], damping)[0]
    rms = (delta @ metric @ delta).sqrt().item()
    max_step = 0.5 * rms if limited else 2 * rms  # the trust region binds, or not
    T_next, jacobian = compiled_update(T, H, g, metric, max_step, damping)
    assert torch.allclose(T_next, reference_update(T, H, g, metric, max_step, damping), atol=1e-12, rtol=0)
    expected = torch.func.jacrev(reference_update, argnums=(0, 1, 2))(T, H, g, metric, max_step, damping)
    expected = torch.cat([d.reshape(16, -1) for d in expected], 1)  # (16, 16 + 36 + 6)
    assert (jacobian - expected).abs().max() <= 1e-9 * expected.abs().max()


def test_an_empty_system_leaves_the_pose_and_has_no_gradient_of_H_and_g():
    T, H, g, metric = system(seed=61, angle=0.1)
    T_next, jacobian = compiled_update(T, torch.zeros(6, 6, dtype=torch.float64), torch.zeros(6, dtype=torch.float64),
                                       metric, 40.0, solver.DAMPING)
    assert torch.equal(T_next, T)
    assert torch.equal(jacobian[:, :16], torch.eye(16, dtype=torch.float64)) and not jacobian[:, 16:].any()


def test_the_update_uses_the_small_angle_threshold_it_is_given():
    """At 0.9 rad the series (to theta^6) of exp is 1e-7 from the closed form: a threshold above the angle
    changes the pose; the default one gives tcref.se3.exp."""
    T, H, g, metric = system(seed=62, angle=0.9)
    closed_form, _ = compiled_update(T, H, g, metric, 1e9, solver.DAMPING)
    series, _ = compiled_update(T, H, g, metric, 1e9, solver.DAMPING, small_angle=1.0)
    assert torch.allclose(closed_form, reference_update(T, H, g, metric, 1e9, solver.DAMPING), atol=1e-14, rtol=0)
    assert (series - closed_form).abs().max() > 1e-9


def test_constants_are_the_blocks_of_the_reference_jacobian():
    """A_u = J_u^T J_u (its 21 upper entries), the pixel Jacobian, the points and the step metric of a level."""
    torch.manual_seed(63)
    B, C, H, W = 2, 3, 6, 8
    F_r, S_r = torch.rand(B, C, H, W, dtype=torch.float64), torch.rand(B, 1, H, W, dtype=torch.float64)
    D_r = torch.rand(B, 1, H, W, dtype=torch.float64) + 1
    D_r[1, 0, 2, 3] = 0
    K = torch.tensor([[6.0, 0, 3.5], [0, 6.0, 2.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3).contiguous()
    J = align.reference_jacobian(F_r, D_r, K)  # (B, N, C, 6)
    JTJ = J.transpose(2, 3) @ J  # (B, N, 6, 6)
    p = camera.backproject(D_r, K)  # (B, N, 3)
    J_pixel = warp.J_warp(p, K) * (D_r.reshape(B, -1, 1, 1) > 0)  # (B, N, 2, 6)
    metric = solver.step_metric(J_pixel, D_r)
    features = F_r.permute(0, 2, 3, 1).contiguous().numpy()  # (B, H, W, C)
    for b in range(B):
        c, _ = level.allocate(H * W, C, np.float64)
        M = pixels.constants(features[b].reshape(H * W, C), S_r.numpy(), D_r.numpy(), K.numpy(), b, camera.MIN_DEPTH,
                             c.gradient, c.G, c.points, c.J_pixel, c.A, c.S)
        upper = JTJ[b][:, pixels.UPPER[:, 0], pixels.UPPER[:, 1]].T  # (21, N)
        assert torch.allclose(torch.from_numpy(c.A), upper, atol=1e-12, rtol=0)
        assert torch.allclose(torch.from_numpy(c.J_pixel), J_pixel[b].permute(1, 2, 0), atol=1e-12, rtol=0)
        assert torch.allclose(torch.from_numpy(c.points), p[b].T * (D_r[b].reshape(1, -1) > 0), atol=1e-12, rtol=0)
        assert torch.allclose(torch.from_numpy(M), metric[b], atol=1e-12, rtol=0)

