"""Security of the service, from its own OpenAPI schema and its SQLite file.

- every write route (POST/PUT/PATCH/DELETE except logging in/out) is refused without a token
  (401) and with a too-low role (403), with a JSON message, and the stored data is unchanged to
  the byte; the right role gets past authorization (proving the refusals were about roles);
- tokens and session ids are stored only hashed (the raw database and WAL files are searched);
- no token or session id appears in the logs of a login and of authenticated requests;
- login is rate-limited; CORS is closed unless origins are configured; reads can be closed;
- the viser scene listens on loopback unless a host is configured.
"""
from __future__ import annotations

import hashlib
import logging
import socket
import time

import pytest
from fastapi.testclient import TestClient

from reliability_helpers import seed_users

WRITE_METHODS = {"post", "put", "patch", "delete"}
OPEN_WRITES = {("post", "/api/auth/login"), ("post", "/api/auth/logout")}
# POSTs that only compute an answer; open like reads, and checked below to store nothing.
READ_ONLY_POSTS = {("post", "/api/map/validate")}
# The role each write needs. A write route missing here fails the test: decide its role first.
NEEDS = {"/api/users": "admin", "/api/users/{name}": "admin", "/api/robots/{robot_id}": "admin"}
DEFAULT_NEED = "editor"


def _request_for(svc, method: str, template: str) -> tuple[str, dict, object]:
    """A well-formed request for a write route of the demo restaurant (path, headers, json body)."""
    from drivers.sim.demo import demo_robot

    m = svc.client.get("/api/map").json()
    table, tag = m["tables"][0]["number"], m["tags"][0]["uid"]
    params = {"number": table, "uid": tag, "version": 1, "robot_id": "r1", "name": "victim"}
    path = template.format(**params)
    headers = {"If-Match": f'"{m["version"]}"'}
    bodies = {
        ("post", "/api/users"): {"name": "mallory", "role": "admin"},
        ("put", "/api/map"): {k: v for k, v in m.items() if k != "version"},
        ("post", "/api/tables"): {"number": 250, "x": m["tables"][0]["x"] + 0.01, "y": m["tables"][0]["y"],
                                  "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0.0},
        ("patch", "/api/tables/{number}"): {"x": m["tables"][0]["x"] + 0.05},
        ("post", "/api/tags"): {"uid": "DEADBEEF", "x": m["tags"][0]["x"] + 0.3, "y": m["tags"][0]["y"]},
        ("patch", "/api/tags/{uid}"): {"x": m["tags"][0]["x"] + 0.01},
        ("post", "/api/tags/grid"): {"x0": 1.0, "y0": 1.0, "x1": 1.2, "y1": 1.2, "spacing": 0.1},
        ("put", "/api/pantry"): dict(m["pantry"]),
        ("post", "/api/robots/{robot_id}/set-pose"): {"x": 1.0, "y": 1.0, "yaw": 0.0},
        ("put", "/api/robots/{robot_id}"): {"geometry": demo_robot("r1"), "devices": {}},
    }
    return path, headers, bodies.get((method, template))


def write_routes(svc) -> list[tuple[str, str]]:
    spec = svc.client.get("/openapi.json").json()
    routes = [(method, path) for path, ops in spec["paths"].items() for method in ops if method in WRITE_METHODS]
    assert len(routes) >= 12, routes  # the schema really lists the API, not a stub
    return sorted(r for r in routes if r not in OPEN_WRITES | READ_ONLY_POSTS)


def test_every_write_route_is_refused_without_the_right_role_and_changes_nothing(live_service):
    svc = live_service
    made = svc.client.post("/api/users", json={"name": "victim", "role": "viewer"}, headers=svc.auth("admin"))
    assert made.status_code == 201   # the user DELETE /api/users/{name} is tried on
    checked = []
    for method, template in write_routes(svc):
        need = NEEDS.get(template, DEFAULT_NEED)
        too_low = {"editor": ["viewer"], "admin": ["viewer", "editor"]}[need]
        path, headers, body = _request_for(svc, method, template)
        for who in [None, "bogus"] + too_low:
            auth = {"Authorization": "Bearer not-a-real-token"} if who == "bogus" else svc.auth(who)
            before = svc.dump()
            r = svc.client.request(method.upper(), path, json=body, headers={**headers, **auth})
            expected = 403 if who in too_low else 401
            assert r.status_code == expected, (method, path, who, r.status_code, r.text)
            assert r.headers["content-type"].startswith("application/json")
            assert isinstance(r.json().get("detail"), str) and r.json()["detail"], r.text
            assert svc.dump() == before, f"{method.upper()} {path} as {who} changed stored data"
        # The right role gets past authorization: the refusals above were about roles.
        r = svc.client.request(method.upper(), path, json=body, headers={**headers, **svc.auth(need)})
        assert r.status_code not in (401, 403), (method, path, r.status_code, r.text)
        checked.append((method, template, r.status_code))
    assert {t for _, t, _ in checked} >= {"/api/map", "/api/tables", "/api/tags/{uid}", "/api/users/{name}"}


def test_read_only_posts_store_nothing(live_service):
    svc = live_service
    m = svc.client.get("/api/map").json()
    m["tables"].append(dict(m["tables"][0]))           # a duplicate table number: invalid
    before = svc.dump()
    for method, path in READ_ONLY_POSTS:
        r = svc.client.request(method.upper(), path, json=m)
        assert r.status_code == 200 and r.json()["ok"] is False and r.json()["problems"]
    assert svc.dump() == before


def test_logout_without_a_session_changes_nothing(live_service):
    before = live_service.dump()
    r = live_service.client.post("/api/auth/logout")
    assert r.status_code == 204
    assert live_service.dump() == before


def test_reads_can_be_closed_by_setting(tmp_path):
    from backend.app import create_app
    from backend.settings import Settings

    tokens = seed_users(tmp_path / "t.db")
    app = create_app(Settings(db_path=tmp_path / "t.db", sim=False, viz_enabled=False, require_login_for_reads=True))
    with TestClient(app) as client:
        spec = client.get("/openapi.json").json()
        reads = [p for p, ops in spec["paths"].items() if "get" in ops and "{" not in p]
        assert "/api/map" in reads and "/api/tables" in reads
        for path in reads:
            r = client.get(path)
            if path == "/api/health":
                assert r.status_code == 200  # monitoring stays open; it shows no map data
                continue
            if path == "/api/auth/session":
                assert r.json() == {"user": None}  # who is logged in (nobody): the login page needs it
                continue
            assert r.status_code == 401, (path, r.status_code)
        assert client.get("/api/map", headers={"Authorization": f"Bearer {tokens['viewer']}"}).status_code == 200
        with pytest.raises(Exception):
            with client.websocket_connect("/api/ws") as ws:
                ws.receive_json()


def _raw_files(db_path) -> bytes:
    data = b""
    for suffix in ("", "-wal", "-shm"):
        p = db_path.with_name(db_path.name + suffix)
        if p.exists():
            data += p.read_bytes()
    return data


def test_tokens_and_sessions_are_stored_hashed(live_service):
    svc = live_service
    r = svc.client.post("/api/users", json={"name": "newcook", "role": "editor"}, headers=svc.auth("admin"))
    assert r.status_code == 201
    new_token = r.json()["token"]
    login = svc.client.post("/api/auth/login", json={"name": "editor1", "token": svc.tokens["editor"]})
    assert login.status_code == 200
    session = login.cookies.get("tableside_session")
    assert session
    raw = _raw_files(svc.db_path)
    assert len(raw) > 10_000
    for secret in (*svc.tokens.values(), new_token, session):
        assert secret.encode() not in raw, "a secret is stored in plain text"
        assert len(secret) >= 32  # 32 random bytes, URL-safe: a fast hash is enough
    import sqlite3

    conn = sqlite3.connect(svc.db_path)
    hashes = {row[0] for row in conn.execute("SELECT token_hash FROM users")}
    conn.close()
    assert hashlib.sha256(new_token.encode()).hexdigest() in hashes


def test_session_cookie_is_http_only_and_same_site(live_service):
    r = live_service.client.post("/api/auth/login", json={"name": "viewer1", "token": live_service.tokens["viewer"]})
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    assert live_service.client.get("/api/auth/me").json()["name"] == "viewer1"


def test_no_token_or_session_in_the_logs(live_service, caplog):
    svc = live_service
    caplog.set_level(logging.DEBUG)
    wrong = "Wr0ngT0ken-" + "x" * 30
    svc.client.post("/api/auth/login", json={"name": "editor1", "token": wrong})
    r = svc.client.post("/api/auth/login", json={"name": "editor1", "token": svc.tokens["editor"]})
    session = r.cookies.get("tableside_session")
    svc.client.patch("/api/tables/1", json={"x": 1.5}, headers=svc.auth("editor"))
    svc.client.get("/api/map", headers={"Authorization": f"Bearer {wrong}"})
    created = svc.client.post("/api/users", json={"name": "waiter2", "role": "viewer"}, headers=svc.auth("admin"))
    text = "\n".join(f"{rec.getMessage()} {rec.args!r}" for rec in caplog.records)
    assert any("editor1" in rec.getMessage() for rec in caplog.records)  # logins are logged...
    for secret in (*svc.tokens.values(), wrong, session, created.json()["token"]):
        assert secret not in text                                       # ...their secrets are not


# Regression: 50 wrong tokens in a row from one client were all answered 401, never 429.
def test_login_is_rate_limited(live_service):
    codes = [live_service.client.post("/api/auth/login", json={"name": "admin1", "token": f"guess-{i}"}).status_code
             for i in range(50)]
    assert 429 in codes
    first = codes.index(429)
    assert all(c == 429 for c in codes[first:])


def test_cors_is_closed_by_default(live_service):
    evil = {"Origin": "https://evil.example", "Access-Control-Request-Method": "PATCH",
            "Access-Control-Request-Headers": "authorization"}
    pre = live_service.client.options("/api/tables/1", headers=evil)
    assert "access-control-allow-origin" not in pre.headers
    got = live_service.client.get("/api/map", headers={"Origin": "https://evil.example"})
    assert got.status_code == 200 and "access-control-allow-origin" not in got.headers


def test_cors_opens_only_for_configured_origins(tmp_path):
    from backend.app import create_app
    from backend.settings import Settings

    app = create_app(Settings(db_path=tmp_path / "c.db", sim=False, viz_enabled=False,
                              cors_origins=["https://staff.example"]))
    with TestClient(app) as client:
        ok = client.options("/api/tables/1", headers={"Origin": "https://staff.example",
                                                      "Access-Control-Request-Method": "PATCH"})
        assert ok.headers.get("access-control-allow-origin") == "https://staff.example"
        bad = client.get("/api/map", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in bad.headers


def _listening_addresses(port: int) -> set[str]:
    """Local addresses with a LISTEN socket on `port`, from /proc/net/tcp{,6}."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if int(p, 16) == port and state == "0A":
                found.add(addr)
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viser_scene_listens_on_loopback_by_default(tmp_path):
    from backend.app import create_app
    from backend.settings import Settings

    port = _free_port()
    settings = Settings(db_path=tmp_path / "v.db", sim=False, viz_port=port)   # viz enabled, default host
    assert settings.host == "127.0.0.1"
    app = create_app(settings)
    with TestClient(app) as client:
        runtime = app.state.runtime
        if runtime.viz is None:
            pytest.fail(f"the viser scene did not start: {runtime.problems}")
        addrs = _wait_listening(runtime.viz.port)
        assert addrs, "nothing listens on the viser port"
        # 0100007F is 127.0.0.1 in /proc's little-endian hex; never 00000000 (all interfaces).
        assert addrs <= {"0100007F", "00000000000000000000000001000000"}, addrs
        assert client.get("/api/viz").json()["url"].startswith("http://127.0.0.1:")


def _wait_listening(port: int, timeout: float = 5.0) -> set[str]:
    """The addresses something listens on at `port`, once anything does (or empty after `timeout`)."""
    deadline = time.monotonic() + timeout
    addrs: set[str] = set()
    while time.monotonic() < deadline and not addrs:
        addrs = _listening_addresses(port)
        time.sleep(0.05)
    return addrs


def test_viser_stays_on_loopback_when_the_api_serves_the_lan(tmp_path):
    from backend.app import create_app
    from backend.settings import Settings

    port = _free_port()
    settings = Settings(db_path=tmp_path / "lan.db", sim=False, host="0.0.0.0", viz_port=port)
    assert settings.viz_host == "127.0.0.1"
    app = create_app(settings)
    with TestClient(app):
        runtime = app.state.runtime
        if runtime.viz is None:
            pytest.fail(f"the viser scene did not start: {runtime.problems}")
        addrs = _wait_listening(runtime.viz.port)
        assert addrs and addrs <= {"0100007F", "00000000000000000000000001000000"}, addrs


def test_viz_host_is_a_setting_an_env_variable_and_a_serve_flag(tmp_path):
    from backend.settings import Settings

    assert Settings.load(env={"TABLESIDE_VIZ_HOST": "0.0.0.0"}).viz_host == "0.0.0.0"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("service:\n  host: 0.0.0.0\n  viz_host: 127.0.0.2\n")
    assert Settings.load(cfg, env={}).viz_host == "127.0.0.2"
    from backend.cli import build_parser
    args = build_parser().parse_args(["serve", "--host", "0.0.0.0", "--viz-host", "127.0.0.3"])
    assert args.viz_host == "127.0.0.3"
