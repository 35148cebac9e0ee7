"""The real service in a subprocess on a temp SQLite file, for the browser tests (see conftest.py)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
TABLESIDE = str(BIN / "tableside")


def free_ports(n: int) -> list[int]:
    """`n` distinct free ports: every socket stays bound until all the numbers are taken (two calls
    in a row could be handed the same port once the first socket is closed)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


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
                if "json" not in (res.headers.get("Content-Type") or ""):
                    return res.status, dict(res.headers), raw   # an image, say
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


@contextmanager
def running_service(tmp: Path, serve_args: list[str], env: dict | None = None):
    """Migrate a fresh SQLite file, add an editor and a viewer, run `tableside serve` until the block ends."""
    db = tmp / "tableside.db"
    subprocess.run([TABLESIDE, "migrate", "--db", str(db)], check=True, capture_output=True, timeout=60, cwd=ROOT)
    tokens = {"ed": _add_user(db, "ed", "editor"), "vera": _add_user(db, "vera", "viewer")}
    port, viz_port = free_ports(2)
    log = tmp / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([TABLESIDE, "serve", *serve_args, "--db", str(db), "--port", str(port),
                                 "--viz-port", str(viz_port)], stdout=out, stderr=subprocess.STDOUT, cwd=tmp,
                                start_new_session=True, env={**os.environ, **(env or {})})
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
