"""Typed dependencies: the store, the bus, the fleet of pipelines, who is asking, and errors.

Tests swap any of these with `app.dependency_overrides[get_fleet] = ...`.
"""
from __future__ import annotations

import math
from typing import Annotated, Any, Callable

from fastapi import Depends, Path, Query, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer

from backend.bus import Bus
from backend.settings import Settings
from backend.store import users as user_repo
from backend.store.db import Database

SESSION_COOKIE = "tableside_session"

# SQLite integers are signed 64-bit: a larger id in a path or query would overflow in sqlite3 (a 500),
# so every integer that reaches SQL is bounded here and answered 422 beyond.
SQLITE_INT_MAX = 2 ** 63 - 1
MapVersionPath = Annotated[int, Path(ge=1, le=SQLITE_INT_MAX, description="a map version (1, 2, ...)")]
TableNumberPath = Annotated[int, Path(ge=1, le=999, description="a table number (1..999)")]


class ApiError(Exception):
    """An error answered as `{"detail": message, **extra}` (a person can act on the message)."""

    def __init__(self, status: int, detail: str, headers: dict | None = None, **extra: Any):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.extra = extra
        self.headers = headers


def api_error_response(exc: ApiError) -> JSONResponse:
    return JSONResponse({"detail": exc.detail, **jsonable(exc.extra)}, status_code=exc.status, headers=exc.headers)


def jsonable(obj: Any) -> Any:
    """numpy arrays, dataclasses and non-finite floats into JSON (NaN/inf become null)."""
    import dataclasses

    import numpy as np

    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)


async def get_runtime(request: Request):
    return request.app.state.runtime


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_db(request: Request) -> Database:
    return request.app.state.runtime.db


async def get_bus(request: Request) -> Bus:
    return request.app.state.runtime.bus


async def get_fleet(request: Request):
    """The running pipelines: an object with `.pipelines: dict[name, RobotPipeline]`, or None."""
    return request.app.state.runtime.fleet


DbDep = Annotated[Database, Depends(get_db)]
BusDep = Annotated[Bus, Depends(get_bus)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
FleetDep = Annotated[Any, Depends(get_fleet)]


def _principal_from(db: Database, authorization: str | None, session: str | None) -> dict | None:
    if authorization:
        scheme, _, token = authorization.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise ApiError(401, "the Authorization header must be 'Bearer <token>'")
        with db.read() as conn:
            user = user_repo.user_for_token(conn, token.strip())
        if user is None:
            raise ApiError(401, "that token is not valid; ask an admin for a new one (tableside user add)")
        return user
    if session:
        with db.read() as conn:
            return user_repo.user_for_session(conn, session)
    return None


# Declared for OpenAPI (the "Authorize" button of /docs: a Bearer token, or the session cookie); neither
# refuses anything by itself (auto_error=False): _principal_from checks what was sent.
bearer_scheme = HTTPBearer(auto_error=False, description="a user's token (`tableside user add ... --json`)")
cookie_scheme = APIKeyCookie(name=SESSION_COOKIE, auto_error=False,
                             description="the dashboard's session, set by POST /api/auth/login")


async def get_principal(request: Request, db: DbDep,
                        _bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)] = None,
                        _cookie: Annotated[str | None, Depends(cookie_scheme)] = None) -> dict | None:
    # Cheap deps are async (no thread hop per request); only a credential check touches the store.
    authorization, session = request.headers.get("authorization"), request.cookies.get(SESSION_COOKIE)
    if not authorization and not session:
        return None
    return await run_in_threadpool(_principal_from, db, authorization, session)


get_principal.reads_credential = True      # read by backend/api/openapi_doc.py (401 documented)
PrincipalDep = Annotated[dict | None, Depends(get_principal)]


def require_role(role: str) -> Callable:
    need = user_repo.ROLE_RANK[role]

    async def dependency(principal: PrincipalDep) -> dict:
        if principal is None:
            raise ApiError(401, f"log in or send 'Authorization: Bearer <token>' of a user with role {role} or higher")
        if user_repo.ROLE_RANK[principal["role"]] < need:
            raise ApiError(403, f"{principal['name']} is a {principal['role']}; this needs {role} or higher")
        return principal

    dependency.required_role = role        # read by backend/api/openapi_doc.py (401/403 documented)
    return dependency


async def read_access(principal: PrincipalDep, settings: SettingsDep) -> dict | None:
    if settings.require_login_for_reads and principal is None:
        raise ApiError(401, "this service requires a login for reads; log in or send a Bearer token")
    return principal


Editor = Annotated[dict, Depends(require_role("editor"))]
Admin = Annotated[dict, Depends(require_role("admin"))]
Reader = Annotated[dict | None, Depends(read_access)]


def websocket_allowed(ws: WebSocket) -> bool:
    settings: Settings = ws.app.state.settings
    if not settings.require_login_for_reads:
        return True
    try:
        who = _principal_from(ws.app.state.runtime.db, ws.headers.get("authorization"), ws.cookies.get(SESSION_COOKIE))
    except ApiError:
        return False
    return who is not None


