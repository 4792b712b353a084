"""The learning curve of the bundled networks on the validation town: learning_curve.json.

Each point is one ``python -m tcref evaluate --data val_town --methods ours,ours_vo
--max-triplets 0 --checkpoint ...`` of a checkpoint kept while the networks trained (all 240
validation pairs, the ceiling included), reduced to what notebook 07 plots:

    python data_small/models/validation/learning_curve.py OUT.json TRIPLETS:FILE.json ...
    python data_small/models/validation/learning_curve.py OUT.json --extend TRIPLETS:FILE.json ...

(``--extend``: keep the points already in ``OUT.json`` and add these.)

``TRIPLETS`` is how many training triplets the checkpoints evaluated in ``FILE.json`` had
seen in all (every part of their chain). The evaluations themselves are not bundled (the
kept checkpoints are not either): the curve is their summary.
"""

import json
import sys
from pathlib import Path

METHODS = ("ours", "ours_vo")  # of each evaluation, those it holds


def point(triplets, results, method):
    """What the curve keeps of one network in one evaluation."""
    saliency = results["relative_saliency_by_method"][method]["mean"]
    return {"triplets": triplets,
            "success@0.25": results["methods"][method]["success@0.25"],
            "auc@1m": results["methods"][method]["auc@1m"],
            "night_success@0.25": results["night"][method]["success@0.25"],
            "ceiling": results["ceiling"][method],
            "car_level3": saliency["car"][3], "person_level3": saliency["person"][3]}


def main(out, *sources):
    curve = {"data": None, "pairs": None, "methods": {}}
    if sources and sources[0] == "--extend":
        with open(out) as f:
            curve, sources = json.load(f), sources[1:]
    for source in sources:
        triplets, path = source.split(":", 1)
        with open(path) as f:
            results = json.load(f)
        town = Path(results["data"]).name  # the town's folder, wherever it was evaluated from
        if curve["data"] not in (None, town) or curve["pairs"] not in (None, results["pairs"]):
            raise ValueError(f"{path}: {results['pairs']} pairs of {town}, not of the curve's town {curve['data']}")
        curve["data"], curve["pairs"] = town, results["pairs"]
        for method in (m for m in METHODS if m in results["methods"]):
            curve["methods"].setdefault(method, []).append(point(int(triplets), results, method))
    for points in curve["methods"].values():
        points.sort(key=lambda p: p["triplets"])
    with open(out, "w") as f:
        json.dump(curve, f, indent=1)


if __name__ == "__main__":
    main(*sys.argv[1:])
