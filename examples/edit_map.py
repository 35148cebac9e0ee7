"""A script that edits the map the way every client should: read the version, send If-Match,
and on 409 (someone else edited first) re-read and redo the change on the new version.

    tableside user add planner --role editor --json        # prints the token once
    TABLESIDE_TOKEN=... python examples/edit_map.py --move 7 0.25 0   # move table 7 by 25 cm east

Only the standard library; metres and radians, `map` frame.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.error
import urllib.request


def call(base: str, method: str, path: str, token: str | None, body: dict | None = None,
         if_match: str | None = None) -> tuple[int, dict, dict]:
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"   # scripts use tokens; the dashboard uses a session
    if if_match:
        headers["If-Match"] = if_match
    req = urllib.request.Request(base + path, method=method, headers=headers,
                                 data=json.dumps(body).encode() if body is not None else None)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, dict(r.headers), json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), json.loads(e.read() or b"null")


def move_table(base: str, token: str, number: int, dx: float, dy: float, attempts: int = 3) -> dict:
    for _ in range(attempts):
        status, headers, table = call(base, "GET", f"/api/tables/{number}", token)
        if status != 200:
            raise SystemExit(f"table {number}: {table['detail']}")
        etag = headers["etag"]            # the map version this table was read from, e.g. "12"
        status, headers, body = call(base, "PATCH", f"/api/tables/{number}", token,
                                     {"x": table["x"] + dx, "y": table["y"] + dy}, if_match=etag)
        if status == 200:
            print(f"table {number} now at ({body['x']:.2f}, {body['y']:.2f}) m, map version {headers['etag']}")
            return body
        if status == 409:                 # another editor was first: their version is in the answer
            print(f"conflict: {body['detail']}; retrying on version {body['current_version']}", file=sys.stderr)
            continue
        # 422 names what is wrong (overlap with another table, outside the walls, sign hidden, ...)
        problems = "; ".join(p["message"] for p in body.get("problems", [])) or body["detail"]
        raise SystemExit(f"refused ({status}): {problems}")
    raise SystemExit("gave up after repeated conflicts")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--move", nargs=3, metavar=("TABLE", "DX", "DY"), required=True)
    args = ap.parse_args()
    token = os.environ.get("TABLESIDE_TOKEN")
    if not token:
        raise SystemExit("set TABLESIDE_TOKEN to an editor's token (tableside user add NAME --role editor)")
    move_table(args.url, token, int(args.move[0]), float(args.move[1]), float(args.move[2]))


if __name__ == "__main__":
    main()
