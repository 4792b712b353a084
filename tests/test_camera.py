"""tcref.camera against OpenCV's projectPoints, round trips and autograd."""

import cv2
import numpy as np
import pytest
import torch

from tcref import camera


def intrinsics(batch=1, dtype=torch.float64):
    K = torch.tensor([[90.0, 0, 79.5], [0, 85.0, 47.5], [0, 0, 1]], dtype=dtype)
    return K.expand(batch, 3, 3).clone()


def test_project_matches_cv2_project_points():
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.uniform(-5, 5, (50, 2)), rng.uniform(1, 30, (50, 1))], 1)
    K = intrinsics()[0]
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K.numpy(), None)
    uv = camera.project(torch.from_numpy(p), K)
    assert np.abs(uv.numpy() - uv_cv[:, 0]).max() < 1e-10


def test_project_of_backproject_is_the_pixel_grid():
    B, H, W = 2, 6, 8
    depth = torch.rand(B, 1, H, W, dtype=torch.float64) * 10 + 0.5
    K = intrinsics(B)
    uv = camera.project(camera.backproject(depth, K), K)
    grid = camera.pixel_grid(H, W, torch.float64)
    assert torch.allclose(uv, grid.expand(B, -1, -1), atol=1e-10)
    assert torch.allclose(camera.backproject(depth, K)[..., 2], depth.reshape(B, -1))


def test_pixel_grid_is_row_major_xy():
    grid = camera.pixel_grid(2, 3)
    assert grid.tolist() == [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1]]


def test_scale_intrinsics_keeps_the_image_edge_fixed():
    K = intrinsics()
    K2 = camera.scale_intrinsics(K, 2)
    assert torch.allclose(K2[0], torch.tensor([[22.5, 0, 19.5], [0, 21.25, 11.5], [0, 0, 1]], dtype=torch.float64))
    # The ray through a point is the same at every level, measured in each level's pixels.
    p = torch.tensor([[[0.3, -0.7, 4.0]]], dtype=torch.float64)
    uv0, uv2 = camera.project(p, K), camera.project(p, K2)
    assert torch.allclose((uv0 + 0.5) / 4 - 0.5, uv2)
    assert torch.equal(camera.scale_intrinsics(K, 0), K)


def test_J_project_matches_autograd():
    p = torch.tensor([[0.3, -0.7, 4.0], [2.0, 1.0, 9.0]], dtype=torch.float64)
    K = intrinsics()[0]
    J = camera.J_project(p, K)  # (2, 2, 3)
    for i in range(2):
        J_auto = torch.autograd.functional.jacobian(lambda x: camera.project(x[None], K)[0], p[i])
        assert torch.allclose(J[i], J_auto)


def test_gradcheck_project():
    p = (torch.rand(3, 4, 3, dtype=torch.float64) + torch.tensor([0, 0, 2.0], dtype=torch.float64)).requires_grad_()
    K = intrinsics(3).requires_grad_()
    assert torch.autograd.gradcheck(camera.project, (p, K))


def test_points_behind_the_camera_project_finitely():
    uv = camera.project(torch.tensor([[1.0, 1.0, -2.0], [1.0, 1.0, 0.0]]), intrinsics(dtype=torch.float32)[0])
    assert torch.isfinite(uv).all()


@pytest.mark.parametrize("call, message", [
    (lambda: camera.project(torch.zeros(5, 2), intrinsics()[0]), "p: expected shape"),
    (lambda: camera.project(torch.zeros(5, 3), torch.eye(4)), "K: expected shape"),
    (lambda: camera.backproject(torch.zeros(1, 2, 4, 4), intrinsics()), "depth: expected"),
    (lambda: camera.backproject(torch.zeros(2, 1, 4, 4), intrinsics(3)), "K: expected shape"),
    (lambda: camera.backproject(torch.zeros(1, 1, 4, 4, dtype=torch.int32), intrinsics()), "floating-point"),
    (lambda: camera.scale_intrinsics(intrinsics(), -1), "level"),
])
def test_bad_input_names_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call()
