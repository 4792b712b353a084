r"""The relocalization metrics: pose errors, accuracy curves, relative pose error, relative saliency.

Conventions: poses as ``tcref.se3`` (``T_q_r`` maps reference-frame points into the
query camera); errors in metres and degrees.

- **Pose error** of an estimate :math:`\hat T_{q,r}` against the truth :math:`T_{q,r}`:
  :math:`E = \hat T_{q,r} T_{q,r}^{-1}` (maps the true query camera frame to the
  estimated one); the translation error :math:`\lVert t(E) \rVert` is the distance
  between the estimated and the true query camera centres, the rotation error the
  angle of :math:`R(E)`.
- **Cumulative relocalization accuracy** (paper Fig. translation-error-plot): the
  fraction of pairs whose translation error is at most :math:`x`, for
  :math:`x \in [0, 1]` m; success rates at 0.1, 0.25, 0.5 m; and its area under the
  curve on [0, 1 m], :math:`\mathrm{AUC} = \int_0^1 P(e \le x)\,dx = \mathrm{mean}(1 - \min(e, 1))`.
- **Relative pose error**, paper Eq. (relative-pose-error), which needs no ground truth:
  :math:`E = \lVert t(\hat T_{r_0,r_1} (T^*_{q,r_1})^{-1} T^*_{q,r_0}) \rVert`, the
  translation of the loop r0 → q → r1 → r0 closed with the references' relative
  pose (visual odometry), with its median per (query condition, reference condition).
- **Relative saliency weight** (paper Fig. relative-saliency-plot): for an image, a
  class :math:`c` and a pyramid level :math:`l`, its share of the saliency weight over
  its share of the pixels, :math:`\frac{\sum_{u \in c} S^l(u) / \sum_u S^l(u)}{|c| / N}`
  (1: as a uniform weighting; below 1: the class is ignored). **Labels at level l**:
  a coarse pixel covers a :math:`2^l \times 2^l` block of the label image, so it
  counts towards each class in proportion to the fraction of its block with that
  class (a 2^l × 2^l average of the one-hot labels), with no majority vote and no
  class lost to sub-sampling. The paper does not say which images count for a class;
  here, those where it covers at least ``MIN_CLASS_SHARE`` of the image. Mean and
  standard deviation over those images.
"""

import math

import numpy as np
import torch
import torch.nn.functional as F

from tcref import se3

THRESHOLDS = (0.1, 0.25, 0.5)  # metres: success rates
CURVE_MAX = 1.0  # metres: the accuracy curve and its AUC span [0, CURVE_MAX]
MIN_CLASS_SHARE = 0.01  # a class counts in an image's relative saliency above 1% of its pixels
CLASSES = {"car": 26, "person": 24, "road": 7, "building": 11, "road_marking": 6, "vegetation": 21,
           "sidewalk": 8, "pole": 17, "sky": 23}  # name -> Cityscapes id (paper's six first)
CONDITIONS = ("sunny", "overcast", "dusk", "night", "rain", "snow")  # display order


def pose_errors(T_q_r_estimate, T_q_r_true):
    """Translation (m) and rotation (deg) errors of estimated poses.

    Args:
        T_q_r_estimate, T_q_r_true: ``(..., 4, 4)``.

    Returns:
        translation_error ``(...)`` metres, rotation_error ``(...)`` degrees.
    """
    E = T_q_r_estimate.double() @ se3.inv(T_q_r_true.double())  # (..., 4, 4): true q -> estimated q
    return E[..., :3, 3].norm(dim=-1), torch.rad2deg(se3.so3_log(E[..., :3, :3]).norm(dim=-1))


def cumulative_accuracy(errors, thresholds):
    """Fraction of ``errors`` ``(N,)`` at most each threshold ``(T,)`` → ``(T,)``."""
    errors, thresholds = torch.as_tensor(errors, dtype=torch.float64), torch.as_tensor(thresholds, dtype=torch.float64)
    return (errors[None, :] <= thresholds[:, None]).double().mean(1)


def area_under_curve(errors, max_error=CURVE_MAX):
    r""":math:`\frac{1}{x_{max}}\int_0^{x_{max}} P(e \le x)\,dx = \mathrm{mean}(1 - \min(e, x_{max}) / x_{max})`."""
    errors = torch.as_tensor(errors, dtype=torch.float64)
    return (1 - errors.clamp(max=max_error) / max_error).mean()


def summarize(translation_error, rotation_error):
    """The table row of one method on some pairs: success rates, medians, AUC, count."""
    t, r = torch.as_tensor(translation_error, dtype=torch.float64), torch.as_tensor(rotation_error, dtype=torch.float64)
    if t.numel() == 0:
        return {f"success@{x}": None for x in THRESHOLDS} | {"median_t_m": None, "median_r_deg": None,
                                                              "auc@1m": None, "n": 0}
    success = cumulative_accuracy(t, THRESHOLDS)
    return {**{f"success@{x}": round(s.item(), 4) for x, s in zip(THRESHOLDS, success)},
            "median_t_m": round(float(np.median(t.numpy())), 4), "median_r_deg": round(float(np.median(r.numpy())), 4),
            "auc@1m": round(area_under_curve(t).item(), 4), "n": t.numel()}


def relative_pose_error(T_r0_r1, T_q_r1, T_q_r0):
    r"""Paper Eq. (relative-pose-error): :math:`\lVert t(\hat T_{r_0,r_1} (T^*_{q,r_1})^{-1} T^*_{q,r_0}) \rVert`.

    Args:
        T_r0_r1: ``(..., 4, 4)`` the references' relative pose (odometry).
        T_q_r1, T_q_r0: ``(..., 4, 4)`` the two independent registrations of the query.

    Returns:
        ``(...)`` metres; 0 for a consistent triplet.
    """
    loop = T_r0_r1.double() @ se3.inv(T_q_r1.double()) @ T_q_r0.double()  # (..., 4, 4) r0 -> r0
    return loop[..., :3, 3].norm(dim=-1)


def median_matrix(values, rows, columns, labels):
    """Median of ``values`` per (row label, column label): ``len(labels)²`` nested lists, ``None`` if empty."""
    values = np.asarray(values, dtype=np.float64)
    rows, columns = np.asarray(rows), np.asarray(columns)
    return [[(round(float(np.median(values[(rows == a) & (columns == b)])), 4)
              if ((rows == a) & (columns == b)).any() else None) for b in labels] for a in labels]


def relative_saliency(saliency, labels, class_ids, min_share=MIN_CLASS_SHARE):
    r"""Relative saliency weight of each class at each level, per image (module docstring).

    Args:
        saliency: list of ``L`` maps ``(B, 1, H / 2^l, W / 2^l)``, ``[0]`` finest.
        labels: ``(B, H, W)`` integer class ids at full resolution.
        class_ids: sequence of ``K`` class ids.
        min_share: a class covering less of an image than this gets NaN there.

    Returns:
        ``(B, K, L)`` float64; NaN where the class is (nearly) absent or the map is all 0.
    """
    ids = torch.as_tensor(list(class_ids), device=labels.device)
    onehot = (labels[:, None] == ids[None, :, None, None]).double()  # (B, K, H, W)
    share = onehot.mean((2, 3))  # (B, K) pixel share at full resolution
    out = []
    for level, S in enumerate(saliency):
        S = S.double()
        size = (labels.shape[-2] >> level, labels.shape[-1] >> level)
        if S.shape[-2:] != size:
            raise ValueError(f"saliency[{level}]: expected size {size} (labels halved {level} times), "
                             f"got {tuple(S.shape[-2:])}")
        fraction = F.avg_pool2d(onehot, 2 ** level) if level else onehot  # (B, K, H_l, W_l)
        weight_share = (fraction * S).sum((2, 3)) / S.sum((2, 3))  # (B, K)
        out.append(weight_share / fraction.mean((2, 3)))
    ratio = torch.stack(out, -1)  # (B, K, L)
    return torch.where((share >= min_share)[..., None] & torch.isfinite(ratio), ratio, math.nan)


def summarize_saliency(ratios, names):
    """Mean and (population) std over images of :func:`relative_saliency` ``(N, K, L)`` → dicts name -> [L]."""
    ratios = ratios.numpy()
    present = np.isfinite(ratios)
    mean, std = {}, {}
    for k, name in enumerate(names):
        if present[:, k, 0].any():
            mean[name] = [round(float(np.nanmean(ratios[:, k, l])), 4) for l in range(ratios.shape[2])]
            std[name] = [round(float(np.nanstd(ratios[:, k, l])), 4) for l in range(ratios.shape[2])]
    return mean, std, {name: int(present[:, k, 0].sum()) for k, name in enumerate(names) if name in mean}


KEYFRAME_LEVEL = 3  # the coarsest level, where the registration's basin is decided


def keyframe_score(saliency, level=KEYFRAME_LEVEL):
    r"""Saliency-based keyframe score (paper §5, Discussion: future work): :math:`\mathrm{mean}_u S^l(u)` per image.

    The saliency maps depend on one image only, so they can judge a frame before it is
    ever registered. The score compares frames under one network: a constant factor on
    the saliency does not change a registration (it cancels in the Gauss-Newton step), so
    a low score says that the network trusts less of this frame than of others, not that
    the frame's pixels weigh less in its own registration (notebook 10).

    Args:
        saliency: list of ``(B, 1, H_l, W_l)`` maps, ``[0]`` finest.
        level: which level to score.

    Returns:
        ``(B,)`` in [0, 1].
    """
    return saliency[level].double().mean((1, 2, 3))


def class_share(labels, class_ids):
    """Fraction of each image's pixels whose label is one of ``class_ids``: ``(B, H, W)`` → ``(B,)``."""
    return torch.isin(labels, torch.as_tensor(list(class_ids), device=labels.device)).double().mean((1, 2))


def condition_order(conditions):
    """Conditions in display order: ``CONDITIONS`` first, any other alphabetically."""
    conditions = set(conditions)
    return [c for c in CONDITIONS if c in conditions] + sorted(conditions - set(CONDITIONS))


def condition_pair(condition_r, condition_q, order):
    """The unordered key of a pair's conditions, e.g. ``"sunny/night"`` (display order)."""
    a, b = sorted([condition_r, condition_q], key=order.index)
    return f"{a}/{b}"
