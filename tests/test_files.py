"""tcref.files: atomic writes, the checks of output paths, and the one reader of checkpoints."""

import os
from pathlib import Path

import pytest
import torch

from tcref import files
from tcref.files import bundled_root, check_output, read_checkpoint, write_json
from tcref.net import FeatureSaliencyNet

BUNDLED = Path(__file__).resolve().parents[1] / "data_small" / "models" / "ours.pt"
NOT_CHECKPOINTS = ("text", "truncated", "empty", "folder", "tensor")


def not_a_checkpoint(tmp_path, kind, name=None):
    """A path that a user might pass where a checkpoint is expected, of one kind of wrong."""
    path = tmp_path / (name or f"{kind}.pt")
    if kind == "text":
        path.write_text("# tcref\n\nA readable, tested reference implementation.\n")
    elif kind == "truncated":  # a real checkpoint, cut short (an interrupted copy)
        path.write_bytes(BUNDLED.read_bytes()[:300_000])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "folder":
        path.mkdir()
    elif kind == "tensor":  # a valid torch file that is not a checkpoint dict
        torch.save(torch.zeros(3), path)
    return path


@pytest.mark.parametrize("kind", NOT_CHECKPOINTS)
def test_read_checkpoint_names_the_file_and_what_was_expected(tmp_path, kind):
    path = not_a_checkpoint(tmp_path, kind)
    with pytest.raises(ValueError) as error:
        read_checkpoint(path)
    message = str(error.value)
    assert message.startswith(str(path)) and "expected a checkpoint written by python -m tcref train" in message
    assert "\n" not in message


@pytest.mark.parametrize("kind", NOT_CHECKPOINTS)
def test_network_load_raises_value_error_naming_the_file(tmp_path, kind):
    path = not_a_checkpoint(tmp_path, kind)
    with pytest.raises(ValueError, match=str(path)):
        FeatureSaliencyNet.load(path)


class Pickled:  # an object that a weights-only load refuses
    pass


def test_read_checkpoint_keeps_torchs_reason_when_weights_only_refuses_a_complete_file(tmp_path):
    path = tmp_path / "pickled.pt"
    torch.save({"kind": "tcref.FeatureSaliencyNet", "extra": Pickled()}, path)
    with pytest.raises(ValueError) as error:
        read_checkpoint(path)
    message = str(error.value)
    assert "weights_only=True" in message and "Unsupported global" in message and "Pickled" in message
    assert "truncated" not in message and "\n" not in message and message.startswith(str(path))


def test_read_checkpoint_says_why_a_file_is_unreadable(tmp_path):
    message = str(pytest.raises(ValueError, read_checkpoint, not_a_checkpoint(tmp_path, "truncated")).value)
    assert "(RuntimeError: PytorchStreamReader failed reading zip archive" in message and "truncated" in message


def test_read_checkpoint_of_a_missing_file_and_of_a_real_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt: no such checkpoint file"):
        read_checkpoint(tmp_path / "missing.pt")
    assert read_checkpoint(BUNDLED)["kind"] == "tcref.FeatureSaliencyNet"


def test_check_output(tmp_path):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "folder").mkdir()
    check_output(tmp_path / "new" / "deeper" / "net.pt", "--out")  # parents are made later
    check_output(tmp_path / "folder", "--out", folder=True)
    with pytest.raises(ValueError, match="--out .*folder: is a folder; expected a file name"):
        check_output(tmp_path / "folder", "--out")
    with pytest.raises(ValueError, match="--out .*afile: is a file; expected a folder"):
        check_output(tmp_path / "afile", "--out", folder=True)
    with pytest.raises(ValueError, match="afile is a file, so nothing can be written below it"):
        check_output(tmp_path / "afile" / "sub" / "net.pt", "--out")
    unwritable = Path("/proc/1")  # a folder no one may create files in, root included
    if unwritable.is_dir() and not os.access(unwritable, os.W_OK):
        with pytest.raises(ValueError, match="--out /proc/1/new/bench.json: the folder /proc/1 is not writable"):
            check_output(unwritable / "new" / "bench.json", "--out")
    if Path("/proc").is_dir():  # os.access says root may write there; creating a file says no
        with pytest.raises(ValueError, match="--out /proc/forbidden.json: the folder /proc is not writable"):
            check_output("/proc/forbidden.json", "--out")


def test_bundled_root_is_found_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert bundled_root() == BUNDLED.parents[1] and (bundled_root() / "manifest.json").is_file()


def test_write_json_replaces_the_file_whole(tmp_path):
    path = write_json(tmp_path / "r.json", {"a": 1})
    write_json(path, {"b": 2})
    assert path.read_text() == '{\n "b": 2\n}\n' and [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_a_dataset_argument_is_checked_and_pointed_at_the_bundled_one(tmp_path, monkeypatch):
    from tcref.files import dataset_folder

    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "empty").mkdir()
    bundled = BUNDLED.parents[1]
    assert dataset_folder() == bundled and dataset_folder(bundled) == bundled
    for path, kind, message in (("afile", ValueError, "--data afile: is a file"),
                                ("nowhere", FileNotFoundError, "--data nowhere: no such folder"),
                                ("empty", FileNotFoundError, "--data empty: no manifest.json in that folder")):
        with pytest.raises(kind) as error:
            dataset_folder(path)
        assert str(error.value).startswith(message) and str(error.value).endswith(f"such as the bundled {bundled}")
    monkeypatch.setattr(files, "BESIDE", tmp_path / "data_small")  # a copy of the package without its data
    with pytest.raises(FileNotFoundError, match="the bundled dataset is missing: no data_small/manifest.json"):
        dataset_folder()
