"""Robots (geometry as the robot file, calibration YAML text, device configuration) and the pose log."""
from __future__ import annotations

import json
import math
import sqlite3


def upsert_robot(conn: sqlite3.Connection, name: str, geometry: dict, calibration: str | None = None,
                 devices: dict | None = None) -> None:
    conn.execute(
        "INSERT INTO robots(name, geometry, calibration, devices) VALUES (?,?,?,?) "
        "ON CONFLICT(name) DO UPDATE SET geometry = excluded.geometry, calibration = excluded.calibration,"
        " devices = excluded.devices, updated_at = strftime('%Y-%m-%dT%H:%M:%fZ','now')",
        (name, json.dumps(geometry, allow_nan=False), calibration, json.dumps(devices or {}, allow_nan=False)))


def _robot(row) -> dict:
    keys = row.keys()
    seen = row["config_file"] if "config_file" in keys else None
    return {"name": row["name"], "geometry": json.loads(row["geometry"]), "calibration": row["calibration"],
            "devices": json.loads(row["devices"]), "created_at": row["created_at"], "updated_at": row["updated_at"],
            "config_file": json.loads(seen) if seen else None}


CONFIG_FIELDS = ("geometry", "calibration", "devices")


def merge_config_file(stored: dict | None, file_values: dict) -> dict:
    """What a hardware robot starts with: per field (geometry, calibration, devices), the
    configuration file's value when the file gives one and it changed since the last start (or
    nothing is stored), else what is stored — which includes what an admin stored with
    PUT /api/robots/{id} since that start. A field the file does not give is never cleared."""
    seen = (stored or {}).get("config_file") or {}
    out = {}
    for key in CONFIG_FIELDS:
        mine = (stored or {}).get(key)
        if key == "geometry" and not mine:
            mine = None       # a row the simulator registered without a geometry
        if key in file_values and (mine is None or key not in seen
                                   or seen[key] != file_values[key]):
            out[key] = file_values[key]
        else:
            out[key] = mine
    return out


def record_start(conn: sqlite3.Connection, name: str, used: dict, file_values: dict) -> None:
    """Store what a robot started with, and what its configuration file said."""
    upsert_robot(conn, name, used.get("geometry") or {}, used.get("calibration"), used.get("devices") or {})
    conn.execute("UPDATE robots SET config_file = ? WHERE name = ?",
                 (json.dumps(file_values, allow_nan=False), name))


def list_robots(conn: sqlite3.Connection) -> list[dict]:
    return [_robot(r) for r in conn.execute("SELECT * FROM robots ORDER BY name")]


def get_robot(conn: sqlite3.Connection, name: str) -> dict | None:
    row = conn.execute("SELECT * FROM robots WHERE name = ?", (name,)).fetchone()
    return _robot(row) if row else None


def log_pose(conn: sqlite3.Connection, pose: dict) -> bool:
    """Append one pose; a pose with non-finite numbers is refused (False), never stored."""
    vals = [pose.get("stamp"), pose.get("x"), pose.get("y"), pose.get("yaw")]
    cov = pose.get("cov") or []
    try:
        if not all(math.isfinite(float(v)) for v in vals + list(cov)) or len(cov) != 9:
            return False
    except (TypeError, ValueError):
        return False
    conn.execute("INSERT OR REPLACE INTO pose_log(robot, stamp, x, y, yaw, cov, mode, sources) VALUES (?,?,?,?,?,?,?,?)",
                 (str(pose["robot"]), float(pose["stamp"]), float(pose["x"]), float(pose["y"]), float(pose["yaw"]),
                  json.dumps([float(c) for c in cov]), pose.get("mode"), json.dumps(list(pose.get("sources") or []))))
    return True


def poses(conn: sqlite3.Connection, robot: str, since: float | None = None, until: float | None = None,
          limit: int = 10000) -> list[dict]:
    """The newest `limit` poses of `robot` within [since, until], in ascending stamp order."""
    return poses_page(conn, robot, since, until, limit)[0]


def poses_page(conn: sqlite3.Connection, robot: str, since: float | None = None, until: float | None = None,
               limit: int = 10000) -> tuple[list[dict], bool]:
    """`poses`, and whether older poses in the window were left out (more than `limit` matched)."""
    q = "SELECT * FROM pose_log WHERE robot = ?"
    args: list = [robot]
    if since is not None:
        q += " AND stamp >= ?"
        args.append(since)
    if until is not None:
        q += " AND stamp <= ?"
        args.append(until)
    q += " ORDER BY stamp DESC LIMIT ?"
    args.append(limit + 1)
    rows = conn.execute(q, args).fetchall()
    truncated = len(rows) > limit
    return ([{"robot": r["robot"], "stamp": r["stamp"], "frame": "map", "x": r["x"], "y": r["y"], "yaw": r["yaw"],
              "cov": json.loads(r["cov"]), "mode": r["mode"], "sources": json.loads(r["sources"])}
             for r in reversed(rows[:limit])], truncated)


def prune_poses(conn: sqlite3.Connection, older_than: float) -> int:
    return conn.execute("DELETE FROM pose_log WHERE stamp < ?", (older_than,)).rowcount
