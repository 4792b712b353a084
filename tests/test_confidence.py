"""tcref.confidence: the scores of an alignment, their separation (against scipy) and the coverage curve."""

import numpy as np
import pytest
import torch
from scipy.stats import mannwhitneyu

from tcref import align, bench, confidence, se3


def test_separation_is_the_mann_whitney_statistic_with_ties():
    generator = np.random.default_rng(0)
    score = generator.integers(0, 6, 40).astype(float)  # many ties
    success = generator.random(40) < 0.4
    U = mannwhitneyu(score[success], score[~success]).statistic
    assert confidence.separation(score, success) == pytest.approx(U / (success.sum() * (~success).sum()), abs=1e-12)
    pairs = [(a > b) + 0.5 * (a == b) for a in score[success] for b in score[~success]]  # brute force
    assert confidence.separation(score, success) == pytest.approx(np.mean(pairs), abs=1e-12)
    assert confidence.separation(score, np.ones(40, bool)) is None


def test_separation_of_a_perfect_and_an_inverted_score():
    success = np.array([True, False, True, False])
    assert confidence.separation([3.0, 1.0, 2.0, 0.0], success) == 1.0
    assert confidence.separation([0.0, 2.0, 1.0, 3.0], success) == 0.0


def test_coverage_curve_accepts_the_most_confident_first():
    score = [0.9, 0.1, 0.8, 0.2, 0.7, -np.inf, 0.5, 0.4, 0.3, 0.6]
    success = [True, False, True, False, False, False, True, True, False, True]
    curve = dict((share, rate) for share, rate in confidence.coverage_curve(score, success))
    ranked = [s for _, s in sorted(zip(score, success), key=lambda x: -x[0])]  # brute force
    for share, rate in curve.items():
        k = int(np.ceil(share * 10))
        assert rate == pytest.approx(np.mean(ranked[:k]), abs=1e-4)
    assert curve[0.2] == 1.0 and curve[1.0] == 0.5


def brute_force_valid_share(D, K, T):
    """The share of pixels with depth that land inside the query, one pixel at a time."""
    D, K, T = D[0, 0].double().numpy(), K[0].double().numpy(), T[0].double().numpy()
    H, W = D.shape
    inside = 0
    for y in range(H):
        for x in range(W):
            if D[y, x] <= 0:
                continue
            p = D[y, x] * np.linalg.solve(K, [x, y, 1.0])
            p = T[:3, :3] @ p + T[:3, 3]
            if p[2] <= 1e-3:
                continue
            u = K @ (p / p[2])
            inside += (-1e-4 <= u[0] <= W - 1 + 1e-4) and (-1e-4 <= u[1] <= H - 1 + 1e-4)
    return inside / (H * W)


def test_scores_of_a_converged_and_a_wrong_pose():
    s = bench.analytic_scene(1, 2, height=24, width=40, seed=3)
    wrong = s["T_q_r"] @ se3.exp(torch.tensor([[0.4, 0.0, -0.3, 0.0, 0.05, 0.0]], dtype=torch.float64))
    args = (s["F_r"], None, s["D_r"], s["K"], s["F_q"], None, s["K"])
    right = confidence.alignment_confidence(*args, [wrong, s["T_q_r"]], (1, 1))
    bad = confidence.alignment_confidence(*args, [s["T_q_r"], wrong], (1, 1))
    assert right["cost"].item() > -1e-6 and bad["cost"].item() < 100 * right["cost"].item() - 1e-3
    moved = (s["T_q_r"] @ se3.inv(wrong))[0, :3, 3].norm()  # the level-0 move, both ways the same length
    assert right["levels"].item() == pytest.approx(-moved.item()) == pytest.approx(bad["levels"].item())
    for scores, T in ((right, s["T_q_r"]), (bad, wrong)):
        assert scores["valid"].item() == pytest.approx(brute_force_valid_share(s["D_r"], s["K"], T), abs=1e-12)


def test_scores_of_a_real_alignment_tell_a_start_at_the_truth_from_a_far_one():
    s = bench.analytic_scene(2, 1, seed=1, dtype=torch.float32)
    pyramid = [align.image_pyramid(s[k], 4) for k in ("F_r", "F_q")]
    far = s["T_q_r"] @ se3.exp(torch.tensor([[3.0, 0.0, 2.0, 0.0, 0.3, 0.0]] * 2))
    ends = {}
    for name, T_init in (("truth", s["T_q_r"]), ("far", far)):
        iterates = align.align_pyramid(pyramid[0], None, s["D_r"], s["K"], pyramid[1], None, s["K"], T_init=T_init)
        ends[name] = confidence.alignment_confidence(s["F_r"], None, s["D_r"], s["K"], s["F_q"], None, s["K"],
                                                     iterates, (16, 12, 8, 4))
    for score in confidence.DIRECT_SCORES:
        assert (ends["truth"][score] > ends["far"][score]).all(), score
