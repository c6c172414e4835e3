"""The paper's metrics and ``uniad eval`` (torch-free; the nuScenes devkit for tracking).

One module per task of the paper's main table, each a pure-numpy accumulator with
``update(...)`` per keyframe and ``compute() -> dict``:

- ``uniad.metrics.tracking``: nuScenes tracking submission + the official devkit ``TrackingEval``;
- ``uniad.metrics.map_iou``: per-class BEV map IoU;
- ``uniad.metrics.motion``: minADE / minFDE / miss rate / EPA on matched true positives;
- ``uniad.metrics.occupancy``: occupancy IoU and VPQ, near and far ranges;
- ``uniad.metrics.planning``: plan L2 and collision rate at 1 / 2 / 3 s.

``uniad.metrics.baselines`` builds the baseline predictions, ``uniad.metrics.evaluate`` replays a split
through ``uniad.runtime.orchestrator.Runtime`` and ``uniad.metrics.report`` writes the table and plots.
Definitions and conventions: docs/METRICS.md.
"""
