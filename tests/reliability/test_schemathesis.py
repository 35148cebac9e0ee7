"""Schemathesis against the service's own OpenAPI schema, over real HTTP (uvicorn on loopback).

Every operation is fuzzed with valid and invalid requests, anonymously, as a viewer (writes) and as
an admin; bounded so CI stays within minutes: 8 examples per operation and role, 20 under CI
(TABLESIDE_FUZZ_EXAMPLES overrides). Properties:
no 5xx; every error is JSON with a `detail` message; a write (POST/PUT/PATCH/DELETE other than
logging in/out and validating) never succeeds without a token or with the viewer role, and then
the stored data is unchanged to the byte.
"""
from __future__ import annotations

import os
import time

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode

from reliability_helpers import ThreadedServer, dump, seed_users

EXAMPLES = int(os.environ.get("TABLESIDE_FUZZ_EXAMPLES", "20" if os.environ.get("CI") else "8"))
WRITES = {"POST", "PUT", "PATCH", "DELETE"}
OPEN = {("POST", "/api/auth/login"), ("POST", "/api/auth/logout"), ("POST", "/api/map/validate")}
# Images come back as images; everything else the API answers is JSON.
BINARY = ("/api/signs/", "/camera.jpg", "/depth.png")


def _operations() -> list[tuple[str, str]]:
    from backend.app import create_app
    from backend.settings import Settings

    spec = create_app(Settings(sim=False, viz_enabled=False)).openapi()
    return sorted((m.upper(), p) for p, ops in spec["paths"].items() for m in ops)


OPERATIONS = _operations()
# The print sheet is capped (30 signs, an A2 page at 300 dpi: ~35 megapixels), but one request that fits the
# cap still renders and encodes for seconds here. It is fuzzed like the rest, within a time budget: the
# examples drawn once the budget is spent are not sent (and say so), the first ones always are.
TIME_BUDGET_S = {("GET", "/api/signs/sheet.png"): float(os.environ.get("TABLESIDE_FUZZ_SHEET_BUDGET_S", "20"))}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    from backend.app import create_app
    from backend.settings import Settings

    db = tmp_path_factory.mktemp("fuzz") / "fuzz.db"
    tokens = seed_users(db)
    app = create_app(Settings(db_path=db, sim=False, viz_enabled=False, seed_demo=True))
    with ThreadedServer(app) as server:
        schema = schemathesis.openapi.from_url(server.base + "/openapi.json")
        yield server, schema, tokens, db


def header(response, name: str) -> str:
    """schemathesis' Response keeps each header as a list of values."""
    for key, values in response.headers.items():
        if key.lower() == name:
            return values[0] if isinstance(values, list) else values
    return ""


def check_response(case, response, who: str | None, db, before) -> None:
    label = f"{case.method} {case.formatted_path} as {who or 'anonymous'}"
    # 503 is the service's documented "no pipeline running for that robot / scene not running"; any other
    # 5xx is a crash. Both must carry a JSON message (checked below).
    assert response.status_code < 500 or response.status_code == 503, \
        f"{label}: {response.status_code} {response.text[:300]}"
    is_binary = any(part in case.path for part in BINARY) and response.status_code == 200
    if not is_binary and response.status_code != 204:
        assert header(response, "content-type").startswith("application/json"), label
        body = response.json()
        if response.status_code >= 400:
            assert isinstance(body, dict) and isinstance(body.get("detail"), str) and body["detail"], \
                f"{label}: error without a message: {response.text[:300]}"
    if case.method in WRITES and (case.method, case.path) not in OPEN and who in (None, "viewer"):
        assert not 200 <= response.status_code < 300, f"{label} succeeded: {response.text[:300]}"
        assert dump(db) == before, f"{label} changed stored data"


# Reads are open by default, so a viewer reads what anyone reads: the viewer is fuzzed on writes only.
CASES = [(m, p, who) for m, p in OPERATIONS for who in ((None, "viewer", "admin") if m in WRITES else (None, "admin"))]


@pytest.mark.slow
@pytest.mark.parametrize("method,path,who", CASES)
def test_fuzz_operation(service, method, path, who):
    server, schema, tokens, db = service
    operation = schema[path][method]
    headers = {"Authorization": f"Bearer {tokens[who]}"} if who else {}
    cases = st.one_of(operation.as_strategy(GenerationMode.POSITIVE), operation.as_strategy(GenerationMode.NEGATIVE))
    guarded = method in WRITES and (method, path) not in OPEN and who != "admin"

    budget = TIME_BUDGET_S.get((method, path))
    began, sent = time.monotonic(), []

    @settings(max_examples=EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=cases)
    def run(case):
        if budget is not None and sent and time.monotonic() - began > budget:
            return
        if who is not None:
            case.headers = {**(case.headers or {}), **headers}
        before = dump(db) if guarded else None
        response = case.call(base_url=server.base, timeout=60)
        sent.append(response.status_code)
        check_response(case, response, who, db, before)

    run()
    assert sent, f"{method} {path}: no request was sent"
    if budget is not None and len(sent) < EXAMPLES:
        print(f"{method} {path} as {who or 'anonymous'}: {len(sent)} of up to {EXAMPLES} examples sent within "
              f"the {budget:g} s budget; statuses {sorted(set(sent))}")


def test_every_operation_is_fuzzed():
    # The parametrization comes from the live schema; make sure it is the real API.
    assert len(OPERATIONS) >= 30
    assert ("PUT", "/api/map") in OPERATIONS and ("DELETE", "/api/tags/{uid}") in OPERATIONS


# Regression: a map version beyond SQLite's 64-bit range raised OverflowError in sqlite3 (a plain-text 500).
@pytest.mark.parametrize("path", ["/api/map/versions/99999999999999999999",
                                  "/api/map/diff?from=1&to=99999999999999999999",
                                  "/api/map/diff?from=99999999999999999999&to=1",
                                  "/api/tables/99999999999999999999",
                                  "/api/robots/r1/poses?since=inf"])
def test_huge_map_version_is_a_json_client_error(live_service, path):
    from fastapi.testclient import TestClient

    with TestClient(live_service.app, raise_server_exceptions=False) as client:
        r = client.get(path)
    assert 400 <= r.status_code < 500 and r.json()["detail"]


def test_huge_if_match_is_a_json_client_error_and_changes_nothing(live_service):
    from fastapi.testclient import TestClient

    with TestClient(live_service.app, raise_server_exceptions=False) as client:
        before = client.get("/api/map").json()
        r = client.patch("/api/tables/1", json={"x": 1.5}, headers={**live_service.auth("editor"),
                                                                   "If-Match": '"99999999999999999999"'})
        assert 400 <= r.status_code < 500 and r.json()["detail"]
        assert client.get("/api/map").json() == before
