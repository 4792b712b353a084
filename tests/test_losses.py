"""tcref.losses against the formulas computed with scipy's logm; zeros; gradients.

Tolerances: float64 values agree with scipy to 1e-9; gradcheck in float64 with its
default tolerances, at twists away from the L1 norm's kinks (no component at 0).
"""

import numpy as np
import pytest
import scipy.linalg
import torch

from tcref import se3
from tcref.losses import total_loss, transform_accuracy_loss, transform_consistency_loss


def random_poses(n, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return se3.exp(scale * torch.randn(n, 6, generator=g, dtype=torch.float64))


def scipy_l1_log(M):
    """:math:`\\|\\log M\\|_1` with scipy: logm, then read the twist off the se(3) matrix."""
    X = scipy.linalg.logm(M).real
    return np.abs([X[0, 3], X[1, 3], X[2, 3], X[2, 1], X[0, 2], X[1, 0]]).sum()


def test_losses_match_scipy_logm():
    T_r0_r1, T_q_r1, T_q_r0, T_r1_r0 = (random_poses(8, seed) for seed in range(4))
    consistency = transform_consistency_loss(T_q_r0=T_q_r0, T_q_r1=T_q_r1, T_r0_r1=T_r0_r1)
    accuracy = transform_accuracy_loss(T_r1_r0=T_r1_r0, T_r0_r1=T_r0_r1)
    assert consistency.shape == accuracy.shape == (8,)
    for i in range(8):
        A, B, C, D = (T[i].numpy() for T in (T_r0_r1, T_q_r1, T_q_r0, T_r1_r0))
        assert abs(consistency[i].item() - scipy_l1_log(A @ np.linalg.inv(B) @ C)) < 1e-9
        assert abs(accuracy[i].item() - scipy_l1_log(A @ D)) < 1e-9


def consistent_triplet(n=4, seed=0):
    """Ground-truth poses of r0, r1, q in a world frame, and the relative poses they imply."""
    T_w_r0, T_w_r1, T_w_q = (random_poses(n, seed + k, scale=2.0) for k in range(3))
    return (se3.inv(T_w_r0) @ T_w_r1, se3.inv(T_w_q) @ T_w_r1, se3.inv(T_w_q) @ T_w_r0,
            se3.inv(T_w_r1) @ T_w_r0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_zero_on_consistent_inputs_with_finite_gradients(dtype):
    T_r0_r1, T_q_r1, T_q_r0, T_r1_r0 = (T.to(dtype) for T in consistent_triplet())
    T_q_r1.requires_grad_(True)
    tolerance = {torch.float64: 1e-10, torch.float32: 1e-4}[dtype]
    consistency = transform_consistency_loss(T_q_r0=T_q_r0, T_q_r1=T_q_r1, T_r0_r1=T_r0_r1)
    assert consistency.abs().max() < tolerance
    assert transform_accuracy_loss(T_r1_r0=T_r1_r0, T_r0_r1=T_r0_r1).abs().max() < tolerance
    consistency.sum().backward()
    assert torch.isfinite(T_q_r1.grad).all()
    # float64 relative poses (the dataset's) with float32 estimates (the solver's) promote to float64
    assert transform_accuracy_loss(T_r1_r0=T_r1_r0.float(), T_r0_r1=T_r0_r1.double()).dtype == torch.float64


def test_nonzero_when_one_estimate_is_off():
    T_r0_r1, T_q_r1, T_q_r0, _ = consistent_triplet()
    offset = torch.tensor([0.3, 0, 0, 0, 0, 0], dtype=torch.float64)
    # T_r0_r1 T_q_r1^-1 (T_q_r0 exp(offset)) = exp(offset): 0.3 m, no rotation
    loss = transform_consistency_loss(T_q_r0=T_q_r0 @ se3.exp(offset), T_q_r1=T_q_r1, T_r0_r1=T_r0_r1)
    assert torch.allclose(loss, torch.full_like(loss, 0.3), atol=1e-9)


def test_gradcheck_with_respect_to_twists():
    g = torch.Generator().manual_seed(5)
    xis = [(0.5 * torch.randn(3, 6, generator=g, dtype=torch.float64)).requires_grad_() for _ in range(3)]

    def consistency(a, b, c):
        return transform_consistency_loss(T_q_r0=se3.exp(c), T_q_r1=se3.exp(b), T_r0_r1=se3.exp(a))

    def accuracy(a, b):
        return transform_accuracy_loss(T_r1_r0=se3.exp(b), T_r0_r1=se3.exp(a))

    assert torch.autograd.gradcheck(consistency, xis)
    assert torch.autograd.gradcheck(accuracy, xis[:2])


def iterates(seed, k=5, n=2):
    """``k`` random (B, 4, 4) poses as a list, as an alignment returns them."""
    return list(random_poses(k * n, seed, scale=0.3).reshape(k, n, 4, 4).unbind(0))


def named(T_r0_r1, q_r0, q_r1, r1_r0):
    """``total_loss``'s keyword arguments."""
    return dict(T_r0_r1=T_r0_r1, iterates_q_r0=q_r0, iterates_q_r1=q_r1, iterates_r1_r0=r1_r0)


def test_total_loss_is_the_sum_of_eq_final_loss():
    T_r0_r1 = random_poses(2, 10)
    q_r0, q_r1, r1_r0 = iterates(1), iterates(2), iterates(3)
    out = total_loss(**named(T_r0_r1, q_r0, q_r1, r1_r0), lam=10.0)
    expected = sum(transform_consistency_loss(T_q_r0=q_r0[-1], T_q_r1=q_r1[k], T_r0_r1=T_r0_r1)
                   + transform_consistency_loss(T_q_r0=q_r0[k], T_q_r1=q_r1[-1], T_r0_r1=T_r0_r1)
                   + 10.0 * transform_accuracy_loss(T_r1_r0=r1_r0[k], T_r0_r1=T_r0_r1) for k in range(5))
    assert torch.allclose(out["total"], expected, atol=1e-12)
    assert torch.allclose(out["final_accuracy"], transform_accuracy_loss(T_r1_r0=r1_r0[-1], T_r0_r1=T_r0_r1))
    vo = total_loss(**named(T_r0_r1, None, None, r1_r0), lam=10.0)
    assert set(vo) == {"total", "accuracy", "final_accuracy"}
    assert torch.allclose(vo["total"], 10 * out["accuracy"])
    with pytest.raises(ValueError, match="both"):
        total_loss(**named(T_r0_r1, q_r0, None, r1_r0))


def test_every_loss_takes_its_poses_by_name_only():
    """A positional call could swap the two query estimates (or their lists) silently: it is a TypeError."""
    T = random_poses(2, 10)
    for call in (lambda: transform_consistency_loss(T, T, T), lambda: transform_accuracy_loss(T, T),
                 lambda: total_loss(T, [T], [T], [T])):
        with pytest.raises(TypeError, match="positional"):
            call()


def test_final_estimates_detached_by_default():
    T_r0_r1 = random_poses(2, 10)
    xi = (0.3 * torch.randn(2, 2, 6, dtype=torch.float64)).requires_grad_()

    def consistency_q_r1(detach_final):
        q_r0 = [se3.exp(xi[0]), se3.exp(xi[1])]  # the last one is T*_q_r0
        out = total_loss(**named(T_r0_r1, q_r0, iterates(2, k=2), iterates(3, k=2)), detach_final=detach_final)
        return out["consistency_q_r1"]  # depends on the q-r0 alignment only through T*_q_r0

    assert not consistency_q_r1(True).requires_grad
    (grad,) = torch.autograd.grad(consistency_q_r1(False).sum(), xi)
    assert grad[0].abs().sum() == 0 and grad[1].abs().sum() > 0


def test_gradient_reaches_every_network_parameter_through_the_solver():
    """Total loss → three pyramid alignments → network: every trainable parameter gets a
    finite, non-zero gradient. Small images of a textured plane, the query offset."""
    from tcref.align import align_pyramid
    from tcref.net import FeatureSaliencyNet

    torch.manual_seed(0)
    B, H, W = 1, 32, 48
    net = FeatureSaliencyNet(widths=(4, 4, 8, 8, 8)).double()
    K = torch.tensor([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    depth = torch.full((B, 1, H, W), 5.0, dtype=torch.float64)
    images = torch.rand(3 * B, 3, H, W, dtype=torch.float64)  # r0, r1, q
    T_r0_r1 = se3.exp(torch.tensor([[0.2, 0, 0.1, 0, 0.02, 0]], dtype=torch.float64))
    features, saliency = net(images)
    F = [[f[i * B:(i + 1) * B] for f in features] for i in range(3)]
    S = [[s[i * B:(i + 1) * B] for s in saliency] for i in range(3)]
    iterations = (2, 2, 2, 2)
    q_r0 = align_pyramid(F[0], S[0], depth, K, F[2], S[2], K, iterations=iterations)
    q_r1 = align_pyramid(F[1], S[1], depth, K, F[2], S[2], K, iterations=iterations)
    r1_r0 = align_pyramid(F[0], S[0], depth, K, F[1], S[1], K, iterations=iterations)
    assert len(q_r0) == len(q_r1) == len(r1_r0) == sum(iterations)
    total_loss(**named(T_r0_r1, q_r0, q_r1, r1_r0), lam=10.0)["total"].sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
