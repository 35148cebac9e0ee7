"""The real service in a subprocess (temp SQLite file, simulator fleet) and a real headless Chromium.

One service and one browser per test module keep the folder fast on a shared 2-core machine;
each test gets its own browser context (cookies are not shared between tests).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
TABLESIDE = str(BIN / "tableside")
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Service:
    base: str
    viz_port: int
    db: Path
    log: Path
    proc: subprocess.Popen
    tokens: dict = field(default_factory=dict)

    def request(self, method: str, path: str, body=None, token: str | None = None, headers: dict | None = None):
        """A plain HTTP request (not the browser): returns (status, headers, parsed body)."""
        data = None if body is None else json.dumps(body).encode()
        h = {"Accept": "application/json", **(headers or {})}
        if body is not None:
            h["Content-Type"] = "application/json"
        if token:
            h["Authorization"] = f"Bearer {token}"
        req = urllib.request.Request(self.base + path, data=data, method=method, headers=h)
        try:
            with urllib.request.urlopen(req, timeout=10) as res:
                raw = res.read()
                return res.status, dict(res.headers), (json.loads(raw) if raw else None)
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                parsed = json.loads(raw) if raw else None
            except ValueError:
                parsed = raw.decode(errors="replace")
            return e.code, dict(e.headers), parsed

    def get(self, path: str):
        status, _, body = self.request("GET", path)
        assert status == 200, f"GET {path} -> {status}: {body}"
        return body


def _wait_healthy(base: str, proc: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the service exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(base + "/api/health", timeout=2) as res:
                if res.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.3)
    raise RuntimeError(f"the service did not answer /api/health within {timeout} s:\n{log.read_text()[-3000:]}")


def _add_user(db: Path, name: str, role: str) -> str:
    out = subprocess.run([TABLESIDE, "user", "add", name, "--role", role, "--db", str(db), "--json"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    if out.returncode != 0 and "invalid choice" in out.stderr:
        # The CLI's `user add` is not built yet: create the user with the store it would call.
        import sqlite3

        from backend.store import users as user_repo

        conn = sqlite3.connect(db, isolation_level=None)
        conn.row_factory = sqlite3.Row
        try:
            return user_repo.add_user(conn, name, role)
        finally:
            conn.close()
    assert out.returncode == 0, f"tableside user add failed: {out.stderr}"
    return json.loads(out.stdout)["token"]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("service")
    db = tmp / "tableside.db"
    subprocess.run([TABLESIDE, "migrate", "--db", str(db)], check=True, capture_output=True, timeout=60, cwd=ROOT)
    tokens = {"ed": _add_user(db, "ed", "editor"), "vera": _add_user(db, "vera", "viewer")}
    port, viz_port = free_port(), free_port()
    log = tmp / "serve.log"
    with open(log, "wb") as out:
        # One simulated robot is enough for the dashboard and halves the rendering load on shared cores.
        env = {**os.environ, "TABLESIDE_SIM_ROBOTS": "1"}
        proc = subprocess.Popen([TABLESIDE, "serve", "--sim", "--db", str(db), "--port", str(port),
                                 "--viz-port", str(viz_port)], stdout=out, stderr=subprocess.STDOUT, cwd=tmp,
                                start_new_session=True, env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(base, proc, log)
        yield Service(base=base, viz_port=viz_port, db=db, log=log, proc=proc, tokens=tokens)
    finally:
        # Only the process group we started.
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=15)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=5)


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        pytest.skip("Debian chromium is not installed (make test installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, service):
    """A fresh browser context (no cookies) on a tablet-sized landscape viewport."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, device_scale_factor=1)
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.js_errors = errors
    yield pg
    ctx.close()
