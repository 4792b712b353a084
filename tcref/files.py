"""Reading and writing tcref's files: nothing written is ever half a file, and a file or
folder a user names that cannot serve ends in a ``ValueError`` naming it.

Every file tcref writes — checkpoints, results, benchmarks — goes to a temporary file
beside its destination, which is then renamed over it (``os.replace`` is atomic on one
file system). :func:`check_output` runs before a command starts its work, so that a
wrong ``--out`` fails at once, not after the work; :func:`read_checkpoint` is the one
place that opens a checkpoint; :func:`bundled_root` finds the bundled dataset from any folder, and
:func:`dataset_folder` checks a dataset argument.
"""

import json
import os
import tempfile
import zipfile
from pathlib import Path


def write_atomically(path, write):
    """Call ``write(tmp_path)``, then rename ``tmp_path`` over ``path``; returns ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)
    return path


def write_json(path, obj, indent=1):
    """``obj`` as indented JSON at ``path``, atomically; returns ``path``."""
    return write_atomically(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=indent) + "\n"))


def check_output(path, option, folder=False):
    """Check, before any work, that ``path`` can be written as a file (or made as a folder).

    Raises:
        ValueError: naming ``option`` and ``path``, when ``path`` is a folder where a file is
        expected (a file where a folder is expected), a parent of it is a file, or the folder it
        would be written in (itself, for an existing folder) cannot be written.
    """
    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        expected = "a folder" if folder else "a file name"
        raise ValueError(f"{option} {path}: is a {'file' if folder else 'folder'}; expected {expected}")
    parent = path if folder and path.is_dir() else path.parent  # an existing folder must take files itself
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option} {path}: {parent} is a file, so nothing can be written below it")
    try:  # os.access says yes to root everywhere, /proc included: create a file there
        tempfile.TemporaryFile(dir=parent).close()
    except OSError:
        raise ValueError(f"{option} {path}: the folder {parent} is not writable here") from None


BESIDE = Path(__file__).resolve().parent.parent / "data_small"  # the bundled dataset of a source checkout


def bundled_root():
    """``data_small/`` in the working directory if it has one, else the one beside the package
    (which may not exist: :func:`dataset_folder` checks its ``manifest.json``)."""
    here = Path("data_small")
    if (here / "manifest.json").is_file():
        return here
    return BESIDE if (BESIDE / "manifest.json").is_file() else here


def dataset_folder(path=None, option="--data"):
    """The dataset folder ``path``, or the bundled one (:func:`bundled_root`) for ``None``, checked to hold
    ``manifest.json``: the one check of a dataset argument, from any working directory.

    Raises:
        ValueError: ``path`` is a file.
        FileNotFoundError: naming ``option`` and ``path``: no such folder, or one without ``manifest.json``
        (the message points at the bundled dataset; it never suggests rendering into a folder that is not one);
        for ``None``, that the bundled dataset is missing.
    """
    bundled = bundled_root()
    if path is None:
        if not (bundled / "manifest.json").is_file():
            raise FileNotFoundError(f"the bundled dataset is missing: no data_small/manifest.json in this folder "
                                    f"nor in {BESIDE}; render it with python -m tcref make-data --out {BESIDE}")
        return bundled
    path = Path(path)
    expected = "expected a dataset folder (manifest.json inside)" + (
        f", such as the bundled {bundled}" if (bundled / "manifest.json").is_file() else "")
    if path.is_file():
        raise ValueError(f"{option} {path}: is a file; {expected}")
    if not path.is_dir():
        raise FileNotFoundError(f"{option} {path}: no such folder; {expected}")
    if not (path / "manifest.json").is_file():
        raise FileNotFoundError(f"{option} {path}: no manifest.json in that folder, so it is not a tcref dataset; "
                                f"{expected}")
    return path


TRAIN_CHECKPOINT = "a checkpoint written by python -m tcref train"


def read_checkpoint(path, map_location="cpu", expected=TRAIN_CHECKPOINT):
    """The dict stored in a torch checkpoint (``torch.load``, weights only), by default one of
    ``python -m tcref train``; ``expected`` says what it should be, for the messages.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file, when it is a folder, not a torch checkpoint, truncated,
        holds something other than a dict, or holds objects that ``weights_only`` refuses
        (then with torch's reason).
    """
    import torch  # here: writing files needs no torch (make-data runs without it)

    path = Path(path)
    what, expected = expected, f"expected {expected} (complete, not truncated)"
    if path.is_dir():
        raise ValueError(f"{path}: is a folder; {expected}")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch.load raises UnpicklingError, RuntimeError, EOFError, ... by file
        reason = str(error).split("WeightsUnpickler error:")[-1].strip()  # torch's reason, its first sentence
        reason = reason.splitlines()[0].split(". ")[0] if reason else ""
        if "Unsupported global" in reason and zipfile.is_zipfile(path):  # complete, holds what it may not load
            raise ValueError(f"{path}: torch refuses to load it with weights_only=True ({reason}); "
                             f"expected {what}, which holds only tensors and plain values") from None
        reason = f"{type(error).__name__}: {reason}" if reason else type(error).__name__
        raise ValueError(f"{path}: not a readable torch checkpoint ({reason}); {expected}") from None
    if not isinstance(checkpoint, dict):
        raise ValueError(f"{path}: holds a {type(checkpoint).__name__}, not a dict; {expected}")
    return checkpoint


def read_rgb(path, option):
    """An image file a user names (``option`` says which, for the messages) as ``(H, W, 3)`` uint8 RGB: 8-bit, or
    16-bit scaled to 8 bits; gray is repeated into three channels, alpha dropped.

    Raises:
        FileNotFoundError: no such file. ValueError: naming it, when OpenCV cannot read it as an image.
    """
    import cv2
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{option} {path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim not in (2, 3):
        raise ValueError(f"{option} {path}: not an image OpenCV can read (expected an RGB PNG or JPEG)")
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    if image.dtype != np.uint8:
        raise ValueError(f"{option} {path}: {image.dtype} pixels; expected an 8- or 16-bit image")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(image, code)
