"""Helpers of the reliability tests (a module, not conftest, so test files can import it by name)."""
from __future__ import annotations

import sqlite3
from pathlib import Path

from fastapi.testclient import TestClient

ROLES = ("viewer", "editor", "admin")


def seed_users(db_path: Path) -> dict[str, str]:
    """One user per role (names `<role>1`); returns role -> token."""
    from backend.store import users as user_repo
    from backend.store.db import Database

    db = Database(db_path)
    try:
        db.migrate()
        with db.write() as conn:
            return {role: user_repo.add_user(conn, f"{role}1", role) for role in ROLES}
    finally:
        db.close()


def dump(db_path: Path, skip: tuple[str, ...] = ()) -> list[str]:
    """Every row of every table, as SQL text: what a refused write must leave alone."""
    conn = sqlite3.connect(db_path)
    try:
        return [line for line in conn.iterdump() if not any(f'"{t}"' in line for t in skip)]
    finally:
        conn.close()


class LiveService:
    def __init__(self, client: TestClient, app, db_path: Path, tokens: dict[str, str]):
        self.client, self.app, self.db_path, self.tokens = client, app, db_path, tokens

    def auth(self, role: str | None) -> dict:
        return {"Authorization": f"Bearer {self.tokens[role]}"} if role else {}

    def dump(self) -> list[str]:
        return dump(self.db_path)


def free_port() -> int:
    """A TCP port free on loopback right now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ThreadedServer:
    """A real uvicorn server (lifespan included) on loopback, in a thread of this process."""

    def __init__(self, app, port: int | None = None, **config):
        import threading

        import uvicorn

        self.port = port or free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        from backend.api.ws_ping import PingingWebSocketProtocol

        config.setdefault("ws", PingingWebSocketProtocol)   # as `tableside serve` runs it
        cfg = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on", **config)
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, name="uvicorn-under-test", daemon=True)

    def __enter__(self) -> "ThreadedServer":
        import time

        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(15)
