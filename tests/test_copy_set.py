"""The copy set: the paper's method as files a researcher copies into their own code, as they are.

``tcref.COPY_SET`` lists them (README.md, "Copying the method"). Copied alone into an empty folder,
they must import with ``tcref`` unimportable, load no numba, register a bundled pair exactly as
the package does (and within 1 mm of it from float16 and bfloat16 features), take the losses' poses by
name only, and carry the licence.
"""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import torch

import tcref
from tcref import align, data
from tcref.baselines import network_outputs
from tcref.metrics import pose_errors
from tcref.net import FeatureSaliencyNet
from test_align import DATA, needs_data

PACKAGE = Path(tcref.__file__).resolve().parent

# Run in the empty folder: ``import tcref`` is made to fail, so that any import of the package shows.
REGISTER = """
import sys
sys.modules["tcref"] = None
import torch
torch.set_num_threads(1)
from mine import align, losses
inputs = torch.load("inputs.pt")
T = align.align_pyramid(*inputs["args"])[-1]
F_r, S_r, D_r, K_r, F_q, S_q, K_q = inputs["args"]
half = {}  # the features and saliency in half precision, as torch.autocast on a GPU gives them
for dtype in (torch.float16, torch.bfloat16):
    F_r, S_r, F_q, S_q = ([x.to(dtype) for x in maps] for maps in inputs["args"][0:2] + inputs["args"][4:6])
    half[str(dtype)] = align.align_pyramid(F_r, S_r, D_r, K_r, F_q, S_q, K_q)[-1]
loss = losses.transform_consistency_loss(T_q_r0=T.double(), T_q_r1=T.double(), T_r0_r1=torch.eye(4).double()[None])
total = losses.total_loss(T_r0_r1=torch.eye(4).double()[None], iterates_q_r0=[T.double()], iterates_q_r1=[T.double()],
                          iterates_r1_r0=[torch.eye(4).double()[None]])["total"]
try:
    losses.total_loss(torch.eye(4)[None], [T], [T], [T])
    positional = "accepted"
except TypeError:
    positional = "refused"
torch.save({"T": T, "half": half, "loss": loss, "total": total, "positional": positional,
            "numba": "numba" in sys.modules}, "out.pt")
"""


def test_import_tcref_align_loads_no_numba():
    code = "import sys, tcref.align, tcref.losses; print('numba' in sys.modules, 'tcref.unrolled' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_the_copy_set_imports_only_torch_and_itself():
    for name in tcref.COPY_SET:
        for line in (PACKAGE / name).read_text().splitlines():
            if line.startswith(("import ", "from ")):
                module = line.split()[1]
                assert module in ("torch", "torch.nn.functional", "contextlib", "math", "functools", "importlib",
                                  "importlib.util") or module.startswith("."), f"{name}: {line}"


def test_each_copied_file_carries_the_licence_and_says_whose_the_other_modules_are():
    """A copy keeps the notice (README.md: "keeping the copyright notice"), and the modules a docstring names
    outside the copy set are said to be tcref's, not missing files of the copy."""
    licence = (Path(tcref.__file__).resolve().parents[1] / "LICENSE").read_text()
    copyright = next(line for line in licence.splitlines() if line.startswith("Copyright"))
    for name in tcref.COPY_SET:
        text = (PACKAGE / name).read_text()
        header = text[:text.index('"""')]
        assert header.startswith("# SPDX-License-Identifier: MIT\n# " + copyright), name
        outside = {m for m in re.findall(r"tcref\.(\w+)", text) if f"{m}.py" not in tcref.COPY_SET and m != "COPY_SET"}
        assert outside <= set(re.findall(r"tcref\.(\w+)", header)) and "are tcref's" in header, (name, outside)


@needs_data
def test_the_copied_files_register_a_bundled_pair_as_the_package_does(tmp_path):
    (tmp_path / "mine").mkdir()
    for name in tcref.COPY_SET:
        shutil.copy(PACKAGE / name, tmp_path / "mine" / name)
    pair = data.PairDataset(DATA)[2]  # a pair Ours relocalizes (where a diverged one ends depends on the float path)
    r, q = pair["r"], pair["q"]
    net = FeatureSaliencyNet.load(DATA / "models" / "ours.pt")
    with torch.no_grad():
        F_r, S_r, F_q, S_q = network_outputs(net, r["rgb"][None], q["rgb"][None])
    args = (F_r, S_r, r["depth"][None], r["K"][None].float(), F_q, S_q, q["K"][None].float())
    torch.save({"args": args}, tmp_path / "inputs.pt")
    environment = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the same float settings
    subprocess.run([sys.executable, "-c", REGISTER], cwd=tmp_path, check=True, capture_output=True, env=environment)
    out = torch.load(tmp_path / "out.pt")
    assert not out["numba"]
    T = align.align_pyramid(*args, backend="reference")[-1]
    assert torch.allclose(out["T"], T, atol=1e-5) and pose_errors(T, pair["T_q_r"][None])[0].item() < 0.05
    for dtype, T_half in out["half"].items():  # registered in float32: within 1 mm of the float32 features' pose
        assert T_half.dtype == torch.float32 and pose_errors(T_half.double(), T.double())[0].item() < 1e-3, dtype
    assert out["loss"].item() < 1e-9 and out["total"].item() < 1e-9 and out["positional"] == "refused"
