"""The floating-point settings of this process, so that a printed number can be reproduced.

The last digits of a float32 result depend on the summation order (the number of torch
threads), on the vector instructions torch dispatches to (``ATEN_CPU_CAPABILITY``, read
when torch starts; oneDNN's ``ONEDNN_MAX_CPU_ISA``; MKL's ``MKL_CBWR``) and on the torch
version. A converged alignment does not notice; where a *failed* one ends does (see
notebook 04). ``python -m tcref evaluate`` and ``demo`` print :func:`describe` first.
"""

import os

import torch

ENVIRONMENT = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_CBWR")  # read once, when torch starts


def settings():
    """The settings as a dict: torch version, threads, the CPU capability in use, the environment."""
    return {"torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            **{name: os.environ.get(name, "unset") for name in ENVIRONMENT}}


def describe():
    """:func:`settings` on one line, e.g. ``float settings: torch 2.13.0, 1 thread, ...``."""
    s = settings()
    threads = f"{s['threads']} thread" + ("s" if s["threads"] != 1 else "")
    environment = ", ".join(f"{name}={s[name]}" for name in ENVIRONMENT)
    return f"float settings: torch {s['torch']}, {threads}, CPU capability {s['cpu_capability']} ({environment})"
