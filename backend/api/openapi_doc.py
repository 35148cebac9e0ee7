"""/openapi.json as the service answers: the error bodies it sends (not FastAPI's list-shaped 422),
the status codes each operation can answer, and the credentials it takes (a Bearer token, or the
dashboard's session cookie).

The codes are read off each route: the role it needs (403), whether it reads a credential (401),
If-Match (400 malformed, 409 stale, with both versions), a JSON body (413 too large, 422), path
parameters (404), and the few routes that answer 503 or 429.
"""
from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute

from backend.api.schemas import ConflictBody, ErrorBody, InvalidBody

DESCRIPTIONS = {
    400: "A malformed If-Match header",
    401: "No credential, or a bad one (send `Authorization: Bearer <token>` or log in for the session cookie)",
    403: "The user's role is not enough for this operation",
    404: "Not found (the message names what)",
    409: "Conflict: a stale If-Match (both versions in the answer), or a user that exists / the last admin",
    413: "The body is larger than `max_body_bytes` (8 MiB)",
    422: "An invalid request: a body that is not JSON, a field that does not fit (`errors`, one per field), "
         "or a map it would leave invalid (`problems`)",
    429: "Too many failed logins: wait the `Retry-After` seconds",
    500: "An unexpected error (logged on the server)",
    503: "No pipeline runs that robot, it is not localized yet, or the part that answers is not running",
}
MODELS = {409: ConflictBody, 422: InvalidBody}
# Routes that answer 503 (a robot not localized or without a pipeline, the 3D scene, the sign renderer).
UNAVAILABLE = ("/api/robots/{robot_id}/pose", "/api/robots/{robot_id}/diagnostics", "/api/robots/{robot_id}/devices",
               "/api/robots/{robot_id}/set-pose", "/api/robots/{robot_id}/camera.jpg",
               "/api/robots/{robot_id}/depth.png", "/api/viz", "/api/signs/")
# Routes whose answer depends on the active map existing (404 before the first import).
MAP_ROUTES = ("/api/map", "/api/tables", "/api/tags", "/api/pantry", "/api/signs")
EXTRA = {("POST", "/api/auth/login"): {401, 429}, ("POST", "/api/users"): {409},
         ("DELETE", "/api/users/{name}"): {409}, ("GET", "/api/auth/me"): {401}}


def _walk(dependant, calls: list, headers: set, queries: list) -> None:
    for d in dependant.dependencies:
        calls.append(d.call)
        _walk(d, calls, headers, queries)
    headers.update(p.alias.lower() for p in dependant.header_params)
    queries.extend(dependant.query_params)


def _api_routes() -> list[tuple[str, APIRoute]]:
    """Every API route with its full path (the routers of backend.api under /api)."""
    from backend import api

    return [(f"/api{r.path}", r) for m in api.MODULES for r in m.router.routes if isinstance(r, APIRoute)]


def _codes(route: APIRoute, method: str, path: str) -> set[int]:
    calls, header_names, queries = [], set(), []
    _walk(route.dependant, calls, header_names, queries)
    codes = {500}
    if any(getattr(c, "reads_credential", False) for c in calls):
        codes.add(401)
    if any(getattr(c, "required_role", None) for c in calls):
        codes |= {401, 403}
    if "if-match" in header_names:
        codes |= {400, 409}
    if route.body_field is not None:
        codes |= {413, 422}
    if route.dependant.path_params or (path.startswith(MAP_ROUTES) and path != "/api/map/validate"
                                       and not (method == "PUT" and path == "/api/map")):
        codes.add(404)
    if queries or route.dependant.path_params or header_names:
        codes.add(422)
    if path.startswith(UNAVAILABLE):
        codes.add(503)
    return codes | EXTRA.get((method, path), set())


def install(app: FastAPI) -> None:
    """Replace `app.openapi` by one that documents the errors the service sends."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        spec = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = spec.setdefault("components", {}).setdefault("schemas", {})
        for model in (ErrorBody, InvalidBody, ConflictBody):
            defs = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in defs.pop("$defs", {}).items():
                schemas.setdefault(name, sub)
            schemas[model.__name__] = defs
        for path, route in _api_routes():
            if not route.include_in_schema:
                continue
            for method in route.methods:
                op = spec["paths"].get(path, {}).get(method.lower())
                if op is None:
                    continue
                responses = op.setdefault("responses", {})
                for code in sorted(_codes(route, method, path)):
                    model = MODELS.get(code, ErrorBody)
                    responses[str(code)] = {
                        "description": DESCRIPTIONS[code],
                        "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}
                if "429" in responses:
                    responses["429"]["headers"] = {"Retry-After": {"description": "seconds to wait",
                                                                   "schema": {"type": "integer"}}}
        # FastAPI's own 422 shapes are never sent.
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        app.openapi_schema = spec
        return spec

    app.openapi = openapi
