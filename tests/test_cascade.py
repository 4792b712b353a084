"""tcref.cascade: resizing keeps OpenCV's pixel-centre geometry, depth keeps valid from invalid, and the
cascade relocalizes the real stereo pair at full size where the plain pyramid fails."""

import cv2
import numpy as np
import pytest
import torch

from tcref import baselines, cascade, metrics, middlebury
from tcref.net import FeatureSaliencyNet
from test_files import BUNDLED


def blob(height, width, x, y, sigma=3.0):
    """An image ``(H, W)`` float64 of one Gaussian blob centred at pixel coordinates ``(x, y)``."""
    yy, xx = np.mgrid[:height, :width]
    return np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma ** 2))


def centroid(image):
    yy, xx = np.mgrid[:image.shape[0], :image.shape[1]]
    return (image * xx).sum() / image.sum(), (image * yy).sum() / image.sum()


@pytest.mark.parametrize("size", [(50, 80), (37, 61), (120, 200)])
def test_resize_intrinsics_follows_the_image(size):
    """A point at (x, y) lands where resize_intrinsics says, in an image resized by OpenCV and by resize_image."""
    x, y = 61.3, 44.7
    image = blob(100, 160, x, y)
    K = torch.tensor([[1.0, 0.0, x], [0.0, 1.0, y], [0.0, 0.0, 1.0]], dtype=torch.float64)  # c = the blob
    K_small = cascade.resize_intrinsics(K, size[1] / 160, size[0] / 100)
    ours = cascade.resize_image(torch.from_numpy(image)[None, None], size)[0, 0].numpy()
    opencv = cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_LINEAR if size[0] > 100 else cv2.INTER_AREA)
    for resized in (ours, opencv):
        np.testing.assert_allclose(centroid(resized), K_small[:2, 2].numpy(), atol=0.02)


def test_resize_intrinsics_by_one_is_exact():
    K = torch.tensor([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])
    assert torch.equal(cascade.resize_intrinsics(K, 1, 1), K)
    assert torch.equal(cascade.resize_intrinsics(K, 0.5, 0.5), torch.tensor(
        [[258.65, 0.0, 159.05], [0.0, 258.25, 127.4], [0.0, 0.0, 1.0]]))


def test_resize_depth_is_the_mean_of_the_valid_depths_under_each_pixel():
    """Against a loop over adaptive windows [floor(i H / h), ceil((i + 1) H / h)): no invalid pixel counts."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 20, (1, 1, 23, 37))
    depth[rng.random(depth.shape) < 0.3] = 0
    depth[0, 0, :4, :5] = np.nan
    depth[0, 0, 10, 10] = np.inf
    out = cascade.resize_depth(torch.from_numpy(depth), (9, 14))[0, 0].numpy()
    clean = np.where(np.isfinite(depth[0, 0]) & (depth[0, 0] > 0), depth[0, 0], 0)
    for i in range(9):
        for j in range(14):
            rows = slice(i * 23 // 9, -(-(i + 1) * 23 // 9))
            cols = slice(j * 37 // 14, -(-(j + 1) * 37 // 14))
            valid = clean[rows, cols][clean[rows, cols] > 0]
            assert out[i, j] == pytest.approx(valid.mean() if valid.size else 0.0, rel=1e-12)


def test_stage_sizes():
    assert cascade.stage_sizes((96, 160), (96, 160)) == [(96, 160)]
    assert cascade.stage_sizes((384, 640), (96, 160)) == [(96, 160), (192, 320), (384, 640)]
    assert cascade.stage_sizes((384, 640), (192, 320)) == [(192, 320), (384, 640)]
    assert cascade.stage_sizes((500, 741), (96, 160)) == [(128, 192), (256, 368), (496, 736)]  # multiples of 16
    with pytest.raises(ValueError, match="size"):
        cascade.stage_sizes((0, 160), (96, 160))


def test_the_cascade_relocalizes_the_real_pair_where_one_stage_fails():
    """The Middlebury pair at its full 741x500: the 160x96 network from the identity is decimetres off in one
    stage (the motion, 39 px median, is past its basin) and within 5 mm through the cascade."""
    torch.manual_seed(0)
    networks = {"ours": FeatureSaliencyNet.load(BUNDLED)}
    pair = middlebury.as_tensors(middlebury.skimage_motorcycle())
    args = (pair["rgb_r"], pair["depth_r"], pair["K_r"], pair["rgb_q"], pair["K_q"])
    with torch.no_grad():
        one_stage = baselines.cascade_pose("ours", networks, *args, sizes=[cascade.round_size(500, 741)])[0]
        through = baselines.cascade_pose("ours", networks, *args)[0]
    assert metrics.pose_errors(one_stage, pair["T_q_r"])[0].item() > 0.05
    assert metrics.pose_errors(through, pair["T_q_r"])[0].item() < 0.005


def test_align_cascade_checks_its_arguments():
    image, depth, K = torch.rand(1, 3, 64, 64), torch.ones(1, 1, 64, 64), torch.eye(3)[None]
    features = lambda r, q: (baselines.intensity_pyramid(r), None, baselines.intensity_pyramid(q), None)  # noqa: E731
    with pytest.raises(ValueError, match="sizes"):
        cascade.align_cascade(features, image, depth, K, image, K, [])
    with pytest.raises(ValueError, match="features"):
        cascade.align_cascade([features], image, depth, K, image, K, [(32, 32), (64, 64)])
    with pytest.raises(ValueError, match="depth_r"):
        cascade.align_cascade(features, image, depth[:, :, :10], K, image, K, [(32, 32), (64, 64)])


def test_networks_of_one_kind_at_two_sizes(tmp_path):
    """Two checkpoints of one loss trained at different sizes form one method, each run nearest its size; a
    network evaluated far from its size is named in a warning; two at the same size are refused."""
    from tcref import evaluate

    models = BUNDLED.parent
    networks = evaluate.load_networks([models / "scale2" / "ours_320x192_long.pt", models / "ours.pt"])
    small, large = networks["ours"]
    assert small.image_size == (96, 160) and large.image_size == (192, 320)
    assert baselines.network_at(networks["ours"], (96, 160)) is small
    assert baselines.network_at(networks["ours"], (200, 330)) is large
    assert baselines.trained_size("ours", networks) == (96, 160) and baselines.trained_size("intensity", {}) == (96, 160)
    data = models.parent
    assert evaluate.size_warnings(data, networks) == []  # 160x96 data: the 160x96 network runs it
    (warning,) = evaluate.size_warnings(data, {"ours": large})
    assert "320x192" in warning and "160x96" in warning and "--cascade" in warning
    with pytest.raises(ValueError, match="same image size"):
        evaluate.load_networks([models / "ours.pt", models / "ours.pt"])


def test_at_its_own_size_the_cascade_is_the_pyramid():
    """On the bundled 160x96 pairs the cascade has one stage: evaluate --cascade gives the plain run's errors,
    pair for pair, Ours and SIFT + Ours alike."""
    from tcref import evaluate

    networks = evaluate.load_networks([BUNDLED])
    runs = [evaluate.run_benchmark(BUNDLED.parents[1], networks, ["ours", "sift_ours"], max_pairs=8, max_triplets=0,
                                   progress=False, cascade=cascade_on) for cascade_on in (False, True)]
    assert runs[1]["cascade"] and not runs[0]["cascade"]
    for name in ("ours", "sift_ours"):
        assert runs[0]["per_pair"]["t_m"][name] == runs[1]["per_pair"]["t_m"][name]
        assert runs[0]["per_pair"]["scores"][name] == runs[1]["per_pair"]["scores"][name]
    with pytest.raises(ValueError, match="--cascade"):
        evaluate.run_benchmark(BUNDLED.parents[1], networks, ["ours"], max_pairs=1, progress=False, cascade=True,
                               guard=True)
