r"""Depth from the rendered stereo pair by semi-global matching, as the paper did in CARLA.

The left and right views are rendered at ``rig.intrinsics(SUPERSAMPLE)``, made into a
camera's 8-bit images with sensor noise (:func:`sensor`), and matched with OpenCV's
``StereoSGBM`` (Hirschmüller 2005) along rows. A disparity :math:`\delta` (pixels at the
fine resolution, focal :math:`f`) is a depth

.. math::  z = f\, b / \delta

for the rig's baseline :math:`b`. ``StereoSGBM`` leaves its leftmost ``NUM_DISPARITIES``
columns unmatched (their partners would lie left of the right image), so both views are
rendered ``PAD`` columns wider on the left and the strip is cut off afterwards
(:func:`padded`). :func:`reduce_depth` takes the depth to the output resolution without
mixing valid and invalid pixels. Depth is 0 where invalid (no match, or beyond
``MAX_DEPTH``); never NaN.
"""

import cv2
import numpy as np

from tcref.synth import rig

SUPERSAMPLE = 2  # render (and match) at 2x the output resolution
NUM_DISPARITIES = 48  # px at the fine resolution: depths from f b / 48 = 1.9 m
PAD = NUM_DISPARITIES  # px rendered left of the image, so that every output column is matched
BLOCK_SIZE = 7  # px, SGBM's matching window
MAX_DEPTH = 60.0  # m, farther SGM depths (disparity below 1.5 px) count as invalid
CONSISTENCY = 0.05  # a 2x2 block's depths may differ by 5% to make one output pixel


def padded(K, pad=PAD):
    """Intrinsics of the view widened by ``pad`` columns on the left: (3, 3)."""
    K = K.copy()
    K[0, 2] += pad
    return K


def sensor(rgb, sigma, rng):
    """A camera's 8-bit image of ``rgb`` (H, W, 3) float in [0, 1]: Gaussian noise of std
    ``sigma``, quantised. Returns uint8."""
    noisy = rgb + rng.normal(0.0, sigma, rgb.shape)
    return np.clip(np.round(noisy * 255), 0, 255).astype(np.uint8)


def sgm_depth(left, right, focal, num_disparities=NUM_DISPARITIES):
    """Depth (H, W) float64 metres of the left view from a rectified pair of uint8 images.

    Args:
        left, right: (H, W, 3) uint8 views of the rig (right camera ``rig.BASELINE`` to the right).
        focal: px, the views' focal length.
        num_disparities: px searched, a multiple of 16; ``NUM_DISPARITIES`` times the dataset's
            scale keeps the nearest depth at 1.9 m.
    """
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=BLOCK_SIZE,
                                    P1=8 * 3 * BLOCK_SIZE ** 2, P2=32 * 3 * BLOCK_SIZE ** 2, disp12MaxDiff=1,
                                    uniquenessRatio=5, speckleWindowSize=60, speckleRange=2,
                                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disparity = matcher.compute(left, right).astype(np.float64) / 16  # SGBM returns 1/16 px fixed point
    with np.errstate(divide="ignore"):
        depth = focal * rig.BASELINE / disparity
    return np.where((disparity > 0) & (depth <= MAX_DEPTH), depth, 0.0)


def reduce_depth(depth, scale):
    """One depth per ``scale x scale`` block of a depth map (H*scale, W*scale) -> (H, W).

    A block gives a depth only where all its pixels are valid and agree within
    ``CONSISTENCY``, and then its lower median: a depth that was measured, not a blend.
    Elsewhere 0: valid and invalid pixels, or two surfaces at a depth edge, are never mixed.
    """
    h, w = depth.shape[0] // scale, depth.shape[1] // scale
    blocks = np.sort(depth.reshape(h, scale, w, scale).transpose(0, 2, 1, 3).reshape(h, w, -1), axis=-1)
    low, high = blocks[..., 0], blocks[..., -1]
    lower_median = blocks[..., (blocks.shape[-1] - 1) // 2]
    return np.where((low > 0) & (high <= low * (1 + CONSISTENCY)), lower_median, 0.0)
