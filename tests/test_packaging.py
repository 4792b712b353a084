"""pyproject.toml states ranges for exactly the distributions the package imports; environment.txt pins each."""

import ast
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DISTRIBUTIONS = {"torch": "torch", "numpy": "numpy", "cv2": "opencv-python-headless", "matplotlib": "matplotlib",
                 "tqdm": "tqdm", "numba": "numba"}  # module -> the distribution that provides it
OPTIONAL = {"skimage": ("real", "scikit-image")}  # module -> (extra, distribution): imported where it is used


def imported_modules():
    """The top-level modules that tcref's files import (any function's imports too), but the standard library's."""
    found = set()
    for path in (ROOT / "tcref").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and not node.level:
                found.add(node.module.split(".")[0])
    return found - set(sys.stdlib_module_names) - {"tcref"}


@pytest.mark.skipif(sys.version_info < (3, 11), reason="tomllib")
def test_the_package_states_ranges_for_what_it_imports_and_the_environment_pins_them():
    import tomllib

    assert imported_modules() == set(DISTRIBUTIONS) | set(OPTIONAL)
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    for extra, distribution in OPTIONAL.values():
        assert [re.split(r"[<>=!~ ]", r)[0] for r in project["optional-dependencies"][extra]] == [distribution]
    requirements = project["dependencies"]
    names = [re.split(r"[<>=!~ ]", r)[0] for r in requirements]
    assert sorted(names) == sorted(DISTRIBUTIONS.values())  # scipy and the tools of the tests are not among them
    assert all(">=" in r and "==" not in r for r in requirements), requirements  # ranges, not pins
    pins = dict(line.split("==") for line in (ROOT / "environment.txt").read_text().splitlines()
                if "==" in line and not line.startswith("#"))
    assert set(names) | {"scipy", "scikit-image", "pytest", "nbval"} <= set(pins)
