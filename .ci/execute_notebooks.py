"""Re-execute notebooks in place, each in a fresh kernel, so that their stored outputs
are those of the current code (nbval then compares against them in CI).

    python .ci/execute_notebooks.py                 # every notebooks/NN_*.ipynb, in order
    python .ci/execute_notebooks.py 03 04           # those whose names start with 03, 04

The environment pins the CPU code paths (as .ci/run does) so that stored floats match
on other machines.
"""

import os
import sys
import time
from pathlib import Path

for key, value in {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "COMPATIBLE",
                   "PYDEVD_DISABLE_FILE_VALIDATION": "1"}.items():
    os.environ.setdefault(key, value)

import nbformat  # noqa: E402
from nbclient import NotebookClient  # noqa: E402

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def execute(path):
    notebook = nbformat.read(path, as_version=4)
    client = NotebookClient(notebook, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    tmp = path.with_suffix(".ipynb.tmp")
    nbformat.write(notebook, tmp)
    os.replace(tmp, path)  # atomic: a failed run never leaves a half-written notebook


def main(prefixes):
    paths = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))
    if prefixes:
        paths = [p for p in paths if any(p.name.startswith(x) for x in prefixes)]
        if not paths:
            sys.exit(f"no notebook in {NOTEBOOKS} starts with {' or '.join(prefixes)}")
    for path in paths:
        start = time.perf_counter()
        execute(path)
        print(f"{path.name}: executed in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
