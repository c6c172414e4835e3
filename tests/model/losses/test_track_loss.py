"""The BEV centre-heatmap target and loss of the TrackFormer (query_init="bev_heatmap")."""

from __future__ import annotations

import pytest
import torch

from model.losses.track_loss import bev_heatmap_target, heatmap_focal_loss

PC = torch.tensor([-51.2, -51.2, -5.0, 51.2, 51.2, 3.0])


def _box(x: float, y: float, w: float = 1.9, length: float = 4.5) -> list[float]:
    return [x, y, 0.8, w, length, 1.5, 0.0, 0.0, 0.0]


def test_heatmap_peak_is_one_at_the_centre_cell_on_the_class_channel():
    boxes = torch.tensor([_box(10.0, -20.0), _box(-30.0, 40.0, 0.6, 0.6)])
    t = bev_heatmap_target(boxes, torch.tensor([0, 7]), PC, (50, 50), 10)
    assert t.shape == (2500, 10)
    cell = 102.4 / 50
    for (x, y), c in (((10.0, -20.0), 0), ((-30.0, 40.0), 7)):
        r, col = int((y + 51.2) // cell), int((x + 51.2) // cell)
        assert t[r * 50 + col, c] == 1.0
        assert float(t[:, c].max()) == 1.0
    assert int((t == 1.0).sum()) == 2  # one peak each, on its own channel
    assert t[:, 1:7].abs().sum() == 0
    # the Gaussian falls off with distance from the peak
    r, col = int((-20.0 + 51.2) // cell), int((10.0 + 51.2) // cell)
    assert 0.0 < t[r * 50 + col + 2, 0] < t[r * 50 + col + 1, 0] < 1.0


def test_boxes_outside_the_grid_and_no_boxes_give_an_empty_heatmap():
    t = bev_heatmap_target(torch.tensor([_box(80.0, 0.0)]), torch.tensor([0]), PC, (50, 50), 10)
    assert t.abs().sum() == 0
    t = bev_heatmap_target(torch.zeros(0, 9), torch.zeros(0, dtype=torch.long), PC, (50, 50), 10)
    assert t.shape == (2500, 10) and t.abs().sum() == 0


def test_focal_loss_is_lower_for_the_right_heatmap_and_normalised_by_peaks():
    boxes = torch.tensor([_box(10.0, -20.0), _box(0.0, 5.0)])
    t = bev_heatmap_target(boxes, torch.tensor([0, 0]), PC, (50, 50), 10)
    good = torch.logit(t.clamp(0.01, 0.99))
    bad = torch.logit((1.0 - t).clamp(0.01, 0.99))
    assert heatmap_focal_loss(good, t) < 0.1 * heatmap_focal_loss(bad, t)
    # doubling the objects (and their loss) keeps the normalised value
    flat = torch.full((2500, 10), -4.0)
    one = bev_heatmap_target(boxes[:1], torch.tensor([0]), PC, (50, 50), 10)
    assert heatmap_focal_loss(flat, t) == pytest.approx(
        float(heatmap_focal_loss(flat, one)), rel=0.05
    )
