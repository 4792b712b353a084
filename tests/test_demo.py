"""python -m tcref demo: a smoke test on a few bundled pairs, and its errors."""

import json

from tcref import __main__ as cli
from tcref import files


def test_demo_on_a_few_bundled_pairs(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--max-pairs", "3", "--max-triplets", "1", "--quiet"]) == 0
    printed = capsys.readouterr().out
    for label in ("Identity", "ORB + PnP", "SIFT + PnP", "Raw intensity", "Hand-made", "Warm start", "Ours (VO)", "Ours",
                  "SIFT + Ours"):
        assert label in printed
    results = json.loads((out / "results.json").read_text())
    assert results["pairs"] == 3 and results["triplets"] == 1
    assert list(results["methods"]) == ["identity", "orb_pnp", "sift_pnp", "intensity", "handcrafted", "warmstart",
                                        "ours_vo", "ours", "sift_ours"]
    assert (out / "cumulative_accuracy.png").stat().st_size > 10_000
    assert "started at the true pose" in printed and "truth 0,0,8,4" in printed
    assert list(results["ceiling"]) == ["intensity", "handcrafted", "warmstart", "ours_vo", "ours"]


def test_demo_names_the_missing_checkpoint(tmp_path, monkeypatch, capsys):
    (tmp_path / "manifest.json").write_text("{}")
    monkeypatch.setattr(files, "bundled_root", lambda: tmp_path)
    assert cli.main(["demo", "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert "models/warmstart.pt: no such checkpoint" in error and "python -m tcref train --loss warmstart" in error


def test_demo_without_the_bundled_data(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(files, "bundled_root", lambda: tmp_path / "data_small")
    assert cli.main(["demo"]) == 2
    assert "the bundled dataset is missing" in capsys.readouterr().err
