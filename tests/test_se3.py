"""tcref.se3 against scipy's matrix exponential and logarithm, group identities, gradients.

Tolerances: float64 results agree with scipy to 1e-9 (observed ~1e-14); float32 to
2e-6 absolute on unit-sized twists (a few ulps of the entries).
"""

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from tcref import se3

EDGE_ANGLES = [0.0, 1e-12, 1e-8, 1e-5, 3e-3, math.pi - 1e-2, math.pi - 1e-4, math.pi - 1e-6]
TOLERANCE = {torch.float64: 1e-9, torch.float32: 2e-6}


def random_twists(n, angles=None, dtype=torch.float64, seed=0):
    """``(n, 6)`` twists with unit-normal translations and the given rotation angles."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    if angles is None:
        angles = torch.rand(n, generator=g, dtype=torch.float64) * math.pi
    w = axis * torch.as_tensor(angles, dtype=torch.float64).reshape(-1, 1)
    return torch.cat([v, w], -1).to(dtype)


def scipy_exp(xi):
    return torch.from_numpy(scipy.linalg.expm(se3.hat(xi.double()).numpy()))


def test_hat_vee_roundtrip_and_cross_product():
    xi = random_twists(5)
    assert torch.equal(se3.vee(se3.hat(xi)), xi)
    w, p = torch.randn(2, 4, 3, dtype=torch.float64)
    assert torch.allclose(se3.skew(w) @ p[..., None], torch.cross(w, p, dim=-1)[..., None])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_exp_matches_scipy_expm_on_random_twists(dtype):
    xi = random_twists(64, dtype=dtype)
    T = se3.exp(xi).double()
    for i in range(len(xi)):
        assert (T[i] - scipy_exp(xi[i])).abs().max() < TOLERANCE[dtype]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("theta", EDGE_ANGLES)
def test_exp_and_log_at_edge_angles(theta, dtype):
    xi = random_twists(4, angles=[theta] * 4, seed=1)
    for x in xi:
        T_ref = scipy_exp(x)
        assert (se3.exp(x.to(dtype)).double() - T_ref).abs().max() < TOLERANCE[dtype]
        # log is checked against the twist that made T (expm is exact), and against
        # scipy's logm where logm itself is accurate (away from pi, where it is ill-posed).
        assert (se3.log(T_ref.to(dtype)).double() - x).abs().max() < 10 * TOLERANCE[dtype]
        if theta < 3:
            xi_logm = se3.vee(torch.from_numpy(np.real(scipy.linalg.logm(T_ref.numpy()))))
            assert (se3.log(T_ref) - xi_logm).abs().max() < 1e-9


def test_log_matches_scipy_logm_on_random_poses():
    xi = random_twists(64, angles=torch.rand(64, dtype=torch.float64) * 3.0, seed=2)
    T = se3.exp(xi)
    for i in range(len(xi)):
        xi_logm = se3.vee(torch.from_numpy(np.real(scipy.linalg.logm(T[i].numpy()))))
        assert (se3.log(T[i]) - xi_logm).abs().max() < 1e-9


def test_log_at_exactly_pi_is_a_logarithm():
    R = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # pi about x
    w = se3.so3_log(R)
    assert torch.allclose(w.abs(), torch.tensor([math.pi, 0, 0], dtype=torch.float64))
    assert torch.allclose(se3.so3_exp(w), R, atol=1e-12)


def test_batched_over_leading_shapes():
    xi = random_twists(12).reshape(3, 4, 6)
    T = se3.exp(xi)
    assert T.shape == (3, 4, 4, 4)
    assert torch.allclose(se3.log(T), xi, atol=1e-12)
    assert se3.adjoint(T).shape == (3, 4, 6, 6)


def test_group_identities():
    T = se3.exp(random_twists(16, seed=3))
    eye = torch.eye(4, dtype=torch.float64)
    assert torch.allclose(T @ se3.inv(T), eye.expand_as(T), atol=1e-12)
    assert torch.allclose(se3.inv(T), torch.linalg.inv(T), atol=1e-12)
    a = random_twists(16, seed=4)
    lhs = T @ se3.exp(a) @ se3.inv(T)
    rhs = se3.exp((se3.adjoint(T) @ a[..., None])[..., 0])
    assert torch.allclose(lhs, rhs, atol=1e-10)


def test_so3_exp_log():
    w = random_twists(32, seed=5)[:, 3:]
    R = se3.so3_exp(w)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(32, dtype=torch.float64))
    assert torch.allclose(se3.so3_log(R), w, atol=1e-10)
    assert torch.allclose(R, se3.exp(torch.cat([torch.zeros_like(w), w], -1))[:, :3, :3])


def test_act_is_matrix_multiplication():
    T = se3.exp(random_twists(3, seed=6))
    p = torch.randn(3, 10, 3, dtype=torch.float64)
    p_h = torch.cat([p, torch.ones(3, 10, 1, dtype=torch.float64)], -1)
    assert torch.allclose(se3.act(T, p), (T @ p_h.transpose(-1, -2)).transpose(-1, -2)[..., :3])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("theta", [0.0, 1e-8, math.pi - 1e-4])
def test_gradients_are_finite_at_edge_angles(theta, dtype):
    xi = random_twists(3, angles=[theta] * 3, dtype=dtype, seed=7).requires_grad_()
    T = se3.exp(xi)
    (grad_exp,) = torch.autograd.grad(T.sum(), xi)
    T_leaf = T.detach().requires_grad_()
    (grad_log,) = torch.autograd.grad(se3.log(T_leaf).sum(), T_leaf)
    assert torch.isfinite(grad_exp).all() and torch.isfinite(grad_log).all()


def test_gradient_of_exp_at_identity_is_the_generators():
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    J = torch.autograd.functional.jacobian(se3.exp, xi)  # (4, 4, 6)
    for k in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[k] = 1
        assert torch.allclose(J[..., k], se3.hat(e))


def test_gradcheck_exp_log_act():
    xi = random_twists(3, seed=8).requires_grad_()
    assert torch.autograd.gradcheck(se3.exp, (xi,))
    xi_small = (1e-3 * random_twists(2, seed=9)).requires_grad_()  # the Taylor branch
    assert torch.autograd.gradcheck(se3.exp, (xi_small,))
    xi_pi = random_twists(2, angles=[math.pi - 0.3] * 2, seed=10)  # the near-pi branch
    for x in (random_twists(3, seed=11), xi_small.detach(), xi_pi):
        T = se3.exp(x).requires_grad_()
        # log is checked on the manifold: perturb through exp so inputs stay rotations.
        assert torch.autograd.gradcheck(lambda d, T=T: se3.log(T.detach() @ se3.exp(d)),
                                        (torch.zeros(len(x), 6, dtype=torch.float64, requires_grad=True),))
    T = se3.exp(random_twists(2, seed=12)).requires_grad_()
    p = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(se3.act, (T, p))


@pytest.mark.parametrize("call, message", [
    (lambda: se3.exp(torch.zeros(4, 5)), "xi: expected shape"),
    (lambda: se3.exp(torch.zeros(6, dtype=torch.int64)), "xi: expected a floating-point"),
    (lambda: se3.log(torch.eye(3)), "T: expected shape"),
    (lambda: se3.act(torch.eye(4), torch.zeros(5, 2)), "p: expected shape"),
    (lambda: se3.hat([0.0] * 6), "xi: expected a torch.Tensor"),
])
def test_bad_input_names_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call()
