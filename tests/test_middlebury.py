"""tcref.middlebury: calib.txt and PFM read as Middlebury writes them (checked against OpenCV's PFM codec),
depth from disparity that warps each left pixel onto its match, and the 23 real pairs."""

import cv2
import numpy as np
import pytest
import torch

from tcref import camera, middlebury, warp

CALIB = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
"""


def test_read_calib(tmp_path):
    (tmp_path / "calib.txt").write_text(CALIB)
    calib = middlebury.read_calib(tmp_path / "calib.txt")
    assert calib["cam1"][0, 2] - calib["cam0"][0, 2] == pytest.approx(calib["doffs"])
    assert calib["baseline"] == 193.001 and calib["cam0"].shape == (3, 3)
    (tmp_path / "calib.txt").write_text(CALIB.replace("doffs=131.111", "doffs=x"))
    with pytest.raises(ValueError, match="line 3"):
        middlebury.read_calib(tmp_path / "calib.txt")
    (tmp_path / "calib.txt").write_text(CALIB.replace("baseline=193.001\n", ""))
    with pytest.raises(ValueError, match="baseline"):
        middlebury.read_calib(tmp_path / "calib.txt")


def test_read_pfm_against_opencv(tmp_path):
    """Little-endian (OpenCV writes it) and big-endian (written here by hand): the same array, top row first."""
    image = np.random.default_rng(0).uniform(1, 60, (7, 11)).astype(np.float32)
    image[2, 3] = np.inf
    cv2.imwrite(str(tmp_path / "little.pfm"), image)
    np.testing.assert_array_equal(middlebury.read_pfm(tmp_path / "little.pfm"), image)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "little.pfm"), cv2.IMREAD_UNCHANGED), image)
    (tmp_path / "big.pfm").write_bytes(b"Pf\n11 7\n1.0\n" + image[::-1].astype(">f4").tobytes())
    np.testing.assert_array_equal(middlebury.read_pfm(tmp_path / "big.pfm"), image)
    (tmp_path / "short.pfm").write_bytes(b"Pf\n11 7\n-1.0\n" + b"\0" * 20)
    with pytest.raises(ValueError, match="truncated"):
        middlebury.read_pfm(tmp_path / "short.pfm")
    (tmp_path / "png.pfm").write_bytes(b"\x89PNG")
    with pytest.raises(ValueError, match="not a PFM"):
        middlebury.read_pfm(tmp_path / "png.pfm")


def test_read_middlebury_folder(tmp_path):
    stereo = middlebury.skimage_motorcycle()
    for name, rgb in (("im0.png", stereo.left), ("im1.png", stereo.right)):
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "disp0.pfm"), stereo.disparity)
    f, cx, cy = stereo.K_left[0, 0], stereo.K_left[0, 2], stereo.K_left[1, 2]
    doffs = stereo.K_right[0, 2] - cx
    (tmp_path / "calib.txt").write_text(f"cam0=[{f} 0 {cx}; 0 {f} {cy}; 0 0 1]\ncam1=[{f} 0 {cx + doffs}; 0 {f} "
                                        f"{cy}; 0 0 1]\ndoffs={doffs}\nbaseline=193.001\n")
    read = middlebury.read_middlebury(tmp_path)
    np.testing.assert_array_equal(read.left, stereo.left)
    np.testing.assert_array_equal(read.disparity, stereo.disparity)
    np.testing.assert_allclose(read.K_right, stereo.K_right)
    assert read.baseline_m == pytest.approx(0.193001)
    cv2.imwrite(str(tmp_path / "disp0.pfm"), stereo.disparity[:100])
    with pytest.raises(ValueError, match="disp0.pfm"):
        middlebury.read_middlebury(tmp_path)
    (tmp_path / "im1.png").unlink()
    with pytest.raises(FileNotFoundError, match="im1.png"):
        middlebury.read_middlebury(tmp_path)


def test_depth_and_pose_put_each_left_pixel_on_its_match():
    """The warp with the true pose moves every left pixel with ground truth by exactly its disparity, d."""
    stereo = middlebury.skimage_motorcycle()
    pair = middlebury.as_tensors(stereo)
    uv, valid = warp.warp_coords(pair["depth_r"].double(), pair["K_r"].double(), pair["K_q"].double(),
                                 pair["T_q_r"])
    known = torch.from_numpy(np.isfinite(stereo.disparity) & (stereo.disparity > 0))
    assert known.float().mean() > 0.9
    grid = camera.pixel_grid(500, 741, dtype=torch.float64).reshape(500, 741, 2)
    shift = (grid[..., 0] - uv[0, ..., 0])[known]
    np.testing.assert_allclose(shift.numpy(), stereo.disparity[known.numpy()], atol=1e-3)
    np.testing.assert_allclose(uv[0, ..., 1][known].numpy(), grid[..., 1][known].numpy(), atol=1e-9)


def test_real_pairs():
    """23 pairs of the sizes named; a crop's intrinsics project a point where the crop shows it."""
    pairs = dict(middlebury.real_pairs(middlebury.skimage_motorcycle()))
    assert len(pairs) == 23
    sizes = {name: tuple(p["rgb_r"].shape[-2:]) for name, p in pairs.items()}
    assert sizes["whole@1"] == (500, 741) and sizes["whole@0.25"] == (125, 185)
    assert sizes["320x192@0.5/top-right"] == (192, 320) and sizes["160x96@0.25/centre"] == (96, 160)
    full, crop = pairs["whole@1"], pairs["320x192@1/bottom-right"]
    point = torch.tensor([[[0.3, 0.4, 3.0]]], dtype=torch.float64)
    uv_full = camera.project(point, full["K_r"].double())[0, 0]
    uv_crop = camera.project(point, crop["K_r"].double())[0, 0]
    np.testing.assert_allclose((uv_full - uv_crop).numpy(), [741 - 320, 500 - 192])
    np.testing.assert_array_equal(crop["rgb_r"][0, :, 5, 7].numpy(), full["rgb_r"][0, :, 500 - 192 + 5, 741 - 320 + 7])
