"""MotionFormer's agent-level anchors: k-means over training trajectories, per class group.

The paper (Sec. 3.3) clusters ground-truth future trajectories in each agent's own frame
(x along the agent's heading, y to its left) with k-means, K = 6 clusters per class group; the
official model loads them from ``motion_anchor_infos_mode6.pkl``. Here they are computed from the
training data (``compute_kmeans_anchors``) and stored in the motion head's ``kmeans_anchors``
buffer, so they travel with every checkpoint. Plain numpy, no torch.

Class groups follow the official ``group_id_list`` ([[0, 1, 2, 3, 4], [6, 7], [8], [5, 9]]):
vehicles, two-wheelers, pedestrians, static objects.

A converted official checkpoint keeps the anchors of the official anchors file as stored
(``anchors_all``: groups in ``group_id_list`` order, modes in file order); its agent frame is
the one the official model turns into the LiDAR frame by ``yaw - 3.1415953`` of each official
box (``uniad.model.motion_former.OFFICIAL_ANCHOR_YAW_OFFSET``), and the ego takes the group of
its predicted class.
"""

from __future__ import annotations

import numpy as np

from uniad.conventions import CLASSES, STEP_S, class_index

#: Class groups (names), in anchor-group order; every class of ``CLASSES`` is in exactly one.
MOTION_CLASS_GROUPS: tuple[tuple[str, ...], ...] = (
    ("car", "truck", "construction_vehicle", "bus", "trailer"),
    ("motorcycle", "bicycle"),
    ("pedestrian",),
    ("barrier", "traffic_cone"),
)


def class_to_group(groups: tuple[tuple[str, ...], ...] = MOTION_CLASS_GROUPS) -> np.ndarray:
    """(len(CLASSES),) int64: the anchor group of every detection class label."""
    table = np.full(len(CLASSES), -1, dtype=np.int64)
    for g, names in enumerate(groups):
        for name in names:
            table[class_index(name)] = g
    missing = [CLASSES[i] for i in np.flatnonzero(table < 0)]
    if missing:
        raise ValueError(f"classes {missing} are in no motion anchor group; add them to a group")
    return table


def default_anchors(num_groups: int, num_modes: int, steps: int) -> np.ndarray:
    """A data-free prior (G, K, T, 2): constant-speed arcs fanned over speeds and turn rates.

    Used only until ``compute_kmeans_anchors`` results are set (``MotionHead.set_anchors``); mode
    0 stands still, the others drive at 2..10 m/s with turn rates from -0.3 to 0.3 rad/s.
    """
    t = (np.arange(steps, dtype=np.float64) + 1.0) * STEP_S
    out = np.zeros((num_modes, steps, 2), dtype=np.float64)
    for k in range(1, num_modes):
        speed = 2.0 + 8.0 * (k - 1) / max(1, num_modes - 2)
        rate = 0.0 if num_modes <= 2 else -0.3 + 0.6 * ((k - 1) % 3) / 2.0
        heading = rate * t
        # integrate the arc in closed form where rate != 0
        if abs(rate) < 1e-9:
            out[k, :, 0] = speed * t
        else:
            out[k, :, 0] = speed / rate * np.sin(heading)
            out[k, :, 1] = speed / rate * (1.0 - np.cos(heading))
    return np.repeat(out[None], num_groups, axis=0).astype(np.float32)


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 100) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding on (N, F) points, N >= k; returns (k, F) centres."""
    n = x.shape[0]
    centres = np.empty((k, x.shape[1]), dtype=np.float64)
    centres[0] = x[rng.integers(n)]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for j in range(1, k):
        total = d2.sum()
        idx = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres[j] = x[idx]
        d2 = np.minimum(d2, ((x - centres[j]) ** 2).sum(1))
    assign = np.full(n, -1)
    for _ in range(iters):
        dist = ((x[:, None, :] - centres[None]) ** 2).sum(-1)  # (N, k)
        new = dist.argmin(1)
        if np.array_equal(new, assign):
            break
        assign = new
        for j in range(k):
            members = x[assign == j]
            if len(members):
                centres[j] = members.mean(0)
            else:  # empty cluster: move it to the point worst served by the others
                far = int(dist.min(1).argmax())
                centres[j] = x[far]
                assign[far] = j
    return centres


def _cluster(
    trajs: np.ndarray, k: int, rng: np.random.Generator, fallback: np.ndarray
) -> np.ndarray:
    """(k, T, 2) anchors of (N, T, 2) trajectories; pads with ``fallback`` (k, T, 2) when N < k."""
    n, steps = trajs.shape[0], trajs.shape[1]
    if n == 0:
        return fallback.copy()
    flat = trajs.reshape(n, -1).astype(np.float64)
    uniq = np.unique(flat, axis=0)
    if len(uniq) >= k:
        centres = _kmeans(flat, k, rng)
    else:
        # fewer distinct samples than modes: keep every sample, fill with the fallback anchors
        # farthest from them so the modes stay distinct
        fb = fallback.reshape(k, -1).astype(np.float64)
        dist = ((fb[:, None, :] - uniq[None]) ** 2).sum(-1).min(1)
        extra = fb[np.argsort(-dist, kind="stable")[: k - len(uniq)]]
        centres = np.concatenate([uniq, extra], 0)
    anchors = centres.reshape(k, steps, 2)
    # deterministic mode order: by final x, then final y
    order = np.lexsort((anchors[:, -1, 1], anchors[:, -1, 0]))
    return anchors[order]


def compute_kmeans_anchors(
    trajectories_agent_frame: np.ndarray,
    labels: np.ndarray,
    num_modes: int = 6,
    seed: int = 0,
    groups: tuple[tuple[str, ...], ...] = MOTION_CLASS_GROUPS,
) -> np.ndarray:
    """K-means anchors per class group.

    Args:
        trajectories_agent_frame: (N, T, 2) future positions relative to the agent's current
            centre, in its own frame (x along its heading), metres.
        labels: (N,) detection class labels (indices into ``CLASSES``).
        num_modes: K clusters per group.
        seed: seeds the k-means++ initialisation (the result is deterministic for a seed).
        groups: class groups, in anchor order.

    Returns:
        (G, K, T, 2) float32 anchors. A group with no sample uses the clusters of all samples; a
        group (or the whole set) with fewer than K distinct samples keeps them and fills the
        remaining modes with ``default_anchors``.
    """
    trajs = np.asarray(trajectories_agent_frame, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if trajs.ndim != 3 or trajs.shape[-1] != 2:
        raise ValueError(f"trajectories must be (N, T, 2), got {trajs.shape}")
    if labels.shape[0] != trajs.shape[0]:
        raise ValueError(f"{trajs.shape[0]} trajectories but {labels.shape[0]} labels")
    if not np.all(np.isfinite(trajs)):
        raise ValueError("trajectories contain NaN or inf; pass only fully valid futures")
    if np.any((labels < 0) | (labels >= len(CLASSES))):
        raise ValueError(f"labels must be in [0, {len(CLASSES) - 1}]")
    steps = trajs.shape[1]
    table = class_to_group(groups)
    rng = np.random.default_rng(seed)
    prior = default_anchors(1, num_modes, steps)[0].astype(np.float64)
    overall = _cluster(trajs, num_modes, rng, prior)
    out = []
    for g in range(len(groups)):
        sel = trajs[table[labels] == g]
        out.append(overall if len(sel) == 0 else _cluster(sel, num_modes, rng, overall))
    return np.stack(out).astype(np.float32)
