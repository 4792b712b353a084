"""Writing files so that nothing written is lost: a reader (or a crash) never sees half a file.

Every file tcref writes — checkpoints, results, benchmarks — goes to a temporary file
beside its destination, which is then renamed over it (``os.replace`` is atomic on one
file system).
"""

import json
import os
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
