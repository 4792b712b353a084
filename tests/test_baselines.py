"""tcref.baselines: each method recovers a known pose of a scene rendered exactly by the warp."""

import pytest
import torch

from tcref import align, baselines, bench, se3
from tcref.metrics import pose_errors
from tcref.net import FeatureSaliencyNet


@pytest.fixture(scope="module")
def scene():
    """A textured corridor (tcref.bench.analytic_scene) seen from two poses, as 160×96 RGB."""
    T_q_r = se3.exp(torch.tensor([[0.3, -0.1, 0.5, 0.02, -0.05, 0.01],
                                  [-0.2, 0.05, -0.3, -0.01, 0.04, 0.0]], dtype=torch.float64))
    s = bench.analytic_scene(2, 3, T_q_r=T_q_r, seed=3)
    return dict(rgb_r=s["F_r"], depth_r=s["D_r"], K_r=s["K"], rgb_q=s["F_q"], K_q=s["K"], T_q_r=T_q_r)


def args(scene, dtype=torch.float64):
    return [scene[k].to(dtype) for k in ("rgb_r", "depth_r", "K_r", "rgb_q", "K_q")]


@pytest.mark.parametrize("method", [baselines.orb_pnp, baselines.sift_pnp])
def test_pnp_recovers_a_known_pose(scene, method):
    T, failed, scores = method(*args(scene))
    t, r = pose_errors(T, scene["T_q_r"])
    assert not failed.any() and (scores["inliers"] >= baselines.MIN_INLIERS).all()
    assert t.max() < 0.05 and r.max() < 0.5  # metres, degrees (keypoints are found to ~0.1 px)


def test_pnp_falls_back_to_identity_on_a_textureless_pair(scene):
    rgb_r, depth_r, K_r, rgb_q, K_q = args(scene)
    flat = torch.full_like(rgb_r, 0.5)
    for method in (baselines.orb_pnp, baselines.sift_pnp):
        T, failed, scores = method(flat, depth_r, K_r, flat, K_q)
        assert failed.all() and torch.equal(T, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))
        assert (scores["inliers"] == 0).all()
    assert baselines.pnp_pose(flat[0], depth_r[0], K_r[0], flat[0], K_q[0], "sift") == (None, 0)
    with pytest.raises(ValueError, match="detector"):
        baselines.pnp_pose(flat[0], depth_r[0], K_r[0], flat[0], K_q[0], "surf")


def test_intensity_alignment_recovers_a_known_pose(scene):
    T, failed, _ = baselines.intensity(*args(scene, torch.float32))
    t, r = pose_errors(T, scene["T_q_r"])
    # (the standardization differs slightly between r and q: the warped reference has black borders)
    assert not failed.any() and t.max() < 5e-3 and r.max() < 0.05


def test_identity_answers_no_motion(scene):
    T, failed, scores = baselines.identity(*args(scene))
    assert torch.equal(T, torch.eye(4, dtype=torch.float64).expand(2, 4, 4)) and not failed.any() and scores == {}
    t, _ = pose_errors(T, scene["T_q_r"])
    assert torch.allclose(t, se3.inv(scene["T_q_r"])[:, :3, 3].norm(dim=-1))


def test_grayscale_weights():
    rgb = torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
    assert torch.allclose(baselines.grayscale(rgb), torch.full((1, 1, 2, 2), 0.299))


def test_network_pose_returns_a_pose_and_the_saliency_pyramid(scene):
    torch.manual_seed(0)
    net = FeatureSaliencyNet().eval()
    T, S_r, S_q = baselines.network_pose(net, *[x[:1] for x in args(scene, torch.float32)])
    assert T.shape == (1, 4, 4) and T.dtype == torch.float64 and torch.isfinite(T).all()
    assert [s.shape[-2:] for s in S_r] == [(96, 160), (48, 80), (24, 40), (12, 20)] and len(S_q) == 4
    assert torch.allclose(T[0, :3, :3] @ T[0, :3, :3].T, torch.eye(3, dtype=torch.float64), atol=1e-5)


def test_keypoints_and_direct_keeps_the_run_from_the_keypoints_answer_where_the_identity_is_out_of_reach():
    """Pair 0 is 2.5 m forward, beyond the raw-intensity pyramid's basin from the identity; a keypoint answer 0.3 m
    off brings it home (exact features of the rendered scene). Pair 1's keypoints gave up (the identity): it keeps the plain run from the identity."""
    T_true = se3.exp(torch.tensor([[0.1, 0.0, 2.5, 0.0, 0.02, 0.0], [0.2, 0.0, 0.3, 0.0, 0.01, 0.0]],
                                  dtype=torch.float64))
    s = bench.analytic_scene(2, T_q_r=T_true, seed=44)
    pyramids = (align.image_pyramid(s["F_r"]), None, s["D_r"], s["K"], align.image_pyramid(s["F_q"]), None, s["K"])
    T_keypoints = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T_keypoints[0] = T_true[0]
    T_keypoints[0, 2, 3] -= 0.3
    T, failed, scores = baselines.keypoints_and_direct(T_keypoints, *pyramids)
    plain = baselines.direct_pose(*pyramids)[0]
    assert pose_errors(plain, T_true)[0][0] > 0.25  # the identity alone fails pair 0
    assert pose_errors(T, T_true)[0].max() < 1e-3 and not failed.any()
    assert torch.equal(T[1], plain[1]) and set(scores) == {"cost", "valid", "levels"}
