"""RFID floor tags of the active map, and the grid generator for the tags before the pantry."""
from __future__ import annotations

import math
from typing import Annotated

from fastapi import APIRouter, Header, Response

from backend.api.deps import ApiError, BusDep, DbDep, Editor, FleetDep, Reader
from backend.api.mapedit import apply_edit, parse_if_match, set_etag
from backend.api.schemas import TagCreate, TagGrid, TagPublic, TagUpdate
from backend.store import maps as map_repo

router = APIRouter(prefix="/tags", tags=["tags"])
IfMatch = Annotated[str | None, Header(description='"<map version>" this edit is based on (409 if the map moved on); without it the edit applies to the current version')]
MAX_GRID_TAGS = 2000


def _find(m: dict, uid: str) -> dict:
    for g in m["tags"]:
        if g["uid"].lower() == uid.lower():
            return g
    raise ApiError(404, f"there is no tag {uid} in the active map")


def _active(db) -> dict:
    with db.read() as conn:
        try:
            return map_repo.load(conn)
        except map_repo.MapNotFound as exc:
            raise ApiError(404, str(exc)) from None


@router.get("", response_model=list[TagPublic])
def list_tags(db: DbDep, response: Response, _: Reader) -> list[dict]:
    m = _active(db)
    set_etag(response, m["version"])
    return m["tags"]


@router.get("/{uid}", response_model=TagPublic)
def get_tag(uid: str, db: DbDep, response: Response, _: Reader) -> dict:
    m = _active(db)
    set_etag(response, m["version"])
    return _find(m, uid)


@router.post("", response_model=TagPublic, status_code=201)
def create_tag(body: TagCreate, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, response: Response,
               if_match: IfMatch = None) -> dict:
    def add(draft: dict) -> None:
        if any(g["uid"].lower() == body.uid.lower() for g in draft["tags"]):
            raise ApiError(422, f"tag uid {body.uid} already exists; each tag needs its own uid",
                           problems=[{"kind": "duplicate_tag", "tag": body.uid,
                                      "message": f"tag uid {body.uid} already exists"}])
        draft["tags"].append(body.model_dump())

    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message=f"add tag {body.uid}",
                          if_match=parse_if_match(if_match), edit=add)
    set_etag(response, saved["version"])
    return _find(saved, body.uid)


@router.patch("/{uid}", response_model=TagPublic)
def update_tag(uid: str, body: TagUpdate, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, response: Response,
               if_match: IfMatch = None) -> dict:
    changes = body.model_dump(exclude_unset=True)

    def patch(draft: dict) -> None:
        g = _find(draft, uid)
        for k, v in changes.items():
            if v is None:
                raise ApiError(422, f"{k} cannot be null; send a number or leave it out")
            g[k] = v

    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message=f"edit tag {uid}",
                          if_match=parse_if_match(if_match), edit=patch)
    set_etag(response, saved["version"])
    return _find(saved, uid)


@router.delete("/{uid}", status_code=204)
def delete_tag(uid: str, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, if_match: IfMatch = None) -> Response:
    def remove(draft: dict) -> None:
        _find(draft, uid)
        draft["tags"] = [g for g in draft["tags"] if g["uid"].lower() != uid.lower()]

    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message=f"delete tag {uid}",
                          if_match=parse_if_match(if_match), edit=remove)
    return Response(status_code=204, headers={"ETag": f'"{saved["version"]}"'})


def grid_points(spec: TagGrid, pantry: dict | None) -> list[tuple[float, float]]:
    """Tag centres of the grid, in `map`; inclusive of both corners along each axis."""
    nx = int(math.floor(abs(spec.x1 - spec.x0) / spec.spacing + 1e-9)) + 1
    ny = int(math.floor(abs(spec.y1 - spec.y0) / spec.spacing + 1e-9)) + 1
    if nx * ny > MAX_GRID_TAGS:
        raise ApiError(422, f"that grid has {nx * ny} tags (more than {MAX_GRID_TAGS}); use a larger spacing")
    sx = math.copysign(spec.spacing, spec.x1 - spec.x0 or 1.0)
    sy = math.copysign(spec.spacing, spec.y1 - spec.y0 or 1.0)
    local = [(spec.x0 + i * sx, spec.y0 + j * sy) for j in range(ny) for i in range(nx)]
    if not spec.relative_to_pantry:
        return local
    if pantry is None:
        raise ApiError(422, "relative_to_pantry needs a pantry in the map; PUT /api/pantry first")
    c, s = math.cos(pantry["yaw"]), math.sin(pantry["yaw"])
    return [(pantry["x"] + c * a - s * b, pantry["y"] + s * a + c * b) for a, b in local]


@router.post("/grid", response_model=list[TagPublic], status_code=201,
             summary="Add a grid of tags in one map version (uids: prefix + a running hex counter)")
def add_grid(body: TagGrid, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, response: Response,
             if_match: IfMatch = None) -> list[dict]:
    def add(draft: dict) -> list[dict]:
        pts = grid_points(body, draft.get("pantry"))
        taken = {g["uid"].lower() for g in draft["tags"]}
        new, counter = [], 0
        for x, y in pts:
            while True:
                uid = f"{body.uid_prefix}{counter:06x}"
                counter += 1
                if uid.lower() not in taken:
                    break
            taken.add(uid.lower())
            new.append({"uid": uid, "x": round(x, 6), "y": round(y, 6)})
        draft["tags"].extend(new)
        return new

    saved, new = apply_edit(db, fleet, bus, author=who["name"], message=f"add a grid of tags",
                            if_match=parse_if_match(if_match), edit=add)
    set_etag(response, saved["version"])
    return new
