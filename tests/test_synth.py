"""tcref.synth: the renderer's geometry, SGM depth, determinism, the triplet sampler, the labels.

The dataset tests read the bundled ``data_small/`` (made by ``python -m tcref make-data``).
"""

import filecmp
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tcref import camera, data, se3, warp
from tcref.__main__ import main as cli
from tcref.synth import pairs, rig, stereo, writer
from tcref.synth.shapes import Box, Cylinder, Ellipsoid, Ground, cast
from tcref.synth.world import LABELS

ROOT = Path(__file__).resolve().parent.parent / "data_small"
DYNAMIC_OR_SKY = torch.tensor([LABELS["sky"], LABELS["person"], LABELS["car"]])


def frames_every(step):
    """(sequence, index) of every ``step``-th frame of every sequence."""
    return [(s["name"], i) for s in data.load_manifest(ROOT)["sequences"] for i in range(0, s["frames"], step)]


# ---- the ray caster and the rig ------------------------------------------------------------


def test_cast_finds_the_nearest_of_overlapping_shapes_at_the_analytic_depth():
    box = Box(1, "metal", center=np.array([10.0, 0, 1]), half=np.array([1.0, 1, 1]), yaw=0.3)
    pole = Cylinder(2, "metal", base=np.array([6.0, 0.2, 0]), radius=0.5, height=3)
    ball = Ellipsoid(3, "metal", center=np.array([20.0, 2.8, 1]), radii=np.array([2.0, 1, 1]))
    o = np.array([0.0, 0, 1])
    d = np.array([[1.0, 0, 0], [1.0, 0.05, 0], [1.0, -0.4, 0], [1.0, -0.12, 0], [1.0, 0, -0.2], [1.0, 0.14, 0]])
    t, index = cast(o, d, [Ground(7, "ground"), box, pole, ball])
    assert index.tolist() == [2, 2, -1, 1, 0, 3]
    assert t[0] == pytest.approx(6.0 - np.sqrt(0.5 ** 2 - 0.2 ** 2))  # the pole's front, not the box behind it
    assert t[4] == pytest.approx(1 / 0.2)  # the ground, z = 0, from 1 m up
    on_ball = ((o + t[5] * d[5] - ball.center) / ball.radii) ** 2
    assert on_ball.sum() == pytest.approx(1.0)
    assert np.isinf(t[2])
    # parallel rays (towards a sun) from points under the box are blocked, others not
    t_up, index_up = cast(np.array([[10.0, 0, -2.5], [10.0, 3, -2.5]]), np.array([[0.0, 0, 1]] * 2), [box])
    assert index_up.tolist() == [0, -1] and t_up[0] == pytest.approx(2.5)


def test_rig_intrinsics_follow_the_pyramid_rule_and_the_camera_looks_along_its_heading():
    K_fine = torch.from_numpy(rig.intrinsics(2))
    assert torch.allclose(camera.scale_intrinsics(K_fine, 1), torch.from_numpy(rig.intrinsics(1)))
    assert rig.intrinsics(1)[0, 2] == 79.5 and rig.intrinsics(1)[1, 2] == 47.5
    T = rig.camera_pose([1.0, 2.0, 1.5], np.radians(90), 0.0, 0.0)  # looking north
    assert np.allclose(T[:3, 2], [0, 1, 0]) and np.allclose(T[:3, 0], [1, 0, 0]) and np.allclose(T[:3, 1], [0, 0, -1])
    assert np.allclose(rig.right_camera(T)[:3, 3], [1.0 + rig.BASELINE, 2.0, 1.5])  # right = +x of the camera = east
    assert rig.camera_pose([0, 0, 0], 0.0, np.radians(10), 0.0)[2, 2] < 0  # positive pitch looks down


def test_reduce_depth_never_mixes_valid_invalid_or_two_surfaces():
    fine = np.array([[2.0, 2.0, 5.0, 5.0], [2.0, 2.02, 0.0, 5.0], [9.0, 9.0, 3.0, 9.0], [9.0, 9.0, 3.0, 3.0]])
    assert stereo.reduce_depth(fine, 2).tolist() == [[2.0, 0.0], [9.0, 0.0]]


# ---- the bundled dataset ------------------------------------------------------------------------


def test_warping_a_frame_into_the_next_with_true_depth_reproduces_it():
    """Frame i+1 rebuilt from frame i (true depth of i+1, ground-truth pose) on static pixels:
    its depth matches frame i's to a fraction of a percent, its colour far better than no motion."""
    sequence = next(s for s in data.load_manifest(ROOT)["sequences"] if s["condition"] == "sunny")
    warped_error, identity_error, depth_error = [], [], []
    for i in range(0, sequence["frames"] - 1, 5):
        q, r = data.load_frame(ROOT, sequence["name"], i), data.load_frame(ROOT, sequence["name"], i + 1)
        T_q_r = (se3.inv(q.T_w_c) @ r.T_w_c)[None]
        uv, valid = warp.warp_coords(r.depth_true[None], r.K[None], q.K[None], T_q_r.float())
        labels_there = warp.sample(q.labels[None, None].float(), uv.round())[0, 0]
        static = valid[0, 0] & ~torch.isin(r.labels, DYNAMIC_OR_SKY) & (labels_there == r.labels)
        rebuilt = warp.sample(q.rgb[None], uv)[0]
        warped_error.append((rebuilt - r.rgb).abs().mean(0)[static])
        identity_error.append((q.rgb - r.rgb).abs().mean(0)[static])
        p_q = se3.act(T_q_r, camera.backproject(r.depth_true[None].double(), r.K[None].double()))[0]  # (N, 3)
        depth_there = warp.sample(q.depth_true[None].double(), uv.double())[0, 0]
        both = static & (depth_there > 0)
        depth_error.append(((depth_there - p_q[:, 2].reshape(depth_there.shape)).abs() / depth_there)[both])
    ratio = torch.cat(warped_error).mean() / torch.cat(identity_error).mean()
    assert ratio < 1 / 3, float(ratio)
    assert torch.cat(depth_error).median() < 2e-3  # mm-quantised depth, bilinear sampling


def test_sgm_depth_is_within_five_percent_on_most_pixels():
    valid, within, errors = [], [], []
    for sequence, index in frames_every(12):
        frame = data.load_frame(ROOT, sequence, index)
        has = frame.depth_true > 0
        ok = has & (frame.depth > 0)
        relative = (frame.depth - frame.depth_true).abs() / frame.depth_true.clamp(min=1e-6)
        valid.append(ok.sum() / has.sum())
        within.append((ok & (relative <= 0.05)).sum() / has.sum())
        errors.append(relative[ok])
        assert torch.isfinite(frame.depth).all() and (frame.depth >= 0).all()
    assert torch.stack(valid).mean() > 0.7
    assert torch.cat(errors).median() <= 0.05
    assert torch.stack(within).mean() >= 0.5  # half of all pixels with a true depth: valid and within 5%


def test_triplets_obey_the_sampler_limits_and_mostly_cross_conditions():
    manifest = data.load_manifest(ROOT)
    condition = {s["name"]: s["condition"] for s in manifest["sequences"]}
    split = {s["name"]: s["split"] for s in manifest["sequences"]}
    poses = {s["name"]: data.load_poses(ROOT, s["name"]).numpy() for s in manifest["sequences"]}
    for name, minimum in (("train", 1000), ("test", 200)):
        triplets = data.load_triplets(ROOT, name)
        assert len(triplets) >= minimum
        assert len(set(triplets)) == len(triplets)
        r, r0, r1, q, iq = zip(*triplets)
        assert all(split[a] == split[b] == name and a != b for a, b in zip(r, q))
        assert all(b - a in pairs.R1_OFFSETS for a, b in zip(r0, r1))
        T_w_r0 = np.stack([poses[a][i] for a, i in zip(r, r0)])
        baseline, angle = pairs.baseline_and_angle(T_w_r0, np.stack([poses[b][i] for b, i in zip(q, iq)]))
        assert baseline.max() <= pairs.MAX_DISTANCE and angle.max() <= pairs.MAX_ANGLE
        assert 0.9 < np.median(baseline) < 1.6 and baseline.max() > 3.5  # the paper: median 1.25 m, up to 6 m
        assert np.mean([condition[a] != condition[b] for a, b in zip(r, q)]) > 0.8
        if name == "train":  # r1 within the solver's basin around r0 (notebook 04: ~1.5 m)
            step, _ = pairs.baseline_and_angle(T_w_r0, np.stack([poses[a][i] for a, i in zip(r, r1)]))
            assert np.median(step) < 2.0 and step.max() < 3.0
    assert len(data.load_pairs(ROOT, "test")) >= 200


def test_every_label_class_occurs_and_every_condition_in_both_splits():
    seen = set()
    for sequence, index in frames_every(20):
        seen |= set(data.load_frame(ROOT, sequence, index).labels.unique().tolist())
    assert seen == set(LABELS.values())
    manifest = data.load_manifest(ROOT)
    for split in ("train", "test"):
        assert {s["condition"] for s in manifest["sequences"] if s["split"] == split} == set(manifest["conditions"])
    assert manifest["towns"]["train"]["seed"] != manifest["towns"]["test"]["seed"]


def test_sampler_on_two_straight_drives():
    """Poses along x, 1 m apart, the second drive 2 m to the side and turned by 10 or 20 degrees."""
    def drive(offset, yaw):
        return np.stack([rig.camera_pose([x, offset, 1.5], np.radians(yaw), 0, 0) for x in np.arange(0, 20.0)])
    poses = {"a": drive(0.0, 0.0), "b": drive(2.0, 10.0), "c": drive(2.0, 20.0)}
    triplets = pairs.sample_triplets(poses, np.random.default_rng(0), per_frame=3)
    assert triplets and all(q == "b" for s, _, _, q, _ in triplets if s == "a")  # c is turned too far from a
    for s, r0, r1, q, iq in triplets:
        distance, angle = pairs.baseline_and_angle(poses[s][r0], poses[q][iq])
        assert distance <= pairs.MAX_DISTANCE and angle <= pairs.MAX_ANGLE and s != q


# ---- make-data ------------------------------------------------------------------------------------


def test_make_data_is_deterministic_refuses_to_overwrite_and_keeps_models(tmp_path, capsys):
    first, second = tmp_path / "first", tmp_path / "second"
    writer.generate(first, seed=3, size="tiny", workers=1, progress=False)
    (second / "models").mkdir(parents=True)
    (second / "models" / "net.pt").write_bytes(b"checkpoint")
    (second / "notes.txt").write_text("a user's file")  # --force replaces only what make-data writes
    assert cli(["make-data", "--size", "tiny", "--out", str(second)]) == 2  # not empty, no --force
    assert "not empty" in capsys.readouterr().err
    writer.generate(second, seed=3, size="tiny", workers=1, force=True, progress=False)
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert len(files) > 20 and (second / "models" / "net.pt").read_bytes() == b"checkpoint"
    assert (second / "notes.txt").read_text() == "a user's file"
    _, mismatch, errors = filecmp.cmpfiles(first, second, [str(f) for f in files], shallow=False)
    assert not mismatch and not errors
    assert sorted(tmp_path.iterdir()) == [first, second]  # no temporary folder left behind


def test_make_data_only_renders_one_split_with_the_files_of_the_whole_dataset(tmp_path, capsys):
    """``--only test`` / ``--only train``: that split's traversals and index files byte-identical
    to a whole render's, nothing of the other; a training run on a test-only town is refused."""
    whole = tmp_path / "whole"
    writer.generate(whole, seed=3, size="tiny", workers=1, progress=False)
    for split, other in (("test", "train"), ("train", "test")):
        part = tmp_path / split
        assert cli(["make-data", "--size", "tiny", "--seed", "3", "--only", split, "--workers", "1",
                    "--out", str(part)]) == 0
        files = sorted(str(p.relative_to(part)) for p in part.rglob("*") if p.is_file())
        assert not any(f.startswith(f"{other}_0") for f in files)
        compared = [f for f in files if f.startswith(split)]
        assert len(compared) >= 8 and f"{split}_triplets.txt" in compared
        _, mismatch, errors = filecmp.cmpfiles(whole, part, compared, shallow=False)
        assert not mismatch and not errors
        assert f"--only {split}" in (part / "README.md").read_text()
    assert len(data.load_triplets(tmp_path / "train", "train")) > 0  # the sampler saw the same poses
    assert data.load_triplets(tmp_path / "test", "train") == []
    assert cli(["train", "--data", str(tmp_path / "test"), "--out", str(tmp_path / "net.pt"), "--steps", "1"]) == 2
    assert "no training triplets" in capsys.readouterr().err


def test_make_data_scale_2_renders_the_same_town_at_twice_the_resolution(tmp_path):
    """``--scale 2``: the same drives (poses), K by the pyramid rule run upwards, and images and
    SGM depth that, reduced 2x2, agree with the bundled scale's (checked against ``scale_intrinsics``
    and block means, not against the writer's own arithmetic)."""
    one, two = tmp_path / "one", tmp_path / "two"
    writer.generate(one, seed=3, size="tiny", workers=1, progress=False)
    assert cli(["make-data", "--size", "tiny", "--seed", "3", "--scale", "2", "--workers", "1", "--out", str(two)]) == 0
    m1, m2 = data.load_manifest(one), data.load_manifest(two)
    assert m2["image_size"] == [320, 192] and m2["scale"] == 2 and m2["camera"]["sgm_num_disparities"] == 96
    K1, K2 = (torch.tensor(m["camera"]["K"], dtype=torch.float64) for m in (m1, m2))
    assert torch.allclose(camera.scale_intrinsics(K2, 1), K1)  # level 1 of the scale-2 pyramid
    assert "--scale 2" in (two / "README.md").read_text()
    sequence = m1["sequences"][0]["name"]
    assert np.array_equal(data.load_poses(one, sequence), data.load_poses(two, sequence))
    f1, f2 = data.load_frame(one, sequence, 1), data.load_frame(two, sequence, 1)
    assert f2.rgb.shape == (3, 192, 320) and f2.depth.shape == (1, 192, 320)
    block = torch.nn.functional.avg_pool2d(f2.rgb[None], 2)[0]
    assert (block - f1.rgb).abs().mean() < 0.012  # here 0.005; shifted by 2 px 0.026 (noise, finer anti-aliasing)
    d2 = f2.depth[0].reshape(96, 2, 160, 2).permute(0, 2, 1, 3).reshape(96, 160, 4)
    both = (d2.min(-1).values > 0) & (f1.depth[0] > 0)
    relative = (d2.median(-1).values - f1.depth[0])[both].abs() / f1.depth[0][both]
    assert both.float().mean() > 0.5 and relative.median() < 0.03  # here 0.86 and 1.5%
    with pytest.raises(ValueError, match="scale"):
        writer.plan(3, "tiny", scale=0)


def test_a_night_frame_of_the_validation_town_renders_without_nan():
    """Frame 11 of the validation town's (``--seed 3``) night test traversal sees asphalt whose grain
    fell below -1: a negative albedo, NaN after the tone curve, and a NaN cast to uint8 by the sensor."""
    traversal = next(t for t in writer.plan(3, "bundled") if t.name == "test_09_night")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        frame = writer.render_frame(traversal, 11)
    assert frame["rgb"].dtype == np.uint8 and frame["rgb"].max() > 0
