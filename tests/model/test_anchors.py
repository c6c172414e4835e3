"""k-means motion anchors (model/anchors.py)."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.conventions import CLASSES, class_index
from uniad.model.anchors import (
    MOTION_CLASS_GROUPS,
    class_to_group,
    compute_kmeans_anchors,
    default_anchors,
)

T = 12


def _arc(speed: float, rate: float) -> np.ndarray:
    t = (np.arange(T) + 1) * 0.5
    if rate == 0:
        return np.stack([speed * t, np.zeros(T)], -1)
    return np.stack([speed / rate * np.sin(rate * t), speed / rate * (1 - np.cos(rate * t))], -1)


def _clusters(n_per: int, rng: np.random.Generator) -> tuple[list[np.ndarray], np.ndarray]:
    centres = [_arc(10.0, 0.0), _arc(6.0, 0.4), _arc(6.0, -0.4), _arc(0.0, 0.0), _arc(3.0, 0.0)]
    trajs = np.concatenate([c[None] + rng.normal(0, 0.1, (n_per, T, 2)) for c in centres])
    return centres, trajs


def test_groups_cover_every_class_as_official() -> None:
    table = class_to_group()
    assert table.shape == (len(CLASSES),)
    # official group_id_list [[0, 1, 2, 3, 4], [6, 7], [8], [5, 9]]
    assert table.tolist() == [0, 0, 0, 0, 0, 3, 1, 1, 2, 3]
    with pytest.raises(ValueError, match="no motion anchor group"):
        class_to_group((("car",),))


def test_kmeans_recovers_obvious_clusters() -> None:
    rng = np.random.default_rng(0)
    centres, trajs = _clusters(40, rng)
    labels = np.full(len(trajs), class_index("car"))
    anchors = compute_kmeans_anchors(trajs, labels, num_modes=5, seed=1)
    assert anchors.shape == (len(MOTION_CLASS_GROUPS), 5, T, 2) and anchors.dtype == np.float32
    car = anchors[0]
    for c in centres:  # every true centre has an anchor within noise level
        err = np.abs(car - c[None]).max(axis=(1, 2)).min()
        assert err < 0.1, err
    # each anchor matches a different centre
    owner = [int(np.argmin([np.abs(a - c).max() for c in centres])) for a in car]
    assert sorted(owner) == list(range(5))


def test_deterministic_for_a_seed() -> None:
    rng = np.random.default_rng(3)
    _, trajs = _clusters(10, rng)
    labels = rng.integers(0, len(CLASSES), len(trajs))
    a = compute_kmeans_anchors(trajs, labels, num_modes=6, seed=7)
    b = compute_kmeans_anchors(trajs, labels, num_modes=6, seed=7)
    np.testing.assert_array_equal(a, b)


def test_few_and_missing_samples_per_group() -> None:
    rng = np.random.default_rng(0)
    _, trajs = _clusters(20, rng)
    labels = np.full(len(trajs), class_index("car"))
    ped = _arc(1.4, 0.0)[None]
    trajs = np.concatenate([trajs, ped, ped + 0.5])
    labels = np.concatenate([labels, [class_index("pedestrian")] * 2])
    anchors = compute_kmeans_anchors(trajs, labels, num_modes=6, seed=0)
    assert np.all(np.isfinite(anchors))
    ped_anchors = anchors[2].reshape(6, -1)
    # both pedestrian samples are kept as anchors, the rest filled with distinct modes
    for sample in (ped, ped + 0.5):
        assert np.abs(ped_anchors - sample.reshape(1, -1)).max(1).min() < 1e-5
    assert len(np.unique(ped_anchors.round(4), axis=0)) == 6
    # no two-wheeler and no static sample: the overall clusters
    np.testing.assert_allclose(anchors[1], anchors[3])
    assert not np.allclose(anchors[1], anchors[2])


def test_fewer_samples_than_modes_in_total() -> None:
    traj = _arc(5.0, 0.0)[None]
    anchors = compute_kmeans_anchors(traj, np.array([0]), num_modes=6, seed=0)
    assert anchors.shape == (4, 6, T, 2)
    assert np.abs(anchors[0].reshape(6, -1) - traj.reshape(1, -1)).max(1).min() < 1e-5
    assert len(np.unique(anchors[0].reshape(6, -1).round(4), axis=0)) == 6


def test_default_anchors_are_distinct_arcs() -> None:
    a = default_anchors(4, 6, T)
    assert a.shape == (4, 6, T, 2)
    np.testing.assert_array_equal(a[0, 0], 0.0)  # mode 0 stands still
    assert len(np.unique(a[0].reshape(6, -1).round(3), axis=0)) == 6


@pytest.mark.parametrize(
    ("trajs", "labels", "msg"),
    [
        (np.zeros((3, T)), np.zeros(3, int), r"\(N, T, 2\)"),
        (np.zeros((3, T, 2)), np.zeros(2, int), "3 trajectories but 2 labels"),
        (np.full((1, T, 2), np.nan), np.zeros(1, int), "NaN"),
        (np.zeros((1, T, 2)), np.array([10]), "labels must be in"),
    ],
)
def test_bad_inputs_are_named(trajs: np.ndarray, labels: np.ndarray, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        compute_kmeans_anchors(trajs, labels)
