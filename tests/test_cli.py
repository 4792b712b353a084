"""python -m tcref: a file or folder argument that cannot serve ends in one line naming it
and what was expected, exit status 2, before any work; evaluate and demo print their float
settings."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tcref import __main__ as cli
from tcref import bench, evaluate, files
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
    monkeypatch.setattr(files, "bundled_root", lambda: bundled)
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
    for command in cli.COMMANDS:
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


REPOSITORY = Path(__file__).resolve().parents[1]


@pytest.fixture(params=["repository root", "another folder"])
def working_folder(request, tmp_path, monkeypatch):
    """Each command line test runs from the repository root and from a folder with no data_small/ (holding a
    folder ``tcref/`` without a dataset, as the repository root does)."""
    folder = REPOSITORY if request.param == "repository root" else tmp_path
    (folder / "tcref").mkdir(exist_ok=True)
    monkeypatch.chdir(folder)
    return folder


@pytest.mark.parametrize("argv, names", [
    (["demo", "--threads", "0"], ["--threads", "expected a count >= 1, got 0"]),
    (["demo", "--max-pairs", "-3"], ["--max-pairs", ">= 1, got -3"]),
    (["demo", "--max-pairs", "0"], ["--max-pairs", ">= 1, got 0"]),
    (["demo", "--max-triplets", "-1"], ["--max-triplets", ">= 0, got -1"]),
    (["evaluate", "--threads", "0"], ["--threads", ">= 1, got 0"]),
    (["evaluate", "--data", "nowhere"], ["--data nowhere: no such folder", "manifest.json", "the bundled"]),
    (["evaluate", "--data", "tcref"], ["--data tcref: no manifest.json", "not a tcref dataset", "the bundled"]),
    (["evaluate", "--methods", ""], ["--methods", "got ''", "ours,sift_ours"]),
    (["evaluate", "--methods", "ours,bogus"], ["--methods", "'bogus'", "warmstart,ours_vo,ours"]),
    (["train", "--out", "n.pt", "--threads", "0"], ["--threads", ">= 1, got 0"]),
    (["train", "--out", "n.pt", "--max-minutes", "-1"], ["--max-minutes", "got -1.0"]),
    (["train", "--out", "n.pt", "--force", "--resume"], ["--force and --resume", "one of them"]),
    (["train", "--out", "n.pt", "--data", "tcref"], ["--data tcref: no manifest.json"]),
    (["train", "--out", "n.pt", "--val-data", "nowhere"], ["--val-data nowhere: no such folder"]),
    (["bench", "--only", "training", "--repeats", "0"], ["--repeats", ">= 1, got 0"]),
])
def test_each_bad_option_gets_one_line_naming_it_from_any_folder(working_folder, capsys, argv, names):
    before = sorted(p.name for p in working_folder.iterdir())
    assert cli.main(argv) == 2, argv
    error = one_line_error(capsys, *names)
    assert "make-data --out tcref" not in error and "make-data --out nowhere" not in error  # never render into it
    assert sorted(p.name for p in working_folder.iterdir()) == before  # before any work: nothing written


def test_evaluate_finds_the_bundled_data_and_networks_from_any_folder(working_folder, tmp_path, capsys, monkeypatch):
    seen = {}

    def stop(root, networks, *args, **kwargs):
        seen.update(root=root, networks=networks)
        raise KeyboardInterrupt  # as Ctrl-C would, in the middle of the work

    monkeypatch.setattr(evaluate, "run_benchmark", stop)
    assert cli.main(["evaluate", "--out", str(tmp_path / "out"), "--quiet"]) == 130
    assert (seen["root"] / "manifest.json").is_file() and sorted(seen["networks"]) == ["ours", "ours_vo", "warmstart"]
    error = capsys.readouterr().err
    assert error == "python -m tcref evaluate: interrupted; " + cli.NOTHING_KEPT + "\n"


def test_train_starts_from_the_bundled_warm_start_unless_asked_for_random_weights(working_folder, capsys,
                                                                                  monkeypatch):
    from tcref import train

    runs = []
    monkeypatch.setattr(train, "train_run", lambda args, *rest: runs.append((args.init, len(rest[-1]))) or True)
    warm_start = files.bundled_root() / "models" / "warmstart.pt"
    for options, init in ((["--loss", "vo"], str(warm_start)), ([], str(warm_start)), (["--loss", "warmstart"], None),
                          (["--init", "random"], None)):
        assert cli.main(["train", "--out", "n.pt", *options]) == 0, options
        assert runs[-1] == (init, 1920), options  # from the bundled data's 1920 training triplets
    assert "warning: the full loss from random weights diverged" not in capsys.readouterr().err  # (train_run's)


def test_train_says_what_ctrl_c_kept_and_how_to_go_on(tmp_path, capsys, monkeypatch):
    from tcref import train

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "optimizer_step", interrupt)  # during the first step, after the first checkpoint
    out = tmp_path / "n.pt"
    assert cli.main(["train", "--data", DATA, "--out", str(out), "--loss", "vo", "--micro-batch", "16", "--quiet"]) == 130
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "Traceback" not in error
    assert f"interrupted; {out} holds the last checkpoint (written every 10 steps) and {tmp_path / 'n.csv'}" in error
    assert error.endswith("continue with the same command and --resume\n") and out.is_file()


def test_make_data_workers_leave_ctrl_c_to_the_parent():
    """Ctrl-C reaches every process of the terminal: the rendering workers ignore it, so that only the parent
    answers, with one line (``python -m tcref``), and removes its temporary folder."""
    import signal

    from tcref.synth import cli as make_data, writer

    launched_with = signal.signal(signal.SIGINT, signal.default_int_handler)  # as at a terminal (a background job
    try:                                                                     # starts with Ctrl-C ignored)
        pool = writer._pool(1)
        try:
            assert pool.apply(signal.getsignal, (signal.SIGINT,)) == signal.SIG_IGN
        finally:
            pool.terminate()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the parent's own, restored
    finally:
        signal.signal(signal.SIGINT, launched_with)
    assert "nothing was written to town" in make_data.interrupted(argparse.Namespace(out="town"))


def test_help_gives_every_default_and_the_bundled_step_count():
    from tcref import evaluate_cli, train_cli
    from tcref.data import TripletDataset

    parser = argparse.ArgumentParser()
    evaluate_cli.configure_parser(parser)
    text = " ".join(parser.format_help().split())
    assert "(default: every one that can run" in text and "data_small/models/warmstart.pt, ours.pt, ours_vo.pt" in text
    training = len(TripletDataset(files.dataset_folder(), "train"))
    assert train_cli.BUNDLED_STEPS == 2 * -(-training // 16)  # 2 epochs of 16 triplets a step
    parser = argparse.ArgumentParser()
    train_cli.configure_parser(parser)
    assert f"{train_cli.BUNDLED_STEPS} on the bundled data" in " ".join(parser.format_help().split())
