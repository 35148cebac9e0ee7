"""The map: the active version (export/import), its versions, diffs, activation and validation."""
from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, Query, Response
from pydantic import ValidationError

from backend.api.deps import SQLITE_INT_MAX, ApiError, MapVersionPath, BusDep, DbDep, Editor, FleetDep, Reader
from backend.api.mapedit import apply_edit, parse_if_match, set_etag
from backend.api.schemas import MapImport, MapPublic, MapVersion, ValidationResult
from backend.store import maps as map_repo
from backend.store.validation import validate_map

router = APIRouter(prefix="/map", tags=["map"])


def _load(db, version: int | None = None) -> dict:
    try:
        with db.read() as conn:
            return map_repo.load(conn, version)
    except map_repo.MapNotFound as exc:
        raise ApiError(404, str(exc)) from None


@router.get("", response_model=MapPublic, summary="The active map (map-file format); ETag is its version",
            responses={304: {"description": "If-None-Match names the active version: nothing changed"}})
def get_map(db: DbDep, response: Response, _: Reader,
            if_none_match: Annotated[str | None, Header()] = None) -> Any:
    m = _load(db)
    if if_none_match and if_none_match.strip() in (f'"{m["version"]}"', f'W/"{m["version"]}"'):
        return Response(status_code=304, headers={"ETag": f'"{m["version"]}"'})
    set_etag(response, m["version"])
    return m


def schema_errors(exc: ValidationError) -> list[str]:
    """Schema errors as the API words them (`tables.0.number: Input should be ...`)."""
    return [f"{'.'.join(str(p) for p in e.get('loc', ()) if p != 'body') or 'body'}: {e.get('msg')}"
            for e in exc.errors()]


def map_from_import(doc: Any) -> dict:
    """A whole map as `PUT /api/map` takes it: the MapImport schema (ranges, patterns, angles wrapped
    to (−π, π]) and walls normalised to segments. ValueError with the API's messages when refused;
    the map file imported at start-up goes through this too, so one set of rules lets a map in."""
    try:
        new = MapImport.model_validate(doc).model_dump(exclude={"version", "message"})
    except ValidationError as exc:
        errors = schema_errors(exc)
        raise ValueError("; ".join(errors[:5]) + (f" (and {len(errors) - 5} more)" if len(errors) > 5 else "")) from None
    new["walls"] = map_repo.normalize_walls(new["walls"])
    return new


@router.put("", response_model=MapPublic, summary="Replace the whole map as a new version",
            description='Refused (422, `problems`) when it is invalid or adds a problem the active map does not '
                        'have; a warning the active map already has (e.g. two tables overlapping) does not block '
                        'the save. Send `If-Match: "<version>"` of the map you edited to be refused (409 with both versions) '
                        'if someone changed it meanwhile. Without If-Match (or with `*`) the import replaces '
                        'whatever is active; the replaced map stays in `/api/map/versions` and can be re-activated.')
def put_map(body: MapImport, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, response: Response,
            if_match: Annotated[str | None, Header()] = None) -> dict:
    expected = parse_if_match(if_match)
    new = body.model_dump(exclude={"version", "message"})
    try:
        new["walls"] = map_repo.normalize_walls(new["walls"])
    except ValueError as exc:
        raise ApiError(422, str(exc), problems=[{"kind": "invalid", "message": str(exc)}]) from None

    def replace(draft: dict) -> None:
        draft.clear()
        draft.update(new)

    # Like the per-table routes, only a problem the active map does not already have refuses the save:
    # re-saving a map with a known warning (the dashboard saves the whole map) must not be blocked by it.
    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message=body.message or "import", if_match=expected,
                          edit=replace)
    set_etag(response, saved["version"])
    return saved


@router.get("/versions", response_model=list[MapVersion])
def list_versions(db: DbDep, _: Reader) -> list[dict]:
    with db.read() as conn:
        return map_repo.list_versions(conn)


@router.get("/versions/{version}", response_model=MapPublic)
def get_version(version: MapVersionPath, db: DbDep, response: Response, _: Reader) -> dict:
    m = _load(db, version)
    set_etag(response, m["version"])
    return m


@router.post("/versions/{version}/activate", response_model=MapPublic,
             summary="Roll back or forward: a new version copying `version` becomes active",
             description="Problems `version` already had when it was stored, or the active map has, do not "
                         "block it. Activating a version identical to the active map changes nothing (no new "
                         "version, the same ETag).")
def activate(version: MapVersionPath, db: DbDep, bus: BusDep, fleet: FleetDep, who: Editor, response: Response,
             if_match: Annotated[str | None, Header()] = None) -> dict:
    old = _load(db, version)

    def copy_old(draft: dict) -> None:
        draft.clear()
        draft.update(map_repo.edited(old))

    # A stored version's own problems were accepted when it was stored: they do not block its return.
    saved, _ = apply_edit(db, fleet, bus, author=who["name"], message=f"activate version {version}",
                          if_match=parse_if_match(if_match), edit=copy_old, also_accepted=(old,))
    set_etag(response, saved["version"])
    return saved


@router.get("/diff", summary="What changed between two versions")
def diff(db: DbDep, _: Reader, from_: Annotated[int, Query(alias="from", ge=1, le=SQLITE_INT_MAX)],
         to: Annotated[int, Query(ge=1, le=SQLITE_INT_MAX)]) -> dict:
    return map_repo.diff(_load(db, from_), _load(db, to))


@router.post("/validate", response_model=ValidationResult, summary="Check a map without storing anything",
             description="The checks `PUT /api/map` makes, field types and ranges included: `ok` here means the "
                         "same body would be stored.")
def validate(_: Reader, body: Annotated[Any, Body()]) -> dict:
    try:
        new = MapImport.model_validate(body).model_dump(exclude={"version", "message"})
    except ValidationError as exc:
        # What PUT would answer 422 for, one problem per field, then the geometry of what there is.
        problems = [_schema_problem(e, body) for e in exc.errors()[:50]]
        geometry = validate_map(body)
        return {"ok": False, "problems": problems + [p for p in geometry if p["kind"] != "invalid"]}
    problems = validate_map(new)
    return {"ok": not problems, "problems": problems}


def _schema_problem(error: dict, body: Any) -> dict:
    """One schema error as a problem. An error inside a table or a tag names it by its number or
    uid (what the staff see on the map), not only by its place in the list ("tables.3.radius")."""
    loc = tuple(error.get("loc", ()))
    where = ".".join(str(part) for part in loc) or "map"
    msg = error.get("msg", "invalid")
    problem = {"kind": "invalid", "message": f"{where}: {msg}"}
    if len(loc) >= 2 and loc[0] in ("tables", "tags") and isinstance(loc[1], int) and isinstance(body, dict):
        items = body.get(loc[0])
        item = items[loc[1]] if isinstance(items, list) and 0 <= loc[1] < len(items) else None
        key, ident = ("table", "number") if loc[0] == "tables" else ("tag", "uid")
        value = item.get(ident) if isinstance(item, dict) else None
        # Only an identity a person could recognise: a whole table number, a short uid string.
        if (key == "table" and isinstance(value, int) and not isinstance(value, bool)) or \
                (key == "tag" and isinstance(value, str) and 0 < len(value) <= 32):
            field = ".".join(str(part) for part in loc[2:]) or ident
            problem = {"kind": "invalid", key: value, "message": f"{field}: {msg} (at {where})"}
    return problem
