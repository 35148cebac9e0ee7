"""/openapi.json describes what the service sends: its error bodies (not FastAPI's list-shaped 422),
the codes each operation answers, and its credentials; and a body that is not JSON is one mistake
with one code and one message."""
from __future__ import annotations

import json

import pytest


def _spec(svc) -> dict:
    return svc.client.get("/openapi.json").json()


def _schema_of(spec, op, code) -> dict:
    ref = op["responses"][str(code)]["content"]["application/json"]["schema"]["$ref"]
    return spec["components"]["schemas"][ref.rsplit("/", 1)[1]]


def test_error_bodies_are_documented_as_sent(svc):
    spec = _spec(svc)
    assert "HTTPValidationError" not in json.dumps(spec)
    invalid = _schema_of(spec, spec["paths"]["/api/tables"]["post"], 422)
    assert invalid["properties"]["detail"]["type"] == "string"
    assert {"errors", "problems"} <= set(invalid["properties"])
    patch = spec["paths"]["/api/tables/{number}"]["patch"]
    assert {"200", "400", "401", "403", "404", "409", "413", "422"} <= set(patch["responses"])
    assert {"your_version", "current_version", "yours", "current"} <= set(_schema_of(spec, patch, 409)["properties"])
    assert "503" in spec["paths"]["/api/robots/{robot_id}/pose"]["get"]["responses"]
    assert "429" in spec["paths"]["/api/auth/login"]["post"]["responses"]
    assert "403" not in spec["paths"]["/api/tables"]["get"]["responses"]     # a read needs no role


def test_the_bearer_token_and_the_session_cookie_are_declared(svc):
    spec = _spec(svc)
    schemes = spec["components"]["securitySchemes"]
    kinds = {(s["type"], s.get("scheme"), s.get("in"), s.get("name")) for s in schemes.values()}
    assert ("http", "bearer", None, None) in kinds and ("apiKey", None, "cookie", "tableside_session") in kinds
    security = spec["paths"]["/api/map"]["put"]["security"]
    assert {name for alt in security for name in alt} == set(schemes)
    # and the cookie still works as before
    c = svc.client
    login = c.post("/api/auth/login", json={"name": "editor1", "token": svc.tokens["editor"]})
    assert login.status_code == 200
    assert c.patch("/api/tables/1", json={"x": 1.55}).status_code == 200
    c.post("/api/auth/logout")


def test_real_errors_fit_their_documented_schema_and_code(svc):
    spec = _spec(svc)
    c, h = svc.client, svc.auth("editor")
    v = svc.version()
    c.patch("/api/tables/2", json={"x": 3.95}, headers=h)
    answers = [
        ("post", "/api/tables", c.post("/api/tables", json={"number": 0}, headers=h)),
        ("post", "/api/tables", c.post("/api/tables", json={"number": 1, "x": 1, "y": 1, "radius": 0.4,
                                                            "sign_height": 1, "sign_yaw": 0}, headers=h)),
        ("patch", "/api/tables/{number}", c.patch("/api/tables/1", json={"x": 1.4},
                                                  headers={**h, "If-Match": f'"{v}"'})),
        ("patch", "/api/tables/{number}", c.patch("/api/tables/1", json={"x": 1.4}, headers={**h, "If-Match": "x"})),
        ("patch", "/api/tables/{number}", c.patch("/api/tables/1", json={"x": 1.4})),
        ("patch", "/api/tables/{number}", c.patch("/api/tables/1", json={"x": 1.4}, headers=svc.auth("viewer"))),
        ("patch", "/api/tables/{number}", c.patch("/api/tables/77", json={"x": 1.4}, headers=h)),
        ("get", "/api/robots/{robot_id}/pose", c.get("/api/robots/r1/pose")),
    ]
    seen = set()
    for method, path, r in answers:
        op = spec["paths"][path][method]
        assert str(r.status_code) in op["responses"], (method, path, r.status_code)
        documented = _schema_of(spec, op, r.status_code)["properties"]
        assert set(r.json()) <= set(documented) and isinstance(r.json()["detail"], str), (r.status_code, r.text)
        seen.add(r.status_code)
    assert seen == {400, 401, 403, 404, 409, 422, 503}


@pytest.mark.parametrize("body,words", [
    (b'{"number": 50, ', "not valid JSON: Expecting property name enclosed in double quotes at character 15"),
    (b'{"walls": ' + b"[" * 100000 + b"]" * 100000 + b"}", "not valid JSON: it is nested too deeply"),
])
def test_a_body_that_is_not_json_is_one_422_in_words(svc, body, words):
    before = svc.snapshot()
    r = svc.client.post("/api/tables", content=body, headers={**svc.auth("editor"), "content-type": "application/json"})
    assert r.status_code == 422 and r.headers["content-type"] == "application/json"
    assert words in r.json()["detail"], r.text
    assert svc.snapshot() == before
