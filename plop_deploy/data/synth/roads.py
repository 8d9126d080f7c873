"""Procedural road layouts: the lane graph vehicles drive, the ground the camera sees, the static solids.

A layout is built in a world frame (metres, yaw counter-clockwise) from road centre lines. Traffic
drives on the right: each road has ``lanes`` lanes per direction of :data:`LANE_WIDTH`, a parking
shoulder and a sidewalk on each side. Junction arms meet at a junction box; connector lanes join
every incoming lane to every other arm's outgoing lane and carry the turn they make (left,
straight, right). Layouts register themselves in :data:`LAYOUTS`.

Everything static that the sensors see is either a ground quad (z = 0; sidewalk, road, marking),
drawn in the order of :attr:`Layout.ground`, or a solid box [x, y, yaw, length, width, z0, z1]
(buildings, poles, signs, traffic lights) in :attr:`Layout.solids`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import palette as pal

LANE_WIDTH = 3.5  # m
SHOULDER = 2.2  # m, parking strip between the outer lane and the kerb
SIDEWALK = 2.5  # m
JUNCTION_EDGE = 9.0  # m from a junction centre to where its arms' sidewalks start
STOP_DIST = 12.5  # m from a junction centre to its stop lines (junction edge + crosswalk)
# Lit face of a signal head, m (square). Generator version 2: 0.6 m (was 0.26 x 0.3), and an overhead head
# over each signalised lane, so that the light's state spans a few pixels of the small preset's 96 x 176
# camera at 30-50 m (measured: 1-2 dark pixels at 29 m with version 1's lamps).
LAMP_FACE = 0.6
ARM_LENGTH = 320.0  # m
ROAD_LENGTH = 720.0  # m, straight and curved layouts
LAT_ACCEL = 2.2  # m/s2 comfortable lateral acceleration, sets the speed cap in curves
DASH, GAP = 3.0, 6.0  # m, dashed lane line pattern
LINE_W = 0.15  # m


# ----------------------------------------------------------------------------------------------------------
# Geometry helpers.


def resample(pts: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Polyline (n, 2) resampled at a constant arc-length step (the last point kept)."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=1)


class Polyline:
    """A densely sampled curve with arc length ``s`` (n,), unwrapped heading (n,) and left normals (n, 2)."""

    def __init__(self, pts: np.ndarray) -> None:
        self.pts = np.asarray(pts, np.float64)
        d = np.gradient(self.pts, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(self.pts, axis=0).T))])
        self.normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray | float, offset: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points (k, 2) at arc lengths ``s`` shifted ``offset`` m to the left, and headings (k,)."""
        s = np.atleast_1d(np.asarray(s, np.float64))
        h = np.interp(s, self.s, self.heading)
        x = np.interp(s, self.s, self.pts[:, 0])
        y = np.interp(s, self.s, self.pts[:, 1])
        off = np.broadcast_to(np.asarray(offset, np.float64), s.shape)
        return np.stack([x - np.sin(h) * off, y + np.cos(h) * off], axis=1), h

    def offset(self, off: float) -> np.ndarray:
        return self.pts + off * self.normal

    def curvature(self) -> np.ndarray:
        return np.abs(np.gradient(self.heading, self.s, edge_order=1))


def bezier(p0, d0, p3, d3, handle: float, n: int = 64) -> np.ndarray:
    p0, d0, p3, d3 = (np.asarray(v, np.float64) for v in (p0, d0, p3, d3))
    p1, p2 = p0 + d0 * handle, p3 - d3 * handle
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


def unit(a: float) -> np.ndarray:
    return np.array([np.cos(a), np.sin(a)])


# ----------------------------------------------------------------------------------------------------------
# The lane graph.


class Signal:
    """A fixed-time traffic light controller: groups get green in turn, each followed by yellow and all-red."""

    YELLOW, ALL_RED = 3.0, 2.0

    def __init__(self, greens: list[float], offset: float) -> None:
        self.greens = list(greens)
        self.offset = offset
        self.cycle = sum(g + self.YELLOW + self.ALL_RED for g in self.greens)

    def state(self, group: int, t: float) -> str:
        """'green', 'yellow' or 'red' for ``group`` at time ``t`` s."""
        u = (t + self.offset) % self.cycle
        for g, green in enumerate(self.greens):
            if u < green:
                return "green" if g == group else "red"
            if u < green + self.YELLOW:
                return "yellow" if g == group else "red"
            u -= green + self.YELLOW + self.ALL_RED
            if u < 0:
                return "red"
        return "red"


@dataclass
class Stop:
    """A place on a lane where a vehicle may have to stop: a stop line at a junction or a crosswalk.

    control: 'light' (``signal`` group ``group``), 'stop' (stop sign: stop, then go when clear),
    'yield' (go when clear), 'priority' (go when clear; others yield to it).
    """

    id: int
    lane: int
    s: float  # m along the lane
    control: str
    junction: int | None = None
    signal: Signal | None = None
    group: int = 0


@dataclass
class Lane:
    """A directed lane centre line. Connectors (inside a junction) carry ``turn`` and ``junction``."""

    id: int
    line: Polyline
    vcap: np.ndarray  # (n,) m/s curvature speed cap at the line's samples
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    turn: str | None = None
    junction: int | None = None
    siblings: list[int] = field(default_factory=list)  # connectors leaving from the same point
    stops: list[Stop] = field(default_factory=list)

    @property
    def length(self) -> float:
        return self.line.length

    def pose(self, s: float) -> tuple[float, float, float]:
        ln = self.line
        return (float(np.interp(s, ln.s, ln.pts[:, 0])), float(np.interp(s, ln.s, ln.pts[:, 1])),
                float(np.interp(s, ln.s, ln.heading)))


@dataclass
class Junction:
    id: int
    centre: np.ndarray  # (2,)
    control: str  # 'lights', 'all_way_stop', 'priority'
    connectors: list[int] = field(default_factory=list)
    conflicts: dict[int, set[int]] = field(default_factory=dict)  # connector -> connectors it crosses or merges with


@dataclass
class Solids:
    """Static or moving boxes the sensors see. box (S, 7) [x, y, yaw, length, width, z0, z1] world;
    colour (S,) palette index of shade 0; cls (S,) segmentation class; intensity (S,) lidar reflectivity."""

    box: np.ndarray
    colour: np.ndarray
    cls: np.ndarray
    intensity: np.ndarray

    @staticmethod
    def empty() -> "Solids":
        return Solids(np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))

    @staticmethod
    def concat(parts: list["Solids"]) -> "Solids":
        parts = [p for p in parts if len(p)] or [Solids.empty()]
        return Solids(np.concatenate([p.box for p in parts]), np.concatenate([p.colour for p in parts]),
                      np.concatenate([p.cls for p in parts]), np.concatenate([p.intensity for p in parts]))

    def __len__(self) -> int:
        return len(self.box)


class _SolidList:
    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, x, y, yaw, length, width, z0, z1, colour: int, intensity: float) -> int:
        self.rows.append((x, y, yaw, length, width, z0, z1, colour, intensity))
        return len(self.rows) - 1

    def build(self) -> Solids:
        if not self.rows:
            return Solids.empty()
        a = np.asarray(self.rows, np.float64)
        col = a[:, 7].astype(np.int64)
        return Solids(a[:, :7].copy(), col, pal.COLOUR_CLASS[col].astype(np.int64), a[:, 8].copy())


@dataclass
class Layout:
    """One scene's static world. ``ground`` quads (Q, 4, 2) with colour (Q,), in painter's order."""

    kind: str
    lanes: list[Lane]
    junctions: list[Junction]
    stops: list[Stop]
    ground: np.ndarray  # (Q, 4, 2) world
    ground_colour: np.ndarray  # (Q,)
    solids: Solids
    lamps: list[tuple[int, Signal, int]]  # (solid index, signal, group) lamps whose colour follows a light
    parking: np.ndarray  # (P, 3) x, y, yaw of parking spots
    sidewalks: list[Polyline]  # pedestrian paths
    sources: list[int]  # lanes where traffic enters the scene
    speed_limit: float  # m/s
    sky: int  # palette index
    terrain: int


def _line_and_cap(pts: np.ndarray) -> tuple[Polyline, np.ndarray]:
    """A lane centre line through ``pts`` (resampled every 0.5 m) and its curvature speed cap (n,) m/s."""
    line = Polyline(resample(np.asarray(pts, np.float64), 0.5))
    # Smooth the curvature over a few metres: a kink between samples is not a bend to brake for.
    kappa = np.convolve(line.curvature(), np.ones(9) / 9, mode="same")
    return line, np.sqrt(LAT_ACCEL / np.maximum(kappa, 1e-4))


def set_line(lane: Lane, pts: np.ndarray) -> None:
    """Give ``lane`` a new centre line (and speed cap)."""
    lane.line, lane.vcap = _line_and_cap(pts)


class _Builder:
    """Accumulates lanes, ground quads and solids while a layout is built."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.lanes: list[Lane] = []
        self.stops: list[Stop] = []
        self.junctions: list[Junction] = []
        self.layers: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"sidewalk": [], "road": [], "marking": []}
        self.solids = _SolidList()
        self.lamps: list[tuple[int, Signal, int]] = []
        self.parking: list[tuple[float, float, float]] = []
        self.sidewalks: list[Polyline] = []
        self.sources: list[int] = []
        self.road_col = pal.colour("road", int(rng.integers(pal.variants("road"))))
        self.walk_col = pal.colour("sidewalk", int(rng.integers(pal.variants("sidewalk"))))
        self.white = pal.colour("marking", 0)

    # Lanes.
    def lane(self, pts: np.ndarray, turn: str | None = None, junction: int | None = None) -> Lane:
        lane = Lane(len(self.lanes), *_line_and_cap(pts), turn=turn, junction=junction)
        self.lanes.append(lane)
        return lane

    def link(self, a: Lane, b: Lane) -> None:
        a.successors.append(b.id)
        b.predecessors.append(a.id)

    def stop(self, lane: Lane, s: float, control: str, junction: int | None = None, signal: Signal | None = None,
             group: int = 0) -> Stop:
        st = Stop(len(self.stops), lane.id, s, control, junction, signal, group)
        self.stops.append(st)
        lane.stops.append(st)
        lane.stops.sort(key=lambda x: x.s)
        return st

    # Ground.
    def quads(self, layer: str, q: np.ndarray, colour: int) -> None:
        q = np.asarray(q, np.float64).reshape(-1, 4, 2)
        self.layers[layer].append((q, np.full(len(q), colour, np.int64)))

    def strip(self, layer: str, line: Polyline, o1: float, o2: float, colour: int, s0: float = 0.0,
              s1: float | None = None, step: float = 30.0) -> None:
        """Quads between offsets o1 < o2 along ``line`` from s0 to s1, cut where the line bends (sagitta <= 5 cm)."""
        s1 = line.length if s1 is None else s1
        if s1 - s0 < 0.05:
            return
        dense = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / 0.5)) + 1))
        h = np.interp(dense, line.s, line.heading)
        cuts = [0]
        for i in range(1, len(dense)):
            run = dense[i] - dense[cuts[-1]]
            if i == len(dense) - 1 or run >= step or run * abs(h[i] - h[cuts[-1]]) > 0.4:
                cuts.append(i)
        s = dense[cuts]
        a, _ = line.at(s, o1)
        b, _ = line.at(s, o2)
        q = np.stack([a[:-1], a[1:], b[1:], b[:-1]], axis=1)  # (k, 4, 2)
        self.quads(layer, q, colour)

    def dashed(self, line: Polyline, off: float, s0: float, s1: float, phase: float) -> None:
        starts = np.arange(s0 + phase, s1 - DASH, DASH + GAP)
        for a in starts:
            self.strip("marking", line, off - LINE_W / 2, off + LINE_W / 2, self.white, a, a + DASH, step=DASH)

    # Solids.
    def box(self, x, y, yaw, length, width, z0, z1, colour: int, intensity: float) -> int:
        return self.solids.add(float(x), float(y), float(yaw), float(length), float(width), float(z0), float(z1),
                               colour, intensity)

    def sign(self, p: np.ndarray, facing: float, kind: str) -> None:
        """A sign post at ``p`` whose plate faces direction ``facing`` (towards the traffic it is for)."""
        rng = self.rng
        self.box(p[0], p[1], facing, 0.1, 0.1, 0.0, 2.1, pal.colour("sign_post"), 0.5)
        plate = {"stop": 0, "yield": 1, "speed": 1, "info": 2, "warn": 3}[kind]
        size = 0.75 if kind == "stop" else 0.65 + 0.1 * rng.random()
        q = p + 0.07 * unit(facing)
        self.box(q[0], q[1], facing, 0.04, size, 2.1, 2.1 + size, pal.colour("sign_plate", plate), 0.95)

    def traffic_light(self, p: np.ndarray, facing: float, signal: Signal, group: int) -> None:
        """A signal post at the kerb: housing 0.7 m wide, its lit face LAMP_FACE m square at 3.2 m."""
        self.box(p[0], p[1], facing, 0.16, 0.16, 0.0, 3.0, pal.colour("sign_post"), 0.5)
        self._signal_head(p, facing, 3.2, signal, group)

    def overhead_light(self, post: np.ndarray, head: np.ndarray, facing: float, signal: Signal, group: int) -> None:
        """A mast at ``post`` with an arm over the lane to a signal head at ``head`` (lit face at 5.0 m): in
        the camera's view from 10 m before the line on, where the kerbside head is already out at the side."""
        arm = head - post
        length = float(np.hypot(*arm))
        self.box(post[0], post[1], facing, 0.22, 0.22, 0.0, 6.0, pal.colour("sign_post"), 0.5)
        mid = post + arm / 2
        self.box(mid[0], mid[1], float(np.arctan2(arm[1], arm[0])), length, 0.14, 5.75, 5.95, pal.colour("sign_post"), 0.5)
        self._signal_head(head, facing, 5.0, signal, group)

    def _signal_head(self, p: np.ndarray, facing: float, z_face: float, signal: Signal, group: int) -> None:
        self.box(p[0], p[1], facing, 0.35, 0.7, z_face - 0.3, z_face + LAMP_FACE + 0.3, pal.colour("light_housing"), 0.3)
        q = p + 0.19 * unit(facing)
        i = self.box(q[0], q[1], facing, 0.04, LAMP_FACE, z_face, z_face + LAMP_FACE, pal.colour("lamp", pal.LAMP_OFF), 0.9)
        self.lamps.append((i, signal, group))

    def roadside(self, line: Polyline, side: float, half: float, s0: float, s1: float, parking: bool,
                 density: float, builtup: float) -> None:
        """Buildings, street lights, parking spots along one side (+1 left, -1 right) of a road centre line."""
        rng = self.rng
        kerb = half + SIDEWALK
        s = s0 + rng.uniform(0, 8)
        while s < s1 - 4:
            if rng.random() < builtup:
                length = rng.uniform(8, 30)
                setback = rng.uniform(0.8, 4.0)
                depth = rng.uniform(6, 14)
                height = rng.uniform(4, 18) if rng.random() > 0.15 else rng.uniform(1.2, 2.2)  # some walls
                col = pal.colour("building", int(rng.integers(pal.variants("building"))))
                end = min(s + length, s1)
                # Chopped into short pieces so painter's order by centre distance stays right next to cars.
                n = max(1, int(np.ceil((end - s) / 6.0)))
                edges = np.linspace(s, end, n + 1)
                mids = (edges[:-1] + edges[1:]) / 2
                pts, hdg = line.at(mids, side * (kerb + setback + depth / 2))
                for (x, y), h, a, b in zip(pts, hdg, edges[:-1], edges[1:]):
                    self.box(x, y, h, b - a + 0.05, depth, 0.0, height, col, 0.2 + 0.1 * rng.random())
                s = end + rng.uniform(1.0, 10.0)
            else:
                s += rng.uniform(5, 25)
        for sl in np.arange(s0 + rng.uniform(2, 20), s1 - 2, rng.uniform(25, 40)):
            (p,), (h,) = line.at(sl, side * (half + 0.45))
            self.box(p[0], p[1], h, 0.22, 0.22, 0.0, 6.5, pal.colour("pole"), 0.4)
        if rng.random() < 0.5:
            sl = rng.uniform(s0, s1)
            (p,), (h,) = line.at(sl, side * (half + 0.7))
            # A sign faces the traffic it is for: the right side's traffic drives along the heading.
            self.sign(p, h + (np.pi if side < 0 else 0.0), ("speed", "info", "warn")[int(rng.integers(3))])
        if parking:
            sl = s0 + rng.uniform(0, 10)
            while sl < s1 - 6:
                if rng.random() < density:
                    (p,), (h,) = line.at(sl, side * (half - SHOULDER / 2))
                    self.parking.append((p[0], p[1], h + (np.pi if side > 0 else 0.0)))
                sl += 7.0 + rng.uniform(0, 1.5)
        self.sidewalks.append(Polyline(line.at(np.linspace(s0, s1, max(2, int((s1 - s0) / 4))), side * (half + SIDEWALK / 2))[0]))

    def build(self, kind: str, speed_limit: float) -> Layout:
        rng = self.rng
        parts = [part for layer in ("sidewalk", "road", "marking") for part in self.layers[layer]]
        quads = np.concatenate([q for q, _ in parts]) if parts else np.zeros((0, 4, 2))
        cols = np.concatenate([c for _, c in parts]) if parts else np.zeros(0, np.int64)
        for lane in self.lanes:
            for j in lane.successors:
                nxt = self.lanes[j]
                if nxt.turn is not None:
                    nxt.siblings = [k for k in lane.successors if k != j]
        return Layout(kind, self.lanes, self.junctions, self.stops, quads, cols, self.solids.build(), self.lamps,
                      np.asarray(self.parking, np.float64).reshape(-1, 3), self.sidewalks, self.sources, speed_limit,
                      pal.colour("sky", int(rng.integers(pal.variants("sky")))),
                      pal.colour("terrain", int(rng.integers(pal.variants("terrain")))))


# ----------------------------------------------------------------------------------------------------------
# Roads and junctions.


def _road(b: _Builder, centre: np.ndarray, nl: int, *, s0: float = 0.0, s1: float | None = None,
          ends_at_junction: tuple[bool, bool] = (False, False), parking_density: float = 0.3,
          builtup: float = 0.6) -> tuple[Polyline, list[Lane], list[Lane]]:
    """A two-way road along ``centre``: forward lanes (right of the centre line) and backward lanes.

    Returns the centre polyline, the forward lanes and the backward lanes (outermost last).
    """
    line = Polyline(resample(centre, 1.0))
    half = nl * LANE_WIDTH + SHOULDER
    L = line.length
    fwd, bwd = [], []
    for k in range(nl):
        off = (k + 0.5) * LANE_WIDTH
        fwd.append(b.lane(line.offset(-off)))
        bwd.append(b.lane(line.offset(off)[::-1]))
    b.strip("sidewalk", line, -half - SIDEWALK, -half, b.walk_col)
    b.strip("sidewalk", line, half, half + SIDEWALK, b.walk_col)
    b.strip("road", line, -half, half, b.road_col)
    # Lane lines: solid near junctions, dashed elsewhere; edge lines between the lanes and the shoulders.
    sa = 25.0 if ends_at_junction[0] else 0.0
    sb = L - 25.0 if ends_at_junction[1] else L
    phase = b.rng.uniform(0, DASH + GAP)
    if sa > 0:
        b.strip("marking", line, -LINE_W / 2, LINE_W / 2, b.white, 0.0, sa)
    if sb < L:
        b.strip("marking", line, -LINE_W / 2, LINE_W / 2, b.white, sb, L)
    b.dashed(line, 0.0, sa, sb, phase)
    for k in range(1, nl):
        b.dashed(line, k * LANE_WIDTH, 0.0, L, phase)
        b.dashed(line, -k * LANE_WIDTH, 0.0, L, phase)
    for side in (-1, 1):
        b.strip("marking", line, side * nl * LANE_WIDTH - LINE_W / 2, side * nl * LANE_WIDTH + LINE_W / 2, b.white)
    margin0 = 25.0 if ends_at_junction[0] else 0.0
    margin1 = 25.0 if ends_at_junction[1] else 0.0
    for side in (-1, 1):
        b.roadside(line, side, half, 2.0 if ends_at_junction[0] else 0.0, L - (2.0 if ends_at_junction[1] else 0.0),
                   parking=True, density=parking_density, builtup=builtup)
    # No parking close to a junction: drop spots within the margins.
    if margin0 or margin1:
        keep = []
        for x, y, h in b.parking:
            d = np.hypot(line.pts[:, 0] - x, line.pts[:, 1] - y)
            si = line.s[int(np.argmin(d))]
            if d.min() > half + 1 or margin0 <= si <= L - margin1:
                keep.append((x, y, h))
        b.parking = keep
    return line, fwd, bwd


def _crosswalk(b: _Builder, line: Polyline, s: float, half: float) -> None:
    """Zebra stripes across a road at arc length ``s`` (3 m deep)."""
    for o in np.arange(-half + 0.4, half - 0.3, 1.0):
        b.strip("marking", line, o, o + 0.5, b.white, s - 1.5, s + 1.5, step=3.0)


def _midblock_crossing(b: _Builder, line: Polyline, fwd: list[Lane], bwd: list[Lane], nl: int, s: float) -> None:
    """A signalised pedestrian crossing: stop lines both ways, a light on each side."""
    rng = b.rng
    half = nl * LANE_WIDTH + SHOULDER
    _crosswalk(b, line, s, half)
    signal = Signal([rng.uniform(10, 18), rng.uniform(6, 10)], rng.uniform(0, 40))
    L = line.length
    for lane in fwd:
        b.stop(lane, s - 2.5, "light", signal=signal, group=0)
    for lane in bwd:
        b.stop(lane, (L - s) - 2.5, "light", signal=signal, group=0)
    for side, s_line in ((-1, s - 2.5), (1, s + 2.5)):
        off = nl * LANE_WIDTH * side
        b.strip("marking", line, min(0, off), max(0, off), b.white, s_line - 0.2, s_line + 0.2, step=1.0)
        (p,), (h,) = line.at(s_line - 1.0 * side, side * (half + 0.6))
        facing = h + (np.pi if side < 0 else 0.0)
        b.traffic_light(p, facing, signal, 0)
        (head,), _ = line.at(s_line - 1.0 * side, side * 0.5 * nl * LANE_WIDTH)
        b.overhead_light(p, head, facing, signal, 0)


def _speed_limit(rng: np.random.Generator) -> float:
    return float(rng.uniform(8.5, 14.0))


def build_straight(rng: np.random.Generator) -> Layout:
    b = _Builder(rng)
    yaw0 = rng.uniform(-np.pi, np.pi)
    p0 = rng.uniform(-500, 500, 2)
    nl = 2 if rng.random() < 0.3 else 1
    centre = p0 + np.linspace(0, ROAD_LENGTH, 50)[:, None] * unit(yaw0)
    line, fwd, bwd = _road(b, centre, nl, parking_density=rng.uniform(0.1, 0.6), builtup=rng.uniform(0.3, 0.9))
    if rng.random() < 0.8:  # version 1: 0.6
        _midblock_crossing(b, line, fwd, bwd, nl, rng.uniform(180, 480))
    b.sources = [ln.id for ln in fwd + bwd]
    return b.build("straight", _speed_limit(rng))


def build_curve(rng: np.random.Generator) -> Layout:
    b = _Builder(rng)
    yaw = rng.uniform(-np.pi, np.pi)
    p = rng.uniform(-500, 500, 2)
    # Curvature profile: straight, arc, straight, maybe a second arc the other way.
    segs = [(rng.uniform(120, 220), 0.0)]
    for k in range(1 + int(rng.random() < 0.5)):
        radius = rng.uniform(35, 120)
        angle = rng.uniform(np.radians(35), np.radians(110))
        sign = rng.choice([-1.0, 1.0]) if k == 0 else -segs[-2][1] / abs(segs[-2][1])
        segs.append((radius * angle, sign / radius))
        segs.append((rng.uniform(40, 120), 0.0))
    total = sum(length for length, _ in segs)
    segs[-1] = (segs[-1][0] + max(0.0, ROAD_LENGTH - total), 0.0)
    pts = [p.copy()]
    for length, kappa in segs:
        n = int(np.ceil(length))
        ds = length / n
        for _ in range(n):
            yaw += kappa * ds / 2
            p = p + ds * unit(yaw)
            yaw += kappa * ds / 2
            pts.append(p.copy())
    nl = 1
    line, fwd, bwd = _road(b, np.asarray(pts), nl, parking_density=rng.uniform(0.0, 0.4), builtup=rng.uniform(0.2, 0.8))
    b.sources = [ln.id for ln in fwd + bwd]
    return b.build("curve", _speed_limit(rng))


def _junction(b: _Builder, arms: list[float], control: dict[int, str], signal: Signal | None) -> None:
    """Arms at world angles ``arms`` around a centre; ``control[arm]`` is the control of its incoming lane."""
    rng = b.rng
    c = rng.uniform(-500, 500, 2)
    jid = len(b.junctions)
    kind = "lights" if signal is not None else ("all_way_stop" if all(v == "stop" for v in control.values()) else "priority")
    junction = Junction(jid, c, kind)
    b.junctions.append(junction)
    half = LANE_WIDTH + SHOULDER
    E = JUNCTION_EDGE
    incoming, outgoing = {}, {}
    for a, th in enumerate(arms):
        u = unit(th)
        centre = c + np.linspace(E, E + ARM_LENGTH, 60)[:, None] * u
        line, fwd, bwd = _road(b, centre, 1, ends_at_junction=(True, False), parking_density=rng.uniform(0.1, 0.5),
                               builtup=rng.uniform(0.4, 0.95))
        # fwd travels outwards from the arm start at E; cut it to start at the stop distance.
        out, inc = fwd[0], bwd[0]
        set_line(out, out.line.pts[out.line.s >= STOP_DIST - E - 1e-6])
        set_line(inc, inc.line.pts[inc.line.s <= inc.line.length - (STOP_DIST - E) + 1e-6])
        incoming[a], outgoing[a] = inc, out
        b.sources.append(inc.id)
        # Crosswalk, stop line, control devices.
        _crosswalk(b, line, 1.6, half)
        b.strip("marking", line, 0.0, LANE_WIDTH, b.white, STOP_DIST - E - 0.4, STOP_DIST - E, step=1.0)
        ctl = control[a]
        n = np.array([-np.sin(th), np.cos(th)])
        b.stop(inc, inc.length, "light" if signal is not None else ctl, jid, signal, a % 2)
        post = c + (STOP_DIST + 0.5) * u + (half + 0.6) * n
        if signal is not None:
            b.traffic_light(post, th, signal, a % 2)
            b.traffic_light(c - (E + 1.0) * u + (half + 0.6) * n, th, signal, a % 2)
            b.overhead_light(post + 0.5 * u, c + (STOP_DIST + 0.5) * u + 0.5 * LANE_WIDTH * n, th, signal, a % 2)
        elif ctl in ("stop", "yield"):
            b.sign(post, th, ctl)
    # Junction surface: the convex hull of the arms' mouths; a missing arm leaves a flat side with a sidewalk.
    ring = []
    for th in sorted(arms + [t for t in _missing(arms)]):
        u, n = unit(th), np.array([-np.sin(th), np.cos(th)])
        if any(abs(np.angle(np.exp(1j * (th - a)))) < 1e-6 for a in arms):
            ring += [c + E * u - half * n, c + E * u + half * n]
        else:
            ring += [c + half * u - E * n, c + half * u + E * n]
            q = np.array([c + half * u - E * n, c + (half + SIDEWALK) * u - E * n, c + (half + SIDEWALK) * u + E * n,
                          c + half * u + E * n])
            b.quads("sidewalk", q, b.walk_col)
            # Buildings behind the flat side.
            for x, y in [c + (half + SIDEWALK + rng.uniform(1, 3) + 5) * u + t * n for t in np.linspace(-E + 3, E - 3, 3)]:
                b.box(x, y, th + np.pi / 2, 6.0, 10.0, 0.0, rng.uniform(5, 14), pal.colour("building", 0), 0.25)
    ring = np.asarray(ring)
    for i in range(len(ring)):
        b.quads("road", np.array([c, ring[i], ring[(i + 1) % len(ring)], ring[(i + 1) % len(ring)]]), b.road_col)
    # Corner sidewalks between neighbouring arms 90 degrees apart.
    for a, th in enumerate(arms):
        nxt = th + np.pi / 2
        if any(abs(np.angle(np.exp(1j * (nxt - t)))) < 1e-6 for t in arms):
            ua, na, ub, nb = unit(th), np.array([-np.sin(th), np.cos(th)]), unit(nxt), np.array([-np.sin(nxt), np.cos(nxt)])
            q = np.array([c + E * ua + half * na, c + E * ua + (half + SIDEWALK) * na, c + E * ub - (half + SIDEWALK) * nb,
                          c + E * ub - half * nb])
            b.quads("sidewalk", q, b.walk_col)
    # Connectors.
    for a, tha in enumerate(arms):
        inc = incoming[a]
        for bb, thb in enumerate(arms):
            if bb == a:
                continue
            out = outgoing[bb]
            delta = float(np.angle(np.exp(1j * (thb - (tha + np.pi)))))
            turn = "straight" if abs(delta) < 0.3 else ("left" if delta > 0 else "right")
            p0, p3 = inc.line.pts[-1], out.line.pts[0]
            d0, d3 = unit(tha + np.pi), unit(thb)
            handle = 0.0 if turn == "straight" else 0.39 * float(np.hypot(*(p3 - p0)))
            conn = b.lane(bezier(p0, d0, p3, d3, handle) if handle else np.array([p0, p3]), turn=turn, junction=jid)
            b.link(inc, conn)
            b.link(conn, out)
            junction.connectors.append(conn.id)
    # Conflicts: connectors from different incoming lanes whose paths come within 3 m.
    for i in junction.connectors:
        junction.conflicts[i] = set()
        for j in junction.connectors:
            if i == j or b.lanes[i].predecessors == b.lanes[j].predecessors:
                continue
            pi, pj = b.lanes[i].line.pts, b.lanes[j].line.pts
            d = np.sqrt(((pi[:, None, :] - pj[None, :, :]) ** 2).sum(-1)).min()
            if d < 3.0:
                junction.conflicts[i].add(j)


def _missing(arms: list[float]) -> list[float]:
    base = arms[0]
    full = [base + k * np.pi / 2 for k in range(4)]
    return [t for t in full if not any(abs(np.angle(np.exp(1j * (t - a)))) < 1e-6 for a in arms)]


def build_crossroads(rng: np.random.Generator) -> Layout:
    b = _Builder(rng)
    th0 = rng.uniform(-np.pi, np.pi)
    arms = [th0 + k * np.pi / 2 for k in range(4)]
    if rng.random() < 0.75:  # version 1: 0.6
        signal = Signal([rng.uniform(8, 14), rng.uniform(8, 14)], rng.uniform(0, 40))
        control = {a: "light" for a in range(4)}
    else:
        signal, control = None, {a: "stop" for a in range(4)}
    _junction(b, arms, control, signal)
    return b.build("crossroads", _speed_limit(rng))


def build_t_junction(rng: np.random.Generator) -> Layout:
    b = _Builder(rng)
    th0 = rng.uniform(-np.pi, np.pi)
    arms = [th0, th0 + np.pi / 2, th0 + np.pi]  # arms 0 and 2 are the main road, arm 1 the stem
    stem = "stop" if rng.random() < 0.5 else "yield"
    _junction(b, arms, {0: "priority", 1: stem, 2: "priority"}, None)
    return b.build("t_junction", _speed_limit(rng))


LAYOUTS: dict[str, Callable[[np.random.Generator], Layout]] = {
    "straight": build_straight,
    "curve": build_curve,
    "crossroads": build_crossroads,
    "t_junction": build_t_junction,
}


def build_layout(kind: str, rng: np.random.Generator) -> Layout:
    from plop_runtime.errors import ConfigError

    if kind not in LAYOUTS:
        raise ConfigError(f"unknown road layout {kind!r}; choose one of {sorted(LAYOUTS)}")
    return LAYOUTS[kind](rng)
