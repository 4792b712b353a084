"""tcref.handcrafted: the blur against OpenCV, the invariances that motivate the features, and the
baseline recovering a known pose."""

import cv2
import numpy as np
import pytest
import torch

from tcref import baselines, bench, handcrafted, se3
from tcref.metrics import pose_errors


@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.5])
def test_gaussian_blur_matches_opencv(sigma):
    image = torch.rand(1, 1, 24, 40, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    radius = int(np.ceil(3 * sigma))
    expected = cv2.GaussianBlur(image[0, 0].numpy(), (2 * radius + 1, 2 * radius + 1), sigma,
                                borderType=cv2.BORDER_REFLECT_101)  # torch's "reflect" is OpenCV's 101
    assert np.allclose(handcrafted.gaussian_blur(image, sigma)[0, 0].numpy(), expected, atol=1e-12)


def test_local_contrast_is_invariant_to_gain_and_bias():
    """With no contrast floor, c(a I + b) = c(I) exactly (a > 0); the floor only damps flat regions."""
    gray = torch.rand(2, 1, 24, 40, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    c = handcrafted.local_contrast(gray, epsilon=0.0)
    assert torch.allclose(handcrafted.local_contrast(0.3 * gray + 0.4, epsilon=0.0), c, atol=1e-10)
    # a dim copy (night) stays close with the floor: far closer than the raw intensities are
    features = handcrafted.level_features(gray)
    dim = handcrafted.level_features(0.25 * gray + 0.05)
    assert (dim - features).abs().mean() < 0.1 * (0.25 * gray + 0.05 - gray).abs().mean()


def test_features_are_in_the_unit_range_and_follow_the_edges():
    x = torch.arange(40, dtype=torch.float64)
    step = (x > 19.5).to(torch.float64).expand(1, 1, 24, 40)  # a vertical edge between columns 19 and 20
    F = handcrafted.level_features(step)
    assert F.min() >= 0 and F.max() <= 1
    n_x = F[0, 1, 12] - 0.5  # the normalised x-gradient along a row: strongest at the edge
    assert n_x.argmax().item() in (19, 20) and n_x[19:21].min() > 0.45
    assert (F[0, 2] - 0.5).abs().max() < 1e-9  # no vertical gradient anywhere


def test_handcrafted_alignment_recovers_a_known_pose():
    T_q_r = se3.exp(torch.tensor([[0.3, -0.1, 0.5, 0.02, -0.05, 0.01]], dtype=torch.float64))
    s = bench.analytic_scene(1, 3, T_q_r=T_q_r, seed=3)
    T, failed, _ = baselines.handcrafted(s["F_r"].float(), s["D_r"].float(), s["K"].float(), s["F_q"].float(),
                                      s["K"].float())
    t, r = pose_errors(T, T_q_r)
    assert not failed.any() and t.max() < 0.01 and r.max() < 0.1
