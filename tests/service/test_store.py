"""The store over real SQLite files: migrations (fresh, upgrade from every earlier one, crash),
WAL with one writer and concurrent readers, map versions, users, the pose log."""
from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading

import pytest

from backend.store import maps as map_repo
from backend.store import robots as robot_repo
from backend.store import users as user_repo
from backend.store.db import Database
from backend.store.migrate import MigrationError, available, migrate
from service_support import make_pose, room_map

LATEST = len(available())


def _schema(conn) -> set:
    return {(r[0], r[1], r[2]) for r in conn.execute(
        "SELECT type, name, sql FROM sqlite_master WHERE name NOT LIKE 'sqlite_%' ORDER BY name")}


def _seed_at(conn, version: int) -> None:
    """Data a database at `version` could hold."""
    if version >= 1:
        conn.execute("INSERT INTO meta(key, value) VALUES ('site', 'test')")
    if version >= 2:
        conn.execute("BEGIN")
        map_repo.save_version(conn, room_map(), author="old")
        conn.execute("COMMIT")
    if version >= 3:
        user_repo.add_user(conn, "keeper", "admin")


def test_fresh_install_has_every_table_in_wal_mode(tmp_path):
    db = Database(tmp_path / "fresh.db")
    assert db.migrate() == list(range(1, LATEST + 1))
    with db.read() as conn:
        names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert {"maps", "map_active", "map_tables", "map_tags", "map_pantry", "map_walls", "users", "sessions",
            "robots", "pose_log", "schema_migrations"} <= names
    assert db.migrate() == []
    db.close()


@pytest.mark.parametrize("start", range(0, LATEST))
def test_upgrade_from_every_earlier_migration_keeps_data(tmp_path, start):
    fresh = sqlite3.connect(tmp_path / "fresh.db")
    migrate(fresh)
    conn = sqlite3.connect(tmp_path / "old.db", isolation_level=None)
    conn.row_factory = sqlite3.Row
    migrate(conn, target=start)
    _seed_at(conn, start)
    applied = migrate(conn)
    assert applied == list(range(start + 1, LATEST + 1))
    assert _schema(conn) == _schema(fresh)
    if start >= 1:
        assert conn.execute("SELECT value FROM meta WHERE key='site'").fetchone()[0] == "test"
    if start >= 2:
        assert len(map_repo.load(conn)["tables"]) == 12
    if start >= 3:
        assert user_repo.list_users(conn)[0]["name"] == "keeper"
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_failed_migration_leaves_previous_version(tmp_path):
    bad = tmp_path / "migrations"
    bad.mkdir()
    (bad / "0001_ok.sql").write_text("CREATE TABLE a (x INTEGER);")
    (bad / "0002_broken.sql").write_text("CREATE TABLE b (x INTEGER);\nINSERT INTO nowhere VALUES (1);")
    conn = sqlite3.connect(tmp_path / "m.db")
    with pytest.raises(MigrationError, match="0002_broken.sql"):
        migrate(conn, directory=bad)
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert "a" in tables and "b" not in tables          # the half-applied 0002 was rolled back
    assert [r[0] for r in conn.execute("SELECT version FROM schema_migrations")] == [1]


def test_database_from_newer_code_is_refused(tmp_path):
    conn = sqlite3.connect(tmp_path / "n.db")
    migrate(conn)
    conn.execute("INSERT INTO schema_migrations(version, name) VALUES (99, 'future')")
    conn.commit()
    with pytest.raises(MigrationError, match="newer"):
        migrate(conn)


def test_database_left_by_a_killed_writer_reopens_intact(tmp_path):
    path = tmp_path / "crash.db"
    db = Database(path)
    db.migrate()
    with db.write() as conn:
        map_repo.save_version(conn, room_map(), author="before")
    db.close()
    # A writer killed mid-transaction (after many uncommitted rows reached the WAL/db pages).
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {os.getcwd()!r})
        from backend.store.db import Database
        from backend.store import maps
        db = Database({str(path)!r})
        with db.write() as conn:
            for i in range(300):
                maps.save_version(conn, {{"name": "half", "tables": [], "tags": [{{"uid": "%04x" % i, "x": 1, "y": 1}}]}},
                                  author="crash")
            print("inside", flush=True)
            time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "inside"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    db = Database(path)
    assert db.integrity_check() == "ok"
    with db.read() as conn:
        m = map_repo.load(conn)
        assert m["name"] == "test room" and len(m["tables"]) == 12
        assert conn.execute("SELECT count(*) FROM maps").fetchone()[0] == 1
    with db.write() as conn:   # and it is writable again
        map_repo.save_version(conn, room_map(), author="after")
    db.close()


def test_readers_see_committed_snapshots_while_one_writer_writes(tmp_path):
    db = Database(tmp_path / "rw.db")
    db.migrate()
    with db.write() as conn:
        map_repo.save_version(conn, room_map(), author="a")
    errors, seen = [], []
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            try:
                with db.read() as conn:
                    m = map_repo.load(conn)
                    # a snapshot: the version's rows are all there or none of it
                    assert len(m["tables"]) in (12, 11), len(m["tables"])
                    seen.append(m["version"])
            except Exception as exc:  # pragma: no cover - reported below
                errors.append(exc)

    threads = [threading.Thread(target=reader) for _ in range(3)]
    for t in threads:
        t.start()
    for i in range(30):
        with db.write() as conn:
            m = map_repo.edited(map_repo.load(conn))
            if i % 2 == 0:
                m["tables"] = m["tables"][:-1]
            else:
                m["tables"] = room_map()["tables"]
            map_repo.save_version(conn, m, author="w")
    stop.set()
    for t in threads:
        t.join()
    db.close()
    assert not errors and seen


def test_write_error_rolls_back_everything(tmp_path):
    db = Database(tmp_path / "rb.db")
    db.migrate()
    with db.write() as conn:
        v1 = map_repo.save_version(conn, room_map(), author="a")
    with pytest.raises(sqlite3.IntegrityError):
        with db.write() as conn:
            map_repo.save_version(conn, room_map(), author="b")
            conn.execute("INSERT INTO map_tables(version, number, x, y, radius, sign_height, sign_yaw)"
                         " VALUES (?, 1, 0, 0, -1, 1, 0)", (v1,))  # CHECK radius > 0 fails
    with db.read() as conn:
        assert map_repo.active_version(conn) == v1
        assert len(map_repo.list_versions(conn)) == 1
    db.close()


def test_map_versions_roundtrip_diff_and_activate(tmp_path):
    db = Database(tmp_path / "v.db")
    db.migrate()
    original = room_map()
    with db.write() as conn:
        v1 = map_repo.save_version(conn, original, author="a")
        m = map_repo.edited(map_repo.load(conn))
        m["tables"][0]["x"] += 0.5
        m["tables"] = [t for t in m["tables"] if t["number"] != 12]
        m["tables"].append({"number": 20, "x": 5, "y": 5, "radius": 0.3, "sign_height": 1.2, "sign_yaw": 0.0,
                            "sign_colour": "#ff0000"})
        m["tags"] = m["tags"][1:]
        v2 = map_repo.save_version(conn, m, author="b", expected_version=v1)
        with pytest.raises(map_repo.VersionConflict):
            map_repo.save_version(conn, m, author="c", expected_version=v1)
        a, b = map_repo.load(conn, v1), map_repo.load(conn, v2)
        d = map_repo.diff(a, b)
        assert [t["number"] for t in d["tables"]["added"]] == [20]
        assert [t["number"] for t in d["tables"]["removed"]] == [12]
        assert d["tables"]["changed"] == [{"number": 1, "fields": {"x": {"from": 1.6, "to": 2.1}}}]
        assert len(d["tags"]["removed"]) == 1 and d["pantry"] is None
        v3 = map_repo.activate(conn, v1, author="c")
        assert map_repo.active_version(conn) == v3
        back = map_repo.load(conn)
        assert {k: v for k, v in back.items() if k != "version"} == {k: v for k, v in a.items() if k != "version"}
        assert [v["active"] for v in map_repo.list_versions(conn)] == [False, False, True]
        assert b["tables"][-1]["sign_colour"] == "#ff0000"
    db.close()


def test_walls_in_other_shapes_are_normalised():
    square = [[0, 0], [4, 0], [4, 3], [0, 3]]
    assert map_repo.normalize_walls(square)[-1] == [0.0, 3.0, 0.0, 0.0]
    assert map_repo.normalize_walls([[[0, 0], [1, 0]]]) == [[0.0, 0.0, 1.0, 0.0]]
    assert map_repo.normalize_walls([{"x0": 0, "y0": 0, "x1": 0, "y1": 2}]) == [[0.0, 0.0, 0.0, 2.0]]
    with pytest.raises(ValueError, match="wall 0"):
        map_repo.normalize_walls([[0, 0, "a", 1]])
    with pytest.raises(ValueError, match="not finite"):
        map_repo.normalize_walls([[0, 0, float("nan"), 1]])
    # Regressions: an outline skipped the finiteness check, walls had no bound, strings were converted.
    with pytest.raises(ValueError, match="not finite"):
        map_repo.normalize_walls([[0, 0], [4, float("inf")], [4, 3]])
    with pytest.raises(ValueError, match="beyond 1000 m"):
        map_repo.normalize_walls([[0, 0, 1e308, 1]])
    with pytest.raises(ValueError, match="beyond 1000 m"):
        map_repo.normalize_walls([[0, 0], [4000, 0], [4, 3]])
    with pytest.raises(ValueError, match="not a number"):
        map_repo.normalize_walls([[0, 0, "12", 1]])
    with pytest.raises(ValueError, match="not a number"):
        map_repo.normalize_walls([{"x0": 0, "y0": True, "x1": 1, "y1": 1}])


def test_tokens_are_stored_only_as_hashes(tmp_path):
    db = Database(tmp_path / "u.db")
    db.migrate()
    with db.write() as conn:
        token = user_repo.add_user(conn, "ana", "editor")
        with pytest.raises(user_repo.UserError, match="already exists"):
            user_repo.add_user(conn, "ana", "viewer")
        with pytest.raises(user_repo.UserError, match="role"):
            user_repo.add_user(conn, "bob", "owner")
        for name in ("é名", "ana maria", "", "x" * 65):   # the API's rule: ASCII letters, digits, . _ -
            with pytest.raises(user_repo.UserError, match="ASCII"):
                user_repo.add_user(conn, name, "viewer")
    raw = (tmp_path / "u.db").read_bytes() + (tmp_path / "u.db-wal").read_bytes()
    assert token.encode() not in raw
    with db.read() as conn:
        assert user_repo.user_for_token(conn, token) == {"name": "ana", "role": "editor"}
        assert user_repo.user_for_token(conn, token + "x") is None
        assert user_repo.user_for_token(conn, token, name="bob") is None
    db.close()


def test_pose_log_refuses_nonfinite_and_prunes(tmp_path):
    db = Database(tmp_path / "p.db")
    db.migrate()
    with db.write() as conn:
        for t in range(10):
            assert robot_repo.log_pose(conn, make_pose(stamp=float(t)))
        assert not robot_repo.log_pose(conn, make_pose(stamp=11.0, x=float("nan")))
        assert not robot_repo.log_pose(conn, {**make_pose(stamp=12.0), "cov": [1, 2]})
        assert robot_repo.prune_poses(conn, 5.0) == 5
    with db.read() as conn:
        got = robot_repo.poses(conn, "r1", since=6, until=8)
    assert [p["stamp"] for p in got] == [6.0, 7.0, 8.0] and got[0]["cov"][0] == 0.01
    db.close()


def test_backup_is_a_consistent_copy(tmp_path):
    db = Database(tmp_path / "b.db")
    db.migrate()
    with db.write() as conn:
        map_repo.save_version(conn, room_map(), author="a")
    db.backup(tmp_path / "copy.db")
    db.close()
    copy = sqlite3.connect(tmp_path / "copy.db")
    copy.row_factory = sqlite3.Row
    assert copy.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert len(map_repo.load(copy)["tables"]) == 12
