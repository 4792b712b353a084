r"""The relocalization methods of the benchmark, side by side on the same pairs.

Every method answers the same question: given a reference frame ``r`` (RGB, SGM depth
:math:`D_r`, :math:`K_r`) and a query frame ``q`` (RGB, :math:`K_q`), what is
:math:`T_{q,r}`, the pose that maps reference-frame points into the query camera
(``tcref.se3`` conventions)? Each is a function of batched tensors,
``(rgb_r (B, 3, H, W), depth_r (B, 1, H, W), K_r (B, 3, 3), rgb_q, K_q) -> (T_q_r (B, 4, 4)
float64, failed (B,) bool, scores)``; ``failed`` marks pairs where the method gave up and
answered the identity (counted in the benchmark, never dropped), and ``scores`` is a dict of
``(B,)`` confidences, higher = more confident (``tcref.confidence``: the PnP inlier count;
for the direct methods the final cost, the valid share and the levels' agreement).

- ``identity``: no motion, :math:`T_{q,r} = I` (the initialisation of every direct method).
- ``orb_pnp``, ``sift_pnp``: OpenCV keypoints in both images, descriptor matching,
  3D points from the reference keypoints and :math:`D_r`, then ``cv2.solvePnPRansac``
  (3D in ``r`` to 2D in ``q`` gives :math:`T_{q,r}` directly). Detector settings for
  160×96 images are in ``ORB`` and ``SIFT`` below; on a ``make-data --scale 2`` town they are
  kept in pixels, which relocalized more validation pairs than scaling those in pixels with the
  image (SIFT + PnP 68.3% against 66.2%, ORB + PnP 31.7% against 27.1%; RANSAC at 4 px and
  ORB's patch and border at 30 px).
- ``intensity``: ``tcref.align.align_pyramid`` on grayscale images (raw intensity, no
  saliency), the same solver, iterations and identity initialisation as the network;
  each image's gain and bias are normalised first (:func:`standardize`).

The detector, RANSAC and normalisation settings were chosen on 80 pairs of the
*training* town (its triplets' ``(r0, q)``), never on the test pairs: a SIFT contrast
threshold of 0.005 relocalized about twice as many of them within 0.25 m as OpenCV's
default 0.04, and standardized intensities twice as many as raw ones.
- ``handcrafted``: the same solver on the hand-made invariant features of
  ``tcref.handcrafted`` (local contrast normalisation and its normalised gradient, 3
  channels), no saliency: what a learned feature must beat.
- ``warmstart``, ``ours_vo``, ``ours``: a trained ``tcref.net.FeatureSaliencyNet`` (accuracy loss
  alone, or the full loss) gives features and saliency, then ``align_pyramid``
  (:func:`network_pose`).
"""

import cv2
import numpy as np
import torch

from tcref import align, cascade, confidence, starts as several_starts
from tcref import handcrafted as handcrafted_features
from tcref.guard import cost_guard, mean_cost

ITERATIONS = (16, 12, 8, 4)  # Gauss-Newton iterations per level, coarsest first (paper §4)
GRAY = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma weights of R, G, B
# ORB at 160×96: OpenCV's defaults (31-pixel patch and border, 8 levels) would keep
# only a 98×34-pixel band of the image and scales below 30 pixels; a 15-pixel patch,
# 3 levels and a low FAST threshold (night images are dim) keep the whole image.
ORB = dict(nfeatures=1000, scaleFactor=1.2, nlevels=3, edgeThreshold=15, patchSize=15, fastThreshold=12)
# SIFT upsamples the image internally (octave -1), so it suits small images as is;
# a lower contrast threshold (0.04 by default) keeps keypoints in dim and foggy images.
SIFT = dict(nfeatures=1000, contrastThreshold=0.005)
RATIO = 0.8  # Lowe's ratio test for SIFT's nearest neighbours (ORB: cross-checked matches)
RANSAC = dict(reprojectionError=2.0, iterationsCount=1000, confidence=0.999)  # pixels at 160×96
MIN_INLIERS = 10  # fewer PnP inliers than this counts as a failure (identity is answered)
INTENSITY_SPREAD = 0.15  # std of the standardized intensity images (their mean is 0.5)


def identity(rgb_r, depth_r, K_r, rgb_q, K_q):
    """The no-motion baseline: :math:`T_{q,r} = I` for every pair; it never fails (and has no scores)."""
    B = rgb_r.shape[0]
    return torch.eye(4, dtype=torch.float64).expand(B, 4, 4).clone(), torch.zeros(B, dtype=torch.bool), {}


def _to_uint8_gray(rgb):
    """``(3, H, W)`` float RGB in [0, 1] → ``(H, W)`` uint8 grayscale for OpenCV."""
    gray = np.tensordot(np.asarray(GRAY), rgb.detach().cpu().double().numpy(), axes=1)
    return np.clip(np.rint(gray * 255), 0, 255).astype(np.uint8)


def _match(detector, gray_r, gray_q):
    """Keypoint pixel coordinates ``(M, 2)`` in r and q of the accepted matches."""
    keypoints_r, descriptors_r = detector.detectAndCompute(gray_r, None)
    keypoints_q, descriptors_q = detector.detectAndCompute(gray_q, None)
    if descriptors_r is None or descriptors_q is None or len(keypoints_r) < 2 or len(keypoints_q) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if descriptors_r.dtype == np.uint8:  # binary (ORB): Hamming distance, mutual nearest neighbours
        matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(descriptors_r, descriptors_q)
    else:  # float (SIFT): L2 distance with the ratio test
        pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(descriptors_r, descriptors_q, k=2)
        matches = [p[0] for p in pairs if len(p) == 2 and p[0].distance < RATIO * p[1].distance]
    uv_r = np.array([keypoints_r[m.queryIdx].pt for m in matches], dtype=np.float64).reshape(-1, 2)
    uv_q = np.array([keypoints_q[m.trainIdx].pt for m in matches], dtype=np.float64).reshape(-1, 2)
    return uv_r, uv_q


def pnp_pose(rgb_r, depth_r, K_r, rgb_q, K_q, detector="orb"):
    r"""One pair by keypoints + PnP-RANSAC with the reference depth.

    Each matched reference keypoint :math:`u` (rounded to its pixel) with valid depth
    becomes :math:`p = \pi_{K_r}^{-1}(u, D_r(u))`, a 3D point in the reference frame; its match
    :math:`u'` in the query is its image, :math:`u' = \pi_{K_q}(T_{q,r} p)`, which is the
    problem ``cv2.solvePnPRansac`` solves (EPnP inside RANSAC, then Levenberg-Marquardt
    on the inliers). ``cv2.setRNGSeed(0)`` makes RANSAC repeatable.

    Args:
        rgb_r, rgb_q: ``(3, H, W)`` in [0, 1]. depth_r: ``(1, H, W)`` metres, 0 = invalid.
        K_r, K_q: ``(3, 3)``. detector: ``"orb"`` or ``"sift"``.

    Returns:
        ``T_q_r`` ``(4, 4)`` float64 numpy array, or ``None`` when there are fewer than
        ``MIN_INLIERS`` inliers (or too few matches to try); and the number of RANSAC
        inliers (0 where it gave up).
    """
    make = {"orb": lambda: cv2.ORB_create(**ORB), "sift": lambda: cv2.SIFT_create(**SIFT)}
    if detector not in make:
        raise ValueError(f"detector: expected 'orb' or 'sift', got {detector!r}")
    uv_r, uv_q = _match(make[detector](), _to_uint8_gray(rgb_r), _to_uint8_gray(rgb_q))
    depth = depth_r[0].detach().cpu().double().numpy()  # (H, W)
    H, W = depth.shape
    column, row = np.clip(np.rint(uv_r).astype(int).T, 0, [[W - 1], [H - 1]]) if len(uv_r) else ([], [])
    d = depth[row, column] if len(uv_r) else np.zeros(0)
    keep = d > 0
    if keep.sum() < MIN_INLIERS:
        return None, 0
    K_r = K_r.detach().cpu().double().numpy()
    rays = np.linalg.solve(K_r, np.stack([uv_r[keep, 0], uv_r[keep, 1], np.ones(keep.sum())])).T  # (M, 3)
    p_r = rays * d[keep, None]  # (M, 3) reference-frame points
    cv2.setRNGSeed(0)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(p_r, uv_q[keep], K_q.detach().cpu().double().numpy(), None,
                                                 flags=cv2.SOLVEPNP_EPNP, **RANSAC)
    if not ok or inliers is None or len(inliers) < MIN_INLIERS:
        return None, 0
    inliers = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(p_r[inliers], uv_q[keep][inliers], K_q.detach().cpu().double().numpy(),
                                      None, rvec, tvec)
    T_q_r = np.eye(4)
    T_q_r[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_q_r[:3, 3] = tvec[:, 0]
    return (T_q_r, len(inliers)) if np.isfinite(T_q_r).all() else (None, 0)


def _pnp_batch(detector):
    def method(rgb_r, depth_r, K_r, rgb_q, K_q):
        B = rgb_r.shape[0]
        T_q_r, failed, _ = identity(rgb_r, depth_r, K_r, rgb_q, K_q)
        inliers = torch.zeros(B, dtype=torch.float64)
        for b in range(B):
            T, inliers[b] = pnp_pose(rgb_r[b], depth_r[b], K_r[b], rgb_q[b], K_q[b], detector)
            if T is None:
                failed[b] = True
            else:
                T_q_r[b] = torch.from_numpy(T)
        return T_q_r, failed, {"inliers": inliers}
    method.__doc__ = f"``pnp_pose(..., detector={detector!r})`` on each pair of a batch; identity where it fails."
    return method


orb_pnp = _pnp_batch("orb")
sift_pnp = _pnp_batch("sift")


def grayscale(rgb):
    """``(B, 3, H, W)`` RGB → ``(B, 1, H, W)`` luma (``GRAY`` weights)."""
    return (rgb * rgb.new_tensor(GRAY).view(1, 3, 1, 1)).sum(1, keepdim=True)


def standardize(image):
    r"""Per-image gain and bias normalisation: :math:`0.5 + 0.15\,(I - \mathrm{mean}\,I) / \mathrm{std}\,I`.

    Exposure and light level differ between conditions (night images are dark); this maps
    every image to the same mean (0.5) and spread (0.15, so that most values stay in
    [0, 1], the range the solver's Huber threshold ``tcref.align.GAMMA`` is set for).
    """
    mean = image.mean((1, 2, 3), keepdim=True)
    std = image.std(dim=(1, 2, 3), keepdim=True).clamp(min=1e-6)
    return 0.5 + INTENSITY_SPREAD * (image - mean) / std


def direct_pose(F_r, S_r, depth_r, K_r, F_q, S_q, K_q, iterations=ITERATIONS, T_init=None, with_scores=True,
                guard=False, starts=None):
    """``align_pyramid`` of two feature pyramids from ``T_init`` (``None``: the identity), or
    ``tcref.starts.align_from_starts`` from ``starts`` ``(K, 4, 4)`` or ``(K, B, 4, 4)``, with or without the guard
    (``tcref.guard``; ``guard`` a bool, or with ``starts`` a tuple of one per start), as a method's
    ``(T_q_r float64, failed, scores)`` (``tcref.confidence.alignment_confidence``; ``{}`` without scores)."""
    rule = [cost_guard if g else None for g in guard] if isinstance(guard, tuple) else cost_guard if guard else None
    if starts is None:
        iterates = align.align_pyramid(F_r, S_r, depth_r, K_r, F_q, S_q, K_q, T_init=T_init, iterations=iterations,
                                       guard=rule)
    elif T_init is not None:
        raise ValueError("direct_pose: give T_init or starts, not both")
    else:
        iterates = several_starts.align_from_starts(F_r, S_r, depth_r, K_r, F_q, S_q, K_q, starts,
                                                    iterations=iterations, guard=rule)[0]
    scores = {}
    if with_scores:
        scores = confidence.alignment_confidence(F_r[0], None if S_r is None else S_r[0], depth_r, K_r, F_q[0],
                                                 None if S_q is None else S_q[0], K_q, iterates, iterations)
    return iterates[-1].double(), torch.zeros(len(iterates[-1]), dtype=torch.bool), scores


def keypoints_and_direct(T_keypoints, F_r, S_r, depth_r, K_r, F_q, S_q, K_q, iterations=ITERATIONS):
    """Keypoints and a direct method together (``COMBINED``): the pyramid from the identity and from the keypoint
    method's answer ``T_keypoints`` ``(B, 4, 4)`` (the identity where it gave up), guarded as ``COMBINED_GUARD``,
    and per pair the end of lower level-0 cost per valid pixel (``tcref.starts.align_from_starts``); as
    :func:`direct_pose`."""
    identity = torch.eye(4, dtype=torch.float64).expand_as(T_keypoints)
    return direct_pose(F_r, S_r, depth_r, K_r, F_q, S_q, K_q, iterations, starts=torch.stack([identity, T_keypoints]),
                       guard=COMBINED_GUARD)


def intensity_pyramid(rgb, levels=len(ITERATIONS)):
    """The raw-intensity method's features: standardized grayscale, 2×2 means: ``levels`` maps ``(B, 1, H_l, W_l)``."""
    return align.image_pyramid(standardize(grayscale(rgb)), levels)


def handcrafted_pyramid(rgb, levels=len(ITERATIONS)):
    """The hand-made method's features (``tcref.handcrafted``, 3 channels): ``levels`` maps ``(B, 3, H_l, W_l)``."""
    return handcrafted_features.feature_pyramid(grayscale(rgb), levels)


DIRECT = ("intensity", "handcrafted", "warmstart", "ours_vo", "ours")  # the methods that run align_pyramid
COMBINED = {"sift_ours": ("sift_pnp", "ours")}  # keypoints, then a network's pyramid from their answer too
# The run from the identity plain, the one from the keypoints' answer guarded: chosen on the validation town
# (data_small/models/validation/keypoints_and_ours.txt).
COMBINED_GUARD = (False, True)


@torch.no_grad()
def intensity(rgb_r, depth_r, K_r, rgb_q, K_q, iterations=ITERATIONS):
    """Direct alignment of raw intensity: standardized grayscale pyramids (2×2 means), no saliency."""
    levels = len(iterations)
    return direct_pose(intensity_pyramid(rgb_r, levels), None, depth_r, K_r, intensity_pyramid(rgb_q, levels), None,
                   K_q, iterations)


@torch.no_grad()
def handcrafted(rgb_r, depth_r, K_r, rgb_q, K_q, iterations=ITERATIONS):
    """Direct alignment of the hand-made features of ``tcref.handcrafted`` (3 channels), no saliency."""
    levels = len(iterations)
    return direct_pose(handcrafted_pyramid(rgb_r, levels), None, depth_r, K_r, handcrafted_pyramid(rgb_q, levels), None,
                   K_q, iterations)


@torch.no_grad()
def network_outputs(net, rgb_r, rgb_q):
    """Features and saliency of both images in one forward pass of ``2B`` images (``net`` in eval mode):
    ``F_r, S_r, F_q, S_q``, lists of 4 maps, ``[0]`` finest."""
    B = rgb_r.shape[0]
    features, saliency = net(torch.cat([rgb_r, rgb_q]).float())
    return [f[:B] for f in features], [s[:B] for s in saliency], [f[B:] for f in features], [s[B:] for s in saliency]


@torch.no_grad()
def network_pose(net, rgb_r, depth_r, K_r, rgb_q, K_q, iterations=ITERATIONS):
    r"""The learned method: features and saliency of both images, then Eq. (photometric-error).

    One forward pass for the ``2B`` images (:func:`network_outputs`), ``align_pyramid`` with
    identity initialisation.

    Returns:
        T_q_r: ``(B, 4, 4)`` float64. saliency_r, saliency_q: lists of 4 ``(B, 1, H_l, W_l)``.
    """
    F_r, S_r, F_q, S_q = network_outputs(net, rgb_r, rgb_q)
    T_q_r = align.align_pyramid(F_r, S_r, depth_r.float(), K_r.float(), F_q, S_q, K_q.float(),
                                iterations=iterations)[-1]
    return T_q_r.double(), S_r, S_q


TUNED_SIZE = (96, 160)  # (H, W) the classical direct methods' settings were chosen at, their cascade's first stage


def network_at(entry, size):
    """The network of ``entry`` for images of ``size`` ``(H, W)``: ``entry`` itself, or of a tuple of networks
    of one kind (``tcref.evaluate.load_networks``) the one trained nearest that size (by the ratio of the areas)."""
    if not isinstance(entry, tuple):
        return entry
    area = size[0] * size[1]
    return min(entry, key=lambda net: abs(np.log(area / (net.image_size[0] * net.image_size[1]))))


def trained_size(name, networks):
    """``(H, W)`` the direct method ``name`` was made for: its (smallest) network's training size, else ``TUNED_SIZE``."""
    if name not in networks:
        return TUNED_SIZE
    entry = networks[name] if isinstance(networks[name], tuple) else (networks[name],)
    sizes = [net.image_size for net in entry if net.image_size is not None]
    return min(sizes, key=lambda s: s[0] * s[1]) if sizes else TUNED_SIZE


def direct_pyramids(name, networks, rgb_r, rgb_q):
    """The inputs of direct method ``name`` (``intensity``, ``handcrafted`` or a network of ``networks``) for a
    batch of pairs: ``F_r, S_r, F_q, S_q``, lists of maps ``[0]`` finest (``S`` ``None`` without saliency)."""
    if name in networks:
        return network_outputs(network_at(networks[name], rgb_r.shape[-2:]), rgb_r, rgb_q)
    pyramid = {"intensity": intensity_pyramid, "handcrafted": handcrafted_pyramid}[name]
    return pyramid(rgb_r), None, pyramid(rgb_q), None


def cascade_pose(name, networks, rgb_r, depth_r, K_r, rgb_q, K_q, iterations=ITERATIONS, T_keypoints=None,
                 sizes=None, refine_iterations=None):
    """Direct method ``name`` through the cascade over input sizes (``tcref.cascade``), from the trained size of
    its features up to the pair's, from the identity; with ``T_keypoints`` ``(B, 4, 4)`` also the last stage alone
    from it, guarded, and per pair the end of lower cost per valid pixel (as :func:`keypoints_and_direct`).
    ``sizes``: the stages' ``(H, W)``, default ``tcref.cascade.stage_sizes``'s (``[tcref.cascade.round_size(H, W)]``
    is the plain pyramid at the pair's size, resized to multiples of 16 where it must); ``refine_iterations``: the
    counts of the stages after the first (``tcref.cascade.align_cascade``), and of the keypoints' run.
    Returns :func:`direct_pose`'s ``(T_q_r float64, failed, scores)`` and ``(B,)`` bool, True where the end kept
    started at the keypoints' pose."""
    sizes = cascade.stage_sizes(tuple(rgb_r.shape[-2:]), trained_size(name, networks)) if sizes is None else sizes
    features = [lambda r, q: direct_pyramids(name, networks, r, q)] * len(sizes)
    iterates, inputs = cascade.align_cascade(features, rgb_r, depth_r, K_r, rgb_q, K_q, sizes, iterations=iterations,
                                             refine_iterations=refine_iterations)[-1]
    last = iterations if len(sizes) == 1 or refine_iterations is None else refine_iterations
    level_0 = cascade.level_0(inputs)
    if T_keypoints is not None:  # the last stage's features again, from the keypoints' pose
        guarded = align.align_pyramid(*inputs, T_init=T_keypoints.float(), iterations=last, guard=cost_guard)
        with torch.no_grad():
            keep = mean_cost(*level_0, guarded[-1])[0] < mean_cost(*level_0, iterates[-1])[0]  # (B,) ties: identity
        iterates = [torch.where(keep[:, None, None], T_k, T_i) for T_i, T_k in zip(iterates, guarded)]
    else:
        keep = torch.zeros(len(iterates[-1]), dtype=torch.bool)
    scores = confidence.alignment_confidence(*level_0, iterates, last)
    return iterates[-1].double(), torch.zeros(len(iterates[-1]), dtype=torch.bool), scores, keep


NAMES = {"identity": "Identity", "orb_pnp": "ORB + PnP", "sift_pnp": "SIFT + PnP",
         "intensity": "Raw intensity", "handcrafted": "Hand-made", "warmstart": "Warm start", "ours_vo": "Ours (VO)", "ours": "Ours",
         "sift_ours": "SIFT + Ours"}  # key -> label

def label(method):
    """The display name of a method key, e.g. ``"ours"`` -> ``"Ours"``, ``"ours+fallback"`` -> ``"Ours + fallback"``."""
    base, _, suffix = method.partition("+")
    return NAMES.get(base, base) + (f" + {suffix}" if suffix else "")


SCORES = {"orb_pnp": confidence.PNP_SCORES, "sift_pnp": confidence.PNP_SCORES,
          **{m: confidence.DIRECT_SCORES for m in (*DIRECT, *COMBINED)}}  # method -> the confidence scores it gives
CLASSICAL = {"identity": identity, "orb_pnp": orb_pnp, "sift_pnp": sift_pnp, "intensity": intensity,
             "handcrafted": handcrafted}
