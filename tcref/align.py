# SPDX-License-Identifier: MIT
# Copyright (c) 2026 The tcref authors. Keep this notice, and tcref's LICENSE file, with any copy.
# One of tcref's copy set (tcref.COPY_SET): it imports only torch and the seven other files. The modules
# its docstrings name beyond those (tcref.guard, tcref.starts, tcref.unrolled, tcref.compiled, tests/) are tcref's.
r"""Inverse-compositional Gauss-Newton registration of feature maps: one level, the pyramid.

The registration of the paper (Eq. photometric-error) finds the pose of the query
camera relative to the reference,

.. math::
    T_{q,r} = \arg\min_{T} \sum_{u \in I_r} S_r(u)\, S_q(u')\,
              \big\lVert F_q(u') - F_r(u) \big\rVert_\gamma,
    \qquad u' = \pi_{K_q}\big(T\, \pi_{K_r}^{-1}(u, D_r(u))\big),

with features :math:`F` ``(B, C, H, W)``, saliency :math:`S` ``(B, 1, H, W)``, the
reference depth :math:`D_r` and the Huber norm of ``tcref.robust``. Conventions are
those of ``tcref.se3`` (``T_q_r`` maps reference-frame points to the query frame;
twists translation first), ``tcref.camera`` and ``tcref.warp``.

**Inverse compositional Gauss-Newton** (Baker & Matthews 2004; a simplified Lv et al.
2019). Write :math:`p_u = \pi_{K_r}^{-1}(u, D_r(u))` and :math:`r_u(T) = F_q(\pi_{K_q}(T p_u)) -
F_r(u)`. Instead of perturbing the query side, perturb the *reference* point,
:math:`p_u \to \exp(\delta)\, p_u`, and ask for the :math:`\delta` that makes the
reference look like the current warp of the query:

.. math::
    F_r\big(\pi_{K_r}(\exp(\delta)\, p_u)\big) \approx F_q\big(\pi_{K_q}(T p_u)\big).

Linearising the left side at :math:`\delta = 0`,
:math:`F_r(u) + J_u \delta` with
:math:`J_u = \nabla F_r(u)\, \partial\pi_{K_r}(\exp(\delta) p_u)/\partial\delta|_0`
(``(C, 6)``, ``tcref.warp.J_warp``), gives the weighted least-squares problem
:math:`\min_\delta \sum_u w_u \lVert J_u \delta - r_u \rVert^2`, whose solution is

.. math::
    \delta = H^{-1} g, \qquad H = \sum_u w_u J_u^\top J_u, \qquad g = \sum_u w_u J_u^\top r_u .

:math:`J_u` depends only on the reference, so it and the blocks :math:`J_u^\top J_u`
``(6, 6)`` are computed once per level; an iteration is one warp, one sample (features and
saliency together), the weights, :math:`H = \sum_u w_u J_u^\top J_u`, :math:`g = \sum_u w_u
J_u^\top r_u` and a 6×6 solve (:func:`reference_iterations`, the plain iteration).

**The update.** The relation found says that the point :math:`x = \exp(\delta) p_u` of
the reference looks like :math:`T p_u = T \exp(\delta)^{-1} x` in the query, for every
point :math:`x`, so the new estimate is

.. math::
    T_{q,r} \leftarrow T_{q,r} \exp(\delta)^{-1} = T_{q,r} \exp(-\delta).

(Sign check: if the query shows the reference's content shifted by :math:`-\Delta`
pixels, :math:`F_q(u) = F_r(u + \Delta)`, then at :math:`T = I`,
:math:`r_u \approx \nabla F_r(u)\,\Delta`, so :math:`\delta` moves reference pixels by
:math:`+\Delta`, and :math:`T \exp(-\delta)` sends pixel :math:`u` to :math:`u - \Delta`,
where its content is in the query. tcref's ``tests/test_align.py`` checks the sign and the
recovery of known poses.)

**Weights** :math:`w_u = S_r(u)\, S_q(u')\, w_\gamma(\lVert r_u\rVert)\, [u \text{ valid}]`,
with the IRLS weight of ``tcref.robust.huber`` recomputed every iteration and validity as
in ``tcref.warp`` (positive depth, in front of the query camera, inside the query).

**Image gradients** of :math:`F_r` by central differences (one-sided at the border,
``torch.gradient``): the mean of the two one-sided slopes of the bilinear image at the pixel
centre, where :math:`J_u` is taken, with no half-pixel shift (a Sobel stencil would be the
gradient of a blurred image the iteration never reads).

**Deviations from the paper's pure Gauss-Newton** (``tcref.solver``, which derives them): the solve
damps :math:`H` by :math:`10^{-6}\,\mathrm{tr}(H)/6` (an empty or non-finite system gives
:math:`\delta = 0`, a rank-deficient one the minimum-norm step), and a step that would move the
reference pixels by more than a quarter of the image (RMS) is shortened to that. Neither changes
the step of a well-posed system measurably; together they keep every pose finite.

**Two backends** (``backend`` of :func:`align`): ``"reference"``, :func:`reference_iterations`, these
equations as tensor operations under autograd (what a reader copies, and what every other path is
tested against); ``"compiled"``, the same arithmetic as numba loops with an analytic backward pass
(tcref's ``unrolled.py``, imported at its first use); ``"auto"``, the compiled loops where they can run
(CPU tensors, no gradient of the depth or the intrinsics, ``unrolled.py`` beside this file), else the
reference. Second derivatives need ``"reference"``.

**Precision and inputs from outside tcref** (both backends). A registration runs in the features'
dtype, at least float32 (float16 or bfloat16 features, as ``torch.autocast`` gives, would overflow
and round every pose), with autocast off; the solve and the update are float64, and each pose is
rounded to the registration's dtype. The query may have another size than the reference (valid
means inside the *query*); depth that is not finite is invalid, like 0; a pair whose features,
saliency or ``T_init`` are not all finite has every iterate NaN (the batch's other pairs
unaffected); ``K`` must be a pinhole matrix, else a ``ValueError``.

**Pyramid** (paper §4): levels 3 → 0 with 16, 12, 8, 4 iterations, each from the last estimate of the
coarser one (:func:`align_pyramid`); the guard (``tcref.guard``) and several starts (``tcref.starts``)
are not the paper's.
"""

import contextlib
import importlib
import importlib.util

import torch
import torch.nn.functional as F

from . import camera, se3, warp
from .checks import check_batch, check_image, check_tensor, finite_batch
from .robust import huber
from .solver import DAMPING, MAX_STEP, limit_step, solve, step_metric

GAMMA = 0.1  # Huber threshold, in feature units (intensity in [0, 1] for raw images)
BACKENDS = ("auto", "reference", "compiled")  # how align runs a level's iterations (see align)


def image_pyramid(image, levels=4):
    r"""Halve an image ``levels - 1`` times by 2×2 block averages; ``[0]`` is the input.

    Each coarse pixel centre is its block's centre: ``tcref.camera.scale_intrinsics``'s geometry.

    Args:
        image: ``(B, C, H, W)``.
        levels: number of levels, >= 1.

    Returns:
        list of ``levels`` tensors ``(B, C, H // 2^l, W // 2^l)``, finest first.
    """
    check_image(image, "image")
    _check_levels(levels)
    pyramid = [image]
    for _ in range(levels - 1):
        pyramid.append(F.avg_pool2d(pyramid[-1], 2))
    return pyramid


def depth_pyramid(depth, levels=4):
    r"""Halve a depth map ``levels - 1`` times without mixing valid and invalid pixels.

    Each coarse pixel is the mean of the *valid* (positive, finite) depths of its 2×2 block,
    and 0 (invalid) where none is valid (the paper does not say how it reduced depth).

    Args:
        depth: ``(B, 1, H, W)`` metres; 0, negative or not finite = invalid.
        levels: number of levels, >= 1.

    Returns:
        list of ``levels`` tensors ``(B, 1, H // 2^l, W // 2^l)``, finest first (NaN and inf made 0).
    """
    check_image(depth, "depth", channels=1)
    _check_levels(levels)
    pyramid = [camera.valid_depth(depth)]
    for _ in range(levels - 1):
        valid = (pyramid[-1] > 0).to(depth.dtype)
        total = F.avg_pool2d(pyramid[-1] * valid, 2)  # (B, 1, H/2, W/2) sum / 4
        count = F.avg_pool2d(valid, 2)  # (B, 1, H/2, W/2) valid fraction
        pyramid.append(torch.where(count > 0, total / count.clamp(min=0.25), 0.0))
    return pyramid


def _check_levels(levels):
    if not (isinstance(levels, int) and levels >= 1):
        raise ValueError(f"levels: expected an int >= 1 (the input is level 0), got {levels!r}")


def reference_jacobian(F_r, D_r, K_r):
    r"""The Jacobian of the warped reference features with respect to the twist, :math:`J_u`.

    .. math::
        J_u = \frac{\partial F_r(\pi_{K_r}(\exp(\delta) p_u))}{\partial \delta}\Big|_{\delta=0}
            = \nabla F_r(u)\; J_{\pi_{K_r}}(p_u) \begin{bmatrix} I & -[p_u]_\times \end{bmatrix},

    with :math:`\nabla F_r` ``(C, 2)`` by central differences (module docstring) and 0
    where the depth is invalid.

    Args:
        F_r: ``(B, C, H, W)`` reference features.
        D_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid).
        K_r: ``(B, 3, 3)`` reference intrinsics at this level.

    Returns:
        ``(B, H*W, C, 6)``, row-major pixel order.
    """
    B, C, H, W = F_r.shape
    gradient_y, gradient_x = (x.reshape(B, C, H * W, 1).transpose(1, 2)  # (B, N, C, 1) each
                              for x in torch.gradient(F_r, dim=(2, 3)))  # along the rows (y), the columns (x)
    J_pixel = warp.J_warp(camera.backproject(D_r, K_r), K_r)  # (B, N, 2, 6)
    # (C, 2) @ (2, 6) per pixel, as two outer products (N tiny matrix products would be slower)
    J = gradient_x * J_pixel[:, :, None, 0] + gradient_y * J_pixel[:, :, None, 1]  # (B, N, C, 6)
    return J * (D_r.reshape(B, -1, 1, 1) > 0)


def reference_iterations(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T, iterations, gamma=GAMMA, damping=DAMPING,
                         max_step=MAX_STEP):
    r"""The plain inverse-compositional Gauss-Newton iteration of one level, as its equations.

    Once: :math:`J_u` ``(C, 6)`` (:func:`reference_jacobian`) and :math:`J_u^\top J_u`. Then
    ``iterations`` times, at the pose :math:`T`:

    .. math::
        r_u = F_q(u') - F_r(u), \quad w_u = S_r(u)\, S_q(u')\, w_\gamma(\lVert r_u \rVert)\, [u \text{ valid}],
        \quad H = \sum_u w_u J_u^\top J_u, \quad g = \sum_u w_u J_u^\top r_u,

    :math:`\delta` = ``limit_step(solve(H, g))`` (``tcref.solver``) and
    :math:`T \leftarrow T \exp(-\delta)`, the solve and the update in float64 whatever the dtype
    (the pose rounded to it). Differentiable by autograd with respect to every input, to any
    order. ``backend="reference"`` of :func:`align`.

    Args:
        F_r ... K_q: as :func:`align`, checked, one dtype and device, saliency given.
        T: ``(B, 4, 4)`` the initial ``T_q_r``.
        iterations: number of steps.
        gamma: Huber threshold, in feature units.
        damping: the relative damping of ``tcref.solver.solve``.
        max_step: the step limit, a fraction of the image size (``tcref.solver.limit_step``).

    Returns:
        list of ``iterations`` poses ``(B, 4, 4)``.
    """
    B, C, H, W = F_r.shape
    J = reference_jacobian(F_r, D_r, K_r)  # (B, N, C, 6)
    JTJ = J.transpose(2, 3) @ J  # (B, N, 6, 6) J_u^T J_u
    J_rows = J.reshape(B, H * W * C, 6)  # the C rows of every J_u, stacked
    metric = step_metric(warp.J_warp(camera.backproject(D_r, K_r), K_r), D_r).double()  # (B, 6, 6)
    query = torch.cat([F_q, S_q], 1)  # (B, C+1, H_q, W_q): features and saliency sampled together
    iterates = []
    for _ in range(iterations):
        uv, valid = warp.warp_coords(D_r, K_r, K_q, T, query_size=F_q.shape[-2:])  # (B, H, W, 2), (B, 1, H, W)
        sampled = warp.sample(query, uv)  # (B, C+1, H, W)
        residual = sampled[:, :C] - F_r  # (B, C, H, W)
        _, weight = huber(residual, gamma)  # (B, 1, H, W)
        w = (S_r * sampled[:, C:] * weight * valid).reshape(B, H * W)  # (B, N) w_u
        r = residual.reshape(B, C, H * W).transpose(1, 2)  # (B, N, C) r_u
        hessian = torch.einsum("bn,bnkl->bkl", w, JTJ)  # (B, 6, 6) H
        g = torch.einsum("bm,bmk->bk", (w[..., None] * r).reshape(B, -1), J_rows)  # (B, 6), over the N C rows
        delta = limit_step(solve(hessian.double(), g.double(), damping), metric, max_step * max(H, W))  # (B, 6)
        T = (T.double() @ se3.exp(-delta)).to(F_r.dtype)
        iterates.append(T)
    return iterates


def check_inputs(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init):
    """Validate one level's shapes (``ValueError`` naming the argument), fill in unit saliency and the identity
    ``T_init``, cast to ``F_r``'s device and dtype, at least float32 (module docstring): ``F_r, S_r, D_r, K_r,
    F_q, S_q, K_q, T_init``. The values of ``K`` and ``D_r`` are :func:`align`'s to check."""
    check_image(F_r, "F_r")
    check_image(F_q, "F_q", channels=F_r.shape[1])
    B = F_r.shape[0]
    S_r = torch.ones_like(F_r[:, :1]) if S_r is None else S_r
    S_q = torch.ones_like(F_q[:, :1]) if S_q is None else S_q
    for name, x in (("S_r", S_r), ("S_q", S_q), ("D_r", D_r)):
        check_image(x, name, channels=1)
    for name, x, like in (("S_r", S_r, F_r), ("D_r", D_r, F_r), ("S_q", S_q, F_q)):
        if x.shape[-2:] != like.shape[-2:]:
            raise ValueError(f"{name}: expected size {tuple(like.shape[-2:])}, got {tuple(x.shape[-2:])}")
    if T_init is None:
        T_init = torch.eye(4, dtype=F_r.dtype, device=F_r.device).expand(B, 4, 4)
    for name, x, shape in (("K_r", K_r, (3, 3)), ("K_q", K_q, (3, 3)), ("T_init", T_init, (4, 4))):
        check_tensor(x, name, shape)
        if x.dim() != 3:
            raise ValueError(f"{name}: expected shape (B, {shape[0]}, {shape[1]}), got {tuple(x.shape)}")
    for name, x in (("S_r", S_r), ("D_r", D_r), ("K_r", K_r), ("F_q", F_q), ("S_q", S_q),
                    ("K_q", K_q), ("T_init", T_init)):
        check_batch("F_r", F_r, name, x)
    cast = dict(dtype=torch.promote_types(F_r.dtype, torch.float32), device=F_r.device)
    return tuple(x.to(**cast) for x in (F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init))


def _full_precision(device):
    """A context with ``torch.autocast`` off on ``device`` (it would run matrix products in half precision)."""
    return torch.autocast(device.type, enabled=False) if device.type in ("cpu", "cuda") else contextlib.nullcontext()


def _compiled_backend():
    """``unrolled`` beside this file, imported at its first use (it loads numba); ``None`` in a copy without it."""
    name = f"{__package__}.unrolled"
    return importlib.import_module(name) if importlib.util.find_spec(name) is not None else None


def align(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init=None, iterations=16, gamma=GAMMA, backend="auto"):
    r"""Register the query to the reference at one level: inverse-compositional Gauss-Newton.

    Minimises Eq. (photometric-error) by ``iterations`` steps
    :math:`T \leftarrow T \exp(-H^{-1} g)` (module docstring), differentiable with
    respect to every feature and saliency map (and ``T_init``) through the sampling,
    the weights, the solve and the unrolled iterations.

    Args:
        F_r: ``(B, C, H, W)`` reference features.
        S_r: ``(B, 1, H, W)`` reference saliency, or ``None`` for 1.
        D_r: ``(B, 1, H, W)`` reference depth (metres; 0, negative or not finite = invalid).
        K_r: ``(B, 3, 3)`` reference intrinsics at this level (pinhole, no skew).
        F_q: ``(B, C, H_q, W_q)`` query features (any size).
        S_q: ``(B, 1, H_q, W_q)`` query saliency, or ``None`` for 1.
        K_q: ``(B, 3, 3)`` query intrinsics at this level.
        T_init: ``(B, 4, 4)`` initial ``T_q_r``; ``None`` for the identity.
        iterations: number of Gauss-Newton steps.
        gamma: Huber threshold, in feature units.
        backend: ``"reference"`` (:func:`reference_iterations`, autograd), ``"compiled"`` (the compiled
            CPU loops of ``tcref.unrolled``; an error where they cannot run) or ``"auto"`` (compiled
            where they can run, module docstring).

    Returns:
        list of ``iterations`` poses ``T_q_r`` ``(B, 4, 4)``, the k-th after k steps, in the features' dtype but at
        least float32; NaN for a pair whose features, saliency or ``T_init`` are not all finite (module docstring).

    Raises:
        ValueError: an argument of the wrong shape or count, or intrinsics with skew.
    """
    return align_pyramid([F_r], None if S_r is None else [S_r], D_r, K_r, [F_q], None if S_q is None else [S_q], K_q,
                         T_init, (iterations,), gamma, backend)  # the pyramid of one level


def _iterate(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T, iterations, gamma, backend):
    """One level's iterations on checked inputs, by ``backend`` (:func:`align`)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    compiled = None if backend == "reference" else _compiled_backend()
    if backend == "compiled" and compiled is None:
        raise ValueError("backend='compiled': the compiled backend (unrolled.py) is not beside align.py")
    if compiled is not None and (backend == "compiled" or compiled.supports(F_r, D_r, K_r, K_q)):
        return compiled.iterate(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T, iterations, gamma)
    return reference_iterations(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T, iterations, gamma)


def align_pyramid(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init=None, iterations=(16, 12, 8, 4),
                  gamma=GAMMA, backend="auto", guard=None):
    r"""Coarse-to-fine registration over the feature pyramid (paper §4: 16, 12, 8, 4 iterations).

    Runs each level's iterations (:func:`align`'s backend) on levels ``L-1, ..., 0``, each starting from
    the last pose of the coarser level, with ``K`` from ``tcref.camera.scale_intrinsics`` and ``D_r``
    from :func:`depth_pyramid`; a pair with a non-finite input at any level is flagged NaN (module docstring).

    Args:
        F_r, F_q: lists of ``L`` feature maps ``(B, C, H/2^l, W/2^l)`` and ``(B, C, H_q/2^l, W_q/2^l)``,
            ``[0]`` finest.
        S_r, S_q: lists of ``L`` saliency maps of those sizes, or ``None`` for 1.
        D_r: ``(B, 1, H, W)`` reference depth at level 0 (metres; 0 or not finite = invalid).
        K_r, K_q: ``(B, 3, 3)`` intrinsics at level 0.
        T_init: ``(B, 4, 4)`` initial ``T_q_r``; ``None`` for the identity.
        iterations: ``L`` iteration counts, **coarsest level first**.
        gamma: Huber threshold, in feature units.
        backend: as :func:`align`.
        guard: ``None`` (the paper's pyramid), or a rule ``guard(finer, start, end, gamma) -> (B,) bool``
            applied after each level ``l >= 1``, with ``finer`` the next finer level's
            ``(F_r, S_r, D_r, K_r, F_q, S_q, K_q)`` and the level's first and last pose: where it is
            False, the level's iterates all equal ``start`` (``tcref.guard.cost_guard``, not the paper's).

    Returns:
        list of ``sum(iterations)`` poses ``T_q_r`` ``(B, 4, 4)``, coarsest level first.
    """
    levels = len(F_r)
    S_r = [None] * levels if S_r is None else S_r
    S_q = [None] * levels if S_q is None else S_q
    for name, x in (("F_q", F_q), ("S_r", S_r), ("S_q", S_q), ("iterations", iterations)):
        if len(x) != levels:
            raise ValueError(f"{name}: expected {levels} levels like F_r, got {len(x)}")
    if not levels or min(iterations) < 0:
        raise ValueError(f"F_r, iterations: expected at least one level, and a count >= 0 per level, got "
                         f"{levels} levels, iterations {tuple(iterations)}")
    if guard is not None and not callable(guard):
        raise ValueError(f"guard: expected None or a function guard(finer, start, end, gamma) such as "
                         f"tcref.guard.cost_guard, got {guard!r}")
    camera.check_intrinsics(K_r=K_r, K_q=K_q)  # once: the levels' intrinsics are these, scaled
    depths = depth_pyramid(D_r, levels)  # camera.valid_depth once, at level 0
    inputs = []  # per level, finest first: align's arguments, checked (F_r, S_r, D_r, K_r, F_q, S_q, K_q)
    for level in range(levels):
        if depths[level].shape[-2:] != F_r[level].shape[-2:]:
            raise ValueError(f"F_r[{level}]: expected size {tuple(depths[level].shape[-2:])} "
                             f"(D_r halved {level} times), got {tuple(F_r[level].shape[-2:])}")
        if min(F_r[level].shape[-2:]) < 2:
            raise ValueError(f"F_r[{level}]: expected at least 2×2 pixels (the image gradient takes two), got "
                             f"{tuple(F_r[level].shape[-2:])}; use fewer levels or larger images")
        *level_inputs, T_start = check_inputs(
            F_r[level], S_r[level], depths[level], camera.scale_intrinsics(K_r, level), F_q[level], S_q[level],
            camera.scale_intrinsics(K_q, level), T_init)  # T_start: the checked T_init, of the coarsest level last
        inputs.append(level_inputs)
    finite = finite_batch(*(x for level in inputs for x in (level[0], level[1], level[4], level[5])), T_start)  # (B,)
    if not finite.all():  # run those pairs on zeros, so that every number and gradient stays finite; flag them last
        for level in inputs:
            level[0], level[1], level[4], level[5] = (torch.nan_to_num(level[i], nan=0.0, posinf=0.0, neginf=0.0)
                                                      for i in (0, 1, 4, 5))
        T_start = torch.where(finite[:, None, None], T_start, torch.eye(4).to(T_start))
    iterates = []
    with _full_precision(T_start.device):
        for level in reversed(range(levels)):
            start = iterates[-1] if iterates else T_start
            steps = _iterate(*inputs[level], start, iterations[levels - 1 - level], gamma, backend)
            if guard is not None and level > 0 and steps:
                with torch.no_grad():
                    keep = guard(tuple(inputs[level - 1]), start, steps[-1], gamma)  # (B,)
                steps = [torch.where(keep[:, None, None], T, start.to(T.dtype)) for T in steps]
            iterates += steps
    return iterates if finite.all() else [torch.where(finite[:, None, None], T, torch.nan) for T in iterates]


def photometric_error(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r, gamma=GAMMA):
    r"""The cost of Eq. (photometric-error) at a pose, with its residual and weight images.

    :math:`E(T) = \sum_u [u \text{ valid}]\, S_r(u) S_q(u')\, \rho_\gamma(\lVert F_q(u') - F_r(u)\rVert)`,
    computed plainly with ``tcref.warp`` (for plots, tests and the notebooks; the
    solver's iteration is the fused equivalent).

    Args:
        as :func:`align`, with ``T_q_r`` ``(B, 4, 4)`` the pose to evaluate.

    Returns:
        cost: ``(B,)``.
        residual: ``(B, C, H, W)`` :math:`F_q(u') - F_r(u)`, 0 where invalid.
        weight: ``(B, 1, H, W)`` the solver's :math:`w_u` (saliency × Huber weight, 0 where invalid).
    """
    cost, residual, weight, _ = photometric_terms(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r, gamma)
    return cost, residual, weight


def photometric_terms(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r, gamma):
    """:func:`photometric_error`'s cost, residual and weight, and the valid mask ``(B, 1, H, W)`` they used."""
    F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r = check_inputs(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r)
    camera.check_intrinsics(K_r=K_r, K_q=K_q)
    D_r = camera.valid_depth(D_r)
    C = F_r.shape[1]
    with _full_precision(F_r.device):
        uv, valid = warp.warp_coords(D_r, K_r, K_q, T_q_r, query_size=F_q.shape[-2:])  # (B, H, W, 2), (B, 1, H, W)
        sampled = warp.sample(torch.cat([F_q, S_q], 1), uv)  # (B, C+1, H, W)
        residual = torch.where(valid, sampled[:, :C] - F_r, 0.0)  # (B, C, H, W)
        cost, weight = huber(residual, gamma)  # (B, 1, H, W) each
        saliency = torch.where(valid, S_r * sampled[:, C:], 0.0)  # (B, 1, H, W)
    return (saliency * cost).sum((1, 2, 3)), residual, saliency * weight, valid
