"""tcref.real_bench: the photometric variants, the pairs and the table of python -m tcref real-bench."""

import json
from pathlib import Path

import pytest
import torch

from tcref import __main__ as cli
from tcref import middlebury, real_bench
from test_cli import one_line_error

RESULTS = Path(__file__).resolve().parents[1] / "data_small" / "models" / "real" / "results.json"


def test_the_variants_change_the_light_only():
    q = torch.rand(1, 3, 40, 60, generator=torch.Generator().manual_seed(0))
    assert real_bench.vary(q, "as shot") is q
    dim, warm = real_bench.vary(q, "dim", seed=3), real_bench.vary(q, "warm light", seed=3)
    assert torch.equal(dim, real_bench.vary(q, "dim", seed=3)) and not torch.equal(dim, real_bench.vary(q, "dim", seed=4))
    assert dim.mean() < 0.5 * q.mean() and 0 <= dim.min() and dim.max() <= 1
    assert warm[:, 2].mean() < warm[:, 0].mean()  # less blue than red: a warm light
    assert dim.shape == q.shape


def test_a_run_counts_the_pairs_within_a_tenth_of_the_baseline():
    results = real_bench.run_real_benchmark(middlebury.skimage_motorcycle(), {}, rows=("identity",),
                                            variants=("as shot",), progress=None)
    assert results["pairs"] == 23 and results["threshold_m"] == pytest.approx(0.0193001)
    row = results["methods"]["identity"]
    assert row["within"] == 0 and row["n"] == 23 and row["median_mm"] == pytest.approx(193.0, abs=0.01)
    assert "Identity" in real_bench.format_table(results) and "0 / 23" in real_bench.format_table(results)


def test_the_bundled_results_are_a_run_of_every_row_and_variant():
    results = json.loads(RESULTS.read_text())
    assert list(results["methods"]) == list(real_bench.ROWS) and results["variants"] == list(real_bench.VARIANTS)
    assert len(results["per_pair"]) == 69 and results["methods"]["sift_ours+cascade"]["n"] == 69


def test_the_command_names_a_wrong_variant(tmp_path, capsys):
    assert cli.main(["real-bench", "--variants", "fog", "--out", str(tmp_path / "r.json")]) == 2
    one_line_error(capsys, "--variants", "dim")
