"""Map validation that names the problem: duplicates, things outside the walls, overlapping
tables, a sign that no aisle can see. Pure functions over a map dict (any shape: this is also
what `POST /api/map/validate` runs on arbitrary JSON, so nothing here trusts types).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from backend.localization.rfid import TAG_SIZE
from backend.store.maps import normalize_walls

MAX_TABLES, MAX_TAGS, MAX_WALLS = 999, 20000, 2000   # bounds that keep a validation cheap
# Problems that make a map unusable (it cannot be stored at all, whatever it had before); the other
# kinds are warnings a stored map may carry, and only an edit that adds one is refused.
HARD_KINDS = frozenset({"invalid", "duplicate_table", "duplicate_tag"})

# Two floor tags whose centres are closer than one tag's side (TAG_SIZE, 28 mm: the paper's §4.1 tags,
# the size the RFID fix's uncertainty is computed from) cannot both lie flat: their squares, whatever
# their turn, overlap (each holds a circle of half that side). Such tags are stacked or typed twice,
# and a reader over them reports whichever answers, so the map says the floor holds what it cannot.
MIN_TAG_SPACING = TAG_SIZE

# A service robot's footprint radius (m): an aisle is floor at least this far from tables and walls.
ROBOT_RADIUS = 0.25
# Where a robot can read a sign from: distances (m) and angles off the sign's normal (rad).
VIEW_DISTANCES = [0.6 + 0.2 * i for i in range(13)]          # 0.6 .. 3.0 m
VIEW_ANGLES = [math.radians(a) for a in range(-50, 51, 10)]   # a sign turned ±50° still reads


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _bounds(walls: list[list[float]]) -> tuple[float, float, float, float] | None:
    if not walls:
        return None
    xs = [c for w in walls for c in (w[0], w[2])]
    ys = [c for w in walls for c in (w[1], w[3])]
    return min(xs), min(ys), max(xs), max(ys)


def _is_closed(walls: list[list[float]]) -> bool:
    """True when the segments form closed outlines (every endpoint shared by an even number of
    segments): then inside/outside is the even-odd rule, so an L-shaped room's notch is outside."""
    if len(walls) < 3:
        return False
    degree: dict[tuple, int] = {}
    for w in walls:
        for p in ((w[0], w[1]), (w[2], w[3])):
            key = (round(p[0], 6), round(p[1], 6))
            degree[key] = degree.get(key, 0) + 1
    return all(d % 2 == 0 for d in degree.values())


def _even_odd(pt, walls) -> bool:
    inside = False
    px, py = pt
    for x0, y0, x1, y1 in walls:
        if (y0 > py) != (y1 > py):
            if px < x0 + (py - y0) * (x1 - x0) / (y1 - y0):
                inside = not inside
    return inside


class _Room:
    """Where things may stand: inside the walls' outline when they close, else their bounding box."""

    def __init__(self, walls: list[list[float]]):
        self.walls = walls
        self.bounds = _bounds(walls)
        self.closed = _is_closed(walls)

    def contains(self, pt, margin: float = 0.0) -> bool:
        if self.bounds is None:
            return True
        b = self.bounds
        if not (b[0] + margin - 1e-9 <= pt[0] <= b[2] - margin + 1e-9 and b[1] + margin - 1e-9 <= pt[1] <= b[3] - margin + 1e-9):
            return False
        if self.closed:
            # A point on a wall is inside (the even-odd rule alone is undecided on the outline).
            on_wall = any(_wall_distance(pt, w) <= 1e-9 for w in self.walls)
            if not on_wall and not _even_odd(pt, self.walls):
                return False
            if margin > 0 and any(_wall_distance(pt, w) < margin - 1e-9 for w in self.walls):
                return False
        return True

    def contains_all(self, points, margins=None) -> list[bool]:
        """`contains` for many points at once (a map may hold 999 tables, 20,000 tags and 2,000
        walls: point by point that was minutes of Python)."""
        P = np.asarray(points, float).reshape(-1, 2)
        m = np.zeros(len(P)) if margins is None else np.asarray(margins, float).reshape(-1)
        if self.bounds is None or not len(P):
            return [True] * len(P)
        b = self.bounds
        ok = ((b[0] + m - 1e-9 <= P[:, 0]) & (P[:, 0] <= b[2] - m + 1e-9)
              & (b[1] + m - 1e-9 <= P[:, 1]) & (P[:, 1] <= b[3] - m + 1e-9))
        if self.closed:
            W = np.array(self.walls, float).reshape(-1, 4)
            for i in range(0, len(P), 256):   # (256 points × walls) at a time
                Pc, mc = P[i:i + 256], m[i:i + 256]
                dist = _wall_distances(Pc, W)
                inside = (dist <= 1e-9).any(axis=1) | _even_odd_all(Pc, W)
                inside &= ~((mc[:, None] > 0) & (dist < mc[:, None] - 1e-9)).any(axis=1)
                ok[i:i + 256] &= inside
        return [bool(x) for x in ok]

    def describe(self) -> str:
        b = self.bounds
        shape = "the walls' outline" if self.closed else "the walls"
        return f"{shape} (x {b[0]:.2f}..{b[2]:.2f}, y {b[1]:.2f}..{b[3]:.2f} m)"


def _segments_cross(p, q, a, b) -> bool:
    def orient(o, s, t):
        return (s[0] - o[0]) * (t[1] - o[1]) - (s[1] - o[1]) * (t[0] - o[0])
    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def _in_pantry(pt, pantry, margin=0.0) -> bool:
    if not pantry:
        return False
    dx, dy = pt[0] - pantry["x"], pt[1] - pantry["y"]
    c, s = math.cos(pantry["yaw"]), math.sin(pantry["yaw"])
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    # yaw is the service face's outward normal: depth runs along it, width along the face.
    return abs(lx) <= pantry["depth"] / 2 + margin and abs(ly) <= pantry["width"] / 2 + margin


def _wall_distance(pt, w) -> float:
    ax, ay, bx, by = w
    vx, vy = bx - ax, by - ay
    L2 = vx * vx + vy * vy
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((pt[0] - ax) * vx + (pt[1] - ay) * vy) / L2))
    return math.hypot(pt[0] - ax - t * vx, pt[1] - ay - t * vy)


def _problem(kind: str, message: str, **where) -> dict:
    return {"kind": kind, "message": message, **where}


def validate_map(map_file: Any) -> list[dict]:
    """Every problem found in `map_file`, each `{"kind", "message", "table"|"tag"?}`; [] when fine."""
    if not isinstance(map_file, dict):
        return [_problem("invalid", "a map must be a JSON object with name, tables, tags and pantry")]
    for key, most in (("tables", MAX_TABLES), ("tags", MAX_TAGS), ("walls", MAX_WALLS)):
        if isinstance(map_file.get(key), list) and len(map_file[key]) > most:
            return [_problem("invalid", f"{len(map_file[key])} {key} is more than a restaurant map holds (at most {most})")]
    problems: list[dict] = []
    try:
        walls = normalize_walls(map_file.get("walls"))
    except ValueError as exc:
        problems.append(_problem("invalid", str(exc)))
        walls = []
    room = _Room(walls)
    bounds = room.bounds

    sd = map_file.get("sign_diameter", 0.30)
    if sd is not None and (_num(sd) is None or _num(sd) <= 0):
        problems.append(_problem("invalid", f"sign_diameter must be a positive number of metres, not {sd!r}"))

    # -- tables
    tables: list[dict] = []
    seen: set[int] = set()
    raw_tables = map_file.get("tables") or []
    if not isinstance(raw_tables, list):
        problems.append(_problem("invalid", "tables must be a list"))
        raw_tables = []
    for i, t in enumerate(raw_tables):
        if not isinstance(t, dict):
            problems.append(_problem("invalid", f"table entry {i} is not an object"))
            continue
        n = t.get("number")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            problems.append(_problem("invalid", f"table entry {i}: number must be a positive integer, not {n!r}"))
            continue
        vals = {k: _num(t.get(k)) for k in ("x", "y", "radius", "sign_height", "sign_yaw")}
        bad = [k for k, v in vals.items() if v is None]
        if bad:
            problems.append(_problem("invalid", f"table {n}: {', '.join(bad)} must be finite numbers (metres, radians)",
                                     table=n))
            continue
        if vals["radius"] <= 0:
            problems.append(_problem("invalid", f"table {n}: radius must be positive, not {vals['radius']}", table=n))
            continue
        if not 0 < vals["sign_height"] <= 4.0:
            problems.append(_problem("invalid", f"table {n}: sign_height {vals['sign_height']} m is not between 0 and 4 m",
                                     table=n))
            continue
        if t.get("sign_diameter") is not None and (_num(t["sign_diameter"]) is None or _num(t["sign_diameter"]) <= 0):
            problems.append(_problem("invalid", f"table {n}: sign_diameter must be a positive number", table=n))
        if n in seen:
            problems.append(_problem("duplicate_table", f"table number {n} is used twice; numbers must be unique",
                                     table=n))
            continue
        seen.add(n)
        tables.append({"number": n, **vals})

    # -- pantry
    pantry = map_file.get("pantry")
    if pantry is not None:
        pv = {k: _num(pantry.get(k)) if isinstance(pantry, dict) else None for k in ("x", "y", "yaw", "width", "depth")}
        if any(v is None for v in pv.values()) or pv["width"] <= 0 or pv["depth"] <= 0:
            problems.append(_problem("invalid", "pantry needs finite x, y, yaw and positive width, depth (metres, radians)"))
            pantry = None
        else:
            pantry = pv
            if bounds:
                c, s = math.cos(pv["yaw"]), math.sin(pv["yaw"])
                corners = [(pv["x"] + c * a - s * b, pv["y"] + s * a + c * b)
                           for a in (-pv["depth"] / 2, pv["depth"] / 2) for b in (-pv["width"] / 2, pv["width"] / 2)]
                if any(not room.contains((cx, cy)) for cx, cy in corners):
                    problems.append(_problem("pantry_outside", "the pantry reaches outside the walls"))

    # -- tables against walls and each other
    inside = room.contains_all([(t["x"], t["y"]) for t in tables], [t["radius"] for t in tables])
    for t, t_inside in zip(tables, inside):
        if bounds and not t_inside:
            problems.append(_problem("table_outside",
                                     f"table {t['number']} at ({t['x']:.2f}, {t['y']:.2f}) m is not inside the walls: "
                                     f"its {t['radius']:.2f} m radius must fit within {room.describe()}",
                                     table=t["number"]))
        if pantry and _in_pantry((t["x"], t["y"]), pantry, margin=t["radius"]):
            problems.append(_problem("table_overlap", f"table {t['number']} overlaps the pantry", table=t["number"]))
    for i, a in enumerate(tables):
        for b in tables[i + 1:]:
            gap = math.hypot(a["x"] - b["x"], a["y"] - b["y"]) - a["radius"] - b["radius"]
            if gap < 0:
                problems.append(_problem("table_overlap",
                                         f"tables {a['number']} and {b['number']} overlap by {-gap * 100:.0f} cm",
                                         table=b["number"], other=a["number"]))

    # -- signs an aisle can see
    visible = _SignViews(room, walls, tables, pantry)
    for t in tables:
        if not visible.from_some_aisle(t):
            problems.append(_problem("sign_hidden",
                                     f"no aisle can see the sign of table {t['number']}: no free floor within 3 m "
                                     f"in front of either face; turn it (sign_yaw) or move the table",
                                     table=t["number"]))

    # -- tags
    seen_tags: set[str] = set()
    raw_tags = map_file.get("tags") or []
    if not isinstance(raw_tags, list):
        problems.append(_problem("invalid", "tags must be a list"))
        raw_tags = []
    placed = [i for i, g in enumerate(raw_tags)
              if isinstance(g, dict) and _num(g.get("x")) is not None and _num(g.get("y")) is not None]
    tag_inside = dict(zip(placed, room.contains_all([(_num(raw_tags[i]["x"]), _num(raw_tags[i]["y"])) for i in placed])))
    kept: list[tuple[str, float, float]] = []
    for i, g in enumerate(raw_tags):
        if not isinstance(g, dict) or not isinstance(g.get("uid"), str) or not g["uid"]:
            problems.append(_problem("invalid", f"tag entry {i} needs a uid (hex string)"))
            continue
        uid = g["uid"]
        x, y = _num(g.get("x")), _num(g.get("y"))
        if x is None or y is None:
            problems.append(_problem("invalid", f"tag {uid}: x and y must be finite numbers (metres)", tag=uid))
            continue
        if uid.lower() in seen_tags:
            problems.append(_problem("duplicate_tag", f"tag uid {uid} is used twice; uids must be unique", tag=uid))
            continue
        seen_tags.add(uid.lower())
        if bounds and not tag_inside[i]:
            problems.append(_problem("tag_outside", f"tag {uid} at ({x:.2f}, {y:.2f}) m is outside the map: "
                                     f"it must lie within {room.describe()}", tag=uid))
        kept.append((uid, x, y))
    problems.extend(_stacked_tags(kept))
    return problems


def _stacked_tags(tags: list[tuple[str, float, float]]) -> list[dict]:
    """A problem for each pair of tags closer than MIN_TAG_SPACING. Tags are binned in cells of that
    size, so only a cell and its neighbours can hold such a pair: the candidate pairs come from five
    neighbour offsets (half the 3 × 3 block, so each pair once) by searchsorted over the sorted cells,
    all at once (20,000 tags in milliseconds; the point-by-point loop was a tenth of a second)."""
    if len(tags) < 2:
        return []
    P = np.array([(x, y) for _, x, y in tags], float)
    cells = np.floor(P / MIN_TAG_SPACING).astype(np.int64)
    cells -= cells.min(axis=0) - 1                      # ≥ 1, so the offsets below stay ≥ 0
    width = int(cells[:, 1].max()) + 2
    keys = cells[:, 0] * width + cells[:, 1]
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    firsts, seconds = [], []
    for dx, dy in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1)):
        target = keys + dx * width + dy
        lo = np.searchsorted(sorted_keys, target, "left")
        counts = np.searchsorted(sorted_keys, target, "right") - lo
        total = int(counts.sum())
        if not total:
            continue
        i = np.repeat(np.arange(len(P)), counts)
        starts = np.repeat(lo - (np.cumsum(counts) - counts), counts)
        j = order[starts + np.arange(total)]
        keep = j > i if (dx, dy) == (0, 0) else np.ones(total, bool)   # in one cell: each pair once, not itself
        firsts.append(i[keep])
        seconds.append(j[keep])
    if not firsts:
        return []
    i, j = np.concatenate(firsts), np.concatenate(seconds)
    d = np.hypot(P[i, 0] - P[j, 0], P[i, 1] - P[j, 1])
    close = d < MIN_TAG_SPACING
    out = []
    for a, b, dist in sorted(zip(i[close].tolist(), j[close].tolist(), d[close].tolist()),
                             key=lambda t: (max(t[0], t[1]), min(t[0], t[1]))):
        # named in uid order, so the same pair is the same problem however the list is ordered
        first, second = sorted((tags[a][0], tags[b][0]), key=str.lower)
        out.append(_problem("tag_overlap",
                            f"tags {first} and {second} are {dist * 1000:.0f} mm apart: a tag is "
                            f"{TAG_SIZE * 1000:.0f} mm wide, so they would lie on each other; "
                            f"move one at least {MIN_TAG_SPACING * 1000:.0f} mm away or remove it",
                            tag=second, other=first))
    return out


class _SignViews:
    """Whether some free floor within 3 m in front of a sign's faces sees it: the VIEW_ANGLES ×
    VIEW_DISTANCES points of both faces, each free (inside the room, a robot's radius from every wall,
    table and the pantry) with no wall across its line of sight. All points of one sign at once,
    against the walls and tables near it: the per-point loop cost O(tables + walls) Python steps per
    point, and a map of 999 packed tables took 52 s (`tests/service/test_validation_props.py` holds
    the two to the same verdicts)."""

    def __init__(self, room: "_Room", walls: list[list[float]], tables: list[dict], pantry: dict | None):
        self.room, self.pantry = room, pantry
        self.walls = np.array(walls, float).reshape(-1, 4)
        self.tables = np.array([[t["x"], t["y"], t["radius"]] for t in tables], float).reshape(-1, 3)
        dirs = [(face, a, d) for face in (0.0, math.pi) for a in VIEW_ANGLES for d in VIEW_DISTANCES]
        self._face_angle = np.array([f + a for f, a, _ in dirs])
        self._dist = np.array([d for _, _, d in dirs])

    def from_some_aisle(self, t: dict) -> bool:
        sign = np.array([t["x"], t["y"]])
        direction = t["sign_yaw"] + self._face_angle
        P = np.column_stack([sign[0] + self._dist * np.cos(direction), sign[1] + self._dist * np.sin(direction)])
        # Only what is near the sign can touch its view points (all within VIEW_DISTANCES[-1] of it)
        # or cross their lines of sight; the inside test alone needs every wall.
        reach = VIEW_DISTANCES[-1] + ROBOT_RADIUS + 1e-6
        T = self.tables[np.hypot(self.tables[:, 0] - sign[0], self.tables[:, 1] - sign[1]) < reach + self.tables[:, 2]]
        W = self.walls[_wall_distances(sign[None, :], self.walls)[0] <= reach]
        free = self._free(P, T, W)
        return bool(free.any() and (~_sight_blocked(P[free], sign, W)).any())

    def _free(self, P: np.ndarray, T: np.ndarray, W: np.ndarray) -> np.ndarray:
        free = np.ones(len(P), bool)
        if self.room.bounds:
            dist = _wall_distances(P, W)
            free &= self._inside(P, dist)
            free &= ~(dist < ROBOT_RADIUS).any(axis=1)
        if len(T):
            free &= ~(np.hypot(P[:, 0:1] - T[None, :, 0], P[:, 1:2] - T[None, :, 1]) < T[None, :, 2] + ROBOT_RADIUS).any(axis=1)
        if self.pantry:
            free &= ~np.array([_in_pantry((float(x), float(y)), self.pantry, margin=ROBOT_RADIUS) for x, y in P])
        return free

    def _inside(self, P: np.ndarray, near_dist: np.ndarray) -> np.ndarray:
        """`_Room.contains(pt, margin=ROBOT_RADIUS)` per point (`near_dist`: to the walls near them)."""
        b, margin = self.room.bounds, ROBOT_RADIUS
        ok = ((b[0] + margin - 1e-9 <= P[:, 0]) & (P[:, 0] <= b[2] - margin + 1e-9)
              & (b[1] + margin - 1e-9 <= P[:, 1]) & (P[:, 1] <= b[3] - margin + 1e-9))
        if self.room.closed:
            even_odd = _even_odd_all(P, self.walls)
            ok &= (near_dist <= 1e-9).any(axis=1) | even_odd
            ok &= ~(near_dist < margin - 1e-9).any(axis=1)
        return ok


def _wall_distances(P: np.ndarray, W: np.ndarray) -> np.ndarray:
    """(points, walls) distances, as `_wall_distance`."""
    ax, ay, bx, by = (W[None, :, k] for k in range(4))
    vx, vy = bx - ax, by - ay
    L2 = vx * vx + vy * vy
    px, py = P[:, 0:1], P[:, 1:2]
    t = np.where(L2 == 0, 0.0, np.clip(((px - ax) * vx + (py - ay) * vy) / np.where(L2 == 0, 1.0, L2), 0.0, 1.0))
    return np.hypot(px - ax - t * vx, py - ay - t * vy)


def _even_odd_all(P: np.ndarray, W: np.ndarray) -> np.ndarray:
    """`_even_odd` per point: an odd number of walls crossed by the ray to +x. Walls that straddle no
    point's y, or lie wholly left of every point, cannot count and are dropped first."""
    ylo, yhi = np.minimum(W[:, 1], W[:, 3]), np.maximum(W[:, 1], W[:, 3])
    W = W[(ylo <= P[:, 1].max()) & (yhi > P[:, 1].min()) & (np.maximum(W[:, 0], W[:, 2]) >= P[:, 0].min() - 1e-6)]
    x0, y0, x1, y1 = (W[None, :, k] for k in range(4))
    px, py = P[:, 0:1], P[:, 1:2]
    straddles = (y0 > py) != (y1 > py)
    with np.errstate(invalid="ignore", divide="ignore"):
        crosses = straddles & (px < x0 + (py - y0) * (x1 - x0) / np.where(straddles, y1 - y0, 1.0))
    return np.count_nonzero(crosses, axis=1) % 2 == 1


def _sight_blocked(P: np.ndarray, sign: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Per point: `_segments_cross(pt, sign, w[:2], w[2:])` for some wall w."""
    ax, ay, bx, by = (W[None, :, k] for k in range(4))
    px, py = P[:, 0:1], P[:, 1:2]
    qx, qy = float(sign[0]), float(sign[1])

    def orient(ox, oy, sx, sy, tx, ty):
        return (sx - ox) * (ty - oy) - (sy - oy) * (tx - ox)
    d1, d2 = orient(ax, ay, bx, by, px, py), orient(ax, ay, bx, by, qx, qy)
    d3, d4 = orient(px, py, qx, qy, ax, ay), orient(px, py, qx, qy, bx, by)
    return ((d1 * d2 < 0) & (d3 * d4 < 0)).any(axis=1)
