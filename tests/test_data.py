"""tcref.data: frames, datasets and the errors of missing or corrupt files (on copies of data_small)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tcref import data, se3

ROOT = Path(__file__).resolve().parent.parent / "data_small"


@pytest.fixture
def copy(tmp_path):
    """A small copy of the dataset: the manifest, two test sequences, their triplets and pairs."""
    manifest = data.load_manifest(ROOT)
    keep = [s for s in manifest["sequences"] if s["split"] == "test"][:2]
    names = {s["name"] for s in keep}
    for s in keep:
        shutil.copytree(ROOT / s["name"], tmp_path / s["name"])
    manifest["sequences"] = keep
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    for file in [*manifest["triplets"].values(), *manifest["pairs"].values()]:
        lines = [line for line in (ROOT / file).read_text().splitlines(keepends=True)
                 if line.startswith("#") or {line.split()[0], line.split()[-2]} <= names]
        (tmp_path / file).write_text("".join(lines))
    return tmp_path, keep[0]["name"]


def test_a_frame_has_the_documented_types_shapes_and_ranges():
    sequence = data.load_manifest(ROOT)["sequences"][0]["name"]
    frame = data.load_frame(ROOT, sequence, 2)
    assert frame.rgb.shape == (3, 96, 160) and frame.rgb.dtype == torch.float32
    assert 0 <= frame.rgb.min() and frame.rgb.max() <= 1
    for depth in (frame.depth, frame.depth_true):
        assert depth.shape == (1, 96, 160) and depth.dtype == torch.float32
        assert torch.isfinite(depth).all() and (depth >= 0).all() and depth.max() < 65.536
    assert frame.labels.shape == (96, 160) and frame.labels.dtype == torch.int64
    assert frame.T_w_c.dtype == torch.float64 and frame.K.dtype == torch.float32
    assert frame.K.tolist() == [[90, 0, 79.5], [0, 90, 47.5], [0, 0, 1]]
    assert torch.allclose(frame.T_w_c, data.load_poses(ROOT, sequence)[2])
    assert (frame.sequence, frame.index) == (sequence, 2)


def test_triplet_and_pair_items_collate_and_their_poses_chain():
    triplets = data.TripletDataset(ROOT, "train")
    batch = torch.utils.data.default_collate([triplets[i] for i in (0, 7, 100)])
    assert batch["r0"]["rgb"].shape == (3, 3, 96, 160) and batch["q"]["depth"].shape == (3, 1, 96, 160)
    assert batch["T_q_r0"].dtype == torch.float64 and len(batch["condition_q"]) == 3
    assert torch.allclose(batch["T_q_r1"], batch["T_q_r0"] @ batch["T_r0_r1"])
    assert torch.allclose(batch["q"]["T_w_c"] @ batch["T_q_r0"], batch["r0"]["T_w_c"])
    assert torch.allclose(se3.inv(batch["r0"]["T_w_c"]) @ batch["r1"]["T_w_c"], batch["T_r0_r1"])
    pair = data.PairDataset(ROOT)[0]
    assert torch.allclose(pair["q"]["T_w_c"] @ pair["T_q_r"], pair["r"]["T_w_c"])
    assert pair["sequence_r"] != pair["sequence_q"]


def test_missing_files_raise_file_not_found_naming_them(copy, tmp_path):
    root, sequence = copy
    (root / sequence / "depth" / "000003.png").unlink()
    with pytest.raises(FileNotFoundError, match="depth/000003.png"):
        data.load_frame(root, sequence, 3)
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        data.load_manifest(tmp_path / "nowhere")
    (root / sequence / "poses.txt").unlink()
    with pytest.raises(FileNotFoundError, match="poses.txt"):
        data.load_poses(root, sequence)


@pytest.mark.parametrize("corruption, message", [
    (lambda d: (d / "rgb" / "000001.png").write_bytes(b"not a png"), r"rgb/000001.png: expected a PNG"),
    (lambda d: shutil.copy(d / "labels" / "000001.png", d / "depth" / "000001.png"), r"depth/000001.png.*uint16"),
    (lambda d: shutil.copy(d / "depth" / "000001.png", d / "labels" / "000001.png"), r"labels/000001.png.*uint8"),
    (lambda d: _resize(d / "rgb" / "000001.png"), r"rgb/000001.png.*160x96 pixels, got 3-channel uint8 of 80x48"),
    (lambda d: _edit_line(d / "poses.txt", 1, "1 0 0"), r"poses.txt, line 2: expected 16 numbers"),
    (lambda d: _edit_line(d / "poses.txt", 1, " ".join(["2"] * 16)), r"poses.txt, line 2: expected a rigid"),
    (lambda d: _edit_line(d / "intrinsics.txt", 0, "90 0 nan"), r"intrinsics.txt, line 1: expected 3 numbers"),
])
def test_corrupt_frame_files_raise_value_errors_naming_file_and_expectation(copy, corruption, message):
    root, sequence = copy
    corruption(root / sequence)
    with pytest.raises(ValueError, match=message):
        data.load_frame(root, sequence, 1)


def test_corrupt_manifest_and_index_files_raise_value_errors(copy):
    root, sequence = copy
    with pytest.raises(ValueError, match="sequence: 'nope'"):
        data.load_frame(root, "nope", 0)
    with pytest.raises(ValueError, match=r"index: expected an int in \[0, "):
        data.load_frame(root, sequence, 10_000)
    (root / "test_triplets.txt").write_text(f"# comment\n{sequence} 0 1 {sequence}\n")
    with pytest.raises(ValueError, match="test_triplets.txt, line 2: expected 'name index index name index'"):
        data.TripletDataset(root, "test")
    (root / "test_pairs.txt").write_text(f"{sequence} 0 {sequence} 99999\n")
    with pytest.raises(ValueError, match="test_pairs.txt, line 1"):
        data.PairDataset(root)
    manifest = json.loads((root / "manifest.json").read_text())
    del manifest["image_size"]
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="manifest.json: expected a key 'image_size'"):
        data.load_manifest(root)
    (root / "manifest.json").write_text("{ not json")
    with pytest.raises(ValueError, match="manifest.json: expected JSON"):
        data.load_manifest(root)


def _resize(path):
    import cv2

    image = cv2.imread(str(path))
    cv2.imwrite(str(path), cv2.resize(image, (80, 48)))


def _edit_line(path, number, text):
    lines = path.read_text().splitlines()
    lines[number] = text
    path.write_text("\n".join(lines) + "\n")


def test_depth_is_metres_from_millimetre_pngs():
    import cv2

    sequence = data.load_manifest(ROOT)["sequences"][0]["name"]
    raw = cv2.imread(str(ROOT / sequence / "depth_true" / "000000.png"), cv2.IMREAD_UNCHANGED)
    frame = data.load_frame(ROOT, sequence, 0)
    assert raw.dtype == np.uint16
    assert torch.allclose(frame.depth_true[0], torch.from_numpy(raw.astype(np.float32) / 1000))
