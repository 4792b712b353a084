"""tcref.warp: bilinear sampling against a brute-force loop, warping, its pose Jacobian."""

import pytest
import torch

from tcref import camera, se3, warp


def brute_force_bilinear(image, x, y):
    """One bilinear sample with explicit corner weights; zero outside the image."""
    C, H, W = image.shape
    x0, y0 = int(torch.floor(x)), int(torch.floor(y))
    out = torch.zeros(C, dtype=image.dtype)
    for yy, xx in ((y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)):
        weight = (1 - abs(x - xx)) * (1 - abs(y - yy))
        if 0 <= xx < W and 0 <= yy < H:
            out += weight * image[:, yy, xx]
    return out


def test_sample_matches_brute_force_loop():
    torch.manual_seed(0)
    image = torch.rand(2, 3, 5, 7, dtype=torch.float64)
    uv = torch.rand(2, 4, 6, 2, dtype=torch.float64) * torch.tensor([8.0, 6.0], dtype=torch.float64) - 0.8
    out = warp.sample(image, uv)
    for b in range(2):
        for i in range(4):
            for j in range(6):
                expected = brute_force_bilinear(image[b], uv[b, i, j, 0], uv[b, i, j, 1])
                assert torch.allclose(out[b, :, i, j], expected, atol=1e-12)


def test_sample_at_pixel_centres_is_the_image():
    image = torch.rand(1, 2, 4, 5, dtype=torch.float64)
    grid = camera.pixel_grid(4, 5, torch.float64).reshape(1, 4, 5, 2)
    assert torch.allclose(warp.sample(image, grid), image, atol=1e-12)


def scene(B=2, H=12, W=16, dtype=torch.float64):
    torch.manual_seed(1)
    depth = torch.rand(B, 1, H, W, dtype=dtype) * 3 + 2
    K = torch.tensor([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]], dtype=dtype).expand(B, 3, 3)
    T_q_r = se3.exp(0.05 * torch.randn(B, 6, dtype=dtype))
    return depth, K, T_q_r


def test_warp_coords_against_a_per_pixel_loop():
    depth, K, T_q_r = scene()
    uv, valid = warp.warp_coords(depth, K, K, T_q_r)
    fx, cx, cy = K[0, 0, 0], K[0, 0, 2], K[0, 1, 2]
    for b, y, x in [(0, 0, 0), (1, 5, 9), (1, 11, 15)]:
        d = depth[b, 0, y, x]
        p = torch.stack([(x - cx) / fx * d, (y - cy) / fx * d, d, torch.ones((), dtype=d.dtype)])
        q = T_q_r[b] @ p
        expected = torch.stack([fx * q[0] / q[2] + cx, fx * q[1] / q[2] + cy])
        assert torch.allclose(uv[b, y, x], expected)
        inside = 0 <= expected[0] <= 15 and 0 <= expected[1] <= 11
        assert bool(valid[b, 0, y, x]) == bool(inside)


def test_identity_warp_is_the_pixel_grid_and_valid_marks_invalid_depth():
    depth, K, _ = scene()
    depth[0, 0, 3, 4] = 0
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    uv, valid = warp.warp_coords(depth, K, K, eye)
    grid = camera.pixel_grid(12, 16, torch.float64).reshape(1, 12, 16, 2).expand(2, -1, -1, -1)
    assert torch.allclose(uv[valid[:, 0]], grid[valid[:, 0]])
    assert not valid[0, 0, 3, 4] and valid.sum() == 2 * 12 * 16 - 1


def test_points_behind_the_query_are_invalid():
    depth, K, _ = scene(B=1)
    behind = se3.exp(torch.tensor([[0, 0, -10.0, 0, 0, 0]], dtype=torch.float64))  # query 10 m ahead
    uv, valid = warp.warp_coords(depth, K, K, behind)
    assert torch.isfinite(uv).all() and not valid.any()


def test_J_warp_matches_autograd():
    p = torch.tensor([[0.3, -0.7, 4.0], [2.0, 1.0, 9.0]], dtype=torch.float64)
    K = torch.tensor([[90.0, 0, 79.5], [0, 85.0, 47.5], [0, 0, 1]], dtype=torch.float64)
    J = warp.J_warp(p, K)  # (2, 2, 6)
    J_auto = torch.autograd.functional.jacobian(
        lambda delta: camera.project(se3.act(se3.exp(delta), p), K), torch.zeros(6, dtype=torch.float64))
    assert torch.allclose(J, J_auto)


def test_gradcheck_warp_and_sample_with_respect_to_the_pose():
    depth, K, T_q_r = scene(B=1, H=6, W=8)
    image = torch.rand(1, 2, 6, 8, dtype=torch.float64)

    def warped(delta):
        uv, _ = warp.warp_coords(depth, K, K, T_q_r @ se3.exp(delta))
        return warp.sample(image, uv)

    delta = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(warped, (delta,))


@pytest.mark.parametrize("call, message", [
    (lambda d, K, T: warp.warp_coords(d[0], K, K, T), "depth_r: expected"),
    (lambda d, K, T: warp.warp_coords(d, K[:1], K, T), "batch shapes differ"),
    (lambda d, K, T: warp.warp_coords(d, K, K, T[..., :3, :]), "T_q_r: expected shape"),
    (lambda d, K, T: warp.sample(d, torch.zeros(2, 3, 3)), "uv: expected shape"),
    (lambda d, K, T: warp.sample(d.long(), torch.zeros(2, 3, 3, 2)), "image: expected a floating-point"),
])
def test_bad_input_names_the_argument(call, message):
    depth, K, T_q_r = scene()
    with pytest.raises(ValueError, match=message):
        call(depth, K, T_q_r)
