r"""Knowing when a relocalization failed: confidence scores, how well they separate, coverage.

A direct alignment that fails does not fail gently: it ends metres from the truth, often
farther than the identity it started from. A user who can tell such an answer apart can
refuse it (and keep the prior pose, or ask for another reference). Every score here is
*higher = more confident*, one number per pair, computed from what the method itself
sees (never the ground truth):

- ``cost``: minus the final cost of Eq. (photometric-error) at level 0 per valid pixel,
  :math:`-E(T^*) / |V(T^*)|` (``tcref.guard.mean_cost``);
- ``valid``: the share of reference pixels valid at the final pose (positive depth, in
  front of the query, inside it), :math:`|V(T^*)| / N`;
- ``levels``: agreement between the pyramid's two finest levels, minus the distance (m)
  between the camera centres of level 1's last estimate and the final one,
  :math:`-\lVert t(T^* (T^{(1)})^{-1}) \rVert`: a converged alignment barely moves at level 0;
- ``inliers``: for keypoints + PnP, the RANSAC inlier count (0 where it gave up).

:func:`separation` says how well a score tells successes from failures (the area under
the ROC curve: the probability that a random success scores above a random failure, 0.5
for a useless score), and :func:`coverage_curve` how accurate the accepted pairs are when
only the most confident share of them is accepted.
"""

import numpy as np
import torch

from tcref import se3
from tcref.guard import mean_cost

SHARES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)  # accepted shares of the coverage curve
DIRECT_SCORES = ("cost", "valid", "levels")  # the scores of a direct alignment
PNP_SCORES = ("inliers",)


@torch.no_grad()
def alignment_confidence(F_r, S_r, D_r, K_r, F_q, S_q, K_q, iterates, iterations):
    """The scores of a direct alignment (module docstring).

    Args:
        F_r, S_r, F_q, S_q: level-0 features ``(B, C, H, W)`` and saliency ``(B, 1, H, W)``
            (or ``None`` for 1) of the alignment.
        D_r: ``(B, 1, H, W)`` reference depth; K_r, K_q: ``(B, 3, 3)`` at level 0.
        iterates: the list of ``tcref.align.align_pyramid``, coarsest level first.
        iterations: its iteration counts, coarsest level first (the last one is level 0).

    Returns:
        dict ``cost``, ``valid``, ``levels`` of ``(B,)`` float64 tensors.
    """
    T = iterates[-1]  # (B, 4, 4)
    mean, count = mean_cost(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T)  # (B,) each
    before_level_0 = len(iterates) - 1 - iterations[-1]  # index of level 1's last iterate
    T_level_1 = iterates[before_level_0] if before_level_0 >= 0 else torch.eye(4, dtype=T.dtype).expand_as(T)
    moved = (T.double() @ se3.inv(T_level_1.double()))[:, :3, 3].norm(dim=-1)  # (B,) metres
    return {"cost": -mean.double(),
            "valid": count.double() / D_r[0].numel(),
            "levels": -moved}


def separation(score, success):
    r"""Area under the ROC curve of ``score`` ``(N,)`` for ``success`` ``(N,)`` bool.

    :math:`P(s_i > s_j) + \tfrac12 P(s_i = s_j)` over successes :math:`i` and failures
    :math:`j` (the Mann-Whitney statistic over :math:`n_1 n_0`), from mid-ranks. ``None``
    when there are no successes or no failures.
    """
    score, success = np.asarray(score, dtype=np.float64), np.asarray(success, dtype=bool)
    n_1, n_0 = int(success.sum()), int((~success).sum())
    if n_1 == 0 or n_0 == 0:
        return None
    order = np.argsort(score, kind="stable")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    for value in np.unique(score):  # ties share their mean rank
        tied = score == value
        ranks[tied] = ranks[tied].mean()
    return float((ranks[success].sum() - n_1 * (n_1 + 1) / 2) / (n_1 * n_0))


def coverage_curve(score, success, shares=SHARES):
    """Success among the accepted pairs when only the most confident ``share`` of them is accepted.

    Pairs are ranked by ``score`` (highest first; ties keep their order), and the first
    ``ceil(share N)`` accepted. Returns a list of ``[share, success rate]``.
    """
    score, success = np.asarray(score, dtype=np.float64), np.asarray(success, dtype=bool)
    ranked = success[np.argsort(-score, kind="stable")]
    return [[share, round(float(ranked[:max(1, int(np.ceil(share * len(ranked))))].mean()), 4)]
            for share in shares] if len(ranked) else []
