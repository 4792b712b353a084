"""Plotting helpers for the notebooks and ``python -m tcref evaluate`` / ``demo``.

Each ``plot_*`` draws on a given matplotlib ``Axes``; each ``figure_*`` builds a whole
figure from a ``results.json`` dict (``tcref.evaluate``) and returns it. Titles, axis
labels with units and legends throughout. Colours are fixed per method so that every
figure of the project reads the same way.
"""

import math
import textwrap

import matplotlib.pyplot as plt
import numpy as np

from tcref.baselines import label
from tcref.metrics import condition_order, condition_pair

COLOURS = {"identity": "0.6", "orb_pnp": "tab:orange", "sift_pnp": "tab:brown", "intensity": "tab:purple",
           "handcrafted": "tab:olive", "warmstart": "tab:cyan", "ours_vo": "tab:blue", "ours": "tab:red",
           "sift_ours": "tab:pink"}  # method -> matplotlib colour
LEVEL_COLOURS = ("tab:red", "tab:green", "tab:orange", "tab:blue")  # levels 0 .. 3 (paper's figure)


def plot_cumulative(ax, errors, title="", max_error=1.0):
    """Cumulative relocalization accuracy: fraction of pairs within x metres, one line per method.

    Args:
        ax: matplotlib Axes.
        errors: ``{method: translation errors (N,) in metres}``.
        title: axes title.
        max_error: right end of the x axis, metres.
    """
    x = np.linspace(0, max_error, 201)
    for method, e in errors.items():
        e = np.sort(np.asarray(e, dtype=np.float64))
        base = method.partition("+")[0]  # "<method>+fallback": the method's colour, dashed
        ax.plot(x, np.searchsorted(e, x, side="right") / max(len(e), 1), color=COLOURS.get(base),
                ls="--" if base != method else "-", label=label(method), lw=2 if base == "ours" else 1.3)
    ax.set(xlim=(0, max_error), ylim=(0, 1), xlabel="translation error threshold (m)",
           ylabel="fraction of pairs", title=title)
    ax.grid(alpha=0.3)


def _per_pair(results, mask=None):
    t = results["per_pair"]["t_m"]
    return {m: np.asarray(v)[mask] if mask is not None else np.asarray(v) for m, v in t.items()}


def figure_cumulative(results, title=None):
    """One panel: every method on every evaluated test pair."""
    figure, ax = plt.subplots(figsize=(6, 4.2))
    title = title or (f"Cumulative relocalization accuracy ({results['pairs']} test pairs, from the identity)\n"
                      "higher at a small threshold is better")
    plot_cumulative(ax, _per_pair(results), title)
    ax.legend(loc="upper left", fontsize=8)  # the curves rise from the lower left
    figure.tight_layout()
    return figure


MIN_PANEL_PAIRS = 6  # a condition pair with fewer test pairs gets no panel of its own


def cumulative_groups(results, min_pairs=MIN_PANEL_PAIRS):
    """The panels of :func:`figure_cumulative_grid`: ``[(title, mask (N,) bool)]`` and the pairs left out.

    Every same-condition pair (``"sunny/sunny"``, ...) goes into one panel, as they are few
    and alike; a pair of different conditions gets its own panel if it has at least
    ``min_pairs`` test pairs.

    Returns:
        panels: list of ``(title, mask)``, masks over ``results["per_pair"]``.
        left_out: ``{"night/snow": n, ...}``, the cross-condition pairs with too few pairs.
    """
    per_pair = results["per_pair"]
    order = condition_order(per_pair["condition_r"] + per_pair["condition_q"])
    keys = np.array([condition_pair(a, b, order) for a, b in zip(per_pair["condition_r"], per_pair["condition_q"])])
    same = np.array([a == b for a, b in zip(per_pair["condition_r"], per_pair["condition_q"])])
    panels = [(f"same condition ({same.sum()})", same)] if same.any() else []
    left_out = {}
    for key in sorted(set(keys[~same]), key=lambda k: [order.index(c) for c in k.split("/")]):
        mask = keys == key
        if mask.sum() >= min_pairs:
            panels.append((f"{key.replace('/', ' – ')} ({mask.sum()})", mask))
        else:
            left_out[str(key)] = int(mask.sum())
    return panels, left_out


def figure_cumulative_grid(results, columns=4, min_pairs=MIN_PANEL_PAIRS):
    """One panel per unordered pair of different conditions (as the paper's Fig. translation-error-plot),
    one for all same-condition pairs; pairs with fewer than ``min_pairs`` test pairs are named, not drawn
    (:func:`cumulative_groups`). The legend takes the first unused panel, or the bottom margin."""
    panels, left_out = cumulative_groups(results, min_pairs)
    rows = math.ceil((len(panels) + 1) / columns)  # + 1: a panel for the legend
    figure, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.6 * rows), squeeze=False,
                                sharex=True, sharey=True, layout="constrained")
    for ax, (title, mask) in zip(axes.flat, panels):
        plot_cumulative(ax, _per_pair(results, mask), title)
        ax.label_outer()
    spare = list(axes.flat[len(panels):])
    for ax in spare:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    spare[0].legend(handles, labels, loc="center", fontsize=9, title="method")
    title = ("Cumulative relocalization accuracy per pair of conditions (reference and query, either way);\n"
             "in brackets: the test pairs of a panel")
    if left_out:
        title += "\n" + textwrap.fill("not drawn, fewer than {} pairs: {}".format(
            min_pairs, ", ".join(f"{k.replace('/', ' – ')} ({n})" for k, n in left_out.items())), 16 * columns + 20)
    figure.suptitle(title)
    return figure


def figure_relative_pose_error(results, methods=("identity", "ours_vo", "ours")):
    """Matrices of the median relative pose error: rows query condition, columns reference condition.

    Each cell shows the median (m) and, below it, the number of test triplets it is over. The
    identity's relative pose error is the references' own distance :math:`\\lVert t(\\hat T_{r_0,r_1}) \\rVert`:
    a method whose loop closes no better than that has learned nothing about the query.
    """
    rpe = results["relative_pose_error"]
    methods = [m for m in methods if m in rpe["methods"] and rpe["methods"][m]["median_m"] is not None]
    conditions = rpe["conditions"]
    per_triplet = results["per_triplet"]
    rows, columns = np.asarray(per_triplet["condition_q"]), np.asarray(per_triplet["condition_r"])
    counts = np.array([[((rows == a) & (columns == b)).sum() for b in conditions] for a in conditions])
    matrices = {m: np.array([[np.nan if v is None else v for v in row] for row in rpe["methods"][m]["matrix"]])
                for m in methods}
    largest = max([np.nanmax(a) for a in matrices.values() if np.isfinite(a).any()] + [1e-3])
    identity = rpe["methods"].get("identity", {}).get("median_m")
    top = min(largest, 2 * identity) if identity else largest  # one far cell must not wash out the others
    columns = min(max(len(methods), 1), 2)  # two matrices a row, so that the cells' text stays readable
    grid_rows = -(-max(len(methods), 1) // columns)
    figure, axes = plt.subplots(grid_rows, columns, figsize=(5.4 * columns, 5.0 * grid_rows), squeeze=False,
                                layout="constrained")
    for ax in axes.flat[len(methods):]:
        ax.set_axis_off()
    for ax, m in zip(axes.flat, methods):
        image = ax.imshow(np.minimum(matrices[m], top), vmin=0, vmax=top, cmap="magma_r")
        for (i, j), v in np.ndenumerate(matrices[m]):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2f}\n{counts[i, j]}", ha="center", va="center", fontsize=9, linespacing=1.1,
                        color="white" if v > 0.6 * top else "black")
        ax.set(xticks=range(len(conditions)), yticks=range(len(conditions)), xlabel="reference condition",
               ylabel="query condition", title=f"{label(m)}: median {rpe['methods'][m]['median_m']:.3f} m")
        ax.set_xticklabels(conditions, rotation=45, ha="right")
        ax.set_yticklabels(conditions)
        ax.label_outer()
    if methods:
        figure.colorbar(image, ax=axes.ravel().tolist(), label="median relative pose error (m)", shrink=0.8,
                        extend="max" if top < largest else "neither")
    capped = f"; colours end at {top:.1f} m, twice the identity's median" if top < largest else ""
    figure.suptitle("Relative pose error per pair of conditions\n" + textwrap.fill(
        "the translation of the loop r0 → q → r1 → r0 through two registrations of the query, no ground truth "
        "needed (lower is better; the identity's is the references' own distance). Each cell: the median (m), "
        f"below it the number of triplets{capped}", 40 * columns + 10), fontsize=11)
    return figure


def plot_relative_saliency(ax, mean, std, title=""):
    """Mean ± std of the relative saliency weight per class (groups) and level (colours); line at 1."""
    classes = list(mean)
    levels = len(next(iter(mean.values()))) if mean else 0
    for level in reversed(range(levels)):  # level 3 first, as the paper
        x = np.arange(len(classes)) + (levels - 1 - level - (levels - 1) / 2) * 0.18
        m = np.array([mean[c][level] for c in classes])
        s = np.array([std[c][level] for c in classes])
        name = f"level {level}" + (" (finest)" if level == 0 else " (coarsest)" if level == levels - 1 else "")
        ax.errorbar(x, m, yerr=s, fmt="o", capsize=2, color=LEVEL_COLOURS[level], label=name)
    ax.axhline(1.0, color="0.5", lw=1, zorder=0)
    ax.set_xticks(range(len(classes)))
    ax.set_xticklabels([c.replace("_", "\n") for c in classes])  # "road\nmarking": no label runs into the next
    ax.set(ylabel="relative saliency weight", title=title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: the error bars stay visible
    ax.grid(alpha=0.3, axis="y")


def figure_relative_saliency(results, method=None):
    """The paper's Fig. relative-saliency-plot for one network (default: the one of ``results``)."""
    method = method or results.get("relative_saliency_method")
    figure, ax = plt.subplots(figsize=(9, 3.8))
    entry = results["relative_saliency_by_method"][method]
    plot_relative_saliency(ax, entry["mean"], entry["std"],
                           f"Relative saliency weight per class and level, {label(method)} "
                           "(mean ± std over the frames)\n"
                           "a class's share of the saliency over its share of the pixels: 1 as the average pixel, "
                           "below 1 trusted less")
    figure.tight_layout()
    return figure


def figure_coverage(results):
    """Success within 0.25 m among the accepted pairs against the share accepted, most confident first: each
    method with the confidence score that separates its successes best (``results["confidence"]``)."""
    figure, ax = plt.subplots(figsize=(10, 4.4), layout="constrained")
    for method, scores in results["confidence"].items():
        rated = {score: entry for score, entry in scores.items() if entry["separation"] is not None}
        if not rated:
            continue
        score = max(rated, key=lambda name: rated[name]["separation"])
        share, success = np.array(rated[score]["coverage"]).T
        ax.plot(share, success, marker=".", color=COLOURS.get(method), lw=2 if method == "ours" else 1.3,
                label=f"{label(method)}: {score}, {rated[score]['separation']:.2f}")
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="share of pairs accepted (most confident first)",
           ylabel="within 0.25 m among the accepted",
           title=f"Coverage against accuracy ({results['pairs']} pairs): each method accepts its most confident "
                 "answers first")
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), title_fontsize=8,
                  title="method: confidence score, separation\n(separation: the chance that one of the\n"
                        "method's successes scores above one of\nits failures; 0.5: chance, 1: perfect)")
    else:  # every method succeeded everywhere, or failed everywhere: no score has anything to separate
        ax.text(0.5, 0.5, "no method has both successes and failures to separate", ha="center", va="center")
    return figure


def benchmark_figures(results):
    """Every figure that ``python -m tcref evaluate`` writes: ``{file stem: figure}``."""
    figures = {"cumulative_accuracy": figure_cumulative(results),
               "cumulative_accuracy_by_condition": figure_cumulative_grid(results)}
    if results["triplets"]:
        figures["relative_pose_error"] = figure_relative_pose_error(results)
    if "relative_saliency_by_method" in results:
        figures["relative_saliency"] = figure_relative_saliency(results)
    if any(results["confidence"].values()):
        figures["coverage"] = figure_coverage(results)
    return figures


def close(figure):
    """Free a figure made here (the CLI makes many)."""
    plt.close(figure)
