"""Writing the dataset: render every frame of every traversal, then the index files.

Layout of the folder (see ``data_small/README.md``, written by :func:`generate`)::

    manifest.json            the index: image size, sequences, triplet/pair files, seed, statistics
    README.md
    train_triplets.txt       one triplet per line: sequence r0 r1 sequence_q q
    test_triplets.txt
    test_pairs.txt           one pair per line: sequence_r r sequence_q q
    <split>_<NN>_<condition>/   one traversal
        rgb/000000.png         8-bit RGB
        depth/000000.png       16-bit SGM depth, millimetres, 0 = invalid
        depth_true/000000.png  16-bit rendered depth, millimetres, 0 = sky or beyond 65.535 m
        labels/000000.png      8-bit Cityscapes ids
        poses.txt              one T_w_c per line, 16 numbers, row-major
        intrinsics.txt         K, 3 lines of 3 numbers

Every random choice comes from ``numpy.random.default_rng`` seeded with the dataset's
seed and the traversal and frame numbers, and every frame is rendered on its own, so a
seed gives byte-identical files whatever the number of worker processes (on one machine
and library version). The folder is written under a temporary name next to ``out`` and
renamed when complete (with ``force``, its entries are moved into ``out``).
"""

import json
import multiprocessing
import os
import shutil
import signal
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from tcref.synth import pairs, readme, render, rig, stereo, traffic
from tcref.synth.conditions import CONDITIONS
from tcref.synth.world import LABELS, build_town

DEPTH_SCALE = 0.001  # m per unit of the 16-bit depth PNGs
MAX_STORED_DEPTH = 65535 * DEPTH_SCALE  # m, farther true depths are stored as 0
ERROR_BINS = np.linspace(0, 1, 1001)  # bins of the SGM depth's relative error (0.1%), for the statistics
TEST_TOWN_OFFSET = 10_000  # the test town's seed is the dataset's seed + this


@dataclass(frozen=True)
class Split:
    route_length: float  # m driven per traversal
    bends: int  # in the street
    spacing: float  # m between frames
    conditions: tuple  # one traversal per entry
    approach: float = 45.0  # m of street before and after the route
    triplets_per_frame: int = 4  # triplets drawn per r0 frame


ALL = tuple(CONDITIONS)
SIZES = {
    "bundled": {"train": Split(90.0, 2, 1.5, ALL + ("sunny", "overcast")),
                "test": Split(60.0, 1, 3.0, ALL + ALL, triplets_per_frame=1)},
    "tiny": {"train": Split(6.0, 1, 3.0, ("sunny", "night"), approach=12.0),
             "test": Split(3.0, 1, 3.0, ("rain",), approach=12.0)},
}


@dataclass(frozen=True)
class Traversal:
    name: str  # folder name, e.g. "train_03_night"
    split: str
    condition: str
    number: int  # within its split
    town_seed: int
    plan: Split
    scale: int = 1  # images of scale x rig.WIDTH x rig.HEIGHT


def town_seed(seed, split):
    """The seed of a split's town: the dataset's seed for train, another for test."""
    return seed + (TEST_TOWN_OFFSET if split == "test" else 0)


def plan(seed, size, scale=1, only=None):
    """The traversals of a dataset of ``size`` (a key of :data:`SIZES`) from ``seed``, images at ``scale``;
    with ``only`` ("train" or "test") those of that split alone."""
    if size not in SIZES:
        raise ValueError(f"size: expected one of {sorted(SIZES)}, got {size!r}")
    if not isinstance(scale, int) or scale < 1:
        raise ValueError(f"scale: expected an int >= 1 (images of scale x {rig.WIDTH}x{rig.HEIGHT}), got {scale!r}")
    if only is not None and only not in SIZES[size]:
        raise ValueError(f"only: expected None or one of {sorted(SIZES[size])}, got {only!r}")
    return [Traversal(f"{split}_{number:02d}_{condition}", split, condition, number, town_seed(seed, split), spec,
                      scale)
            for split, spec in SIZES[size].items() if only in (None, split)
            for number, condition in enumerate(spec.conditions)]


_cache = {}  # per process and generation: towns and traversals already built


def _traversal_world(traversal):
    """(town, drive, traffic, window phase) of a traversal, built once per process."""
    spec = traversal.plan
    town_key = (traversal.town_seed, spec.route_length, spec.bends, spec.approach)
    if town_key not in _cache:
        _cache[town_key] = build_town(traversal.town_seed, spec.route_length, spec.bends, spec.approach)
    town = _cache[town_key]
    if traversal not in _cache:
        rng = np.random.default_rng([traversal.town_seed, 1, traversal.number])
        drive = rig.drive(rng, town.road, town.route, spec.spacing)
        movers = traffic.traffic(rng, town.road, town.route, drive.speed, drive.time[-1] if len(drive.time) else 0)
        _cache[traversal] = (town, drive, movers, float(rng.random()))
    return _cache[traversal]


def render_frame(traversal, k):
    """Render frame ``k`` of ``traversal``: the images as they are stored, its pose and depth errors.

    Returns:
        dict: ``rgb`` (H, W, 3) uint8, ``depth`` and ``depth_true`` (H, W) uint16 mm,
        ``labels`` (H, W) uint8, ``T_w_c`` (4, 4), and ``errors`` (a histogram of the
        SGM depth's relative error over the pixels with a true depth; see :func:`_error_histogram`).
    """
    town, drive, movers, window_phase = _traversal_world(traversal)
    condition = CONDITIONS[traversal.condition]
    T_w_c = drive.T_w_c[k]
    scene = render.scene_at(town, condition, movers, drive.time[k], T_w_c, window_phase)
    # the stereo pair at SUPERSAMPLE times the output; at a scale above 1 every length in pixels grows with it
    scale, s = traversal.scale, stereo.SUPERSAMPLE
    pad = stereo.PAD * scale
    K_fine = stereo.padded(rig.intrinsics(s * scale), pad)
    width, height = rig.WIDTH * s * scale + pad, rig.HEIGHT * s * scale
    rng = np.random.default_rng([traversal.town_seed, 2, traversal.number, k])
    left = stereo.sensor(render.render(scene, T_w_c, K_fine, width, height)["rgb"], condition.noise, rng)
    right = stereo.sensor(render.render(scene, rig.right_camera(T_w_c), K_fine, width, height)["rgb"],
                          condition.noise, rng)
    disparity_range = stereo.NUM_DISPARITIES * scale
    depth = stereo.reduce_depth(stereo.sgm_depth(left, right, K_fine[0, 0], disparity_range)[:, pad:], s)
    rgb = np.round(render.downsample(left[:, pad:].astype(np.float64), s)).astype(np.uint8)
    centre = render.render(scene, T_w_c, rig.intrinsics(scale), rig.WIDTH * scale, rig.HEIGHT * scale, colour=False)
    depth_true = np.where(centre["depth"] <= MAX_STORED_DEPTH, centre["depth"], 0.0)  # sky (inf) and beyond: 0
    return {"rgb": rgb, "depth": _millimetres(depth), "depth_true": _millimetres(depth_true),
            "labels": centre["labels"], "T_w_c": T_w_c, "errors": _error_histogram(depth, depth_true)}


def _millimetres(depth):
    """Metres (H, W) to the uint16 millimetres of the depth PNGs."""
    return np.round(depth / DEPTH_SCALE).astype(np.uint16)


def _error_histogram(depth, depth_true):
    """Counts (1001,) of the SGM depth's relative error at pixels with a true depth; the last
    bin counts pixels without an SGM depth."""
    has = depth_true > 0
    valid = has & (depth > 0)
    error = np.abs(depth[valid] - depth_true[valid]) / depth_true[valid]
    counts = np.histogram(np.minimum(error, 1 - 1e-9), ERROR_BINS)[0]
    return np.append(counts, np.count_nonzero(has & ~valid))


def _write_png(path, image):
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {path}")


def _render_task(task):
    return task, render_frame(*task)


def _start_worker():
    cv2.setNumThreads(1)  # one core per worker process


def _pool(workers):
    """``workers`` fresh (spawned) processes, each with single-threaded numpy and OpenCV, that ignore Ctrl-C
    (it reaches every process of the terminal: the parent alone answers it, with one line)."""
    variables = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {name: os.environ.get(name) for name in variables}
    os.environ.update(dict.fromkeys(variables, "1"))  # read by numpy's BLAS when a worker imports it
    interrupt = signal.signal(signal.SIGINT, signal.SIG_IGN)  # an ignored signal stays ignored in a spawned child
    try:
        return multiprocessing.get_context("spawn").Pool(workers, initializer=_start_worker)
    finally:
        signal.signal(signal.SIGINT, interrupt)
        for name, value in saved.items():
            if value is None:
                del os.environ[name]
            else:
                os.environ[name] = value


def generate(out, seed=0, size="bundled", workers=2, force=False, progress=True, scale=1, only=None):
    """Render the dataset into the folder ``out``.

    Args:
        out: target folder; must not exist or be empty, unless ``force``: then each file and
            folder written here replaces the one of its name in ``out``, and every other
            one in ``out`` (a ``models/`` folder of checkpoints, a user's notes) stays.
        seed: int, the dataset's seed.
        size: ``"bundled"`` (data_small) or ``"tiny"`` (a few frames, for tests).
        workers: processes rendering in parallel (1: render in this process).
        progress: show a tqdm progress bar.
        scale: images of ``scale`` times 160×96 (the bundled data: 1), the same town and drives;
            the stereo matcher's disparity range grows with it (the nearest depth stays 1.9 m).
        only: ``None`` (both towns), or ``"test"`` / ``"train"``: that split alone, its frames,
            triplets and pairs byte-identical to those of the whole dataset; the other split's
            triplet file is empty. ``"test"`` makes a validation town at a third of the frames.

    Returns:
        the manifest (dict) that was written.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not force:
        raise FileExistsError(f"--out {out}: folder is not empty (--force replaces the files make-data writes there)")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
    traversals = plan(seed, size, scale, only)
    _cache.clear()  # build every town anew, as a worker process does
    counts = {t: rig.frame_count(t.plan.route_length, t.plan.spacing) for t in traversals}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    tmp.chmod(0o755)  # mkdtemp makes it private
    try:
        poses, errors = _render_all(tmp, traversals, counts, workers, progress)
        manifest = _write_index(tmp, seed, size, scale, traversals, poses, errors)
        if out.exists():  # --force: replace what this wrote, entry by entry, and leave the rest (models/)
            for entry in sorted(tmp.iterdir()):
                old = out / entry.name
                if old.is_dir():
                    shutil.rmtree(old)
                elif old.exists():
                    old.unlink()
                os.rename(entry, old)
        else:
            os.rename(tmp, out)
    finally:
        _cache.clear()
        if tmp.exists():
            shutil.rmtree(tmp)
    return manifest


def _render_all(folder, traversals, counts, workers, progress):
    """Render and write every frame; returns poses {name: (F, 4, 4)} and error histograms by condition."""
    tasks = [(t, k) for t in traversals for k in range(counts[t])]
    for t in traversals:
        for kind in ("rgb", "depth", "depth_true", "labels"):
            (folder / t.name / kind).mkdir(parents=True)
    poses = {t.name: np.zeros((counts[t], 4, 4)) for t in traversals}
    errors = {}
    bar = tqdm(total=len(tasks), desc="rendering frames", unit="frame", disable=not progress)
    if workers == 1:
        results = map(_render_task, tasks)
    else:
        pool = _pool(workers)
        results = pool.imap(_render_task, tasks, chunksize=2)
    try:
        for (t, k), frame in results:
            for kind in ("depth", "depth_true", "labels"):
                _write_png(folder / t.name / kind / f"{k:06d}.png", frame[kind])
            _write_png(folder / t.name / "rgb" / f"{k:06d}.png", cv2.cvtColor(frame["rgb"], cv2.COLOR_RGB2BGR))
            poses[t.name][k] = frame["T_w_c"]
            errors[t.condition] = errors.get(t.condition, 0) + frame["errors"]
            bar.update()
    finally:
        bar.close()
        if workers > 1:
            pool.terminate()
    return poses, errors


def _depth_statistics(histogram):
    """Valid fraction, median relative error (over valid pixels) and fraction within 5%."""
    valid = histogram[:-1].sum()
    cumulative = np.cumsum(histogram[:-1])
    median = ERROR_BINS[np.searchsorted(cumulative, valid / 2) + 1] if valid else float("nan")
    return {"valid_fraction": round(float(valid / histogram.sum()), 3),
            "median_relative_error": round(float(median), 3),
            "fraction_within_5_percent": round(float(cumulative[49] / histogram.sum()), 3)}


def _triplet_statistics(triplets, poses, conditions):
    """Count, baselines and angles r0-q, distances r0-r1, the fraction across conditions."""
    if not triplets:
        return {"count": 0}
    T_r0 = np.stack([poses[s][a] for s, a, _, _, _ in triplets])
    T_r1 = np.stack([poses[s][b] for s, _, b, _, _ in triplets])
    T_q = np.stack([poses[s][c] for _, _, _, s, c in triplets])
    baseline, angle = pairs.baseline_and_angle(T_r0, T_q)
    r0_r1 = pairs.baseline_and_angle(T_r0, T_r1)[0]
    across = np.mean([conditions[s] != conditions[q] for s, _, _, q, _ in triplets])
    return {"count": len(triplets), "baseline_m": {"median": round(float(np.median(baseline)), 3),
                                                   "max": round(float(baseline.max()), 3)},
            "angle_deg": {"median": round(float(np.median(angle)), 3), "max": round(float(angle.max()), 3)},
            "r0_r1_distance_m": {"median": round(float(np.median(r0_r1)), 2), "max": round(float(r0_r1.max()), 2)},
            "across_conditions": round(float(across), 3)}


def write_poses_and_intrinsics(folder, T_w_c, K):
    """A sequence's ``poses.txt`` (one row-major T_w_c (4, 4) per line) and ``intrinsics.txt`` (K, 3 lines)."""
    rows = [" ".join(f"{v:.12g}" for v in T.ravel()) for T in T_w_c]
    (folder / "poses.txt").write_text("".join(r + "\n" for r in rows))
    (folder / "intrinsics.txt").write_text("".join(" ".join(f"{v:.12g}" for v in row) + "\n" for row in K))


def sampler_rng(seed, split):
    """The random generator that draws a split's triplets (:func:`tcref.synth.pairs.sample_triplets`)."""
    return np.random.default_rng([town_seed(seed, split), 3])


def write_triplets_and_pairs(folder, seed, splits, poses, conditions, per_frame, sampling=None):
    """Draw each split's triplets from the poses and write ``train_triplets.txt``, ``test_triplets.txt``
    and ``test_pairs.txt`` (the distinct (r0, q) of the test triplets) into ``folder``.

    Args:
        seed: the dataset's seed (:func:`sampler_rng`).
        splits: {"train": [sequence names], "test": [...]}.
        poses: {sequence name: (F, 4, 4) T_w_c}; conditions: {sequence name: condition}.
        per_frame: {split: triplets drawn per r0}.
        sampling: keyword arguments of :func:`tcref.synth.pairs.sample_triplets` (limits, times).

    Returns:
        the statistics {"train_triplets", "test_triplets", "test_pairs"} of the manifest.
    """
    statistics = {}
    for split in ("train", "test"):
        members = splits[split]
        triplets = pairs.sample_triplets({name: poses[name] for name in members}, sampler_rng(seed, split),
                                         per_frame[split], **(sampling or {})) if members else []
        (folder / f"{split}_triplets.txt").write_text(
            "# sequence r0 r1 sequence_q q   (frame indices; T_q_r0 from poses.txt is ground truth)\n"
            + "".join(" ".join(str(v) for v in row) + "\n" for row in triplets))
        statistics[f"{split}_triplets"] = _triplet_statistics(triplets, poses, conditions)
    test_pairs = sorted({(a, b, d, e) for a, b, _, d, e in triplets})  # (r0, q) of the test triplets
    (folder / "test_pairs.txt").write_text("# sequence_r r sequence_q q   (frame indices)\n"
                                           + "".join(" ".join(str(v) for v in row) + "\n" for row in test_pairs))
    statistics["test_pairs"] = {"count": len(test_pairs)}
    return statistics


def _write_index(folder, seed, size, scale, traversals, poses, errors):
    """Poses, intrinsics, triplets, pairs, manifest.json and README.md; returns the manifest."""
    K = rig.intrinsics(scale)
    for t in traversals:
        write_poses_and_intrinsics(folder / t.name, poses[t.name], K)
    statistics = {"frames": sum(len(p) for p in poses.values())}
    splits = {split: [t.name for t in traversals if t.split == split] for split in ("train", "test")}
    per_frame = {split: spec.triplets_per_frame for split, spec in SIZES[size].items()}
    statistics.update(write_triplets_and_pairs(folder, seed, splits, poses, {t.name: t.condition for t in traversals},
                                               per_frame))
    statistics["sgm_depth"] = {"all": _depth_statistics(sum(errors.values())),
                               **{c: _depth_statistics(errors[c]) for c in CONDITIONS if c in errors}}
    manifest = {
        "name": "tcref data_small",
        "seed": seed,
        "size": size,
        "scale": scale,
        "image_size": [rig.WIDTH * scale, rig.HEIGHT * scale],
        "depth_scale": DEPTH_SCALE,
        "camera": {"K": K.tolist(), "baseline_m": rig.BASELINE, "height_m": rig.CAMERA_HEIGHT,
                   "supersample": stereo.SUPERSAMPLE, "sgm_num_disparities": stereo.NUM_DISPARITIES * scale,
                   "sgm_block_size": stereo.BLOCK_SIZE, "sgm_max_depth_m": stereo.MAX_DEPTH},
        "labels": LABELS,
        "conditions": list(CONDITIONS),
        "towns": {split: {"seed": town_seed(seed, split), "route_length_m": spec.route_length, "bends": spec.bends,
                          "frame_spacing_m": spec.spacing} for split, spec in SIZES[size].items()},
        "sequences": [{"name": t.name, "condition": t.condition, "split": t.split, "frames": len(poses[t.name])}
                      for t in traversals],
        "triplets": {"train": "train_triplets.txt", "test": "test_triplets.txt"},
        "pairs": {"test": "test_pairs.txt"},
        "sampling": {"max_distance_m": pairs.MAX_DISTANCE, "max_angle_deg": pairs.MAX_ANGLE,
                     "r1_offsets": list(pairs.R1_OFFSETS), "baseline_scale_m": pairs.BASELINE_SCALE},
        "statistics": statistics,
    }
    rendered = [split for split in SIZES[size] if any(t.split == split for t in traversals)]
    if rendered != list(SIZES[size]):  # make-data --only; absent otherwise, so the bundled manifest stays as it was
        manifest["splits"] = rendered
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    (folder / "README.md").write_text(readme.render(manifest))
    return manifest
