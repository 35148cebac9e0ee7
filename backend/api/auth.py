"""Login (a session cookie for the dashboard), logout, who am I; users (admin)."""
from __future__ import annotations

import logging

from fastapi import APIRouter, Request, Response

from backend.api.deps import SESSION_COOKIE, Admin, ApiError, DbDep, PrincipalDep, SettingsDep
from backend.api.schemas import Login, Me, Session, UserCreate, UserCreated, UserPublic
from backend.store import users as user_repo

log = logging.getLogger(__name__)
router = APIRouter(tags=["auth"])


@router.post("/auth/login", response_model=Me,
             responses={429: {"description": "too many failed logins; see Retry-After"}})
def login(body: Login, request: Request, db: DbDep, settings: SettingsDep, response: Response) -> dict:
    throttle = request.app.state.login_throttle
    address = request.client.host if request.client else "unknown"
    keys = (f"address:{address}", f"name:{body.name}")
    wait = throttle.retry_after(keys)
    if wait:   # checked before the token, so a guesser learns nothing while throttled
        log.warning("throttled a login for %r from %s", body.name, address)
        raise ApiError(429, f"too many failed logins for this name or from this address; wait {wait} s and try "
                            f"again with the right token (if you lost yours, ask a manager for a new one)",
                       headers={"Retry-After": str(wait)}, retry_after_s=wait)
    with db.read() as conn:
        user = user_repo.user_for_token(conn, body.token, name=body.name)
    if user is None:
        throttle.failed(keys)
        log.info("refused a login for %r", body.name)   # never the token
        raise ApiError(401, "that name and token do not match a user")
    with db.write() as conn:
        sid = user_repo.create_session(conn, user["name"], settings.session_ttl_s)
    response.set_cookie(SESSION_COOKIE, sid, max_age=int(settings.session_ttl_s), httponly=True, samesite="strict",
                        secure=settings.cookie_secure, path="/")
    return user


@router.post("/auth/logout", status_code=204)
def logout(request: Request, db: DbDep) -> Response:
    sid = request.cookies.get(SESSION_COOKIE)
    if sid:
        with db.write() as conn:
            user_repo.end_session(conn, sid)
    response = Response(status_code=204)
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return response


@router.get("/auth/me", response_model=Me)
def me(principal: PrincipalDep) -> dict:
    if principal is None:
        raise ApiError(401, "not logged in")
    return principal


@router.get("/auth/session", response_model=Session,
            summary="Who is logged in, if anyone: 200 either way (the dashboard asks on every load)")
def session(principal: PrincipalDep) -> dict:
    # /auth/me's 401 is right for a script, but a browser logs every 4xx as a console error, and
    # an anonymous visitor of the dashboard is not an error.
    return {"user": principal}


@router.get("/users", response_model=list[UserPublic], tags=["users"])
def list_users(db: DbDep, _: Admin) -> list[dict]:
    with db.read() as conn:
        return user_repo.list_users(conn)


@router.post("/users", response_model=UserCreated, status_code=201, tags=["users"],
             summary="Create a user; the token is in this answer only and is stored as a hash")
def create_user(body: UserCreate, db: DbDep, who: Admin) -> dict:
    try:
        with db.write() as conn:
            token = user_repo.add_user(conn, body.name, body.role)
    except user_repo.UserError as exc:
        raise ApiError(409 if "exists" in str(exc) else 422, str(exc)) from None
    log.info("%s created user %s (%s)", who["name"], body.name, body.role)
    return {"name": body.name, "role": body.role, "token": token}


@router.delete("/users/{name}", status_code=204, tags=["users"])
def delete_user(name: str, db: DbDep, who: Admin) -> Response:
    with db.write() as conn:
        row = conn.execute("SELECT role FROM users WHERE name = ?", (name,)).fetchone()
        if row is None:
            raise ApiError(404, f"there is no user {name!r}")
        if row["role"] == "admin" and user_repo.count_admins(conn) == 1:
            raise ApiError(409, f"{name} is the last admin; create another admin first")
        user_repo.delete_user(conn, name)
    return Response(status_code=204)
