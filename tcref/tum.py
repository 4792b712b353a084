r"""TUM RGB-D sequences: read them into a tcref dataset (``import``), write a tcref town as them (``export``).

    python -m tcref tum import --train SEQ [SEQ ...] --test SEQ [SEQ ...] --K fr1 --out DIR
    python -m tcref evaluate --data DIR            # the benchmark on the test sequences' pairs
    python -m tcref train --data DIR --out net.pt  # training: poses within a sequence, no correspondences
    python -m tcref tum export data_small --out DIR   # each traversal as a TUM sequence

**The TUM layout** (Sturm et al., IROS 2012). A sequence is a folder with ``rgb.txt``, ``depth.txt``
and ``groundtruth.txt``; lines starting with ``#`` are comments. ``rgb.txt`` and ``depth.txt``: one
``timestamp filename`` per line (seconds; the file relative to the folder, e.g. ``rgb/1305031102.175304.png``),
8-bit colour PNGs and 16-bit depth PNGs along the optical axis, :math:`d = v / s` metres for the
stored value :math:`v` and the factor :math:`s = 5000` (``--depth-scale``), :math:`v = 0` invalid.
``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw``, the pose :math:`T_{wc}` of the camera (OpenCV
axes) in the world: translation :math:`t_{wc}` and the unit Hamilton quaternion :math:`q = (x, y, z, w)`,
scalar last, of

.. math:: R_{wc} = \begin{pmatrix} 1-2(y^2+z^2) & 2(xy-zw) & 2(xz+yw) \\ 2(xy+zw) & 1-2(x^2+z^2) & 2(yz-xw)
          \\ 2(xz-yw) & 2(yz+xw) & 1-2(x^2+y^2) \end{pmatrix}.

The three streams are not synchronized: each colour frame takes the depth frame and the ground-truth
line nearest in time, one to one, closest first, within ``--tolerance`` (0.02 s, as the TUM tools'
association; the pose is that line's, not interpolated); colour frames left without either are
skipped. The intrinsics are in no file:
``--K fx,fy,cx,cy`` (pixel centres at integers) or a preset, ``fr1``, ``fr2``, ``fr3`` (the
benchmark's calibrations, :data:`PRESETS`), or ``ros`` (its ROS default); lens distortion is ignored.

**The import.** Along each sequence a frame is kept when its camera has moved ``--frame-spacing`` m or
turned ``--frame-angle`` degrees from the last kept one (0 and 0 keep every frame). Triplets are drawn
by tcref's own sampler, :func:`tcref.synth.pairs.sample_triplets`, with limits for a room instead of a
street (:data:`SAMPLING`; a room's depths, 1-4 m, are about a tenth of the street's, so its 6 m, 0.9 m
and ~1.5 m become 0.5 m, 0.1 m and 0.1 m, the angles staying): :math:`r_1` is the next or previous kept
frame (the relative pose :math:`T_{r_0 r_1}`, what odometry would give and all that training uses),
:math:`q` a frame of another sequence of the same split, or of the same one at least ``--min-time-gap``
s (10) from :math:`r_0`, within ``--max-distance`` m and ``--max-angle`` degrees of it. The test pairs
are the (r0, q) of the test triplets; ``timestamps.txt`` holds each kept frame's colour stamp. A TUM sequence has
no labels and one depth: every frame gets **label 0 (unlabelled)**, and **depth_true is the sensor
depth**, copied. Images of W × H pixels with W and H multiples of 16 (the network's four-level
pyramid; TUM's 640 × 480 is), all of one size; PNGs are copied byte for byte. The tcref folder of a
sequence is ``<split>_<NN>_<its folder's name>``, the condition its folder's name.

**The export** writes each traversal of a tcref dataset as a TUM sequence: frames 0.1 s apart, the
depth stamped 5 ms after its colour frame (so that the import must associate them), depth at the factor
given (at TUM's 5000, depths beyond 65535 / 5000 = 13.107 m are stored as 0), the
ground truth at the colour frames' stamps; it prints the ``--K`` to import it with. Exported at factor
1000 (tcref's millimetres) and imported back, a town gives the same frames, poses (to 1e-9 m), triplets,
pairs and benchmark results as the original (``tests/test_tum.py``).
"""

import json
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from tcref.files import check_output
from tcref.synth import pairs, writer

PRESETS = {"fr1": (517.3, 516.5, 318.6, 255.3), "fr2": (520.9, 521.0, 325.1, 249.7),
           "fr3": (535.4, 539.2, 320.1, 247.6), "ros": (525.0, 525.0, 319.5, 239.5)}  # fx, fy, cx, cy in px
DEPTH_SCALE = 5000.0  # TUM's depth factor: stored units per metre
TOLERANCE = 0.02  # s between associated timestamps
FRAME_SPACING, FRAME_ANGLE = 0.10, 5.0  # m, deg of camera motion between kept frames
SAMPLING = {"max_distance": 0.5, "max_angle": 15.0, "baseline_scale": 0.1,  # m, deg, m (lambda of q's weight)
            "r1_offsets": (-1, 1), "min_time_gap": 10.0}  # kept frames between r0 and r1; s between r0 and q
PER_FRAME = {"train": 4, "test": 1}  # triplets drawn per r0, as in the bundled data
EXPORT_PERIOD, EXPORT_DEPTH_DELAY = 0.1, 0.005  # s between exported frames, s from colour to depth stamp


def quaternion_to_matrix(q):
    """Rotation matrices (..., 3, 3) of Hamilton quaternions ``q`` (..., 4) = (x, y, z, w), normalised first."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64) / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    R = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
         2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
         2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
    return np.stack(R, -1).reshape(np.shape(q)[:-1] + (3, 3))


def matrix_to_quaternion(R):
    r"""The unit quaternion (x, y, z, w), w >= 0, of a rotation matrix ``R`` (3, 3), by Shepperd's method:
    row k of the symmetric :math:`M = 4 q q^\top` (order w, x, y, z) is read off ``R``, and the row of the
    largest diagonal entry :math:`4 q_k^2` divided by :math:`4 |q_k|`."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=np.float64)
    trace = r00 + r11 + r22
    M = np.array([[1 + trace, r21 - r12, r02 - r20, r10 - r01],
                  [r21 - r12, 1 + 2 * r00 - trace, r01 + r10, r02 + r20],
                  [r02 - r20, r01 + r10, 1 + 2 * r11 - trace, r12 + r21],
                  [r10 - r01, r02 + r20, r12 + r21, 1 + 2 * r22 - trace]])  # 4 q q^T, q = (w, x, y, z)
    k = int(np.argmax(np.diag(M)))
    w, x, y, z = M[k] / (2 * np.sqrt(M[k, k]))
    return np.array([x, y, z, w]) if w >= 0 else -np.array([x, y, z, w])


def parse_intrinsics(text):
    """``--K``: ``fx,fy,cx,cy`` in pixels or a name of :data:`PRESETS` → K (3, 3) float64."""
    try:
        fx, fy, cx, cy = PRESETS[text] if text in PRESETS else (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--K: expected fx,fy,cx,cy (4 numbers, pixels) or one of {', '.join(PRESETS)}, "
                         f"got {text!r}") from None
    if not (fx > 0 and fy > 0 and np.isfinite([cx, cy]).all()):
        raise ValueError(f"--K: expected positive focal lengths fx, fy and finite cx, cy, got {text!r}")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


def read_list(path, what, numeric=False):
    """A TUM list file (``what``: its fields, e.g. ``"timestamp filename"``) as timestamps (N,) and rows:
    the other fields of each line, as floats if ``numeric`` else strings."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (a TUM RGB-D sequence holds rgb.txt, depth.txt, "
                                f"groundtruth.txt)")
    columns, stamps, rows = len(what.split()), [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split()
        if not fields or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in fields] if numeric else [float(fields[0]), *fields[1:]]
        except ValueError:
            values = []
        if len(values) != columns or not np.isfinite(values[0]) or (numeric and not np.isfinite(values).all()):
            raise ValueError(f"{path}, line {n}: expected '{what}' ({columns} fields), got {line.strip()!r}")
        stamps.append(values[0])
        rows.append(values[1:])
    return np.array(stamps), rows


def associate(a, b, tolerance):
    """Indices ``(i, j)`` of timestamps ``a`` and ``b`` matched one to one, closest first, within
    ``tolerance`` s; sorted by ``i``."""
    order = np.argsort(b)
    candidates = []
    for i, t in enumerate(a):
        lo, hi = np.searchsorted(b[order], t - tolerance, "left"), np.searchsorted(b[order], t + tolerance, "right")
        candidates += [(abs(b[j] - t), i, j) for j in order[lo:hi]]
    used_a, used_b, matches = set(), set(), []
    for _, i, j in sorted(candidates):
        if i not in used_a and j not in used_b:
            used_a.add(i), used_b.add(j), matches.append((i, int(j)))
    return sorted(matches)


def read_sequence(folder, tolerance=TOLERANCE):
    """The associated frames of a TUM sequence, in time order.

    Returns:
        dict: ``time`` (F,) s of the colour frames, ``rgb``, ``depth`` (F paths), ``T_w_c`` (F, 4, 4).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder (expected a TUM RGB-D sequence)")
    t_rgb, rgb = read_list(folder / "rgb.txt", "timestamp filename")
    t_depth, depth = read_list(folder / "depth.txt", "timestamp filename")
    t_pose, poses = read_list(folder / "groundtruth.txt", "timestamp tx ty tz qx qy qz qw", numeric=True)
    q = np.array(poses).reshape(-1, 7)[:, 3:]
    bad = np.flatnonzero(np.abs(np.linalg.norm(q, axis=1) - 1) > 0.01)
    if len(bad):
        raise ValueError(f"{folder / 'groundtruth.txt'}: expected unit quaternions qx qy qz qw, the one at "
                         f"timestamp {t_pose[bad[0]]:.6f} has norm {np.linalg.norm(q[bad[0]]):.4f}")
    with_depth = dict(associate(t_rgb, t_depth, tolerance))
    with_pose = dict(associate(t_rgb, t_pose, tolerance))
    kept = sorted((i for i in with_depth if i in with_pose), key=lambda i: t_rgb[i])
    if not kept:
        span = lambda t: f"{t.min():.3f}-{t.max():.3f} s" if len(t) else "none"  # noqa: E731
        raise ValueError(f"{folder}: no rgb.txt timestamp ({span(t_rgb)}) has a depth.txt ({span(t_depth)}) and a "
                         f"groundtruth.txt ({span(t_pose)}) timestamp within {tolerance} s")
    T_w_c = np.tile(np.eye(4), (len(kept), 1, 1))
    pose = np.array([poses[with_pose[i]] for i in kept])  # (F, 7) tx ty tz qx qy qz qw
    T_w_c[:, :3, :3], T_w_c[:, :3, 3] = quaternion_to_matrix(pose[:, 3:]), pose[:, :3]
    return {"time": t_rgb[kept], "rgb": [folder / rgb[i][0] for i in kept],
            "depth": [folder / depth[with_depth[i]][0] for i in kept], "T_w_c": T_w_c}


def keyframes(T_w_c, spacing=FRAME_SPACING, angle=FRAME_ANGLE):
    """Indices of the frames kept: the first, then each that is ``spacing`` m or ``angle`` deg from the last kept."""
    kept = [0]
    for k in range(1, len(T_w_c)):
        distance, turn = pairs.baseline_and_angle(T_w_c[kept[-1]], T_w_c[k])
        if distance >= spacing or turn >= angle:
            kept.append(k)
    return kept


def _read_image(path, channels, dtype, what):
    """The image at ``path``, checked to have ``channels`` (1 or 3) and ``dtype``."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: expected {what}, could not read it as an image")
    got = image.shape[2] if image.ndim == 3 else 1
    if got != channels or image.dtype != dtype:
        raise ValueError(f"{path}: expected {what}, got a {got}-channel {image.dtype.name} image")
    return image


def _start(out, depth_scale):
    """Check ``--out`` (a folder that does not exist or is empty) and ``--depth-scale``; returns a temporary
    folder beside ``--out``, to be renamed to it when complete."""
    out = Path(out)
    check_output(out, "--out", folder=True)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"--out {out}: folder is not empty")
    if not depth_scale > 0:
        raise ValueError(f"--depth-scale: expected a positive number of units per metre, got {depth_scale}")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))


def _move(tmp, out):
    """Rename the finished folder ``tmp`` to ``out`` (an empty ``out`` is replaced)."""
    if Path(out).exists():
        Path(out).rmdir()
    os.rename(tmp, out)


def import_sequences(train, test, out, K, depth_scale=DEPTH_SCALE, tolerance=TOLERANCE, frame_spacing=FRAME_SPACING,
                     frame_angle=FRAME_ANGLE, sampling=None, per_frame=None, seed=0):
    """Write TUM sequences as a tcref dataset in ``out`` (must not exist or be empty); returns its manifest.

    Args:
        train, test: lists of TUM sequence folders (either may be empty, not both).
        K: (3, 3) intrinsics (:func:`parse_intrinsics`); depth_scale: stored units per metre.
        tolerance: s between associated timestamps; frame_spacing, frame_angle: m, deg between kept frames.
        sampling: :func:`tcref.synth.pairs.sample_triplets` limits (default :data:`SAMPLING`);
        per_frame: {split: triplets per r0} (default :data:`PER_FRAME`); seed: the sampler's.
    """
    if not (train or test):
        raise ValueError("--train / --test: expected at least one TUM sequence folder")
    sampling, per_frame = {**SAMPLING, **(sampling or {})}, {**PER_FRAME, **(per_frame or {})}
    for option, value in (("tolerance", tolerance), *((k, sampling[k]) for k in
                                                      ("max_distance", "max_angle", "baseline_scale", "min_time_gap"))):
        if not value > 0:
            raise ValueError(f"--{option.replace('_', '-')}: expected a positive number, got {value}")
    if not (min(frame_spacing, frame_angle) >= 0 and min(per_frame.values()) >= 1):
        raise ValueError(f"--frame-spacing, --frame-angle: expected numbers >= 0, got {frame_spacing}, "
                         f"{frame_angle}; --train-per-frame, --test-per-frame: ints >= 1, got "
                         f"{per_frame['train']}, {per_frame['test']}")
    names = [(split, f"{split}_{n:02d}_{Path(folder).resolve().name}", Path(folder))
             for split, folders in (("train", train), ("test", test)) for n, folder in enumerate(folders)]
    tmp = _start(out, depth_scale)
    try:
        poses, times, size, associated = {}, {}, None, {}
        for split, name, folder in names:
            sequence = read_sequence(folder, tolerance)
            kept = keyframes(sequence["T_w_c"], frame_spacing, frame_angle)
            associated[name] = len(sequence["time"])
            poses[name], times[name] = sequence["T_w_c"][kept], sequence["time"][kept]
            for kind in ("rgb", "depth", "depth_true", "labels"):
                (tmp / name / kind).mkdir(parents=True)
            for k, i in enumerate(kept):
                rgb = _read_image(sequence["rgb"][i], 3, np.uint8, "an 8-bit colour image")
                depth = _read_image(sequence["depth"][i], 1, np.uint16, "a 16-bit one-channel depth image")
                if size is None:
                    size = (rgb.shape[1], rgb.shape[0])
                    if size[0] % 16 or size[1] % 16 or min(size) < 32:
                        raise ValueError(f"{sequence['rgb'][i]}: expected W and H multiples of 16, at least 32 (the "
                                         f"network's four-level pyramid), got {size[0]}x{size[1]}")
                    labels = cv2.imencode(".png", np.zeros(size[::-1], np.uint8))[1].tobytes()
                for path, image in ((sequence["rgb"][i], rgb), (sequence["depth"][i], depth)):
                    if (image.shape[1], image.shape[0]) != size:
                        raise ValueError(f"{path}: expected {size[0]}x{size[1]} pixels like the first colour "
                                         f"image, got {image.shape[1]}x{image.shape[0]}")
                frame = f"{k:06d}.png"
                shutil.copyfile(sequence["rgb"][i], tmp / name / "rgb" / frame)  # OpenCV reads any format it holds
                shutil.copyfile(sequence["depth"][i], tmp / name / "depth" / frame)
                shutil.copyfile(tmp / name / "depth" / frame, tmp / name / "depth_true" / frame)
                (tmp / name / "labels" / frame).write_bytes(labels)
            writer.write_poses_and_intrinsics(tmp / name, poses[name], K)
            (tmp / name / "timestamps.txt").write_text("".join(f"{t:.6f}\n" for t in times[name]))
        conditions = {name: folder.resolve().name for _, name, folder in names}
        splits = {s: [name for split, name, _ in names if split == s] for s in ("train", "test")}
        statistics = {"frames": sum(len(p) for p in poses.values()),
                      **writer.write_triplets_and_pairs(tmp, seed, splits, poses, conditions, per_frame,
                                                        {**sampling, "times": times})}
        manifest = {
            "name": "tcref import of TUM RGB-D sequences", "seed": seed, "image_size": list(size),
            "depth_scale": 1.0 / depth_scale, "camera": {"K": K.tolist()}, "labels": {"unlabelled": 0},
            "conditions": sorted(set(conditions.values())),
            "note": "labels are 0 (unlabelled) and depth_true is the sensor depth, copied: a TUM sequence has "
                    "neither labels nor a second depth",
            "source": {"format": "TUM RGB-D", "folders": {name: str(folder.resolve()) for _, name, folder in names},
                       "depth_scale_units_per_m": depth_scale, "tolerance_s": tolerance,
                       "frame_spacing_m": frame_spacing, "frame_angle_deg": frame_angle,
                       "associated_frames": associated},
            "sequences": [{"name": name, "condition": conditions[name], "split": split, "frames": len(poses[name])}
                          for split, name, _ in names],
            "triplets": {"train": "train_triplets.txt", "test": "test_triplets.txt"},
            "pairs": {"test": "test_pairs.txt"},
            "sampling": {**{k: list(v) if isinstance(v, tuple) else v for k, v in sampling.items()},
                         "triplets_per_frame": per_frame},
            "statistics": statistics,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
        (tmp / "README.md").write_text(f"# {manifest['name']}\n\nMade by `python -m tcref tum import` (`tcref/tum.py`"
                                       f" says how). {manifest['note'][0].upper()}{manifest['note'][1:]}.\n")
        _move(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return manifest


def export_dataset(root, out, depth_scale=DEPTH_SCALE, split=None):
    """Write every traversal of the tcref dataset ``root`` (of ``split`` only, if given) as a TUM sequence
    ``out/<name>/``: the colour PNGs copied, the depth (``depth/``, the sensor's) at ``depth_scale`` units per m.

    Returns:
        dict: ``K`` (3, 3) of the first traversal, ``frames``, ``dropped_depth`` (the share of valid
        depths beyond 65535 / depth_scale m, stored as 0).
    """
    from tcref import data  # torch, which the import does not need

    manifest = data.load_manifest(root)
    sequences = [s for s in manifest["sequences"] if split in (None, s["split"])]
    if not sequences:
        raise ValueError(f"--split: expected a split of {Path(root) / 'manifest.json'}, got {split!r}")
    K = data.load_frame(root, sequences[0]["name"], 0).K.double().numpy()
    tmp = _start(out, depth_scale)
    valid = dropped = 0
    try:
        for sequence in sequences:
            name, folder = sequence["name"], tmp / sequence["name"]
            lists = {"rgb": [], "depth": [], "groundtruth": []}
            for kind in ("rgb", "depth"):
                (folder / kind).mkdir(parents=True)
            for k, T_w_c in enumerate(data.load_poses(root, name).numpy()):
                t_rgb, t_depth = f"{k * EXPORT_PERIOD:.6f}", f"{k * EXPORT_PERIOD + EXPORT_DEPTH_DELAY:.6f}"
                shutil.copyfile(Path(root) / name / "rgb" / f"{k:06d}.png", folder / "rgb" / f"{t_rgb}.png")
                stored = _read_image(Path(root) / name / "depth" / f"{k:06d}.png", 1, np.uint16, "a 16-bit depth PNG")
                units = np.round(stored * (manifest["depth_scale"] * depth_scale))
                valid, dropped = valid + np.count_nonzero(units), dropped + np.count_nonzero(units > 65535)
                if not cv2.imwrite(str(folder / "depth" / f"{t_depth}.png"),
                                   np.where(units > 65535, 0, units).astype(np.uint16)):
                    raise OSError(f"could not write {folder / 'depth' / t_depth}.png")
                pose = np.concatenate([T_w_c[:3, 3], matrix_to_quaternion(T_w_c[:3, :3])])
                lists["rgb"].append(f"{t_rgb} rgb/{t_rgb}.png")
                lists["depth"].append(f"{t_depth} depth/{t_depth}.png")
                lists["groundtruth"].append(t_rgb + "".join(f" {v:.9f}" for v in pose))
            for kind, lines in lists.items():
                header = "timestamp tx ty tz qx qy qz qw" if kind == "groundtruth" else "timestamp filename"
                (folder / f"{kind}.txt").write_text(f"# {kind} of tcref's {name}\n# {header}\n"
                                                    + "".join(line + "\n" for line in lines))
        _move(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return {"K": K, "frames": sum(s["frames"] for s in sequences), "dropped_depth": dropped / max(valid, 1)}
