"""The vector map format (docs/DESIGN.md, "Map vector format") and its BEV rasteriser.

Torch-free (numpy + OpenCV). A vector map is in the global frame, metres; ``rasterize`` puts
it into the ego frame of one keyframe on a ``BEVGrid`` and returns

- ``masks`` (4, H, W) bool, channels in ``MAP_CLASSES`` order (lane_divider, road_boundary,
  ped_crossing, drivable_area): line elements drawn ``MAP_LINE_WIDTH_M`` wide, polygons filled;
- ``things``: one ``(label, mask (H, W) bool)`` per map *thing* instance, ``label`` an index
  into ``MAP_THING_CLASSES``.

Thing instance rule (so that MapFormer instances are local, like the nuScenes map elements seen
inside one BEV): every polyline is first clipped to the grid's extent; each piece that lies
inside the grid is then cut along its length into consecutive segments of at most
``SEGMENT_MAX_M`` metres (``ceil(length / SEGMENT_MAX_M)`` segments of equal length). Each
segment is one instance. A pedestrian crossing polygon is one instance. Instances whose mask
has no cell on the grid are dropped. Arrays are indexed ``[iy, ix]`` (``BEVGrid``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from uniad.conventions import MAP_CLASSES, MAP_LINE_WIDTH_M, MAP_THING_CLASSES, BEVGrid
from uniad.geometry import apply_2d, invert

VECTOR_MAP_FORMAT = "uniad-vector-map"
VECTOR_MAP_VERSION = 1
#: Longest map thing instance (metres) after splitting polylines (see the module docstring).
SEGMENT_MAX_M = 30.0
#: Sub-pixel precision bits for OpenCV drawing.
_SHIFT = 4

LANE_DIVIDER = MAP_THING_CLASSES.index("lane_divider")
ROAD_BOUNDARY = MAP_THING_CLASSES.index("road_boundary")
PED_CROSSING = MAP_THING_CLASSES.index("ped_crossing")
DRIVABLE_AREA = MAP_CLASSES.index("drivable_area")


class MapFormatError(ValueError):
    """A vector map file or dict does not follow the ``uniad-vector-map`` format."""


@dataclass
class Lane:
    """A lane centreline (global frame) and the ids of the lanes it leads into."""

    id: str
    centerline: np.ndarray  # (P, 2)
    successors: list[str] = field(default_factory=list)


@dataclass
class VectorMap:
    """A parsed vector map; every geometry is a float64 (P, 2) array in the global frame."""

    location: str
    lane_dividers: list[np.ndarray]
    road_boundaries: list[np.ndarray]
    ped_crossings: list[np.ndarray]
    drivable_area: list[np.ndarray]
    lanes: list[Lane] = field(default_factory=list)

    @classmethod
    def empty(cls, location: str = "") -> VectorMap:
        return cls(location, [], [], [], [])

    def to_json(self) -> dict[str, Any]:
        """The ``uniad-vector-map`` JSON form (inverse of ``parse_vector_map``)."""

        def pts(a: np.ndarray) -> list[list[float]]:
            return [[float(x), float(y)] for x, y in a]

        return {
            "format": VECTOR_MAP_FORMAT,
            "version": VECTOR_MAP_VERSION,
            "location": self.location,
            "lane_dividers": [pts(a) for a in self.lane_dividers],
            "road_boundaries": [pts(a) for a in self.road_boundaries],
            "ped_crossings": [pts(a) for a in self.ped_crossings],
            "drivable_area": [pts(a) for a in self.drivable_area],
            "lanes": [
                {"id": ln.id, "centerline": pts(ln.centerline), "successors": list(ln.successors)}
                for ln in self.lanes
            ],
        }


def _geoms(d: dict[str, Any], key: str, min_points: int, where: str) -> list[np.ndarray]:
    out = []
    for i, g in enumerate(d.get(key, [])):
        a = np.asarray(g, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] < 2 or a.shape[0] < min_points:
            raise MapFormatError(
                f"{where}: {key}[{i}] must be a list of >= {min_points} [x, y] points, "
                f"got an array of shape {a.shape}"
            )
        out.append(a[:, :2])
    return out


def parse_vector_map(d: dict[str, Any], where: str = "vector map") -> VectorMap:
    """Validate and parse a ``uniad-vector-map`` dict (see docs/DESIGN.md)."""
    if d.get("format") != VECTOR_MAP_FORMAT:
        raise MapFormatError(
            f"{where}: 'format' is {d.get('format')!r}, expected {VECTOR_MAP_FORMAT!r}"
        )
    if int(d.get("version", -1)) != VECTOR_MAP_VERSION:
        raise MapFormatError(
            f"{where}: unsupported version {d.get('version')!r}, expected {VECTOR_MAP_VERSION}"
        )
    lanes = []
    for i, ln in enumerate(d.get("lanes", [])):
        c = _geoms({"c": [ln.get("centerline", [])]}, "c", 2, f"{where}: lanes[{i}]")[0]
        lanes.append(Lane(str(ln.get("id", i)), c, [str(s) for s in ln.get("successors", [])]))
    return VectorMap(
        location=str(d.get("location", "")),
        lane_dividers=_geoms(d, "lane_dividers", 2, where),
        road_boundaries=_geoms(d, "road_boundaries", 2, where),
        ped_crossings=_geoms(d, "ped_crossings", 3, where),
        drivable_area=_geoms(d, "drivable_area", 3, where),
        lanes=lanes,
    )


def load_vector_map(path: str | Path) -> VectorMap:
    """Read a ``maps/vector/<location>.json`` file; raises ``MapFormatError`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise MapFormatError(f"vector map {path} does not exist")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise MapFormatError(f"vector map {path} is not valid JSON: {e}") from None
    return parse_vector_map(d, where=str(path))


def vector_map_from_nuscenes_expansion(d: dict[str, Any], location: str = "") -> VectorMap:
    """Convert a nuScenes map-expansion JSON (``maps/expansion/<location>.json``) to a VectorMap.

    Dividers: ``lane_divider`` and ``road_divider`` lines (MapTR's "divider"); road boundaries:
    the exterior rings and holes of every ``drivable_area`` polygon, as closed polylines (the
    contour of the drivable surface); crossings: ``ped_crossing`` polygons; drivable area: the
    exterior rings of the ``drivable_area`` polygons (holes are not subtracted from the
    drivable mask). Lane centrelines (arcline paths) are not converted (``lanes`` is empty).
    """
    try:
        nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in d["node"]}
        lines = {ln["token"]: ln["node_tokens"] for ln in d["line"]}
        polys = {p["token"]: p for p in d["polygon"]}

        def pts(tokens: list[str]) -> np.ndarray:
            return np.asarray([nodes[t] for t in tokens], dtype=np.float64).reshape(-1, 2)

        def ring(tokens: list[str]) -> np.ndarray:
            a = pts(tokens)
            return np.vstack([a, a[:1]]) if len(a) else a

        dividers = [pts(lines[r["line_token"]]) for r in d.get("lane_divider", [])]
        dividers += [pts(lines[r["line_token"]]) for r in d.get("road_divider", [])]
        drivable, boundaries = [], []
        for r in d.get("drivable_area", []):
            for pt in r["polygon_tokens"]:
                poly = polys[pt]
                drivable.append(pts(poly["exterior_node_tokens"]))
                boundaries.append(ring(poly["exterior_node_tokens"]))
                boundaries += [ring(h["node_tokens"]) for h in poly.get("holes", [])]
        crossings = [
            pts(polys[r["polygon_token"]]["exterior_node_tokens"])
            for r in d.get("ped_crossing", [])
        ]
    except (KeyError, TypeError) as e:
        raise MapFormatError(
            f"nuScenes map expansion {location or ''}: missing or malformed record field {e}"
        ) from None
    return VectorMap(
        location=location,
        lane_dividers=[a for a in dividers if len(a) >= 2],
        road_boundaries=[a for a in boundaries if len(a) >= 2],
        ped_crossings=[a for a in crossings if len(a) >= 3],
        drivable_area=[a for a in drivable if len(a) >= 3],
    )


def load_nuscenes_expansion(path: str | Path, location: str = "") -> VectorMap:
    """Read and convert a nuScenes map-expansion file (see ``vector_map_from_nuscenes_expansion``)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise MapFormatError(f"nuScenes map expansion {path} could not be read: {e}") from None
    return vector_map_from_nuscenes_expansion(d, location or path.stem)


# --- geometry helpers ------------------------------------------------------------------------
def _clip_segment(
    p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[float, float] | None:
    """Liang-Barsky: the parameter interval [t0, t1] of p0 + t (p1 - p0) inside the box."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for k in range(2):
        for p, q in ((-d[k], p0[k] - lo[k]), (d[k], hi[k] - p0[k])):
            if p == 0:
                if q < 0:
                    return None
                continue
            r = q / p
            if p < 0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
    if t0 > t1:
        return None
    return t0, t1


def clip_polyline(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """Pieces (each (P, 2), P >= 2) of a polyline that lie inside the box [lo, hi]."""
    pieces: list[np.ndarray] = []
    cur: list[np.ndarray] = []
    for a, b in zip(points[:-1], points[1:], strict=True):
        iv = _clip_segment(a, b, lo, hi)
        if iv is None:
            if len(cur) >= 2:
                pieces.append(np.asarray(cur))
            cur = []
            continue
        t0, t1 = iv
        q0, q1 = a + t0 * (b - a), a + t1 * (b - a)
        if cur and (t0 > 0 or not np.allclose(cur[-1], q0)):
            if len(cur) >= 2:
                pieces.append(np.asarray(cur))
            cur = []
        if not cur:
            cur = [q0]
        cur.append(q1)
        if t1 < 1:
            pieces.append(np.asarray(cur))
            cur = []
    if len(cur) >= 2:
        pieces.append(np.asarray(cur))
    return [p for p in pieces if np.linalg.norm(np.diff(p, axis=0), axis=1).sum() > 0]


def split_polyline(points: np.ndarray, max_len: float = SEGMENT_MAX_M) -> list[np.ndarray]:
    """Cut a polyline (P, 2) into ``ceil(length / max_len)`` consecutive equal-length pieces."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    n = max(1, math.ceil(total / max_len - 1e-9))
    if n == 1:
        return [points]
    out = []
    for i in range(n):
        s0, s1 = total * i / n, total * (i + 1) / n
        inner = (cum > s0) & (cum < s1)
        ends = [np.array([np.interp(s, cum, points[:, k]) for k in range(2)]) for s in (s0, s1)]
        out.append(np.vstack([ends[0], points[inner], ends[1]]))
    return out


def _to_pixels(xy_ego: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """Ego points (P, 2) -> OpenCV fixed-point pixel coordinates (P, 1, 2) int32 (x=ix, y=iy)."""
    idx = grid.to_index(xy_ego)  # (P, 2) continuous (col, row)
    return np.round(idx * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def line_thickness_px(grid: BEVGrid) -> int:
    """Pixel thickness that draws a ``MAP_LINE_WIDTH_M`` wide line on ``grid`` (>= 1)."""
    return max(1, int(round(MAP_LINE_WIDTH_M / min(grid.res_x, grid.res_y))))


def draw_polyline(mask: np.ndarray, xy_ego: np.ndarray, grid: BEVGrid) -> None:
    """Draw an ego-frame polyline (P, 2) into a uint8 (H, W) mask, ``MAP_LINE_WIDTH_M`` wide."""
    cv2.polylines(
        mask, [_to_pixels(xy_ego, grid)], False, (1,), line_thickness_px(grid), cv2.LINE_8, _SHIFT
    )


def draw_polygon(mask: np.ndarray, xy_ego: np.ndarray, grid: BEVGrid, value: int = 1) -> None:
    """Fill an ego-frame polygon (P, 2) into an (H, W) uint8 / int32 mask with ``value``."""
    cv2.fillPoly(mask, [_to_pixels(xy_ego, grid)], (int(value),), cv2.LINE_8, _SHIFT)


def rasterize(
    vector_map: VectorMap, ego2global: np.ndarray, grid: BEVGrid
) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """Rasterise a global-frame vector map into the ego frame of ``ego2global`` on ``grid``.

    Returns ``masks`` (4, H, W) bool in ``MAP_CLASSES`` order and ``things``, a list of
    ``(label, mask (H, W) bool)`` with ``label`` indexing ``MAP_THING_CLASSES`` (lane dividers
    first, then road boundaries, then crossings, each in file order; see the module docstring
    for the instance rule).
    """
    g2e = invert(np.asarray(ego2global, dtype=np.float64))
    h, w = grid.shape
    masks = np.zeros((len(MAP_CLASSES), h, w), dtype=np.uint8)
    things: list[tuple[int, np.ndarray]] = []
    # clip a little outside the grid so lines crossing the border keep their width up to it
    margin = 2.0 * max(grid.res_x, grid.res_y) + MAP_LINE_WIDTH_M
    lo = np.array([grid.x_min - margin, grid.y_min - margin])
    hi = np.array([grid.x_max + margin, grid.y_max + margin])

    def near(xy: np.ndarray) -> bool:  # bounding boxes overlap: skip far geometry cheaply
        return bool(np.all(xy.max(axis=0) >= lo) and np.all(xy.min(axis=0) <= hi))

    for label, lines in ((LANE_DIVIDER, vector_map.lane_dividers),
                         (ROAD_BOUNDARY, vector_map.road_boundaries)):  # fmt: skip
        for line in lines:
            xy = apply_2d(g2e, line)
            if not near(xy):
                continue
            for piece in clip_polyline(xy, lo, hi):
                for seg in split_polyline(piece):
                    m = np.zeros((h, w), dtype=np.uint8)
                    draw_polyline(m, seg, grid)
                    if m.any():
                        masks[label] |= m
                        things.append((label, m.astype(bool)))
    for poly in vector_map.ped_crossings:
        xy = apply_2d(g2e, poly)
        if not near(xy):
            continue
        m = np.zeros((h, w), dtype=np.uint8)
        draw_polygon(m, xy, grid)
        if m.any():
            masks[PED_CROSSING] |= m
            things.append((PED_CROSSING, m.astype(bool)))
    drivable = np.zeros((h, w), dtype=np.uint8)
    for poly in vector_map.drivable_area:
        xy = apply_2d(g2e, poly)
        if near(xy):
            draw_polygon(drivable, xy, grid)
    masks[DRIVABLE_AREA] = drivable
    return masks.astype(bool), things
