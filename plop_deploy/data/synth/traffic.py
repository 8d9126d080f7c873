"""Traffic on a layout's lane graph: IDM car following, junction rules, parking, pedestrians.

Every moving vehicle (the ego included) follows its lane's centre line at arc length ``s`` with the
Intelligent Driver Model (Treiber, Hennecke, Helbing 2000): it accelerates towards its desired
speed, capped ahead of bends by the lane's curvature speed cap, and brakes for the vehicle ahead on
its route and for the first stop line it has not been cleared to pass. At the end of a lane with
several successors it picks one at random, so at a junction each vehicle turns left, goes straight
or turns right by chance (futures are multi-modal). Clearing a stop line:

- light: green (3.5 s away, at least 12 m), or yellow when it can no longer stop comfortably or is
  waiting at the line; a clearance is taken back if the light changes while it can still stop;
- stop sign: after standing still at the line;
- yield / priority: when it is close enough (3.5 s away, at least 12 m);

only for the first vehicle of a queue and, at a junction, only while no vehicle holds a connector that crosses or merges with the one it
will take. Holding a connector (a reservation) lasts until the vehicle's rear has left it. Updates are
simultaneous (all accelerations from one snapshot); reservations are taken in vehicle id order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plop_runtime.config import AGENT_CLASSES, AGENT_STATES

from . import palette as pal
from .roads import Layout, Solids, Stop

DT = 0.1  # s
DETECTION_RANGE = 70.0  # m
LOOKAHEAD = 120.0  # m of route kept ahead of every vehicle
COMFORT_DECEL = 1.6  # m/s2, for the bend speed look-ahead
STOP_DECEL = 3.5  # m/s2, a vehicle that would need more to stop at a yellow light goes on

TWO_WHEELER, CAR, TRUCK = (AGENT_CLASSES.index(n) for n in ("two_wheeler", "car", "truck"))
PARKED, STOPPED, DYNAMIC = (AGENT_STATES.index(n) for n in ("parked", "stopped", "dynamic"))
STOPPED_SPEED = 0.5  # m/s, below it a moving vehicle is reported as stopped
TRUTH_RANGE = 80.0  # m of route ahead that Traffic.ego_truth looks at
EVENTS = ("lead_brake", "ped_cross")  # Traffic.schedule's kinds
STOP_CONTROLS = ("none", "light", "stop", "yield", "priority")  # ego_truth's stop_control codes
LIGHT_STATES = ("none", "green", "yellow", "red")  # ego_truth's light state codes

# class -> (length, width, height) ranges in m; IDM (a max accel, b comfortable decel, T headway s, s0 gap m);
# desired speed factor range against the speed limit.
_DIMS = {TWO_WHEELER: ((1.9, 2.3), (0.7, 0.9), (1.4, 1.7)), CAR: ((3.9, 5.0), (1.72, 1.95), (1.42, 1.75)),
         TRUCK: ((7.0, 12.0), (2.4, 2.55), (3.0, 3.8))}
_IDM = {TWO_WHEELER: (2.0, 2.5, 1.2, 1.5), CAR: (1.5, 2.0, 1.4, 2.0), TRUCK: (0.9, 1.6, 1.8, 2.5)}
_V0 = {TWO_WHEELER: (0.85, 1.1), CAR: (0.9, 1.15), TRUCK: (0.75, 0.95)}
_CLASS_P = np.array([0.15, 0.70, 0.15])


@dataclass
class Vehicle:
    id: int
    cls: int
    length: float
    width: float
    height: float
    colour: int
    intensity: float
    a: float
    b: float
    T: float
    s0: float
    v0: float
    parked: bool = False
    lane: int = -1
    s: float = 0.0
    v: float = 0.0
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    route: list[int] = field(default_factory=list)
    cleared: set[int] = field(default_factory=set)
    halted_at: int = -1  # stop id of the stop sign it has stood at
    reserved: int = -1  # connector lane id it holds
    acc: float = 0.0
    # A braking event (Traffic.events "lead_brake"): brake at brake_decel m/s2 down to brake_speed, hold
    # until brake_until (simulation time), then drive on.
    brake_decel: float = 0.0
    brake_speed: float = 0.0
    brake_until: float = -1.0

    @property
    def state(self) -> int:
        if self.parked:
            return PARKED
        return STOPPED if self.v < STOPPED_SPEED else DYNAMIC


class Pedestrians:
    """Walkers going up and down the sidewalks (seen by camera and lidar, not detected)."""

    def __init__(self, layout: Layout, rng: np.random.Generator, density: float) -> None:
        self.paths = layout.sidewalks
        rows = []
        for k, path in enumerate(self.paths):
            for _ in range(rng.poisson(density * path.length)):
                rows.append((k, rng.uniform(0, path.length), rng.choice([-1.0, 1.0]), rng.uniform(0.9, 1.6),
                             rng.uniform(-0.6, 0.6), rng.uniform(1.55, 1.9), int(rng.integers(pal.variants("pedestrian")))))
        a = np.asarray(rows, np.float64).reshape(-1, 7)
        self.path, self.s, self.dir, self.speed, self.lat, self.height = (a[:, i] for i in range(6))
        self.path = self.path.astype(np.int64)
        self.colour = np.array([pal.colour("pedestrian", int(c)) for c in a[:, 6]], np.int64)

    def step(self, dt: float) -> None:
        self.s = self.s + self.dir * self.speed * dt
        lengths = np.array([p.length for p in self.paths])[self.path] if len(self.path) else np.zeros(0)
        turn = (self.s < 0) | (self.s > lengths)
        self.dir = np.where(turn, -self.dir, self.dir)
        self.s = np.clip(self.s, 0, lengths)

    def solids(self) -> Solids:
        n = len(self.s)
        box = np.zeros((n, 7))
        for k, path in enumerate(self.paths):
            m = self.path == k
            if m.any():
                p, h = path.at(self.s[m], self.lat[m])
                box[m, 0:2] = p
                box[m, 2] = h + np.where(self.dir[m] < 0, np.pi, 0.0)
        box[:, 3], box[:, 4], box[:, 6] = 0.45, 0.6, self.height
        return Solids(box, self.colour, np.full(n, pal.PEDESTRIAN, np.int64), np.full(n, 0.25))


@dataclass
class Crosser:
    """A pedestrian who steps off the kerb and walks across the road in front of the ego (an event).

    It walks from ``start`` to ``end`` (world, m) at ``speed`` from time ``t0``; while it is on the
    carriageway it is a standing obstacle for every lane of ``lane_s`` (lane id -> arc length of the
    crossing on that lane), as a stop line is.
    """

    start: np.ndarray
    end: np.ndarray
    speed: float
    t0: float
    half_road: float  # m from the crossing's middle to either kerb
    lane_s: dict[int, float]
    colour: int
    height: float

    def position(self, t: float) -> np.ndarray | None:
        length = float(np.hypot(*(self.end - self.start)))
        walked = (t - self.t0) * self.speed
        if walked < 0 or walked > length:
            return None
        return self.start + (self.end - self.start) * (walked / length)

    def on_road(self, t: float) -> bool:
        p = self.position(t)
        if p is None:
            return False
        mid = (self.start + self.end) / 2
        return float(np.hypot(*(p - mid))) <= self.half_road + 0.5


class Traffic:
    """All vehicles of one scene. :meth:`step` advances 0.1 s; the ego is ``vehicles[ego_id]``."""

    def __init__(self, layout: Layout, rng: np.random.Generator) -> None:
        self.layout = layout
        self.lanes = layout.lanes
        self.rng = rng
        self.t = 0.0
        self.vehicles: dict[int, Vehicle] = {}
        self.next_id = 1
        self.ego_id = -1
        self.reservations: dict[int, int] = {}  # connector lane -> vehicle id
        self.flow = float(rng.uniform(0.03, 0.12))  # vehicles / s entering on each source lane
        self.spacing = float(rng.uniform(30, 90))  # m, mean gap when the scene is populated
        self.command_distance = float(rng.uniform(20, 30))  # m before a junction where the ego's command turns
        self.peds = Pedestrians(layout, rng, float(rng.uniform(0.0, 0.05)))
        self.events: list[tuple[float, str]] = []  # (simulation time, kind), scheduled by stage_events
        self.crossers: list[Crosser] = []

    # Creation.
    def _new(self, cls: int | None = None) -> Vehicle:
        rng = self.rng
        cls = int(rng.choice(3, p=_CLASS_P)) if cls is None else cls
        (l0, l1), (w0, w1), (h0, h1) = _DIMS[cls]
        a, b, T, s0 = _IDM[cls]
        f0, f1 = _V0[cls]
        veh = Vehicle(self.next_id, cls, float(rng.uniform(l0, l1)), float(rng.uniform(w0, w1)), float(rng.uniform(h0, h1)),
                      pal.colour("vehicle", int(rng.integers(pal.variants("vehicle")))), float(rng.uniform(0.3, 0.7)),
                      a, b, T * float(rng.uniform(0.9, 1.2)), s0, self.layout.speed_limit * float(rng.uniform(f0, f1)))
        self.next_id += 1
        return veh

    def _put(self, veh: Vehicle, lane: int, s: float, v: float) -> None:
        veh.lane, veh.s, veh.v = lane, s, v
        veh.x, veh.y, veh.yaw = self.lanes[lane].pose(s)
        self.vehicles[veh.id] = veh

    def populate(self) -> None:
        """Parked vehicles on a random share of the parking spots, moving ones spread along the lanes."""
        rng = self.rng
        share = rng.uniform(0.3, 1.0)
        for x, y, yaw in self.layout.parking:
            if rng.random() < share:
                veh = self._new()
                if veh.length > 8.0:
                    continue  # a long truck does not fit a 7 m spot
                veh.parked, veh.x, veh.y, veh.yaw = True, float(x), float(y), float(yaw)
                self.vehicles[veh.id] = veh
        for lane in self.lanes:
            if lane.turn is not None:
                continue
            s = rng.uniform(2, self.spacing)
            while s < lane.length - 8:
                veh = self._new()
                cap = float(np.interp(s, lane.line.s, lane.vcap))
                self._put(veh, lane.id, s, min(veh.v0, cap) * rng.uniform(0.6, 1.0))
                s += veh.length + self.spacing * rng.uniform(0.4, 1.6)

    def place_ego(self, frames: int) -> Vehicle:
        """Put the ego on an incoming lane (junction layouts: so it meets the junction during the scene)."""
        rng = self.rng
        # Junction stop lines, and (generator version 2) the stop lines of signalised mid-block crossings.
        stops = [st for st in self.layout.stops if st.junction is not None or st.control == "light"]
        ego = self._new(CAR)
        ego.length, ego.width, ego.height = 4.7, 1.9, 1.6
        if stops:
            st = stops[int(rng.integers(len(stops)))]
            lane = self.lanes[st.lane]
            d0 = float(np.clip(rng.uniform(0.1, 0.5) * frames * DT * ego.v0, 8.0, 140.0))
            s = max(5.0, st.s - d0)
        else:
            lane = self.lanes[self.layout.sources[int(rng.integers(len(self.layout.sources)))]]
            s = float(rng.uniform(80, 200))
        for vid in [vid for vid, w in self.vehicles.items() if w.lane == lane.id and abs(w.s - s) < 15.0]:
            self._remove(vid)
        ahead = [w for w in self.vehicles.values() if w.lane == lane.id and s < w.s < s + 40.0]
        v = ego.v0 * rng.uniform(0.6, 1.0)
        if ahead:
            v = min(v, min(ahead, key=lambda w: w.s).v)
        self._put(ego, lane.id, s, v)
        self.ego_id = ego.id
        return ego

    # Situations the sensors reveal (generator version 2): staged around the ego, so they are frequent.
    def stage_signal(self, kind: str) -> str:
        """Shift the phase of the first light on the ego's route (within 150 m) so that, by ``kind``, its
        light turns yellow while the ego approaches ("turns_red"), shows red on arrival ("red"), turns green
        while the ego waits or approaches ("turns_green"), or is left as it is ("as_is"). Returns what was
        done ("none": no light ahead). Draws from the traffic stream."""
        e = self.vehicles[self.ego_id]
        found = None
        for lane_id, off in self._path(e):
            for st in self.lanes[lane_id].stops:
                gap = off + st.s - e.length / 2
                if st.control == "light" and 0.0 < gap < 150.0:
                    found = (st, gap)
                    break
            if found:
                break
        if found is None:
            return "none"
        st, gap = found
        eta = gap / max(e.v, 3.0)  # s until the ego reaches the line at its current speed
        sig, g = st.signal, st.group
        green_start = sum(gr + sig.YELLOW + sig.ALL_RED for gr in sig.greens[:g])
        yellow_start = green_start + sig.greens[g]
        rng = self.rng
        if kind == "turns_red":
            boundary, when = yellow_start, self.t + eta * float(rng.uniform(0.25, 0.95))
        elif kind == "red":
            boundary, when = yellow_start + sig.YELLOW, self.t - float(rng.uniform(0.0, 2.0))
        elif kind == "turns_green":
            boundary, when = green_start, self.t + eta * float(rng.uniform(0.5, 1.6)) + 1.0
        else:
            return kind
        sig.offset = (boundary - when) % sig.cycle
        return kind

    def stage_queue(self, count: int) -> int:
        """Put up to ``count`` cars standing in a queue at the first uncleared stop line ahead of the ego
        (within 40-150 m), so that the ego meets the back of a queue; returns how many were placed."""
        e = self.vehicles[self.ego_id]
        for lane_id, off in self._path(e):
            lane = self.lanes[lane_id]
            for st in lane.stops:
                gap = off + st.s - e.length / 2
                if 40.0 < gap < 150.0 and lane_id == e.lane:
                    s = st.s - 1.5
                    placed = 0
                    for _ in range(count):
                        veh = self._new(CAR)
                        s -= veh.length / 2
                        if s - veh.length / 2 < e.s + 25.0 or any(abs(w.s - s) < 7.0 for w in self.vehicles.values()
                                                                   if w.lane == lane_id and not w.parked):
                            break
                        self._put(veh, lane_id, s, 0.0)
                        s -= veh.length / 2 + float(self.rng.uniform(1.5, 3.0))
                        placed += 1
                    return placed
        return 0

    def schedule(self, t: float, kind: str) -> None:
        """An event at simulation time ``t``: "lead_brake" (the ego's leader within 60 m then brakes hard,
        stands a while and drives on) or "ped_cross" (a pedestrian crosses the road 18-40 m ahead)."""
        if kind not in EVENTS:
            raise ValueError(f"unknown traffic event {kind!r}; known: {EVENTS}")
        self.events.append((float(t), kind))
        self.events.sort()

    def _fire(self, kind: str) -> None:
        rng = self.rng
        e = self.vehicles[self.ego_id]
        decel, speed_frac, hold = (float(rng.uniform(*r)) for r in ((2.0, 4.5), (0.0, 0.6), (1.0, 4.0)))
        if kind == "lead_brake":
            truth = self.ego_truth(60.0)
            lead = self.vehicles.get(int(truth["lead_id"]))
            if lead is not None and not lead.parked and lead.v > 2.0:
                lead.brake_decel, lead.brake_speed = decel, lead.v * speed_frac
                lead.brake_until = self.t + lead.v * (1.0 - speed_frac) / decel + hold
            return
        lane = self.lanes[e.lane]
        s_c = e.s + float(rng.uniform(18.0, 40.0))
        if s_c > lane.length - 2.0 or lane.junction is not None:
            return
        x, y, h = lane.pose(s_c)
        centre = np.array([x, y])
        left = np.array([-np.sin(h), np.cos(h)])
        # The carriageway: this lane and any lane whose centre line passes within 8 m of the crossing point.
        lane_s, offsets = {}, [0.0]
        for other in self.lanes:
            d = np.hypot(other.line.pts[:, 0] - x, other.line.pts[:, 1] - y)
            k = int(np.argmin(d))
            if d[k] < 8.0:
                lane_s[other.id] = float(other.line.s[k])
                offsets.append(float(np.dot(other.line.pts[k] - centre, left)))
        lo, hi = min(offsets) - 3.0, max(offsets) + 3.0
        side = float(rng.choice([-1.0, 1.0]))
        a, b = centre + (lo if side < 0 else hi) * left, centre + (hi if side < 0 else lo) * left
        self.crossers.append(Crosser(a, b, float(rng.uniform(1.1, 1.7)), self.t, (hi - lo) / 2 - 1.5, lane_s,
                                     pal.colour("pedestrian", int(rng.integers(pal.variants("pedestrian")))),
                                     float(rng.uniform(1.6, 1.9))))

    def crosser_solids(self) -> Solids:
        boxes, colours = [], []
        for c in self.crossers:
            p = c.position(self.t)
            if p is not None:
                h = float(np.arctan2(*(c.end - c.start)[::-1]))
                boxes.append([p[0], p[1], h, 0.45, 0.6, 0.0, c.height])
                colours.append(c.colour)
        box = np.asarray(boxes, np.float64).reshape(-1, 7)
        return Solids(box, np.asarray(colours, np.int64), np.full(len(box), pal.PEDESTRIAN, np.int64),
                      np.full(len(box), 0.25))

    def _remove(self, vid: int) -> None:
        veh = self.vehicles.pop(vid)
        if veh.reserved >= 0 and self.reservations.get(veh.reserved) == vid:
            del self.reservations[veh.reserved]

    # Route look-ahead.
    def _path(self, veh: Vehicle) -> list[tuple[int, float]]:
        """(lane, position of the lane's start relative to the vehicle centre, m) along the route ahead."""
        path = [(veh.lane, -veh.s)]
        ahead = self.lanes[veh.lane].length - veh.s
        k = 0
        while ahead < LOOKAHEAD:
            if k == len(veh.route):
                succ = self.lanes[path[-1][0]].successors
                if not succ:
                    break
                veh.route.append(succ[int(self.rng.integers(len(succ)))])
            lane = veh.route[k]
            path.append((lane, ahead))
            ahead += self.lanes[lane].length
            k += 1
        return path

    def _next_after(self, path: list[tuple[int, float]], lane: int) -> int:
        for (a, _), (b, _) in zip(path, path[1:]):
            if a == lane:
                return b
        return -1

    # Junction rules.
    def _may_clear(self, veh: Vehicle, st: Stop, gap: float, path: list[tuple[int, float]]) -> bool:
        reach = max(12.0, 3.5 * veh.v)  # m, how far before the line a clearance is asked for
        if st.control == "light":
            state = st.signal.state(st.group, self.t)
            if state == "yellow" and gap < veh.v ** 2 / (2 * STOP_DECEL):
                return self._reserve(veh, st, path, force=True)  # too close to stop
            if state == "yellow" and gap < 3.0:
                return self._reserve(veh, st, path)  # waiting at the line: clear the junction at the end of green
            if state != "green" or gap > reach:
                return False
        elif st.control == "stop":
            if gap < 3.0 and veh.v < 0.3:
                veh.halted_at = st.id
            if veh.halted_at != st.id:
                return False
        elif gap > reach:
            return False
        return self._reserve(veh, st, path)

    def _reserve(self, veh: Vehicle, st: Stop, path: list[tuple[int, float]], force: bool = False) -> bool:
        if st.junction is None:
            return True
        conn = self._next_after(path, st.lane)
        if conn < 0:
            return False
        conflicts = self.layout.junctions[st.junction].conflicts[conn]
        if not force and any(c in self.reservations and self.reservations[c] != veh.id for c in conflicts):
            return False
        self.reservations[conn] = veh.id
        veh.reserved = conn
        return True

    def _release(self, veh: Vehicle) -> None:
        if veh.reserved >= 0 and self.reservations.get(veh.reserved) == veh.id:
            del self.reservations[veh.reserved]
        veh.reserved = -1

    # Dynamics.
    def _accel(self, veh: Vehicle, occupancy: dict[int, list[Vehicle]]) -> float:
        lanes = self.lanes
        path = self._path(veh)
        # Leader: the nearest vehicle ahead on the route (or just past the fork on a sibling connector).
        lead_gap, lead_v, lead_pos = np.inf, 0.0, np.inf
        for lane_id, off in path:
            if off > LOOKAHEAD:
                break
            cands = [(w, w.s) for w in occupancy.get(lane_id, ())]
            for sib in lanes[lane_id].siblings:
                cands += [(w, w.s) for w in occupancy.get(sib, ()) if w.s < 10.0]
            best = None
            for w, s in cands:
                pos = off + s
                if w.id != veh.id and pos > 0 and (best is None or pos < best[0]):
                    best = (pos, w)
            if best is not None:
                lead_gap = best[0] - (veh.length + best[1].length) / 2
                lead_v, lead_pos = best[1].v, best[0]
                break
        # The first stop line not cleared: a standing obstacle just behind the line.
        stop_gap = np.inf
        for lane_id, off in path:
            for st in lanes[lane_id].stops:
                gap = off + st.s - veh.length / 2  # front bumper to the line
                if gap < -1.0:
                    continue
                if st.id in veh.cleared:
                    if st.control == "light" and gap > 0 and st.signal.state(st.group, self.t) != "green" \
                            and gap > veh.v ** 2 / (2 * STOP_DECEL) + 1.0:
                        veh.cleared.discard(st.id)
                        self._release(veh)
                    else:
                        continue
                # Only the first vehicle of a queue asks: a reservation is not held while crawling behind others.
                if lead_pos > off + st.s and self._may_clear(veh, st, gap, path):
                    veh.cleared.add(st.id)
                    continue
                stop_gap = gap + 1.5
                break
            if stop_gap < np.inf or off > LOOKAHEAD:
                break
        # A pedestrian on the carriageway ahead: a standing obstacle 2 m before its crossing.
        for c in self.crossers:
            if not c.on_road(self.t):
                continue
            for lane_id, off in path:
                if lane_id in c.lane_s:
                    gap = off + c.lane_s[lane_id] - 2.0 - veh.length / 2
                    if gap > -0.5:
                        stop_gap = min(stop_gap, gap + 1.5)
                    break
        # Bend speed cap seen from here with comfortable braking.
        cap = veh.v0
        for lane_id, off in path:
            if off > 60.0:
                break
            ln = lanes[lane_id]
            d = off + ln.line.s[::4]
            m = (d > -ln.line.s[-1]) & (d >= 0) & (d < 60.0)
            if m.any():
                cap = min(cap, float(np.min(np.sqrt(ln.vcap[::4][m] ** 2 + 2 * COMFORT_DECEL * d[m]))))
        v = veh.v
        free = 1.0 - (v / max(cap, 0.5)) ** 4
        inter = 0.0
        root = 2.0 * np.sqrt(veh.a * veh.b)
        for gap, vl in ((lead_gap, lead_v), (stop_gap, 0.0)):
            if gap < np.inf:
                s_star = veh.s0 + max(0.0, v * veh.T + v * (v - vl) / root)
                inter = max(inter, (s_star / max(gap, 0.2)) ** 2)
        acc = float(np.clip(veh.a * (free - inter), -9.0, veh.a))
        if self.t < veh.brake_until:  # a braking event: down to brake_speed, held there until it ends
            acc = min(acc, -veh.brake_decel if v > veh.brake_speed + 0.1 else (veh.brake_speed - v) / DT)
        return acc

    def step(self) -> None:
        """Advance every vehicle, pedestrian and light by DT (firing the events now due first)."""
        while self.events and self.events[0][0] <= self.t + 1e-9:
            self._fire(self.events.pop(0)[1])
        self.crossers = [c for c in self.crossers if c.position(self.t) is not None or self.t < c.t0]
        occupancy: dict[int, list[Vehicle]] = {}
        for w in self.vehicles.values():
            if not w.parked:
                occupancy.setdefault(w.lane, []).append(w)
        moving = [w for w in self.vehicles.values() if not w.parked]
        for w in moving:
            w.acc = self._accel(w, occupancy)
        for w in moving:
            v1 = max(0.0, w.v + w.acc * DT)
            w.s += 0.5 * (w.v + v1) * DT
            w.v = v1
            lane = self.lanes[w.lane]
            gone = False
            while w.s > lane.length:
                if not w.route:
                    gone = True
                    break
                w.s -= lane.length
                w.lane = w.route.pop(0)
                lane = self.lanes[w.lane]
            if gone:
                if w.id == self.ego_id:
                    w.s = lane.length  # the ego stays at the road's end (scenes are sized so it does not get there)
                    w.v = 0.0
                else:
                    self._remove(w.id)
                    continue
            if w.reserved >= 0 and w.lane != w.reserved and w.reserved not in w.route and w.s > w.length / 2 + 0.5:
                self._release(w)
            w.x, w.y, w.yaw = lane.pose(w.s)
        self._spawn()
        self.peds.step(DT)
        self.t += DT

    def _spawn(self) -> None:
        rng = self.rng
        for lane_id in self.layout.sources:
            if rng.random() >= self.flow * DT:
                continue
            on = [w for w in self.vehicles.values() if not w.parked and w.lane == lane_id]
            if any(w.s < 25.0 for w in on):
                continue
            veh = self._new()
            v = veh.v0
            ahead = [w for w in on if w.s < 60.0]
            if ahead:
                v = min(v, min(ahead, key=lambda w: w.s).v + 1.0)
            self._put(veh, lane_id, 0.0, v)

    # What the sensors and the log need.
    def ego_pose(self) -> np.ndarray:
        e = self.vehicles[self.ego_id]
        return np.array([e.x, e.y, e.yaw])

    def ego_command(self) -> str:
        """'follow' away from junctions; the turn the ego's route takes within command_distance of the line and through it."""
        e = self.vehicles[self.ego_id]
        self._path(e)  # the route must reach past the command distance
        lane = self.lanes[e.lane]
        if lane.turn is not None:
            return lane.turn
        dist = lane.length - e.s
        for nxt in e.route:
            if dist > self.command_distance:
                break
            if self.lanes[nxt].turn is not None:
                return self.lanes[nxt].turn
            dist += self.lanes[nxt].length
        return "follow"

    def ego_truth(self, horizon_m: float = TRUTH_RANGE) -> dict[str, float]:
        """What the ego's situation is, from the simulation (the drive log's ``truth`` table; the sensors
        do not see this directly): its speed and acceleration; the first stop line on its route within
        ``horizon_m`` that it has not been cleared to pass (control code of :data:`STOP_CONTROLS`, the
        light's state code of :data:`LIGHT_STATES`, distance from the front bumper); the first light on
        its route within ``horizon_m`` whatever its clearance (state, distance); the leader on its route
        (track id, bumper gap, speed, acceleration; id -1 and gap inf when none within ``horizon_m``).
        Call after :meth:`ego_command`, which has already extended the route (no random draw here)."""
        e = self.vehicles[self.ego_id]
        path = [(lane, off) for lane, off in self._path(e) if off <= horizon_m]
        stop_code, stop_state, stop_gap = 0, 0, np.inf
        light_state, light_gap = 0, np.inf
        for lane_id, off in path:
            for st in self.lanes[lane_id].stops:
                gap = off + st.s - e.length / 2
                if gap < -1.0 or gap > horizon_m:
                    continue
                state = LIGHT_STATES.index(st.signal.state(st.group, self.t)) if st.control == "light" else 0
                if st.control == "light" and light_gap == np.inf:
                    light_state, light_gap = state, gap
                if st.id not in e.cleared and stop_gap == np.inf:
                    stop_code, stop_state, stop_gap = STOP_CONTROLS.index(st.control), state, gap
        occupancy: dict[int, list[Vehicle]] = {}
        for w in self.vehicles.values():
            if not w.parked and w.id != e.id:
                occupancy.setdefault(w.lane, []).append(w)
        lead_id, lead_gap, lead_v, lead_a = -1, np.inf, 0.0, 0.0
        for lane_id, off in path:
            ahead = [(off + w.s, w) for w in occupancy.get(lane_id, ()) if off + w.s > 0]
            if ahead:
                pos, w = min(ahead, key=lambda t: t[0])
                lead_id, lead_gap, lead_v, lead_a = w.id, pos - (e.length + w.length) / 2, w.v, w.acc
                break
        ped_gap = np.inf
        for c in self.crossers:
            if c.on_road(self.t):
                for lane_id, off in path:
                    if lane_id in c.lane_s:
                        gap = off + c.lane_s[lane_id] - e.length / 2
                        if gap > -1.0:
                            ped_gap = min(ped_gap, gap)
                        break
        return {"speed": e.v, "accel": e.acc, "stop_control": stop_code, "stop_light": stop_state, "stop_gap": stop_gap,
                "ped_gap": ped_gap,
                "light_state": light_state, "light_gap": light_gap, "lead_id": lead_id, "lead_gap": lead_gap,
                "lead_speed": lead_v, "lead_accel": lead_a}

    def others(self) -> list[Vehicle]:
        return [w for w in self.vehicles.values() if w.id != self.ego_id]

    def vehicle_solids(self) -> Solids:
        ws = self.others()
        box = np.array([[w.x, w.y, w.yaw, w.length, w.width, 0.0, w.height] for w in ws]).reshape(-1, 7)
        return Solids(box, np.array([w.colour for w in ws], np.int64), np.full(len(ws), pal.VEHICLE, np.int64),
                      np.array([w.intensity for w in ws]))
