"""tcref.robust: the Huber cost against torch.nn.functional.huber_loss, its IRLS weight, r = 0.

Tolerances: float64, 1e-12 (the formulas are the same up to rounding).
"""

import pytest
import torch
import torch.nn.functional as F

from tcref.robust import huber, huber_weight


def test_cost_is_torch_huber_loss_of_the_norm():
    torch.manual_seed(0)
    r = torch.randn(4, 16, 5, 7, dtype=torch.float64) * torch.logspace(-3, 0, 7, dtype=torch.float64)
    for gamma in (0.05, 0.3, 2.0):
        cost, weight = huber(r, gamma)
        norm = r.norm(dim=1, keepdim=True)
        expected = F.huber_loss(norm, torch.zeros_like(norm), delta=gamma, reduction="none")
        assert cost.shape == weight.shape == (4, 1, 5, 7)
        assert torch.allclose(cost, expected, atol=1e-12, rtol=0)
        assert (norm > gamma).any() and (norm < gamma).any()  # both branches are exercised


def test_single_channel_is_elementwise_huber_loss():
    r = torch.linspace(-1, 1, 101, dtype=torch.float64).reshape(1, 1, 101)
    cost, _ = huber(r, 0.25)
    assert torch.allclose(cost, F.huber_loss(r, torch.zeros_like(r), delta=0.25, reduction="none"), atol=1e-14)


def test_weight_is_derivative_over_norm_and_gives_the_irls_gradient():
    """w = rho'(s)/s, so d rho(||r||)/dr = w r: the IRLS normal equations have the true gradient."""
    torch.manual_seed(1)
    r = (torch.randn(3, 4, 50, dtype=torch.float64) * 0.3).requires_grad_(True)
    cost, weight = huber(r, 0.2)
    (gradient,) = torch.autograd.grad(cost.sum(), r)
    assert torch.allclose(gradient, weight.detach() * r.detach(), atol=1e-12)
    s = r.detach().norm(dim=1, keepdim=True)
    assert torch.allclose(weight, torch.where(s <= 0.2, 1.0, 0.2 / s), atol=1e-12)
    assert torch.equal(huber_weight(r, 0.2), weight)


def test_finite_gradients_at_zero_residual():
    r = torch.zeros(2, 3, 4, dtype=torch.float64, requires_grad=True)
    cost, weight = huber(r, 0.1)
    assert torch.equal(cost, torch.zeros_like(cost)) and torch.equal(weight, torch.ones_like(weight))
    for output in (cost, weight):
        (gradient,) = torch.autograd.grad(output.sum(), r, retain_graph=True)
        assert torch.isfinite(gradient).all() and (gradient == 0).all()


def test_gradcheck_both_branches():
    torch.manual_seed(2)
    r = (torch.randn(2, 3, 6, dtype=torch.float64) * 0.2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: huber(x, 0.15), (r,))


@pytest.mark.parametrize("gamma", [0.0, -1.0])
def test_non_positive_gamma_is_an_error(gamma):
    with pytest.raises(ValueError, match="gamma"):
        huber(torch.zeros(1, 1, 2), gamma)
