r"""Reading the bundled dataset ``data_small/``: frames, sequences, triplets and pairs.

The folder is made by ``python -m tcref make-data`` (``tcref.synth``); its README
describes the files. Conventions, as everywhere in tcref:

- Camera frame as OpenCV (x right, y down, z forward); world frame x east, y north, z up.
- ``T_w_c`` (4, 4) float64 maps camera points to the world, :math:`p_w = T_{wc} p_c`;
  ``T_ab`` maps frame b to frame a, so :math:`T_{q r_0} = T_{wq}^{-1} T_{w r_0}` and
  :math:`T_{r_0 r_1} = T_{w r_0}^{-1} T_{w r_1}`.
- ``K`` (3, 3) float32 with pixel centres at integers, for the 160 × 96 images.
- ``rgb`` (3, H, W) float32 in [0, 1]; ``depth`` (1, H, W) float32 metres along the
  optical axis from semi-global matching, 0 = invalid (never NaN); ``depth_true`` the
  rendered depth (0 = sky or beyond 65.535 m); ``labels`` (H, W) int64 Cityscapes ids
  (``load_manifest(root)["labels"]``; road marking is 6, CARLA's ``RoadLine``).

Every read is checked: a missing file raises ``FileNotFoundError``, and an unreadable
file, a wrong image size or type, a malformed pose, intrinsics, triplet or manifest
line raises ``ValueError``, each naming the file and what was expected.
"""

import json
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch

from tcref import se3
from tcref.files import dataset_folder


class Frame(NamedTuple):
    rgb: torch.Tensor  # (3, H, W) float32 in [0, 1]
    depth: torch.Tensor  # (1, H, W) float32 m, SGM, 0 = invalid
    depth_true: torch.Tensor  # (1, H, W) float32 m, rendered, 0 = sky or too far
    labels: torch.Tensor  # (H, W) int64 Cityscapes ids
    T_w_c: torch.Tensor  # (4, 4) float64 camera to world
    K: torch.Tensor  # (3, 3) float32
    sequence: str
    index: int
    condition: str

    def as_dict(self):
        """The tensors as the dict the datasets return (default collate makes batches of them)."""
        return {"rgb": self.rgb, "depth": self.depth, "depth_true": self.depth_true, "labels": self.labels,
                "K": self.K, "T_w_c": self.T_w_c}


def _require(condition, path, expected):
    if not condition:
        raise ValueError(f"{path}: expected {expected}")


def _read_text(path):
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    return path.read_text()


def load_manifest(root="data_small"):
    """The dataset's index, ``root/manifest.json``, checked (see the module docstring).

    Returns:
        dict with at least ``image_size`` [W, H], ``sequences`` (list of dicts with
        ``name``, ``condition``, ``split``, ``frames``), ``triplets`` {split: file},
        ``pairs`` {split: file}, ``seed``, ``depth_scale`` (m per PNG unit), ``labels``.
    """
    path = dataset_folder(root, "root") / "manifest.json"  # (the message points at the bundled dataset)
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: expected JSON ({error})") from None
    _require(isinstance(manifest, dict), path, "a JSON object")
    for key, kind in (("image_size", list), ("sequences", list), ("triplets", dict), ("pairs", dict),
                      ("seed", int), ("depth_scale", float), ("labels", dict)):
        _require(isinstance(manifest.get(key), kind), path, f"a key {key!r} holding a {kind.__name__}")
    size = manifest["image_size"]
    _require(len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size), path,
             "image_size [W, H] of two positive ints")
    for k, sequence in enumerate(manifest["sequences"]):
        fields = isinstance(sequence, dict) and all(isinstance(sequence.get(f), str)
                                                    for f in ("name", "condition", "split"))
        _require(fields and isinstance(sequence.get("frames"), int) and sequence["frames"] >= 0, path,
                 f"sequences[{k}] with strings name, condition, split and an int frames >= 0")
    return manifest


def _sequence(manifest, root, name):
    for sequence in manifest["sequences"]:
        if sequence["name"] == name:
            return sequence
    known = ", ".join(s["name"] for s in manifest["sequences"])
    raise ValueError(f"sequence: {name!r} is not in {Path(root) / 'manifest.json'} (known: {known})")


def _numbers(path, line_number, line, count, what):
    try:
        values = [float(v) for v in line.split()]
    except ValueError:
        values = []
    if len(values) != count or not np.all(np.isfinite(values)):
        raise ValueError(f"{path}, line {line_number}: expected {count} numbers ({what}), got {line.strip()!r}")
    return values


def load_poses(root, sequence):
    """The poses ``T_w_c`` of every frame of a sequence, ``(F, 4, 4)`` float64 tensor
    (``root/sequence/poses.txt``: one row-major 4×4 per line)."""
    manifest = load_manifest(root)
    return _poses(Path(root) / sequence / "poses.txt", _sequence(manifest, root, sequence)["frames"])


def _poses(path, frames):
    lines = [line for line in _read_text(path).splitlines() if line.strip()]
    _require(len(lines) == frames, path, f"{frames} lines (one pose per frame), got {len(lines)}")
    poses = np.array([_numbers(path, n + 1, line, 16, "a row-major 4x4 T_w_c") for n, line in enumerate(lines)])
    poses = poses.reshape(-1, 4, 4)
    for n, T in enumerate(poses):
        rigid = np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
        _require(rigid, f"{path}, line {n + 1}", "a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return torch.from_numpy(poses)


def _intrinsics(path):
    lines = [line for line in _read_text(path).splitlines() if line.strip()]
    _require(len(lines) == 3, path, f"3 lines of 3 numbers (K), got {len(lines)} lines")
    K = np.array([_numbers(path, n + 1, line, 3, "a row of K") for n, line in enumerate(lines)])
    _require(K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]), path,
             "K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    return torch.from_numpy(K).float()


def _read_png(path, size, dtype, channels):
    """A PNG as a numpy array, checked for size (W, H), dtype and channel count."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: expected a PNG image, could not read it")
    shape = (size[1], size[0]) if channels == 1 else (size[1], size[0], channels)
    kind = f"a {channels}-channel {np.dtype(dtype).name} image of {size[0]}x{size[1]} pixels"
    got = f"{image.shape[2] if image.ndim == 3 else 1}-channel {image.dtype.name} of {image.shape[1]}x{image.shape[0]}"
    _require(image.shape == shape and image.dtype == dtype, path, f"{kind}, got {got}")
    return image


def _check_index(sequence, index):
    if not isinstance(index, (int, np.integer)) or not 0 <= index < sequence["frames"]:
        raise ValueError(f"index: expected an int in [0, {sequence['frames']}) for {sequence['name']}, got {index!r}")


def _frame(root, manifest, sequence, index, T_w_c, K):
    """Read frame ``index`` of ``sequence`` (a manifest entry) whose pose and intrinsics are known."""
    folder, name, size = Path(root) / sequence["name"], f"{int(index):06d}.png", manifest["image_size"]
    bgr = _read_png(folder / "rgb" / name, size, np.uint8, 3)
    rgb = torch.from_numpy(np.ascontiguousarray(bgr[..., ::-1].transpose(2, 0, 1))).float() / 255
    depth, depth_true = (torch.from_numpy(_read_png(folder / kind / name, size, np.uint16, 1).astype(np.float32)
                                          * manifest["depth_scale"])[None] for kind in ("depth", "depth_true"))
    labels = torch.from_numpy(_read_png(folder / "labels" / name, size, np.uint8, 1).astype(np.int64))
    return Frame(rgb, depth, depth_true, labels, T_w_c, K, sequence["name"], int(index), sequence["condition"])


def load_frame(root, sequence, index):
    """Frame ``index`` of ``sequence``, checked, as a :class:`Frame`."""
    manifest = load_manifest(root)
    entry = _sequence(manifest, root, sequence)
    _check_index(entry, index)
    folder = Path(root) / sequence
    return _frame(root, manifest, entry, index, _poses(folder / "poses.txt", entry["frames"])[index],
                  _intrinsics(folder / "intrinsics.txt"))


def _row(fields, columns, frames):
    """A checked row of an index file (``None`` if malformed): each index column is a frame of
    the sequence named before it."""
    if len(fields) != len(columns):
        return None
    row, sequence = [], None
    for field, column in zip(fields, columns):
        if column == "name":
            if field not in frames:
                return None
            sequence = field
            row.append(field)
        elif field.isdigit() and int(field) < frames[sequence]:
            row.append(int(field))
        else:
            return None
    return tuple(row)


def _index_file(root, manifest, kind, split, columns):
    """Rows of a triplet or pair file (``kind`` "triplets" or "pairs"), checked against the sequences."""
    files = manifest[kind]
    if split not in files:
        raise ValueError(f"split: expected one of {sorted(files)} for {kind}, got {split!r}")
    path = Path(root) / files[split]
    frames = {s["name"]: s["frames"] for s in manifest["sequences"]}
    rows = []
    for n, line in enumerate(_read_text(path).splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        row = _row(line.split(), columns, frames)
        if row is None:
            raise ValueError(f"{path}, line {n}: expected '{' '.join(columns)}' (sequences of the manifest, frame "
                             f"indices in range), got {line.strip()!r}")
        rows.append(row)
    return rows


def load_triplets(root, split):
    """Triplets of a split: list of ``(sequence_r, r0, r1, sequence_q, q)``."""
    return _index_file(root, load_manifest(root), "triplets", split, ("name", "index", "index", "name", "index"))


def load_pairs(root, split="test"):
    """Pairs of a split: list of ``(sequence_r, r, sequence_q, q)``."""
    return _index_file(root, load_manifest(root), "pairs", split, ("name", "index", "name", "index"))


class _Frames(torch.utils.data.Dataset):
    """Frames of one dataset, with the poses and intrinsics of every sequence read once."""

    def __init__(self, root):
        self.root = Path(root)
        self.manifest = load_manifest(root)
        self.sequences = {s["name"]: s for s in self.manifest["sequences"]}
        self._poses, self._K = {}, {}

    def frame(self, sequence, index):
        if sequence not in self._poses:
            folder = self.root / sequence
            self._poses[sequence] = _poses(folder / "poses.txt", self.sequences[sequence]["frames"])
            self._K[sequence] = _intrinsics(folder / "intrinsics.txt")
        return _frame(self.root, self.manifest, self.sequences[sequence], index, self._poses[sequence][index],
                      self._K[sequence])


class TripletDataset(_Frames):
    r"""Training triplets :math:`\{r_0, r_1, q\}` of a split (``"train"`` or ``"test"``).

    An item is ``{"r0", "r1", "q": frame dicts (Frame.as_dict), "T_r0_r1", "T_q_r0", "T_q_r1":
    (4, 4) float64, "condition_r", "condition_q": str, "sequence_r", "sequence_q": str}``.
    ``T_r0_r1`` is what training may use (the relative pose of two frames of one
    traversal, as visual odometry would give). ``T_q_r0`` and ``T_q_r1`` are the ground
    truth, **for evaluation only**: the transform-consistency training of the paper must
    not see them.
    """

    def __init__(self, root, split):
        super().__init__(root)
        self.triplets = _index_file(root, self.manifest, "triplets", split, ("name", "index", "index", "name", "index"))

    def __len__(self):
        return len(self.triplets)

    def __getitem__(self, i):
        sequence_r, r0, r1, sequence_q, q = self.triplets[i]
        frames = self.frame(sequence_r, r0), self.frame(sequence_r, r1), self.frame(sequence_q, q)
        T_w_r0, T_w_r1, T_w_q = (f.T_w_c for f in frames)
        return {"r0": frames[0].as_dict(), "r1": frames[1].as_dict(), "q": frames[2].as_dict(),
                "T_r0_r1": se3.inv(T_w_r0) @ T_w_r1, "T_q_r0": se3.inv(T_w_q) @ T_w_r0,
                "T_q_r1": se3.inv(T_w_q) @ T_w_r1, "condition_r": frames[0].condition,
                "condition_q": frames[2].condition, "sequence_r": sequence_r, "sequence_q": sequence_q}


class PairDataset(_Frames):
    """Reference-query pairs of a split (only ``"test"`` has them), for the benchmark.

    An item is ``{"r", "q": frame dicts, "T_q_r": (4, 4) float64 ground truth, "condition_r",
    "condition_q", "sequence_r", "sequence_q": str}``.
    """

    def __init__(self, root, split="test"):
        super().__init__(root)
        self.pairs = _index_file(root, self.manifest, "pairs", split, ("name", "index", "name", "index"))

    def __len__(self):
        return len(self.pairs)

    def __getitem__(self, i):
        sequence_r, r, sequence_q, q = self.pairs[i]
        frame_r, frame_q = self.frame(sequence_r, r), self.frame(sequence_q, q)
        return {"r": frame_r.as_dict(), "q": frame_q.as_dict(), "T_q_r": se3.inv(frame_q.T_w_c) @ frame_r.T_w_c,
                "condition_r": frame_r.condition, "condition_q": frame_q.condition,
                "sequence_r": sequence_r, "sequence_q": sequence_q}
