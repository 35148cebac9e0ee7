"""Tables of the active map. Each write makes a new map version and answers it in ETag."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Response

from backend.api.deps import ApiError, TableNumberPath, BusDep, DbDep, Editor, FleetDep, Reader
from backend.api.mapedit import apply_edit, parse_if_match, set_etag
from backend.api.schemas import TableCreate, TablePublic, TableUpdate
from backend.store import maps as map_repo

router = APIRouter(prefix="/tables", tags=["tables"])
IfMatch = Annotated[str | None, Header(description='"<map version>" this edit is based on (409 if the map moved on); without it the edit applies to the current version')]


def _public(t: dict, sign_diameter: float) -> dict:
    return {**t, "sign_diameter": t.get("sign_diameter") or sign_diameter, "sign_colour": t.get("sign_colour")}


def _active(db) -> dict:
    with db.read() as conn:
        try:
            return map_repo.load(conn)
        except map_repo.MapNotFound as exc:
            raise ApiError(404, str(exc)) from None


def _find(m: dict, number: int) -> dict:
    for t in m["tables"]:
        if t["number"] == number:
            return t
    raise ApiError(404, f"there is no table {number} in the active map")


@router.get("", response_model=list[TablePublic])
def list_tables(db: DbDep, response: Response, _: Reader) -> list[dict]:
    m = _active(db)
    set_etag(response, m["version"])
    return [_public(t, m["sign_diameter"]) for t in m["tables"]]


@router.get("/{number}", response_model=TablePublic)
def get_table(number: TableNumberPath, db: DbDep, response: Response, _: Reader) -> dict:
    m = _active(db)
    set_etag(response, m["version"])
    return _public(_find(m, number), m["sign_diameter"])


@router.post("", response_model=TablePublic, status_code=201)
def create_table(body: TableCreate, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, response: Response,
                 if_match: IfMatch = None) -> dict:
    def add(draft: dict) -> dict:
        if any(t["number"] == body.number for t in draft["tables"]):
            raise ApiError(422, f"table number {body.number} already exists; choose another number or PATCH it",
                           problems=[{"kind": "duplicate_table", "table": body.number,
                                      "message": f"table number {body.number} already exists"}])
        row = body.model_dump(exclude_none=True)
        draft["tables"].append(row)
        return row

    saved, row = apply_edit(db, fleet, bus, author=who["name"], message=f"add table {body.number}",
                            if_match=parse_if_match(if_match), edit=add)
    set_etag(response, saved["version"])
    return _public(_find(saved, body.number), saved["sign_diameter"])


@router.patch("/{number}", response_model=TablePublic)
def update_table(number: TableNumberPath, body: TableUpdate, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor,
                 response: Response, if_match: IfMatch = None) -> dict:
    changes = body.model_dump(exclude_unset=True)

    def patch(draft: dict) -> None:
        t = _find(draft, number)
        for k, v in changes.items():
            if v is None and k not in map_repo.OPTIONAL_TABLE_FIELDS:
                raise ApiError(422, f"{k} cannot be null; send a number or leave it out")
            if v is None:
                t.pop(k, None)      # null clears an optional field back to the map's default
            else:
                t[k] = v

    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message=f"edit table {number}",
                          if_match=parse_if_match(if_match), edit=patch)
    set_etag(response, saved["version"])
    return _public(_find(saved, number), saved["sign_diameter"])


@router.delete("/{number}", status_code=204)
def delete_table(number: TableNumberPath, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, if_match: IfMatch = None) -> Response:
    def remove(draft: dict) -> None:
        _find(draft, number)
        draft["tables"] = [t for t in draft["tables"] if t["number"] != number]

    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message=f"delete table {number}",
                          if_match=parse_if_match(if_match), edit=remove)
    return Response(status_code=204, headers={"ETag": f'"{saved["version"]}"'})
