"""The map repository: versioned maps in the map-file format of DESIGN.md (plus "version" and
"walls"). Every edit writes a whole new version and makes it active; history is kept.

A map dict here is canonical: tables sorted by number, tags by uid, walls as segments
`[x0, y0, x1, y1]` (metres, `map` frame), pantry a dict or None.
"""
from __future__ import annotations

import copy
import math
import sqlite3
from typing import Any

DEFAULT_SIGN_DIAMETER = 0.30
TABLE_FIELDS = ("number", "x", "y", "radius", "sign_height", "sign_yaw")
OPTIONAL_TABLE_FIELDS = ("sign_diameter", "sign_colour")
PANTRY_FIELDS = ("x", "y", "yaw", "width", "depth")


class MapNotFound(LookupError):
    pass


class VersionConflict(Exception):
    """An edit was based on a version that is no longer the active one."""

    def __init__(self, expected: int, current: int):
        super().__init__(f"the map changed: you edited version {expected}, the active version is {current}")
        self.expected = expected
        self.current = current


MAX_WALL_COORD_M = 1000.0   # as far as the API lets a table or tag be from the origin


def _is_number(c) -> bool:
    return isinstance(c, (int, float)) and not isinstance(c, bool)


def normalize_walls(walls: Any) -> list[list[float]]:
    """Accept the wall shapes people write and return segments [x0, y0, x1, y1].

    Accepted: [[x0,y0,x1,y1], ...]; [[[x0,y0],[x1,y1]], ...]; [{"x0","y0","x1","y1"}, ...];
    or one closed outline [[x,y], [x,y], ...] (three or more points, closed automatically).
    Coordinates are JSON numbers (a string such as "12" is refused, not converted), finite and
    within ±MAX_WALL_COORD_M of the origin.
    """
    if not walls:
        return []
    if not isinstance(walls, list):
        raise ValueError("walls must be a list of segments [x0, y0, x1, y1]")
    if all(isinstance(p, (list, tuple)) and len(p) == 2 and all(_is_number(c) for c in p)
           for p in walls) and len(walls) >= 3:
        pts = [tuple(p) for p in walls]
        segs = [(i, walls[i], [*pts[i], *pts[(i + 1) % len(pts)]]) for i in range(len(pts))]
    else:
        segs = []
        for i, w in enumerate(walls):
            if isinstance(w, dict):
                try:
                    seg = [w["x0"], w["y0"], w["x1"], w["y1"]]
                except KeyError as exc:
                    raise ValueError(f"wall {i} lacks {exc.args[0]!r}; give x0, y0, x1, y1") from None
            elif isinstance(w, (list, tuple)) and len(w) == 2 and all(isinstance(p, (list, tuple)) and len(p) == 2 for p in w):
                seg = [*w[0], *w[1]]
            elif isinstance(w, (list, tuple)) and len(w) == 4:
                seg = list(w)
            else:
                raise ValueError(f"wall {i} is not a segment [x0, y0, x1, y1]: {w!r}")
            segs.append((i, w, seg))
    out = []
    for i, w, seg in segs:
        if not all(_is_number(c) for c in seg):
            raise ValueError(f"wall {i} has a coordinate that is not a number: {w!r}")
        seg = [float(c) for c in seg]
        if not all(math.isfinite(c) for c in seg):
            raise ValueError(f"wall {i} has a coordinate that is not finite: {w!r}")
        if any(abs(c) > MAX_WALL_COORD_M for c in seg):
            raise ValueError(f"wall {i} reaches beyond {MAX_WALL_COORD_M:.0f} m of the origin: {w!r}")
        out.append(seg)
    return out


def canonical(map_file: dict) -> dict:
    """The map as stored: only known fields, sorted, walls as segments."""
    tables = []
    for t in map_file.get("tables") or []:
        row = {k: t[k] for k in TABLE_FIELDS}
        row["number"] = int(row["number"])
        for k in ("x", "y", "radius", "sign_height", "sign_yaw"):
            row[k] = float(row[k])
        for k in OPTIONAL_TABLE_FIELDS:
            if t.get(k) is not None:
                row[k] = t[k]
        tables.append(row)
    tags = [{"uid": str(g["uid"]), "x": float(g["x"]), "y": float(g["y"])} for g in map_file.get("tags") or []]
    pantry = map_file.get("pantry")
    return {
        "name": str(map_file.get("name") or "restaurant"),
        "sign_diameter": float(map_file.get("sign_diameter") or DEFAULT_SIGN_DIAMETER),
        "tables": sorted(tables, key=lambda t: t["number"]),
        "tags": sorted(tags, key=lambda g: g["uid"].lower()),
        "pantry": {k: float(pantry[k]) for k in PANTRY_FIELDS} if pantry else None,
        "walls": normalize_walls(map_file.get("walls")),
    }


# -- reads -----------------------------------------------------------------------------------
def active_version(conn: sqlite3.Connection) -> int | None:
    row = conn.execute("SELECT version FROM map_active WHERE id = 1").fetchone()
    return row[0] if row else None


def load(conn: sqlite3.Connection, version: int | None = None) -> dict:
    """The map at `version` (default: the active one) with its "version"."""
    if version is None:
        version = active_version(conn)
        if version is None:
            raise MapNotFound("there is no map yet; import one with PUT /api/map")
    head = conn.execute("SELECT name, sign_diameter FROM maps WHERE version = ?", (version,)).fetchone()
    if head is None:
        raise MapNotFound(f"there is no map version {version}")
    tables = []
    for r in conn.execute("SELECT * FROM map_tables WHERE version = ? ORDER BY number", (version,)):
        t = {k: r[k] for k in TABLE_FIELDS}
        for k in OPTIONAL_TABLE_FIELDS:
            if r[k] is not None:
                t[k] = r[k]
        tables.append(t)
    tags = [{"uid": r["uid"], "x": r["x"], "y": r["y"]}
            for r in conn.execute("SELECT uid, x, y FROM map_tags WHERE version = ? ORDER BY uid COLLATE NOCASE",
                                  (version,))]
    p = conn.execute("SELECT * FROM map_pantry WHERE version = ?", (version,)).fetchone()
    walls = [[r["x0"], r["y0"], r["x1"], r["y1"]]
             for r in conn.execute("SELECT * FROM map_walls WHERE version = ? ORDER BY seq", (version,))]
    return {
        "version": version,
        "name": head["name"],
        "sign_diameter": head["sign_diameter"],
        "tables": tables,
        "tags": tags,
        "pantry": {k: p[k] for k in PANTRY_FIELDS} if p else None,
        "walls": walls,
    }


def list_versions(conn: sqlite3.Connection) -> list[dict]:
    active = active_version(conn)
    return [{"version": r["version"], "created_at": r["created_at"], "author": r["author"],
             "message": r["message"], "based_on": r["based_on"], "active": r["version"] == active}
            for r in conn.execute("SELECT * FROM maps ORDER BY version")]


# -- writes ----------------------------------------------------------------------------------
def save_version(conn: sqlite3.Connection, map_file: dict, *, author: str | None, message: str = "",
                 expected_version: int | None = None) -> int:
    """Write `map_file` as a new version and make it active. Call inside `Database.write()`.

    `expected_version`, when given, must be the active version (checked in this same
    transaction, so two editors cannot both win).
    """
    current = active_version(conn)
    if expected_version is not None and expected_version != current:
        raise VersionConflict(expected_version, current)
    m = canonical(map_file)
    cur = conn.execute("INSERT INTO maps(name, sign_diameter, based_on, author, message) VALUES (?,?,?,?,?)",
                       (m["name"], m["sign_diameter"], current, author, message))
    v = cur.lastrowid
    conn.executemany(
        "INSERT INTO map_tables(version, number, x, y, radius, sign_height, sign_yaw, sign_diameter, sign_colour)"
        " VALUES (?,?,?,?,?,?,?,?,?)",
        [(v, t["number"], t["x"], t["y"], t["radius"], t["sign_height"], t["sign_yaw"],
          t.get("sign_diameter"), t.get("sign_colour")) for t in m["tables"]])
    conn.executemany("INSERT INTO map_tags(version, uid, x, y) VALUES (?,?,?,?)",
                     [(v, g["uid"], g["x"], g["y"]) for g in m["tags"]])
    if m["pantry"]:
        p = m["pantry"]
        conn.execute("INSERT INTO map_pantry(version, x, y, yaw, width, depth) VALUES (?,?,?,?,?,?)",
                     (v, p["x"], p["y"], p["yaw"], p["width"], p["depth"]))
    conn.executemany("INSERT INTO map_walls(version, seq, x0, y0, x1, y1) VALUES (?,?,?,?,?,?)",
                     [(v, i, *w) for i, w in enumerate(m["walls"])])
    conn.execute("INSERT INTO map_active(id, version) VALUES (1, ?) "
                 "ON CONFLICT(id) DO UPDATE SET version = excluded.version", (v,))
    return v


def activate(conn: sqlite3.Connection, version: int, *, author: str | None,
             expected_version: int | None = None) -> int:
    """Roll back (or forward) to `version` by writing a new version that copies it."""
    old = load(conn, version)
    return save_version(conn, old, author=author, message=f"activate version {version}",
                        expected_version=expected_version)


# -- diff ------------------------------------------------------------------------------------
def diff(a: dict, b: dict) -> dict:
    """What changed from map `a` to map `b`: tables and tags added/removed/changed, pantry, walls."""
    def keyed(items, key, fold=False):
        return {(str(i[key]).lower() if fold else i[key]): i for i in items}

    def section(old: dict, new: dict, key: str) -> dict:
        added = [new[k] for k in sorted(new.keys() - old.keys())]
        removed = [old[k] for k in sorted(old.keys() - new.keys())]
        changed = []
        for k in sorted(old.keys() & new.keys()):
            fields = {f: {"from": old[k].get(f), "to": new[k].get(f)}
                      for f in sorted(set(old[k]) | set(new[k])) if f != key and old[k].get(f) != new[k].get(f)}
            if fields:
                changed.append({key: new[k][key], "fields": fields})
        return {"added": added, "removed": removed, "changed": changed}

    return {
        "from": a.get("version"), "to": b.get("version"),
        "tables": section(keyed(a["tables"], "number"), keyed(b["tables"], "number"), "number"),
        "tags": section(keyed(a["tags"], "uid", True), keyed(b["tags"], "uid", True), "uid"),
        "pantry": None if a.get("pantry") == b.get("pantry") else {"from": a.get("pantry"), "to": b.get("pantry")},
        "walls": None if a.get("walls") == b.get("walls") else {"from": len(a.get("walls") or []),
                                                                "to": len(b.get("walls") or [])},
        "name": None if a.get("name") == b.get("name") else {"from": a.get("name"), "to": b.get("name")},
        "sign_diameter": None if a.get("sign_diameter") == b.get("sign_diameter")
        else {"from": a.get("sign_diameter"), "to": b.get("sign_diameter")},
    }


def edited(map_file: dict) -> dict:
    """A deep copy to edit (without its version)."""
    m = copy.deepcopy(map_file)
    m.pop("version", None)
    return m
