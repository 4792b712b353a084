r"""The real-image benchmark, ``python -m tcref real-bench``: every method on a real stereo pair, cut and resized.

The pairs are those of ``tcref.middlebury.real_pairs`` (the Middlebury 2014 *Motorcycle* pair that
scikit-image ships, or a Middlebury folder given with ``--middlebury``): 23 pairs of one scene, the whole
image at 1/1, 1/2 and 1/4 of its size and crops of the bundled networks' training sizes. Each is run as
shot and under photometric changes of the query (``VARIANTS``: the paper's conditions change the light), so
69 pairs. A method succeeds on a pair when its translation error is below 10% of the baseline
(``SUCCESS_SHARE``; 19.3 mm for the Motorcycle pair, whose rotation is exactly 0).

The direct methods run both at the pair's size (the plain pyramid, resized to multiples of 16 where the
network needs it) and through the cascade over input sizes (``tcref.cascade``); SIFT + Ours is the method
``tcref.register`` uses. ``results.json`` holds per method the pairs within the threshold, their share and
the median error (all pairs and the successes), per variant and per pair.
"""

import time

import numpy as np
import torch

from tcref import baselines, cascade, metrics, middlebury

SUCCESS_SHARE = 0.1  # success: translation error below this share of the baseline
# Photometric changes of the query (its pixels q in [0, 1]); seeded noise. "as shot" leaves it as it is.
VARIANTS = {
    "as shot": None,
    "dim": dict(gain=(0.3, 0.3, 0.3), gamma=1.4, noise=0.01),  # a dark exposure with sensor noise
    "warm light": dict(gain=(1.1, 0.85, 0.55), gamma=0.8, noise=0.0),  # a low, orange light (dusk-like)
}
# method row -> (method, cascade): the plain pyramid at the pair's size, or the cascade over input sizes
ROWS = {"identity": ("identity", False), "sift_pnp": ("sift_pnp", False), "intensity": ("intensity", False),
        "intensity+cascade": ("intensity", True), "handcrafted": ("handcrafted", False),
        "handcrafted+cascade": ("handcrafted", True), "ours": ("ours", False), "ours+cascade": ("ours", True),
        "sift_ours+cascade": ("sift_ours", True)}


def vary(rgb, variant, seed=0):
    """The query ``(B, 3, H, W)`` under a photometric change of ``VARIANTS``: :math:`g_c\\,q^\\gamma + n`, clipped."""
    change = VARIANTS[variant]
    if change is None:
        return rgb
    noise = torch.randn(rgb.shape, generator=torch.Generator().manual_seed(seed)) * change["noise"]
    gain = torch.tensor(change["gain"]).view(1, 3, 1, 1)
    return (gain * rgb.clamp(min=0) ** change["gamma"] + noise).clamp(0, 1)


@torch.no_grad()
def run_row(row, pair, networks):
    """``T_q_r`` ``(1, 4, 4)`` float64 of method row ``row`` (``ROWS``) on one pair of ``tcref.middlebury``'s."""
    method, use_cascade = ROWS[row]
    args = (pair["rgb_r"], pair["depth_r"], pair["K_r"], pair["rgb_q"], pair["K_q"])
    if method in ("identity", "sift_pnp"):
        return baselines.CLASSICAL[method](*args)[0]
    sizes = None if use_cascade else [cascade.round_size(*pair["rgb_r"].shape[-2:])]
    if method == "sift_ours":
        T_keypoints = baselines.sift_pnp(*args)[0]
        return baselines.cascade_pose("ours", networks, *args, T_keypoints=T_keypoints, sizes=sizes)[0]
    return baselines.cascade_pose(method, networks, *args, sizes=sizes)[0]


def run_real_benchmark(stereo, networks, rows=tuple(ROWS), variants=tuple(VARIANTS), progress=print):
    """Every row of ``rows`` on every pair of ``tcref.middlebury.real_pairs(stereo)`` under each variant.

    Args:
        stereo: a ``tcref.middlebury.StereoPair``. networks: ``{"ours": net or tuple}`` (``tcref.evaluate.load_networks``).
        rows, variants: subsets of ``ROWS`` and ``VARIANTS``. progress: called with a line per pair (or ``None``).

    Returns:
        the ``results.json`` dict (module docstring).
    """
    threshold = SUCCESS_SHARE * stereo.baseline_m
    pairs = middlebury.real_pairs(stereo)
    per_pair, seconds = [], {row: 0.0 for row in rows}
    for variant in variants:
        for index, (name, pair) in enumerate(pairs):
            pair = {**pair, "rgb_q": vary(pair["rgb_q"], variant, seed=index)}
            errors = {}
            for row in rows:
                start = time.perf_counter()
                T = run_row(row, pair, networks)
                seconds[row] += time.perf_counter() - start
                errors[row] = round(metrics.pose_errors(T, pair["T_q_r"])[0].item(), 6)
            per_pair.append({"pair": name, "variant": variant, "size": list(pair["rgb_r"].shape[-2:][::-1]),
                             "t_m": errors})
            if progress:
                progress(f"{variant:>10} {name:<26}" + " ".join(f"{1000 * e:9.1f}" for e in errors.values()))

    def summary(entries):
        out = {}
        for row in rows:
            t = np.array([entry["t_m"][row] for entry in entries])
            success = t < threshold
            out[row] = {"within": int(success.sum()), "n": len(t), "share": round(float(success.mean()), 4),
                        "median_mm": round(1000 * float(np.median(t)), 2),
                        "median_mm_successes": round(1000 * float(np.median(t[success])), 2) if success.any() else None}
        return out

    return {"threshold_m": threshold, "baseline_m": stereo.baseline_m, "pairs": len(pairs), "variants": list(variants),
            "methods": summary(per_pair),
            "by_variant": {v: summary([e for e in per_pair if e["variant"] == v]) for v in variants},
            "seconds": {row: round(s, 1) for row, s in seconds.items()}, "per_pair": per_pair}


def format_table(results, subset=None):
    """The table of ``results["methods"]`` (or of one variant's) as aligned text."""
    rows = results["methods"] if subset is None else results["by_variant"][subset]
    header = f"{'method':<28}{'within ' + format(1000 * results['threshold_m'], '.1f') + ' mm':>18}{'median':>11}"
    lines = [header, "-" * len(header)]
    for row, r in rows.items():
        method, _, suffix = row.partition("+")
        name = baselines.label(method) + (" + cascade" if suffix else "")
        lines.append(f"{name:<28}{r['within']:>10} / {r['n']:<4}{r['share']:>4.0%}{r['median_mm']:>8.1f} mm")
    return "\n".join(lines)
