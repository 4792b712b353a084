r"""Choosing training triplets :math:`\{r_0, r_1, q\}` and test pairs from the traversals' poses.

As in the paper (§3.1, §4.1): :math:`r_0` and :math:`r_1` are two frames of **one**
traversal one frame apart (``R1_OFFSETS``: ~1.5 m in the bundled train split, ~3 m in its
test split), whose relative pose :math:`T_{r_0 r_1}` a visual odometry would give; :math:`q` is a frame of **another**
traversal of the same town, whose camera is within ``MAX_DISTANCE`` metres and
``MAX_ANGLE`` degrees of :math:`r_0`'s (the "GPS" that says the views overlap), or, given the
frames' times, of :math:`r_0`'s own traversal at least ``min_time_gap`` seconds away (one long
hand-held sequence that revisits a place, ``tcref.tum``). Among the
candidates :math:`q` is drawn with weight :math:`e^{-\ell/\lambda}` for a baseline
:math:`\ell`, which gives a median baseline near the paper's 1.25 m. The poses are
``T_w_c`` (camera to world); the baseline is :math:`\|t_{w q} - t_{w r_0}\|` and the angle
that of the rotation :math:`R_{w r_0}^\top R_{w q}`. The limits are arguments with the bundled
street's values as defaults; ``tcref.tum`` passes values for a room.
"""

import numpy as np

MAX_DISTANCE = 6.0  # m between the cameras of r0 and q
MAX_ANGLE = 15.0  # deg between the cameras of r0 and q
# Frames between r0 and r1 in their traversal. One frame keeps r1 within the basin of the
# r1 -> r0 alignment (a ~1.5 m baseline; 2-3 frames, 3-7 m, left most of them outside it).
R1_OFFSETS = (-1, 1)
BASELINE_SCALE = 0.9  # m, lambda of the weight exp(-baseline / lambda)


def baseline_and_angle(T_a, T_b):
    """Distance (m) and rotation angle (deg) between camera poses ``T_a``, ``T_b`` (..., 4, 4)."""
    distance = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    R = np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3]
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return distance, np.degrees(np.arccos(np.clip(cos, -1, 1)))


def sample_triplets(poses, rng, per_frame, max_distance=MAX_DISTANCE, max_angle=MAX_ANGLE, r1_offsets=R1_OFFSETS,
                    baseline_scale=BASELINE_SCALE, times=None, min_time_gap=None):
    """Up to ``per_frame`` triplets for every frame r0 of every traversal.

    Args:
        poses: dict sequence name -> (F, 4, 4) ``T_w_c`` of the traversals of one town.
        rng: ``numpy.random.Generator``.
        per_frame: triplets drawn per r0 (distinct q).
        max_distance, max_angle: m and deg between the cameras of r0 and q.
        r1_offsets: frames between r0 and r1 in their traversal.
        baseline_scale: m, lambda of q's weight exp(-baseline / lambda).
        times, min_time_gap: dict sequence name -> (F,) s and a gap in s: q may also be a frame
            of r0's own sequence at least ``min_time_gap`` from r0 (``None``: another sequence only).

    Returns:
        list of ``(sequence_r, r0, r1, sequence_q, q)`` (names and frame indices).
    """
    names = list(poses)
    everything = np.concatenate([poses[n] for n in names])  # (N, 4, 4)
    owner = np.concatenate([np.full(len(poses[n]), k) for k, n in enumerate(names)])
    index = np.concatenate([np.arange(len(poses[n])) for n in names])
    if times is not None:
        when = np.concatenate([np.asarray(times[n], dtype=np.float64) for n in names])  # (N,) s
    triplets = []
    for k, name in enumerate(names):
        for r0, T_w_r0 in enumerate(poses[name]):
            r1_options = [r0 + o for o in r1_offsets if 0 <= r0 + o < len(poses[name])]
            distance, angle = baseline_and_angle(T_w_r0, everything)
            apart = owner != k
            if times is not None:
                apart |= np.abs(when - times[name][r0]) >= min_time_gap
            candidates = np.flatnonzero(apart & (distance <= max_distance) & (angle <= max_angle))
            if not r1_options or len(candidates) == 0:
                continue
            weight = np.exp(-distance[candidates] / baseline_scale)
            chosen = rng.choice(candidates, size=min(per_frame, len(candidates)), replace=False,
                                p=weight / weight.sum())
            for c in chosen:
                r1 = r1_options[rng.integers(len(r1_options))]
                triplets.append((name, r0, int(r1), names[owner[c]], int(index[c])))
    return triplets
