r"""Register a user's own RGB-D pair: images as a user has them, any size, the best method measured.

``tcref.register(rgb_r, depth_r, K_r, rgb_q, K_q=None)`` takes numpy arrays — RGB ``(H, W, 3)`` uint8,
depth ``(H, W)`` metres (0, NaN and inf invalid), ``K`` ``(3, 3)`` — and returns a :class:`Registration`
with ``T_q_r`` ``(4, 4)`` (``tcref.se3`` conventions: it maps reference-camera points into the query
camera) and the confidence (``tcref.register`` is this module's :func:`register`). ``python -m tcref
register`` (``tcref.register_cli``) does the same from
image files and draws the warp before and after.

The default method is the best of those measured on the validation towns and the real pairs
(``data_small/models/FINDINGS.md``): **SIFT + Ours with the cascade over input sizes**,

1. SIFT + PnP-RANSAC with the reference depth at the input size (``tcref.baselines.pnp_pose``);
2. the learned direct method from the identity through the cascade (``tcref.cascade``): the pair resized to
   about the smallest size a bundled network was trained at, then twice that, up to the input's size, each
   stage with the network trained nearest its size, from the pose of the stage before;
3. the same direct method at the input's size from the keypoints' pose, guarded (``tcref.guard``);
4. per pair the end of the lower cost per valid pixel at the input's size (``tcref.guard.mean_cost``).

Other ``method`` values: ``"ours"`` (steps 2 and 4's cost only) and ``"sift_pnp"`` (step 1).
"""

from typing import NamedTuple

import numpy as np
import torch

from tcref import baselines, cascade
from tcref.files import bundled_root

METHODS = ("sift_ours", "ours", "sift_pnp")  # register's methods, the default first
NETWORKS = ("models/ours.pt", "models/scale2/ours_320x192_long.pt")  # in the bundled data_small/: 160x96, 320x192


class Registration(NamedTuple):
    T_q_r: np.ndarray  # (4, 4) float64, reference camera -> query camera
    cost: float  # the cost of Eq. (photometric-error) per valid pixel at the answer (lower = better match)
    valid: float  # the share of reference pixels that land inside the query at the answer
    inliers: int  # SIFT + PnP's RANSAC inliers (0 where it gave up or did not run)
    start: str  # where the kept answer started: "identity" (the cascade) or "keypoints"
    sizes: list  # the (H, W) of each stage of the cascade, smallest first; the last is the size registered at
    method: str


def load_networks(paths=None):
    """The networks of the cascade, a tuple smallest first, each with the ``image_size`` it was trained at
    (default ``NETWORKS``, found from any folder: the bundled 160×96 Ours and the 320×192 network, with which
    SIFT + Ours through the cascade relocalized more pairs than with the 160×96 one alone, on the validation town
    at 640×384 and on the real pair's lighting variants, ``data_small/models/FINDINGS.md``). At each stage the
    cascade uses the one trained nearest the stage's size (``tcref.baselines.network_at``)."""
    from tcref.net import FeatureSaliencyNet

    paths = [bundled_root() / path for path in NETWORKS] if paths is None else list(paths)
    if not paths:
        raise ValueError("--checkpoint: expected at least one checkpoint")
    networks = []
    for path in paths:
        net = FeatureSaliencyNet.load(path)
        if net.image_size is None:
            raise ValueError(f"{path}: the checkpoint does not record the image size it was trained at")
        networks.append(net)
    return tuple(sorted(networks, key=lambda net: net.image_size[0] * net.image_size[1]))


def _as_tensors(rgb_r, depth_r, K_r, rgb_q, K_q):
    """Check a user's arrays and make tcref's batched tensors of them (``ValueError`` naming the argument)."""
    images = {}
    for name, rgb in (("rgb_r", rgb_r), ("rgb_q", rgb_q)):
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or min(rgb.shape[:2]) < 32:
            raise ValueError(f"{name}: expected an (H, W, 3) uint8 RGB image of at least 32x32 pixels, got "
                             f"{rgb.dtype} of shape {rgb.shape}")
        images[name] = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255
    depth_r = np.asarray(depth_r, dtype=np.float64)
    if depth_r.shape != np.asarray(rgb_r).shape[:2]:
        raise ValueError(f"depth_r: expected the reference image's size {np.asarray(rgb_r).shape[:2]} (H, W) in "
                         f"metres, got shape {depth_r.shape}")
    valid = np.isfinite(depth_r) & (depth_r > 0)
    if valid.mean() < 0.01:
        raise ValueError(f"depth_r: only {valid.sum()} of {valid.size} pixels have a valid depth (finite, > 0 m); "
                         f"expected metres (a 16-bit PNG needs its depth scale, e.g. 1000 or TUM's 5000)")
    intrinsics = {}
    for name, K, rgb in (("K_r", K_r, rgb_r), ("K_q", K_q, rgb_q)):
        K = np.asarray(K, dtype=np.float64)
        H, W = np.asarray(rgb).shape[:2]
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 \
                or not np.array_equal(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise ValueError(f"{name}: expected pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                             f"fx, fy > 0, got {K.tolist()}")
        if not (0 <= K[0, 2] <= W - 1 and 0 <= K[1, 2] <= H - 1):
            raise ValueError(f"{name}: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) is outside the {W}x{H} "
                             f"image it belongs to; expected cx in [0, {W - 1}], cy in [0, {H - 1}] (pixels)")
        intrinsics[name] = torch.from_numpy(K)[None].float()
    depth = torch.from_numpy(np.where(valid, depth_r, 0.0))[None, None].float()
    return images["rgb_r"], depth, intrinsics["K_r"], images["rgb_q"], intrinsics["K_q"]


@torch.no_grad()
def register_tensors(rgb_r, depth_r, K_r, rgb_q, K_q, networks, method="sift_ours", max_stages=None):
    """:func:`register` on one pair of tcref tensors (``(1, 3, H, W)`` in [0, 1], ``(1, 1, H, W)`` metres,
    ``(1, 3, 3)``) with the networks of :func:`load_networks`: ``(T_q_r (4, 4) float64 tensor, cost, valid,
    inliers, start, sizes)``."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    T_keypoints, inliers = None, 0
    if method in ("sift_ours", "sift_pnp"):
        T_keypoints, inliers = baselines.pnp_pose(rgb_r[0], depth_r[0], K_r[0], rgb_q[0], K_q[0], detector="sift")
        if method == "sift_pnp":
            T = torch.eye(4, dtype=torch.float64) if T_keypoints is None else torch.from_numpy(T_keypoints)
            return T, float("nan"), float("nan"), inliers, "keypoints", [tuple(rgb_r.shape[-2:])]
    start = None if T_keypoints is None else torch.from_numpy(T_keypoints)[None]
    family = {"ours": tuple(networks)}
    sizes = cascade.stage_sizes(tuple(rgb_r.shape[-2:]), baselines.trained_size("ours", family), max_stages)
    T, _, scores, from_keypoints = baselines.cascade_pose("ours", family, rgb_r, depth_r, K_r, rgb_q, K_q,
                                                          T_keypoints=start, sizes=sizes)
    return (T[0], -scores["cost"].item(), scores["valid"].item(), inliers,
            "keypoints" if from_keypoints.item() else "identity", sizes)


def register(rgb_r, depth_r, K_r, rgb_q, K_q=None, method="sift_ours", networks=None, max_stages=None):
    """Register a query image to a reference RGB-D image: their relative pose ``T_q_r``.

    Args:
        rgb_r: ``(H, W, 3)`` uint8 reference RGB. depth_r: ``(H, W)`` its depth in metres (0, NaN, inf invalid).
        K_r: ``(3, 3)`` its pinhole intrinsics (pixels, centres at integers).
        rgb_q: ``(H_q, W_q, 3)`` uint8 query RGB, any size. K_q: ``(3, 3)``; ``None`` for ``K_r`` (same camera).
        method: ``"sift_ours"`` (default), ``"ours"`` or ``"sift_pnp"`` (module docstring).
        networks: :func:`load_networks`'s tuple, ``None`` for the bundled ones.
        max_stages: at most this many stages of the cascade, the smallest (``tcref.cascade.stage_sizes``): 2
            registers a 640×480 pair at 320×240 at most, about a third of the time, and cost the real pair at
            741×500 0.1–0.2 mm (``data_small/models/FINDINGS.md``, "Real images"); ``None``: up to the input's size.

    Returns:
        :class:`Registration`: ``.T_q_r`` ``(4, 4)`` float64 numpy, ``.cost`` (lower = a better match: on the
        validation town, pairs within 0.25 m were told from the rest by it best of the scores), ``.valid``,
        ``.inliers``, ``.start``, ``.sizes``, ``.method``.

    Raises:
        ValueError: naming the argument, for an image, depth or ``K`` that does not fit.
    """
    K_q = K_r if K_q is None else K_q
    tensors = _as_tensors(rgb_r, depth_r, K_r, rgb_q, K_q)
    networks = load_networks() if networks is None and method != "sift_pnp" else networks
    T, cost, valid, inliers, start, sizes = register_tensors(*tensors, networks, method, max_stages)
    return Registration(T.numpy(), cost, valid, int(inliers), start, sizes, method)


@torch.no_grad()
def warped_query(rgb_r, depth_r, K_r, rgb_q, K_q, T_q_r):
    """The query image warped into the reference at ``T_q_r`` (``tcref.warp``), for a person to look at.

    Args:
        numpy arrays as :func:`register`'s, and ``T_q_r`` ``(4, 4)``.

    Returns:
        warped: ``(H, W, 3)`` float in [0, 1], NaN where the reference pixel has no depth or lands outside the
        query. residual: ``(H, W)`` the mean absolute RGB difference to the reference, NaN there too.
    """
    from tcref import warp

    r, D, K_r_t, q, K_q_t = _as_tensors(rgb_r, depth_r, K_r, rgb_q, K_q)
    T = torch.as_tensor(np.asarray(T_q_r), dtype=torch.float32)[None]
    uv, valid = warp.warp_coords(D, K_r_t, K_q_t, T, query_size=q.shape[-2:])
    warped = torch.where(valid, warp.sample(q, uv), torch.nan)[0]  # (3, H, W)
    residual = (warped - r[0]).abs().mean(0)  # (H, W), NaN where invalid
    return warped.permute(1, 2, 0).numpy(), residual.numpy()
