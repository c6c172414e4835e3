"""The official planner's post-processing, numpy only: the occupancy grid and the collision optimizer."""

from __future__ import annotations

from uniad.conventions import BEVGrid

#: The official occupancy grid (``occflow_grid_conf``): 200 x 200 cells of 0.5 m over +-50 m of
#: the LiDAR frame, rows y, columns x.
OCC_GRID = BEVGrid(-50.0, 50.0, -50.0, 50.0, 200, 200)
