"""TrackFormer losses (official ``ClipMatcher``): focal classification + L1 box, every layer.

For each decoder layer: sigmoid focal loss (gamma 2, alpha 0.25, weight 2.0) over all live
candidates (detection queries and live track slots) with one-hot targets for the candidates
assigned a GT box (``uniad.model.matcher.assign_targets``) and background elsewhere, and the L1 loss
(weight 0.25, ``code_weights`` 1 for the first 8 box-code channels and 0.2 for the velocity)
between the assigned candidates' box codes and the encoded GT boxes; both normalised by the
number of GT boxes. The ego query is supervised with the ego vehicle's own box and the ``car``
class (the sdc loss). The auxiliary trajectory branch (``past_traj_reg_branches``) regresses
each assigned agent's past and near-future offsets from its centre (masked L1).

With BEV query selection (``TrackConfig.query_init="bev_heatmap"``) the cell heatmap is
supervised as CenterNet / CenterPoint do: a Gaussian per GT centre on its class channel (peak 1
at the cell holding the centre, sigma from the box size, at least ``min_sigma`` cells) and the
penalty-reduced focal loss (alpha 2, beta 4) normalised by the number of GT centres.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from uniad.model.losses.common import sigmoid_focal_loss


class TrackLoss(nn.Module):
    """Criterion of the TrackFormer (detr style: separate from the model).

    Args:
        num_classes: C.
        cls_weight, box_weight: official 2.0 and 0.25.
        sdc_weight: weight of the ego-query box / class loss.
        past_traj_weight: weight of the auxiliary trajectory loss.
        alpha, gamma: focal loss parameters.
        heatmap_weight: weight of the BEV centre-heatmap loss (``heatmap``).
    """

    def __init__(
        self,
        *,
        num_classes: int,
        cls_weight: float = 2.0,
        box_weight: float = 0.25,
        sdc_weight: float = 1.0,
        past_traj_weight: float = 0.5,
        alpha: float = 0.25,
        gamma: float = 2.0,
        heatmap_weight: float = 1.0,
    ) -> None:
        super().__init__()
        self.heatmap_weight = heatmap_weight
        self.num_classes = num_classes
        self.cls_weight, self.box_weight = cls_weight, box_weight
        self.sdc_weight, self.past_traj_weight = sdc_weight, past_traj_weight
        self.alpha, self.gamma = alpha, gamma
        # official criterion.code_weights: x y log_w log_l z log_h sin cos vx vy
        self.register_buffer("code_weights", torch.tensor([1.0] * 8 + [0.2, 0.2]))

    def _cls(self, logits: Tensor, labels: Tensor, valid: Tensor, norm: float) -> Tensor:
        """logits (N, C), labels (N,) int64 (-1 background), valid (N,) float -> scalar."""
        onehot = torch.zeros_like(logits)
        pos = labels >= 0
        onehot[pos, labels[pos]] = 1.0
        loss = sigmoid_focal_loss(
            logits, onehot, alpha=self.alpha, gamma=self.gamma, reduction="none"
        )
        return (loss.sum(-1) * valid).sum() / norm

    def _box(self, code: Tensor, target: Tensor, norm: float) -> Tensor:
        """code, target (N, 10) -> scalar weighted L1 (non-finite target channels ignored)."""
        finite = torch.isfinite(target)
        diff = (code - torch.nan_to_num(target)).abs() * self.code_weights * finite
        return diff.sum() / norm

    def forward(
        self,
        layers: list[dict[str, Tensor]],
        target: Tensor,
        cand_valid: Tensor,
        gt_labels: Tensor,
        gt_code: Tensor,
        sdc_code: Tensor,
        sdc_label: int,
        traj_target: Tensor | None = None,
        traj_valid: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Losses of one frame (batch size 1).

        Args:
            layers: per decoder layer ``{"cls_logits" (1, Nq + 1, C), "box_code" (1, Nq + 1, 10),
                "past_traj" (1, Nq + 1, S, 2)}``, candidates first, the ego query last.
            target: (Nq,) GT index per candidate or -1 (``assign_targets``).
            cand_valid: (Nq,) 1.0 for candidates that exist (all detections, live slots).
            gt_labels: (G,) int64; gt_code: (G, 10) encoded GT boxes.
            sdc_code: (10,) encoded ego box; sdc_label: its class index.
            traj_target: (G, S, 2) offsets of each GT agent from its centre (past then future);
                traj_valid: (G, S) float.

        Returns:
            ``track_cls``, ``track_box``, ``track_sdc`` and ``track_traj`` (summed over layers).
        """
        nq = target.shape[0]
        pos = target >= 0
        norm = float(max(1, int(gt_labels.shape[0])))
        labels = torch.full_like(target, -1)
        labels[pos] = gt_labels[target[pos]]
        zero = layers[0]["cls_logits"].sum() * 0.0
        out = {"track_cls": zero, "track_box": zero, "track_sdc": zero, "track_traj": zero}
        sdc_lab = torch.tensor([sdc_label], device=target.device)
        for lay in layers:
            cls, box = lay["cls_logits"][0], lay["box_code"][0]
            out["track_cls"] = out["track_cls"] + self.cls_weight * self._cls(
                cls[:nq], labels, cand_valid, norm
            )
            if pos.any():
                out["track_box"] = out["track_box"] + self.box_weight * self._box(
                    box[:nq][pos], gt_code[target[pos]], norm
                )
            sdc = self.cls_weight * self._cls(cls[nq:], sdc_lab, cls.new_ones(1), 1.0)
            sdc = sdc + self.box_weight * self._box(box[nq:], sdc_code[None], 1.0)
            out["track_sdc"] = out["track_sdc"] + self.sdc_weight * sdc
            if traj_target is not None and traj_valid is not None and pos.any():
                pred = lay["past_traj"][0, :nq][pos]  # (P, S, 2)
                tv = traj_valid[target[pos]][..., None]
                err = (pred - torch.nan_to_num(traj_target[target[pos]])).abs() * tv
                out["track_traj"] = out["track_traj"] + self.past_traj_weight * err.sum() / max(
                    1.0, float(tv.sum())
                )
        return out

    def heatmap(
        self,
        logits: Tensor,
        gt_boxes: Tensor,
        gt_labels: Tensor,
        pc_range: Tensor,
        bev_hw: tuple[int, int],
    ) -> Tensor:
        """Weighted heatmap loss of one frame: logits (H*W, C), GT (G, 9) / (G,) -> scalar."""
        target = bev_heatmap_target(gt_boxes, gt_labels, pc_range, bev_hw, logits.shape[-1])
        return self.heatmap_weight * heatmap_focal_loss(logits, target)


def bev_heatmap_target(
    gt_boxes: Tensor,
    gt_labels: Tensor,
    pc_range: Tensor,
    bev_hw: tuple[int, int],
    num_classes: int,
    min_sigma: float = 0.8,
) -> Tensor:
    """Gaussian centre heatmaps (H*W, C), row-major over (H rows = y, W cols = x).

    Args:
        gt_boxes: (G, 9) ``BOX_FIELDS`` (x, y, z, w, l, h, yaw, vx, vy) in the ego frame.
        gt_labels: (G,) class indices.
        pc_range: (6,) x_min, y_min, z_min, x_max, y_max, z_max of the BEV.
        bev_hw: (H, W).
        num_classes: C.
        min_sigma: smallest Gaussian sigma, in cells.
    """
    h, w = int(bev_hw[0]), int(bev_hw[1])
    dev = gt_boxes.device
    target = torch.zeros(h * w, num_classes, device=dev)
    if gt_boxes.shape[0] == 0:
        return target
    x0, y0, x1, y1 = (float(pc_range[i]) for i in (0, 1, 3, 4))
    cw, ch = (x1 - x0) / w, (y1 - y0) / h
    fx = (gt_boxes[:, 0] - x0) / cw  # continuous column
    fy = (gt_boxes[:, 1] - y0) / ch
    inside = (fx >= 0) & (fx < w) & (fy >= 0) & (fy < h)
    ix, iy = fx.floor().long(), fy.floor().long()
    size_cells = torch.maximum(gt_boxes[:, 3] / cw, gt_boxes[:, 4] / ch)
    sigma = (size_cells / 6.0).clamp(min=min_sigma)
    cols = torch.arange(w, device=dev, dtype=torch.float32)
    rows = torch.arange(h, device=dev, dtype=torch.float32)
    for g in torch.nonzero(inside).flatten().tolist():
        d2 = (rows[:, None] - float(iy[g])) ** 2 + (cols[None, :] - float(ix[g])) ** 2
        gauss = torch.exp(-d2 / (2.0 * float(sigma[g]) ** 2)).reshape(-1)
        c = int(gt_labels[g])
        target[:, c] = torch.maximum(target[:, c], gauss)
    return target


def heatmap_focal_loss(
    logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0
) -> Tensor:
    """CenterNet's penalty-reduced focal loss over (N, C) logits; normalised by the peaks."""
    p = logits.sigmoid().clamp(1e-4, 1.0 - 1e-4)
    pos = target >= 1.0 - 1e-6
    pos_loss = -torch.log(p) * (1.0 - p) ** alpha * pos
    neg_loss = -torch.log(1.0 - p) * p**alpha * (1.0 - target) ** beta * (~pos)
    npos = max(1.0, float(pos.sum()))
    return (pos_loss.sum() + neg_loss.sum()) / npos
