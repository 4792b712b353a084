"""The copy set: the paper's method as files a researcher copies into their own code, as they are.

``tcref.COPY_SET`` lists them (README.md, "Copying the method"). Copied alone into an empty folder,
they must import with ``tcref`` unimportable, load no numba, and register a bundled pair exactly as
the package does.
"""

import os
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
loss = losses.transform_consistency_loss(T_q_r0=T.double(), T_q_r1=T.double(), T_r0_r1=torch.eye(4).double()[None])
torch.save({"T": T, "loss": loss, "numba": "numba" in sys.modules}, "out.pt")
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
                assert module in ("torch", "torch.nn.functional", "math", "functools", "importlib",
                                  "importlib.util") or module.startswith("."), f"{name}: {line}"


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
    assert out["loss"].item() < 1e-9
