"""tcref.evaluate: pose errors, accuracy curves, relative pose error and relative saliency
against hand-computed values and brute force; the command line's errors."""

import json
import math

import numpy as np
import pytest
import torch

from tcref import __main__ as cli
from tcref import bench, evaluate, se3, warp
from tcref.net import CHECKPOINT_KIND, FeatureSaliencyNet


def random_poses(n, seed, scale=1.0):
    generator = torch.Generator().manual_seed(seed)
    return se3.exp(torch.randn(n, 6, generator=generator, dtype=torch.float64) * scale)


def test_pose_errors_are_camera_centre_distance_and_rotation_angle():
    T_true = random_poses(5, 0)
    # the estimated query camera moved by (0.3, 0.4, 0) m in its own frame: 0.5 m, 0 deg
    shift = torch.eye(4, dtype=torch.float64)
    shift[:3, 3] = torch.tensor([0.3, 0.4, 0.0], dtype=torch.float64)
    t, r = evaluate.pose_errors(shift @ T_true, T_true)
    assert torch.allclose(t, torch.full((5,), 0.5, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(r, torch.zeros(5, dtype=torch.float64), atol=1e-5)
    # turned by 10 deg about its own centre: 0 m, 10 deg
    turn = se3.exp(torch.tensor([0, 0, 0, 0, math.radians(10), 0], dtype=torch.float64))
    t, r = evaluate.pose_errors(turn @ T_true, T_true)
    assert torch.allclose(t, torch.zeros(5, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(r, torch.full((5,), 10.0, dtype=torch.float64), atol=1e-9)


def test_translation_error_matches_camera_centres_computed_independently():
    T_estimate, T_true = random_poses(8, 1), random_poses(8, 2)
    centre = lambda T: -(T[:, :3, :3].transpose(1, 2) @ T[:, :3, 3:])[..., 0]  # noqa: E731  c = -R^T t
    t, r = evaluate.pose_errors(T_estimate, T_true)
    assert torch.allclose(t, (centre(T_estimate) - centre(T_true)).norm(dim=-1), atol=1e-12)
    R = T_estimate[:, :3, :3].transpose(1, 2) @ T_true[:, :3, :3]
    angle = torch.rad2deg(torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert torch.allclose(r, angle, atol=1e-6)


def test_accuracy_curve_and_area_against_brute_force():
    errors = torch.tensor([0.05, 0.2, 0.3, 2.0, 0.25, 0.7], dtype=torch.float64)
    assert evaluate.cumulative_accuracy(errors, [0.1, 0.25, 0.5]).tolist() == pytest.approx([1 / 6, 3 / 6, 4 / 6])
    x = np.linspace(0, 1, 200001)
    curve = (errors.numpy()[None, :] <= x[:, None]).mean(1)
    assert evaluate.area_under_curve(errors).item() == pytest.approx(np.trapezoid(curve, x), abs=1e-4)
    assert evaluate.area_under_curve(errors).item() == pytest.approx(np.mean([0.95, 0.8, 0.7, 0.0, 0.75, 0.3]))


def test_summary_row():
    row = evaluate.summarize([0.05, 0.2, 0.3, 2.0], [1.0, 2.0, 3.0, 40.0])
    assert row == {"success@0.1": 0.25, "success@0.25": 0.5, "success@0.5": 0.75, "median_t_m": 0.25,
                   "median_r_deg": 2.5, "auc@1m": pytest.approx((0.95 + 0.8 + 0.7) / 4, abs=1e-4), "n": 4}
    assert evaluate.summarize([], [])["n"] == 0


def test_relative_pose_error_of_consistent_and_inconsistent_triplets():
    T_w_r0, T_w_r1, T_w_q = random_poses(6, 3), random_poses(6, 4), random_poses(6, 5)
    T_r0_r1 = se3.inv(T_w_r0) @ T_w_r1
    T_q_r0, T_q_r1 = se3.inv(T_w_q) @ T_w_r0, se3.inv(T_w_q) @ T_w_r1
    assert evaluate.relative_pose_error(T_r0_r1, T_q_r1, T_q_r0).abs().max() < 1e-12
    # the registration to r0 is off by a translation d of the query camera: E = |d|
    # (the loop T_r0_q exp(d) T_q_r0 is the translation R_r0_q d)
    off = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    off[:, :3, 3] = torch.tensor([0.6, 0.0, -0.8], dtype=torch.float64)
    E = evaluate.relative_pose_error(T_r0_r1, T_q_r1, off @ T_q_r0)
    assert torch.allclose(E, torch.ones(6, dtype=torch.float64), atol=1e-12)


def test_median_matrix_rows_columns_and_empty_cells():
    matrix = evaluate.median_matrix([1.0, 3.0, 5.0, 7.0], rows=["a", "a", "b", "a"],
                                    columns=["a", "a", "a", "b"], labels=["a", "b"])
    assert matrix == [[2.0, 7.0], [5.0, None]]


def test_relative_saliency_on_a_crafted_image():
    labels = torch.full((1, 8, 8), 7)  # road ...
    labels[:, :, :3] = 26  # ... and a car in columns 0-2: 3/8 of the pixels
    S0 = torch.where(labels[:, None] == 26, 0.25, 0.75).double()  # (1, 1, 8, 8)
    S1 = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64).expand(1, 1, 4, 4)  # per coarse column
    ratio = evaluate.relative_saliency([S0, S1], labels, [26, 7, 24])
    car0 = (0.25 * 3) / (0.25 * 3 + 0.75 * 5) / (3 / 8)
    # level 1: coarse columns cover car fractions 1, 1/2, 0, 0 and road 0, 1/2, 1, 1
    car1 = (1 * 1 + 2 * 0.5) / 10 / (3 / 8)
    road1 = (2 * 0.5 + 3 + 4) / 10 / (5 / 8)
    assert ratio[0, 0].tolist() == pytest.approx([car0, car1])
    assert ratio[0, 1, 1].item() == pytest.approx(road1)
    assert torch.isnan(ratio[0, 2]).all()  # no person in the image
    uniform = evaluate.relative_saliency([torch.ones(1, 1, 8, 8), torch.ones(1, 1, 4, 4)], labels, [26, 7])
    assert torch.allclose(uniform, torch.ones(1, 2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="saliency"):
        evaluate.relative_saliency([S0, torch.ones(1, 1, 3, 4)], labels, [26])


def test_saliency_summary_ignores_images_without_the_class():
    ratios = torch.tensor([[[0.5, 1.0]], [[1.5, 1.0]], [[math.nan, math.nan]]], dtype=torch.float64)  # (3, 1, 2)
    mean, std, images = evaluate.summarize_saliency(ratios, ["car"])
    assert mean == {"car": [1.0, 1.0]} and std == {"car": [0.5, 0.0]} and images == {"car": 2}


def test_condition_pair_keys_are_unordered_in_display_order():
    order = evaluate.condition_order(["night", "sunny", "fog"])
    assert order == ["sunny", "night", "fog"]
    assert evaluate.condition_pair("night", "sunny", order) == "sunny/night"
    assert evaluate.condition_pair("sunny", "night", order) == "sunny/night"


def test_evenly_spaced_subset():
    assert evaluate.evenly_spaced(5, None) == [0, 1, 2, 3, 4]
    assert evaluate.evenly_spaced(9, 3) == [0, 4, 8]
    assert evaluate.evenly_spaced(9, 0) == []


def test_cli_missing_data_folder(tmp_path, capsys):
    assert cli.main(["evaluate", "--data", str(tmp_path / "nowhere")]) == 2
    error = capsys.readouterr().err
    assert "nowhere/manifest.json" in error and "make-data" in error


def test_cli_missing_and_wrong_checkpoints(tmp_path, capsys):
    (tmp_path / "manifest.json").write_text("{}")
    assert cli.main(["evaluate", "--data", str(tmp_path), "--checkpoint", str(tmp_path / "ours.pt")]) == 2
    error = capsys.readouterr().err
    assert "ours.pt: no such checkpoint" in error and "python -m tcref train" in error
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    assert cli.main(["evaluate", "--data", str(tmp_path), "--checkpoint", str(tmp_path / "other.pt")]) == 2
    assert "not a tcref network checkpoint" in capsys.readouterr().err


def test_cli_rejects_negative_counts(tmp_path, capsys):
    assert cli.main(["evaluate", "--data", str(tmp_path), "--max-pairs", "-1"]) == 2
    assert "--max-pairs" in capsys.readouterr().err


class FakeData:
    """Stands in for ``tcref.data``: pairs and triplets of tcref.bench.analytic_scene."""

    conditions = ["sunny", "night", "snow"]

    def __init__(self):
        T = se3.exp(torch.tensor([[0.2, 0.0, 0.3, 0.0, 0.03, 0.0], [-0.1, 0.05, 0.2, 0.01, -0.02, 0.0],
                                  [0.0, 0.1, -0.3, 0.0, 0.0, 0.02]], dtype=torch.float64))
        identity = torch.eye(4, dtype=torch.float64)[None]
        one = bench.analytic_scene(1, 3, T_q_r=identity, seed=5)  # one query texture, seen from 3 references
        F_q, D, K = one["F_q"].expand(3, -1, -1, -1), one["D_r"].expand(3, -1, -1, -1), one["K"].expand(3, 3, 3)
        uv, valid = warp.warp_coords(D, K, K, T)
        self.scene = {"F_r": (warp.sample(F_q, uv) * valid).float(), "D_r": (D * valid).float(), "K": K.float(),
                      "F_q": F_q.float(), "T_q_r": T}
        labels = torch.full((96, 160), 11)
        labels[60:, 40:90] = 26  # a car
        labels[:, :8] = 24  # a thin person
        self.labels = labels

    def frame(self, i, side):
        s = self.scene
        T_w_c = torch.eye(4, dtype=torch.float64)
        T_w_c[0, 3] = i + (0.5 if side == "q" else 0.0)
        return {"rgb": s["F_r" if side == "r" else "F_q"][i], "depth": s["D_r"][i], "K": s["K"][i],
                "labels": self.labels, "T_w_c": T_w_c}

    def PairDataset(self, root, split="test"):
        fake = self

        class Pairs:
            def __len__(self):
                return 3

            def __getitem__(self, i):
                return {"r": fake.frame(i, "r"), "q": fake.frame(i, "q"), "T_q_r": fake.scene["T_q_r"][i].double(),
                        "condition_r": "sunny", "condition_q": fake.conditions[i],
                        "sequence_r": "r", "sequence_q": f"q{i}"}
        return Pairs()

    def TripletDataset(self, root, split):
        fake = self

        class Triplets:
            def __len__(self):
                return 2

            def __getitem__(self, i):  # r0, r1 both warps of the same query texture
                T_q_r0, T_q_r1 = fake.scene["T_q_r"][i].double(), fake.scene["T_q_r"][i + 1].double()
                return {"r0": fake.frame(i, "r"), "r1": fake.frame(i + 1, "r"), "q": fake.frame(i, "q"),
                        "T_r0_r1": se3.inv(T_q_r0) @ T_q_r1, "T_q_r0": T_q_r0, "T_q_r1": T_q_r1,
                        "condition_r": "sunny", "condition_q": "night", "sequence_r": "r", "sequence_q": f"q{i}"}
        return Triplets()


@pytest.fixture
def fake_data(tmp_path, monkeypatch):
    import sys
    import types

    fake = FakeData()
    module = types.ModuleType("tcref.data")
    module.PairDataset, module.TripletDataset = fake.PairDataset, fake.TripletDataset
    monkeypatch.setitem(sys.modules, "tcref.data", module)
    (tmp_path / "manifest.json").write_text("{}")
    return tmp_path


def save_checkpoint(path, loss):
    torch.manual_seed(0)
    net = FeatureSaliencyNet()
    torch.save({"kind": CHECKPOINT_KIND, "config": net.config, "model": net.state_dict(),
                "train": {"recipe": {"loss": loss}}}, path)
    return path


def test_benchmark_on_exact_pairs(fake_data):
    networks = evaluate.load_networks([save_checkpoint(fake_data / "a.pt", "vo")])
    results = evaluate.run_benchmark(fake_data, networks, batch_size=2, progress=False)
    assert list(results["methods"]) == ["identity", "orb_pnp", "sift_pnp", "intensity", "ours_vo"]
    assert results["pairs"] == 3 and results["triplets"] == 2
    intensity = results["methods"]["intensity"]
    assert intensity["success@0.1"] == 1.0 and intensity["median_t_m"] < 0.05  # exact pairs (up to the standardization)
    assert results["methods"]["identity"]["median_t_m"] > 0.2
    assert results["night"]["identity"]["n"] == 1
    assert list(results["by_condition"]) == ["sunny/sunny", "sunny/night", "sunny/snow"]
    rpe = results["relative_pose_error"]
    assert rpe["conditions"] == ["sunny", "night", "snow"]
    assert rpe["methods"]["intensity"]["matrix"][1][0] < 0.1  # query night, reference sunny
    assert rpe["methods"]["intensity"]["matrix"][0][0] is None
    # identity: the loop is the references' relative pose itself
    assert rpe["methods"]["identity"]["median_m"] > 0.1
    assert set(results["relative_saliency"]) == {"car", "person", "building"}
    assert results["relative_saliency_method"] == "ours_vo"
    assert results["relative_saliency_by_method"]["ours_vo"]["images"]["car"] == 6  # 3 r + 3 q frames


def test_cli_writes_results_and_plots(fake_data, capsys):
    checkpoints = [str(save_checkpoint(fake_data / "x.pt", "full")), str(save_checkpoint(fake_data / "y.pt", "vo"))]
    out = fake_data / "results"
    code = cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", *checkpoints, "--out", str(out),
                     "--methods", "identity,ours_vo,ours", "--max-pairs", "2", "--max-triplets", "1", "--quiet"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results["methods"]) == ["identity", "ours_vo", "ours"]
    assert results["methods"]["ours"]["n"] == 2 and results["relative_saliency_method"] == "ours"
    assert sorted(p.name for p in out.iterdir()) == ["cumulative_accuracy.png", "cumulative_accuracy_by_condition.png",
                                                     "relative_pose_error.png", "relative_saliency.png", "results.json"]
    assert "Ours (VO)" in capsys.readouterr().out
    assert cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", checkpoints[0], checkpoints[0]]) == 2
    assert "second checkpoint" in capsys.readouterr().err
    assert cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", "--methods", "ours"]) == 2
    assert "'ours' is neither" in capsys.readouterr().err


def test_benchmark_needs_test_pairs(fake_data):
    with pytest.raises(ValueError, match="no test pairs"):
        evaluate.run_benchmark(fake_data, {}, max_pairs=0, progress=False)
    with pytest.raises(ValueError, match="at least one method"):
        evaluate.run_benchmark(fake_data, {}, methods=[], progress=False)
