"""The BEV centre-heatmap target and loss of the TrackFormer (query_init="bev_heatmap")."""

from __future__ import annotations

import pytest
import torch

from uniad.model.losses.track_loss import bev_heatmap_target, heatmap_focal_loss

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


def _optimal_score(alpha: float, positive_rate: float) -> float:
    """The score that minimises TrackLoss's classification term for a query that is a true
    positive in ``positive_rate`` of the samples (found by L-BFGS on one logit: the loss is
    smooth and convex in it; a few evaluations reach what 400 plain gradient steps reach)."""
    from uniad.model.losses.track_loss import TrackLoss

    crit = TrackLoss(num_classes=1, alpha=alpha)
    logit = torch.zeros(1, requires_grad=True)
    opt = torch.optim.LBFGS(
        [logit], max_iter=100, tolerance_grad=1e-9, tolerance_change=1e-12,
        line_search_fn="strong_wolfe",
    )  # fmt: skip
    labels = torch.tensor([0, -1])
    weights = torch.tensor([positive_rate, 1.0 - positive_rate])

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = crit._cls(logit.expand(2)[:, None], labels, weights, 1.0)
        loss.backward()
        return loss

    opt.step(closure)
    return float(torch.sigmoid(logit.detach()))


def test_focal_alpha_sets_where_an_ambiguous_query_scores_against_the_birth_score():
    # official alpha 0.25: a query right 60 % of the time stays under the runtime's 0.4 birth
    # score; nano's 0.5 puts it above (the reason for nano's focal_alpha, docs/TRAINING.md)
    assert _optimal_score(0.25, 0.6) < 0.45
    assert _optimal_score(0.5, 0.6) > 0.5
    assert _optimal_score(0.5, 0.5) == pytest.approx(0.5, abs=0.01)


def test_nano_criterion_uses_the_configured_focal_alpha():
    from uniad.model.config import get_config
    from uniad.model.uniad import build_uniad

    cfg = get_config("nano")
    assert cfg.track.focal_alpha == 0.5
    assert build_uniad(cfg).criterion.alpha == 0.5
    assert get_config("base").track.focal_alpha == 0.25
