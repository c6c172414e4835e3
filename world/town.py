"""The procedural town: a grid-ish road network with lanes, crossings, sidewalks and its vector map.

Everything here is in the town's **local** frame (metres, x east, y north, z up). The writer maps
it into the global frame with ``Town.local2global`` (a random rotation and offset per town), so that
global headings are not all axis-aligned.

Geometry (all distances from a node = intersection centre, along an arm):

* roads are ``2 * LANES_PER_DIR`` lanes of ``LANE_W`` m; half width ``HALF_ROAD``;
* the concave curb corners are rounded with radius ``CURB_R``;
* pedestrian crossings span ``CROSS_NEAR .. CROSS_FAR`` along every arm, across the full road;
* lane segments end (stop line) at ``LANE_END`` m; inside that radius connector lanes link every
  incoming lane to the outgoing lanes (straight: same lane; right turns from the outer lane, left
  turns from the inner lane; at corners every lane may turn);
* sidewalks are a ``SIDEWALK_W`` m band around the drivable area.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LANE_W = 3.5
LANES_PER_DIR = 2
HALF_ROAD = LANE_W * LANES_PER_DIR
CURB_R = 4.0
CROSS_NEAR = 12.0
CROSS_FAR = 15.0
LANE_END = 16.0
SIDEWALK_W = 3.0
#: Lateral offset of the pedestrian walking line from the road centre.
PED_LATERAL = HALF_ROAD + SIDEWALK_W / 2
#: Along-arm position of the crossing's walking line.
PED_ALONG = (CROSS_NEAR + CROSS_FAR) / 2


@dataclass
class Lane:
    """A directed lane centreline (M, 2) in the local frame with its successor lane ids."""

    id: str
    centerline: np.ndarray
    successors: list[str] = field(default_factory=list)
    #: "segment" (between intersections) or "connector" (inside an intersection).
    kind: str = "segment"
    #: Lane index within its direction: 0 inner (next to the centre line), 1 outer.
    index: int = 0
    #: For connectors: "straight", "left" or "right".
    turn: str = "straight"

    def __post_init__(self) -> None:
        d = np.diff(self.centerline, axis=0)
        self.seg_len = np.hypot(d[:, 0], d[:, 1])
        self.length = float(self.seg_len.sum())


@dataclass
class Town:
    """A generated town: graph, lanes, pedestrian graph, map geometry and the local->global pose."""

    nodes: np.ndarray  # (N, 2) intersection centres
    edges: list[tuple[int, int]]  # undirected road edges (a < b)
    lanes: dict[str, Lane]
    ped_nodes: np.ndarray  # (P, 2)
    ped_edges: dict[int, list[tuple[int, np.ndarray]]]  # node -> [(other, polyline (K, 2))]
    crossing_pairs: set[tuple[int, int]]  # pedestrian edges (i, j) that cross a road
    lane_dividers: list[np.ndarray]
    center_lines: list[np.ndarray]  # subset of lane dividers painted as solid centre lines
    dashed_lines: list[np.ndarray]  # subset painted dashed
    stop_lines: list[np.ndarray]  # (2, 2) segments
    road_boundaries: list[np.ndarray]
    ped_crossings: list[np.ndarray]  # (4, 2) polygons
    crossing_dirs: list[np.ndarray]  # (2,) road direction at each crossing
    drivable_pieces: list[np.ndarray]
    drivable: object  # shapely geometry (union)
    sidewalk: object  # shapely geometry (the band around drivable)
    bounds: tuple[float, float, float, float]  # x0, y0, x1, y1 of the whole ground
    local2global: np.ndarray  # (4, 4)
    location: str
    node_arms: list[list[np.ndarray]]  # per node the unit directions of its arms

    def vector_map(self) -> dict:
        """The map in the documented vector format (docs/DESIGN.md), in the **global** frame."""
        m = self.local2global

        def g(poly: np.ndarray) -> list[list[float]]:
            p = np.asarray(poly, dtype=np.float64)
            out = p @ m[:2, :2].T + m[:2, 3]
            return [[round(float(x), 3), round(float(y), 3)] for x, y in out]

        return {
            "format": "uniad-vector-map",
            "version": 1,
            "location": self.location,
            "lane_dividers": [g(p) for p in self.lane_dividers],
            "road_boundaries": [g(p) for p in self.road_boundaries],
            "ped_crossings": [g(p) for p in self.ped_crossings],
            "drivable_area": [g(p) for p in self.drivable_pieces],
            "lanes": [
                {"id": ln.id, "centerline": g(ln.centerline), "successors": list(ln.successors)}
                for ln in self.lanes.values()
            ],
        }


def _perp(d: np.ndarray) -> np.ndarray:
    """Unit vector to the right of direction ``d``."""
    return np.array([d[1], -d[0]])


def _bezier(p0: np.ndarray, c: np.ndarray, p2: np.ndarray, n: int = 12) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t**2 * p2


def _choose_edges(rng: np.random.Generator, nx: int, ny: int) -> list[tuple[int, int]]:
    """Grid edges with a few removed, keeping the graph connected and every degree >= 2."""

    def idx(i: int, j: int) -> int:
        return j * nx + i

    edges = []
    for j in range(ny):
        for i in range(nx):
            if i + 1 < nx:
                edges.append((idx(i, j), idx(i + 1, j)))
            if j + 1 < ny:
                edges.append((idx(i, j), idx(i, j + 1)))
    n = nx * ny
    order = rng.permutation(len(edges))
    n_remove = int(rng.integers(1, max(2, len(edges) // 5)))
    kept = set(edges)
    removed = 0
    for k in order:
        if removed >= n_remove:
            break
        e = edges[int(k)]
        trial = kept - {e}
        deg = np.zeros(n, int)
        for a, b in trial:
            deg[a] += 1
            deg[b] += 1
        if deg.min() < 2:
            continue
        # connectivity
        adj: dict[int, list[int]] = {i: [] for i in range(n)}
        for a, b in trial:
            adj[a].append(b)
            adj[b].append(a)
        seen = {0}
        stack = [0]
        while stack:
            u = stack.pop()
            for v in adj[u]:
                if v not in seen:
                    seen.add(v)
                    stack.append(v)
        if len(seen) < n:
            continue
        kept = trial
        removed += 1
    return sorted(kept)


def build_town(rng: np.random.Generator, location: str) -> Town:
    """A random town for ``rng``: 3-4 x 3-4 intersections, 60-95 m apart, a few edges removed."""
    from shapely.geometry import LineString, MultiPolygon, Polygon, box
    from shapely.ops import unary_union

    nx = int(rng.integers(3, 5))
    ny = int(rng.integers(3, 5))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(60.0, 95.0, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(60.0, 95.0, ny - 1))])
    nodes = np.array([[xs[i], ys[j]] for j in range(ny) for i in range(nx)], dtype=np.float64)
    edges = _choose_edges(rng, nx, ny)
    n = len(nodes)
    arms: list[list[np.ndarray]] = [[] for _ in range(n)]
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        d = nodes[b] - nodes[a]
        d /= np.linalg.norm(d)
        arms[a].append(d)
        arms[b].append(-d)
        nbrs[a].append(b)
        nbrs[b].append(a)

    # --- drivable area -----------------------------------------------------------------------
    pieces: list = []
    for a, b in edges:
        pa, pb = nodes[a], nodes[b]
        d = (pb - pa) / np.linalg.norm(pb - pa)
        r = _perp(d) * HALF_ROAD
        pieces.append(Polygon([pa + r, pb + r, pb - r, pa - r]))
    node_pieces = []
    for k in range(n):
        c = nodes[k]
        ext = HALF_ROAD + CURB_R + 2.0
        rects = [box(c[0] - HALF_ROAD, c[1] - HALF_ROAD, c[0] + HALF_ROAD, c[1] + HALF_ROAD)]
        for d in arms[k]:
            r = _perp(d) * HALF_ROAD
            rects.append(Polygon([c + r, c + d * ext + r, c + d * ext - r, c - r]))
        local = unary_union(rects)
        closed = local.buffer(CURB_R, join_style="mitre").buffer(-CURB_R, quad_segs=6)
        closed = closed.intersection(
            box(c[0] - ext + 1.0, c[1] - ext + 1.0, c[0] + ext - 1.0, c[1] + ext - 1.0)
        ).union(
            local.intersection(box(c[0] - ext + 1, c[1] - ext + 1, c[0] + ext - 1, c[1] + ext - 1))
        )
        closed = closed.simplify(0.01)
        node_pieces.append(closed)
    drivable = unary_union(pieces + node_pieces).simplify(0.01)
    drivable_pieces = [np.asarray(p.exterior.coords)[:-1] for p in pieces] + [
        np.asarray(g.exterior.coords)[:-1]
        for p in node_pieces
        for g in (p.geoms if isinstance(p, MultiPolygon) else [p])
    ]
    sidewalk = drivable.buffer(SIDEWALK_W, quad_segs=6).difference(drivable)

    # --- road boundaries: the rings of the drivable area, cut into pieces of <= 60 m -----------
    rings = []
    geoms = drivable.geoms if isinstance(drivable, MultiPolygon) else [drivable]
    for g in geoms:
        rings.append(np.asarray(g.exterior.coords))
        rings.extend(np.asarray(i.coords) for i in g.interiors)
    road_boundaries = []
    for ring in rings:
        line = LineString(ring)
        total = line.length
        k = max(1, int(math.ceil(total / 60.0)))
        for i in range(k):
            s0, s1 = total * i / k, total * (i + 1) / k
            pts = [line.interpolate(s0).coords[0]]
            dists = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ring, axis=0).T))])
            for p, s in zip(ring, dists, strict=True):
                if s0 < s < s1:
                    pts.append(tuple(p))
            pts.append(line.interpolate(s1).coords[0])
            road_boundaries.append(np.asarray(pts))

    # --- lanes -------------------------------------------------------------------------------
    lanes: dict[str, Lane] = {}
    center_lines, dashed_lines, stop_lines = [], [], []
    incoming: dict[int, list[tuple[str, np.ndarray, int]]] = {k: [] for k in range(n)}
    outgoing: dict[int, list[tuple[str, np.ndarray, int]]] = {k: [] for k in range(n)}
    for a, b in edges:
        for u, v in ((a, b), (b, a)):
            pu, pv = nodes[u], nodes[v]
            d = (pv - pu) / np.linalg.norm(pv - pu)
            for li in range(LANES_PER_DIR):
                off = _perp(d) * (LANE_W * (li + 0.5))
                p0 = pu + d * LANE_END + off
                p1 = pv - d * LANE_END + off
                m = max(2, int(np.linalg.norm(p1 - p0) // 5) + 1)
                cl = np.linspace(p0, p1, m)
                lid = f"s{u}-{v}-{li}"
                lanes[lid] = Lane(lid, cl, kind="segment", index=li)
                incoming[v].append((lid, d, li))
                outgoing[u].append((lid, d, li))
            # paint: dashed line between the lanes of this direction, stop line at v
            off = _perp(d) * LANE_W
            dashed_lines.append(np.array([pu + d * LANE_END + off, pv - d * LANE_END + off]))
            r0 = pv - d * LANE_END
            stop_lines.append(np.array([r0, r0 + _perp(d) * HALF_ROAD]))
        pa, pb = nodes[a], nodes[b]
        d = (pb - pa) / np.linalg.norm(pb - pa)
        center_lines.append(np.array([pa + d * LANE_END, pb - d * LANE_END]))
    for k in range(n):
        for lid_in, d_in, li in incoming[k]:
            cands = []
            for lid_out, d_out, lo in outgoing[k]:
                if float(d_in @ d_out) < -0.5:
                    continue  # no U-turns
                cross = float(d_in[0] * d_out[1] - d_in[1] * d_out[0])
                turn = "straight" if abs(cross) < 0.5 else ("left" if cross > 0 else "right")
                cands.append((lid_out, d_out, lo, turn))
            ok = [
                c
                for c in cands
                if (c[3] == "straight" and c[2] == li)
                or (c[3] == "right" and li == LANES_PER_DIR - 1 and c[2] == li)
                or (c[3] == "left" and li == 0 and c[2] == 0)
            ]
            if not ok:  # e.g. a corner: every lane turns into the same lane index
                ok = [c for c in cands if c[2] == li]
            for lid_out, d_out, _lo, turn in ok:
                p0 = lanes[lid_in].centerline[-1]
                p2 = lanes[lid_out].centerline[0]
                if turn == "straight":
                    cl = np.linspace(p0, p2, 8)
                else:
                    # control point: intersection of the incoming and outgoing lines
                    mat = np.stack([d_in, -d_out], axis=1)
                    t = np.linalg.solve(mat, p2 - p0)
                    cl = _bezier(p0, p0 + d_in * t[0], p2, 14)
                cid = f"c{lid_in[1:]}>{lid_out[1:]}"
                lanes[cid] = Lane(cid, cl, [lid_out], kind="connector", index=li, turn=turn)
                lanes[lid_in].successors.append(cid)

    # --- crossings and pedestrian graph ------------------------------------------------------
    ped_crossings, crossing_dirs = [], []
    ped_nodes: list[np.ndarray] = []
    ped_index: dict[tuple[int, int, int], int] = {}

    def arm_key(d: np.ndarray) -> int:
        return int(round((math.atan2(d[1], d[0]) % (2 * math.pi)) / (math.pi / 2))) % 4

    def pnode(k: int, d: np.ndarray, s: int) -> int:
        key = (k, arm_key(d), s)
        if key not in ped_index:
            ped_index[key] = len(ped_nodes)
            ped_nodes.append(nodes[k] + d * PED_ALONG + _perp(d) * s * PED_LATERAL)
        return ped_index[key]

    ped_edges: dict[int, list[tuple[int, np.ndarray]]] = {}
    crossing_pairs: set[tuple[int, int]] = set()

    def link(i: int, j: int, via: list[np.ndarray] | None = None) -> None:
        poly = np.array([ped_nodes[i], *(via or []), ped_nodes[j]])
        ped_edges.setdefault(i, []).append((j, poly))
        ped_edges.setdefault(j, []).append((i, poly[::-1].copy()))

    for k in range(n):
        c = nodes[k]
        have = {arm_key(d) for d in arms[k]}
        for d in arms[k]:
            p = _perp(d)
            q0, q1 = c + d * CROSS_NEAR, c + d * CROSS_FAR
            ped_crossings.append(
                np.array(
                    [q0 + p * HALF_ROAD, q1 + p * HALF_ROAD, q1 - p * HALF_ROAD, q0 - p * HALF_ROAD]
                )
            )
            crossing_dirs.append(d.copy())
            i, j = pnode(k, d, 1), pnode(k, d, -1)
            link(i, j)
            crossing_pairs.update({(i, j), (j, i)})
        for d in arms[k]:
            for s in (1, -1):
                d2 = _perp(d) * s  # the quadrant side of this ped node
                if arm_key(d2) in have:
                    s2 = 1 if float(_perp(d2) @ d) > 0 else -1
                    corner = (
                        c
                        + (d + d2) * (HALF_ROAD + CURB_R)
                        - (d + d2) / math.sqrt(2) * (CURB_R - SIDEWALK_W / 2)
                    )
                    i, j = pnode(k, d, s), pnode(k, d2, s2)
                    if i < j:
                        link(i, j, [corner])
                else:
                    # no arm on this side: walk straight along the curb to the opposite arm
                    dm = -d
                    if arm_key(dm) in have:
                        s2 = 1 if float(_perp(dm) @ d2) > 0 else -1
                        i, j = pnode(k, d, s), pnode(k, dm, s2)
                        if i < j:
                            link(i, j)
    for a, b in edges:
        d = (nodes[b] - nodes[a]) / np.linalg.norm(nodes[b] - nodes[a])
        for s in (1, -1):
            link(pnode(a, d, s), pnode(b, -d, -s))

    lane_dividers = center_lines + dashed_lines
    margin = 40.0
    bounds = (
        float(nodes[:, 0].min() - margin),
        float(nodes[:, 1].min() - margin),
        float(nodes[:, 0].max() + margin),
        float(nodes[:, 1].max() + margin),
    )
    theta = float(rng.uniform(-math.pi, math.pi))
    offset = rng.uniform(-2000.0, 2000.0, 2)
    l2g = np.eye(4)
    l2g[:2, :2] = [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]
    l2g[:2, 3] = offset
    return Town(
        nodes=nodes,
        edges=edges,
        lanes=lanes,
        ped_nodes=np.asarray(ped_nodes),
        ped_edges=ped_edges,
        crossing_pairs=crossing_pairs,
        lane_dividers=lane_dividers,
        center_lines=center_lines,
        dashed_lines=dashed_lines,
        stop_lines=stop_lines,
        road_boundaries=road_boundaries,
        ped_crossings=ped_crossings,
        crossing_dirs=crossing_dirs,
        drivable_pieces=drivable_pieces,
        drivable=drivable,
        sidewalk=sidewalk,
        bounds=bounds,
        local2global=l2g,
        location=location,
        node_arms=arms,
    )
