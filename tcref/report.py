"""``results.json`` for people: the accuracy and ceiling tables as text, and the figures written to files.

The dict is :func:`tcref.evaluate.run_benchmark`'s (its keys are listed there); the figures are
``tcref.viz``'s. Used by ``python -m tcref evaluate``, ``python -m tcref demo`` and notebook 08.
"""

from pathlib import Path

from tcref import baselines
from tcref.files import write_atomically, write_json


TABLE_LEGEND = ("<0.1 m, <0.25 m, <0.5 m: share of the pairs whose estimated query camera lies within that distance\n"
                "of the true one; median t, median R: median translation and rotation error; AUC@1m: the area\n"
                "under the cumulative accuracy curve up to 1 m (1: every pair exact); n: pairs")
FILES = {"results": "every number above, per pair and per triplet",
         "cumulative_accuracy": "share of pairs within each error, per method",
         "cumulative_accuracy_by_condition": "the same per pair of conditions",
         "relative_pose_error": "median loop error per pair of conditions",
         "relative_saliency": "saliency per class and level",
         "coverage": "accuracy among the pairs a method is most confident of"}  # file stem -> what it shows


def format_ceiling(results):
    """The ceiling as aligned text: within 0.25 m from the identity, then from the truth per schedule,
    followed by a line that says what the columns are."""
    keys = list(next(iter(results["ceiling"].values()), {}))
    starts = results.get("starts", 1)
    header = f"{'method':<17}{'identity' if starts == 1 else f'{starts} starts':>10}" + "".join(
        f"{'truth ' + k:>18}" for k in keys)
    lines = ["within 0.25 m, started at" + (" (the pyramid guarded)" if results.get("guard") else ""), header,
             "-" * len(header)]
    for m, row in results["ceiling"].items():
        lines.append(f"{baselines.label(m):<17}{results['methods'][m]['success@0.25']:>10.1%}"
                     + "".join(f"{row[k]:>18.1%}" for k in keys))
    first = "identity: from no motion, as in the accuracy table" if starts == 1 else \
        f"{starts} starts: the best of {starts} starting poses"
    lines.append(first + "; truth a,b,c,d: from the true pose with a, b, c, d\n"
                 "Gauss-Newton iterations on levels 3 (coarsest) to 0 (finest); a 0 skips the level")
    return "\n".join(lines)


def identity_on_night(results):
    """The methods whose every answer on the pairs with a night frame is the identity's (PnP that gave up)."""
    per_pair, t = results["per_pair"], results["per_pair"]["t_m"]
    night = [i for i, pair in enumerate(zip(per_pair["condition_r"], per_pair["condition_q"])) if "night" in pair]
    return [m for m in t if m != "identity" and night and all(t[m][i] == t["identity"][i] for i in night)]


def format_table(results, subset="methods", medians=True):
    """The accuracy table of ``results[subset]`` as aligned text (one row per method); ``medians=False`` leaves
    out the median errors, which over failed alignments depend on the last bits of the floats."""
    header = (f"{'method':<17}{'<0.1 m':>8}{'<0.25 m':>9}{'<0.5 m':>8}"
              + (f"{'median t':>10}{'median R':>10}" if medians else "") + f"{'AUC@1m':>8}{'n':>5}")
    lines = [header, "-" * len(header)]
    for m, row in results[subset].items():
        if row["n"] == 0:
            continue
        lines.append(f"{baselines.label(m):<17}{row['success@0.1']:>8.1%}{row['success@0.25']:>9.1%}"
                     f"{row['success@0.5']:>8.1%}"
                     + (f"{row['median_t_m']:>8.3f} m{row['median_r_deg']:>8.2f}°" if medians else "")
                     + f"{row['auc@1m']:>8.3f}{row['n']:>5}")
    return "\n".join(lines)


def write_outputs(results, out):
    """``results.json`` and the plots of ``tcref.viz`` in folder ``out``, each written atomically.

    Returns:
        list of the paths written.
    """
    from tcref import viz  # here: matplotlib only when plotting

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [write_json(out / "results.json", results)]
    for name, figure in viz.benchmark_figures(results).items():
        paths.append(write_atomically(out / f"{name}.png", lambda tmp: figure.savefig(tmp, format="png", dpi=110)))
        viz.close(figure)
    return paths


def use_file_backend():
    """Plot to files only (matplotlib's Agg backend): the command line never opens a window."""
    import matplotlib

    matplotlib.use("Agg")
