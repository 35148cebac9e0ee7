"""Crash safety of the real service process: `kill -9` during a burst of map edits loses no
acknowledged edit and leaves a sound database; online backup while writes happen; restore
refuses a bad backup without touching the database.

The service runs as `tableside serve` in its own process (real uvicorn, real SQLite file), the
edits are real HTTP requests with real tokens from `tableside user add`.
"""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from reliability_helpers import free_port, seed_users

ROOT = Path(__file__).resolve().parents[2]
TABLESIDE = [sys.executable, "-m", "backend.cli"]


def run_cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([*TABLESIDE, *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
    if check and proc.returncode != 0:
        raise AssertionError(f"tableside {' '.join(args)} failed: {proc.stderr}")
    return proc


class Server:
    """`tableside serve` on a temp database, without the simulator or the 3D scene (CPU is shared)."""

    def __init__(self, db: Path, log_path: Path):
        self.db, self.port = db, free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "TABLESIDE_SIM": "false", "TABLESIDE_VIZ_ENABLED": "false"}
        self.log = open(log_path, "ab")
        self.proc = subprocess.Popen([*TABLESIDE, "serve", "--db", str(db), "--port", str(self.port)],
                                     cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"serve exited with {self.proc.returncode}: {log_path.read_text()[-2000:]}")
            try:
                if httpx.get(self.base + "/api/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.1)
        self.kill()
        raise AssertionError("serve did not answer /api/health within 60 s")

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.log.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()


@pytest.fixture
def db_with_editor(tmp_path):
    # Seeded in-process: each CLI start costs seconds on a shared machine (tests/service covers `user add`).
    db = tmp_path / "crash.db"
    return db, seed_users(db)["editor"]


def integrity(db: Path) -> str:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()


@pytest.mark.slow
def test_kill_minus_9_mid_burst_keeps_every_acknowledged_edit(db_with_editor, tmp_path):
    db, token = db_with_editor
    server = Server(db, tmp_path / "serve1.log")
    headers = {"Authorization": f"Bearer {token}"}
    acked: list[dict] = []
    acked_lock = threading.Lock()
    stop = threading.Event()
    try:
        m = httpx.get(server.base + "/api/map", timeout=5).json()   # the demo restaurant, seeded on start
        x0, y0 = m["tables"][0]["x"], m["tables"][0]["y"]

        def editor(worker: int) -> None:
            with httpx.Client(base_url=server.base, headers=headers, timeout=5) as client:
                for i in range(10_000):
                    if stop.is_set():
                        return
                    # each tag its own spot, 3 cm from the next (closer than a tag's 28 mm they would be stacked)
                    tag = {"uid": f"C0{worker:02X}{i:06X}", "x": round(x0 + 0.03 * (i % 50), 3),
                           "y": round(y0 + 0.03 * (worker + 3 * (i // 50)), 3)}
                    try:
                        r = client.post("/api/tags", json=tag)
                    except httpx.HTTPError:
                        return          # the server died under us: this edit was never acknowledged
                    if 200 <= r.status_code < 300:
                        with acked_lock:
                            acked.append(tag)
                    else:
                        assert r.status_code == 409, r.text   # concurrent editors may race; never a 5xx

        workers = [threading.Thread(target=editor, args=(w,)) for w in range(3)]
        for w in workers:
            w.start()
        deadline = time.monotonic() + 30
        while len(acked) < 25 and time.monotonic() < deadline:
            time.sleep(0.01)
        server.kill()                  # SIGKILL: no shutdown, no flush, requests in flight
        stop.set()
        for w in workers:
            w.join(10)
    finally:
        stop.set()
        server.kill()
    assert len(acked) >= 25, "the burst did not get going"
    assert integrity(db) == "ok"

    # Restart: the service opens the file the killed process left (in this process: a server start
    # costs seconds on a shared machine, and what matters is what is on disk).
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.settings import Settings

    app = create_app(Settings(db_path=db, sim=False, viz_enabled=False))
    with TestClient(app) as again:
        tags = {g["uid"]: (g["x"], g["y"]) for g in again.get("/api/tags").json()}
        missing = [g["uid"] for g in acked if tags.get(g["uid"]) != (g["x"], g["y"])]
        assert not missing, f"{len(missing)} acknowledged edits lost after kill -9: {missing[:5]}"
        versions = again.get("/api/map/versions").json()
        assert len(versions) >= len(acked) + 1       # one version per edit, plus the seeded demo
        # Every stored version loads whole (no half-written version survived the crash).
        for v in versions[-5:]:
            got = again.get(f"/api/map/versions/{v['version']}")
            assert got.status_code == 200 and got.json()["tables"]
        # And the restarted service takes new edits on top.
        # (a spot of its own: 10 cm before the burst's rows, whose tags are 3 cm apart)
        r = again.post("/api/tags", json={"uid": "AF7E2000", "x": acked[0]["x"],
                                          "y": round(min(g["y"] for g in acked) - 0.1, 3)},
                       headers=headers)
        assert r.status_code == 201, r.text
    assert integrity(db) == "ok"
    logs = (tmp_path / "serve1.log").read_text()
    assert "POST /api/tags" in logs and token not in logs   # requests are logged, the token is not


@pytest.mark.slow
def test_online_backup_while_the_service_writes(db_with_editor, tmp_path):
    db, token = db_with_editor
    server = Server(db, tmp_path / "serve.log")
    stop = threading.Event()
    acked_before_backup: list[str] = []
    try:
        m = httpx.get(server.base + "/api/map", timeout=5).json()
        x0, y0 = m["tables"][0]["x"], m["tables"][0]["y"]

        def editor() -> None:
            with httpx.Client(base_url=server.base, headers={"Authorization": f"Bearer {token}"}, timeout=10) as c:
                i = 0
                while not stop.is_set():
                    # a 3 cm grid: tags closer than their 28 mm would be stacked (refused)
                    r = c.post("/api/tags", json={"uid": f"BA{i:06X}", "x": round(x0 + 0.03 * (i % 40), 3),
                                                  "y": round(y0 + 0.03 * (i // 40), 3)})
                    assert r.status_code == 201, r.text
                    acked_before_backup.append(f"BA{i:06X}")
                    i += 1

        writer = threading.Thread(target=editor)
        writer.start()
        deadline = time.monotonic() + 30
        while len(acked_before_backup) < 5:  # the writer is under way (or failed: say so, not hang)
            assert writer.is_alive() and time.monotonic() < deadline, "the writer stopped before 5 edits"
            time.sleep(0.01)
        before = list(acked_before_backup)
        out = tmp_path / "backup.db"
        result = json.loads(run_cli("backup", "--db", str(db), "--out", str(out), "--json").stdout)
        assert result["backup"] == str(out)
        after_count = len(acked_before_backup)
        time.sleep(0.2)
        stop.set()
        writer.join(10)
    finally:
        stop.set()
        server.stop()

    assert integrity(out) == "ok"
    conn = sqlite3.connect(out)
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    finally:
        conn.close()
    assert "schema_migrations" in tables and "users" in tables

    # Restore into a fresh file and serve it: every edit acknowledged before the backup began is there,
    # and nothing beyond what was acknowledged by the time it finished.
    restored = tmp_path / "restored.db"
    run_cli("restore", str(out), "--db", str(restored))
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.settings import Settings

    app = create_app(Settings(db_path=restored, sim=False, viz_enabled=False, seed_demo=False))
    with TestClient(app) as client:   # the restored file is a working service database
        uids = {g["uid"] for g in client.get("/api/tags").json()}
        assert client.get("/api/health").json()["schema_version"] >= 1
    ours = {u for u in uids if u.startswith("BA")}
    assert set(before) <= ours
    assert len(ours) <= after_count + 1     # at most the one write in flight when the backup finished
    assert integrity(restored) == "ok"


def test_database_backup_api_copies_a_consistent_snapshot_under_concurrent_writes(tmp_path):
    from backend.store import maps as map_repo
    from backend.store.db import Database
    from drivers.sim.demo import demo_map

    db = Database(tmp_path / "live.db")
    db.migrate()
    with db.write() as conn:
        map_repo.save_version(conn, demo_map(), author="t", message="seed")
    stop = threading.Event()
    errors: list[BaseException] = []

    def writer() -> None:
        try:
            i = 0
            while not stop.is_set():
                with db.write() as conn:
                    m = map_repo.load(conn)
                    m["tags"].append({"uid": f"AB{i:06X}", "x": m["tables"][0]["x"], "y": m["tables"][0]["y"]})
                    map_repo.save_version(conn, m, author="t", message=f"tag {i}")
                i += 1
        except BaseException as exc:  # noqa: BLE001 — reported below
            errors.append(exc)

    th = threading.Thread(target=writer)
    th.start()
    try:
        copies = []
        for k in range(3):
            time.sleep(0.05)
            dest = tmp_path / f"copy{k}.db"
            db.backup(dest)
            copies.append(dest)
    finally:
        stop.set()
        th.join(10)
        db.close()
    assert not errors, errors
    sizes = []
    for dest in copies:
        assert integrity(dest) == "ok"
        copy = Database(dest)
        with copy.read() as conn:
            m = map_repo.load(conn)
            n_versions = len(map_repo.list_versions(conn))
        copy.close()
        ours = [g for g in m["tags"] if g["uid"].startswith("AB")]
        # A consistent snapshot: the active version holds exactly the tags of its edit count.
        assert len(ours) == n_versions - 1
        sizes.append(n_versions)
    assert sizes == sorted(sizes) and sizes[-1] > sizes[0]    # the writes really went on meanwhile


def test_restore_refuses_a_corrupt_backup_and_leaves_the_database_alone(db_with_editor, tmp_path):
    db, _ = db_with_editor
    before = db.read_bytes()
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"SQLite format 3\x00" + os.urandom(4096))
    proc = run_cli("restore", str(junk), "--db", str(db), check=False)
    assert proc.returncode != 0 and "error" in proc.stderr and "Traceback" not in proc.stderr
    not_ours = tmp_path / "other.db"
    sqlite3.connect(not_ours).executescript("CREATE TABLE t(x); INSERT INTO t VALUES (1);")
    proc = run_cli("restore", str(not_ours), "--db", str(db), check=False)
    assert proc.returncode != 0 and "Tableside" in proc.stderr
    proc = run_cli("restore", str(tmp_path / "nope.db"), "--db", str(db), check=False)
    assert proc.returncode != 0 and "does not exist" in proc.stderr
    assert db.read_bytes() == before and integrity(db) == "ok"


def test_backup_of_a_missing_database_is_a_clear_error(tmp_path):
    proc = run_cli("backup", "--db", str(tmp_path / "none.db"), "--out", str(tmp_path / "b.db"), check=False)
    assert proc.returncode != 0 and "does not exist" in proc.stderr
    assert not (tmp_path / "none.db").exists()     # a typo must not create an empty database


def test_migrate_on_a_damaged_database_is_a_clear_error_and_touches_nothing(tmp_path):
    damaged = tmp_path / "damaged.db"
    damaged.write_bytes(os.urandom(8192))
    before = damaged.read_bytes()
    proc = run_cli("migrate", "--db", str(damaged), check=False)
    assert proc.returncode != 0 and "not a database" in proc.stderr and "Traceback" not in proc.stderr
    assert damaged.read_bytes() == before


# Regression: the damaged file was only opened in the app's lifespan (a traceback and "Application startup failed").
def test_serve_on_a_damaged_database_is_a_clear_error(tmp_path):
    damaged = tmp_path / "damaged.db"
    damaged.write_bytes(os.urandom(8192))
    before = damaged.read_bytes()
    env = {**os.environ, "TABLESIDE_SIM": "false", "TABLESIDE_VIZ_ENABLED": "false"}
    proc = subprocess.run([*TABLESIDE, "serve", "--db", str(damaged), "--port", str(free_port())], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)
    assert damaged.read_bytes() == before
    assert proc.returncode != 0
    assert "tableside serve: error:" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-800:]
