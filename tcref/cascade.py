r"""The cascade over input sizes: register a small copy of a pair, then larger copies from its pose.

A direct method converges from a start whose warp is within a few pixels of the truth *at its
coarsest level* (the basin, notebook 04), so its basin in metres shrinks as the image grows: the same
network that relocalizes most pairs at the size it was trained at fails at twice or four times that
size. A pose is metric, so it carries over between sizes unchanged: the cascade registers the pair
resized to about the size the features were made for, then each larger copy (twice the size, up to the
input's) starting from the pose of the one before,

.. math::
    T^{(s)} = \mathrm{align\_pyramid}\big(F^{(s)}_r, S^{(s)}_r, D^{(s)}_r, K^{(s)}_r, F^{(s)}_q, S^{(s)}_q,
    K^{(s)}_q;\ T_{\mathrm{init}} = T^{(s-1)}\big), \qquad s = 1, \dots, n,

where stage :math:`s`'s images are the inputs resized by :math:`\sigma_s = 2^{s-n}` (rounded so that each
side is a multiple of 16, what the network needs) and its intrinsics follow the resize
(:func:`resize_intrinsics`). Not the paper's: it registers at one size, the one it trained at.

Resizing keeps the pixel-centre convention of ``tcref.camera``: an image resized from :math:`W` to
:math:`W'` columns has :math:`f' = f\,W'/W` and :math:`c' = (c + \tfrac12)\,W'/W - \tfrac12`, the
pyramid levels' rule (``tcref.camera.scale_intrinsics``) for any factor. Images are resized by bilinear
interpolation with antialiasing (the area of each new pixel, for shrinking); depth by the mean of the
*valid* depths under each new pixel (``tcref.align.depth_pyramid``'s rule), so that no hole or sky
bleeds into the depth of an object. The stages and their iterations were chosen on validation towns
(``data_small/models/FINDINGS.md``, "The cascade over input sizes").
"""

import math

import torch
import torch.nn.functional as F

from tcref import align
from tcref.checks import check_image, check_tensor

MULTIPLE = 16  # every stage's sides are multiples of this (the network pools 4 times)
STAGE_ITERATIONS = (16, 12, 8, 4)  # the pyramid's iterations at every stage, coarsest level first


def resize_intrinsics(K, scale_x, scale_y):
    r"""The intrinsics of an image resized by ``scale_x`` (columns) and ``scale_y`` (rows).

    :math:`f_x' = s_x f_x`, :math:`c_x' = (c_x + \tfrac12) s_x - \tfrac12`, and so in :math:`y`: the
    image's edge (at :math:`-\tfrac12`) stays at the edge, pixel centres stay at integers.

    Args:
        K: ``(..., 3, 3)`` pinhole intrinsics. scale_x, scale_y: positive factors (new size / old size).

    Returns:
        ``(..., 3, 3)``, a new tensor.
    """
    check_tensor(K, "K", (3, 3))
    K = K.clone()
    for axis, scale in ((0, scale_x), (1, scale_y)):
        if scale == 1:  # exactly: (c + 1/2) - 1/2 may round
            continue
        K[..., axis, axis] = K[..., axis, axis] * scale
        K[..., axis, 2] = (K[..., axis, 2] + 0.5) * scale - 0.5
    return K


def resize_image(image, size):
    """``(B, C, H, W)`` images resized to ``size`` ``(H', W')`` (bilinear, antialiased when shrinking)."""
    check_image(image, "image")
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    return F.interpolate(image, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)


def resize_depth(depth, size):
    r"""``(B, 1, H, W)`` depth (metres; 0, NaN, inf invalid) resized to ``size`` ``(H', W')``: each new pixel the
    mean of the valid depths of the old pixels it covers (``adaptive_avg_pool2d``'s windows), 0 where none is.

    Meant for shrinking; where ``size`` is larger a pixel's window is the one old pixel under it (nearest)."""
    check_image(depth, "depth", channels=1)
    depth = torch.where(torch.isfinite(depth) & (depth > 0), depth, 0.0)
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    valid = (depth > 0).to(depth.dtype)
    total = F.adaptive_avg_pool2d(depth, tuple(size))  # (B, 1, H', W') mean of depth x valid
    share = F.adaptive_avg_pool2d(valid, tuple(size))  # (B, 1, H', W') valid share of each window
    return torch.where(share > 0, total / share.clamp(min=1e-12), 0.0)


def round_size(height, width, multiple=MULTIPLE):
    """``(H, W)`` rounded to the nearest multiples of ``multiple`` (at least ``2 * multiple``: the network's least)."""
    return tuple(max(2 * multiple, multiple * round(side / multiple)) for side in (height, width))


def stage_sizes(size, trained_size, max_stages=None, multiple=MULTIPLE):
    r"""The image sizes ``[(H, W), ...]`` of the cascade for an input of ``size`` ``(H, W)`` and features made for
    ``trained_size`` ``(H_0, W_0)``, smallest first, the last the input's own (rounded to ``multiple``).

    :math:`n = 1 + \max(0, \mathrm{round}(\log_2(\sqrt{HW / (H_0 W_0)})))` stages, stage :math:`s` at
    :math:`2^{s-n}` of the input: an input at the trained size gets one stage (the plain pyramid), one at
    twice it two, a 741×500 image and a 160×96 network three (185×125 → 370×250 → 741×500, each rounded).
    With ``max_stages``, only the smallest ``max_stages`` of them: the answer then comes from an image smaller
    than the input (faster; a pose is metric, so it is the input's pose all the same).
    """
    (H, W), (H_0, W_0) = size, trained_size
    if min(H, W, H_0, W_0) < 1:
        raise ValueError(f"size and trained_size: expected positive (H, W), got {size} and {trained_size}")
    if max_stages is not None and (not isinstance(max_stages, int) or max_stages < 1):
        raise ValueError(f"max_stages: expected None or an int >= 1, got {max_stages!r}")
    stages = 1 + max(0, round(math.log2(math.sqrt(H * W / (H_0 * W_0)))))
    sizes = [round_size(H / 2 ** k, W / 2 ** k, multiple) for k in reversed(range(stages))]
    return sizes[:max_stages]


def align_cascade(features, rgb_r, depth_r, K_r, rgb_q, K_q, sizes, T_init=None, iterations=STAGE_ITERATIONS,
                  guard=None, refine_iterations=None):
    r"""Register a pair at each of ``sizes`` in turn, each stage from the last pose of the one before.

    Args:
        features: ``features(rgb_r, rgb_q) -> (F_r, S_r, F_q, S_q)``, the pyramids of a batch of resized images
            (``tcref.baselines.direct_pyramids`` or a network's ``tcref.baselines.network_outputs``); a list of
            such functions, one per stage, to use another network at another size.
        rgb_r: ``(B, 3, H, W)`` in [0, 1]. depth_r: ``(B, 1, H, W)`` metres. K_r: ``(B, 3, 3)``.
        rgb_q: ``(B, 3, H_q, W_q)``. K_q: ``(B, 3, 3)``.
        sizes: the reference's size ``(H', W')`` at each stage, smallest first (:func:`stage_sizes`); the query is
            resized by the same factors.
        T_init: ``(B, 4, 4)`` the first stage's start; ``None`` for the identity.
        iterations: ``align_pyramid``'s counts at the first stage, coarsest level first.
        refine_iterations: its counts at every later stage; ``None``: ``iterations``.
        guard: ``align_pyramid``'s guard, at every stage.

    Returns:
        list of one ``(iterates, inputs)`` per stage: ``align_pyramid``'s iterates and its inputs
        ``(F_r, S_r, D_r, K_r, F_q, S_q, K_q)`` at the stage (:func:`level_0` gives those of its finest level).
    """
    check_image(rgb_r, "rgb_r", channels=3)
    check_image(rgb_q, "rgb_q", channels=3)
    check_image(depth_r, "depth_r", channels=1)
    if depth_r.shape[-2:] != rgb_r.shape[-2:]:
        raise ValueError(f"depth_r: expected the reference image's size {tuple(rgb_r.shape[-2:])}, "
                         f"got {tuple(depth_r.shape[-2:])}")
    if not sizes:
        raise ValueError("sizes: expected at least one stage size (H, W)")
    per_stage = list(features) if isinstance(features, (list, tuple)) else [features] * len(sizes)
    if len(per_stage) != len(sizes):
        raise ValueError(f"features: expected one function per stage ({len(sizes)}), got {len(per_stage)}")
    (H, W), (H_q, W_q) = rgb_r.shape[-2:], rgb_q.shape[-2:]
    T, stages = T_init, []
    for stage, ((height, width), stage_features) in enumerate(zip(sizes, per_stage)):
        sx, sy = width / W, height / H
        query_size = round_size(H_q * sy, W_q * sx)
        r, q = resize_image(rgb_r, (height, width)), resize_image(rgb_q, query_size)
        D = resize_depth(depth_r, (height, width))
        K_r_s = resize_intrinsics(K_r, sx, sy)
        K_q_s = resize_intrinsics(K_q, query_size[1] / W_q, query_size[0] / H_q)
        F_r, S_r, F_q, S_q = stage_features(r, q)
        inputs = (F_r, S_r, D.float(), K_r_s.float(), F_q, S_q, K_q_s.float())
        counts = iterations if stage == 0 or refine_iterations is None else refine_iterations
        iterates = align.align_pyramid(*inputs, T_init=T, iterations=counts, guard=guard)
        stages.append((iterates, inputs))
        T = iterates[-1]
    return stages


def level_0(inputs):
    """The finest level's ``(F_r, S_r, D_r, K_r, F_q, S_q, K_q)`` of ``align_pyramid``'s inputs (saliency ``None``
    stays ``None``): what ``tcref.guard.mean_cost`` and ``tcref.confidence`` take."""
    F_r, S_r, D_r, K_r, F_q, S_q, K_q = inputs
    return F_r[0], None if S_r is None else S_r[0], D_r, K_r, F_q[0], None if S_q is None else S_q[0], K_q
