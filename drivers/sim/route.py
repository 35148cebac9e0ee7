"""A service route through the demo restaurant and the controllers that drive it.

`plan_service_route(map_file, rng, start=...)` picks a random free start (seeded), a few
tables to serve, and the pantry; paths between goals come from A* over a 5 cm occupancy
grid in which tables, the pantry and the walls are inflated by the robot's radius plus a
margin, with a cost that keeps the robot in the middle of the aisles; the A* polyline is
then shortened wherever a straight segment keeps its clearance. The last leg lines the
robot up 1.25 m in front of the pantry's service face and drives it straight over the tag
grid at 0.12 m/s (paper Table 3's mean velocity at the pantry).

`RouteFollower` is a pure-pursuit controller over those legs (turn in place when the path
turns sharply); `HeadSweep` pans the head back and forth to find signs, and holds a
commanded angle for a while when the pipeline asks (`command`).

The controller steers from the TRUE pose: navigation is not what this project tests, the
localization is, so the route must be repeatable whatever the estimator does.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from drivers.sim.demo import ROBOT_RADIUS, wall_segments
from drivers.sim.kinematics import _clamp, wrap_angle

GRID_RES = 0.05              # m per occupancy cell
CLEARANCE_MARGIN = 0.08      # m kept between the robot body and any obstacle
CRUISE_SPEED = 0.35          # m/s in the aisles
PANTRY_SPEED = 0.12          # m/s over the tag grid
PANTRY_LINEUP = 1.25         # m from the service face where the final straight begins
PANTRY_STOP_GAP = 0.05       # m between the robot body and the service face at the end


class RouteError(RuntimeError):
    """No route exists (goal unreachable, start inside an obstacle)."""


@dataclass
class Leg:
    """Follow `path` (N x 2, map metres) at up to `speed`, then turn to `final_yaw` (if not
    None) and wait `dwell` seconds. `label` names the goal ("table 5", "pantry", ...)."""
    path: np.ndarray
    speed: float
    final_yaw: float | None
    dwell: float
    label: str
    straight: bool = False     # hold the line exactly (pantry approach), no shortcuts

    @property
    def length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.path, axis=0), axis=1)))


class FreeSpace:
    """Occupancy and clearance of a map for a robot of `ROBOT_RADIUS`."""

    def __init__(self, map_file: dict, robot_radius: float = ROBOT_RADIUS,
                 margin: float = CLEARANCE_MARGIN, res: float = GRID_RES):
        self.res = res
        self.inflation = robot_radius + margin
        walls = wall_segments(map_file)
        xs = [c for w in walls for c in (w[0], w[2])]
        ys = [c for w in walls for c in (w[1], w[3])]
        if not xs:   # no walls: a box around the tables and the pantry
            pts = [(t["x"], t["y"]) for t in map_file.get("tables") or []]
            if map_file.get("pantry"):
                pts.append((map_file["pantry"]["x"], map_file["pantry"]["y"]))
            if not pts:
                raise RouteError("the map has no walls, tables or pantry to drive around")
            xs = [p[0] for p in pts] + [min(p[0] for p in pts) - 2, max(p[0] for p in pts) + 2]
            ys = [p[1] for p in pts] + [min(p[1] for p in pts) - 2, max(p[1] for p in pts) + 2]
        self.x0, self.y0 = min(xs), min(ys)
        self.nx = int(math.ceil((max(xs) - self.x0) / res)) + 1
        self.ny = int(math.ceil((max(ys) - self.y0) / res)) + 1
        # Obstacle mask: 255 free, 0 occupied; cv2.distanceTransform gives metres to an obstacle.
        img = np.full((self.ny, self.nx), 255, np.uint8)
        for t in map_file.get("tables") or []:
            c = self._cell(t["x"], t["y"])
            cv2.circle(img, c, max(1, int(round(t["radius"] / res))), 0, -1)
        if map_file.get("pantry"):
            cv2.fillPoly(img, [self._cells(pantry_corners(map_file["pantry"]))], 0)
        for w in walls:
            cv2.line(img, self._cell(w[0], w[1]), self._cell(w[2], w[3]), 0, 2)
        if not walls:
            img[0, :] = img[-1, :] = 0
            img[:, 0] = img[:, -1] = 0
        self.clearance = cv2.distanceTransform(img, cv2.DIST_L2, 5).astype(np.float64) * res
        self.free = self.clearance > self.inflation

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        return int(round((x - self.x0) / self.res)), int(round((y - self.y0) / self.res))

    def _cells(self, pts: np.ndarray) -> np.ndarray:
        return np.round((np.asarray(pts) - [self.x0, self.y0]) / self.res).astype(np.int32)

    def clearance_at(self, x: float, y: float) -> float:
        """Metres from (x, y) to the nearest obstacle (0 outside the grid)."""
        i, j = self._cell(x, y)
        if not (0 <= i < self.nx and 0 <= j < self.ny):
            return 0.0
        return float(self.clearance[j, i])

    def is_free(self, x: float, y: float, extra: float = 0.0) -> bool:
        return self.clearance_at(x, y) > self.inflation + extra

    def segment_free(self, a, b, extra: float = 0.0) -> bool:
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(np.linalg.norm(b - a) / (0.5 * self.res)) + 1)
        cells = np.round((np.linspace(a, b, n) - [self.x0, self.y0]) / self.res).astype(int)
        i, j = cells[:, 0], cells[:, 1]
        if i.min() < 0 or j.min() < 0 or i.max() >= self.nx or j.max() >= self.ny:
            return False
        return bool(np.all(self.clearance[j, i] > self.inflation + extra))

    def random_free_point(self, rng: np.random.Generator, extra: float = 0.15) -> np.ndarray:
        """A uniformly random point with at least `extra` m more than the needed clearance."""
        for _ in range(10000):
            p = np.array([rng.uniform(self.x0, self.x0 + (self.nx - 1) * self.res),
                          rng.uniform(self.y0, self.y0 + (self.ny - 1) * self.res)])
            if self.is_free(*p, extra=extra):
                return p
        raise RouteError("no free space in the map")

    def astar(self, start, goal) -> np.ndarray:
        """A* over 8-connected free cells; the cost grows near obstacles so paths keep to the
        middle of aisles. Returns the polyline from start to goal (inclusive)."""
        s, g = self._cell(*start), self._cell(*goal)
        for name, c in (("start", s), ("goal", g)):
            if not (0 <= c[0] < self.nx and 0 <= c[1] < self.ny) or not self.free[c[1], c[0]]:
                raise RouteError(f"{name} {tuple(np.round(start if name == 'start' else goal, 3))} "
                                 "is not in free space")
        # Penalty: 0 when >= 0.5 m beyond the inflation, rising to 3 at the inflation edge.
        penalty = 3.0 * np.clip(1.0 - (self.clearance - self.inflation) / 0.5, 0.0, 1.0)
        moves = [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0),
                 (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2)), (-1, 1, math.sqrt(2)),
                 (-1, -1, math.sqrt(2))]
        gx, gy = g
        best = {s: 0.0}
        parent = {}
        heap = [(0.0, 0.0, s)]
        while heap:
            _, cost, c = heapq.heappop(heap)
            if c == g:
                break
            if cost > best.get(c, math.inf):
                continue
            cx, cy = c
            for dx, dy, step in moves:
                nx_, ny_ = cx + dx, cy + dy
                if not (0 <= nx_ < self.nx and 0 <= ny_ < self.ny) or not self.free[ny_, nx_]:
                    continue
                nc = cost + step * (1.0 + penalty[ny_, nx_])
                if nc < best.get((nx_, ny_), math.inf):
                    best[(nx_, ny_)] = nc
                    parent[(nx_, ny_)] = c
                    h = math.hypot(gx - nx_, gy - ny_)
                    heapq.heappush(heap, (nc + h, nc, (nx_, ny_)))
        else:
            raise RouteError(f"no path from {tuple(np.round(start, 2))} to {tuple(np.round(goal, 2))}")
        cells = [g]
        while cells[-1] != s:
            cells.append(parent[cells[-1]])
        cells.reverse()
        pts = np.array([[self.x0 + i * self.res, self.y0 + j * self.res] for i, j in cells])
        pts[0], pts[-1] = start, goal
        return self._shorten(pts)

    def _shorten(self, pts: np.ndarray) -> np.ndarray:
        """Greedy line-of-sight shortcut keeping 10 cm more than the needed clearance (or
        the clearance the A* path itself had, where it squeezed through)."""
        out = [pts[0]]
        i = 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1:
                slack = min(self.clearance_at(*pts[i]), self.clearance_at(*pts[j])) - self.inflation
                if self.segment_free(pts[i], pts[j], extra=float(np.clip(slack - 0.01, 0.0, 0.10))):
                    break
                j -= 1
            out.append(pts[j])
            i = j
        return np.array(out)


def pantry_corners(pantry: dict) -> np.ndarray:
    """The pantry table's footprint (4 x 2), from its centre, service-face normal `yaw`,
    `width` (along the face) and `depth`."""
    c, s = math.cos(pantry["yaw"]), math.sin(pantry["yaw"])
    n, a = np.array([c, s]), np.array([-s, c])
    hd, hw = pantry["depth"] / 2, pantry["width"] / 2
    ctr = np.array([pantry["x"], pantry["y"]])
    return np.array([ctr + n * hd + a * hw, ctr + n * hd - a * hw,
                     ctr - n * hd - a * hw, ctr - n * hd + a * hw])


def pantry_lane(pantry: dict, lateral: float = 0.0) -> tuple[np.ndarray, np.ndarray, float]:
    """(line-up point, stop point, heading) of the final straight over the tag grid."""
    n = np.array([math.cos(pantry["yaw"]), math.sin(pantry["yaw"])])
    a = np.array([-n[1], n[0]])
    face = np.array([pantry["x"], pantry["y"]]) + n * pantry["depth"] / 2 + a * lateral
    lineup = face + n * PANTRY_LINEUP
    stop = face + n * (ROBOT_RADIUS + PANTRY_STOP_GAP)
    return lineup, stop, wrap_angle(pantry["yaw"] + math.pi)


def table_stop(space: FreeSpace, table: dict, from_xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Where to stand to serve `table`: 20 cm from its edge, on the free side nearest to
    `from_xy`; the heading faces the table."""
    d = table["radius"] + ROBOT_RADIUS + 0.20
    best = None
    for k in range(24):
        ang = 2 * math.pi * k / 24
        p = np.array([table["x"] + d * math.cos(ang), table["y"] + d * math.sin(ang)])
        if not space.is_free(*p, extra=0.05):
            continue
        score = float(np.linalg.norm(p - from_xy)) - 2.0 * min(space.clearance_at(*p), 0.8)
        if best is None or score < best[0]:
            best = (score, p, wrap_angle(ang + math.pi))
    if best is None:
        raise RouteError(f"table {table['number']} has no free side to stand at")
    return best[1], best[2]


def plan_service_route(map_file: dict, rng: np.random.Generator, start=None,
                       n_tables: int = 3, table_dwell: float = 2.0,
                       pantry_dwell: float = 5.0,
                       table_numbers=None) -> tuple[np.ndarray, list[Leg]]:
    """Start (x, y, yaw) and the legs: `n_tables` random tables (or the tables
    `table_numbers`, in that order), then the pantry.

    `start` is (x, y, yaw) or None for a random free pose (seeded by `rng`)."""
    if n_tables < 0:
        raise ValueError(f"n_tables must be 0 or more, got {n_tables}")
    by_number = {t["number"]: t for t in map_file.get("tables") or []}
    if table_numbers is not None:
        unknown = [n for n in table_numbers if n not in by_number]
        if unknown:
            raise ValueError(f"the route names tables {unknown} the map does not have "
                             f"(tables are {sorted(by_number)})")
    space = FreeSpace(map_file)
    if start is None:
        xy = space.random_free_point(rng)
        start = np.array([xy[0], xy[1], rng.uniform(-math.pi, math.pi)])
    start = np.asarray(start, float)
    legs: list[Leg] = []
    here = start[:2]
    tables = list(map_file.get("tables") or [])
    if table_numbers is not None:
        chosen = [by_number[n] for n in table_numbers]
    else:
        chosen = [tables[int(i)] for i in rng.permutation(len(tables))[: min(n_tables, len(tables))]]
    for table in chosen:
        goal, yaw = table_stop(space, table, here)
        legs.append(Leg(space.astar(here, goal), CRUISE_SPEED, yaw, table_dwell,
                        f"table {table['number']}"))
        here = goal
    if map_file.get("pantry"):
        lineup, stop, heading = pantry_lane(map_file["pantry"], float(rng.normal(0.0, 0.01)))
        legs.append(Leg(space.astar(here, lineup), CRUISE_SPEED, heading, 0.5, "pantry line-up"))
        legs.append(Leg(np.array([lineup, stop]), PANTRY_SPEED, None, pantry_dwell, "pantry",
                        straight=True))
    return start, legs


@dataclass
class RouteFollower:
    """Pure pursuit over the legs; `update(pose, dt)` returns the (v, w) command."""
    legs: list[Leg]
    lookahead: float = 0.35
    max_w: float = 1.2            # rad/s
    accel: float = 0.5            # m/s^2, for the speed ramp into goals
    leg_index: int = 0
    phase: str = "drive"          # drive -> turn -> dwell -> next leg
    _dwell_left: float = 0.0
    _seg: int = 0
    events: list = field(default_factory=list)   # (label, "arrived") in order, for tests

    @property
    def done(self) -> bool:
        return self.leg_index >= len(self.legs)

    @property
    def current(self) -> Leg | None:
        return None if self.done else self.legs[self.leg_index]

    def update(self, pose, dt: float) -> tuple[float, float]:
        if self.done:
            return 0.0, 0.0
        leg = self.legs[self.leg_index]
        x, y, yaw = pose
        p = np.array([x, y])
        if self.phase == "drive":
            goal = leg.path[-1]
            dist_goal = math.hypot(goal[0] - x, goal[1] - y)
            if dist_goal < (0.01 if leg.straight else 0.04):
                self.phase = "turn" if leg.final_yaw is not None else "dwell"
                self._dwell_left = leg.dwell
            else:
                target = self._lookahead_point(leg, p)
                heading_err = wrap_angle(math.atan2(target[1] - y, target[0] - x) - yaw)
                if abs(heading_err) > math.radians(45) and not leg.straight:
                    return 0.0, _clamp(2.0 * heading_err, -self.max_w, self.max_w)
                v = min(leg.speed, math.sqrt(2 * self.accel * max(dist_goal - 0.01, 0.0)) + 0.02)
                # Pure pursuit curvature 2 sin(alpha) / L.
                ld = max(math.hypot(target[0] - x, target[1] - y), 1e-3)
                w = _clamp(v * 2.0 * math.sin(heading_err) / ld, -self.max_w, self.max_w)
                return v, w
        if self.phase == "turn":
            err = wrap_angle(leg.final_yaw - yaw)
            if abs(err) < math.radians(1.0):
                self.phase = "dwell"
            else:
                return 0.0, _clamp(2.5 * err, -self.max_w, self.max_w)
        # dwell
        self._dwell_left -= dt
        if self._dwell_left <= 0.0:
            self.events.append((leg.label, "arrived"))
            self.leg_index += 1
            self.phase, self._seg = "drive", 0
        return 0.0, 0.0

    def _lookahead_point(self, leg: Leg, p: np.ndarray) -> np.ndarray:
        path = leg.path
        # Advance the current segment while the robot is past its end.
        while self._seg < len(path) - 2:
            a, b = path[self._seg], path[self._seg + 1]
            ab = b - a
            if np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12) >= 1.0 or \
                    math.hypot(p[0] - b[0], p[1] - b[1]) < self.lookahead:
                self._seg += 1
            else:
                break
        a, b = path[self._seg], path[self._seg + 1]
        ab = b - a
        L2 = max(float(np.dot(ab, ab)), 1e-12)
        s = _clamp(float(np.dot(p - a, ab)) / L2, 0.0, 1.0)
        foot = a + s * ab
        # March `lookahead` along the path from the foot point.
        remaining = self.lookahead
        pt, seg = foot, self._seg
        while True:
            end = path[seg + 1]
            d = math.hypot(end[0] - pt[0], end[1] - pt[1])
            if d >= remaining or seg + 1 >= len(path) - 1:
                if d >= remaining:
                    return pt + (end - pt) * (remaining / max(d, 1e-12))
                return end
            remaining -= d
            pt, seg = end, seg + 1


@dataclass
class HeadSweep:
    """Where the head should look to find signs: step and stare. The pan visits `stops`
    angles across +-`amplitude` and back (ping-pong), holding each for `dwell` seconds so most
    frames are sharp (the servos' rate limit makes the moves in between blur a little), at a
    tilt that looks slightly up at sign height. `phase` (0..1) is where in the cycle it starts.
    `command(pan, tilt, t)` overrides the sweep for `hold` seconds (the pipeline's request)."""
    amplitude: float = math.radians(100)
    stops: int = 5
    dwell: float = 1.2
    tilt: float = math.radians(-4)
    phase: float = 0.0
    hold: float = 3.0
    _override: tuple[float, float, float] | None = None    # (pan, tilt, until_t)

    @property
    def period(self) -> float:
        return 2 * (self.stops - 1) * self.dwell

    def command(self, pan: float, tilt: float, t: float) -> None:
        self._override = (float(pan), float(tilt), t + self.hold)

    def target(self, t: float) -> tuple[float, float]:
        if self._override is not None:
            pan, tilt, until = self._override
            if t < until:
                return pan, tilt
            self._override = None
        if self.stops < 2:
            return 0.0, self.tilt
        n = self.stops - 1
        k = int(math.floor(t / self.dwell + self.phase * 2 * n)) % (2 * n)
        index = k if k <= n else 2 * n - k
        return -self.amplitude + 2 * self.amplitude * index / n, self.tilt
