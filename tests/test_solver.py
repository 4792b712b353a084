"""tcref.solver: the damped solve of degenerate systems, the step metric, the step limit."""

import pytest
import torch

from tcref import camera, se3, solver, warp
from tcref.bench import analytic_scene


def test_step_metric_is_the_mean_squared_pixel_motion():
    scene = analytic_scene(batch=2, seed=38)
    delta = 1e-4 * torch.randn(2, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(39))
    J_pixel = warp.J_warp(camera.backproject(scene["D_r"], scene["K"]), scene["K"])  # (B, N, 2, 6)
    predicted = (delta[:, None] @ solver.step_metric(J_pixel, scene["D_r"]) @ delta[..., None]).flatten()
    uv_0, _ = warp.warp_coords(scene["D_r"], scene["K"], scene["K"], se3.exp(0 * delta))
    uv_1, _ = warp.warp_coords(scene["D_r"], scene["K"], scene["K"], se3.exp(delta))
    valid = (scene["D_r"] > 0)[:, 0]
    measured = torch.stack([((uv_1 - uv_0)[b][valid[b]] ** 2).sum(-1).mean() for b in range(2)])
    assert torch.allclose(predicted, measured, rtol=1e-3)


def test_a_system_with_an_infinite_sum_has_a_zero_step_and_a_zero_gradient():
    """The solve of an H that overflowed must not send 0 × NaN back: the system is replaced before it."""
    A = torch.randn(2, 60, 6, generator=torch.Generator().manual_seed(31))
    H = (A.transpose(1, 2) @ A).requires_grad_(True)
    g = torch.randn(2, 6).requires_grad_(True)
    overflowing = H * torch.tensor([1.0, 1e30])[:, None, None] * 1e10  # the second system: past float32's range
    delta = solver.solve(overflowing, g)
    delta.sum().backward()
    assert torch.equal(delta[1], torch.zeros(6)) and torch.equal(H.grad[1], torch.zeros(6, 6))
    assert torch.equal(g.grad[1], torch.zeros(6)) and torch.isfinite(H.grad).all() and g.grad[0].abs().sum() > 0


def test_solve_never_raises_and_is_zero_for_empty_or_non_finite_systems():
    H = torch.zeros(3, 6, 6, dtype=torch.float64)
    H[2] = float("nan")
    g = torch.zeros(3, 6, dtype=torch.float64)
    g[1] = float("inf")
    assert torch.equal(solver.solve(H, g), torch.zeros(3, 6, dtype=torch.float64))
    torch.manual_seed(32)
    for dtype in (torch.float32, torch.float64):  # well conditioned: the damping is invisible
        A = torch.randn(2, 60, 6, dtype=dtype)
        H, g = A.transpose(1, 2) @ A, torch.randn(2, 6, dtype=dtype)
        rtol = 1e-4 if dtype == torch.float32 else 1e-5
        assert torch.allclose(solver.solve(H, g), torch.linalg.solve(H, g), rtol=rtol, atol=0)


def test_the_damping_is_relative_to_the_trace():
    """(H + damping tr(H)/6 I) delta = g, for a damping large enough to see."""
    torch.manual_seed(33)
    A = torch.randn(2, 60, 6, dtype=torch.float64)
    H, g = A.transpose(1, 2) @ A, torch.randn(2, 6, dtype=torch.float64)
    damped = H + 0.5 * H.diagonal(dim1=1, dim2=2).sum(1)[:, None, None] / 6 * torch.eye(6, dtype=torch.float64)
    assert torch.allclose(solver.solve(H, g, damping=0.5), torch.linalg.solve(damped, g), rtol=1e-12, atol=0)
    assert not torch.allclose(solver.solve(H, g, damping=0.5), solver.solve(H, g), rtol=1e-3)


@pytest.mark.parametrize("scale", [0.5, 3.0])
def test_limit_step_shortens_only_long_steps(scale):
    """A step of RMS motion scale * max_pixels comes back unchanged below the limit, and shortened to it
    (along itself) above."""
    torch.manual_seed(34)
    A = torch.randn(1, 10, 6, dtype=torch.float64)
    metric = A.transpose(1, 2) @ A / 10
    delta = torch.randn(1, 6, dtype=torch.float64)
    rms = (delta[:, None] @ metric @ delta[..., None]).sqrt().flatten()
    limited = solver.limit_step(delta, metric, max_pixels=(rms / scale).item())
    assert torch.allclose(limited, delta if scale <= 1 else delta / scale, rtol=1e-12, atol=0)
