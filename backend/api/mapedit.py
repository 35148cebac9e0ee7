"""One way to change the map: read the active version, check If-Match, apply the edit, validate,
write a new version in the same transaction, then tell the pipelines and the bus.

A write without If-Match is applied to the current version (last writer wins for that client,
but still atomically; the dashboard always sends If-Match). That includes `PUT /api/map`, as
DESIGN.md's contract has it: nothing is lost, since the replaced map stays a version one can
re-activate.
"""
from __future__ import annotations

import logging
import re
import threading
import weakref
from typing import Any, Callable

from fastapi import Response

from backend.api.deps import SQLITE_INT_MAX, ApiError
from backend.bus import Bus
from backend.store import maps as map_repo
from backend.store.db import Database
from backend.store.validation import HARD_KINDS, validate_map

log = logging.getLogger(__name__)
_ETAG = re.compile(r'^\s*(?:W/)?"?(\d+)"?\s*$')


def parse_if_match(header: str | None) -> int | None:
    if header is None or header.strip() == "*":
        return None
    m = _ETAG.match(header)
    if not m:
        raise ApiError(400, f'If-Match must be the map version in quotes, e.g. "12"; got {header!r}')
    version = int(m.group(1))
    if version > SQLITE_INT_MAX:   # sqlite3 cannot bind it: no such version can exist
        raise ApiError(400, f"If-Match names map version {version}, beyond any version this service can store")
    return version


def etag(version: int) -> str:
    return f'"{version}"'


def _problem_key(p: dict) -> tuple:
    return (p["kind"], p.get("table"), p.get("tag"), p.get("other"))


def apply_edit(db: Database, fleet: Any, bus: Bus, *, author: str, message: str, if_match: int | None,
               edit: Callable[[dict], Any], only_new_problems: bool = True,
               also_accepted: tuple[dict, ...] = ()) -> tuple[dict, Any]:
    """Run `edit(map_dict)` (mutates it in place; returns what the route answers) and commit a new
    version. Refuses, changing nothing: 409 on a stale If-Match (with both versions), 422 with
    `problems` when the edit makes the map invalid. With `only_new_problems`, problems the map
    already had (or one of the maps `also_accepted` had: a version being re-activated) do not block
    an edit — except the kinds that make a map unusable (HARD_KINDS), which are always refused."""
    with db.write() as conn:
        current_v = map_repo.active_version(conn)
        if current_v is None:
            current = {"name": "restaurant", "sign_diameter": map_repo.DEFAULT_SIGN_DIAMETER, "tables": [],
                       "tags": [], "pantry": None, "walls": []}
        else:
            current = map_repo.load(conn, current_v)
        if if_match is not None and if_match != current_v:
            try:
                yours = map_repo.load(conn, if_match)
            except map_repo.MapNotFound:
                yours = None
            raise ApiError(409, f"the map changed since you loaded it: you edited version {if_match}, the active "
                                f"version is {current_v}; reload, redo your change and send If-Match: \"{current_v}\"",
                           your_version=if_match, current_version=current_v, yours=yours, current=current)
        draft = map_repo.edited(current)
        result = edit(draft)
        if current_v is not None and _same_map(draft, current):
            # Nothing changed (PATCH {}, the values it already has, activating the active version): no new
            # version, so another editor's If-Match stays good and the pipelines are not disturbed.
            return current, result
        problems = validate_map(draft)
        if only_new_problems and problems:
            before = {_problem_key(p) for m in (current, *also_accepted) for p in validate_map(m)}
            problems = [p for p in problems if p["kind"] in HARD_KINDS or _problem_key(p) not in before]
        if problems:
            raise ApiError(422, "; ".join(p["message"] for p in problems[:5]), problems=problems)
        version = map_repo.save_version(conn, draft, author=author, message=message, expected_version=current_v)
        saved = map_repo.load(conn, version)
    # Committed and durable: now the running pipelines and the clients hear of it.
    notify_map_change(fleet, bus, saved)
    return saved, result


# Per bus: a lock that puts notifications in commit order, and the newest version notified. Two
# edits commit one after the other under the write lock but notify after it, from their own threads;
# without this the older one could reach the pipelines and the WebSocket last.
_notified: "weakref.WeakKeyDictionary[Bus, list]" = weakref.WeakKeyDictionary()
_notified_guard = threading.Lock()


def _same_map(a: dict, b: dict) -> bool:
    try:
        return map_repo.canonical(a) == map_repo.canonical(b)
    except (KeyError, TypeError, ValueError):   # a draft that cannot even be stored is not the same map
        return False


def notify_map_change(fleet: Any, bus: Bus, map_file: dict) -> None:
    """Tell the pipelines and the bus of a committed version — unless a newer version was already
    told (it arrived first): versions only grow, so the late older one is dropped, not applied."""
    with _notified_guard:
        state = _notified.setdefault(bus, [threading.Lock(), None])
    lock = state[0]
    with lock:
        version = map_file.get("version")
        if isinstance(version, int) and state[1] is not None and version <= state[1]:
            log.info("map version %s was superseded by %s before it was announced", version, state[1])
            return
        _notify(fleet, bus, map_file)
        if isinstance(version, int):
            state[1] = version


def _notify(fleet: Any, bus: Bus, map_file: dict) -> None:
    for name, pipeline in (getattr(fleet, "pipelines", None) or {}).items():
        try:
            pipeline.update_map(map_file)
        except Exception:  # a pipeline that chokes on a map must not undo a committed edit
            log.exception("robot %s refused map version %s", name, map_file.get("version"))
            bus.publish_event("device", {"robot": name, "device": "pipeline", "status": "error",
                                         "message": f"could not load map version {map_file.get('version')}"})
    bus.publish_event("map", {"version": map_file["version"]})


def set_etag(response: Response, version: int) -> None:
    response.headers["ETag"] = etag(version)
