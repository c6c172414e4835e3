"""Agents and their simulation in a town (local frame).

Vehicles (cars, trucks, buses, bicycles) follow a route of lane centrelines with a kinematic
unicycle model steered by pure pursuit, and an Intelligent Driver Model (IDM) for the speed: they
keep distance to whatever is on their path ahead (vehicles, pedestrians, the ego), yield to each
other with a fixed priority when two would block each other, and sometimes stop at a stop line for
a moment. Pedestrians walk the sidewalk graph and cross at the crossings; some stand. Parked
vehicles and traffic cones stand still. The ego is a vehicle with its own route choice that turns
left, right or goes straight at every intersection.

The simulation runs at ``DT`` s and records a keyframe every ``STEP_S`` s.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from uniad.conventions import STEP_S
from uniad.world.town import HALF_ROAD, LANE_W, SIDEWALK_W, Town

DT = 0.1
WARMUP_S = 2.0
#: Ego size (w, l, h): a compact car like the nuScenes Renault Zoe.
EGO_SIZE = (1.73, 4.08, 1.56)

#: (class, w range, l range, h range, speed range m/s)
_VEHICLE_SPECS = {
    "car": ((1.7, 2.0), (4.0, 4.9), (1.45, 1.75), (7.0, 11.5)),
    "truck": ((2.3, 2.6), (6.0, 9.0), (2.8, 3.5), (6.0, 9.0)),
    "bus": ((2.5, 2.65), (10.0, 12.0), (3.0, 3.4), (5.5, 8.5)),
    "bicycle": ((0.55, 0.7), (1.65, 1.85), (1.6, 1.8), (3.5, 5.5)),
}


@dataclass
class Agent:
    """One agent. Pose is the box centre on the ground (x, y) and heading ``yaw`` (local frame)."""

    id: int
    cls: str
    size: tuple[float, float, float]  # w, l, h
    x: float
    y: float
    yaw: float
    v: float = 0.0
    v0: float = 0.0
    mode: str = "static"  # "vehicle", "ped", "static"
    attr: str = ""  # vehicle.parked, pedestrian.standing, ...
    colour: tuple[int, int, int] = (128, 128, 128)
    # vehicle route state
    route: list[str] = field(default_factory=list)
    pts: np.ndarray | None = None
    cum: np.ndarray | None = None
    s: float = 0.0
    stop_s: float = -1.0
    stop_wait: float = 0.0
    # pedestrian state
    ped_node: int = -1
    ped_prev: int = -1
    ped_poly: np.ndarray | None = None
    ped_cum: np.ndarray | None = None
    ped_s: float = 0.0
    starts: list = field(default_factory=list)  # arc length where each route lane starts
    hold: str = ""  # the connector lane this vehicle has reserved
    pl: list = field(default_factory=list)  # the path as Python lists (fast scalar lookups)
    cl: list = field(default_factory=list)
    ped_pl: list = field(default_factory=list)
    ped_cl: list = field(default_factory=list)
    lat: float = 0.0  # sideways offset from the walking line
    ox: float = 0.0  # current offset vector from the walking line
    oy: float = 0.0


@dataclass
class Recording:
    """What the simulation recorded at the keyframes.

    ``ego``: (T, 4) x, y, yaw, v of the ego reference point (ground, rear of the ego frame);
    ``agents``: the agent list (static properties); ``states``: (T, A, 4) x, y, yaw, v per agent.
    """

    ego: np.ndarray
    agents: list[Agent]
    states: np.ndarray
    times_s: np.ndarray
    ego_turns: list[str]


def _path_from(town: Town, route: list[str]) -> tuple[np.ndarray, np.ndarray]:
    pts = [town.lanes[route[0]].centerline]
    for lid in route[1:]:
        pts.append(town.lanes[lid].centerline[1:])
    p = np.concatenate(pts, axis=0)
    seg = np.hypot(*np.diff(p, axis=0).T)
    return p, np.concatenate([[0.0], np.cumsum(seg)])


def _interp(pts: list[list[float]], cum: list[float], s: float) -> tuple[float, float, float]:
    """Point (x, y) and heading at arc length ``s`` of a polyline given as Python lists."""
    n = len(pts)
    s = min(max(s, 0.0), cum[-1])
    i = min(max(bisect.bisect_right(cum, s) - 1, 0), n - 2)
    (x0, y0), (x1, y1) = pts[i], pts[i + 1]
    t = (s - cum[i]) / max(cum[i + 1] - cum[i], 1e-9)
    return x0 + t * (x1 - x0), y0 + t * (y1 - y0), math.atan2(y1 - y0, x1 - x0)


def _connector_conflicts(town: Town, max_clearance: float = 6.0) -> dict[str, dict[str, float]]:
    """Per connector lane: {other connector of the same intersection: closest distance (m)}.

    Only pairs closer than ``max_clearance`` are listed, and never two connectors from the same
    lane (their vehicles follow each other, which the IDM handles). Two vehicles conflict on a pair
    when the distance is below half their widths summed plus ``CONFLICT_MARGIN``.
    """
    by_node: dict[str, list[str]] = {}
    for lid, ln in town.lanes.items():
        if ln.kind == "connector":
            node = lid[1:].split(">")[0].split("-")[1]  # c<u>-<v>-<k>>...: the node is v
            by_node.setdefault(node, []).append(lid)
    out: dict[str, dict[str, float]] = {lid: {} for ids in by_node.values() for lid in ids}
    for ids in by_node.values():
        dense = {}
        for lid in ids:
            c = town.lanes[lid].centerline
            t = np.linspace(0, 1, 4)[:-1, None]
            dense[lid] = np.concatenate(
                [c[i] + t * (c[i + 1] - c[i]) for i in range(len(c) - 1)] + [c[-1:]]
            )
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                if a.split(">")[0] == b.split(">")[0]:
                    continue
                d = float(
                    np.hypot(*(dense[a][:, None, :] - dense[b][None]).transpose(2, 0, 1)).min()
                )
                if d < max_clearance:
                    out[a][b] = d
                    out[b][a] = d
    return out


#: Extra clearance (m) beyond the two half widths for two vehicles on connector lanes.
CONFLICT_MARGIN = 1.3


class Simulator:
    """Owns the agents of one scene and advances them by ``DT``."""

    def __init__(self, town: Town, rng: np.random.Generator) -> None:
        self.town = town
        self.rng = rng
        self.agents: list[Agent] = []
        self.ego_turns: list[str] = []
        self._n_steps = 0
        self._cached_leaders: list[tuple[float, float, int]] | None = None
        self.conflicts = _connector_conflicts(town)
        #: connector id -> ids of the vehicles holding it (reserved to drive through)
        self.holders: dict[str, set[int]] = {}
        #: connector id -> {vehicle id: step of its request} of the vehicles waiting for it
        self.requests: dict[str, dict[int, int]] = {}
        self._spawn()
        self._width = {a.id: a.size[0] for a in [self.ego, *self.agents]}

    # --- routes ------------------------------------------------------------------------------
    def _choose_next(self, a: Agent, is_ego: bool) -> None:
        """Append the next lane(s) to a vehicle's route (a connector and the segment after it)."""
        last = self.town.lanes[a.route[-1]]
        succ = list(last.successors)
        if is_ego and last.kind == "segment":
            # the ego picks a turn type uniformly among those available
            turns = sorted({self.town.lanes[c].turn for c in succ})
            want = turns[int(self.rng.integers(len(turns)))]
            succ = [c for c in succ if self.town.lanes[c].turn == want]
        nxt = succ[int(self.rng.integers(len(succ)))]
        a.route.append(nxt)
        if self.town.lanes[nxt].kind == "connector":
            if is_ego:
                self.ego_turns.append(self.town.lanes[nxt].turn)
            a.route.append(self.town.lanes[nxt].successors[0])
            # maybe a stop at the end of the segment before this connector
            if a.stop_s < 0 and self.rng.random() < (0.15 if is_ego else 0.25):
                a.stop_s = -2.0  # resolved to an s value by _extend

    def _starts(self, route: list[str]) -> list[float]:
        """Arc length at which each lane of ``route`` starts on the concatenated path."""
        out, acc = [], 0.0
        for lid in route:
            out.append(acc)
            acc += self.town.lanes[lid].length
        return out

    def _intersection_gap(self, a: Agent) -> float:
        """Reserve the next connector of ``a`` near its stop line; the gap to wait at, or 1e9.

        A vehicle within 10 m of the stop line requests its connector and takes it when no
        conflicting connector is held by another vehicle and no conflicting request is older
        (first come, first served); it keeps it until its rear has left the connector.
        """
        lanes = self.town.lanes
        if a.hold:
            if a.hold in a.route:
                j = a.route.index(a.hold)
                end = a.starts[j] + lanes[a.hold].length
                if a.s - a.size[1] / 2 > end:
                    self.holders[a.hold].discard(a.id)
                    a.hold = ""
            else:
                self.holders[a.hold].discard(a.id)
                a.hold = ""
        i = bisect.bisect_right(a.starts, a.s) - 1
        cur = a.route[i]
        if lanes[cur].kind == "connector":
            if a.hold != cur:  # e.g. spawned inside an intersection: take it
                self._take(a, cur)
            return 1e9
        if i + 1 >= len(a.route):
            return 1e9
        nxt = a.route[i + 1]
        gap = a.starts[i + 1] - a.s - a.size[1] / 2
        if a.hold == nxt or gap > 10.0:
            return 1e9
        req = self.requests.setdefault(nxt, {})
        mine = req.setdefault(a.id, self._n_steps)
        w_me = a.size[0]
        for c, dist in self.conflicts.get(nxt, {}).items():
            for other in self.holders.get(c, ()):
                if dist < (w_me + self._width[other]) / 2 + CONFLICT_MARGIN:
                    return gap
            # first come, first served: an older request for a conflicting connector goes first
            for other, t in self.requests.get(c, {}).items():
                if (t, other) < (mine, a.id) and dist < (
                    w_me + self._width[other]
                ) / 2 + CONFLICT_MARGIN:
                    return gap
        if a.hold:  # still holding the previous connector (long vehicle): wait for it to clear
            return gap
        self._take(a, nxt)
        return 1e9

    def _take(self, a: Agent, lid: str) -> None:
        self.requests.get(lid, {}).pop(a.id, None)
        if a.hold:
            self.holders[a.hold].discard(a.id)
        a.hold = lid
        self.holders.setdefault(lid, set()).add(a.id)

    def _extend(self, a: Agent, is_ego: bool) -> None:
        while a.cum is None or a.cum[-1] - a.s < 80.0:
            old_len = 0.0 if a.cum is None else float(a.cum[-1])
            n_before = len(a.route)
            self._choose_next(a, is_ego)
            a.pts, a.cum = _path_from(self.town, a.route)
            a.pl, a.cl = a.pts.tolist(), a.cum.tolist()
            a.starts = self._starts(a.route)
            if a.stop_s == -2.0:
                # stop line = start of the new connector = end of the previous segment
                a.stop_s = old_len if n_before > 0 else -1.0
                a.stop_wait = float(self.rng.uniform(1.0, 2.5))
        # drop lanes far behind to keep the path short
        while len(a.route) > 3:
            first = self.town.lanes[a.route[0]].length
            if a.s - first < 30.0:
                break
            a.route.pop(0)
            a.s -= first
            if a.stop_s >= 0:
                a.stop_s -= first
            a.pts, a.cum = _path_from(self.town, a.route)
            a.pl, a.cl = a.pts.tolist(), a.cum.tolist()
            a.starts = self._starts(a.route)
            a.starts = self._starts(a.route)

    # --- spawning ----------------------------------------------------------------------------
    def _colour(self, cls: str) -> tuple[int, int, int]:
        rng = self.rng
        if cls == "traffic_cone":
            return (
                int(rng.integers(230, 256)),
                int(rng.integers(90, 140)),
                int(rng.integers(0, 40)),
            )
        if cls == "bus":
            palette = [(200, 40, 40), (230, 200, 40), (40, 90, 180), (235, 235, 235), (40, 140, 80)]
        elif cls == "truck":
            palette = [
                (235, 235, 235),
                (120, 120, 125),
                (200, 120, 40),
                (60, 80, 160),
                (170, 30, 30),
            ]
        elif cls == "pedestrian":
            palette = [(200, 60, 60), (60, 90, 200), (220, 220, 220), (40, 40, 40), (80, 160, 80)]
        else:
            palette = [
                (235, 235, 235),
                (25, 25, 28),
                (130, 130, 135),
                (180, 30, 30),
                (30, 60, 150),
                (190, 190, 195),
                (90, 60, 40),
                (40, 110, 60),
                (220, 180, 40),
                (100, 20, 30),
            ]
        c = np.asarray(palette[int(rng.integers(len(palette)))], float)
        c = np.clip(c * rng.uniform(0.85, 1.15) + rng.normal(0, 8, 3), 0, 255)
        return (int(c[0]), int(c[1]), int(c[2]))

    def _new(self, cls: str, mode: str, **kw: object) -> Agent:
        rng = self.rng
        if cls in _VEHICLE_SPECS:
            wr, lr, hr, vr = _VEHICLE_SPECS[cls]
            size = (rng.uniform(*wr), rng.uniform(*lr), rng.uniform(*hr))
            v0 = rng.uniform(*vr)
        elif cls == "pedestrian":
            size = (rng.uniform(0.5, 0.75), rng.uniform(0.5, 0.8), rng.uniform(1.55, 1.9))
            v0 = rng.uniform(0.9, 1.6)
        else:  # traffic_cone
            size = (rng.uniform(0.35, 0.45), rng.uniform(0.35, 0.45), rng.uniform(0.6, 0.8))
            v0 = 0.0
        a = Agent(
            id=len(self.agents) + 1,
            cls=cls,
            size=tuple(float(s) for s in size),  # type: ignore[arg-type]
            x=0.0,
            y=0.0,
            yaw=0.0,
            v0=float(v0),
            mode=mode,
            colour=self._colour(cls),
        )
        for k, v in kw.items():
            setattr(a, k, v)
        self.agents.append(a)
        return a

    def _spawn(self) -> None:
        rng, town = self.rng, self.town
        segs = [ln for ln in town.lanes.values() if ln.kind == "segment"]
        # ego
        ego_lane = segs[int(rng.integers(len(segs)))]
        self.ego = Agent(0, "ego", EGO_SIZE, 0.0, 0.0, 0.0, mode="vehicle")
        self.ego.v0 = float(rng.uniform(7.0, 10.0))
        self.ego.route = [ego_lane.id]
        self.ego.s = ego_lane.length * float(rng.uniform(0.1, 0.5))
        self._extend(self.ego, True)
        self.ego.x, self.ego.y, self.ego.yaw = _interp(self.ego.pl, self.ego.cl, self.ego.s)
        self.ego.v = self.ego.v0 * 0.8
        ego_xy = np.array([self.ego.x, self.ego.y])
        # moving vehicles
        for ln in segs:
            n = int(rng.poisson(ln.length / 40.0))
            if n == 0:
                continue
            ss = np.sort(rng.uniform(0.0, ln.length, n))
            last = -1e9
            for s in ss:
                if s - last < 12.0:
                    continue
                p = ln.centerline[0] + (ln.centerline[-1] - ln.centerline[0]) * (s / ln.length)
                if np.linalg.norm(p - ego_xy) < 15.0:
                    continue
                last = s
                r = rng.random()
                cls = (
                    "car" if r < 0.74 else "truck" if r < 0.84 else "bus" if r < 0.9 else "bicycle"
                )
                if cls == "bicycle" and ln.index == 0:
                    cls = "car"
                a = self._new(cls, "vehicle", route=[ln.id], s=float(s))
                self._extend(a, False)
                a.x, a.y, a.yaw = _interp(a.pl, a.cl, a.s)
                a.v = a.v0 * float(rng.uniform(0.5, 1.0))
                a.attr = "cycle.with_rider" if cls == "bicycle" else "vehicle.moving"
        # parked vehicles beyond the sidewalk, parallel to the road
        off = HALF_ROAD + SIDEWALK_W + 1.4
        for a_i, b_i in town.edges:
            pa, pb = town.nodes[a_i], town.nodes[b_i]
            length = float(np.linalg.norm(pb - pa))
            d = (pb - pa) / length
            perp = np.array([d[1], -d[0]])
            for side in (1.0, -1.0):
                s = 22.0
                while s < length - 22.0:
                    if rng.random() < 0.25:
                        cls = "car" if rng.random() < 0.85 else "truck"
                        a = self._new(cls, "static", attr="vehicle.parked")
                        p = pa + d * s + perp * side * (off + (a.size[0] - 1.8) / 2)
                        a.x, a.y = float(p[0]), float(p[1])
                        a.yaw = math.atan2(d[1], d[0]) + (0.0 if rng.random() < 0.5 else math.pi)
                        s += a.size[1] + rng.uniform(1.0, 3.0)
                    else:
                        s += rng.uniform(4.0, 9.0)
        # traffic cones on the curb side of the sidewalk, in small groups
        for _ in range(int(rng.integers(4, 9))):
            a_i, b_i = town.edges[int(rng.integers(len(town.edges)))]
            pa, pb = town.nodes[a_i], town.nodes[b_i]
            length = float(np.linalg.norm(pb - pa))
            d = (pb - pa) / length
            perp = np.array([d[1], -d[0]]) * (1.0 if rng.random() < 0.5 else -1.0)
            s0 = rng.uniform(20.0, max(21.0, length - 30.0))
            for k in range(int(rng.integers(2, 6))):
                p = pa + d * (s0 + 1.8 * k) + perp * (HALF_ROAD + 0.6)
                self._new(
                    "traffic_cone",
                    "static",
                    x=float(p[0]),
                    y=float(p[1]),
                    yaw=float(rng.uniform(0, math.pi)),
                )
        # pedestrians on the sidewalk graph
        for i, outs in town.ped_edges.items():
            for j, poly in outs:
                if j < i:
                    continue
                length = float(np.hypot(*np.diff(poly, axis=0).T).sum())
                for _ in range(int(rng.poisson(length / 40.0))):
                    standing = rng.random() < 0.2 and (i, j) not in town.crossing_pairs
                    a = self._new(
                        "pedestrian",
                        "static" if standing else "ped",
                        attr="pedestrian.standing" if standing else "pedestrian.moving",
                    )
                    fwd = rng.random() < 0.5
                    a.ped_prev, a.ped_node = (i, j) if fwd else (j, i)
                    a.ped_poly = poly if fwd else poly[::-1].copy()
                    a.ped_cum = np.concatenate(
                        [[0.0], np.cumsum(np.hypot(*np.diff(a.ped_poly, axis=0).T))]
                    )
                    a.ped_pl, a.ped_cl = a.ped_poly.tolist(), a.ped_cum.tolist()
                    a.ped_s = float(rng.uniform(0, length))
                    x, y, yaw = _interp(a.ped_pl, a.ped_cl, a.ped_s)
                    # stay off the walking line a little so pedestrians do not overlap
                    lat = float(rng.uniform(-0.8, 0.8))
                    a.ox, a.oy = -math.sin(yaw) * lat, math.cos(yaw) * lat
                    a.x, a.y, a.yaw = x + a.ox, y + a.oy, yaw
                    a.v = 0.0 if standing else a.v0
                    a.lat = lat
                    if standing:
                        a.yaw = float(rng.uniform(-math.pi, math.pi))

    # --- stepping ----------------------------------------------------------------------------
    def _leaders(
        self, movers: list[Agent], everyone: list[Agent]
    ) -> list[tuple[float, float, int]]:
        """Per mover: (gap m, leader speed along the path, leader index in ``everyone`` or -1)."""
        pos = np.array([[a.x, a.y] for a in everyone])
        rad = np.array(
            [min(a.size[0], a.size[1]) / 2 if a.cls != "pedestrian" else 0.4 for a in everyone]
        )
        half_len = np.array([a.size[1] / 2 for a in everyone])
        speeds = np.array([a.v for a in everyone])
        yaws = np.array([a.yaw for a in everyone])
        out = []
        # candidates in front of each mover (one vectorised test for all)
        mp_ = np.array([[a.x, a.y, a.yaw] for a in movers])
        rel = pos[None] - mp_[:, None, :2]
        cy, sy = np.cos(mp_[:, 2])[:, None], np.sin(mp_[:, 2])[:, None]
        fwd = rel[..., 0] * cy + rel[..., 1] * sy
        side = -rel[..., 0] * sy + rel[..., 1] * cy
        cand_all = (fwd > -2.0) & (fwd < 45.0) & (np.abs(side) < 30.0)
        for m_i, a in enumerate(movers):
            best = (1e9, 0.0, -1)
            i0 = int(np.searchsorted(a.cum, a.s, side="right") - 1)
            i0 = max(i0, 0)
            i1 = int(np.searchsorted(a.cum, a.s + 40.0)) + 1
            seg_a = a.pts[i0 : i1 + 1]
            if len(seg_a) >= 2:
                idx = np.nonzero(cand_all[m_i])[0]
                if len(idx):
                    p0, p1 = seg_a[:-1], seg_a[1:]
                    d = p1 - p0
                    ll = np.maximum((d**2).sum(1), 1e-9)
                    q = pos[idx]
                    t = np.clip(((q[:, None, :] - p0[None]) * d[None]).sum(-1) / ll[None], 0, 1)
                    proj = p0[None] + t[..., None] * d[None]
                    dist = np.hypot(*(q[:, None, :] - proj).transpose(2, 0, 1))
                    k = dist.argmin(1)
                    dmin = dist[np.arange(len(idx)), k]
                    s_on = a.cum[i0 + k] + t[np.arange(len(idx)), k] * np.sqrt(ll[k])
                    for n, j in enumerate(idx):
                        o = everyone[j]
                        if o is a:
                            continue
                        if dmin[n] > a.size[0] / 2 + rad[j] + 0.5:
                            continue
                        ds = s_on[n] - a.s
                        if ds <= 0.5:
                            continue
                        gap = ds - a.size[1] / 2 - (half_len[j] if o.cls != "pedestrian" else 0.4)
                        if gap < best[0]:
                            heading = math.atan2(
                                *(a.pts[min(i0 + k[n] + 1, len(a.pts) - 1)] - a.pts[i0 + k[n]])[
                                    ::-1
                                ]
                            )
                            vl = speeds[j] * math.cos(yaws[j] - heading)
                            best = (float(gap), float(vl), int(j))
            if a.stop_s >= 0 and a.stop_s > a.s:
                gap = a.stop_s - a.s - a.size[1] / 2
                if gap < best[0]:
                    best = (gap, 0.0, -2)
            out.append(best)
        return out

    def _crossing_busy(self, poly: np.ndarray, movers: list[Agent]) -> bool:
        """Whether a vehicle is on, or about to reach, the crossing segment ``poly`` (2, 2)."""
        p0, p1 = poly[0], poly[-1]
        d = p1 - p0
        ll = float(d @ d)
        for m in movers:
            q = np.array([m.x, m.y])
            t = min(1.0, max(0.0, float((q - p0) @ d) / ll))
            dist = float(np.hypot(*(p0 + t * d - q)))
            if dist < m.size[1] / 2 + 1.5 + m.v * 1.5:
                return True
        return False

    def _project(self, a: Agent) -> None:
        """Set ``a.s`` to the projection of the agent's position onto its path near ``a.s``."""
        i0 = max(int(np.searchsorted(a.cum, a.s, side="right") - 3), 0)
        i1 = min(int(np.searchsorted(a.cum, a.s + 5.0)) + 2, len(a.pts) - 1)
        p0, p1 = a.pts[i0:i1], a.pts[i0 + 1 : i1 + 1]
        d = p1 - p0
        ll = np.maximum((d**2).sum(1), 1e-9)
        t = np.clip(((np.array([a.x, a.y]) - p0) * d).sum(1) / ll, 0, 1)
        dist = np.hypot(*(p0 + t[:, None] * d - [a.x, a.y]).T)
        k = int(dist.argmin())
        a.s = float(a.cum[i0 + k] + t[k] * math.sqrt(ll[k]))

    def step(self) -> None:
        """Advance every agent by ``DT``."""
        self._n_steps += 1
        movers = [self.ego] + [a for a in self.agents if a.mode == "vehicle"]
        # parked vehicles, cones and standing pedestrians are off the lanes: never obstacles
        everyone = [self.ego] + [a for a in self.agents if a.mode != "static"]
        if self._n_steps % 2 == 1 or self._cached_leaders is None:
            leaders = self._leaders(movers, everyone)
        else:
            # between full searches: same leaders, gaps advanced by the relative speed
            leaders = []
            for a, (gap, vl, j) in zip(movers, self._cached_leaders, strict=True):
                if j >= 0:
                    o = everyone[j]
                    vl = o.v * math.cos(o.yaw - a.yaw)
                gap = gap - (a.v - vl) * DT if gap < 1e8 else gap
                if j == -2:
                    gap = a.stop_s - a.s - a.size[1] / 2 if a.stop_s >= 0 else 1e9
                leaders.append((gap, vl, j))
        self._cached_leaders = list(leaders)
        # break mutual blocking: the mover listed first (lower index) ignores the other
        index_of = {id(a): k for k, a in enumerate(everyone)}
        lead_of = {index_of[id(a)]: ld[2] for a, ld in zip(movers, leaders, strict=True)}
        for n, a in enumerate(movers):
            me = index_of[id(a)]
            j = leaders[n][2]
            if j >= 0 and lead_of.get(j) == me and me < j:
                leaders[n] = (1e9, 0.0, -1)
        for a, (gap, vl, _j) in zip(movers, leaders, strict=True):
            wait = self._intersection_gap(a)
            if wait < gap:
                gap, vl = wait, 0.0
            # IDM
            a_max, b, s0, th = 1.5, 2.5, 2.0, 1.2
            v = a.v
            dv = v - vl
            s_star = s0 + max(0.0, v * th + v * dv / (2 * math.sqrt(a_max * b)))
            acc = a_max * (1 - (v / max(a.v0, 0.1)) ** 4)
            if gap < 1e8:
                acc -= a_max * (s_star / max(gap, 0.1)) ** 2
            acc = max(acc, -7.0)
            # a stop line: wait once stopped there
            if a.stop_s >= 0 and a.stop_s - a.s - a.size[1] / 2 < 3.0 and a.v < 0.3:
                a.stop_wait -= DT
                if a.stop_wait <= 0:
                    a.stop_s = -1.0
            a.v = max(0.0, a.v + acc * DT)
            # pure pursuit on the path (kinematic unicycle)
            ld = max(3.0, 0.9 * a.v + 2.0)
            tx, ty, _ = _interp(a.pl, a.cl, a.s + ld)
            alpha = math.atan2(ty - a.y, tx - a.x) - a.yaw
            alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
            curv = max(-0.35, min(0.35, 2 * math.sin(alpha) / ld))
            a.yaw = (a.yaw + a.v * curv * DT + math.pi) % (2 * math.pi) - math.pi
            a.x += a.v * math.cos(a.yaw) * DT
            a.y += a.v * math.sin(a.yaw) * DT
            # progress along the path; re-projected onto the path every few steps
            a.s += a.v * DT
            if self._n_steps % 5 == 0:
                self._project(a)
            self._extend(a, a is self.ego)
        for a in self.agents:
            if a.mode != "ped":
                continue
            if a.ped_s < 0.6 and (a.ped_prev, a.ped_node) in self.town.crossing_pairs:
                if self._crossing_busy(a.ped_poly, movers):
                    continue  # wait at the curb
            a.ped_s += a.v * DT
            while a.ped_s >= a.ped_cum[-1]:
                a.ped_s -= a.ped_cum[-1]
                outs = self.town.ped_edges[a.ped_node]
                choices = [o for o in outs if o[0] != a.ped_prev] or outs
                j, poly = choices[int(self.rng.integers(len(choices)))]
                a.ped_prev, a.ped_node = a.ped_node, j
                a.ped_poly = poly
                a.ped_cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
                a.ped_pl, a.ped_cl = a.ped_poly.tolist(), a.ped_cum.tolist()
            x, y, yaw = _interp(a.ped_pl, a.ped_cl, a.ped_s)
            # the sideways offset follows turns smoothly (time constant ~1 s), no jumps
            tx, ty = -math.sin(yaw) * a.lat, math.cos(yaw) * a.lat
            a.ox += (tx - a.ox) * 0.1
            a.oy += (ty - a.oy) * 0.1
            nx_, ny_ = x + a.ox, y + a.oy
            if math.hypot(nx_ - a.x, ny_ - a.y) > 1e-3:
                a.yaw = math.atan2(ny_ - a.y, nx_ - a.x)
            a.x, a.y = nx_, ny_


def simulate(town: Town, rng: np.random.Generator, frames: int) -> Recording:
    """Spawn the agents of one scene and record ``frames`` keyframes at 2 Hz after a warm-up."""
    sim = Simulator(town, rng)
    per_key = int(round(STEP_S / DT))
    for _ in range(int(round(WARMUP_S / DT))):
        sim.step()
    sim.ego_turns.clear()
    ego, states, times = [], [], []
    for f in range(frames):
        if f > 0:
            for _ in range(per_key):
                sim.step()
        e = sim.ego
        ego.append([e.x, e.y, e.yaw, e.v])
        states.append([[a.x, a.y, a.yaw, a.v] for a in sim.agents])
        times.append(f * STEP_S)
    return Recording(
        ego=np.asarray(ego, dtype=np.float64),
        agents=sim.agents,
        states=np.asarray(states, dtype=np.float64).reshape(frames, len(sim.agents), 4),
        times_s=np.asarray(times),
        ego_turns=list(sim.ego_turns),
    )


__all__ = ["Agent", "DT", "EGO_SIZE", "LANE_W", "Recording", "Simulator", "simulate"]
