"""The result tables of README.md and of the model card (data_small/models/README.md) are the bundled JSONs' numbers.

Each cell is compared with the file it names, so a number that drifts from its file, or a file that changes
under its number, fails. The JSONs hold rates to 4 decimals, so a percentage printed to one decimal may differ
from 100 times the stored value by at most 0.05 (30/71 is stored 0.4225 and printed 42.3%).
"""

import json
import re
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "data_small" / "models"
PAPER, EIGHT_TIMES = [16, 12, 8, 4], [128, 96, 64, 32]
LABELS = {"Identity": "identity", "ORB + PnP": "orb_pnp", "SIFT + PnP": "sift_pnp", "Raw intensity": "intensity",
          "Hand-made": "handcrafted", "Warm start": "warmstart", "Ours (VO)": "ours_vo", "Ours": "ours",
          "Ours + fallback": "ours+fallback", "SIFT + Ours": "sift_ours"}  # a row's label (to a comma or " (") -> method


@cache
def results(name):
    """A bundled evaluation, ``data_small/models/<name>``."""
    return json.loads((MODELS / name).read_text())


def table(text, header):
    """The rows (lists of cell strings) of the markdown table whose header row starts with ``header``."""
    lines = text[text.index(header):].splitlines()
    rows = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    assert rows, f"no rows under {header!r}"
    return rows


def method(label):
    """The method of a row label such as ``**Ours**, transform consistency``."""
    name = re.split(r",| \(not| \(the|, ", label.replace("**", ""))[0].strip()
    return LABELS[name]


def percents(cell):
    """The percentages in a cell, in order."""
    return [float(x) for x in re.findall(r"([\d.]+)%", cell)]


def check_rate(printed, stored, where):
    assert abs(printed - 100 * stored) <= 0.05 + 1e-9, f"{where}: printed {printed}%, the file has {100 * stored:.2f}%"


def test_the_front_page_table_at_160x96_is_the_bundled_results():
    text = (ROOT / "README.md").read_text()
    rows = table(text, "| 160×96, within 0.25 m |")
    test, validation = results("results/results.json"), results("validation/results.json")
    assert test["iterations"] == PAPER and validation["iterations"] == PAPER
    assert [method(row[0]) for row in rows] == ["identity", "sift_pnp", "ours_vo", "ours", "sift_ours"]
    for label, test_cell, night_cell, validation_cell, auc_cell in rows:
        m = method(label)
        check_rate(percents(test_cell)[0], test["methods"][m]["success@0.25"], f"{m}, test")
        check_rate(percents(night_cell)[0], test["night"][m]["success@0.25"], f"{m}, test night")
        check_rate(percents(validation_cell)[0], validation["methods"][m]["success@0.25"], f"{m}, validation")
        assert abs(float(auc_cell) - test["methods"][m]["auc@1m"]) <= 0.0005 + 1e-9, f"{m}: AUC {auc_cell}"
    assert "test, night (68)" in text and test["night"]["ours"]["n"] == 68
    lead = float(re.search(r"Ours leads SIFT \+ PnP by ([\d.]+) points", text).group(1))
    assert abs(lead - 100 * (test["methods"]["ours"]["success@0.25"] - test["methods"]["sift_pnp"]["success@0.25"])) <= 0.1


def test_the_findings_table_at_160x96_is_the_bundled_results():
    rows = table((MODELS / "FINDINGS.md").read_text(), "| method | validation | validation, night | test pairs |")
    assert [method(row[0]) for row in rows] == list(LABELS.values())
    files = (("validation/results.json", "methods"), ("validation/results.json", "night"),
             ("results/results.json", "methods"), ("results/results.json", "night"))
    for label, *cells in rows:
        m = method(label)
        for cell, (name, part) in zip(cells, files):
            rate, auc = re.fullmatch(r"\**([\d.]+)%\** \(([\d.]+)\)", cell).groups()
            check_rate(float(rate), results(name)[part][m]["success@0.25"], f"{m}, {name} {part}")
            assert abs(float(auc) - results(name)[part][m]["auc@1m"]) <= 0.0005 + 1e-9, f"{m}, {name} {part}: AUC {auc}"


# (method, the network cell, the iterations cell) -> the file of the front page's 320×192 row
FRONT_320 = {("sift_pnp", "", ""): "scale2/results/results.json",
             ("ours", "ours_320x192_long.pt", "16/12/8/4, the paper's"): "scale2/results/paper_iterations.json",
             ("ours", "ours_320x192_long.pt", "8×"): "scale2/results/results.json",
             ("sift_ours", "ours_320x192_long.pt", "8×"): "scale2/results/results.json",
             ("ours", "ours_320x192.pt", "8×"): "scale2/results/ours_and_ours_vo_320x192.json",
             ("ours_vo", "", "8×"): "scale2/results/ours_and_ours_vo_320x192.json"}


def test_the_front_page_table_at_320x192_names_the_file_of_each_number():
    rows = table((ROOT / "README.md").read_text(), "| 320×192, test pairs, within 0.25 m |")
    seen = set()
    for label, network, iterations, cell in rows:
        key = (method(label), network.strip("`"), iterations)
        run = results(FRONT_320[key])
        assert run["data"] == "town0_x2" and run["pairs"] == 240, key
        if iterations:
            assert run["iterations"] == (EIGHT_TIMES if iterations == "8×" else PAPER), key
        check_rate(percents(cell)[0], run["methods"][key[0]]["success@0.25"], str(key))
        seen.add(key)
    assert seen == set(FRONT_320)


# the model card's rows: network -> ((validation file, test file) with the paper's counts, the same with 8×)
CARD = {"warmstart.pt": (("validation/results.json", "results/results.json"), None),
        "ours.pt": (("validation/results.json", "results/results.json"), None),
        "ours_vo.pt": (("validation/results.json", "results/results.json"), None),
        "scale2/ours_320x192.pt": (("scale2/validation/ours_320x192.json", "scale2/results/ours_320x192.json"),
                                   ("scale2/validation/ours_and_ours_vo_320x192.json",
                                    "scale2/results/ours_and_ours_vo_320x192.json")),
        "scale2/ours_320x192_long.pt": (("scale2/validation/x2_long_part2.json", "scale2/results/paper_iterations.json"),
                                        ("scale2/validation/results.json", "scale2/results/results.json"))}
CARD_METHOD = {"warmstart.pt": "warmstart", "ours_vo.pt": "ours_vo"}  # the others: ours


def test_the_model_cards_table_is_the_bundled_results():
    rows = table((MODELS / "README.md").read_text(), "| file | what | size | remake |")
    assert [row[0].strip("`") for row in rows] == list(CARD)
    for file, _, size, remake, validation_cell, test_cell in rows:
        network = file.strip("`")
        assert (MODELS / network).is_file(), network
        m = CARD_METHOD.get(network, "ours")
        if "--recipe" in remake:
            assert f"--recipe data_small/models/{network}" in remake
        for cell, town in ((validation_cell, 0), (test_cell, 1)):
            printed = percents(cell)
            schedules = [files for files in CARD[network] if files]
            assert len(printed) == 2 * len(schedules), (network, cell)
            for (identity, ceiling), files, iterations in zip(zip(printed[::2], printed[1::2]), schedules,
                                                              (PAPER, EIGHT_TIMES)):
                run = results(files[town])
                assert run["iterations"] == iterations and run["pairs"] == 240, files[town]
                as_run = ",".join(map(str, iterations))
                check_rate(identity, run["methods"][m]["success@0.25"], f"{network} in {files[town]}")
                check_rate(ceiling, run["ceiling"][m][as_run], f"{network}'s ceiling in {files[town]}")
        assert size == ("320×192" if network.startswith("scale2/") else "160×96")


def test_every_bundled_file_is_in_the_findings_index():
    text = (MODELS / "FINDINGS.md").read_text()
    index = text[text.index("## Index of the bundled files"):]
    named = set(re.findall(r"`([^` ]+)`", index))
    files = [p for p in MODELS.rglob("*") if p.is_file() and "__pycache__" not in p.parts
             and p.name not in ("README.md", "FINDINGS.md")]
    missing = [str(p.relative_to(MODELS)) for p in files
               if str(p.relative_to(MODELS)) not in index and p.name not in named]  # a path in a command, or a name
    assert not missing, f"bundled but not in FINDINGS.md's index: {missing}"


@pytest.mark.parametrize("document", ["README.md", "data_small/models/README.md", "data_small/models/FINDINGS.md"])
def test_no_tracker_numbers(document):
    assert not re.search(r"(?<![\w&])#\d+\b", (ROOT / document).read_text()), document


def test_the_front_page_real_image_and_cascade_numbers_are_the_bundled_results():
    text = " ".join((ROOT / "README.md").read_text().split())
    real, two = results("real/results.json")["by_variant"]["as shot"], results("real/two_networks.json")["by_variant"]["as shot"]
    sentence = text[text.index("**On real images**"):text.index("(FINDINGS)")]
    numbers = re.search(r"registers (\d+) within 19.3 mm \(median ([\d.]+) mm\), SIFT \+ PnP (\d+) \(([\d.]+) mm\), "
                        r"the bundled 160×96 Ours (\d+) through the cascade and (\d+) in one stage", sentence).groups()
    assert int(numbers[0]) == two["sift_ours+cascade"]["within"]
    assert float(numbers[1]) == round(two["sift_ours+cascade"]["median_mm"], 1)
    assert int(numbers[2]) == real["sift_pnp"]["within"] and float(numbers[3]) == round(real["sift_pnp"]["median_mm"], 1)
    assert (int(numbers[4]), int(numbers[5])) == (real["ours+cascade"]["within"], real["ours"]["within"])
    one, cascade, pnp = (float(x) for x in re.search(r"from ([\d.]+)% to ([\d.]+)%, below SIFT \+ PnP's ([\d.]+)%",
                                                     sentence).groups())
    check_rate(one, results("scale4/validation/results.json")["methods"]["ours"]["success@0.25"], "ours, 640x384")
    cascaded = results("scale4/validation/cascade_two_networks.json")
    check_rate(cascade, cascaded["methods"]["ours"]["success@0.25"], "ours, the cascade at 640x384")
    assert cascaded["cascade"] is True
    check_rate(pnp, results("scale4/validation/cascade_160x96.json")["methods"]["sift_pnp"]["success@0.25"], "sift_pnp")
