"""Plotting helpers for the notebooks and ``python -m tcref evaluate`` / ``demo``.

Each ``plot_*`` draws on a given matplotlib ``Axes``; each ``figure_*`` builds a whole
figure from a ``results.json`` dict (``tcref.evaluate``) and returns it. Titles, axis
labels with units and legends throughout. Colours are fixed per method so that every
figure of the project reads the same way.
"""

import math

import matplotlib.pyplot as plt
import numpy as np

from tcref.baselines import NAMES
from tcref.metrics import condition_order, condition_pair

COLOURS = {"identity": "0.6", "orb_pnp": "tab:orange", "sift_pnp": "tab:brown", "intensity": "tab:purple",
           "handcrafted": "tab:olive", "warmstart": "tab:cyan", "ours_vo": "tab:blue", "ours": "tab:red"}  # method -> matplotlib colour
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
        ax.plot(x, np.searchsorted(e, x, side="right") / max(len(e), 1), color=COLOURS.get(method),
                label=NAMES.get(method, method), lw=2 if method == "ours" else 1.3)
    ax.set(xlim=(0, max_error), ylim=(0, 1), xlabel="translation error threshold (m)",
           ylabel="fraction of pairs", title=title)
    ax.grid(alpha=0.3)


def _per_pair(results, mask=None):
    t = results["per_pair"]["t_m"]
    return {m: np.asarray(v)[mask] if mask is not None else np.asarray(v) for m, v in t.items()}


def figure_cumulative(results, title=None):
    """One panel: every method on every evaluated test pair."""
    figure, ax = plt.subplots(figsize=(6, 4.2))
    title = title or f"Cumulative relocalization accuracy ({results['pairs']} test pairs)"
    plot_cumulative(ax, _per_pair(results), title)
    ax.legend(loc="upper left", fontsize=8)  # the curves rise from the lower left
    figure.tight_layout()
    return figure


def figure_cumulative_grid(results, columns=4):
    """One panel per unordered condition pair (as the paper's Fig. translation-error-plot)."""
    per_pair = results["per_pair"]
    order = condition_order(per_pair["condition_r"] + per_pair["condition_q"])
    keys = np.array([condition_pair(a, b, order) for a, b in zip(per_pair["condition_r"], per_pair["condition_q"])])
    groups = list(results["by_condition"])
    rows = math.ceil(len(groups) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.6 * rows), squeeze=False,
                                sharex=True, sharey=True)
    for ax, key in zip(axes.flat, groups):
        mask = keys == key
        plot_cumulative(ax, _per_pair(results, mask), f"{key.replace('/', ' – ')} ({mask.sum()})")
        ax.label_outer()
    for ax in axes.flat[len(groups):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    figure.suptitle("Cumulative relocalization accuracy per pair of conditions (reference and query, either way)")
    figure.tight_layout(rect=(0, 0.05, 1, 1))
    return figure


def figure_relative_pose_error(results, methods=("ours_vo", "ours")):
    """Matrices of the median relative pose error: rows query condition, columns reference condition."""
    rpe = results["relative_pose_error"]
    methods = [m for m in methods if m in rpe["methods"] and rpe["methods"][m]["median_m"] is not None]
    conditions = rpe["conditions"]
    matrices = {m: np.array([[np.nan if v is None else v for v in row] for row in rpe["methods"][m]["matrix"]])
                for m in methods}
    top = max([np.nanmax(a) for a in matrices.values() if np.isfinite(a).any()] + [1e-3])
    figure, axes = plt.subplots(1, max(len(methods), 1), figsize=(4.6 * max(len(methods), 1), 4.2), squeeze=False)
    for ax, m in zip(axes[0], methods):
        image = ax.imshow(matrices[m], vmin=0, vmax=top, cmap="magma_r")
        for (i, j), v in np.ndenumerate(matrices[m]):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if v > 0.6 * top else "black")
        ax.set(xticks=range(len(conditions)), yticks=range(len(conditions)), xlabel="reference condition",
               ylabel="query condition", title=f"{NAMES.get(m, m)}: median {rpe['methods'][m]['median_m']:.3f} m")
        ax.set_xticklabels(conditions, rotation=45, ha="right")
        ax.set_yticklabels(conditions)
        figure.colorbar(image, ax=ax, label="median relative pose error (m)", shrink=0.8)
    figure.tight_layout()
    return figure


def plot_relative_saliency(ax, mean, std, title=""):
    """Mean ± std of the relative saliency weight per class (groups) and level (colours); line at 1."""
    classes = list(mean)
    levels = len(next(iter(mean.values()))) if mean else 0
    for level in reversed(range(levels)):  # level 3 first, as the paper
        x = np.arange(len(classes)) + (levels - 1 - level - (levels - 1) / 2) * 0.18
        m = np.array([mean[c][level] for c in classes])
        s = np.array([std[c][level] for c in classes])
        ax.errorbar(x, m, yerr=s, fmt="o", capsize=2, color=LEVEL_COLOURS[level], label=f"level {level}")
    ax.axhline(1.0, color="0.5", lw=1, zorder=0)
    ax.set_xticks(range(len(classes)))
    ax.set_xticklabels(classes)
    ax.set(ylabel="relative saliency weight", title=title)
    ax.legend(fontsize=8, ncol=4)
    ax.grid(alpha=0.3, axis="y")


def figure_relative_saliency(results, method=None):
    """The paper's Fig. relative-saliency-plot for one network (default: the one of ``results``)."""
    method = method or results.get("relative_saliency_method")
    figure, ax = plt.subplots(figsize=(8, 3.8))
    entry = results["relative_saliency_by_method"][method]
    plot_relative_saliency(ax, entry["mean"], entry["std"],
                           f"Relative saliency weight per class and level, {NAMES.get(method, method)}")
    figure.tight_layout()
    return figure


def benchmark_figures(results):
    """Every figure that ``python -m tcref evaluate`` writes: ``{file stem: figure}``."""
    figures = {"cumulative_accuracy": figure_cumulative(results),
               "cumulative_accuracy_by_condition": figure_cumulative_grid(results)}
    if results["triplets"]:
        figures["relative_pose_error"] = figure_relative_pose_error(results)
    if "relative_saliency_by_method" in results:
        figures["relative_saliency"] = figure_relative_saliency(results)
    return figures


def close(figure):
    """Free a figure made here (the CLI makes many)."""
    plt.close(figure)
