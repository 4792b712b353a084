"""tcref.metrics: pose errors, accuracy curves, relative pose error and relative saliency
against hand-computed values, independent formulas and brute force."""

import math

import numpy as np
import pytest
import torch

from tcref import metrics, se3


def random_poses(n, seed, scale=1.0):
    generator = torch.Generator().manual_seed(seed)
    return se3.exp(torch.randn(n, 6, generator=generator, dtype=torch.float64) * scale)


def test_pose_errors_are_camera_centre_distance_and_rotation_angle():
    T_true = random_poses(5, 0)
    # the estimated query camera moved by (0.3, 0.4, 0) m in its own frame: 0.5 m, 0 deg
    shift = torch.eye(4, dtype=torch.float64)
    shift[:3, 3] = torch.tensor([0.3, 0.4, 0.0], dtype=torch.float64)
    t, r = metrics.pose_errors(shift @ T_true, T_true)
    assert torch.allclose(t, torch.full((5,), 0.5, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(r, torch.zeros(5, dtype=torch.float64), atol=1e-5)
    # turned by 10 deg about its own centre: 0 m, 10 deg
    turn = se3.exp(torch.tensor([0, 0, 0, 0, math.radians(10), 0], dtype=torch.float64))
    t, r = metrics.pose_errors(turn @ T_true, T_true)
    assert torch.allclose(t, torch.zeros(5, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(r, torch.full((5,), 10.0, dtype=torch.float64), atol=1e-9)


def test_translation_error_matches_camera_centres_computed_independently():
    T_estimate, T_true = random_poses(8, 1), random_poses(8, 2)
    centre = lambda T: -(T[:, :3, :3].transpose(1, 2) @ T[:, :3, 3:])[..., 0]  # noqa: E731  c = -R^T t
    t, r = metrics.pose_errors(T_estimate, T_true)
    assert torch.allclose(t, (centre(T_estimate) - centre(T_true)).norm(dim=-1), atol=1e-12)
    R = T_estimate[:, :3, :3].transpose(1, 2) @ T_true[:, :3, :3]
    angle = torch.rad2deg(torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert torch.allclose(r, angle, atol=1e-6)


def test_accuracy_curve_and_area_against_brute_force():
    errors = torch.tensor([0.05, 0.2, 0.3, 2.0, 0.25, 0.7], dtype=torch.float64)
    assert metrics.cumulative_accuracy(errors, [0.1, 0.25, 0.5]).tolist() == pytest.approx([1 / 6, 3 / 6, 4 / 6])
    x = np.linspace(0, 1, 200001)
    curve = (errors.numpy()[None, :] <= x[:, None]).mean(1)
    assert metrics.area_under_curve(errors).item() == pytest.approx(np.trapezoid(curve, x), abs=1e-4)
    assert metrics.area_under_curve(errors).item() == pytest.approx(np.mean([0.95, 0.8, 0.7, 0.0, 0.75, 0.3]))


def test_summary_row():
    row = metrics.summarize([0.05, 0.2, 0.3, 2.0], [1.0, 2.0, 3.0, 40.0])
    assert row == {"success@0.1": 0.25, "success@0.25": 0.5, "success@0.5": 0.75, "median_t_m": 0.25,
                   "median_r_deg": 2.5, "auc@1m": pytest.approx((0.95 + 0.8 + 0.7) / 4, abs=1e-4), "n": 4}
    assert metrics.summarize([], [])["n"] == 0


def test_relative_pose_error_of_consistent_and_inconsistent_triplets():
    T_w_r0, T_w_r1, T_w_q = random_poses(6, 3), random_poses(6, 4), random_poses(6, 5)
    T_r0_r1 = se3.inv(T_w_r0) @ T_w_r1
    T_q_r0, T_q_r1 = se3.inv(T_w_q) @ T_w_r0, se3.inv(T_w_q) @ T_w_r1
    assert metrics.relative_pose_error(T_r0_r1, T_q_r1, T_q_r0).abs().max() < 1e-12
    # the registration to r0 is off by a translation d of the query camera: E = |d|
    # (the loop T_r0_q exp(d) T_q_r0 is the translation R_r0_q d)
    off = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    off[:, :3, 3] = torch.tensor([0.6, 0.0, -0.8], dtype=torch.float64)
    E = metrics.relative_pose_error(T_r0_r1, T_q_r1, off @ T_q_r0)
    assert torch.allclose(E, torch.ones(6, dtype=torch.float64), atol=1e-12)


def test_median_matrix_rows_columns_and_empty_cells():
    matrix = metrics.median_matrix([1.0, 3.0, 5.0, 7.0], rows=["a", "a", "b", "a"],
                                    columns=["a", "a", "a", "b"], labels=["a", "b"])
    assert matrix == [[2.0, 7.0], [5.0, None]]


def test_relative_saliency_on_a_crafted_image():
    labels = torch.full((1, 8, 8), 7)  # road ...
    labels[:, :, :3] = 26  # ... and a car in columns 0-2: 3/8 of the pixels
    S0 = torch.where(labels[:, None] == 26, 0.25, 0.75).double()  # (1, 1, 8, 8)
    S1 = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64).expand(1, 1, 4, 4)  # per coarse column
    ratio = metrics.relative_saliency([S0, S1], labels, [26, 7, 24])
    car0 = (0.25 * 3) / (0.25 * 3 + 0.75 * 5) / (3 / 8)
    # level 1: coarse columns cover car fractions 1, 1/2, 0, 0 and road 0, 1/2, 1, 1
    car1 = (1 * 1 + 2 * 0.5) / 10 / (3 / 8)
    road1 = (2 * 0.5 + 3 + 4) / 10 / (5 / 8)
    assert ratio[0, 0].tolist() == pytest.approx([car0, car1])
    assert ratio[0, 1, 1].item() == pytest.approx(road1)
    assert torch.isnan(ratio[0, 2]).all()  # no person in the image
    uniform = metrics.relative_saliency([torch.ones(1, 1, 8, 8), torch.ones(1, 1, 4, 4)], labels, [26, 7])
    assert torch.allclose(uniform, torch.ones(1, 2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="saliency"):
        metrics.relative_saliency([S0, torch.ones(1, 1, 3, 4)], labels, [26])


def test_saliency_summary_ignores_images_without_the_class():
    ratios = torch.tensor([[[0.5, 1.0]], [[1.5, 1.0]], [[math.nan, math.nan]]], dtype=torch.float64)  # (3, 1, 2)
    mean, std, images = metrics.summarize_saliency(ratios, ["car"])
    assert mean == {"car": [1.0, 1.0]} and std == {"car": [0.5, 0.0]} and images == {"car": 2}


def test_condition_pair_keys_are_unordered_in_display_order():
    order = metrics.condition_order(["night", "sunny", "fog"])
    assert order == ["sunny", "night", "fog"]
    assert metrics.condition_pair("night", "sunny", order) == "sunny/night"
    assert metrics.condition_pair("sunny", "night", order) == "sunny/night"
