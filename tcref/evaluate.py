r"""The relocalization benchmark: every method on the test pairs, ``results.json`` and the plots.

The metrics (pose error, cumulative accuracy, relative pose error, relative saliency)
are defined in :mod:`tcref.metrics`; this module runs the methods of
:mod:`tcref.baselines` and the trained networks on the pairs and triplets of a dataset
and collects them.

``results.json`` (``python -m tcref evaluate``, :mod:`tcref.evaluate_cli`; ``n`` pairs per row; ``data`` is the
dataset folder's name):

- ``methods``, ``night`` (pairs with a night frame), ``by_condition`` ({"sunny/night": ...}):
  per method ``success@0.1``, ``success@0.25``, ``success@0.5``, ``median_t_m``,
  ``median_r_deg``, ``auc@1m``, ``n``; ``failures``: pairs where PnP gave up;
- ``relative_pose_error``: ``conditions``, and per method ``median_m`` and ``matrix``
  (rows: query condition, columns: reference condition, ``None`` where empty);
- ``relative_saliency`` {class: [L0, L1, L2, L3] means} and ``relative_saliency_std`` of
  ``relative_saliency_method`` (Ours), ``relative_saliency_by_method`` for every network;
- ``ceiling`` and ``ceiling_night`` {method: {"16,12,8,4": share, "0,12,8,4": ..., "0,0,8,4": ...}}: the
  share of pairs within 0.25 m when a direct method starts *at the truth*, with the pyramid as run and
  with its coarsest one or two levels left out (:func:`ceiling_schedules`): the bound its alignment
  puts on it, beside ``methods`` (started at the identity);
- ``confidence`` {method: {score: {"separation", "coverage"}}}: how well each confidence score of
  ``tcref.confidence`` tells the pairs within 0.25 m from the rest, and success among the accepted
  pairs as the accepted share grows;
- ``iterations``, ``guard``, ``starts`` (1, or 9 with ``--multistart``), ``fallback``: how the direct methods ran;
- ``per_pair`` and ``per_triplet``: the errors (and ``scores``, ``ceiling_t_m``) of every pair and triplet.
"""

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from tcref import baselines, confidence
from tcref.metrics import (CLASSES, condition_order, condition_pair, median_matrix, pose_errors,
                           relative_pose_error, relative_saliency, summarize, summarize_saliency)
from tcref.net import FeatureSaliencyNet
from tcref.starts import START_GRID


def load_networks(paths):
    """Trained networks by method name (``"ours"``: full loss, ``"ours_vo"``: accuracy loss alone,
    ``"warmstart"``: the phase-0 regression onto hand-made features).

    The name comes from the training recipe stored in the checkpoint. Two checkpoints of one kind trained at
    different image sizes are kept together, a tuple smallest first: a batch of images is run by the one trained
    nearest its size (``tcref.baselines.network_at``), each stage of the cascade too.

    Raises:
        FileNotFoundError: a path does not exist (the message says how to make it).
        ValueError: not a tcref checkpoint, or two checkpoints of the same kind.
    """
    networks = {}
    for path in map(Path, paths):
        if not path.exists():
            loss = "warmstart" if "warm" in path.stem else "vo" if "vo" in path.stem else "full"
            raise FileNotFoundError(f"{path}: no such checkpoint; train one with python -m tcref train "
                                    f"--loss {loss} --out {path} (or pass --checkpoint with other files)")
        net = FeatureSaliencyNet.load(path)
        recipe = net.recipe
        if recipe.get("loss") not in ("full", "vo", "warmstart"):
            raise ValueError(f"{path}: the checkpoint does not record its training loss (full, vo or warmstart)")
        name = {"full": "ours", "vo": "ours_vo", "warmstart": "warmstart"}[recipe["loss"]]
        if name in networks:  # a second network of one kind: for another size (the cascade's stages)
            family = networks[name] if isinstance(networks[name], tuple) else (networks[name],)
            sizes = [other.image_size for other in family]
            if net.image_size is None or None in sizes or net.image_size in sizes:
                raise ValueError(f"{path}: a second checkpoint trained with --loss {recipe['loss']} at the same "
                                 f"image size (two of one kind must be for different sizes)")
            net = tuple(sorted(family + (net,), key=lambda n: n.image_size[0] * n.image_size[1]))
        networks[name] = net
    return networks


def size_warnings(root, networks, factor=1.5):
    """One line for each network that would run on the images of dataset ``root`` at a size more than ``factor``
    times (or less than ``1 / factor`` of) the size it was trained at, without the cascade."""
    nets = [net for entry in networks.values() for net in (entry if isinstance(entry, tuple) else (entry,))]
    if all(net.image_size is None for net in nets):  # no network records its size (or none is loaded)
        return []
    from tcref.data import load_manifest

    W, H = load_manifest(root)["image_size"]
    lines = []
    for name, entry in networks.items():
        net = baselines.network_at(entry, (H, W))
        if net.image_size is None:
            continue
        ratio = (H * W / (net.image_size[0] * net.image_size[1])) ** 0.5
        if not 1 / factor <= ratio <= factor:
            lines.append(f"warning: {baselines.label(name)} was trained on {net.image_size[1]}x{net.image_size[0]} "
                         f"images and runs here on {W}x{H}: its basin is measured in pixels; --cascade registers "
                         f"from its own size up")
    return lines


def collate_frames(frames):
    """Stack the fields the methods read from a list of frame dicts (``PairDataset`` items' ``"r"`` / ``"q"``)."""
    return {field: torch.stack([torch.as_tensor(frame[field]) for frame in frames])
            for field in ("rgb", "depth", "K", "labels", "T_w_c")}


def pair_batches(pairs, pair_ids=None, batch_size=16):
    """The pairs ``pair_ids`` (default: all) of a ``PairDataset`` in batches of ``batch_size``:
    ``(ids, items, r, q, T_true)``, with ``r``, ``q`` from :func:`collate_frames` and ``T_true`` ``(B, 4, 4)`` float64."""
    pair_ids = list(range(len(pairs))) if pair_ids is None else pair_ids
    for start in range(0, len(pair_ids), batch_size):
        ids = pair_ids[start:start + batch_size]
        items = [pairs[i] for i in ids]
        r, q = collate_frames([item["r"] for item in items]), collate_frames([item["q"] for item in items])
        yield ids, items, r, q, torch.stack([torch.as_tensor(item["T_q_r"], dtype=torch.float64) for item in items])


def frame_keys(row):
    """The frames of a row of ``PairDataset.pairs`` ``(sequence_r, r, sequence_q, q)`` or of
    ``TripletDataset.triplets`` ``(sequence_r, r0, r1, sequence_q, q)``, each as ``(sequence, index)``:
    a frame's identity in the benchmark (not its pose: a car that stands still films two frames at one pose)."""
    sequence_r, *references, sequence_q, q = row
    return [(sequence_r, index) for index in references] + [(sequence_q, q)]


def ceiling_schedules(iterations=baselines.ITERATIONS):
    """The iteration counts of the ceiling: the pyramid as run, then with its coarsest level left out, then
    its two coarsest (``(16, 12, 8, 4)``, ``(0, 12, 8, 4)``, ``(0, 0, 8, 4)``), coarsest level first, without repeats."""
    return list(dict.fromkeys([tuple(iterations)] + [(0,) * k + tuple(iterations[k:]) for k in (1, 2)]))


def schedule_key(iterations):
    """``(0, 12, 8, 4)`` -> ``"0,12,8,4"``, the key of a schedule in ``results.json``."""
    return ",".join(map(str, iterations))


def _register(methods, networks, r, q, T_true=None, iterations=baselines.ITERATIONS, guard=False, starts=None,
              cascade=False, refine=None):
    """Every method on a batch: ``{name: (T_q_r (B, 4, 4), failed (B,), scores, saliency_r, saliency_q)}``; with
    ``T_true`` also the ceiling, ``{name: {schedule key: T_q_r}}`` of every direct method started at the truth.
    ``guard``: the direct methods run ``align_pyramid`` with its guard; ``starts`` ``(K, 4, 4)``: from these
    (``tcref.starts.align_from_starts``) instead of the identity (the ceiling starts at the truth alone);
    ``cascade``: the direct methods from the identity run the cascade over input sizes
    (``tcref.baselines.cascade_pose``; the ceiling starts at the truth at the pair's size)."""
    out, ceiling, pyramids = {}, {}, {}  # pyramids: each direct method's features, once per batch
    for name in methods:
        if name not in baselines.DIRECT and name not in baselines.COMBINED:
            out[name] = baselines.CLASSICAL[name](r["rgb"], r["depth"], r["K"], q["rgb"], q["K"]) + (None, None)
            continue
        direct = baselines.COMBINED[name][1] if name in baselines.COMBINED else name
        if direct not in pyramids:
            pyramids[direct] = baselines.direct_pyramids(direct, networks, r["rgb"], q["rgb"])
        F_r, S_r, F_q, S_q = pyramids[direct]
        if name in baselines.COMBINED:  # the keypoints' answer as a second start (their own row reused if it ran)
            keypoints = baselines.COMBINED[name][0]
            T_keypoints = (out.get(keypoints) or baselines.CLASSICAL[keypoints](r["rgb"], r["depth"], r["K"],
                                                                                  q["rgb"], q["K"]))[0]
            if cascade:
                out[name] = baselines.cascade_pose(direct, networks, r["rgb"], r["depth"].float(), r["K"].float(),
                                                   q["rgb"], q["K"].float(), iterations, T_keypoints,
                                                   refine_iterations=refine)[:3] + (None, None)
            else:
                out[name] = baselines.keypoints_and_direct(T_keypoints, F_r, S_r, r["depth"].float(), r["K"].float(),
                                                           F_q, S_q, q["K"].float(), iterations) + (None, None)
            continue
        inputs = (F_r, S_r, r["depth"].float(), r["K"].float(), F_q, S_q, q["K"].float())
        if cascade:
            registered = baselines.cascade_pose(name, networks, r["rgb"], r["depth"].float(), r["K"].float(), q["rgb"],
                                                q["K"].float(), iterations, refine_iterations=refine)[:3]
        else:
            registered = baselines.direct_pose(*inputs, iterations=iterations, guard=guard, starts=starts)
        out[name] = registered + ((S_r, S_q) if name in networks else (None, None))
        if T_true is not None:
            ceiling[name] = {schedule_key(s): baselines.direct_pose(*inputs, iterations=s, T_init=T_true.float(),
                                                                    with_scores=False, guard=guard)[0]
                             for s in ceiling_schedules(iterations)}
    return out, ceiling


def evenly_spaced(count, limit):
    """``limit`` indices spread evenly over ``range(count)`` (all of them if ``limit`` is None or larger)."""
    if limit is None or limit >= count:
        return list(range(count))
    return sorted(set(np.linspace(0, count - 1, limit).round().astype(int).tolist()))


@torch.no_grad()
def network_accuracy(net, pairs, pair_ids, batch_size=16, iterations=baselines.ITERATIONS):
    """``summarize`` (success rates, medians, AUC) of a network on the pairs ``pair_ids`` of a ``PairDataset``,
    with ``ceiling@0.25``: the share within 0.25 m when the pyramid starts at the true pose.

    For the periodic validation of ``python -m tcref train --val-data``: the network in eval
    mode (running BatchNorm statistics), on its own device, then back in its mode.
    """
    was_training, device = net.training, next(net.parameters()).device
    net.eval()
    t_m, r_deg, ceiling_t_m = [], [], []
    for _, _, r, q, T_true in pair_batches(pairs, pair_ids, batch_size):
        F_r, S_r, F_q, S_q = baselines.network_outputs(net, r["rgb"].to(device), q["rgb"].to(device))
        inputs = (F_r, S_r, r["depth"].float().to(device), r["K"].float().to(device), F_q, S_q,
                  q["K"].float().to(device))
        for start_pose, errors in ((None, (t_m, r_deg)), (T_true.float().to(device), (ceiling_t_m,))):
            T = baselines.direct_pose(*inputs, iterations=iterations, T_init=start_pose, with_scores=False)[0]
            for out, error in zip(errors, pose_errors(T.cpu(), T_true)):
                out += error.tolist()
    net.train(was_training)
    return {**summarize(np.array(t_m), np.array(r_deg)),
            "ceiling@0.25": round(float((np.array(ceiling_t_m) <= 0.25).mean()), 4)}


def run_benchmark(root, networks, methods=None, max_pairs=None, max_triplets=None, batch_size=16, progress=True,
                  fallback=None, iterations=baselines.ITERATIONS, guard=False, multistart=False, cascade=False,
                  cascade_iterations=None):
    """Relocalize the test pairs (and register the test triplets) of ``root`` with every method.

    Args:
        root: dataset folder (``manifest.json`` inside).
        networks: ``{"ours": net, "ours_vo": net}`` (any subset), see :func:`load_networks`.
        methods: method names to run, default every classical one, every network and every combination of
            keypoints and a loaded network (``tcref.baselines.COMBINED``: its starts and guards are its own,
            whatever ``guard`` and ``multistart``).
        max_pairs, max_triplets: evaluate this many, spread evenly over the test set
            (``None``: all; 0 triplets: no relative pose error).
        batch_size: pairs per batch of the direct methods.
        progress: show a tqdm bar.
        fallback: ``{method: (score, threshold)}``: also report ``"<method>+fallback"``, the method answering
            its starting pose (the identity) on the pairs whose ``tcref.confidence`` score is below the
            threshold (pairs only: not in the relative pose error).
        iterations: Gauss-Newton iterations per level of the direct methods, coarsest first.
        guard: run the direct methods' pyramid with its guard (``tcref.guard``; from the identity and in the
            ceiling), a deviation from the paper.
        multistart: start the direct methods from the poses of ``tcref.starts.START_GRID`` and keep each
            pair's end of lowest cost per valid pixel (``tcref.starts.align_from_starts``), a deviation from
            the paper; the ceiling still starts at the truth alone.
        cascade: the direct methods and the combinations run the cascade over input sizes
            (``tcref.baselines.cascade_pose``, ``tcref.cascade``) from the size their features were made for up to
            the dataset's, a deviation from the paper; not with ``guard`` or ``multistart``.
        cascade_iterations: the counts of the cascade's stages after the first (``None``: ``iterations``).

    Returns:
        the ``results.json`` dict (module docstring).
    """
    from tcref.data import PairDataset, TripletDataset  # here: the metrics above need no dataset

    root = Path(root)
    if not (root / "manifest.json").is_file():
        raise FileNotFoundError(f"{root / 'manifest.json'}: no dataset there; make one with "
                                f"python -m tcref make-data --out {root}")
    classical = baselines.CLASSICAL
    combined = {m for m, (_, network) in baselines.COMBINED.items() if network in networks}
    runs = {m for m in baselines.NAMES if m in classical or m in networks or m in combined}  # the methods that can run
    methods = [m for m in baselines.NAMES if m in runs] if methods is None else list(methods)
    unknown = [m for m in methods if m not in runs]
    if unknown:
        raise ValueError(f"methods: {unknown[0]!r} is neither one of {sorted(classical)} nor a loaded checkpoint "
                         f"(nor a combination of one: {', '.join(baselines.COMBINED)})")
    if not methods:
        raise ValueError("methods: expected at least one method")
    pairs, triplets = PairDataset(root, "test"), TripletDataset(root, "test")
    pair_ids, triplet_ids = evenly_spaced(len(pairs), max_pairs), evenly_spaced(len(triplets), max_triplets)
    if not pair_ids:
        raise ValueError(f"{root}: no test pairs to evaluate ({len(pairs)} in the dataset, --max-pairs "
                         f"{max_pairs}); python -m tcref make-data --size bundled makes 240")
    bar = tqdm(total=len(pair_ids) + len(triplet_ids), unit=" frame sets", disable=not progress,
               desc=f"relocalizing {len(pair_ids)} pairs, then {len(triplet_ids)} triplets")

    if cascade and (guard or multistart):
        raise ValueError("--cascade: not with --guard or --multistart (the cascade's stages run the plain pyramid)")
    fallback = fallback or {}
    starts = START_GRID if multistart else None
    for m, (score, _) in fallback.items():
        if m not in methods or score not in baselines.SCORES.get(m, ()):
            raise ValueError(f"fallback: expected a method that runs ({', '.join(methods)}) and one of its "
                             f"confidence scores, got {m}:{score}")
    errors = {m: {"t_m": [], "r_deg": [], "failed": [], "scores": {}} for m in methods}
    start_errors = {"t_m": [], "r_deg": []}  # of the starting pose, the identity: what a fallback answers
    ceiling = {m: {schedule_key(s): [] for s in ceiling_schedules(iterations)} for m in methods if m in baselines.DIRECT}
    conditions_r, conditions_q, saliency = [], [], {m: {} for m in methods if m in networks}
    done = {m: {} for m in methods}  # (frame key r, frame key q) -> T_q_r of every registration made
    for batch, items, r, q, T_true in pair_batches(pairs, pair_ids, batch_size):
        keys = [tuple(frame_keys(pairs.pairs[i])) for i in batch]  # (key r, key q)
        for key, error in zip(("t_m", "r_deg"), pose_errors(torch.eye(4, dtype=torch.float64).expand_as(T_true), T_true)):
            start_errors[key] += error.tolist()
        registered, from_truth = _register(methods, networks, r, q, T_true, iterations, guard, starts, cascade,
                                           cascade_iterations)
        for name, (T, failed, scores, S_r, S_q) in registered.items():
            done[name].update(zip(keys, T))
            t, rot = pose_errors(T, T_true)
            errors[name]["t_m"] += t.tolist()
            errors[name]["r_deg"] += rot.tolist()
            errors[name]["failed"] += failed.tolist()
            for score, values in scores.items():
                errors[name]["scores"].setdefault(score, []).extend(values.tolist())
            for key, T_end in from_truth.get(name, {}).items():
                ceiling[name][key] += pose_errors(T_end, T_true)[0].tolist()
            if S_r is not None:  # relative saliency of each distinct frame, once
                for frames, S, side in ((r, S_r, 0), (q, S_q, 1)):
                    ratios = relative_saliency(S, frames["labels"], CLASSES.values())
                    for b, key in enumerate(keys):
                        saliency[name].setdefault(key[side], ratios[b])
        conditions_r += [item["condition_r"] for item in items]
        conditions_q += [item["condition_q"] for item in items]
        bar.update(len(items))

    # A test triplet's (r0, q) is usually a test pair: only registrations not made yet are run.
    loop, loop_truth = {m: [] for m in methods}, {m: [] for m in methods}  # E, and e_t of T*_q_r0
    triplet_conditions_r, triplet_conditions_q = [], []
    for start in range(0, len(triplet_ids), batch_size):
        batch = triplet_ids[start:start + batch_size]
        items = [triplets[i] for i in batch]
        keys, wanted = [], {}  # per item (key r0, key r1); registrations to run, key -> (r, q)
        for i, item in zip(batch, items):
            key_r0, key_r1, key_q = frame_keys(triplets.triplets[i])
            keys.append([(key_r0, key_q), (key_r1, key_q)])
            for side, key in zip(("r0", "r1"), keys[-1]):
                if key not in done[methods[0]]:
                    wanted[key] = (item[side], item["q"])
        if wanted:
            r, q = collate_frames([f[0] for f in wanted.values()]), collate_frames([f[1] for f in wanted.values()])
            for name, (T, _, _, _, _) in _register(methods, networks, r, q, iterations=iterations, guard=guard,
                                                   starts=starts, cascade=cascade, refine=cascade_iterations)[0].items():
                done[name].update(zip(wanted, T))
        T_r0_r1 = torch.stack([torch.as_tensor(item["T_r0_r1"], dtype=torch.float64) for item in items])
        T_q_r0 = torch.stack([torch.as_tensor(item["T_q_r0"], dtype=torch.float64) for item in items])
        for name in methods:
            T_q_r0_estimate = torch.stack([done[name][k[0]] for k in keys])
            T_q_r1_estimate = torch.stack([done[name][k[1]] for k in keys])
            loop[name] += relative_pose_error(T_r0_r1, T_q_r1_estimate, T_q_r0_estimate).tolist()
            loop_truth[name] += pose_errors(T_q_r0_estimate, T_q_r0)[0].tolist()
        triplet_conditions_r += [item["condition_r"] for item in items]
        triplet_conditions_q += [item["condition_q"] for item in items]
        bar.update(len(items))
    bar.close()
    for m, (score, threshold) in fallback.items():
        accept = np.array(errors[m]["scores"][score]) >= threshold
        errors[f"{m}+fallback"] = {"scores": {}, "failed": (~accept).tolist(),
                                   **{key: np.where(accept, errors[m][key], start_errors[key]).tolist()
                                      for key in ("t_m", "r_deg")}}
    results = _results(root, methods, errors, conditions_r, conditions_q, saliency,
                       loop, loop_truth, triplet_conditions_r, triplet_conditions_q)
    results.update(_ceiling_and_confidence(errors, ceiling, results["per_pair"]))
    results["iterations"] = list(iterations)
    results["guard"] = guard
    results["starts"] = len(starts) if multistart else 1
    results["cascade"] = cascade
    results["cascade_iterations"] = list(cascade_iterations or iterations) if cascade else None
    results["fallback"] = {f"{m}+fallback": {"score": score, "threshold": threshold}
                           for m, (score, threshold) in fallback.items()}
    return {"test_pairs": len(pairs), "test_triplets": len(triplets), **results}


def _results(root, methods, errors, conditions_r, conditions_q, saliency, loop, loop_truth, loop_r, loop_q):
    """Assemble the ``results.json`` dict from the per-pair and per-triplet numbers."""
    order = condition_order(conditions_r + conditions_q + loop_r + loop_q)
    keys = [condition_pair(a, b, order) for a, b in zip(conditions_r, conditions_q)]
    night = np.array(["night" in (a, b) for a, b in zip(conditions_r, conditions_q)], dtype=bool)
    pair_methods = list(errors)  # the methods, then any "<method>+fallback"
    table = {m: np.array([errors[m]["t_m"], errors[m]["r_deg"]]) for m in pair_methods}  # (2, N)
    by_condition = {}
    for key in sorted(set(keys), key=lambda k: [order.index(c) for c in k.split("/")]):
        mask = np.array([k == key for k in keys])
        by_condition[key] = {m: summarize(*table[m][:, mask]) for m in pair_methods}
    results = {
        "data": Path(root).name, "pairs": len(keys), "triplets": len(loop_r),
        "methods": {m: summarize(*table[m]) for m in pair_methods},
        "night": {m: summarize(*table[m][:, night]) for m in pair_methods},
        "failures": {m: int(sum(errors[m]["failed"])) for m in pair_methods},
        "by_condition": by_condition,
        "relative_pose_error": {"conditions": order, "rows": "query condition", "columns": "reference condition",
                                "methods": {m: {"median_m": round(float(np.median(loop[m])), 4) if loop[m] else None,
                                                "matrix": median_matrix(loop[m], loop_q, loop_r, order)}
                                            for m in methods}},
        "per_pair": {"condition_r": conditions_r, "condition_q": conditions_q,
                     "t_m": {m: [round(x, 5) for x in errors[m]["t_m"]] for m in pair_methods},
                     "r_deg": {m: [round(x, 4) for x in errors[m]["r_deg"]] for m in pair_methods}},
        "per_triplet": {"condition_r": loop_r, "condition_q": loop_q,
                        "relative_pose_error_m": {m: [round(x, 5) for x in loop[m]] for m in methods},
                        "t_m_q_r0": {m: [round(x, 5) for x in loop_truth[m]] for m in methods}},
    }
    by_method = {}
    for m, frames in saliency.items():
        mean, std, images = summarize_saliency(torch.stack(list(frames.values())), list(CLASSES))
        by_method[m] = {"mean": mean, "std": std, "images": images, "levels": [0, 1, 2, 3]}
    if by_method:
        main_method = "ours" if "ours" in by_method else next(iter(by_method))
        results["relative_saliency"] = by_method[main_method]["mean"]
        results["relative_saliency_std"] = by_method[main_method]["std"]
        results["relative_saliency_method"] = main_method
        results["relative_saliency_by_method"] = by_method
    return results


def _ceiling_and_confidence(errors, ceiling, per_pair):
    """``ceiling`` (and ``ceiling_night``): success of each direct method started at the truth, per schedule;
    ``confidence``: per method and score, its ``separation`` of the pairs within 0.25 m from the rest and its
    ``coverage`` curve (``tcref.confidence``); the scores and the ceiling's errors of every pair go into
    ``per_pair["scores"]`` and ``per_pair["ceiling_t_m"]``."""
    night = np.array(["night" in pair for pair in zip(per_pair["condition_r"], per_pair["condition_q"])])

    def within(t_m, mask):  # share of the masked pairs within 0.25 m, None if there are none
        t_m = np.array(t_m)[mask]
        return round(float((t_m <= 0.25).mean()), 4) if len(t_m) else None

    rates = {subset: {m: {key: within(t_m, mask) for key, t_m in schedules.items()} for m, schedules in ceiling.items()}
             for subset, mask in (("all", np.ones_like(night)), ("night", night))}
    confident, scores = {}, {}
    for m, e in errors.items():
        success = np.array(e["t_m"]) <= 0.25
        confident[m] = {score: {"separation": confidence.separation(values, success),
                                "coverage": confidence.coverage_curve(values, success)}
                        for score, values in e["scores"].items()}
        scores[m] = {score: [round(v, 6) if np.isfinite(v) else None for v in values]
                     for score, values in e["scores"].items()}
    per_pair["scores"] = scores
    per_pair["ceiling_t_m"] = {m: {key: [round(x, 5) for x in t_m] for key, t_m in schedules.items()}
                               for m, schedules in ceiling.items()}
    return {"ceiling": rates["all"], "ceiling_night": rates["night"], "confidence": confident}
