"""The pantry table (where RFID tags give the precise fix): pose and size."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Response

from backend.api.deps import ApiError, BusDep, DbDep, Editor, FleetDep, Reader
from backend.api.mapedit import apply_edit, parse_if_match, set_etag
from backend.api.schemas import Pantry
from backend.store import maps as map_repo

router = APIRouter(prefix="/pantry", tags=["pantry"])


@router.get("", response_model=Pantry)
def get_pantry(db: DbDep, response: Response, _: Reader) -> dict:
    with db.read() as conn:
        try:
            m = map_repo.load(conn)
        except map_repo.MapNotFound as exc:
            raise ApiError(404, str(exc)) from None
    set_etag(response, m["version"])
    if m["pantry"] is None:
        raise ApiError(404, "the map has no pantry yet; PUT /api/pantry to place it")
    return m["pantry"]


@router.put("", response_model=Pantry)
def put_pantry(body: Pantry, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, response: Response,
               if_match: Annotated[str | None, Header()] = None) -> dict:
    def place(draft: dict) -> None:
        draft["pantry"] = body.model_dump()

    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message="move the pantry",
                          if_match=parse_if_match(if_match), edit=place)
    set_etag(response, saved["version"])
    return saved["pantry"]
