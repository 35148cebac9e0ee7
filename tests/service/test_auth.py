"""Login sessions, bearer tokens, users, reads behind a login, CORS closed, the CLI."""
from __future__ import annotations

import json
import logging
import sqlite3
import subprocess
import sys

from backend.store import users as user_repo


def test_login_sets_httponly_strict_cookie_and_me_works(svc):
    c = svc.client
    assert c.get("/api/auth/me").status_code == 401
    r = c.post("/api/auth/login", json={"name": "editor1", "token": svc.tokens["editor"]})
    assert r.status_code == 200 and r.json() == {"name": "editor1", "role": "editor"}
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    assert c.get("/api/auth/me").json()["name"] == "editor1"
    # the session can write
    assert c.patch("/api/tables/1", json={"sign_height": 1.25}).status_code == 200
    assert c.post("/api/auth/logout").status_code == 204
    c.cookies.clear()
    assert c.get("/api/auth/me").status_code == 401


def test_the_session_endpoint_answers_200_for_anyone_and_still_refuses_a_bad_token(svc):
    c = svc.client
    r = c.get("/api/auth/session")
    assert r.status_code == 200 and r.json() == {"user": None}
    c.post("/api/auth/login", json={"name": "editor1", "token": svc.tokens["editor"]})
    assert c.get("/api/auth/session").json() == {"user": {"name": "editor1", "role": "editor"}}
    c.post("/api/auth/logout")
    c.cookies.clear()
    assert c.get("/api/auth/session").json() == {"user": None}
    # A credential that is wrong is the caller's mistake, said as such, not an anonymous visit.
    assert c.get("/api/auth/session", headers={"Authorization": "Bearer nope"}).status_code == 401


def test_session_ends_on_logout_even_if_the_cookie_is_replayed(svc):
    c = svc.client
    c.post("/api/auth/login", json={"name": "admin1", "token": svc.tokens["admin"]})
    sid = c.cookies.get("tableside_session")
    c.post("/api/auth/logout")
    c.cookies.set("tableside_session", sid)
    assert c.get("/api/auth/me").status_code == 401


def test_wrong_token_or_name_is_refused_and_not_logged(svc, caplog):
    with caplog.at_level(logging.DEBUG):
        r = svc.client.post("/api/auth/login", json={"name": "editor1", "token": svc.tokens["admin"]})
        assert r.status_code == 401
        r = svc.client.post("/api/auth/login", json={"name": "editor1", "token": "guess"})
        assert r.status_code == 401
        r = svc.client.get("/api/auth/me", headers={"Authorization": "Bearer nope"})
        assert r.status_code == 401 and "token" in r.json()["detail"]
        assert svc.client.get("/api/auth/me", headers={"Authorization": "Basic abc"}).status_code == 401
    for token in svc.tokens.values():
        assert token not in caplog.text


def test_admin_manages_users(svc):
    c, h = svc.client, svc.auth("admin")
    r = c.post("/api/users", json={"name": "newbie", "role": "viewer"}, headers=h)
    assert r.status_code == 201
    token = r.json()["token"]
    assert c.get("/api/auth/me", headers={"Authorization": f"Bearer {token}"}).json()["role"] == "viewer"
    assert "newbie" in {u["name"] for u in c.get("/api/users", headers=h).json()}
    assert all("token" not in u for u in c.get("/api/users", headers=h).json())
    assert c.post("/api/users", json={"name": "newbie", "role": "viewer"}, headers=h).status_code == 409
    assert c.post("/api/users", json={"name": "bad name!", "role": "viewer"}, headers=h).status_code == 422
    assert c.delete("/api/users/newbie", headers=h).status_code == 204
    assert c.get("/api/auth/me", headers={"Authorization": f"Bearer {token}"}).status_code == 401
    r = c.delete("/api/users/admin1", headers=h)
    assert r.status_code == 409 and "last admin" in r.json()["detail"]
    assert c.get("/api/users", headers=svc.auth("editor")).status_code == 403


def test_reads_can_require_a_login(service_factory):
    svc = service_factory(require_login_for_reads=True)
    c = svc.client
    assert c.get("/api/map").status_code == 401
    assert c.get("/api/robots").status_code == 401
    assert c.get("/api/map", headers=svc.auth("viewer")).status_code == 200
    import pytest
    from starlette.websockets import WebSocketDisconnect
    with pytest.raises(WebSocketDisconnect):
        with c.websocket_connect("/api/ws") as ws:
            ws.receive_json()
    c.post("/api/auth/login", json={"name": "viewer1", "token": svc.tokens["viewer"]})
    with c.websocket_connect("/api/ws") as ws:
        from service_support import make_pose
        svc.bus.publish_pose(make_pose())
        assert ws.receive_json()["type"] == "pose"


def test_cors_closed_by_default_open_only_to_configured_origins(service_factory):
    closed = service_factory()
    r = closed.client.options("/api/map", headers={"Origin": "https://evil.example",
                                                   "Access-Control-Request-Method": "PUT"})
    assert "access-control-allow-origin" not in r.headers
    opened = service_factory(cors_origins=["https://ops.example"])
    r = opened.client.options("/api/map", headers={"Origin": "https://ops.example",
                                                   "Access-Control-Request-Method": "PUT"})
    assert r.headers["access-control-allow-origin"] == "https://ops.example"
    r = opened.client.options("/api/map", headers={"Origin": "https://evil.example",
                                                   "Access-Control-Request-Method": "PUT"})
    assert r.headers.get("access-control-allow-origin") != "https://evil.example"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "backend.cli", *args], capture_output=True, text=True, timeout=60)


def test_cli_user_add_prints_token_once_and_stores_a_hash(tmp_path):
    db = tmp_path / "cli.db"
    assert _cli("migrate", "--db", str(db), "--json").returncode == 0
    r = _cli("user", "add", "boss", "--role", "admin", "--db", str(db), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"name", "role", "token"} and out["role"] == "admin" and len(out["token"]) >= 40
    conn = sqlite3.connect(db)
    stored = conn.execute("SELECT token_hash FROM users WHERE name='boss'").fetchone()[0]
    assert stored == user_repo.hash_secret(out["token"]) and out["token"] not in stored
    conn.close()
    r = _cli("user", "add", "boss", "--role", "admin", "--db", str(db), "--json")
    assert r.returncode != 0 and "already exists" in r.stderr and r.stdout == ""
    r = _cli("user", "add", "x", "--role", "king", "--db", str(db))
    assert r.returncode != 0 and "invalid choice" in r.stderr
    listed = json.loads(_cli("user", "list", "--db", str(db), "--json").stdout)
    assert listed[0]["name"] == "boss" and "token" not in listed[0]


def test_cli_refuses_to_remove_the_last_admin_as_the_api_does(tmp_path):
    db = tmp_path / "cli.db"
    assert _cli("user", "add", "boss", "--role", "admin", "--db", str(db)).returncode == 0
    assert _cli("user", "add", "waiter", "--role", "viewer", "--db", str(db)).returncode == 0
    r = _cli("user", "remove", "boss", "--db", str(db))
    assert r.returncode != 0 and "last admin" in r.stderr
    assert _cli("user", "remove", "waiter", "--db", str(db)).returncode == 0     # others go as before
    assert _cli("user", "add", "boss2", "--role", "admin", "--db", str(db)).returncode == 0
    assert _cli("user", "remove", "boss", "--db", str(db)).returncode == 0       # no longer the last
    assert [u["name"] for u in json.loads(_cli("user", "list", "--db", str(db), "--json").stdout)] == ["boss2"]


def test_cli_backup_and_restore(tmp_path):
    db = tmp_path / "live.db"
    _cli("user", "add", "boss", "--role", "admin", "--db", str(db), "--json")
    assert _cli("backup", "--db", str(db), "--out", str(tmp_path / "b.db")).returncode == 0
    assert _cli("user", "remove", "boss", "--force", "--db", str(db)).returncode == 0
    assert json.loads(_cli("user", "list", "--db", str(db), "--json").stdout) == []
    r = _cli("restore", str(tmp_path / "b.db"), "--db", str(db), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(_cli("user", "list", "--db", str(db), "--json").stdout)[0]["name"] == "boss"
    (tmp_path / "junk.db").write_bytes(b"not a database at all" * 100)
    r = _cli("restore", str(tmp_path / "junk.db"), "--db", str(db))
    assert r.returncode != 0 and "not" in r.stderr
    assert json.loads(_cli("user", "list", "--db", str(db), "--json").stdout)[0]["name"] == "boss"


def test_cli_migrate_refuses_a_file_that_is_not_sqlite(tmp_path):
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"\x00garbage" * 1000)
    r = _cli("migrate", "--db", str(bad))
    assert r.returncode != 0 and "bad.db" in r.stderr and "Traceback" not in r.stderr
