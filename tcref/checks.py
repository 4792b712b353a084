# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
"""Argument checks shared by the numerical modules.

Every public function of tcref validates the tensors a user hands it and raises a
``ValueError`` that names the argument and the expected shape, instead of failing
later inside a broadcast with a message about "tensor a" and "tensor b".
"""

import torch


def check_tensor(x, name, trailing_shape, *, floating=True):
    """Check that ``x`` is a tensor whose last dimensions are ``trailing_shape``.

    Args:
        x: the argument to check.
        name: its name, as the user wrote it (for the message).
        trailing_shape: tuple of ints or ``None`` (any size), e.g. ``(None, 3)``.
        floating: also require a floating-point dtype.

    Raises:
        ValueError: naming ``name``, the expected shape and what was given.
    """
    expected = "(..., " + ", ".join("N" if s is None else str(s) for s in trailing_shape) + ")"
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {expected}, got {type(x).__name__}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    n = len(trailing_shape)
    if x.dim() < n or any(s is not None and d != s for d, s in zip(x.shape[x.dim() - n:], trailing_shape)):
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(x.shape)}")


def check_image(x, name, channels=None):
    """Check a ``(B, C, H, W)`` floating-point image (``channels`` = C if given)."""
    if not isinstance(x, torch.Tensor) or x.dim() != 4:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name}: expected a (B, {channels or 'C'}, H, W) tensor, got {shape}")
    check_tensor(x, name, (channels, None, None))


def check_batch(name_a, a, name_b, b, dims=1):
    """Check that the leading ``dims`` dimensions of two tensors are equal."""
    if a.shape[:dims] != b.shape[:dims]:
        raise ValueError(f"{name_a} and {name_b}: batch shapes differ, "
                         f"{tuple(a.shape[:dims])} vs {tuple(b.shape[:dims])}")


def finite_batch(*tensors):
    """``(B,)`` bool: whether every value of each batch element of ``tensors`` (each ``(B, ...)``, one dtype) is finite."""
    if torch.isfinite(torch.stack([x.sum() for x in tensors])).all():  # the fast path (an overflow takes the other)
        return torch.ones(len(tensors[0]), dtype=torch.bool, device=tensors[0].device)
    return torch.stack([torch.isfinite(x).flatten(1).all(1) for x in tensors]).all(0)
