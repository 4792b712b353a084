# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
r"""The training losses of the paper: transform consistency, transform accuracy, their total.

A training triplet is two references :math:`r_0, r_1` with known relative pose
:math:`\hat T_{r_0,r_1}` (visual odometry; never ground truth of the query) and a
query :math:`q`. Three independent alignments (``tcref.align.align_pyramid``) give
the iterates :math:`T^k_{q,r_0}`, :math:`T^k_{q,r_1}` and :math:`T^k_{r_1,r_0}`,
:math:`k = 1 \dots K`, the last one :math:`T^*`. Pose conventions are those of
``tcref.se3`` (``T_ab`` maps frame-*b* points into frame *a*).

With :math:`\|\xi\|_1 = \sum_i |\xi_i|` of a twist :math:`\xi = (v, w)`:

.. math::
    L_c(T_{q,r_0}, T_{q,r_1}) = \big\| \log\big(\hat T_{r_0,r_1}\, T_{q,r_1}^{-1}\, T_{q,r_0}\big) \big\|_1
    \quad\text{(Eq. consistency-loss)}

.. math::
    L_a(T_{r_1,r_0}) = \big\| \log\big(\hat T_{r_0,r_1}\, T_{r_1,r_0}\big) \big\|_1
    \quad\text{(Eq. accuracy-loss)}

.. math::
    L = \sum_k L_c(T^*_{q,r_0}, T^k_{q,r_1}) + L_c(T^k_{q,r_0}, T^*_{q,r_1})
        + \lambda\, L_a(T^k_{r_1,r_0}) \quad\text{(Eq. final-loss)}

**Units.** The L1 norm adds the translation part (metres) and the rotation part
(radians) of the twist, with no weighting: exactly what the paper writes. For the
bundled data (baselines of metres, rotations of a few degrees) the translation part
dominates; we keep the paper's choice rather than invent a weight.

**T\* is a constant.** In Eq. (final-loss) the final estimate of one query alignment
is the "ground truth" of the other. By default it is detached, so the gradient of
each term flows only into the iterates being judged (the paper does not say; this
keeps a term from pulling its own target). ``detach_final=False`` lets it flow
into both.

**Arguments by name.** The losses take keyword arguments only, named after the paper's
symbols, in the paper's order: ``transform_consistency_loss(T_q_r0=..., T_q_r1=..., T_r0_r1=...)``
is :math:`L_c(T_{q,r_0}, T_{q,r_1})`, and ``total_loss(T_r0_r1=..., iterates_q_r0=..., iterates_q_r1=...,
iterates_r1_r0=...)`` names each list of iterates. Swapping the two estimates (or the two lists)
changes the loss, so a positional call, which could swap them silently, is a ``TypeError``.
"""

import torch

from . import se3
from .checks import check_tensor


def _l1_log(T):
    """:math:`\\|\\log T\\|_1`, ``(..., 4, 4) -> (...)``."""
    return se3.log(T).abs().sum(-1)


def _common_dtype(*poses):
    """The poses in their widest floating dtype (e.g. float64 VO poses with float32 estimates)."""
    dtype = poses[0].dtype
    for T in poses[1:]:
        dtype = torch.promote_types(dtype, T.dtype)
    return [T.to(dtype) for T in poses]


def transform_consistency_loss(*, T_q_r0, T_q_r1, T_r0_r1):
    r"""Transform consistency, :math:`\|\log(\hat T_{r_0,r_1} T_{q,r_1}^{-1} T_{q,r_0})\|_1` (Eq. consistency-loss).

    Zero when the two estimates of the query pose agree in the frame of :math:`r_0`.

    Args (keyword only):
        T_q_r0: ``(..., 4, 4)`` estimate from aligning the query with :math:`r_0`.
        T_q_r1: ``(..., 4, 4)`` estimate from aligning the query with :math:`r_1`.
        T_r0_r1: ``(..., 4, 4)`` known relative pose of the references.

    Returns:
        ``(...)`` metres + radians (see the module docstring), in the widest dtype of the inputs.
    """
    for name, T in (("T_r0_r1", T_r0_r1), ("T_q_r1", T_q_r1), ("T_q_r0", T_q_r0)):
        check_tensor(T, name, (4, 4))
    T_r0_r1, T_q_r1, T_q_r0 = _common_dtype(T_r0_r1, T_q_r1, T_q_r0)
    return _l1_log(T_r0_r1 @ se3.inv(T_q_r1) @ T_q_r0)


def transform_accuracy_loss(*, T_r1_r0, T_r0_r1):
    r"""Transform accuracy, :math:`\|\log(\hat T_{r_0,r_1} T_{r_1,r_0})\|_1` (Eq. accuracy-loss).

    Zero when aligning :math:`r_1` to :math:`r_0` recovers the known relative pose.

    Args (keyword only):
        T_r1_r0: ``(..., 4, 4)`` estimate from aligning :math:`r_1` (as query) with :math:`r_0`.
        T_r0_r1: ``(..., 4, 4)`` known relative pose of the references.

    Returns:
        ``(...)`` metres + radians, in the widest dtype of the inputs.
    """
    check_tensor(T_r0_r1, "T_r0_r1", (4, 4))
    check_tensor(T_r1_r0, "T_r1_r0", (4, 4))
    T_r0_r1, T_r1_r0 = _common_dtype(T_r0_r1, T_r1_r0)
    return _l1_log(T_r0_r1 @ T_r1_r0)


def total_loss(*, T_r0_r1, iterates_q_r0, iterates_q_r1, iterates_r1_r0, lam=1.0, detach_final=True):
    r"""Eq. (final-loss): consistency of every query iterate plus :math:`\lambda` times accuracy.

    Computed in float64 (the iterates are cast; gradients flow back in their dtype).
    Pass ``iterates_q_r0 = iterates_q_r1 = None`` for the accuracy term alone, the
    paper's "Ours (VO)".

    Args (keyword only):
        T_r0_r1: ``(B, 4, 4)`` known relative pose of the references.
        iterates_q_r0, iterates_q_r1: lists of ``(B, 4, 4)``, every iterate of the two
            query alignments (``tcref.align.align_pyramid``), the last one :math:`T^*`;
            or both ``None``.
        iterates_r1_r0: list of ``(B, 4, 4)``, every iterate of aligning :math:`r_1` with :math:`r_0`.
        lam: :math:`\lambda`, the weight of the accuracy term.
        detach_final: treat :math:`T^*` as a constant (the default; see the module docstring).

    Returns:
        dict of ``(B,)`` tensors: ``"total"``; the summed terms, each named after the alignment whose
        iterates it judges (and, with ``detach_final``, the only one it sends gradient to):
        ``"consistency_q_r1"`` (:math:`\sum_k L_c(T^*_{q,r_0}, T^k_{q,r_1})`), ``"consistency_q_r0"``
        (:math:`\sum_k L_c(T^k_{q,r_0}, T^*_{q,r_1})`), ``"accuracy"`` (:math:`\sum_k L_a`,
        without :math:`\lambda`); and the final iterates' ``"final_consistency"``
        (:math:`L_c(T^*_{q,r_0}, T^*_{q,r_1})`) and ``"final_accuracy"``.
        Without query iterates the consistency entries are absent.
    """
    if (iterates_q_r0 is None) != (iterates_q_r1 is None):
        raise ValueError("iterates_q_r0, iterates_q_r1: give both (full loss) or neither (VO loss)")
    if not iterates_r1_r0:
        raise ValueError("iterates_r1_r0: expected a non-empty list of (B, 4, 4) poses")
    T_r0_r1 = T_r0_r1.double()
    r1_r0 = torch.stack(iterates_r1_r0).double()  # (K, B, 4, 4)
    accuracy = transform_accuracy_loss(T_r1_r0=r1_r0, T_r0_r1=T_r0_r1)  # (K, B)
    out = {"accuracy": accuracy.sum(0), "final_accuracy": accuracy[-1].detach()}
    out["total"] = lam * out["accuracy"]
    if iterates_q_r0 is not None:
        q_r0 = torch.stack(iterates_q_r0).double()  # (K, B, 4, 4)
        q_r1 = torch.stack(iterates_q_r1).double()  # (K', B, 4, 4)
        final_q_r0 = q_r0[-1].detach() if detach_final else q_r0[-1]
        final_q_r1 = q_r1[-1].detach() if detach_final else q_r1[-1]
        out["consistency_q_r1"] = transform_consistency_loss(T_q_r0=final_q_r0, T_q_r1=q_r1, T_r0_r1=T_r0_r1).sum(0)
        out["consistency_q_r0"] = transform_consistency_loss(T_q_r0=q_r0, T_q_r1=final_q_r1, T_r0_r1=T_r0_r1).sum(0)
        out["final_consistency"] = transform_consistency_loss(T_q_r0=q_r0[-1], T_q_r1=q_r1[-1],
                                                              T_r0_r1=T_r0_r1).detach()
        out["total"] = out["total"] + out["consistency_q_r1"] + out["consistency_q_r0"]
    return out
