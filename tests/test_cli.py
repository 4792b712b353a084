"""python -m tcref: a file or folder argument that cannot serve ends in one line naming it
and what was expected, exit status 2, before any work; evaluate and demo print their float
settings."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tcref import __main__ as cli
from tcref import bench, demo, evaluate
from test_files import BUNDLED, NOT_CHECKPOINTS, not_a_checkpoint

DATA = str(BUNDLED.parents[1])


def one_line_error(capsys, *names):
    """The error printed to stderr: one line, mentioning every one of ``names``."""
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("python -m tcref "), error
    for name in names:
        assert str(name) in error, (name, error)
    return error


@pytest.mark.parametrize("kind", NOT_CHECKPOINTS)
def test_a_file_that_is_not_a_checkpoint(tmp_path, capsys, monkeypatch, kind):
    path = not_a_checkpoint(tmp_path, kind)
    assert cli.main(["evaluate", "--data", DATA, "--checkpoint", str(path), "--out", str(tmp_path / "out")]) == 2
    one_line_error(capsys, path, "expected")
    assert cli.main(["train", "--data", DATA, "--out", str(tmp_path / "new.pt"), "--init", str(path)]) == 2
    one_line_error(capsys, path, "expected")
    if kind != "folder":  # (a folder as --out is a test below)
        assert cli.main(["train", "--data", DATA, "--out", str(path), "--resume"]) == 2
        one_line_error(capsys, path, "expected")
    bundled = tmp_path / "bundled"  # the demo's data, with every bundled checkpoint replaced
    (bundled / "models").mkdir(parents=True)
    (bundled / "manifest.json").write_text("{}")
    for name in {p.name for p in BUNDLED.parent.glob("*.pt")} | {"warmstart.pt"}:  # (the warm start's, to come)
        not_a_checkpoint(bundled / "models", kind, name)
    monkeypatch.setattr(demo, "bundled_root", lambda: bundled)
    assert cli.main(["demo", "--out", str(tmp_path / "demo_out")]) == 2
    one_line_error(capsys, bundled / "models", "expected")


def test_resume_with_nothing_to_resume_says_how_to_start(tmp_path, capsys):
    out = tmp_path / "new.pt"
    assert cli.main(["train", "--data", DATA, "--out", str(out), "--resume"]) == 2
    error = one_line_error(capsys, out, "nothing to resume", "without --resume")
    assert "Errno" not in error


def test_file_and_folder_arguments_of_every_command(tmp_path, capsys):
    afile, folder = tmp_path / "afile", tmp_path / "folder"
    afile.write_text("x")
    folder.mkdir()
    cases = [  # argv, what the message must name
        (["evaluate", "--data", str(afile)], ["--data", afile, "folder"]),
        (["evaluate", "--data", DATA, "--out", str(afile), "--checkpoint"], ["--out", afile, "folder"]),
        (["demo", "--out", str(afile)], ["--out", afile, "folder"]),
        (["train", "--data", str(afile), "--out", str(tmp_path / "n.pt")], [afile, "folder"]),
        (["train", "--data", DATA, "--out", str(folder)], ["--out", folder, "file name"]),
        (["train", "--data", DATA, "--out", str(afile / "n.pt")], ["--out", afile, "is a file"]),
        (["train", "--data", DATA, "--out", str(tmp_path / "n.pt"), "--log", str(folder)], ["--log", folder]),
        (["bench", "--out", str(folder)], ["--out", folder, "file name"]),
        (["make-data", "--out", str(afile)], ["--out", afile, "folder"]),
        (["make-data", "--out", str(afile / "town")], ["--out", afile, "is a file"]),
    ]
    unwritable = Path("/proc/1")  # a folder no one may create files in, root included
    if unwritable.is_dir() and not os.access(unwritable, os.W_OK):
        cases += [(["bench", "--out", str(unwritable / "bench.json")], ["--out", unwritable, "not writable"]),
                  (["train", "--data", DATA, "--out", str(unwritable / "n.pt")], ["--out", unwritable, "not writable"])]
    for argv, names in cases:
        assert cli.main(argv) == 2, argv  # at once: before any measurement or training step
        one_line_error(capsys, *names)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "folder"] and not any(folder.iterdir())


def test_evaluate_prints_its_float_settings(tmp_path, capsys):
    argv = ["evaluate", "--data", DATA, "--checkpoint", "--methods", "identity", "--max-pairs", "2",
            "--max-triplets", "0", "--out", str(tmp_path), "--quiet"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("float settings: torch ") and "ATEN_CPU_CAPABILITY=" in printed
    assert json.loads((tmp_path / "results.json").read_text())["pairs"] == 2


def test_demo_prints_its_float_settings_before_the_work(tmp_path, capsys, monkeypatch):
    def stop(*args, **kwargs):
        raise ValueError("stopped before the benchmark")

    monkeypatch.setattr(evaluate, "load_networks", lambda paths: {})  # (loading is tested above)
    monkeypatch.setattr(evaluate, "run_benchmark", stop)
    assert cli.main(["demo", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    printed = capsys.readouterr()
    lines = printed.out.splitlines()  # what the demo does, then the float settings, before any work
    assert lines[0].startswith("tcref demo: ") and lines[2].startswith("float settings: torch ") and "1 thread," in lines[2]
    assert "stopped before the benchmark" in printed.err


def test_bench_finds_the_bundled_data_from_any_folder_and_checks_its_inputs_first(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    seen = []
    monkeypatch.setattr(bench, "measure_training", lambda args: seen.append(args.data) or [])
    assert cli.main(["bench", "--only", "training", "--out", "b.json"]) == 0
    assert (seen[0] / "manifest.json").is_file() and json.loads((tmp_path / "b.json").read_text())["training"] == []
    capsys.readouterr()
    for argv, names in [(["--data", "nowhere"], ["--data", "nowhere", "manifest.json"]),
                        (["--out", "/proc/forbidden.json"], ["--out", "/proc/forbidden.json", "not writable"])]:
        assert cli.main(["bench", "--only", "training", *argv]) == 2, argv
        one_line_error(capsys, *names)
    assert len(seen) == 1  # refused before measuring


def test_help_states_defaults_and_imports_no_torch():
    """``<command> --help`` answers without importing torch (which takes seconds), and bench's help
    gives its defaults and how long it runs."""
    for command in ("train", "evaluate", "bench", "demo", "make-data"):
        probe = (f"import sys\nfrom tcref import __main__\ntry:\n    __main__.main([{command!r}, '--help'])\n"
                 f"except SystemExit:\n    pass\nprint('torch' in sys.modules, file=sys.stderr)")
        result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
        assert result.stderr.strip() == "False", (command, result.stderr)
        if command == "bench":
            text = " ".join(result.stdout.split())
            assert "(default: bench.json)" in text and "(default: 15)" in text and "minutes" in text


def test_the_evaluate_command_line_names_the_benchmark_s_methods_and_schedule():
    from tcref import baselines, evaluate_cli

    assert evaluate_cli.METHODS == tuple(baselines.NAMES) and evaluate_cli.ITERATIONS == baselines.ITERATIONS
