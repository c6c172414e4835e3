"""Task losses: ``common`` (focal, Dice, GIoU, box helpers), ``map_loss`` (MapFormer),
``track_loss`` (TrackFormer) and the other task modules' losses beside them."""
