"""The threshold of Ours + fallback (``evaluate --fallback ours:cost:THRESHOLD``), chosen on the validation town.

Ours + fallback answers the identity where Ours' ``cost`` confidence (minus the final cost per
valid pixel, ``tcref.confidence``) is below the threshold. This prints the threshold that
maximises AUC@1m over one evaluation's pairs, a midpoint between two pairs' scores, and the
coarsest rounding of it that keeps the same AUC:

    python -m tcref evaluate --data val_town --out val_eval
    python data_small/models/validation/fallback_threshold.py val_eval/results.json
"""

import json
import sys

import numpy as np


def auc(errors):
    """AUC@1m of translation errors (``tcref.metrics``: the mean of 1 - min(e, 1))."""
    return float(np.mean(1 - np.minimum(errors, 1.0)))


def main(path):
    with open(path) as f:
        per_pair = json.load(f)["per_pair"]
    ours, identity = np.array(per_pair["t_m"]["ours"]), np.array(per_pair["t_m"]["identity"])
    score = np.array(per_pair["scores"]["ours"]["cost"])
    fallback = lambda threshold: auc(np.where(score >= threshold, ours, identity))  # noqa: E731
    ordered = np.sort(score)
    candidates = np.concatenate([[ordered[0] - 1e-3], (ordered[1:] + ordered[:-1]) / 2])  # refuse none, or up to a gap
    best = max(candidates, key=lambda t: (fallback(t), -t))  # ties: the lowest threshold, refusing the fewest
    rounded = next(r for r in (round(best, d) for d in range(2, 8)) if fallback(r) == fallback(best))
    refused = score < rounded
    print(f"Ours: AUC@1m {auc(ours):.3f}; with the fallback below {rounded} {fallback(rounded):.3f}, "
          f"refusing {refused.sum()} pairs, {(refused & (ours > 0.25)).sum()} of them failures (> 0.25 m)")
    print(f"--fallback ours:cost:{rounded}")


if __name__ == "__main__":
    main(*sys.argv[1:])
