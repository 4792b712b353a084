"""The README's Python example, pasted into a plain ``python`` prompt from another folder, prints what the
README says it prints."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def test_the_readme_example_runs_pasted_into_a_plain_prompt_from_any_folder(tmp_path):
    # the python block that the sentence "It prints" follows (a block holds no ``` of its own)
    example, printed = re.search(r"```python\n((?:(?!```).)*)```\n\nIt prints\n\n```text\n(.*?)```",
                                 README.read_text(), re.S).groups()
    environment = {**os.environ, "PYTHONPATH": str(ROOT)}  # this checkout's tcref
    # python -i reads stdin as the interactive prompt does: a statement after an indented block without a
    # blank line between them is a SyntaxError there, as it is when a reader pastes it
    done = subprocess.run([sys.executable, "-i", "-q"], input=example, capture_output=True, text=True,
                          cwd=tmp_path, env=environment, timeout=600)
    assert "Error" not in done.stderr, done.stderr
    assert done.stdout == printed, (done.stdout, done.stderr)
