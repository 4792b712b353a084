"""tcref.evaluate: the benchmark on exact pairs, its outputs, and the command line's errors."""

import json
import os
import warnings
from pathlib import Path

import pytest
import torch

from tcref import __main__ as cli
from tcref import bench, evaluate, report, se3, warp
from tcref.net import CHECKPOINT_KIND, FeatureSaliencyNet


def test_evenly_spaced_subset():
    assert evaluate.evenly_spaced(5, None) == [0, 1, 2, 3, 4]
    assert evaluate.evenly_spaced(9, 3) == [0, 4, 8]
    assert evaluate.evenly_spaced(9, 0) == []


def test_pair_batches_collate_the_chosen_pairs_in_order():
    from tcref.data import PairDataset
    from tcref.files import bundled_root

    pairs = PairDataset(bundled_root(), "test")
    batches = list(evaluate.pair_batches(pairs, [3, 10, 200], batch_size=2))
    assert [ids for ids, *_ in batches] == [[3, 10], [200]]
    for ids, items, r, q, T_true in batches:
        assert r["rgb"].shape[0] == q["K"].shape[0] == len(items) == len(ids) and T_true.dtype == torch.float64
        for b, i in enumerate(ids):
            assert torch.equal(T_true[b], torch.as_tensor(pairs[i]["T_q_r"], dtype=torch.float64))
            assert torch.equal(r["rgb"][b], torch.as_tensor(pairs[i]["r"]["rgb"]))
            assert torch.equal(q["depth"][b], torch.as_tensor(pairs[i]["q"]["depth"]))
    assert sum(len(ids) for ids, *_ in evaluate.pair_batches(pairs, batch_size=100)) == len(pairs)  # default: all


def test_cli_missing_data_folder(tmp_path, capsys):
    assert cli.main(["evaluate", "--data", str(tmp_path / "nowhere")]) == 2
    error = capsys.readouterr().err
    assert "nowhere: no such folder" in error and "manifest.json" in error and "make-data" not in error


def test_cli_missing_and_wrong_checkpoints(tmp_path, capsys):
    (tmp_path / "manifest.json").write_text("{}")
    assert cli.main(["evaluate", "--data", str(tmp_path), "--checkpoint", str(tmp_path / "ours.pt")]) == 2
    error = capsys.readouterr().err
    assert "ours.pt: no such checkpoint" in error and "python -m tcref train" in error
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    assert cli.main(["evaluate", "--data", str(tmp_path), "--checkpoint", str(tmp_path / "other.pt")]) == 2
    assert "not a tcref network checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("option, count, least", [("--max-pairs", "0", 1), ("--max-pairs", "-1", 1),
                                                  ("--max-triplets", "-1", 0), ("--batch-size", "0", 1)])
def test_cli_rejects_counts_up_front(fake_data, capsys, option, count, least):
    assert cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", option, count]) == 2
    out, error = capsys.readouterr()
    expected = f"python -m tcref evaluate: error: {option}: expected a count >= {least}, got {count}"
    assert error.splitlines() == [expected]
    assert out == ""  # before any work


def test_cli_checks_out_before_any_work(fake_data, capsys):
    unwritable = Path("/proc/1")  # an existing folder no one may create files in, root included
    if not (unwritable.is_dir() and not os.access(unwritable, os.W_OK)):
        pytest.skip("no unwritable folder here")
    assert cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", "--out", str(unwritable)]) == 2
    out, error = capsys.readouterr()
    assert len(error.splitlines()) == 1 and "--out" in error and "not writable" in error and out == ""


class FakeData:
    """Stands in for ``tcref.data``: pairs and triplets of tcref.bench.analytic_scene; ``stopped``: the
    reference frames, three different images, all at one camera pose (a car standing still)."""

    conditions = ["sunny", "night", "snow"]

    def __init__(self, stopped=False):
        self.stopped = stopped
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
        T_w_c[0, 3] = 0.0 if self.stopped and side == "r" else i + (0.5 if side == "q" else 0.0)
        return {"rgb": s["F_r" if side == "r" else "F_q"][i], "depth": s["D_r"][i], "K": s["K"][i],
                "labels": self.labels, "T_w_c": T_w_c}

    def PairDataset(self, root, split="test"):
        fake = self

        class Pairs:
            pairs = [("r", i, f"q{i}", 0) for i in range(3)]  # the rows of the index file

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
            triplets = [("r", i, i + 1, f"q{i}", 0) for i in range(2)]

            def __len__(self):
                return 2

            def __getitem__(self, i):  # r0, r1 both warps of the same query texture
                T_q_r0, T_q_r1 = fake.scene["T_q_r"][i].double(), fake.scene["T_q_r"][i + 1].double()
                return {"r0": fake.frame(i, "r"), "r1": fake.frame(i + 1, "r"), "q": fake.frame(i, "q"),
                        "T_r0_r1": se3.inv(T_q_r0) @ T_q_r1, "T_q_r0": T_q_r0, "T_q_r1": T_q_r1,
                        "condition_r": "sunny", "condition_q": "night", "sequence_r": "r", "sequence_q": f"q{i}"}
        return Triplets()


@pytest.fixture(params=[False])
def fake_data(tmp_path, monkeypatch, request):
    import sys
    import types

    fake = FakeData(stopped=request.param)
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
    assert list(results["methods"]) == ["identity", "orb_pnp", "sift_pnp", "intensity", "handcrafted", "ours_vo"]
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
    # the ceiling: every direct method started at the truth, the pyramid as run and without its coarse levels
    assert list(results["ceiling"]) == ["intensity", "handcrafted", "ours_vo"]
    assert results["ceiling"]["intensity"] == {"16,12,8,4": 1.0, "0,12,8,4": 1.0, "0,0,8,4": 1.0}
    assert results["ceiling_night"]["intensity"]["0,0,8,4"] == 1.0
    # confidence: a score per pair for the direct and PnP methods; nothing to separate when all succeed
    assert set(results["confidence"]["intensity"]) == {"cost", "valid", "levels"}
    assert results["confidence"]["intensity"]["cost"]["separation"] is None
    assert results["confidence"]["intensity"]["cost"]["coverage"][-1] == [1.0, 1.0]
    assert set(results["confidence"]["sift_pnp"]) == {"inliers"} and results["confidence"]["identity"] == {}
    assert len(results["per_pair"]["scores"]["handcrafted"]["levels"]) == 3


@pytest.mark.parametrize("fake_data", [True], indirect=True)
def test_frames_at_one_pose_stay_distinct(fake_data):
    """Two reference frames at one pose are two frames: each triplet registers its r1, not r0's pose again."""
    results = evaluate.run_benchmark(fake_data, {}, methods=["intensity"], progress=False)
    loop_errors = results["per_triplet"]["relative_pose_error_m"]["intensity"]
    assert max(loop_errors) < 0.1  # exact pairs, up to the standardization (r0's pose again for r1: 0.33, 0.51 m)
    assert evaluate.frame_keys(("r", 3, 4, "q", 7)) == [("r", 3), ("r", 4), ("q", 7)]


def test_the_progress_bar_counts_pairs_and_triplets_apart(fake_data, capsys):
    results = evaluate.run_benchmark(fake_data, {}, methods=["identity"], max_pairs=2, max_triplets=1)
    bar = capsys.readouterr().err.strip().split("\r")[-1]
    assert bar.startswith("relocalizing 2 pairs, then 1 triplets") and "3/3" in bar, bar
    assert len(results["per_pair"]["t_m"]["identity"]) == 2


def test_fallback_answers_the_identity_below_the_threshold(fake_data, capsys):
    everything = {"intensity": ("cost", float("inf"))}  # no pair is confident enough: all answer the identity
    results = evaluate.run_benchmark(fake_data, {}, methods=["identity", "intensity"], max_triplets=0,
                                     progress=False, fallback=everything)
    assert results["per_pair"]["t_m"]["intensity+fallback"] == results["per_pair"]["t_m"]["identity"]
    assert results["failures"]["intensity+fallback"] == 3
    assert results["fallback"] == {"intensity+fallback": {"score": "cost", "threshold": float("inf")}}
    results = evaluate.run_benchmark(fake_data, {}, methods=["intensity"], max_triplets=0, progress=False,
                                     fallback={"intensity": ("levels", -float("inf"))})  # every pair accepted
    assert results["methods"]["intensity+fallback"] == results["methods"]["intensity"]
    assert "Raw intensity + fallback" in report.format_table(results)
    with pytest.raises(ValueError, match="fallback"):
        evaluate.run_benchmark(fake_data, {}, methods=["identity"], progress=False, fallback={"identity": ("cost", 0)})
    assert cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", "--fallback", "intensity:cost"]) == 2
    assert "METHOD:SCORE:THRESHOLD" in capsys.readouterr().err


def test_other_iteration_counts(fake_data, capsys):
    results = evaluate.run_benchmark(fake_data, {}, methods=["intensity"], max_triplets=0, progress=False,
                                     iterations=(0, 12, 8, 4))  # three levels
    assert results["iterations"] == [0, 12, 8, 4] and list(results["ceiling"]["intensity"]) == ["0,12,8,4", "0,0,8,4"]
    assert results["methods"]["intensity"]["success@0.1"] == 1.0  # exact pairs, from the identity
    for text in ("16,12,8", "0,0,0,0", "16,12,8,-4"):
        assert cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", "--iterations", text]) == 2
        assert "--iterations: expected 4 counts" in capsys.readouterr().err


def test_guarded_pyramid(fake_data, tmp_path):
    results = evaluate.run_benchmark(fake_data, {}, methods=["intensity"], max_triplets=0, progress=False, guard=True)
    assert results["guard"] is True and results["methods"]["intensity"]["success@0.1"] == 1.0  # exact pairs
    assert report.format_ceiling(results).startswith("within 0.25 m, started at (the pyramid guarded)")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. a legend without lines: every pair exact, no score separates
        assert cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", "--methods", "intensity", "--guard",
                         "--max-triplets", "0", "--quiet", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "results.json").read_text())["guard"] is True


def test_several_starts(fake_data):
    results = evaluate.run_benchmark(fake_data, {}, methods=["intensity"], max_triplets=0, progress=False,
                                     guard=True, multistart=True)
    assert results["starts"] == 9 and results["methods"]["intensity"]["success@0.1"] == 1.0  # exact pairs
    assert "9 starts" in report.format_ceiling(results).splitlines()[1]
    assert evaluate.run_benchmark(fake_data, {}, methods=["intensity"], max_triplets=0, progress=False)["starts"] == 1


def test_ceiling_schedules_leave_out_the_coarse_levels():
    assert evaluate.ceiling_schedules((16, 12, 8, 4)) == [(16, 12, 8, 4), (0, 12, 8, 4), (0, 0, 8, 4)]
    assert evaluate.ceiling_schedules((0, 12, 8, 4)) == [(0, 12, 8, 4), (0, 0, 8, 4)]
    assert evaluate.schedule_key((0, 12, 8, 4)) == "0,12,8,4"


def test_figure_panels_merge_same_condition_and_name_small_groups(fake_data):
    import matplotlib

    matplotlib.use("Agg")
    from tcref import viz

    results = evaluate.run_benchmark(fake_data, {}, methods=["identity"], progress=False)
    panels, left_out = viz.cumulative_groups(results, min_pairs=1)
    assert [title for title, _ in panels] == ["same condition (1)", "sunny – night (1)", "sunny – snow (1)"]
    assert [mask.tolist() for _, mask in panels] == [[True, False, False], [False, True, False], [False, False, True]]
    assert left_out == {}
    panels, left_out = viz.cumulative_groups(results, min_pairs=2)
    assert [title for title, _ in panels] == ["same condition (1)"] and left_out == {"sunny/night": 1, "sunny/snow": 1}
    figure = viz.figure_relative_pose_error(results, methods=("identity",))
    cells = [text.get_text() for text in figure.axes[0].texts]
    assert cells == [f"{results['relative_pose_error']['methods']['identity']['matrix'][1][0]:.2f}\n2"]  # 2 triplets
    viz.close(figure)


def test_cli_writes_results_and_plots(fake_data, capsys):
    checkpoints = [str(save_checkpoint(fake_data / "x.pt", "full")), str(save_checkpoint(fake_data / "y.pt", "vo"))]
    out = fake_data / "results"
    code = cli.main(["evaluate", "--data", str(fake_data), "--checkpoint", *checkpoints, "--out", str(out),
                     "--methods", "identity,ours_vo,ours", "--max-pairs", "2", "--max-triplets", "1", "--quiet"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results["methods"]) == ["identity", "ours_vo", "ours"]
    assert results["methods"]["ours"]["n"] == 2 and results["relative_saliency_method"] == "ours"
    assert sorted(p.name for p in out.iterdir()) == ["coverage.png", "cumulative_accuracy.png", "cumulative_accuracy_by_condition.png",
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
